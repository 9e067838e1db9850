"""Where an evaluation's time goes, and what the placement of its sub-envs changes, measured in one run.

    python experiments/bench_eval.py                                  # CarRacing E_eval, untrained agent
    python experiments/bench_eval.py --env walker --checkpoint results/pretrained/walker_reparam_seed0.pt
    python experiments/bench_eval.py --layouts 1 2 4 --repeats 5      # processes per evaluation
    python experiments/bench_eval.py --root /tmp/old-checkout         # that checkout's runner (its default layout)

Runs ``envs.evaluate`` on the env's E_eval (the first ``--episodes`` pairs) with the deterministic policy of the
env's Reparam script: an untrained agent (``torch.manual_seed(0)``) or ``--checkpoint``'s weights. The sub-envs
(``--num-envs``, the scripts' default 4) are placed in ``k`` processes for each ``k`` of ``--layouts`` (1: all in
this process; ``k`` > 1: this one and ``k - 1`` workers), each layout once per round, interleaved, so that a drift
of the machine's speed hits all alike. The policy calls are timed apart: a layout's wall time splits into
inference and the rest (env steps, observation transfers, waiting for workers). Every layout must give the same
records (checked). Prints every round and each layout's median.

``--root`` imports ``envs`` and the script from another checkout, e.g. a worktree of an older commit: a runner
without the ``processes`` argument is timed in its default layout only (``default``).
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
SCRIPTS = {"carracing": "reparam_ppo_carracing.py", "walker": "reparam_ppo_walker.py"}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=sorted(SCRIPTS), default="carracing")
    parser.add_argument("--checkpoint", default=None, help="a training script's best.pt or last.pt (default: untrained)")
    parser.add_argument("--episodes", type=int, default=10, help="first pairs of E_eval (default: all 10)")
    parser.add_argument("--num-envs", type=int, default=4, help="sub-envs (default 4, the scripts' --eval-envs)")
    parser.add_argument("--layouts", type=int, nargs="+", default=[1, 2, 4], help="processes per evaluation")
    parser.add_argument("--repeats", type=int, default=3, help="rounds (default 3)")
    parser.add_argument("--torch-threads", type=int, default=None, help="torch threads (default: the script's)")
    parser.add_argument("--root", default=str(Path(__file__).resolve().parents[1]), help="checkout to import from")
    cli = parser.parse_args(argv)
    if cli.episodes < 1 or cli.num_envs < 1 or cli.repeats < 1 or min(cli.layouts) < 1:
        parser.error("--episodes, --num-envs, --repeats and --layouts must be >= 1")

    sys.path.insert(0, cli.root)
    import gymnasium as gym
    import numpy as np
    import torch

    import envs

    spec = importlib.util.spec_from_file_location("script", Path(cli.root) / SCRIPTS[cli.env])
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    args, ckpt = script.Args(), None
    if cli.checkpoint:
        try:
            ckpt = envs.load_checkpoint(cli.checkpoint)
            # a retired option's weights would be another policy; psi_input as the run had it (the same weights on
            # another input otherwise)
            saved = envs.saved_args(ckpt.get("args", {}), cli.checkpoint, script.Args.__dataclass_fields__)
        except (envs.UsageError, KeyError, AttributeError, RuntimeError) as e:  # unreadable, foreign
            parser.error(f"--checkpoint {cli.checkpoint}: {type(e).__name__}: {e}")
        if "psi_input" in saved:
            args.psi_input = saved["psi_input"]
    torch.set_num_threads(cli.torch_threads or args.torch_threads)
    env = gym.make(envs.ENV_IDS[cli.env])
    torch.manual_seed(0)
    agent = envs.script_agent(script, args, env.observation_space, env.action_space).eval()
    env.close()
    if ckpt is not None:
        try:
            agent.load_state_dict(ckpt["agent"])
        except (KeyError, AttributeError, RuntimeError, TypeError) as e:  # foreign, another agent's
            parser.error(f"--checkpoint {cli.checkpoint}: {type(e).__name__}: {e}")
    policy = envs.protocol.agent_policy(agent, cli.env)
    inference = [0.0]

    def act(obs):
        t = time.perf_counter()
        actions = policy(obs)
        inference[0] += time.perf_counter() - t
        return actions

    pairs = envs.eval_set(cli.env)
    if cli.episodes > len(pairs):
        parser.error(f"--episodes must be <= {len(pairs)}, the size of E_eval")
    pairs = pairs[: cli.episodes]
    if max(cli.layouts) > min(cli.num_envs, len(pairs)):  # evaluate would run fewer processes than the label says
        parser.error(f"--layouts: at most one process per sub-env, here {min(cli.num_envs, len(pairs))}")
    knows_layouts = "processes" in inspect.signature(envs.evaluate).parameters
    layouts = {str(k): {"processes": k} for k in cli.layouts} if knows_layouts else {"default": {}}
    times = {name: [] for name in layouts}
    reference = None
    print(f"{cli.env}: {len(pairs)} E_eval episodes on {cli.num_envs} sub-envs, torch threads {torch.get_num_threads()}")
    for r in range(cli.repeats):
        for name, kwargs in layouts.items():
            inference[0] = 0.0
            t = time.perf_counter()
            records = envs.evaluate(act, cli.env, pairs, num_envs=cli.num_envs, **kwargs)
            wall = time.perf_counter() - t
            reference = reference or records
            if records != reference:
                sys.exit(f"layout {name} gave other records than layout {next(iter(layouts))}")
            times[name].append((wall, inference[0]))
            steps = sum(rec["length"] for rec in records)
            print(f"round {r + 1}, processes {name}: {wall:.2f} s ({inference[0]:.2f} s inference), {steps} steps", flush=True)
    print("medians:")
    for name, rows in times.items():
        wall, infer = np.median(np.array(rows), axis=0)
        print(f"processes {name}: {wall:.2f} s, inference {infer:.2f} s, env steps and transfers {wall - infer:.2f} s")


if __name__ == "__main__":
    main()
