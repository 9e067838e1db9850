"""How far does one PPO update move the policy, and which term of the loss moves it? One rollout of a
checkpoint, then the training scripts' update applied to copies of the agent, with each loss term alone.

    python experiments/update_probe.py runs/<run>/best.pt
    python experiments/update_probe.py runs/<run>/last.pt --lr 5e-4 1e-4 --terms full value policy --epochs 3

The rollout: --steps env steps of the checkpoint's stochastic policy in one env at psi --params (default: the
env's default), episodes seeded from --seed, a truncation bootstrapped with gamma V(final observation), GAE as
in the scripts. The update: the scripts' (their shared PPO block) with the checkpoint's own settings (epochs,
minibatches, clip, vf_coef, max_grad_norm, advantage normalisation, value clipping; --lr, --epochs, --clip-vloss
override): the clipped surrogate plus vf_coef x the value MSE (or, with --clip-vloss, the larger of it and the
error of the value clipped to within clip of the rollout's), the gradient norm clipped, Adam with the
checkpoint's own state where it has one (a last.pt) and a fresh one otherwise (a best.pt holds the weights only;
a fresh Adam's first steps are about lr per weight, larger than a warm one's). --terms picks the loss:
``full``, ``value`` (vf_coef x the MSE only: it moves the policy only through parameters the actor shares with
the critic) or ``policy`` (the surrogate only). Printed per epoch: the exact KL(old || new) of the Gaussian
policy on the rollout's observations (mean and median over them); after the update, the mean absolute change of
the action mean, the change of log std, and the value error; and, at the first minibatch, the gradient norms of
the two terms on the parameters they share.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from play import load_run  # noqa: E402
from torch.distributions import Normal, kl_divergence  # noqa: E402

import envs  # noqa: E402

TERMS = ("full", "value", "policy")


def rollout(agent, name: str, psi, n_steps: int, seed: int, gamma: float, gae_lambda: float, compute_gae):
    """One env, n_steps of the stochastic policy: the batch of the scripts' update (x, psi, actions, log-probs,
    values, advantages, returns)."""
    env = gym.make(envs.ENV_IDS[name])
    key = envs.OBS_KEYS[name]
    as_batch = lambda o: (torch.as_tensor(o[key])[None], torch.as_tensor(o["params"])[None])  # noqa: E731  (x, psi)
    obs, _ = env.reset(seed=seed, options={"params": psi})
    xs, psis, actions, logprobs, values, rewards, dones = [], [], [], [], [], [], []
    done, next_seed = 0.0, seed + 1
    for _ in range(n_steps):
        x, p = as_batch(obs)
        with torch.no_grad():
            action, logprob, _, value, _ = agent.get_action_and_value(x, p)
        xs.append(x[0]), psis.append(p[0]), actions.append(action[0]), logprobs.append(logprob[0]), values.append(value[0, 0])
        dones.append(done)
        obs, reward, terminated, truncated, _ = env.step(
            np.clip(action[0].numpy(), env.action_space.low, env.action_space.high)
        )
        if truncated and not terminated:  # a time limit is not a terminal state: bootstrap, as the scripts do
            with torch.no_grad():
                reward += gamma * agent.get_value(*as_batch(obs)).item()
        rewards.append(float(reward))
        done = float(terminated or truncated)
        if done:
            obs, _ = env.reset(seed=next_seed, options={"params": psi})
            next_seed += 1
    with torch.no_grad():
        next_value = agent.get_value(*as_batch(obs)).reshape(1, 1)
    env.close()
    col = lambda v: torch.as_tensor(np.array(v), dtype=torch.float32)[:, None]  # noqa: E731  (steps, 1 env)
    values_t = torch.stack(values)[:, None]
    adv, ret = compute_gae(col(rewards), values_t, col(dones), next_value, torch.tensor([done]), gamma, gae_lambda)
    batch = {"x": torch.stack(xs), "psi": torch.stack(psis), "actions": torch.stack(actions)}
    batch.update(logprobs=torch.stack(logprobs), values=values_t.flatten(), advantages=adv.flatten(), returns=ret.flatten())
    return batch, float(np.sum(rewards))


def fmt(values) -> str:
    return "(" + ", ".join(f"{float(v):.3f}" for v in values) + ")"


def policy(agent, batch) -> Normal:
    with torch.no_grad():
        mean = agent.act(batch["x"], batch["psi"])
        return Normal(mean, agent.actor_logstd.expand_as(mean).exp())


def loss_terms(agent, batch, idx, args):
    """The scripts' clipped surrogate and value error (clipped with the run's --clip-vloss) on the minibatch idx."""
    _, newlogprob, _, newvalue, _ = agent.get_action_and_value(batch["x"][idx], batch["psi"][idx], batch["actions"][idx])
    ratio = (newlogprob - batch["logprobs"][idx]).exp()
    adv = batch["advantages"][idx]
    if args.norm_adv:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg_loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)).mean()
    newvalue, returns, values = newvalue.view(-1), batch["returns"][idx], batch["values"][idx]
    v_loss = (newvalue - returns) ** 2
    if args.clip_vloss:  # the scripts' --clip-vloss: the larger of the plain and the clipped error
        v_clipped = values + torch.clamp(newvalue - values, -args.clip_coef, args.clip_coef)
        v_loss = torch.max(v_loss, (v_clipped - returns) ** 2)
    return pg_loss, args.vf_coef * v_loss.mean()


def shared_grad_norms(agent, batch, idx, args) -> tuple[float, float, int]:
    """Gradient norms of the surrogate and of vf_coef x MSE on the parameters both reach (0 of them: separate nets)."""
    params = [p for p in agent.parameters() if p.requires_grad]
    pg_loss, v_term = loss_terms(agent, batch, idx, args)
    g_pg = torch.autograd.grad(pg_loss, params, retain_graph=True, allow_unused=True)
    g_v = torch.autograd.grad(v_term, params, allow_unused=True)
    shared = [(a, b) for a, b in zip(g_pg, g_v) if a is not None and b is not None and a.abs().sum() > 0 and b.abs().sum() > 0]
    norm = lambda gs: float(torch.sqrt(sum((g**2).sum() for g in gs))) if gs else 0.0  # noqa: E731
    return norm([a for a, _ in shared]), norm([b for _, b in shared]), len(shared)


def update(agent, optimizer_state, batch, args, term: str, lr: float, epochs: int, seed: int, on_epoch):
    """The scripts' update with loss `term`, on a copy of agent; on_epoch(epoch, new agent) after each epoch."""
    agent = copy.deepcopy(agent).train()
    optimizer = torch.optim.Adam(agent.parameters(), lr=lr, eps=1e-5)
    if optimizer_state is not None:
        optimizer.load_state_dict(optimizer_state)
        optimizer.param_groups[0]["lr"] = lr
    generator = torch.Generator().manual_seed(seed)
    n = len(batch["x"])
    for epoch in range(epochs):
        for idx in torch.tensor_split(torch.randperm(n, generator=generator), args.num_minibatches):
            pg_loss, v_term = loss_terms(agent, batch, idx, args)
            loss = {"full": pg_loss + v_term, "value": v_term, "policy": pg_loss}[term]
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()
        on_epoch(epoch + 1, agent)
    return agent


