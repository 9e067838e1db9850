"""Training throughput of a script against the raw throughput of its own vector env, measured in one run.

    python experiments/bench_training.py --script reparam_ppo_walker.py [--steps 20000]
    python experiments/bench_training.py --script reparam_ppo_carracing.py --steps 5000
    python experiments/bench_training.py --torch-threads 2     # other flags go to the script
    python experiments/bench_training.py --script reparam_ppo_carracing.py --steps 5000 --variants "" --bf16 \
        --repeats 2 --eval-seconds                              # fp32 vs bf16, interleaved: A B A B

1. Raw: the script's ``make_env`` in the script's default vector env (sync or async as the script defaults),
   stepped with uniform random actions for ``--steps`` steps (autoreset included), no policy.
2. Training: the script itself for ``--steps`` steps (evaluation switched off except the final one, one test
   episode), in a subprocess; its ``results.json`` holds the time spent per phase (env stepping, policy
   inference, PPO update, curriculum step, evaluation).

Prints both, the ratio, where the training time goes per 1000 steps, and the projected wall time of a 1M-step
run (training time only, and with the scripts' default evaluation every 10k steps measured separately with
``--eval-seconds``, which times one default E_eval evaluation of an untrained agent).

``--variants`` compares sets of script flags (e.g. ``""`` and ``"--bf16"``) in one run: ``--repeats`` rounds,
each variant once per round in the given order, so that a drift of the machine's speed hits all alike; the
table gives each variant's median over the rounds.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402


def load_script(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def raw_throughput(module, steps: int, seed: int = 0) -> float:
    args = module.Args()
    cls = gym.vector.AsyncVectorEnv if args.async_envs else gym.vector.SyncVectorEnv
    vec = cls(
        [module.make_env(args.env_id, None, args.gamma) for _ in range(args.num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    vec.reset(seed=seed)
    rng = np.random.default_rng(seed)
    low, high = vec.single_action_space.low, vec.single_action_space.high
    actions = rng.uniform(low, high, size=(steps // args.num_envs, args.num_envs, *low.shape)).astype(np.float32)
    start = time.perf_counter()
    for a in actions:
        vec.step(a)
    elapsed = time.perf_counter() - start
    vec.close()
    return len(actions) * args.num_envs / elapsed


def train_once(script: Path, steps: int, flags: list[str]) -> tuple[dict, float]:
    """The script for ``steps`` steps with evaluation off (one final eval and one test episode): results, wall."""
    with tempfile.TemporaryDirectory() as runs:
        cmd = [sys.executable, str(script), "--total-timesteps", str(steps), "--eval-freq", str(10**9)]
        cmd += ["--eval-episodes", "1", "--test-episodes", "1", "--runs-dir", runs, "--run-name", "bench", *flags]
        wall = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - wall
        return json.loads((Path(runs) / "bench" / "results.json").read_text()), wall


def eval_seconds(module, flags: list[str]) -> tuple[float, object]:
    """Wall time of one default E_eval evaluation of an untrained agent built with the script's ``flags``."""
    import tyro

    args = tyro.cli(module.Args, args=flags)
    env = gym.make(args.env_id)
    agent = module.envs.script_agent(module, args, env.observation_space, env.action_space).eval()
    env.close()
    t0 = time.perf_counter()
    pairs = module.envs.eval_set(args.env)[: args.eval_episodes]
    module.envs.evaluate_agent(agent, args.env, pairs, num_envs=args.eval_envs, asynchronous=args.async_envs)
    return time.perf_counter() - t0, args


