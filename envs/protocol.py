"""The benchmark protocol: fixed evaluation sets, the evaluation runner and the aggregates of its records.

Every method is evaluated by this code on the same environments, which is what makes the tables comparable:

* **Sets.** ``eval_set(name)`` (E_eval, 10 pairs, used during training for model selection) and ``test_set(name)``
  (E_test, 500 pairs, used once at the end) are lists of ``(psi, seed)`` pairs: ``psi`` a float64 array drawn
  from U[low, high) of the paper's curriculum range (``param_space(name).low/high``), ``seed`` a Python int.
  Both are fixed functions of the env name alone: a NumPy generator seeded from a constant and the name's bytes,
  so they are the same on every call, machine and process. All 510 episode seeds of one env are distinct, so
  the two sets share no episode. Smoke tests use a prefix of a set (``test_set(name)[:k]``).
* **Evaluation.** ``evaluate(act, name, pairs)`` runs the deterministic policy ``act`` once on each pair, on
  a few sub-envs side by side, and returns one record per episode, in the order of the pairs. Each episode is
  exactly the one a single ``gym.make(ENV_IDS[name])`` would run after ``reset(seed=seed, options={"params":
  psi})`` (the env id's TimeLimit included): nothing autoresets, every sub-env is reset explicitly with its
  own pair.
* **Aggregates.** ``aggregate(records, name)``: mean, std and IQM (``iqm``) of the returns and the paper's
  metrics of that env.

``results.json`` is ``envs.results``' job; what a training run does with evaluations is ``envs.training``'s.
"""

from __future__ import annotations

import functools
import multiprocessing
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from envs.base import ENV_IDS, OBS_KEYS, leave_signals_to_parent, plain, usable_cores
from envs.params import param_space

__all__ = [
    "EVAL_SET_SIZE",
    "TEST_SET_SIZE",
    "eval_set",
    "test_set",
    "evaluate",
    "iqm",
    "aggregate",
]

EVAL_SET_SIZE = 10
TEST_SET_SIZE = 500

Pair = tuple[np.ndarray, int]

# Changing this constant (or the drawing code below) changes E_eval/E_test and invalidates every published number.
_SET_SEED = 20240611
_MAX_SEED = 2**31  # episode seeds in [0, 2**31): valid for every seeding API


# -- E_eval and E_test -------------------------------------------------------------------------------------------
def _draw_sets(name: str) -> tuple[list[Pair], list[Pair]]:
    space = param_space(name)  # unknown names raise ValueError here
    # Python's hash() is salted per process; the name's bytes are not.
    root = np.random.SeedSequence([_SET_SEED, *name.encode("utf-8")])
    seed_rng, eval_rng, test_rng = (np.random.default_rng(s) for s in root.spawn(3))
    total = EVAL_SET_SIZE + TEST_SET_SIZE
    seeds: list[int] = []
    seen: set[int] = set()
    while len(seeds) < total:  # distinct seeds across both sets: no episode is in E_eval and E_test
        s = int(seed_rng.integers(_MAX_SEED))
        if s not in seen:
            seen.add(s)
            seeds.append(s)
    sets = []
    for rng, chosen in ((eval_rng, seeds[:EVAL_SET_SIZE]), (test_rng, seeds[EVAL_SET_SIZE:])):
        u = rng.random((len(chosen), space.dim))
        psi = space.low + u * (space.high - space.low)
        sets.append([(psi[i].copy(), s) for i, s in enumerate(chosen)])
    return sets[0], sets[1]


def eval_set(name: str) -> list[Pair]:
    """E_eval of ``name``: 10 ``(psi, seed)`` pairs (psi a float64 array of length d, seed an int); a fresh copy."""
    return _draw_sets(name)[0]


def test_set(name: str) -> list[Pair]:
    """E_test of ``name``: 500 ``(psi, seed)`` pairs (psi a float64 array of length d, seed an int); a fresh copy."""
    return _draw_sets(name)[1]


# pytest would otherwise collect ``test_set`` as a test wherever it is imported into a test module.
test_set.__test__ = False  # type: ignore[attr-defined]


