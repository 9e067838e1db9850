"""The benchmark: parameterised environments, their parameter spaces, the evaluation protocol, and the machinery
every training script shares and is not the algorithm.

``import envs`` registers the environments with gymnasium:

* ``CarRacingObstacles-v0`` -- psi = (track turn rate kappa, obstacle probability p), 1000 steps per episode.
* ``BipedalWalkerTerrain-v0`` -- psi = (friction f, pit frequency rho, slope s), 1600 steps per episode.

One job per module, imports in one direction (``tests/test_envs_imports.py``): ``base`` (names, errors, cores,
durable writes; imports nothing else of the project) <- ``params`` <- the environments (``walker``,
``carracing``) and wrappers (``discounted``, ``replay``) <- ``protocol`` (E_eval/E_test, ``evaluate``,
``aggregate``) <- ``results`` (``results.json``) and ``checkpoints`` (``last.pt``, ``best.pt``, resume) <-
``training`` (run bookkeeping: the run's arguments and their checks, signals, timers, the run directory, a run's
evaluations and final test, ``Run`` around the training loop, the command line) <- this package, which re-exports
what the scripts use.
"""

import gymnasium as gym

from envs.base import ENV_IDS, OBS_KEYS, UsageError, leave_signals_to_parent, save_atomic
from envs.carracing import CarRacingObstacles
from envs.checkpoints import (
    checkpoint_note,
    current_args,
    load_checkpoint,
    only_the_test_left,
    restore_checkpoint,
    resume_args,
    save_checkpoint,
    saved_args,
    script_agent,
    without_weights,
)
from envs.discounted import DiscountedReturn
from envs.params import ParamSpace, param_space, psi_range
from envs.protocol import EvaluationStopped, aggregate, eval_set, evaluate, evaluate_agent, iqm, record_gif, test_set
from envs.replay import EpisodeReplay
from envs.results import ResultsError, git_commit, read_results, write_results
from envs.training import (
    PhaseTimer,
    Run,
    RunArgs,
    check_args,
    evaluate_during_training,
    machine,
    note_machine,
    run_script,
)
from envs.walker import BipedalWalkerTerrain

if "CarRacingObstacles-v0" not in gym.registry:
    gym.register(id="CarRacingObstacles-v0", entry_point="envs.carracing:CarRacingObstacles", max_episode_steps=1000)
if "BipedalWalkerTerrain-v0" not in gym.registry:
    gym.register(id="BipedalWalkerTerrain-v0", entry_point="envs.walker:BipedalWalkerTerrain", max_episode_steps=1600)

__all__ = ["ENV_IDS", "OBS_KEYS", "BipedalWalkerTerrain", "CarRacingObstacles", "ParamSpace", "param_space", "psi_range"]
__all__ += ["ResultsError", "aggregate", "eval_set", "evaluate", "git_commit", "iqm", "read_results", "test_set"]
__all__ += ["write_results", "DiscountedReturn", "EpisodeReplay", "evaluate_agent", "evaluate_during_training"]
__all__ += ["record_gif", "resume_args", "EvaluationStopped"]
__all__ += ["current_args", "only_the_test_left", "without_weights"]
__all__ += ["checkpoint_note", "load_checkpoint", "restore_checkpoint", "save_atomic", "save_checkpoint", "script_agent"]
__all__ += ["saved_args"]
__all__ += ["PhaseTimer", "Run", "RunArgs", "UsageError", "check_args"]
__all__ += ["leave_signals_to_parent", "machine", "note_machine", "run_script"]
