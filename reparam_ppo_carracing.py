# Reparam curriculum + PPO on CarRacingObstacles-v0, psi = (kappa, p). See README "From the paper to the code".
import atexit
import os
import random
from dataclasses import dataclass
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.optim as optim
import tyro
from torch.distributions.normal import Normal

import envs


@dataclass
class Args(envs.RunArgs):  # with the run's and the evaluation protocol's arguments
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    torch_threads: int = 2
    """torch CPU threads (docs/performance.md)"""

    # Algorithm specific arguments
    env: Literal["carracing"] = "carracing"
    """the benchmark (this script trains on carracing; the baselines take carracing or walker)"""
    env_id: str = "CarRacingObstacles-v0"
    """the id of the environment"""
    total_timesteps: Optional[int] = None
    """total timesteps of the experiments (default 1M; a resumed run keeps its own unless this is given)"""
    learning_rate: float = 1e-4
    """the learning rate of the optimizer (the paper's 5e-4, table 3, collapses the policy: docs/design.md)"""
    num_envs: int = 4
    """the number of parallel game environments"""
    num_steps: int = 250
    """the number of steps to run in each environment per policy rollout (4 x 250 = the paper's 1000 per update)"""
    async_envs: bool = True
    """if toggled, the envs run in subprocesses (AsyncVectorEnv) instead of in this process"""
    max_episode_steps: Optional[int] = None
    """override the env's time limit (1000); for smoke tests only"""
    anneal_lr: bool = True
    """toggle learning rate annealing for policy and value networks (off: the paper's and SB3's constant rate)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.95
    """the lambda for the general advantage estimation"""
    num_minibatches: int = 16
    """the number of mini-batches (1000 samples / 16 = SB3's batch size 64, rounded)"""
    update_epochs: int = 10
    """the K epochs to update the policy"""
    norm_adv: bool = True
    """toggles advantages normalization (per minibatch)"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient"""
    clip_vloss: bool = False
    """toggles whether or not to use a clipped loss for the value function (SB3 default: off)"""
    ent_coef: float = 0.0
    """coefficient of the entropy"""
    vf_coef: float = 0.5
    """coefficient of the value function"""
    box_coef: float = 0.0
    """coefficient of a penalty on the policy mean beyond the action box by over 2 stds (0: the paper's PPO)"""
    psi_input: Literal["raw", "unit"] = "raw"
    """how psi enters the networks: raw (its own units, the paper's) or unit (u = (psi - psi_min) / (psi_max - psi_min))"""
    max_grad_norm: float = 0.5
    """the maximum norm for the gradient clipping"""
    target_kl: Optional[float] = None
    """the target KL divergence threshold"""
    bf16: bool = False
    """if toggled, the Nature CNN runs in bfloat16 (autocast; weights and optimizer state stay fp32; docs/performance.md)"""

    # Curriculum arguments (paper §4.2 "Curriculum Critic", table 3)
    bound_rule: Literal["paper", "normalized"] = "normalized"
    """the bound step: normalized (in each parameter's [0, 1] coordinates, scaled by the gradient's running RMS:
    docs/design.md; the walker's default) or paper (in raw units, as the paper writes it)"""
    curriculum_lr: Optional[float] = None
    """the curriculum ("critic") learning rate lr (default: paper 2e-4; normalized 0.01, a fraction of the range)"""
    curriculum_lr_ratio: Optional[tuple[float, ...]] = None
    """per-parameter multipliers of the curriculum lr, lr_j = curriculum_lr * ratio_j (default: paper kappa:p =
    1:8; normalized 1:1)"""
    n_critic_samples: int = 200
    """n: rollout observations x_i (and samples psi_i) in the critic objective"""
    beta: float = 0.0
    """beta: weight of the distribution-shift term ||psi_i - psi_i_prev||^2 (1.0 = Reparam-M)"""
    beta_pull: bool = False
    """if toggled, the beta term pulls psi_t back towards the previous bound; the paper's sign continues a move
    (docs/design.md)"""
    bidirectional: bool = False
    """if toggled, the bound also moves down when the gradient is positive (Reparam-A)"""
    curriculum_anneal: float = 1.0
    """alpha_t = 1 + curriculum_anneal * t / T anneals the curriculum lr (the paper does not give alpha_t)"""
    init_bound: Optional[tuple[float, ...]] = None
    """initial upper bound psi_0 (default: the paper's (0.32, 0.051))"""

    # to be filled in runtime
    batch_size: int = 0
    """the batch size (computed in runtime)"""
    num_iterations: int = 0
    """the number of iterations (computed in runtime)"""

    def __post_init__(self):  # the defaults that depend on --bound-rule: a field left at None takes its rule's value
        if self.bound_rule not in RULE_DEFAULTS:  # tyro rejects it on the command line; this is for Args built in Python
            raise envs.UsageError(f"--bound-rule must be one of {sorted(RULE_DEFAULTS)}, got {self.bound_rule!r}")
        for k, v in RULE_DEFAULTS[self.bound_rule].items():
            if getattr(self, k) is None:
                setattr(self, k, v)


# the curriculum lr under each bound rule: the paper's in raw units (table 3), ours in fractions of each range
RULE_DEFAULTS = {
    "paper": {"curriculum_lr": 2e-4, "curriculum_lr_ratio": (1.0, 8.0)},
    "normalized": {"curriculum_lr": 0.01, "curriculum_lr_ratio": (1.0, 1.0)},
}
RMS_DECAY = 0.99  # normalized rule: the running mean of g_u^2 forgets over ~100 updates (100k steps)
MAX_STEP = 0.1  # normalized rule: no update moves a bound by more than a tenth of its range


# === shared block 1: identical in every training script (tests/test_consistency.py) ===
def make_env(env_id, max_episode_steps, gamma):
    def thunk():
        envs.leave_signals_to_parent()  # in an AsyncVectorEnv worker, Ctrl-C and SIGTERM are the trainer's to handle
        env = gym.make(env_id, **({} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}))
        env = envs.DiscountedReturn(gym.wrappers.RecordEpisodeStatistics(env), gamma)
        return envs.EpisodeReplay(env)  # records (seed, psi, actions): a resumed run continues exactly

    return thunk


