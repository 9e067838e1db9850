"""TinyContext-v0: a contextual task that looks like BipedalWalkerTerrain-v0 to a training script, for learning tests.

The observation is the walker's ``Dict(state=Box(24), params=Box(3))`` and the action a Box(-1, 1) of 4, so that an
agent trained here can also be evaluated on the walker (the scripts' evaluation and final test always use
``BipedalWalkerTerrain-v0``). psi comes from the walker's parameter space through ``EpisodeParams`` (reset options
``params``, ``next_params``, ``self.psi``) but changes nothing: the task is the same for every psi.

Every step shows a fresh random target in state[:4] (uniform in [-1, 1]^4, the rest of the state is 0) and pays
``-mean((clip(a) - target)^2)`` for the action taken on the previous step's target: learning it needs the policy to map
the state to its mean action, i.e. a working policy gradient. Each episode draws, from its reset seed, the step at
which it terminates (1 .. ``max_len``); the registered TimeLimit (``max_episode_steps``) truncates the others, so a
rollout holds terminations, truncations and episodes that do both at the same step.

Each instance keeps a log of what it returned, in order: ``("reset", obs)`` and ``("step", obs, reward, terminated)``
(obs includes the final observation of an episode). A truncation is a TimeLimit's, not the env's: in the log it is an
episode whose last step is followed by a reset without ``terminated``. ``TinyContext.instances`` lists every instance
in creation order (a SyncVectorEnv creates sub-env i as the i-th).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import envs
from envs.params import EpisodeParams

ENV_ID = "TinyContext-v0"
TIME_LIMIT = 5  # the registered TimeLimit; a script's --max-episode-steps overrides it
STATE_DIM, ACT_DIM = 24, 4


class TinyContext(EpisodeParams, gym.Env):
    metadata = {"render_modes": []}
    space = envs.param_space("walker")
    instances: list[TinyContext] = []

    def __init__(self, params=None, max_len: int = 8):
        self._init_params(params)
        self._psi_obs = self.psi.astype(np.float32)
        self.max_len = max_len
        state = spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
        self.observation_space = spaces.Dict({"state": state, "params": self._params_box()})
        self.action_space = spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
        self.log: list[tuple] = []
        TinyContext.instances.append(self)

    def _observe(self) -> dict:
        state = np.zeros(STATE_DIM, dtype=np.float32)
        state[:ACT_DIM] = self._target = self.np_random.uniform(-1.0, 1.0, ACT_DIM).astype(np.float32)
        return {"state": state, "params": self._psi_obs.copy()}

    def _copy(self, obs: dict) -> dict:
        return {k: v.copy() for k, v in obs.items()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.psi = self._episode_params(options)
        self._psi_obs = self.psi.astype(np.float32)
        self._t, self._end = 0, int(self.np_random.integers(1, self.max_len + 1))
        obs = self._observe()
        self.log.append(("reset", self._copy(obs)))
        return obs, {"params": self._psi_obs.copy()}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        reward = -float(np.mean((a - self._target) ** 2))
        self._t += 1
        terminated = self._t >= self._end
        obs = self._observe()
        self.log.append(("step", self._copy(obs), reward, terminated))
        return obs, reward, terminated, False, {"params": self._psi_obs.copy()}


def register() -> str:
    """Register TinyContext-v0 with gymnasium (once) and return its id."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=TinyContext, max_episode_steps=TIME_LIMIT)
    return ENV_ID
