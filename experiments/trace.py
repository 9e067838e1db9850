"""What happened during a run, window by window, from its results.json (a finished run) or its last.pt (a run
under way): the E_eval means, the PPO update's diagnostics and the curriculum's bounds.

    python experiments/trace.py results/carracing_v2/carracing__vanilla__3/results.json
    python experiments/trace.py runs/<run>/last.pt --window 50000

Each row is a window of ``--window`` steps (default 100k, ten E_eval at the default --eval-freq): the median of
the E_eval means in it with their min and max; where the run logged them (``extra.train_curve``), the median of
the training episodes' returns per E_eval interval (the stochastic policy on the curriculum's psi: a collapse
lowers it with E_eval, a gap that only E_eval shows is the deterministic policy's or the psi it never trained on);
the median entropy and approx_kl of the updates logged at those E_eval steps (``extra.loss_curve``), and their
median ``beyond_box`` where the run logged it (the share of a minibatch's rows whose policy mean lies more than 2
stds beyond the action box: a mean that the env's clipping no longer holds back); and each curriculum bound as its
window's last update left it (``upper_*`` or ``lower_*``, in the parameter's units and, in brackets, as the
fraction u of its range; Vanilla's are its one psi, Random's psi_max; SPRL's and ALP-GMM's distributions have no
bound to show). The results READMEs quote these numbers as "medians per 100k". A collapse shows as entropy or
approx_kl leaving its band, a decline that best.pt hides as an E_eval median falling below the best.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import numpy as np  # noqa: E402
from play import ENV_OF_ID  # noqa: E402

import envs  # noqa: E402

LOSS_KEYS = ("entropy", "approx_kl", "beyond_box")  # the update's diagnostics shown, each as its window's median


def load_curves(path: str) -> tuple[str, list, list, list, list]:
    """(env name, eval_curve, curriculum_curve, loss_curve, train_curve) of a results.json or a last.pt."""
    if not Path(path).is_file():
        raise envs.UsageError(f"no file at {path}")
    if path.endswith(".json"):
        r = envs.read_results(path)
        extra = r.get("extra", {})
        return r["env"], r["eval_curve"], r["curriculum_curve"], extra.get("loss_curve", []), extra.get("train_curve", [])
    ckpt = envs.load_checkpoint(path)
    progress = ckpt.get("progress") if isinstance(ckpt, dict) else None
    if not isinstance(progress, dict) or "args" not in ckpt:
        raise envs.UsageError(f"{path} is neither a results.json nor a last.pt (a best.pt holds no curves)")
    name = ckpt["args"].get("env") or ENV_OF_ID.get(ckpt["args"].get("env_id"))
    if name not in envs.ENV_IDS:
        raise envs.UsageError(f"{path}: unknown environment {ckpt['args'].get('env_id')!r}")
    curves = (progress.get(k, []) for k in ("loss_curve", "train_curve"))
    return name, progress["eval_curve"], progress["curriculum_curve"], *curves


def trace(env_name: str, eval_curve, curriculum_curve, loss_curve, window: int, train_curve=()) -> list[dict]:
    """One dict per window that holds an E_eval or an update: its steps and what the module docstring says."""
    space = envs.param_space(env_name)
    by_window: dict[int, dict[str, list]] = {}  # the window (k * window, (k + 1) * window]: its last E_eval is at the end
    trains = [(s, r["median"]) for s, r in train_curve if r["n"]]
    curves = (("evals", [(s, m) for s, m, _ in eval_curve]), ("losses", loss_curve), ("bounds", curriculum_curve))
    for key, curve in (*curves, ("trains", trains)):
        for step, value in curve:
            empty = {"evals": [], "losses": [], "bounds": [], "trains": []}
            by_window.setdefault((step - 1) // window, empty)[key].append(value)
    rows = []
    for k in sorted(by_window):
        evals, losses, bounds = (by_window[k][key] for key in ("evals", "losses", "bounds"))
        if not evals and not bounds:
            continue
        row = {"steps": (k * window, (k + 1) * window), "n_eval": len(evals)}
        if evals:
            row.update(eval_median=float(np.median(evals)), eval_min=float(min(evals)), eval_max=float(max(evals)))
        if by_window[k]["trains"]:
            row["train_median"] = float(np.median(by_window[k]["trains"]))
        for key in LOSS_KEYS:
            values = [float(d[key]) for d in losses if key in d]
            if values:
                row[key] = float(np.median(values))
        if bounds:
            for j, n in enumerate(space.names):
                for side in ("upper", "lower"):
                    if f"{side}_{n}" in bounds[-1]:
                        v = float(bounds[-1][f"{side}_{n}"])
                        row[f"{side}_{n}"] = (v, (v - space.low[j]) / (space.high[j] - space.low[j]))
        rows.append(row)
    return rows


def format_rows(rows: list[dict]) -> str:
    bound_keys = sorted({k for r in rows for k in r if k.startswith(("upper_", "lower_"))})
    loss_keys = [k for k in LOSS_KEYS if k != "beyond_box" or any(k in r for r in rows)]  # older runs lack it
    train = ["training return"] if any("train_median" in r for r in rows) else []  # older runs lack it
    head = ["steps (k)", "E_eval median [min, max]", *train, *loss_keys, *bound_keys]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        a, b = r["steps"]
        cells = [f"{a / 1000:g}–{b / 1000:g}"]
        if r["n_eval"]:
            cells.append(f"{r['eval_median']:.1f} [{r['eval_min']:.1f}, {r['eval_max']:.1f}] (n={r['n_eval']})")
        else:
            cells.append("—")
        if train:
            cells.append(f"{r['train_median']:.1f}" if "train_median" in r else "—")
        cells += [f"{r[k]:.3g}" if k in r else "—" for k in loss_keys]
        cells += [f"{r[k][0]:.4g} (u {r[k][1]:.2f})" if k in r else "—" for k in bound_keys]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="a run's results.json or last.pt")
    parser.add_argument("--window", type=int, default=100_000, help="steps per row (default 100000)")
    cli = parser.parse_args(argv)
    try:
        if cli.window <= 0:
            raise envs.UsageError(f"--window must be > 0, got {cli.window}")
        env_name, eval_curve, curriculum_curve, loss_curve, train_curve = load_curves(cli.run)
        rows = trace(env_name, eval_curve, curriculum_curve, loss_curve, cli.window, train_curve)
    except (envs.UsageError, envs.ResultsError) as e:
        print(f"trace.py: error: {e}", file=sys.stderr)
        return 2
    print(format_rows(rows) if rows else "no E_eval or update recorded yet")
    return 0


if __name__ == "__main__":
    sys.exit(main())