def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


# === end of shared block 1 ===


class Agent(nn.Module):
    """Multi-input actor-critic (paper §4.1 and Appendix A): a Nature CNN on the image and a small MLP on psi,
    concatenated, then actor and critic heads. psi is a separate input so that V(x, psi) is differentiable in psi.
    The policy is a diagonal Normal, its samples clipped to the action box by the env step (the paper's PPO)."""

    def __init__(self, obs_space, action_space, bf16=False, psi_range=None):
        super().__init__()
        self.bf16 = bf16
        h, w, c = obs_space["image"].shape
        psi_dim, act_dim = obs_space["params"].shape[0], action_space.shape[0]
        self.cnn = nn.Sequential(
            layer_init(nn.Conv2d(c, 32, 8, stride=4)),
            nn.ReLU(),
            layer_init(nn.Conv2d(32, 64, 4, stride=2)),
            nn.ReLU(),
            layer_init(nn.Conv2d(64, 64, 3, stride=1)),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n_flat = self.cnn(torch.zeros(1, c, h, w)).shape[1]  # 64 x 8 x 8 for 96 x 96 images
        self.cnn.append(layer_init(nn.Linear(n_flat, 512)))
        self.cnn.append(nn.ReLU())
        self.psi_mlp = nn.Sequential(layer_init(nn.Linear(psi_dim, 64)), nn.Tanh(), layer_init(nn.Linear(64, 64)), nn.Tanh())
        self.actor_mean = layer_init(nn.Linear(512 + 64, act_dim), std=0.01)
        self.critic = layer_init(nn.Linear(512 + 64, 1), std=1.0)
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))
        for k in ("low", "high"):  # the action box, for box_excess (not in the state_dict: not learned)
            self.register_buffer(f"act_{k}", torch.as_tensor(getattr(action_space, k)), persistent=False)
        # with psi_range = (psi_min, psi_max) the networks see u = (psi - psi_min) / (psi_max - psi_min), else raw psi
        low, high = (None, None) if psi_range is None else (torch.tensor(r, dtype=torch.float32) for r in psi_range)
        self.register_buffer("psi_low", low, persistent=False)  # not in the state_dict: the range is the run's argument
        self.register_buffer("psi_width", None if low is None else high - low, persistent=False)

    def psi_in(self, psi):
        """psi as the networks see it: u in [0, 1] over the curriculum range with a psi_range, else unchanged."""
        return psi if self.psi_low is None else (psi - self.psi_low) / self.psi_width

    def features(self, x, psi):
        """x: uint8 images (N, 96, 96, 3), scaled to [0, 1] here so that the buffer stays uint8. With bf16 the CNN
        runs in bfloat16 (autocast: the CPU's matrix units), its 512 features are cast back to fp32."""
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            image = self.cnn(x.permute(0, 3, 1, 2).float() / 255.0)
        return torch.cat([image.float(), self.psi_mlp(self.psi_in(psi))], 1)

    def get_value(self, x, psi):
        return self.critic(self.features(x, psi))

    def get_action_and_value(self, x, psi, action=None):
        h = self.features(x, psi)
        action_mean = self.actor_mean(h)
        # validate_args=False: the argument checks are 40% of a Normal's cost and the scale is exp(.) > 0 anyway
        action_std = self.actor_logstd.expand_as(action_mean).exp()
        probs = Normal(action_mean, action_std, validate_args=False)
        if action is None:
            action = probs.sample()
        # how far the mean lies more than 2 stds (held fixed) beyond the box: the env step clips samples to the box, so
        # no return holds such a mean back, and there nearly every sample is the same edge action
        beyond = (action_mean - action_mean.clamp(self.act_low, self.act_high)).abs() - 2.0 * action_std.detach()
        box_excess = (beyond.clamp(min=0) ** 2).sum(1)
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(h), box_excess

    def act(self, x, psi):
        """The deterministic policy (mean action) used in evaluation."""
        return self.actor_mean(self.features(x, psi))


