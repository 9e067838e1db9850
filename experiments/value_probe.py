"""What does a checkpoint's critic say about psi? The mean of V(x, psi) over observations x, along each parameter.

    python experiments/value_probe.py runs/<run>/best.pt
    python experiments/value_probe.py runs/<run>/best.pt --results runs/<run>/results.json --points 11 --out probe.json

Reparam raises a bound where V falls as the bound rises, and it asks V only at psi <= psi_t, its own samples: what
the critic says beyond the bound is never used, and where its slope at the bound is wrong, no training episode
beyond the bound ever corrects it. This probe collects observations x from the checkpoint's deterministic policy on
the first ``--episodes`` E_eval pairs (one env; each episode cut at ``--max-episode-steps``), keeps at most
``--max-obs`` of them (evenly spaced), and for each parameter j gives mean_x V(x, psi) with psi_j on an even grid
of [psi_min_j, psi_max_j] and the other parameters at psi_min, the corner every curriculum starts from (``--at
NAME=VALUE`` moves one), with the slope between neighbouring points in u = (psi - psi_min) / (psi_max - psi_min),
beside V's spread over the observations at that corner (the scale the slopes compare with). With ``--results`` (the
run's results.json) it also gives the run's curriculum bound at the checkpoint's step and the gradient the
curriculum takes there, g_u = d/du_t mean_i V(x_i, psi_min + (psi_max - psi_min) * z_i * u_t) with z_i ~ U[0, 1]^d
(beta 0), on these observations instead of a training batch.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from play import load_run  # noqa: E402

import envs  # noqa: E402

BATCH = 256  # observations per forward pass


def parse_at(texts: list[str], space) -> dict[int, float]:
    """``{parameter index: value}`` of ``--at NAME=VALUE``, each inside the parameter's curriculum range."""
    out: dict[int, float] = {}
    for text in texts:
        name, sep, value = text.partition("=")
        if not sep or name not in space.names:
            raise envs.UsageError(f"--at {text!r}: expected NAME=VALUE with NAME in {space.names}")
        j = space.names.index(name)
        try:
            v = float(value)
        except ValueError:
            raise envs.UsageError(f"--at {text!r}: cannot read {value!r} as a number") from None
        if not space.low[j] <= v <= space.high[j]:
            raise envs.UsageError(f"--at {text!r}: {name} must be in [{space.low[j]:g}, {space.high[j]:g}]")
        out[j] = v
    return out


def collect_observations(agent, name: str, episodes: int, max_steps: int | None, max_obs: int) -> np.ndarray:
    """The observations x the deterministic policy meets on the first ``episodes`` E_eval pairs, at most
    ``max_obs`` of them, evenly spaced over the episodes in order."""
    act, key, seen = envs.protocol.agent_policy(agent, name), envs.OBS_KEYS[name], []

    def recording(obs):
        seen.append(np.array(obs[key], copy=True))  # one env: every row is a live step
        return act(obs)

    envs.evaluate(recording, name, envs.eval_set(name)[:episodes], num_envs=1, asynchronous=False, max_steps=max_steps)
    x = np.concatenate(seen)
    return x[np.linspace(0, len(x) - 1, min(max_obs, len(x))).round().astype(int)]