def compare(cli, script: Path, module) -> None:
    variants = [v.split() for v in cli.variants]
    table = {v: {"sps": [], "eval": [], "phases": []} for v in cli.variants}
    for r in range(cli.repeats):
        for name, flags in zip(cli.variants, variants):
            results, _ = train_once(script, cli.steps, flags)
            timers = results["extra"]["timers_s"]
            steps = results["curriculum_curve"][-1][0]
            table[name]["sps"].append(steps / (results["train_time_s"] - timers["eval"]))
            table[name]["phases"].append({k: 1000 * timers[k] / steps for k in ("env", "inference", "update")})
            if cli.eval_seconds:
                table[name]["eval"].append(eval_seconds(module, flags)[0])
            print(f"round {r + 1}, {name or '(defaults)'}: {table[name]['sps'][-1]:.1f} steps/s", flush=True)
    print(f"script: {cli.script}, {cli.steps} steps per training run, {cli.repeats} rounds; medians:")
    w = max(len("(defaults)"), *map(len, cli.variants))
    head = f"{'variant':<{w}} {'steps/s':>8} {'env s/1k':>9} {'infer s/1k':>11} {'update s/1k':>12}"
    print(head + (f" {'E_eval s':>9}" if cli.eval_seconds else ""))
    for name, row in table.items():
        med = lambda xs: float(np.median(xs))  # noqa: E731
        cells = [med(row["sps"])] + [med([p[k] for p in row["phases"]]) for k in ("env", "inference", "update")]
        line = f"{name or '(defaults)':<{w}} {cells[0]:8.1f} {cells[1]:9.3f} {cells[2]:11.3f} {cells[3]:12.3f}"
        print(line + (f" {med(row['eval']):9.1f}" if cli.eval_seconds else ""))


OWN_FLAGS = ("--script", "--steps", "--eval-seconds", "--repeats", "-h", "--help")


def split_variants(argv: list[str]) -> tuple[list[str], list[str] | None]:
    """Take ``--variants A B ...`` out of ``argv``: each following word up to the next flag of this benchmark is one
    variant, even where it starts with a dash (``--variants "" --bf16``), which argparse would read as a flag."""
    if "--variants" not in argv:
        return argv, None
    i = argv.index("--variants")
    j = i + 1
    while j < len(argv) and argv[j].split("=")[0] not in OWN_FLAGS + ("--variants",):
        j += 1
    return argv[:i] + argv[j:], argv[i + 1 : j]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--script", default="reparam_ppo_walker.py")
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--eval-seconds", action="store_true", help="also time one default evaluation (E_eval)")
    parser.add_argument("--variants", nargs="*", help='flag sets to compare, e.g. "" --bf16 (taken out of argv first)')
    parser.add_argument("--repeats", type=int, default=2, help="rounds of --variants (default 2)")
    argv, variants = split_variants(sys.argv[1:])
    cli, script_args = parser.parse_known_args(argv)  # anything else is passed to the script, e.g. --torch-threads 2
    cli.variants = variants
    script = ROOT / cli.script
    module = load_script(script)
    args = module.Args()
    if cli.steps < args.num_envs * args.num_steps:
        parser.error(f"--steps must be at least one update ({args.num_envs * args.num_steps})")

    if cli.variants is not None:
        if not cli.variants or cli.repeats < 1 or script_args:
            parser.error(
                "--variants: name at least one flag set, --repeats must be >= 1, and the script flags go inside the variants"
            )
        return compare(cli, script, module)
    raw = raw_throughput(module, cli.steps)
    results, wall = train_once(script, cli.steps, script_args)
    timers = results["extra"]["timers_s"]
    steps = results["curriculum_curve"][-1][0]
    train = results["train_time_s"] - timers["eval"]
    sps = steps / train
    mode = "async" if args.async_envs else "sync"
    print(f"script: {cli.script} {' '.join(script_args)}  ({args.num_envs} envs x {args.num_steps} steps)")
    print(f"raw uses the script's default ({mode}) vector env; training uses the flags above")
    print(f"raw vector env, random actions: {raw:8.0f} steps/s")
    print(f"training loop (no evaluation):  {sps:8.0f} steps/s  = {sps / raw:.0%} of raw")
    print(f"process wall time for {steps} steps: {wall:.1f} s (imports, env start-up, one eval and one test episode included)")
    print("per 1000 training steps:")
    for k in ("env", "inference", "update", "curriculum"):
        print(f"  {k:<11} {1000 * timers[k] / steps:7.3f} s")
    other = train - sum(timers[k] for k in ("env", "inference", "update", "curriculum"))
    print(f"  {'other':<11} {1000 * other / steps:7.3f} s")
    projected = 1_000_000 / sps
    print(f"projected 1M steps, training only: {projected / 60:.1f} min")
    if cli.eval_seconds:
        one_eval, args = eval_seconds(module, script_args)
        n_evals = 1_000_000 // args.eval_freq
        print(f"one E_eval evaluation ({args.eval_episodes} episodes, untrained agent): {one_eval:.1f} s")
        print(f"projected 1M steps with {n_evals} evaluations: {(projected + n_evals * one_eval) / 60:.1f} min")


if __name__ == "__main__":
    main()