# psi = (kappa, p): psi_min = (0.31, 0.05), psi_max = (0.71, 0.13), psi_0 = (0.32, 0.051) (paper §4.1 and table 3;
# envs/params.py). p's range is a fifth of kappa's: in raw units the paper's step moves p 25 times as fast.
# === the curriculum: Reparam (paper §4.2 "Curriculum Critic", Algorithm 1 lines 5-8) ===
def reparam_gradient(value_fn, x, z, psi_t, psi_prev, psi_min, beta):
    """L = 1/n sum_i (V(x_i, psi_i) - beta ||psi_i - psi_i_prev||^2) and g = dL/dpsi_t by autograd.

    psi_i = psi_min + z_i * (psi_t - psi_min) (the reparameterisation: dpsi_i/dpsi_t = z_i), psi_i_prev uses the
    same z_i with the previous bound. Only psi_t is a leaf that requires grad: the value network is not updated.
    """
    psi_t = psi_t.detach().clone().requires_grad_(True)
    psi_i = psi_min + z * (psi_t - psi_min)
    psi_i_prev = psi_min + z * (psi_prev - psi_min)
    L = (value_fn(x, psi_i).squeeze(-1) - beta * ((psi_i - psi_i_prev) ** 2).sum(1)).mean()
    (g,) = torch.autograd.grad(L, psi_t)
    return L.detach(), g