# -- evaluation --------------------------------------------------------------------------------------------------
def _env_id(name: str) -> str:
    try:
        return ENV_IDS[name]
    except KeyError:
        raise ValueError(f"unknown or unregistered environment {name!r}; registered: {sorted(ENV_IDS)}") from None


def _make_env(env_id: str, kwargs: dict) -> gym.Env:
    leave_signals_to_parent()
    return gym.make(env_id, **kwargs)


def _call(env: gym.Env, method: str, args: tuple, kwargs: dict) -> Any:
    """``env.method(*args, **kwargs)``; ``"spaces"`` gives ``(observation_space, action_space)``."""
    return (env.observation_space, env.action_space) if method == "spaces" else getattr(env, method)(*args, **kwargs)


def _worker(conn, env_fns: list) -> None:
    """Some sub-envs in their own process: runs ``{j: (method, args, kwargs)}`` calls on its j-th env until ``None``
    arrives; answers ``(True, {j: result})``, or ``(False, (j, error))`` at the first call that fails."""
    envs = [fn() for fn in env_fns]
    try:
        while (calls := conn.recv()) is not None:
            results = {}
            for j, c in calls.items():
                try:
                    results[j] = _call(envs[j], *c)
                except Exception as e:  # the caller raises it, naming the sub-env
                    conn.send((False, (j, f"{type(e).__name__}: {e}")))
                    break
            else:
                conn.send((True, results))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        for env in envs:
            env.close()


