"""Watch a trained agent: run the deterministic policy of any training script's checkpoint on chosen parameters.

    python experiments/play.py runs/<run>/best.pt                                  # the env's default psi, 1 episode
    python experiments/play.py runs/<run>/best.pt --params 0.7 0.13 --episodes 3 --seed 5
    python experiments/play.py runs/<run>/best.pt --gif docs/agent.gif             # an animated GIF of the first episode
    python experiments/play.py runs/<run>/best.pt --strip docs/agent.png           # a still strip of 6 frames
    python experiments/play.py runs/<run>/best.pt --render human                   # a window (needs a display)
    python experiments/play.py runs/<run>/last.pt --actions                        # where the policy's actions lie
    python experiments/play.py runs/<run>/last.pt --eval-set --sampled             # E_eval's pairs, the training policy
    python experiments/play.py runs/<run>/last.pt --eval-set --clipped-mean        # the executed action's mean

The checkpoint (``best.pt`` or ``last.pt``) holds the arguments of the run that wrote it; they say which script
built the agent (``exp_name``), for which env and with which settings. Each episode's return and the env's metrics
are printed, one line per episode. The policy is the deterministic one the protocol evaluates (the mean action);
``--sampled`` runs the training policy instead (a sample of the Gaussian, seeded by ``--seed``), so that a policy
whose mean left the box can be told from one that lost what it learned; ``--clipped-mean`` acts with the mean of
the action the env executes, E[clip(a)] for a ~ N(mu, sigma), which is the mean action only where the Gaussian
lies well inside the box (a brake mean below 0 never brakes, its samples do whenever they land above 0).
``--eval-set`` runs E_eval's pairs, one episode at a time: the trainer runs them 4 side by side, and floats summed
in another order can take a car elsewhere, so its returns need not be the run's E_eval.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402

ENV_OF_ID = {env_id: name for name, env_id in envs.ENV_IDS.items()}
METRICS = {
    "walker": ("failure", "distance", "walking_steps", "pits_encountered", "pit_falls"),
    "carracing": ("tiles_visited", "tiles_total", "collisions", "obstacles_encountered", "grass_ratio"),
}


def load_script(name: str):
    """The training script that wrote a checkpoint, from its ``exp_name`` (the repo root or ``baselines/``)."""
    for path in (ROOT / f"{name}.py", ROOT / "baselines" / f"{name}.py"):
        if path.is_file():
            spec = importlib.util.spec_from_file_location(path.stem, path)
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            return module
    raise envs.UsageError(f"the checkpoint was written by {name}.py, which is not in {ROOT} or {ROOT / 'baselines'}")


def load_run(path: str):
    """(agent, env name, the training script's module, its Args, the checkpoint) from a checkpoint of any training
    script; clear errors for a bad or foreign file."""
    if not os.path.isfile(path):
        raise envs.UsageError(f"no checkpoint at {path}")
    ckpt = envs.load_checkpoint(path)
    if not isinstance(ckpt, dict) or "agent" not in ckpt or "args" not in ckpt:
        raise envs.UsageError(f"{path} is not a checkpoint of a training script (it needs 'agent' and 'args')")
    saved = ckpt["args"]
    name = saved.get("env") or ENV_OF_ID.get(saved.get("env_id"))
    if name not in envs.ENV_IDS:
        raise envs.UsageError(f"{path}: unknown environment {saved.get('env_id')!r}")
    module = load_script(saved.get("exp_name", ""))
    known = module.Args.__dataclass_fields__
    fields = {k: v for k, v in envs.saved_args(saved, path, known).items() if k in known}
    if "env" in known:
        fields["env"] = name
    args = module.Args(**fields)
    env = gym.make(envs.ENV_IDS[name])
    agent = envs.script_agent(module, args, env.observation_space, env.action_space)
    env.close()
    try:
        agent.load_state_dict(ckpt["agent"])
    except RuntimeError as e:
        raise envs.UsageError(f"{path}: the weights do not fit {type(agent).__name__}: {str(e).splitlines()[0]}") from None
    return agent.eval(), name, module, args, ckpt


def clipped_mean(mu, sigma, low, high):
    """E[clip(a, low, high)] for a ~ N(mu, sigma), per dimension: low P(a < low) + high P(a > high) plus the
    Gaussian's mass and first moment between them."""
    import torch  # lazily, as the environments do not need it

    alpha, beta = (low - mu) / sigma, (high - mu) / sigma
    cdf_a, cdf_b = torch.special.ndtr(alpha), torch.special.ndtr(beta)
    pdf = lambda t: torch.exp(-0.5 * t**2) / math.sqrt(2 * math.pi)  # noqa: E731
    return low * cdf_a + high * (1 - cdf_b) + mu * (cdf_b - cdf_a) + sigma * (pdf(alpha) - pdf(beta))


POLICIES = {"mean": "", "sampled": ", the sampled training policy", "clipped-mean": ", the clipped action's mean"}


class ActionLog:
    """An agent whose mean actions are kept, as the policy gives them (before the env's clip to the box). It acts
    with ``policy`` (a key of POLICIES): the mean action, a sample of its training policy, or the mean of the
    clipped action (:func:`clipped_mean`)."""

    def __init__(self, agent, policy: str = "mean"):
        self.agent, self.policy, self.actions = agent, policy, []

    def act(self, x, psi):
        action = self.agent.act(x, psi)
        self.actions.append(action.detach().cpu().numpy().copy())
        if self.policy == "sampled":
            return self.agent.get_action_and_value(x, psi)[0]
        if self.policy == "clipped-mean":
            sigma = self.agent.actor_logstd.exp().expand_as(action)
            return clipped_mean(action, sigma, self.agent.act_low, self.agent.act_high)
        return action


def describe_actions(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> str:
    """Per action dimension: the mean, the range and the share of steps outside the box (a Gaussian policy whose
    mean left the box clips to one action at every step)."""
    fmt = lambda v: "(" + ", ".join(f"{x:.2f}" for x in v) + ")"  # noqa: E731
    outside = ((actions < low) | (actions > high)).mean(0)
    return (
        f"actions before the box's clip over {len(actions)} steps, per dimension: mean {fmt(actions.mean(0))}, "
        f"min {fmt(actions.min(0))}, max {fmt(actions.max(0))}, outside the box {fmt(outside)}"
    )


def load_agent(path: str):
    """(agent, env name) from a checkpoint of any training script; clear errors for a bad or foreign file."""
    agent, name, *_ = load_run(path)
    return agent, name


def write_strip(agent, name: str, pair, path: str, n_frames: int, max_steps: int | None) -> tuple[dict, list[int]]:
    """``n_frames`` frames of one episode, evenly spaced from the first to the last, side by side at half size, as
    a PNG. Returns the episode's record and the steps shown."""
    from PIL import Image  # only needed here

    record, frames, _ = envs.protocol.play_episode(agent, name, pair, max_steps=max_steps, render_mode="rgb_array")
    steps = [int(i) for i in np.linspace(0, len(frames) - 1, min(n_frames, len(frames))).round()]
    images = [Image.fromarray(frames[i]) for i in steps]
    w, h = images[0].width // 2, images[0].height // 2
    strip = Image.new("RGB", (w * len(images) + 4 * (len(images) - 1), h), "white")  # 4-pixel white gaps
    for k, image in enumerate(images):
        strip.paste(image.resize((w, h), Image.LANCZOS), (k * (w + 4), 0))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    strip.save(path)
    return record, steps


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="best.pt or last.pt of any training script")
    parser.add_argument("--params", type=float, nargs="+", default=None, help="psi (default: the env's default)")
    parser.add_argument("--seed", type=int, default=0, help="first episode's seed (then +1, ...); --sampled's noise")
    parser.add_argument("--episodes", type=int, default=1, help="number of episodes")
    parser.add_argument("--gif", default=None, help="write the first episode as an animated GIF here")
    parser.add_argument("--strip", default=None, help="write frames of the first episode side by side as a PNG here")
    parser.add_argument("--strip-frames", type=int, default=6, help="frames in the --strip PNG (default 6)")
    parser.add_argument("--render", choices=["none", "human"], default="none", help="human: show a window")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="override the env's time limit (smoke tests)")
    parser.add_argument("--actions", action="store_true", help="also print the mean actions' range and share outside the box")
    parser.add_argument("--sampled", action="store_true", help="act with a sample of the training policy, not its mean")
    parser.add_argument("--clipped-mean", action="store_true", help="act with E[clip(a)] of the policy, not its mean")
    parser.add_argument("--eval-set", action="store_true", help="run E_eval's pairs (psi, seed), not --params")
    cli = parser.parse_args(argv)
    if cli.render != "human":
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # off-screen rendering for the GIF, no display needed
    try:
        if cli.episodes < 1:
            raise envs.UsageError(f"--episodes must be >= 1, got {cli.episodes}")
        if cli.strip_frames < 1:
            raise envs.UsageError(f"--strip-frames must be >= 1, got {cli.strip_frames}")
        if cli.max_episode_steps is not None and cli.max_episode_steps < 1:
            raise envs.UsageError(f"--max-episode-steps must be >= 1, got {cli.max_episode_steps}")
        if cli.sampled and cli.clipped_mean:
            raise envs.UsageError("--sampled and --clipped-mean are two policies: choose one")
        if cli.eval_set and (cli.params is not None or cli.episodes != 1 or cli.seed != 0 and not cli.sampled):
            raise envs.UsageError("--eval-set runs E_eval's own psi and seeds: drop --params, --episodes and --seed")
        if cli.render == "human" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise envs.UsageError("--render human needs a display (DISPLAY is not set); use --gif PATH instead")
        agent, name = load_agent(cli.checkpoint)
        space = envs.param_space(name)
        try:
            psi = space.default if cli.params is None else space.validate(cli.params, what="--params")
        except ValueError as e:
            raise envs.UsageError(str(e)) from None
        pairs = envs.eval_set(name) if cli.eval_set else [(psi, cli.seed + k) for k in range(cli.episodes)]
        if cli.sampled:
            import torch  # lazily, as the environments do not need it

            torch.manual_seed(cli.seed)
        policy = "sampled" if cli.sampled else "clipped-mean" if cli.clipped_mean else "mean"
        logged = ActionLog(agent, policy)
        if cli.render == "human":
            show = {"render_mode": "human", "max_steps": cli.max_episode_steps}
            records = [envs.protocol.play_episode(logged, name, pair, **show)[0] for pair in pairs]
        else:
            records = envs.evaluate_agent(logged, name, pairs, num_envs=1, asynchronous=False, max_steps=cli.max_episode_steps)
        shown = ActionLog(agent, policy)  # for the pictures: their actions stay out of --actions' log
        if cli.gif:
            envs.record_gif(shown, name, pairs[0], cli.gif, max_steps=cli.max_episode_steps)
        if cli.strip:
            _, strip_steps = write_strip(shown, name, pairs[0], cli.strip, cli.strip_frames, cli.max_episode_steps)
    except envs.UsageError as e:
        print(f"play.py: error: {e}", file=sys.stderr)
        return 2
    psi_of = lambda v: f"psi = ({', '.join(f'{n}={x:g}' for n, x in zip(space.names, v))})"  # noqa: E731
    print(f"{name}, {'E_eval' if cli.eval_set else psi_of(psi)}{POLICIES[policy]}")
    for r in records:
        metrics = ", ".join(f"{k} {r[k]:.3g}" if isinstance(r[k], float) else f"{k} {r[k]}" for k in METRICS[name] if k in r)
        where = f"{psi_of(r['params'])}, " if cli.eval_set else ""
        print(f"{where}seed {r['seed']}: return {r['return']:.1f} in {r['length']} steps ({metrics})")
    if len(records) > 1:
        returns = np.array([r["return"] for r in records])
        print(f"mean return {returns.mean():.1f} +- {returns.std():.1f} over {len(records)} episodes")
    if cli.actions:
        env = gym.make(envs.ENV_IDS[name])
        box = env.action_space
        env.close()
        print(describe_actions(np.concatenate(logged.actions), box.low, box.high))
    if cli.gif:
        print(f"gif: {cli.gif}")
    if cli.strip:
        print(f"strip: {cli.strip} (steps {', '.join(map(str, strip_steps))} of seed {pairs[0][1]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