def bound_step(psi_t, g, lr, alpha_t, psi_min, psi_max, bidirectional):
    """psi_t[j] <- psi_t[j] - (lr_j / alpha_t) * eta_j * g_j where g_j < 0 (every j if bidirectional), clipped."""
    eta = (psi_t - psi_min) / (psi_max - psi_min)  # eq. for eta: slow near psi_min, full speed near psi_max
    moved = psi_t - (lr / alpha_t) * eta * g
    new = np.where((g < 0) | bidirectional, moved, psi_t)
    return np.clip(new, psi_min, psi_max)


def normalized_bound_step(psi_t, g_u, v_hat, lr, alpha_t, psi_min, psi_max, bidirectional):
    """The paper's step taken in u = (psi - psi_min) / (psi_max - psi_min) with g_u = dL/du_t in units of its running
    RMS: u[j] <- u[j] - (lr_j / alpha_t) * eta_j * g_u[j] / sqrt(v_hat[j]) where g_u[j] < 0 (every j if bidirectional).

    Neither the units of psi nor the scale of V change the step (docs/design.md); it is capped at MAX_STEP of the range.
    """
    width = psi_max - psi_min
    eta = (psi_t - psi_min) / width  # the paper's eta, already in u
    scaled = np.divide(g_u, np.sqrt(v_hat), out=np.zeros_like(g_u), where=v_hat > 0)
    moved = psi_t - width * np.clip((lr / alpha_t) * eta * scaled, -MAX_STEP, MAX_STEP)
    new = np.where((g_u < 0) | bidirectional, moved, psi_t)
    return np.clip(new, psi_min, psi_max)


class Curriculum:
    """Reparam's moving upper bound psi_t: training episodes draw psi ~ U[psi_min, psi_t]."""

    def __init__(self, args):
        space = envs.param_space(args.env)
        self.names, self.psi_min, self.psi_max = space.names, space.low.copy(), space.high.copy()
        self.psi_t = np.array(space.init_bound if args.init_bound is None else args.init_bound, dtype=np.float64)
        self.psi_prev = self.psi_t.copy()  # the bound before the previous update: delta = 0 at the first update
        self.lr = args.curriculum_lr * np.array(args.curriculum_lr_ratio, dtype=np.float64)
        self.beta, self.bidirectional, self.anneal = args.beta, args.bidirectional, args.curriculum_anneal
        if args.beta_pull:  # L = 1/n sum_i (V + beta delta): descending L then shrinks the move instead of growing it
            self.beta = -args.beta
        self.n = args.n_critic_samples
        self.rng = np.random.default_rng(args.seed)
        self.g = np.zeros_like(self.psi_t)
        self.rule, self.v, self.updates = args.bound_rule, np.zeros_like(self.psi_t), 0  # v: running mean of g_u^2

    def sample(self, k):
        return self.psi_min + self.rng.random((k, len(self.psi_t))) * (self.psi_t - self.psi_min)

    def update(self, agent, b_x, iteration, num_iterations):
        idx = torch.as_tensor(self.rng.choice(len(b_x), size=self.n, replace=False))
        z = torch.as_tensor(self.rng.random((self.n, len(self.psi_t))), dtype=torch.float32, device=b_x.device)
        as_t = lambda a: torch.as_tensor(a, dtype=torch.float32, device=b_x.device)  # noqa: E731
        alpha_t = 1.0 + self.anneal * iteration / num_iterations
        if self.rule == "paper":
            L, g = reparam_gradient(
                agent.get_value, b_x[idx], z, as_t(self.psi_t), as_t(self.psi_prev), as_t(self.psi_min), self.beta
            )
            self.g = self.finite(g)
            new = bound_step(self.psi_t, self.g, self.lr, alpha_t, self.psi_min, self.psi_max, self.bidirectional)
        else:  # the same objective as a function of u_t: psi_i = psi_min + width * (z_i * u_t), delta in u
            width = self.psi_max - self.psi_min
            value_u = lambda x, u: agent.get_value(x, as_t(self.psi_min) + as_t(width) * u)  # noqa: E731
            u_t, u_prev = (self.psi_t - self.psi_min) / width, (self.psi_prev - self.psi_min) / width
            L, g = reparam_gradient(value_u, b_x[idx], z, as_t(u_t), as_t(u_prev), as_t(np.zeros_like(u_t)), self.beta)
            self.g = self.finite(g)  # g_u = width * dL/dpsi_t where beta = 0
            new = normalized_bound_step(
                self.psi_t, self.g, self.v_hat(), self.lr, alpha_t, self.psi_min, self.psi_max, self.bidirectional
            )
        self.psi_prev, self.psi_t = self.psi_t, new
        return {"objective": float(L), "alpha_t": alpha_t}

    @staticmethod
    def finite(g):
        g = g.cpu().numpy().astype(np.float64)
        if not np.all(np.isfinite(g)):
            raise FloatingPointError(f"non-finite curriculum gradient {g}")
        return g

    def v_hat(self):
        """The bias-corrected running mean of g_u^2 (as Adam's second moment), this update's g included."""
        self.updates += 1
        self.v = RMS_DECAY * self.v + (1 - RMS_DECAY) * self.g**2
        return self.v / (1 - RMS_DECAY**self.updates)

    def describe(self):
        """The console progress line's view of the curriculum."""
        return "psi_t (" + ", ".join(f"{n}={v:.4g}" for n, v in zip(self.names, self.psi_t)) + ")"

    def summary(self):
        out = {f"upper_{n}": float(v) for n, v in zip(self.names, self.psi_t)}
        out.update({f"grad_{n}": float(v) for n, v in zip(self.names, self.g)})
        return out

    ARRAYS = ("psi_t", "psi_prev", "g", "v")  # with the rng and the update count, what last.pt keeps

    def state_dict(self):
        return {
            **{k: getattr(self, k).tolist() for k in self.ARRAYS},
            "rng": self.rng.bit_generator.state,
            "updates": self.updates,
        }

    def load_state_dict(self, state):
        state = {"v": [0.0] * len(self.psi_t), "updates": 0, **state}  # an older last.pt (the paper rule) lacks them
        for k in self.ARRAYS:
            setattr(self, k, np.array(state[k], dtype=np.float64))
        self.rng.bit_generator.state, self.updates = state["rng"], state["updates"]