class _SubEnvs:
    """The sub-envs of one evaluation, each stepped on its own: an env whose episode is over idles instead of
    playing a throwaway episode, as a gymnasium vector env would have to.

    Sub-env i lives in process i % processes. Process 0 is this one: it steps its own share while the worker
    processes step theirs: with one process per core, every core steps envs."""

    def __init__(self, fns: list, processes: int, context: str | None):
        self.processes, self.n_envs = processes, len(fns)
        self.pipes, self.procs, self.pending, self.local = [], [], set(), {}
        ctx = multiprocessing.get_context(context)
        try:
            for p in range(1, processes):  # the workers first, so that a forked one holds none of this one's envs
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker, args=(child, fns[p::processes]), daemon=True)
                proc.start()
                child.close()
                self.pipes.append(parent)
                self.procs.append(proc)
            for i in range(0, len(fns), processes):
                self.local[i] = fns[i]()
        except BaseException:
            self.close()
            raise

    def call(self, calls: dict[int, tuple[str, tuple, dict]]) -> dict[int, Any]:
        """``{i: (method, args, kwargs)}`` -> ``{i: result}`` (see :func:`_call`)."""
        P = self.processes
        for p, pipe in enumerate(self.pipes, 1):
            if mine := {i // P: c for i, c in calls.items() if i % P == p}:
                pipe.send(mine)
                self.pending.add(p)
        results = {}
        for i, c in calls.items():
            if i % P == 0:
                try:
                    results[i] = _call(self.local[i], *c)
                except Exception as e:
                    raise RuntimeError(f"evaluation sub-env {i}: {type(e).__name__}: {e}") from e
        for p in sorted(self.pending):
            try:
                ok, value = self.pipes[p - 1].recv()
            except (EOFError, OSError):
                subs = ", ".join(map(str, range(p, self.n_envs, P)))
                raise RuntimeError(f"evaluation worker process of sub-envs {subs} died (its error is above)") from None
            finally:
                self.pending.discard(p)
            if not ok:
                j, error = value
                raise RuntimeError(f"evaluation sub-env {j * P + p}: {error}")
            results.update({j * P + p: result for j, result in value.items()})
        return results

    def close(self) -> None:
        """Stops the workers (each in turn: whatever failed before), then closes this process's envs."""
        try:
            for p in self.pending:  # a call interrupted on our side: let its answer arrive before closing
                try:
                    if self.pipes[p - 1].poll(10):
                        self.pipes[p - 1].recv()
                except (EOFError, OSError):  # that worker is gone
                    pass
            self.pending.clear()
            for pipe in self.pipes:
                try:
                    pipe.send(None)
                except OSError:
                    pass
            for proc in self.procs:
                proc.join(10)
                if proc.is_alive():
                    proc.kill()  # SIGTERM would be ignored (leave_signals_to_parent)
                    proc.join()
            for pipe in self.pipes:
                pipe.close()
        finally:
            for env in self.local.values():
                env.close()


class EvaluationStopped(Exception):
    """An evaluation ended early by its ``stop`` callable: its episodes are discarded, to be run again whole."""


def evaluate(
    act: Callable[[Any], Any],
    name: str,
    pairs: Iterable[tuple[Any, int]],
    *,
    num_envs: int = 4,
    asynchronous: bool = True,
    processes: int | None = None,
    max_steps: int | None = None,
    progress: bool = False,
    desc: str = "eval",
    progress_interval_s: float = 5.0,
    context: str | None = None,
    stop: Callable[[], bool] | None = None,
) -> list[dict]:
    """Run the deterministic policy ``act`` once on each ``(psi, seed)`` pair of env ``name``.

    ``act(obs) -> actions`` receives the vector env's batched observation (a dict of arrays with a leading
    ``num_envs`` axis) and returns actions of shape ``(num_envs, act_dim)`` (numpy or anything ``np.asarray``
    takes); rows of sub-envs that have no episode left to run are ignored. Actions are clipped to the action
    space, as in training.

    ``num_envs`` sub-envs (at most ``len(pairs)``) run side by side. ``asynchronous=True`` spreads them over
    ``processes`` processes (default: one per CPU core this process may use, at most one per sub-env), this one
    and worker processes (``context`` = multiprocessing start method); ``asynchronous=False`` keeps them all in
    this process. The records do not depend on either. An env whose episode is over is not stepped again until
    it gets the next pair, and idles once none is left. ``max_steps`` overrides
    the env id's time limit (smoke tests only: results are then not comparable). ``progress`` prints
    ``"{desc} 120/500 ..."`` lines to stderr at most every ``progress_interval_s`` seconds. Where ``stop()`` turns
    true (a trainer asked to stop) the evaluation ends before its next step with :class:`EvaluationStopped`.

    Returns one record per pair, in the order of the pairs, with plain-Python values: ``return``, ``length``,
    ``terminated``, ``truncated``, ``params`` (psi as given), ``seed`` and every key of the episode's last info
    except ``params`` (walker: ``failure``, ``pits``, ``pits_encountered``, ``pit_falls``, ``walking_steps``,
    ``distance``; carracing: ``collisions``, ``obstacles``, ... -- the env's running totals).
    """
    space = param_space(name)
    env_id = _env_id(name)
    todo = [(space.validate(psi), int(seed)) for psi, seed in pairs]
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if processes is not None and processes < 1:
        raise ValueError(f"processes must be >= 1 or None, got {processes}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}")
    if not todo:
        return []
    n = min(num_envs, len(todo))
    make_kwargs = {} if max_steps is None else {"max_episode_steps": max_steps}
    processes = min(n, processes or usable_cores()) if asynchronous else 1
    subs = _SubEnvs([functools.partial(_make_env, env_id, make_kwargs) for _ in range(n)], processes, context)
    records: list[dict | None] = [None] * len(todo)
    slot = [-1] * n  # index of the pair sub-env i runs, -1 once it idles
    ret = [0.0] * n
    length = [0] * n
    next_pair = done = 0
    start = last_print = time.monotonic()
    try:
        obs_space, act_space = subs.call({0: ("spaces", (), {})})[0]
        low, high, dtype = act_space.low, act_space.high, act_space.dtype
        # The policy sees all n rows at every step (an idle env's last observation stays in its row, its action is
        # dropped): each row's action is then computed exactly as in a batch of n live episodes.
        batch = gym.vector.utils.create_empty_array(obs_space, n, fn=np.zeros)

        def start_episodes(envs: list[int]) -> None:
            # Every episode starts from an explicit reset with its own seed and psi, never from an autoreset.
            nonlocal next_pair
            calls = {}
            for i in envs:
                slot[i], next_pair = next_pair, next_pair + 1
                psi, seed = todo[slot[i]]
                calls[i] = ("reset", (), {"seed": seed, "options": {"params": psi}})
            for i, (obs, info) in subs.call(calls).items():
                used = info.get("params")  # cheap guard against a mis-dispatched reset: the env reports its psi
                psi = todo[slot[i]][0]
                if used is not None and not np.allclose(np.asarray(used, np.float64), psi, rtol=1e-6, atol=0.0):
                    raise RuntimeError(f"{env_id} sub-env {i} reset with params {used}, expected {psi}")
                for key in batch:
                    batch[key][i] = obs[key]

        start_episodes(list(range(n)))
        while done < len(todo):
            if stop is not None and stop():
                raise EvaluationStopped(f"{desc} stopped after {done} of {len(todo)} episodes")
            actions = np.asarray(act(batch))
            if actions.shape != (n, *low.shape):
                raise ValueError(f"act returned actions of shape {actions.shape}, expected {(n, *low.shape)}")
            actions = np.clip(actions, low, high).astype(dtype, copy=False)
            live = [i for i in range(n) if slot[i] >= 0]
            results = subs.call({i: ("step", (actions[i],), {}) for i in live})
            done_before, ended = done, []
            for i in live:
                obs, reward, terminated, truncated, info = results[i]
                ret[i] += float(reward)
                length[i] += 1
                for key in batch:
                    batch[key][i] = obs[key]
                if not (terminated or truncated):
                    continue
                psi, seed = todo[slot[i]]
                info = plain(info)
                info.pop("params", None)
                record = {
                    "return": ret[i],
                    "length": length[i],
                    "terminated": bool(terminated),
                    "truncated": bool(truncated),
                    "params": psi.tolist(),
                    "seed": seed,
                }
                for key, value in info.items():
                    record.setdefault(key, value)  # metrics, without overriding the fields above
                records[slot[i]] = record
                done += 1
                ret[i], length[i], slot[i] = 0.0, 0, -1
                ended.append(i)
            start_episodes(ended[: len(todo) - next_pair])  # the others idle: no pair is left for them
            now = time.monotonic()
            if progress and done > done_before and (now - last_print >= progress_interval_s or done == len(todo)):
                last_print = now
                print(f"{desc} {done}/{len(todo)} ({name}, {now - start:.0f}s)", file=sys.stderr, flush=True)
    finally:
        subs.close()
    return records  # type: ignore[return-value]  # all filled: done == len(todo)


def agent_policy(agent, name: str, device="cpu") -> Callable[[Any], Any]:
    """The deterministic policy of a training script's agent, ``obs -> agent.act(x, psi)`` (the mean action)."""
    import torch  # lazily: the environments themselves do not need torch

    key = OBS_KEYS[name]

    def act(obs):
        with torch.no_grad():
            x, psi = torch.as_tensor(obs[key], device=device), torch.as_tensor(obs["params"], device=device)
            return agent.act(x, psi).cpu().numpy()

    return act


def evaluate_agent(agent, name: str, pairs, *, device="cpu", **kwargs) -> list[dict]:
    """:func:`evaluate` with a training script's agent (its deterministic policy); ``kwargs`` go to ``evaluate``."""
    return evaluate(agent_policy(agent, name, device), name, pairs, **kwargs)


def play_episode(agent, name: str, pair, *, device="cpu", max_steps: int | None = None, render_mode: str | None = None):
    """One deterministic episode of the agent on ``pair = (psi, seed)`` in a single env. Returns ``(record, frames,
    fps)``: the record (return, length, seed and the env's last info but psi), every frame with
    ``render_mode="rgb_array"`` (else none) and the env's render rate."""
    limit = {} if max_steps is None else {"max_episode_steps": max_steps}
    env = gym.make(_env_id(name), render_mode=render_mode, **limit)
    act, (psi, seed) = agent_policy(agent, name, device), pair
    obs, info = env.reset(seed=int(seed), options={"params": psi})
    keep_frames = render_mode == "rgb_array"
    frames, total, length, done = [env.render()] if keep_frames else [], 0.0, 0, False
    low, high = env.action_space.low, env.action_space.high
    while not done:
        obs, reward, terminated, truncated, info = env.step(np.clip(act({k: v[None] for k, v in obs.items()})[0], low, high))
        total, length, done = total + float(reward), length + 1, terminated or truncated
        if keep_frames:
            frames.append(env.render())
    fps = env.metadata["render_fps"]
    env.close()
    record = {"return": total, "length": length, "seed": int(seed), **{k: v for k, v in info.items() if k != "params"}}
    return record, frames, fps


def record_gif(agent, name: str, pair, path, *, device="cpu", max_steps: int | None = None, max_frames: int = 300):
    """One deterministic episode of the agent on ``pair = (psi, seed)``, rendered to an animated GIF (every k-th
    frame, at most ``max_frames``)."""
    from PIL import Image  # only needed here

    _, frames, fps = play_episode(agent, name, pair, device=device, max_steps=max_steps, render_mode="rgb_array")
    every = -(-len(frames) // max_frames)
    images = [Image.fromarray(f) for f in frames[::every]]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 * every / fps), loop=0)


