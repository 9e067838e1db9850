"""Throughput of the benchmark environments against their gymnasium originals, measured in one run.

    python experiments/bench_envs.py [--steps 20000] [--carracing-steps 1000] [--seed 0]

BipedalWalker-v3 is compared with BipedalWalkerTerrain-v0 and CarRacing-v3 with CarRacingObstacles-v0, each at
its default parameters and at the top of the paper's curriculum range. Every variant of an environment steps the
same pre-drawn uniform random actions for the same number of steps (resetting with consecutive seeds whenever an
episode ends), one process, one env; the ratios are computed within the run so the machine's load affects both
sides alike. Each variant is timed ``--repeats`` times, interleaved, and the
best time is kept.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402, F401  (registers the environments)


def steps_per_second(env_id: str, actions: np.ndarray, seed: int, **kwargs) -> float:
    """Steps/s of ``env_id`` over ``actions`` (one env, resets included, env construction excluded)."""
    env = gym.make(env_id, **kwargs)
    env.reset(seed=seed)
    episode = 0
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            episode += 1
            env.reset(seed=seed + episode)
    elapsed = time.perf_counter() - start
    env.close()
    return len(actions) / elapsed


def bench(variants: dict[str, tuple[str, dict]], actions: np.ndarray, seed: int, repeats: int) -> dict[str, float]:
    best = {name: 0.0 for name in variants}
    for _ in range(repeats):
        for name, (env_id, kwargs) in variants.items():
            best[name] = max(best[name], steps_per_second(env_id, actions, seed, **kwargs))
    return best


def report(results: dict[str, float], baseline: str) -> None:
    print(f"{'variant':<52} {'steps/s':>9} {'ratio':>7}")
    for name, sps in results.items():
        print(f"{name:<52} {sps:>9.0f} {sps / results[baseline]:>6.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000, help="BipedalWalker steps per timing")
    parser.add_argument("--carracing-steps", type=int, default=1000, help="CarRacing steps per timing (gymnasium's is slow)")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved timings per variant (best is kept)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.steps <= 0 or args.carracing_steps <= 0 or args.repeats <= 0:
        parser.error("--steps, --carracing-steps and --repeats must be positive")

    rng = np.random.default_rng(args.seed)
    walker_actions = rng.uniform(-1, 1, size=(args.steps, 4)).astype(np.float32)
    walker_max = tuple(float(v) for v in envs.param_space("walker").high)
    results = bench(
        {
            "BipedalWalker-v3 (gymnasium)": ("BipedalWalker-v3", {}),
            "BipedalWalkerTerrain-v0 default": ("BipedalWalkerTerrain-v0", {}),
            f"BipedalWalkerTerrain-v0 max {walker_max}": ("BipedalWalkerTerrain-v0", {"params": walker_max}),
        },
        walker_actions,
        args.seed,
        args.repeats,
    )
    report(results, "BipedalWalker-v3 (gymnasium)")

    car_rng = np.random.default_rng(args.seed)  # steer in [-1, 1], gas and brake in [0, 1]
    car_actions = car_rng.uniform((-1, 0, 0), (1, 1, 1), size=(args.carracing_steps, 3)).astype(np.float32)
    car_max = tuple(float(v) for v in envs.param_space("carracing").high)
    results = bench(
        {
            "CarRacing-v3 (gymnasium)": ("CarRacing-v3", {}),
            "CarRacingObstacles-v0 default": ("CarRacingObstacles-v0", {}),
            f"CarRacingObstacles-v0 max {car_max}": ("CarRacingObstacles-v0", {"params": car_max}),
        },
        car_actions,
        args.seed,
        args.repeats,
    )
    print()
    report(results, "CarRacing-v3 (gymnasium)")


if __name__ == "__main__":
    main()