def method_name(args):
    return "reparam-a" if args.bidirectional else "reparam-m" if args.beta > 0 else "reparam"


def curriculum_checks(args, batch_size):
    """(message, ok, value) for the curriculum's arguments; `check_args` reports the first failure."""
    space, ratio = envs.param_space(args.env), args.curriculum_lr_ratio
    if args.init_bound is not None:
        space.validate_in_range(args.init_bound, what="--init-bound")
    return [
        ("--curriculum_lr must be > 0", args.curriculum_lr > 0, args.curriculum_lr),
        ("--beta must be >= 0", args.beta >= 0, args.beta),
        ("--curriculum_anneal must be >= 0", args.curriculum_anneal >= 0, args.curriculum_anneal),
        (f"--n_critic_samples must be in [1, {batch_size}]", 0 < args.n_critic_samples <= batch_size, args.n_critic_samples),
        (f"--curriculum_lr_ratio needs {space.dim} values >= 0", len(ratio) == space.dim and min(ratio) >= 0, ratio),
    ]


# === shared block 2: identical in every training script (tests/test_consistency.py) ===
def compute_gae(rewards, values, dones, next_value, next_done, gamma, gae_lambda):
    """GAE(lambda) advantages and returns of a (num_steps, num_envs) rollout. dones[t] = 1 where obs t began a new
    episode, so nothing flows back across an episode's end; a truncation's bootstrap is already in its reward."""
    advantages = torch.zeros_like(rewards)
    lastgaelam = 0
    for t in reversed(range(len(rewards))):
        if t == len(rewards) - 1:
            nextnonterminal = 1.0 - next_done
            nextvalues = next_value
        else:
            nextnonterminal = 1.0 - dones[t + 1]
            nextvalues = values[t + 1]
        delta = rewards[t] + gamma * nextvalues * nextnonterminal - values[t]
        advantages[t] = lastgaelam = delta + gamma * gae_lambda * nextnonterminal * lastgaelam
    return advantages, advantages + values


