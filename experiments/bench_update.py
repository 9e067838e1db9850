"""How close a script's PPO update runs to what the CPU's matrix kernels can do.

    python experiments/bench_update.py                                   # CarRacing, 1 and 2 threads, 3 rounds
    python experiments/bench_update.py --script reparam_ppo_walker.py --threads 1

Runs the script's own ``ppo_update`` (one epoch of its minibatches, the script's default arguments) on a synthetic
rollout of the script's observation shapes (random uint8 images for CarRacing: a dense kernel's time does not
depend on the pixel values), counts the floating-point operations of one update with torch's ``FlopCounterMode``
(convolutions and matrix products, forward and backward), and reports the achieved rate beside a reference: a
1024 x 1024 x 1024 fp32 matrix product (torch's BLAS) on the same threads. Rounds alternate the thread counts, so
that a drift of the machine's speed hits all alike. The ratio of the two rates is how much faster the update could
get without doing less arithmetic; ``docs/performance.md`` has the numbers.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

import envs  # noqa: E402
from experiments.bench_training import load_script  # noqa: E402


def synthetic_batch(obs_space, action_space, n: int, seed: int = 0):
    """A flattened rollout batch (x, psi, actions, logprobs, advantages, returns, values) of n samples."""
    g = torch.Generator().manual_seed(seed)
    x_space = obs_space["image"] if "image" in obs_space.spaces else obs_space["state"]
    if x_space.dtype == np.uint8:
        x = torch.randint(0, 256, (n, *x_space.shape), dtype=torch.uint8, generator=g)
    else:
        x = torch.randn((n, *x_space.shape), generator=g)
    psi = torch.rand((n, obs_space["params"].shape[0]), generator=g)
    actions = torch.randn((n, action_space.shape[0]), generator=g)
    rest = [torch.randn(n, generator=g) for _ in range(4)]  # logprobs, advantages, returns, values
    return (x, psi, actions, *rest)


def gemm_gflops(threads: int, size: int = 1024, repeats: int = 10) -> float:
    torch.set_num_threads(threads)
    a, b = torch.rand(size, size), torch.rand(size, size)
    for _ in range(3):
        a @ b
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * size**3 * repeats / (time.perf_counter() - start) / 1e9


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--script", default="reparam_ppo_carracing.py")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--updates", type=int, default=3, help="timed one-epoch updates per round and thread count")
    cli = parser.parse_args(argv)
    for name, value in (("threads", min(cli.threads)), ("rounds", cli.rounds), ("updates", cli.updates)):
        if value < 1:
            parser.error(f"--{name} must be >= 1")
    if not (ROOT / cli.script).is_file():
        parser.error(f"--script: no such training script: {cli.script}")

    module = load_script(ROOT / cli.script)
    args = module.Args()
    epochs = args.update_epochs  # the script's; each timed update below is one epoch
    args.batch_size, args.update_epochs = args.num_envs * args.num_steps, 1
    env = gym.make(args.env_id)
    torch.manual_seed(0)
    agent = envs.script_agent(module, args, env.observation_space, env.action_space)  # as the script's main builds it
    env.close()
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)
    batch = synthetic_batch(env.observation_space, env.action_space, args.batch_size)
    with FlopCounterMode(display=False) as counter:
        module.ppo_update(agent, optimizer, batch, args)
    flops = counter.get_total_flops()
    per_update = args.num_minibatches
    print(
        f"{cli.script}: {flops / per_update / 1e9:.4g} GFLOP per minibatch step ({args.batch_size} samples in "
        f"{per_update} minibatches; the script's update of {args.batch_size} env steps is {epochs} epochs of them)"
    )
    print("| round | threads | ms per minibatch step | GFLOPS | GEMM 1024^3 GFLOPS | ratio | update s per 1000 env steps |")
    print("|---|---|---|---|---|---|---|")
    for r in range(cli.rounds):
        for t in cli.threads:
            torch.set_num_threads(t)
            module.ppo_update(agent, optimizer, batch, args)  # warm-up at this thread count
            start = time.perf_counter()
            for _ in range(cli.updates):
                module.ppo_update(agent, optimizer, batch, args)
            step_s = (time.perf_counter() - start) / (cli.updates * per_update)
            rate, ref = flops / per_update / step_s / 1e9, gemm_gflops(t)
            per_1000 = step_s * per_update * epochs * 1000 / args.batch_size
            print(f"| {r + 1} | {t} | {step_s * 1e3:.1f} | {rate:.1f} | {ref:.1f} | {rate / ref:.2f} | {per_1000:.1f} |")


if __name__ == "__main__":
    main()
