"""The discounted return of every episode, for curricula that weigh episodes on the value's scale (SPRL)."""

from __future__ import annotations

import gymnasium as gym


class DiscountedReturn(gym.Wrapper):
    """Adds ``info["discounted_return"]`` = sum_t gamma^t r_t at the step that ends an episode.

    The raw rewards are summed (a truncation adds no bootstrap): the same quantity as the critic's V(x_0, psi) at
    the episode's first observation. Put it below ``EpisodeReplay``, so that a replayed episode rebuilds the sum.
    """

    def __init__(self, env: gym.Env, gamma: float):
        super().__init__(env)
        if not 0 < gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {gamma}")
        self.gamma = gamma
        self._sum, self._discount = 0.0, 1.0

    def reset(self, **kwargs):
        self._sum, self._discount = 0.0, 1.0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._sum += self._discount * float(reward)
        self._discount *= self.gamma
        if terminated or truncated:
            info = {**info, "discounted_return": self._sum}
        return obs, reward, terminated, truncated, info