def bootstrap_truncations(reward, terminations, truncations, infos, agent, gamma, obs_key, device):
    """r + gamma V(final observation) where a time limit truncated the episode: a truncation is not a terminal state."""
    truncated_only = truncations & ~terminations
    if not truncated_only.any():
        return reward
    final = infos["final_obs"][truncated_only]
    with torch.no_grad():
        fx = torch.as_tensor(np.stack([o[obs_key] for o in final]), device=device)
        fpsi = torch.as_tensor(np.stack([o["params"] for o in final]), device=device)
        reward = reward.astype(np.float64)
        reward[truncated_only] += gamma * agent.get_value(fx, fpsi).flatten().cpu().numpy()
    return reward


def ppo_update(agent, optimizer, batch, args):
    """The PPO update (clipped surrogate, value loss, entropy bonus) of K epochs of minibatches on one flattened batch;
    returns the diagnostics of its last minibatch, the clip fraction over all of them and the critic's explained variance."""
    b_x, b_psi, b_actions, b_logprobs, b_advantages, b_returns, b_values = batch
    clipfracs = []
    for epoch in range(args.update_epochs):
        b_inds = torch.randperm(args.batch_size, device=b_x.device)
        for mb_inds in torch.tensor_split(b_inds, args.num_minibatches):  # 1000 / 16: minibatches of 63 and 62
            mb = (b_x[mb_inds], b_psi[mb_inds], b_actions[mb_inds])
            _, newlogprob, entropy, newvalue, box_excess = agent.get_action_and_value(*mb)
            logratio = newlogprob - b_logprobs[mb_inds]
            ratio = logratio.exp()

            with torch.no_grad():
                # calculate approx_kl http://joschu.net/blog/kl-approx.html
                old_approx_kl = (-logratio).mean()
                approx_kl = ((ratio - 1) - logratio).mean()
                clipfracs += [((ratio - 1.0).abs() > args.clip_coef).float().mean().item()]

            mb_advantages = b_advantages[mb_inds]
            if args.norm_adv:
                mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)

            # Policy loss
            pg_loss1 = -mb_advantages * ratio
            pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
            pg_loss = torch.max(pg_loss1, pg_loss2).mean()

            # Value loss
            newvalue = newvalue.view(-1)
            if args.clip_vloss:
                v_loss_unclipped = (newvalue - b_returns[mb_inds]) ** 2
                v_clipped = b_values[mb_inds] + torch.clamp(newvalue - b_values[mb_inds], -args.clip_coef, args.clip_coef)
                v_loss_clipped = (v_clipped - b_returns[mb_inds]) ** 2
                v_loss = torch.max(v_loss_unclipped, v_loss_clipped).mean()
            else:  # the plain MSE, as SB3 (whose defaults these are); CleanRL halves it
                v_loss = ((newvalue - b_returns[mb_inds]) ** 2).mean()

            entropy_loss = entropy.mean()
            loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef
            box_loss = box_excess.mean()
            if args.box_coef > 0:  # off: the paper's loss, bit for bit
                loss = loss + args.box_coef * box_loss

            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()

        if args.target_kl is not None and approx_kl > args.target_kl:
            break

    if not all(torch.isfinite(v).all() for v in (loss, b_values, *agent.parameters())):
        raise FloatingPointError("non-finite loss, values or weights after the update")
    y_pred, y_true = b_values.cpu().numpy(), b_returns.cpu().numpy()
    var_y = np.var(y_true)
    explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
    losses = {"value_loss": v_loss.item(), "policy_loss": pg_loss.item(), "entropy": entropy_loss.item()}
    losses.update(approx_kl=approx_kl.item(), old_approx_kl=old_approx_kl.item(), clipfrac=np.mean(clipfracs))
    losses.update(box_excess=box_loss.item(), beyond_box=(box_excess > 0).float().mean().item())
    return {**losses, "explained_variance": explained_var}


