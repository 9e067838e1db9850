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