def value_per_obs(agent, x: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """V(x, psi) for each observation x and one psi."""
    out = []
    with torch.no_grad():
        for i in range(0, len(x), BATCH):
            xb = torch.as_tensor(x[i : i + BATCH])
            psib = torch.as_tensor(np.tile(psi, (len(xb), 1)), dtype=torch.float32)
            out.append(agent.get_value(xb, psib).squeeze(-1).double().numpy())
    return np.concatenate(out)


def mean_value(agent, x: np.ndarray, psi: np.ndarray) -> float:
    """mean_x V(x, psi) for one psi."""
    return float(value_per_obs(agent, x, psi).mean())


def curriculum_gradient(agent, x: np.ndarray, u_t: np.ndarray, low: np.ndarray, high: np.ndarray, seed: int = 0):
    """g_u = d/du_t mean_i V(x_i, low + (high - low) * z_i * u_t), z_i ~ U[0, 1]^d: Reparam's gradient at beta 0."""
    z = torch.as_tensor(np.random.default_rng(seed).random((len(x), len(u_t))), dtype=torch.float32)
    u = torch.tensor(u_t, dtype=torch.float32, requires_grad=True)
    width = torch.as_tensor(high - low, dtype=torch.float32)
    L = agent.get_value(torch.as_tensor(x), torch.as_tensor(low, dtype=torch.float32) + width * z * u).mean()
    (g,) = torch.autograd.grad(L, u)
    return g.numpy().astype(float)


def bound_at(results_path: str, name: str, ckpt: dict, space) -> np.ndarray | None:
    """The run's curriculum upper bound psi_t at the last curriculum record at or before the checkpoint's step (None
    for a method without one); the results must be the checkpoint's run's (env, script, seed)."""
    try:
        r = envs.read_results(results_path)
    except (envs.ResultsError, OSError, ValueError) as e:  # ValueError: not text or not JSON
        raise envs.UsageError(f"--results {results_path}: {e}") from None
    if r["env"] != name:
        raise envs.UsageError(f"--results {results_path}: a {r['env']} run, the checkpoint is {name}'s")
    for key in ("exp_name", "seed"):
        if r["args"].get(key) != ckpt["args"].get(key):
            raise envs.UsageError(
                f"--results {results_path}: {key} {r['args'].get(key)!r}, the checkpoint's is {ckpt['args'].get(key)!r}"
            )
    step = int(ckpt.get("global_step", 0))
    records = [rec for s, rec in r["curriculum_curve"] if s <= step]
    keys = [f"upper_{n}" for n in space.names]
    if not records or not all(k in records[-1] for k in keys):
        return None
    return np.array([records[-1][k] for k in keys])


def writable(path: str) -> bool:
    """Whether ``path`` can be created: its nearest existing ancestor is a directory this process may write to."""
    folder = Path(path).resolve().parent
    while not folder.exists():
        folder = folder.parent
    return folder.is_dir() and os.access(folder, os.W_OK)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="best.pt or last.pt of any training script")
    parser.add_argument("--results", default=None, help="the run's results.json: its bound at the checkpoint's step")
    parser.add_argument("--points", type=int, default=9, help="grid points along each parameter's range (>= 2)")
    parser.add_argument("--at", action="append", default=[], help="NAME=VALUE: hold this parameter here, not at psi_min")
    parser.add_argument("--episodes", type=int, default=2, help="E_eval pairs whose observations are used (1-10)")
    parser.add_argument("--max-episode-steps", type=int, default=500, help="steps per episode at most")
    parser.add_argument("--max-obs", type=int, default=500, help="observations kept at most")
    parser.add_argument("--out", default=None, help="write the table as JSON here")
    cli = parser.parse_args(argv)
    try:
        for flag, value, low in (("--points", cli.points, 2), ("--max-episode-steps", cli.max_episode_steps, 1)):
            if value < low:
                raise envs.UsageError(f"{flag} must be >= {low}, got {value}")
        if not 1 <= cli.episodes <= 10:
            raise envs.UsageError(f"--episodes must be in [1, 10] (E_eval has 10 pairs), got {cli.episodes}")
        if cli.max_obs < 1:
            raise envs.UsageError(f"--max-obs must be >= 1, got {cli.max_obs}")
        if cli.out and not writable(cli.out):  # before the minutes of work, not after
            raise envs.UsageError(f"--out {cli.out}: cannot write there")
        agent, name, _, _, ckpt = load_run(cli.checkpoint)
        space = envs.param_space(name)
        at = parse_at(cli.at, space)
        step = int(ckpt.get("global_step", 0))
        bound = bound_at(cli.results, name, ckpt, space) if cli.results else None
    except (envs.UsageError, ValueError) as e:  # ValueError: a checkpoint with an unknown --psi-input
        print(f"value_probe.py: error: {e}", file=sys.stderr)
        return 2
    low, high = space.low.astype(float), space.high.astype(float)
    x = collect_observations(agent, name, cli.episodes, cli.max_episode_steps, cli.max_obs)
    base = low.copy()
    for j, v in at.items():
        base[j] = v
    print(f"{cli.checkpoint}: {name}, step {step}, {len(x)} observations of {cli.episodes} E_eval episodes")
    print("others at " + ", ".join(f"{n}={v:g}" for n, v in zip(space.names, base)))
    spread = value_per_obs(agent, x, base)  # the scale a slope in psi compares with: V's spread over the observations
    print(f"V over the observations there: mean {spread.mean():.4f}, std {spread.std():.4f}, ", end="")
    print(f"min {spread.min():.4f}, max {spread.max():.4f}")
    doc = {"checkpoint": str(cli.checkpoint), "env": name, "step": step, "observations": len(x), "others": base.tolist()}
    doc["V_over_x"] = {k: float(getattr(spread, k)()) for k in ("mean", "std", "min", "max")}
    doc["params"] = {}
    for j, pname in enumerate(space.names):
        us = np.linspace(0.0, 1.0, cli.points)
        values = []
        for u in us:
            psi = base.copy()
            psi[j] = low[j] + u * (high[j] - low[j])
            values.append(mean_value(agent, x, psi))
        slopes = np.diff(values) / np.diff(us)
        doc["params"][pname] = {"u": us.tolist(), "psi": (low[j] + us * (high[j] - low[j])).tolist(), "V": values}
        doc["params"][pname]["slope_u"] = slopes.tolist()
        print(f"\n{pname}: u, {pname}, mean V, slope dV/du to the next point")
        for k, u in enumerate(us):
            slope = f"{slopes[k]:+10.4g}" if k < len(slopes) else ""
            print(f"  {u:5.3f}  {low[j] + u * (high[j] - low[j]):10.5g}  {values[k]:10.4f}  {slope}")
    if cli.results and bound is None:
        print(f"\n{cli.results}: no curriculum bound at or before step {step} (a method without one)")
    if bound is not None:
        u_t = (bound - low) / (high - low)
        g = curriculum_gradient(agent, x, u_t, low, high)
        doc["bound"] = {"psi_t": bound.tolist(), "u_t": u_t.tolist(), "g_u": g.tolist()}
        print(
            "\nthe run's bound at this step: "
            + ", ".join(f"{n}={b:.5g} (u {u:.3f})" for n, b, u in zip(space.names, bound, u_t))
        )
        print("the curriculum's gradient there, g_u: " + ", ".join(f"{n} {v:+.4g}" for n, v in zip(space.names, g)))
    if cli.out:
        doc["git_commit"] = envs.git_commit()
        Path(cli.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cli.out).write_text(json.dumps(doc, indent=1) + "\n")
        print(f"written: {cli.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
