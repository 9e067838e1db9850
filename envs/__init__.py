"""The benchmark: parameterised environments, their parameter spaces, the evaluation protocol, and the machinery
every training script shares (argument checks, evaluation runs, checkpoints).

``import envs`` registers the environments with gymnasium:

* ``CarRacingObstacles-v0`` -- psi = (track turn rate kappa, obstacle probability p), 1000 steps per episode.
* ``BipedalWalkerTerrain-v0`` -- psi = (friction f, pit frequency rho, slope s), 1600 steps per episode.

The protocol (``envs.protocol``): ``eval_set``/``test_set`` (fixed E_eval/E_test), ``evaluate``, ``iqm``,
``aggregate``, ``write_results``/``read_results``; ``evaluate_agent`` and ``record_gif`` for a script's agent.
Training machinery: ``envs.training`` (``check_args``, ``stop_on_signals``, ``PhaseTimer``) and the checkpoints of
``envs.replay`` (``save_checkpoint``/``restore_checkpoint``).
"""

import gymnasium as gym

from envs.carracing import CarRacingObstacles
from envs.discounted import DiscountedReturn
from envs.params import ParamSpace, param_space
from envs.protocol import (
    EvaluationStopped,
    ResultsError,
    aggregate,
    eval_set,
    evaluate,
    evaluate_agent,
    evaluate_during_training,
    final_test,
    git_commit,
    iqm,
    read_results,
    record_gif,
    test_set,
    write_results,
)
from envs.replay import (
    EpisodeReplay,
    checkpoint_note,
    load_checkpoint,
    restore_checkpoint,
    resume_args,
    save_atomic,
    save_checkpoint,
)
from envs.training import (
    PhaseTimer,
    UsageError,
    check_args,
    default_signals,
    leave_signals_to_parent,
    machine,
    note_machine,
    open_run,
    print_progress,
    stop_on_signals,
)
from envs.walker import BipedalWalkerTerrain

OBS_KEYS = {"carracing": "image", "walker": "state"}  # the observation x beside psi = obs["params"]
ENV_IDS = {"carracing": "CarRacingObstacles-v0", "walker": "BipedalWalkerTerrain-v0"}

if "CarRacingObstacles-v0" not in gym.registry:
    gym.register(id="CarRacingObstacles-v0", entry_point="envs.carracing:CarRacingObstacles", max_episode_steps=1000)
if "BipedalWalkerTerrain-v0" not in gym.registry:
    gym.register(id="BipedalWalkerTerrain-v0", entry_point="envs.walker:BipedalWalkerTerrain", max_episode_steps=1600)

__all__ = ["ENV_IDS", "OBS_KEYS", "BipedalWalkerTerrain", "CarRacingObstacles", "ParamSpace", "param_space"]
__all__ += ["ResultsError", "aggregate", "eval_set", "evaluate", "git_commit", "iqm", "read_results", "test_set"]
__all__ += ["write_results", "DiscountedReturn", "EpisodeReplay", "evaluate_agent", "evaluate_during_training"]
__all__ += ["record_gif", "final_test", "resume_args", "EvaluationStopped"]
__all__ += ["checkpoint_note", "load_checkpoint", "restore_checkpoint", "save_atomic", "save_checkpoint"]
__all__ += ["PhaseTimer", "UsageError", "check_args", "default_signals", "open_run", "print_progress"]
__all__ += ["leave_signals_to_parent", "machine", "note_machine", "stop_on_signals"]
