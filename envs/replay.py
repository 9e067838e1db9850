"""Exact resume of a vector env mid-episode: every episode is recorded as (seed, params, actions) and rebuilt
by replaying it.

Box2D worlds cannot be saved, but both benchmark environments are deterministic functions of the reset seed,
the parameters and the actions (each reset builds a fresh world). ``EpisodeReplay`` therefore

* gives every episode an explicit seed: the first reset's seed starts a private seed stream, and each later
  reset without a seed (vector-env autoreset) draws the next one from it;
* records the parameters the episode actually got (the env's float64 ``psi``) and every action since;
* rebuilds the episode on ``reset(options={"replay": record})``: resets with the recorded seed and params and
  steps the recorded actions through the wrappers below it (TimeLimit and episode statistics included), so
  the env, its time limit and its episode counters are exactly where they were.

Put it outermost (``EpisodeReplay(RecordEpisodeStatistics(gym.make(...)))``); read the records of a vector env
with ``envs.get_attr("record")`` and restore env i with
``envs.reset(options={"reset_mask": mask_i, "replay": records[i]})``.
"""

from __future__ import annotations

import dataclasses
import os
import random
from typing import Any

import gymnasium as gym
import numpy as np


class EpisodeReplay(gym.Wrapper):
    """Records the current episode so that it can be rebuilt exactly (see the module docstring)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self._seeds: np.random.Generator | None = None
        self._seed = 0
        self._params: np.ndarray | None = None
        self._actions: list[np.ndarray] = []

    @property
    def record(self) -> dict[str, Any]:
        """The current episode and the seed stream's state: plain Python values, safe to pickle or save."""
        return {
            "seed": self._seed,
            "params": None if self._params is None else self._params.tolist(),
            "actions": np.array(self._actions).tolist(),
            "seed_stream": None if self._seeds is None else self._seeds.bit_generator.state,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        replay = options.pop("replay", None)
        if replay is not None:
            return self._replay(replay)
        if seed is not None:
            self._seeds = np.random.default_rng(seed)
        elif self._seeds is None:
            self._seeds = np.random.default_rng()
        self._seed = int(self._seeds.integers(2**31 - 1))
        obs, info = self.env.reset(seed=self._seed, options=options or None)
        self._params = np.array(self.unwrapped.psi, dtype=np.float64)  # exact: info["params"] is float32
        self._actions = []
        return obs, info

    def step(self, action):
        self._actions.append(np.array(action, copy=True))
        return self.env.step(action)

    def _replay(self, record: dict[str, Any]):
        try:
            seed, params, actions = int(record["seed"]), record["params"], record["actions"]
            stream = record["seed_stream"]
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"not an EpisodeReplay record: {e!r}") from None
        obs, info = self.env.reset(seed=seed, options={"params": params})
        for k, a in enumerate(actions):
            obs, _, terminated, truncated, info = self.env.step(np.asarray(a, dtype=self.action_space.dtype))
            if terminated or truncated:
                raise ValueError(f"the recorded episode (seed {seed}) ended at replayed step {k + 1}: not this episode")
        self._seeds = None if stream is None else np.random.default_rng()
        if stream is not None:
            self._seeds.bit_generator.state = stream
        self._seed, self._params = seed, np.asarray(params, dtype=np.float64)
        self._actions = [np.asarray(a, dtype=self.action_space.dtype) for a in actions]
        return obs, info


# -- checkpoints of a training run -------------------------------------------------------------------------------
def save_atomic(obj, path) -> None:
    """torch.save to a temp file in the same directory, fsync it, rename it over ``path`` and fsync the directory:
    neither a crash of the process nor one of the node leaves an empty or half-written file, and a failed write
    leaves no temp file behind (the previous file stays as it was)."""
    import torch  # lazily: the environments themselves do not need torch

    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    fsync_dir(os.path.dirname(os.path.abspath(path)))