# === end of shared block 2 ===


# === shared block 3: identical in every baseline; Reparam's main lacks its episode feedback (tests/test_consistency.py) ===
def main(args):
    # run setup (a resumed run continues in its own directory with its own arguments)
    args, ckpt = envs.resume_args(args, Args)
    envs.check_args(args, curriculum_checks)
    obs_key = envs.OBS_KEYS[args.env]  # the observation x ("state" or "image"); psi is obs["params"]
    args.batch_size = int(args.num_envs * args.num_steps)
    args.num_iterations = max(1, args.total_timesteps // args.batch_size)
    run = envs.Run(args, method_name(args), ckpt)  # the run directory, TensorBoard, E_eval, last.pt: not the algorithm

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    # env setup
    vec_cls = gym.vector.AsyncVectorEnv if args.async_envs else gym.vector.SyncVectorEnv
    env_fns = [make_env(args.env_id, args.max_episode_steps, args.gamma) for _ in range(args.num_envs)]
    vec = vec_cls(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    atexit.register(vec.close)  # its workers leave Ctrl-C and SIGTERM to us (make_env): every exit closes them
    assert isinstance(vec.single_action_space, gym.spaces.Box), "only continuous action space is supported"
    x_space, psi_space = vec.single_observation_space[obs_key], vec.single_observation_space["params"]

    agent = Agent(vec.single_observation_space, vec.single_action_space, args.bf16, psi_range=envs.psi_range(args)).to(device)
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)  # fused: ~20% faster steps
    curriculum = Curriculum(args)
    models = {"agent": agent, "optimizer": optimizer, "curriculum": curriculum, "vec": vec}  # what last.pt holds
    act_low, act_high = vec.single_action_space.low, vec.single_action_space.high

    # ALGO Logic: Storage setup
    x_dtype = torch.uint8 if x_space.dtype == np.uint8 else torch.float32  # images stay uint8 in the buffer
    obs_x = torch.zeros((args.num_steps, args.num_envs) + x_space.shape, dtype=x_dtype).to(device)
    obs_psi = torch.zeros((args.num_steps, args.num_envs) + psi_space.shape).to(device)
    actions = torch.zeros((args.num_steps, args.num_envs) + vec.single_action_space.shape).to(device)
    logprobs = torch.zeros((args.num_steps, args.num_envs)).to(device)
    rewards = torch.zeros((args.num_steps, args.num_envs)).to(device)
    dones = torch.zeros((args.num_steps, args.num_envs)).to(device)
    values = torch.zeros((args.num_steps, args.num_envs)).to(device)

    # TRY NOT TO MODIFY: start the game (or rebuild it exactly from the checkpoint)
    global_step, start_iteration = 0, 1
    vec.set_attr("next_params", list(curriculum.sample(args.num_envs)))  # psi of each env's first episode
    next_obs, _ = vec.reset(seed=args.seed)
    queued = curriculum.sample(args.num_envs)  # psi of each env's next episode (taken at its autoreset)
    vec.set_attr("next_params", list(queued))
    if ckpt is not None:
        next_obs = envs.restore_checkpoint(ckpt, **models, device=device)
        global_step, start_iteration, queued = ckpt["global_step"], ckpt["iteration"] + 1, np.array(ckpt["queued"])
    next_done = torch.zeros(args.num_envs).to(device)
    timer = run.start(ckpt, models, device)  # progress (or the checkpoint's), phase timers, stop signals, an owed E_eval

    for iteration in range(start_iteration, args.num_iterations + 1):
        # Annealing the rate if instructed to do so.
        if args.anneal_lr:
            frac = 1.0 - (iteration - 1.0) / args.num_iterations
            optimizer.param_groups[0]["lr"] = frac * args.learning_rate

        for step in range(0, args.num_steps):
            global_step += args.num_envs
            obs_x[step] = torch.as_tensor(next_obs[obs_key], device=device)
            obs_psi[step] = torch.as_tensor(next_obs["params"], device=device)
            dones[step] = next_done

            # ALGO LOGIC: action logic
            timer.lap()
            with torch.no_grad():
                action, logprob, _, value, _ = agent.get_action_and_value(obs_x[step], obs_psi[step])
                values[step] = value.flatten()
            actions[step] = action
            logprobs[step] = logprob
            timer.lap("inference")

            # TRY NOT TO MODIFY: execute the game and log data.
            next_obs, reward, terminations, truncations, infos = vec.step(np.clip(action.cpu().numpy(), act_low, act_high))
            timer.lap("env")
            next_done_np = np.logical_or(terminations, truncations)
            reward = bootstrap_truncations(reward, terminations, truncations, infos, agent, args.gamma, obs_key, device)
            rewards[step] = torch.as_tensor(reward, device=device).view(-1)
            next_done = torch.as_tensor(next_done_np, dtype=torch.float32, device=device)
            if next_done_np.any():
                final_info = infos["final_info"]
                for i in np.flatnonzero(next_done_np):
                    ep_return, ep_length = float(final_info["episode"]["r"][i]), int(final_info["episode"]["l"][i])
                    run.log_episode(global_step, ep_return, ep_length)
                queued[next_done_np] = curriculum.sample(int(next_done_np.sum()))
                vec.set_attr("next_params", list(queued))

        # bootstrap value if not done
        timer.lap()
        with torch.no_grad():
            next_value = agent.get_value(
                torch.as_tensor(next_obs[obs_key], device=device), torch.as_tensor(next_obs["params"], device=device)
            ).reshape(1, -1)
            advantages, returns = compute_gae(rewards, values, dones, next_value, next_done, args.gamma, args.gae_lambda)

        # flatten the batch
        b_x = obs_x.reshape((-1,) + x_space.shape)
        b_psi = obs_psi.reshape((-1,) + psi_space.shape)
        b_logprobs = logprobs.reshape(-1)
        b_actions = actions.reshape((-1,) + vec.single_action_space.shape)
        b_advantages = advantages.reshape(-1)
        b_returns = returns.reshape(-1)
        b_values = values.reshape(-1)

        # Optimizing the policy and value network
        try:
            losses = ppo_update(agent, optimizer, (b_x, b_psi, b_actions, b_logprobs, b_advantages, b_returns, b_values), args)
        except FloatingPointError as e:  # the NaN guard: say which checkpoint holds the last good state
            raise run.failed(e, global_step) from None
        timer.lap("update")

        # CURRICULUM: move the curriculum with this batch, then give the envs' next episodes the new distribution
        cur_log = curriculum.update(agent, b_x, iteration, args.num_iterations)
        queued = curriculum.sample(args.num_envs)
        vec.set_attr("next_params", list(queued))
        run.log_curriculum(global_step, curriculum.summary(), cur_log)
        timer.lap("curriculum")

        # TRY NOT TO MODIFY: record for plotting; E_eval (paper §5: every 10k steps, the best mean's weights are
        # best.pt) and last.pt where due; a stop request ends the run here
        loop = {"queued": queued.tolist()}  # the rollout's state that a resumed run needs
        run.end_iteration(iteration, global_step, losses, optimizer.param_groups[0]["lr"], curriculum, loop)
    vec.close()
    return run.final_test(global_step)  # best.pt on E_test (paper §5), results.json


if __name__ == "__main__":
    envs.run_script(main, tyro.cli(Args), os.path.basename(__file__))
# === end of shared block 3 ===