# -- aggregates --------------------------------------------------------------------------------------------------
def iqm(values: Iterable[float]) -> float:
    """Interquartile mean (rliable; ``scipy.stats.trim_mean(x, 0.25)``): drop int(n/4) values from each end, average."""
    x = np.sort(np.asarray(list(values), dtype=np.float64).ravel())
    if x.size == 0:
        raise ValueError("iqm of an empty sequence")
    k = int(0.25 * x.size)
    return float(np.mean(x[k : x.size - k]))


def _mean(records: Sequence[Mapping], key: str) -> float:
    return float(np.mean([float(r[key]) for r in records]))


def _walker_metrics(records: Sequence[Mapping]) -> dict:
    n = len(records)
    falls = sum(int(r["pit_falls"]) for r in records)
    encountered = sum(int(r["pits_encountered"]) for r in records)
    return {
        "pit_fall_ratio": falls / max(1, encountered),  # per pit met, so pit-free episodes do not dilute it
        "pit_falls": falls,
        "pits_encountered": encountered,
        "slope_failure_ratio": sum(r["failure"] == "slope" for r in records) / n,
        "slip_failure_ratio": sum(r["failure"] == "slip" for r in records) / n,
        "walking_steps": _mean(records, "walking_steps"),
        "distance": _mean(records, "distance"),
    }


