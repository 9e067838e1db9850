"""The benchmark: parameterised environments, their parameter spaces and (later) the evaluation protocol.

``import envs`` registers the environments with gymnasium:

* ``CarRacingObstacles-v0`` -- psi = (track turn rate kappa, obstacle probability p), 1000 steps per episode.
* ``BipedalWalkerTerrain-v0`` -- psi = (friction f, pit frequency rho, slope s), 1600 steps per episode.

The protocol (``envs.protocol``): ``eval_set``/``test_set`` (fixed E_eval/E_test), ``evaluate``, ``iqm``,
``aggregate``, ``write_results``/``read_results``.
"""

import gymnasium as gym

from envs.carracing import CarRacingObstacles
from envs.discounted import DiscountedReturn
from envs.params import ParamSpace, param_space
from envs.protocol import ResultsError, aggregate, eval_set, evaluate, git_commit, iqm, read_results, test_set, write_results
from envs.replay import EpisodeReplay
from envs.walker import BipedalWalkerTerrain

OBS_KEYS = {"carracing": "image", "walker": "state"}  # the observation x beside psi = obs["params"]
ENV_IDS = {"carracing": "CarRacingObstacles-v0", "walker": "BipedalWalkerTerrain-v0"}

if "CarRacingObstacles-v0" not in gym.registry:
    gym.register(id="CarRacingObstacles-v0", entry_point="envs.carracing:CarRacingObstacles", max_episode_steps=1000)
if "BipedalWalkerTerrain-v0" not in gym.registry:
    gym.register(id="BipedalWalkerTerrain-v0", entry_point="envs.walker:BipedalWalkerTerrain", max_episode_steps=1600)

__all__ = ["ENV_IDS", "OBS_KEYS", "BipedalWalkerTerrain", "CarRacingObstacles", "ParamSpace", "param_space"]
__all__ += ["ResultsError", "aggregate", "eval_set", "evaluate", "git_commit", "iqm", "read_results", "test_set"]
__all__ += ["write_results", "DiscountedReturn", "EpisodeReplay"]
