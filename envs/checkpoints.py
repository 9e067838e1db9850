"""Checkpoints: ``last.pt`` (what a resumed run needs to continue exactly), ``best.pt``, reading them back with
clear errors, a resumed run's arguments, and the agent a script builds for them."""

from __future__ import annotations

import dataclasses
import os
import random

import numpy as np

from envs.base import UsageError, save_atomic
from envs.params import psi_range


def load_checkpoint(path) -> dict:
    """A checkpoint written by :func:`save_checkpoint` (or ``best.pt``); an unreadable file is a ``UsageError``."""
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=False)  # our own file: it holds RNG states and args
    except Exception as e:  # a truncated or foreign file: say which and why, not a pickle traceback
        raise UsageError(f"cannot read checkpoint {path}: {type(e).__name__}: {e}") from None


# options that earlier versions had, each with the value that is now the only behaviour: a checkpoint saved with it
# loads, one saved with another value is refused by name (the Beta and tanh-mean policies and reward scaling were
# screened on CarRacing and left: docs/design.md; the commit named below is the last that has them)
RETIRED_OPTIONS = {"policy": "gaussian", "norm_reward": False}
RETIRED_AFTER = "ca36158"
# options added since, each with the behaviour a run had before the option existed: a checkpoint saved without one
# resumes with that value, not with today's default (the bound rule became normalized, on the walker and then on
# CarRacing, after runs had trained under the paper's)
ADDED_OPTIONS = {"bound_rule": "paper", "beta_pull": False, "box_coef": 0.0, "psi_input": "raw"}


def current_args(saved: dict, what: str) -> dict:
    """A checkpoint's saved arguments without the options this version no longer has (:data:`RETIRED_OPTIONS`);
    a ``UsageError`` naming the option where the run used what this version cannot do."""
    for name, only in RETIRED_OPTIONS.items():
        if name in saved and saved[name] != only:
            flag = "--" + name.replace("_", "-") + ("" if isinstance(only, bool) else f" {saved[name]}")
            raise UsageError(
                f"{what} was trained with {flag}, which this version no longer has (commit {RETIRED_AFTER} has it)"
            )
    return {k: v for k, v in saved.items() if k not in RETIRED_OPTIONS}


def saved_args(saved: dict, what: str, fields) -> dict:
    """A checkpoint's arguments as this version reads them: each option of ``fields`` added after the run was saved
    at the value the run had before it existed (:data:`ADDED_OPTIONS`), then the run's saved values
    (:func:`current_args`, which refuses a retired option the run used)."""
    before = {k: v for k, v in ADDED_OPTIONS.items() if k in fields}  # for a checkpoint older than the option
    return {**before, **current_args(saved, what)}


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
            raise UsageError(
                f"{args.resume}: the run's best.pt (step {best[0]}, which its final test uses) is not beside it in {run_dir}"
            )
        runs_dir, run_name = os.path.split(run_dir)  # wherever the run now lies
        overrides = {"resume": args.resume, "runs_dir": runs_dir, "run_name": run_name}
        if args.total_timesteps is not None:
            overrides["total_timesteps"] = args.total_timesteps
        fields = {f.name for f in dataclasses.fields(args_class)}
        args = args_class(**{**saved_args(ckpt["args"], args.resume, fields), **overrides})
        if ckpt.get("test_only") and not only_the_test_left({**ckpt, "args": dataclasses.asdict(args)}):
            raise UsageError(
                f"{args.resume} holds no weights (a test-only checkpoint): it can run its run's final test, "
                f"not train on to --total-timesteps {args.total_timesteps}"
            )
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

    if not ckpt.get("test_only"):  # a test-only checkpoint: the final test loads best.pt, nothing else trains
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


def only_the_test_left(ckpt: dict) -> bool:
    """Whether a ``last.pt`` was written after its run's last update and E_eval: what remains is the final test,
    which uses ``best.pt`` and the records, not the final weights or Adam's state."""
    args = ckpt.get("args", {})
    total, batch = args.get("total_timesteps"), args.get("num_envs", 0) * args.get("num_steps", 0)
    if not total or not batch or ckpt.get("eval_pending", False):
        return False
    return ckpt.get("iteration", 0) >= max(1, total // batch)


def without_weights(ckpt: dict) -> dict:
    """A ``last.pt`` with only the final test left, without the weights and Adam's state (for CarRacing 26 MB of its
    26.3): resumed, it runs the test and writes the results.json the whole run would have; it cannot train on."""
    if not only_the_test_left(ckpt):
        raise UsageError(f"step {ckpt.get('global_step')}: the run has training or an E_eval left, which need the weights")
    return {**{k: v for k, v in ckpt.items() if k not in ("agent", "optimizer")}, "test_only": True}


def checkpoint_note(run_dir) -> str:
    """What a run stopped by an error can continue from, for its error message."""
    path = os.path.join(run_dir, "last.pt")
    if not os.path.exists(path):
        return f"no checkpoint was written yet (last.pt comes every --checkpoint-freq updates) in {run_dir}"
    return f"the last good checkpoint is {path} (step {load_checkpoint(path)['global_step']})"


def script_agent(script, args, obs_space, action_space):
    """The agent that the training script (module) ``script`` builds in its ``main`` for ``args``: a baseline's
    ``make_agent`` (its MLPAgent or CNNAgent by env), a Reparam script's one ``Agent`` class."""
    if hasattr(script, "make_agent"):
        return script.make_agent(args, obs_space, action_space)
    options = {"bf16": args.bf16} if hasattr(args, "bf16") else {}  # the CarRacing CNN's option
    return script.Agent(obs_space, action_space, psi_range=psi_range(args), **options)
