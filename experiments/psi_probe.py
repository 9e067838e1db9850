"""Does a psi-conditioned policy fail because of the environment, or because of the psi it is shown? Test a
checkpoint on E_test twice, the environments unchanged: once as trained, once with the psi input replaced.

    python experiments/psi_probe.py runs/<run>/best.pt --clip f=2.0:2.17              # the policy sees f in [2, 2.17]
    python experiments/psi_probe.py runs/<run>/best.pt --set f=2.05 --episodes 200
    python experiments/psi_probe.py runs/<run>/best.pt --clip f=2.0:2.17 --out probe.json

Every training script feeds psi to the networks as an input beside the observation. A curriculum that never
opened part of a parameter's range leaves the policy untrained on those input values, as well as on those
environments. If the return in that part rises when the policy is shown a psi it has seen (``--clip`` to the
range it trained on), the failure was the input's extrapolation, not the physics. ``--clip NAME=LO:HI`` clips
one parameter of the policy's psi input, ``--set NAME=VALUE`` fixes it; both can be repeated. The printout gives
the mean and IQM test return and the mean return on each third of every parameter's range (as the report's
by-parameter table), as trained and probed; ``--out`` writes both episode lists as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import numpy as np  # noqa: E402
from play import load_agent  # noqa: E402
from report import bin_label, in_bin, param_bins  # noqa: E402

import envs  # noqa: E402


def parse_overrides(clips: list[str], sets: list[str], space) -> dict[int, tuple[float, float]]:
    """``{parameter index: (low, high)}`` of the policy's psi input; ``--set`` is a clip to one value."""
    out: dict[int, tuple[float, float]] = {}
    for text, is_set in [(c, False) for c in clips] + [(s, True) for s in sets]:
        flag = "--set" if is_set else "--clip"
        name, sep, value = text.partition("=")
        if not sep or name not in space.names:
            raise envs.UsageError(
                f"{flag} {text!r}: expected NAME={'VALUE' if is_set else 'LO:HI'} with NAME in {space.names}"
            )
        j = space.names.index(name)
        if j in out:
            raise envs.UsageError(f"{flag} {text!r}: {name} is already probed")
        try:
            lo, hi = (float(value),) * 2 if is_set else tuple(float(v) for v in value.split(":"))
        except ValueError:
            raise envs.UsageError(f"{flag} {text!r}: cannot read {value!r} as {'a number' if is_set else 'LO:HI'}") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
            raise envs.UsageError(f"{flag} {text!r}: need finite LO <= HI")
        out[j] = (lo, hi)
    if not out:
        raise envs.UsageError("give at least one --clip NAME=LO:HI or --set NAME=VALUE")
    return out


def probed_policy(agent, name: str, overrides: dict[int, tuple[float, float]]):
    """The agent's deterministic policy, shown psi with ``overrides`` applied; the env still gets the true psi."""
    act = envs.protocol.agent_policy(agent, name)

    def probed(obs):
        psi = np.array(obs["params"], dtype=np.float32, copy=True)
        for j, (lo, hi) in overrides.items():
            psi[:, j] = np.clip(psi[:, j], lo, hi)
        return act({**obs, "params": psi})

    return probed


def as_trained_from(path: str, name: str, pairs: list) -> list[dict]:
    """The first ``len(pairs)`` test episodes of a run's results.json, which are the as-trained episodes of its
    best.pt (the test ran that checkpoint on these pairs with the run's --eval-envs); checked to be those pairs."""
    try:
        r = envs.read_results(path)
    except (envs.ResultsError, OSError) as e:
        raise envs.UsageError(f"--as-trained-from: {e}") from None
    records = r["test_episodes"][: len(pairs)]
    same = r["env"] == name and len(records) == len(pairs)
    same = same and all(rec["seed"] == seed and np.allclose(rec["params"], psi) for rec, (psi, seed) in zip(records, pairs))
    if not same:
        raise envs.UsageError(
            f"--as-trained-from {path}: its test episodes are not the first {len(pairs)} E_test pairs of {name}"
        )
    return records