def parse_args(argv):
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint", help="best.pt or last.pt of any training script")
    parser.add_argument("--params", type=float, nargs="+", default=None, help="psi of the rollout (default: the env's)")
    parser.add_argument("--steps", type=int, default=None, help="rollout length (default: the run's batch size)")
    parser.add_argument("--seed", type=int, default=0, help="first episode's seed; also torch's and the minibatch order's")
    parser.add_argument("--terms", nargs="+", default=list(TERMS), help=f"loss terms to apply alone: {', '.join(TERMS)}")
    parser.add_argument("--lr", type=float, nargs="+", default=None, help="learning rates (default: the run's initial one)")
    parser.add_argument("--epochs", type=int, default=None, help="epochs of the update (default: the run's)")
    parser.add_argument(
        "--clip-vloss", choices=("run", "on", "off"), default="run", help="the value loss's clipping (default: the run's)"
    )
    return parser.parse_args(argv)


def main(argv=None) -> int:
    cli = parse_args(argv)
    try:
        bad = [t for t in cli.terms if t not in TERMS]
        if bad:
            raise envs.UsageError(f"--terms: unknown {', '.join(bad)} (choose from {', '.join(TERMS)})")
        agent, name, module, args, ckpt = load_run(cli.checkpoint)
        steps = args.batch_size if cli.steps is None else cli.steps
        epochs = args.update_epochs if cli.epochs is None else cli.epochs
        if cli.clip_vloss != "run":
            args.clip_vloss = cli.clip_vloss == "on"
        if steps < args.num_minibatches:
            raise envs.UsageError(f"--steps must be >= the run's {args.num_minibatches} minibatches, got {steps}")
        if epochs < 1 or any(lr < 0 for lr in cli.lr or []):
            raise envs.UsageError("--epochs must be >= 1 and every --lr >= 0")
        space = envs.param_space(name)
        try:
            psi = space.default if cli.params is None else space.validate(cli.params, what="--params")
        except ValueError as e:
            raise envs.UsageError(str(e)) from None
    except envs.UsageError as e:
        print(f"update_probe.py: error: {e}", file=sys.stderr)
        return 2
    torch.manual_seed(cli.seed)
    batch, total = rollout(agent, name, psi, steps, cli.seed, args.gamma, args.gae_lambda, module.compute_gae)
    old = policy(agent, batch)
    optimizer_state = ckpt.get("optimizer")
    first = torch.tensor_split(torch.arange(steps), args.num_minibatches)[0]
    g_pg, g_v, n_shared = shared_grad_norms(agent, batch, first, args)

    def value_err(ag) -> float:
        with torch.no_grad():
            return float((batch["returns"] - ag.get_value(batch["x"], batch["psi"]).flatten()).pow(2).mean().sqrt())

    adam = "from the checkpoint" if optimizer_state else "fresh"
    print(f"{cli.checkpoint}: {name}, psi {fmt(psi)}, {steps} steps (reward {total:.1f})")
    clip = f"value loss clipped at +-{args.clip_coef:g}" if args.clip_vloss else "value loss unclipped"
    print(f"  return mean {batch['returns'].mean():.2f}, value error rms {value_err(agent):.2f}; Adam {adam}; {clip}")
    print(f"  policy: mean |action mean| {fmt(old.loc.abs().mean(0))}, std {fmt(old.scale[0])}")
    print(f"  first minibatch, on the {n_shared} parameter tensors both terms reach: |grad| surrogate {g_pg:.3g}, ", end="")
    print(f"vf_coef x MSE {g_v:.3g}")
    for lr in cli.lr or [args.learning_rate]:
        for term in cli.terms:
            kls = []

            def on_epoch(epoch, new, kls=kls):
                kl = kl_divergence(old, policy(new, batch)).sum(1)
                kls.append(f"{float(kl.mean()):.4f} ({float(kl.median()):.4f})")

            new = update(agent, optimizer_state, batch, args, term, lr, epochs, cli.seed, on_epoch)
            after = policy(new, batch)
            err = value_err(new)
            print(f"  lr {lr:g}, {term}: KL(old || new) mean (median) after each epoch: {', '.join(kls)}")
            print(
                f"    |d action mean| {fmt((after.loc - old.loc).abs().mean(0))}, "
                f"d log std {fmt(after.scale[0].log() - old.scale[0].log())}, value error rms {err:.2f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