def fsync_dir(directory) -> None:
    """Make a rename in ``directory`` durable (POSIX: the new name is on disk only once the directory is)."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def load_checkpoint(path) -> dict:
    """A checkpoint written by :func:`save_checkpoint` (or ``best.pt``); an unreadable file is a ``UsageError``."""
    import torch

    from envs.training import UsageError

    try:
        return torch.load(path, map_location="cpu", weights_only=False)  # our own file: it holds RNG states and args
    except Exception as e:  # a truncated or foreign file: say which and why, not a pickle traceback
        raise UsageError(f"cannot read checkpoint {path}: {type(e).__name__}: {e}") from None


def resume_args(args, args_class):
    """A resumed run (``args.resume``) continues in its own directory with its saved arguments, and with
    ``--total-timesteps`` where given (the run is extended or shortened); a new run gets the paper's 1M steps
    unless ``--total-timesteps`` says otherwise. Returns ``(args, the checkpoint or None)``."""
    ckpt = None
    if args.resume is not None:
        ckpt = load_checkpoint(args.resume)
        run_dir = os.path.dirname(os.path.abspath(args.resume))
        best = ckpt.get("progress", {}).get("best")
        if best is not None and not os.path.exists(os.path.join(run_dir, "best.pt")):
            # say so now, not after the remaining steps, when the final test would look for it
            from envs.training import UsageError

            raise UsageError(
                f"{args.resume}: the run's best.pt (step {best[0]}, which its final test uses) is not beside it in {run_dir}"
            )
        runs_dir, run_name = os.path.split(run_dir)  # wherever the run now lies
        overrides = {"resume": args.resume, "runs_dir": runs_dir, "run_name": run_name}
        if args.total_timesteps is not None:
            overrides["total_timesteps"] = args.total_timesteps
        args = args_class(**{**ckpt["args"], **overrides})
        print(f"resumed {args.resume} at step {ckpt['global_step']}", flush=True)
    if args.total_timesteps is None:
        args.total_timesteps = 1_000_000
    return args, ckpt


def save_checkpoint(path, *, args, agent, optimizer, curriculum, vec, **loop) -> None:
    """``last.pt``: what a resumed run needs to continue exactly -- the models, the curriculum, the RNG states, the
    arguments, every env's episode record (``EpisodeReplay``) and the loop's own state ``loop`` (global_step,
    iteration, progress, queued, episode_x0). :func:`restore_checkpoint` reads it back."""
    import torch

    rng = {"python": random.getstate(), "torch": torch.get_rng_state(), "cuda": torch.cuda.get_rng_state_all()}
    state = {"agent": agent.state_dict(), "optimizer": optimizer.state_dict(), "curriculum": curriculum.state_dict()}
    state.update(rng=rng, args=dataclasses.asdict(args), env_records=vec.get_attr("record"), **loop)
    save_atomic(state, path)


def restore_checkpoint(ckpt: dict, *, agent, optimizer, curriculum, vec, device):
    """The counterpart of :func:`save_checkpoint`: models, curriculum and RNG states as they were, every env rebuilt
    mid-episode and its next episode's psi queued again. Returns the vector env's current observation."""
    import torch

    agent.load_state_dict(ckpt["agent"])
    optimizer.load_state_dict(ckpt["optimizer"])
    curriculum.load_state_dict(ckpt["curriculum"])
    random.setstate(ckpt["rng"]["python"])
    torch.set_rng_state(ckpt["rng"]["torch"])
    if device.type == "cuda" and ckpt["rng"]["cuda"]:
        torch.cuda.set_rng_state_all(ckpt["rng"]["cuda"])
    for i, record in enumerate(ckpt["env_records"]):
        next_obs, _ = vec.reset(options={"reset_mask": np.arange(vec.num_envs) == i, "replay": record})
    vec.set_attr("next_params", list(np.array(ckpt["queued"])))
    return next_obs


def checkpoint_note(run_dir) -> str:
    """What a run stopped by an error can continue from, for its error message."""
    path = os.path.join(run_dir, "last.pt")
    if not os.path.exists(path):
        return f"no checkpoint was written yet (last.pt comes every --checkpoint-freq updates) in {run_dir}"
    return f"the last good checkpoint is {path} (step {load_checkpoint(path)['global_step']})"