def summary(name: str, records: list[dict]) -> dict:
    """Mean, IQM, and the mean return on each bin of ``report.param_bins`` (the report's by-parameter table)."""
    returns = np.array([r["return"] for r in records])
    out = {"mean": float(returns.mean()), "iqm": envs.iqm(returns), "bins": []}
    for j, pname, lo, hi, closed in param_bins(name):
        inside = [r["return"] for r in records if in_bin(r["params"][j], lo, hi, closed)]
        out["bins"].append(
            {"param": pname, "low": lo, "high": hi, "n": len(inside), "mean": float(np.mean(inside)) if inside else None}
        )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="best.pt or last.pt of any training script")
    parser.add_argument("--clip", action="append", default=[], help="NAME=LO:HI: clip this parameter of the policy's psi")
    parser.add_argument("--set", action="append", default=[], help="NAME=VALUE: fix this parameter of the policy's psi")
    parser.add_argument("--episodes", type=int, default=500, help="the first k E_test pairs (default: all 500)")
    parser.add_argument("--eval-envs", type=int, default=None, help="parallel envs (default: the run's --eval-envs)")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="override the env's time limit (smoke tests)")
    parser.add_argument(
        "--as-trained-from", default=None, help="the run's results.json: take the as-trained episodes from its test"
    )
    parser.add_argument("--out", default=None, help="write both episode lists and the summaries here (JSON)")
    cli = parser.parse_args(argv)
    try:
        if not 1 <= cli.episodes <= 500:
            raise envs.UsageError(f"--episodes must be in [1, 500], got {cli.episodes}")
        if cli.eval_envs is not None and cli.eval_envs < 1:
            raise envs.UsageError(f"--eval-envs must be >= 1, got {cli.eval_envs}")
        agent, name = load_agent(cli.checkpoint)
        # The policy's batch is one row per sub-env, and its floats depend on the batch size (see docs/design.md):
        # with the run's own number, the "as trained" episodes are the run's test episodes.
        num_envs = cli.eval_envs or envs.load_checkpoint(cli.checkpoint)["args"].get("eval_envs", 4)
        space = envs.param_space(name)
        overrides = parse_overrides(cli.clip, cli.set, space)
        pairs = envs.test_set(name)[: cli.episodes]
        trained = as_trained_from(cli.as_trained_from, name, pairs) if cli.as_trained_from else None
    except envs.UsageError as e:
        print(f"psi_probe.py: error: {e}", file=sys.stderr)
        return 2
    run = dict(num_envs=num_envs, asynchronous=num_envs > 1, max_steps=cli.max_episode_steps, progress=True)
    records = {
        "as_trained": trained or envs.evaluate_agent(agent, name, pairs, desc="as trained", **run),
        "probed": envs.evaluate(probed_policy(agent, name, overrides), name, pairs, desc="probed", **run),
    }
    result = {k: summary(name, v) for k, v in records.items()}
    shown = ", ".join(f"{space.names[j]} in [{lo:g}, {hi:g}]" for j, (lo, hi) in sorted(overrides.items()))
    print(f"{cli.checkpoint}: {name}, {len(pairs)} E_test episodes; probed: the policy sees {shown}")
    bins = [bin_label(pname, lo, hi, closed) for _, pname, lo, hi, closed in param_bins(name)]
    width = max(len(b) for b in bins)
    print(f"{'':{width}}  {'as trained':>10}  {'probed':>10}  {'episodes':>8}")
    print(f"{'mean':{width}}  {result['as_trained']['mean']:10.1f}  {result['probed']['mean']:10.1f}  {len(pairs):8d}")
    print(f"{'IQM':{width}}  {result['as_trained']['iqm']:10.1f}  {result['probed']['iqm']:10.1f}  {len(pairs):8d}")
    fmt = lambda v: f"{'n/a':>10}" if v is None else f"{v:10.1f}"  # noqa: E731
    for text, a, b in zip(bins, result["as_trained"]["bins"], result["probed"]["bins"]):
        print(f"{text:{width}}  {fmt(a['mean'])}  {fmt(b['mean'])}  {a['n']:8d}")
    if cli.out:
        probe = {space.names[j]: [lo, hi] for j, (lo, hi) in sorted(overrides.items())}
        doc = {"checkpoint": str(cli.checkpoint), "env": name, "episodes": len(pairs), "probe": probe, "summary": result}
        doc["git_commit"] = envs.git_commit()
        doc["episodes_records"] = records
        Path(cli.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cli.out).write_text(json.dumps(doc, indent=1) + "\n")
        print(f"written: {cli.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