def _carracing_metrics(records: Sequence[Mapping]) -> dict:
    collisions = sum(int(r["collisions"]) for r in records)
    encountered = sum(int(r["obstacles_encountered"]) for r in records)
    return {
        "collisions": collisions / len(records),
        "collision_ratio": collisions / max(1, encountered),
        "obstacles_encountered": encountered / len(records),
        "tiles_visited": _mean(records, "tiles_visited"),
        # Per episode, then averaged: each track has its own number of tiles.
        "tiles_visited_fraction": float(np.mean([r["tiles_visited"] / max(1, r["tiles_total"]) for r in records])),
        "grass_ratio": _mean(records, "grass_ratio"),
    }


_METRICS: dict[str, Callable[[Sequence[Mapping]], dict]] = {"walker": _walker_metrics, "carracing": _carracing_metrics}


def aggregate(records: Sequence[Mapping], name: str) -> dict:
    """Aggregates of episode records of env ``name``: returns (``mean``, ``std`` (population, ddof 0), ``iqm``,
    ``n``), mean ``length`` and the env's metrics (paper §5).

    walker: ``pit_fall_ratio`` (Σ pit_falls / max(1, Σ pits_encountered)), ``slope_failure_ratio`` and
    ``slip_failure_ratio`` (episodes with that failure / all episodes), mean ``walking_steps`` and ``distance``.
    carracing: mean ``collisions`` per episode, ``collision_ratio`` (Σ collisions / max(1, Σ obstacles_encountered)),
    mean ``tiles_visited`` and ``tiles_visited_fraction`` (of each episode's tiles_total), mean ``grass_ratio``.
    """
    try:
        metrics = _METRICS[name]
    except KeyError:
        raise ValueError(f"unknown environment {name!r}; expected one of {sorted(_METRICS)}") from None
    if not records:
        raise ValueError("aggregate of no episodes")
    returns = np.array([float(r["return"]) for r in records])
    return {
        "mean": float(returns.mean()),
        "std": float(returns.std()),
        "iqm": iqm(returns),
        "n": len(records),
        "length": _mean(records, "length"),
        **metrics(records),
    }


# -- results.json ------------------------------------------------------------------------------------------------
