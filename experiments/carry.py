"""Carry a stopped run to another machine (or into the repository) with what resuming it needs, and no more.

    python experiments/carry.py runs/carracing__random__3 results/carracing_v2/in_progress

copies the run directory's ``best.pt``, ``train.log``, ``slurm.log`` and TensorBoard events to ``OUT/<run>/``, and
its ``last.pt``: whole where the run has training or an E_eval left (the weights and Adam's state are needed to
continue exactly), without them where only the final test is left (``envs.without_weights``: for CarRacing
0.3 MB instead of 26 MB; the test uses ``best.pt``). The carried run resumes from there as from its own directory
(``--resume OUT/<run>/last.pt``, or the sweep with the directory copied back under its runs directory). A run that
is still running (its directory's lock is held) or already finished (``results.json``) is refused by name.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import envs  # noqa: E402
from envs.training import try_lock_run_dir  # noqa: E402

KEPT = ("best.pt", "train.log", "slurm.log")  # and events.out.tfevents.*


def carry(run_dir: Path, out: Path) -> tuple[Path, bool, int]:
    """Copy the run to ``out/<run name>``; returns (that directory, whether last.pt went without its weights, its
    step)."""
    if not (run_dir / "last.pt").is_file():
        raise envs.UsageError(f"{run_dir} holds no last.pt: nothing to resume")
    if (run_dir / "results.json").exists():
        raise envs.UsageError(f"{run_dir} is finished (results.json): copy results.json, not the checkpoints")
    fd, _ = try_lock_run_dir(run_dir)  # a running trainer holds it: its files would change under the copy
    if fd is None:
        raise envs.UsageError(f"{run_dir} is in use by a trainer: stop it first (Ctrl-C or SIGTERM writes last.pt)")
    try:
        return copy_run(run_dir, out)
    finally:
        os.close(fd)  # releases the lock


def copy_run(run_dir: Path, out: Path) -> tuple[Path, bool, int]:
    ckpt = envs.load_checkpoint(run_dir / "last.pt")
    dest = out / run_dir.name
    if dest.resolve() == run_dir.resolve():
        raise envs.UsageError(f"{out} is the run's own runs directory")
    dest.mkdir(parents=True, exist_ok=True)
    for path in sorted(run_dir.iterdir()):
        if path.name in KEPT or path.name.startswith("events.out.tfevents."):
            shutil.copy2(path, dest / path.name)
    slim = envs.only_the_test_left(ckpt)
    if slim:
        envs.save_atomic(envs.without_weights(ckpt), dest / "last.pt")
    else:
        shutil.copy2(run_dir / "last.pt", dest / "last.pt")
    return dest, slim, ckpt["global_step"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", help="the stopped run's directory (its last.pt, best.pt, logs)")
    parser.add_argument("out", help="the directory to carry it into: the run lands in OUT/<run name>/")
    cli = parser.parse_args(argv)
    try:
        dest, slim, step = carry(Path(cli.run_dir), Path(cli.out))
    except envs.UsageError as e:
        print(f"carry.py: error: {e}", file=sys.stderr)
        return 2
    size = sum(p.stat().st_size for p in dest.iterdir()) / 1e6
    what = "only the final test left: last.pt without weights" if slim else "last.pt whole"
    print(f"{dest}: step {step}, {what}, {size:.1f} MB in all")
    return 0


if __name__ == "__main__":
    sys.exit(main())
