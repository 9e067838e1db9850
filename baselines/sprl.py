# SPRL (self-paced deep RL, Klink et al. 2020) + PPO on --env carracing|walker. See README "Baselines".
import atexit
import math
import multiprocessing
import os
import random
import signal
import sys
import time
from dataclasses import asdict, dataclass, replace
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.optim as optim
import tyro
from torch.distributions.normal import Normal
from torch.utils.tensorboard import SummaryWriter

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # `python baselines/x.py`: envs/ is one up
import envs  # noqa: E402


def env_name(args):
    """The benchmark this script trains on (the baselines take it from --env)."""
    return args.env


# the defaults that depend on --env (SPEC §4, paper tables 3-4): each fills the Args field of that name left at None
ENV_DEFAULTS = {
    "carracing": {"env_id": "CarRacingObstacles-v0", "learning_rate": 5e-4, "async_envs": True, "torch_threads": 2},
    "walker": {"env_id": "BipedalWalkerTerrain-v0", "learning_rate": 3e-4, "async_envs": False, "torch_threads": 1},
}


def fill_defaults(args):
    """The defaults that depend on the env: every env-dependent field left at None takes its --env value."""
    if args.env not in ENV_DEFAULTS:  # tyro rejects it on the command line; this is for Args built in Python
        raise UsageError(f"--env must be one of {sorted(ENV_DEFAULTS)}, got {args.env!r}")
    return replace(args, **{k: v for k, v in ENV_DEFAULTS[args.env].items() if getattr(args, k) is None})


@dataclass
class Args:
    env: Literal["carracing", "walker"]
    """the benchmark: carracing (CarRacingObstacles-v0, psi = (kappa, p)) or walker (BipedalWalkerTerrain-v0,
    psi = (f, rho, s)); also required with --resume, where the saved run's env is used"""
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = False
    """if toggled, cuda will be used when available"""
    torch_threads: Optional[int] = None
    """torch CPU threads (default: carracing 2, measured: the Nature-CNN update takes 3.8 s with 2 threads, 8.5 s with 1;
    walker 1, measured: the 64-64 MLP update is no faster with 2, and 19x slower when a core is busy)"""
    capture_video: bool = False
    """if toggled, the first E_eval episode of every evaluation is saved as a GIF under `runs/{run_name}/videos`"""
    runs_dir: str = "runs"
    """directory of the runs (TensorBoard events, checkpoints, results.json)"""
    run_name: Optional[str] = None
    """name of the run directory (default: `{env}__{method}__{seed}__{timestamp}`)"""
    resume: Optional[str] = None
    """continue the run saved in this `last.pt` with its saved arguments (and --total-timesteps where given)"""

    # Algorithm specific arguments
    env_id: Optional[str] = None
    """the id of the environment (default: carracing CarRacingObstacles-v0, walker BipedalWalkerTerrain-v0)"""
    total_timesteps: Optional[int] = None
    """total timesteps of the experiments (default 1M; a resumed run keeps its own unless this is given)"""
    learning_rate: Optional[float] = None
    """the learning rate of the optimizer (default: carracing 5e-4, walker 3e-4; paper tables 3-4)"""
    num_envs: int = 4
    """the number of parallel game environments"""
    num_steps: int = 250
    """the number of steps to run in each environment per policy rollout (4 x 250 = the paper's 1000 per update)"""
    async_envs: Optional[bool] = None
    """True: the envs run in subprocesses (AsyncVectorEnv); False: SyncVectorEnv (default: carracing True, a CarRacing
    step (~0.6 ms of rendering) is worth spreading over the cores; walker False, a walker step (~0.15 ms) is cheaper
    than the inter-process round trip, so SyncVectorEnv is faster there (README: Performance))"""
    max_episode_steps: Optional[int] = None
    """override the env's time limit (carracing 1000, walker 1600); for smoke tests only"""
    anneal_lr: bool = False
    """toggle learning rate annealing for policy and value networks (off: SB3's constant rate)"""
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
    max_grad_norm: float = 0.5
    """the maximum norm for the gradient clipping"""
    target_kl: Optional[float] = None
    """the target KL divergence threshold"""

    # Curriculum arguments (SPRL, Klink et al. 2020: SPEC §5; TeachMyAgent's tuned values)
    kl_eps: float = 0.1
    """epsilon: the trust region KL(p_old || p_new) <= epsilon of every distribution update"""
    zeta: float = 0.25
    """zeta: after the offset, alpha = zeta * max(mean return, 0) / KL(p || target)"""
    alpha_offset: int = 10
    """alpha = 0 (no pull towards the target) for this many distribution updates"""
    update_offset: int = 5
    """PPO updates before the first distribution update (SPDL's offset: the critic is untrained at first)"""
    min_episodes: int = 4
    """a distribution update waits (p and the collected episodes are kept) until this many episodes have finished"""
    init_std: float = 0.05
    """initial sigma of every parameter, normalised to [0, 1] (the mean starts at psi_min, the easy corner)"""
    std_lower_bound: float = 0.02
    """sigma never drops below this (normalised units): the distribution cannot collapse"""
    target_mean: float = 0.5
    """mean of the target N(target_mean, target_std^2) of every normalised parameter"""
    target_std: float = 0.25
    """std of the target (0.5, 0.25: a Gaussian approximation of the uniform E_test distribution)"""

    # Evaluation and bookkeeping
    eval_freq: int = 10_000
    """evaluate on E_eval every this many steps (and at the end)"""
    eval_episodes: int = 10
    """the number of E_eval pairs per evaluation (the first k of envs.eval_set)"""
    test_episodes: int = 500
    """the number of E_test pairs of the final test of best.pt (the first k of envs.test_set)"""
    eval_envs: int = 4
    """the number of parallel envs in evaluation and test"""
    checkpoint_freq: int = 10
    """write last.pt every this many updates"""

    # to be filled in runtime
    batch_size: int = 0
    """the batch size (computed in runtime)"""
    num_iterations: int = 0
    """the number of iterations (computed in runtime)"""


# === shared block 1: identical in every training script (tests/test_consistency.py) ===
class UsageError(Exception):
    """Bad arguments or an unreadable checkpoint: reported as one line, exit code 2."""


def check_args(args):
    """Reject impossible settings with one clear line instead of a traceback deep in the loop."""
    name, batch_size = env_name(args), args.num_envs * args.num_steps
    n_eval, n_test = len(envs.eval_set(name)), len(envs.test_set(name))
    positive = ["num_envs", "num_steps", "num_minibatches", "update_epochs", "learning_rate", "clip_coef", "max_grad_norm"]
    positive += ["eval_freq", "eval_episodes", "test_episodes", "eval_envs", "checkpoint_freq"]
    checks = [(f"--{n} must be > 0", getattr(args, n) > 0, getattr(args, n)) for n in [*positive, "torch_threads"]]
    checks += [(f"--{n} must be in (0, 1]", 0 < getattr(args, n) <= 1, getattr(args, n)) for n in ["gamma", "gae_lambda"]]
    checks += [(f"--{n} must be >= 0", getattr(args, n) >= 0, getattr(args, n)) for n in ["ent_coef", "vf_coef"]]
    limit, total = args.max_episode_steps, args.total_timesteps
    checks += [
        ("--total-timesteps must be > 0", total is None or total > 0, total),  # None: 1M, or a resumed run's own
        (  # advantage normalisation takes a std over the minibatch: one sample would give NaN
            f"--num-minibatches must be <= {batch_size // 2} (batch size {batch_size}: minibatches of >= 2 samples)",
            2 * args.num_minibatches <= batch_size,
            args.num_minibatches,
        ),
        ("--max-episode-steps must be > 0", limit is None or limit > 0, limit),
        (f"--eval-episodes must be <= {n_eval}", args.eval_episodes <= n_eval, args.eval_episodes),
        (f"--test-episodes must be <= {n_test}", args.test_episodes <= n_test, args.test_episodes),
    ]
    try:  # the curriculum's checks; a parameter space's own message names the parameter and its range
        checks += curriculum_checks(args, batch_size)
    except ValueError as e:
        raise UsageError(str(e)) from None
    for message, ok, value in checks:
        if not ok:
            raise UsageError(f"{message.replace('_', '-')}, got {value}")


def make_env(env_id, max_episode_steps, gamma):
    def thunk():
        if multiprocessing.parent_process() is not None:  # an AsyncVectorEnv worker: Ctrl-C is the trainer's to handle
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        env = gym.make(env_id, **({} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}))
        env = envs.DiscountedReturn(gym.wrappers.RecordEpisodeStatistics(env), gamma)
        return envs.EpisodeReplay(env)  # records (seed, psi, actions): a resumed run continues exactly

    return thunk


def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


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


# === end of shared block 1 ===


class MLPAgent(nn.Module):
    """MLP actor-critic on concat(x, psi); psi is a separate input so that V(x, psi) is differentiable in psi."""

    def __init__(self, obs_space, action_space):
        super().__init__()
        in_dim, act_dim = obs_space["state"].shape[0] + obs_space["params"].shape[0], action_space.shape[0]
        self.critic = nn.Sequential(
            layer_init(nn.Linear(in_dim, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(in_dim, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, act_dim), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x, psi):
        return self.critic(torch.cat([x, psi], 1))

    def get_action_and_value(self, x, psi, action=None):
        h = torch.cat([x, psi], 1)
        action_mean = self.actor_mean(h)
        # validate_args=False: the argument checks are 40% of a Normal's cost and the scale is exp(.) > 0 anyway
        probs = Normal(action_mean, self.actor_logstd.expand_as(action_mean).exp(), validate_args=False)
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(h)

    def act(self, x, psi):
        """The deterministic policy (mean action) used in evaluation."""
        return self.actor_mean(torch.cat([x, psi], 1))


class CNNAgent(nn.Module):
    """Multi-input actor-critic (paper §4.1 and Appendix A): a Nature CNN on the image and a small MLP on psi,
    concatenated, then actor and critic heads. psi is a separate input so that V(x, psi) is differentiable in psi."""

    def __init__(self, obs_space, action_space):
        super().__init__()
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

    def features(self, x, psi):
        """x: uint8 images (N, 96, 96, 3), scaled to [0, 1] here so that the buffer stays uint8."""
        return torch.cat([self.cnn(x.permute(0, 3, 1, 2).float() / 255.0), self.psi_mlp(psi)], 1)

    def get_value(self, x, psi):
        return self.critic(self.features(x, psi))

    def get_action_and_value(self, x, psi, action=None):
        h = self.features(x, psi)
        action_mean = self.actor_mean(h)
        # validate_args=False: the argument checks are 40% of a Normal's cost and the scale is exp(.) > 0 anyway
        probs = Normal(action_mean, self.actor_logstd.expand_as(action_mean).exp(), validate_args=False)
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(h)

    def act(self, x, psi):
        """The deterministic policy (mean action) used in evaluation."""
        return self.actor_mean(self.features(x, psi))


def make_agent(args, obs_space, action_space):
    """The walker's MLP or CarRacing's multi-input CNN, as in reparam_ppo_walker.py / reparam_ppo_carracing.py."""
    return (CNNAgent if args.env == "carracing" else MLPAgent)(obs_space, action_space)


# === the curriculum: SPRL (Klink et al. 2020, self-paced deep RL in its SPDL form; SPEC §5) ===
def method_name(args):
    return "sprl"


def curriculum_checks(args, batch_size):
    """(message, ok, value) for the curriculum's arguments; `check_args` reports the first failure."""
    return [
        ("--kl_eps must be > 0", args.kl_eps > 0, args.kl_eps),
        ("--zeta must be >= 0", args.zeta >= 0, args.zeta),
        ("--alpha_offset must be >= 0", args.alpha_offset >= 0, args.alpha_offset),
        ("--update_offset must be >= 0", args.update_offset >= 0, args.update_offset),
        ("--min_episodes must be > 0", args.min_episodes > 0, args.min_episodes),
        ("--std_lower_bound must be > 0", args.std_lower_bound > 0, args.std_lower_bound),
        ("--init_std must be >= --std-lower-bound", args.init_std >= args.std_lower_bound, args.init_std),
        ("--target_std must be > 0", args.target_std > 0, args.target_std),
    ]


def f64(a):
    return torch.as_tensor(a, dtype=torch.float64)


def gauss_log_prob(c, mu, log_std):
    """log N(c | mu, diag(sigma^2)) of every row of c, sigma = exp(log_std)."""
    return (-0.5 * ((c - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def gauss_kl(mu0, log_std0, mu1, log_std1):
    """KL(N0 || N1) of diagonal Gaussians in closed form: sum_j log(s1/s0) + (s0^2 + (mu0 - mu1)^2) / (2 s1^2) - 1/2."""
    return (log_std1 - log_std0 + ((2 * log_std0).exp() + (mu0 - mu1) ** 2) / (2 * (2 * log_std1).exp()) - 0.5).sum(-1)


def box_log_prob(c, mu, log_std):
    """log q(c) of the sampler: N(mu, diag sigma^2) truncated to [0, 1]^d (rejection sampling), i.e. the Gaussian's
    log-density minus log P(N in [0, 1]^d) = sum_j log(Phi((1 - mu_j) / sigma_j) - Phi(-mu_j / sigma_j))."""
    sigma = log_std.exp()
    mass = (torch.special.ndtr((1 - mu) / sigma) - torch.special.ndtr(-mu / sigma)).clamp(min=1e-300)
    return gauss_log_prob(c, mu, log_std) - mass.log().sum(-1)


def sprl_objective(mu, log_std, c, v, logp_behaviour, alpha, target):
    """The objective of SPDL's context update (Klink et al. 2020), importance-sampled over the N episodes since the
    last update: J = 1/N sum_i q_new(c_i) / q_b(c_i) (V_i - mean(V)) - alpha KL(p_new || target).

    Two deliberate deviations from SPDL's code (docs/design.md). The ratio's denominator q_b is the density that
    actually drew episode i (an episode can start before the previous update), and both densities are the sampler's
    truncated ones. And V_i - mean(V) is a control variate: E_b[q_new / q_b] = 1, so it leaves the estimate unbiased,
    but it makes J invariant to a constant shift of V. Without it a critic that is still negative everywhere (early
    training) is maximised by moving density away from the sampled episodes, out of [0, 1]^d.
    """
    ratio = torch.exp(box_log_prob(c, mu, log_std) - logp_behaviour)
    return (ratio * (v - v.mean())).mean() - alpha * gauss_kl(mu, log_std, *target)


def sprl_step(mu, log_std, c, v, logp_behaviour, alpha, target, eps, std_lower_bound, backtracks=10):
    """One distribution update: maximise J (sprl_objective) s.t. KL(p_old || p_new) <= eps and sigma >= the bound.

    A natural-gradient trust-region step (TRPO style, as SPDL's original code): for theta = (mu, log sigma) the Fisher
    matrix of KL(p_old || p_theta) at p_old is diag(1 / sigma^2, 2), so the step F^-1 g sqrt(2 eps / g^T F^-1 g) of
    the quadratic model needs no conjugate gradient. A backtracking line search halves it until the closed-form KL is
    <= eps and J improved; otherwise p_old is kept. The mean is projected into [0, 1]^d and sigma onto its bound
    (both only shrink the step, so the KL bound holds). float64 tensors in; returns (mu, log_std, kl_step, gain).
    """
    d = len(mu)
    objective = lambda th: sprl_objective(th[:d], th[d:], c, v, logp_behaviour, alpha, target)  # noqa: E731
    theta = torch.cat([mu, log_std]).requires_grad_(True)
    j_old = objective(theta)
    (g,) = torch.autograd.grad(j_old, theta)
    j_old = j_old.detach()
    nat = torch.cat([(2 * log_std).exp(), torch.full_like(log_std, 0.5)]) * g  # F^-1 g
    step = nat * torch.sqrt(2 * eps / (g @ nat).clamp(min=1e-300))
    for _ in range(backtracks):
        new = theta.detach() + step
        new[:d] = new[:d].clamp(0, 1)  # the mean stays in the box (outside it the sampler mostly clips); KL only drops
        new[d:] = new[d:].clamp(min=math.log(std_lower_bound))  # the std lower bound
        kl, gain = float(gauss_kl(mu, log_std, new[:d], new[d:])), float(objective(new) - j_old)
        if kl <= eps and gain > 0:  # both (SPDL's code accepts a worse J when the KL holds)
            return new[:d], new[d:], kl, gain
        step = step / 2
    return mu, log_std, 0.0, 0.0  # no feasible improvement: keep p_old


class Curriculum:
    """SPRL: training episodes draw c ~ p = N(mu, diag sigma^2) over the normalised parameters
    c = (psi - psi_min) / (psi_max - psi_min) in [0, 1]^d; p moves towards the target as the value allows."""

    max_episodes = 1000  # the newest episodes kept for one update (SPDL's buffer size)

    def __init__(self, args):
        space = envs.param_space(env_name(args))
        self.names, self.psi_min, self.psi_max = space.names, space.low.copy(), space.high.copy()
        self.mu = np.zeros(space.dim)  # the easy corner psi_min
        self.log_std = np.full(space.dim, math.log(args.init_std))
        self.target = (np.full(space.dim, args.target_mean), np.full(space.dim, math.log(args.target_std)))
        self.eps, self.zeta, self.std_lower_bound = args.kl_eps, args.zeta, args.std_lower_bound
        self.alpha_offset, self.update_offset, self.min_episodes = args.alpha_offset, args.update_offset, args.min_episodes
        self.rng = np.random.default_rng(args.seed)
        self.episodes = []  # (psi, discounted return, x0, behaviour (mu, log_std)) since the last distribution update
        self.drawn_by = {}  # psi (as float32 bytes: the env reports psi in float32) -> the [(mu, log_std)] that drew it
        self.n_updates, self.alpha = 0, 0.0

    def normalise(self, psi):
        return (psi - self.psi_min) / (self.psi_max - self.psi_min)

    def kl_to_target(self):
        return float(gauss_kl(f64(self.mu), f64(self.log_std), *map(f64, self.target)))

    def sample(self, k):
        draw = lambda n: self.mu + np.exp(self.log_std) * self.rng.standard_normal((n, len(self.mu)))  # noqa: E731
        c = draw(k)
        for _ in range(99):  # rejection sampling in [0, 1]^d: at most 100 draws per sample, then clipping
            outside = ((c < 0) | (c > 1)).any(1)
            if not outside.any():
                break
            c[outside] = draw(int(outside.sum()))
        psi = np.clip(self.psi_min + np.clip(c, 0, 1) * (self.psi_max - self.psi_min), self.psi_min, self.psi_max)
        for row in psi:  # the importance ratio needs the density each episode was drawn from
            self.drawn_by.setdefault(row.astype(np.float32).tobytes(), []).append((self.mu.copy(), self.log_std.copy()))
        for key in list(self.drawn_by)[: -self.max_episodes]:  # draws never started (the queue was redrawn) go
            del self.drawn_by[key]
        return psi

    def record_episode(self, psi, episodic_return, discounted_return, x0):
        key = np.asarray(psi, dtype=np.float32).tobytes()
        if not self.drawn_by.get(key):
            raise RuntimeError(f"SPRL: an episode with psi {psi} that this curriculum did not draw")
        behaviour = self.drawn_by[key].pop(0)  # equal psi (clipped draws): the oldest draw
        if not self.drawn_by[key]:
            del self.drawn_by[key]
        psi = np.array(psi, dtype=np.float64)
        self.episodes.append((psi, float(discounted_return), np.array(x0), behaviour))
        del self.episodes[: -self.max_episodes]

    def update(self, agent, b_x, b_psi, iteration, num_iterations):
        log = {"updated": 0.0, "n_episodes": float(len(self.episodes)), "alpha": self.alpha, "kl_step": 0.0, "gain": 0.0}
        if self.episodes:  # the share of episodes at exactly psi_min: where rejection sampling had to clip everything
            log["at_psi_min"] = float(np.mean([np.all(e[0] == self.psi_min) for e in self.episodes]))
        if iteration <= self.update_offset or len(self.episodes) < self.min_episodes:
            return log  # too early or too few episodes: keep p, keep collecting
        psi = np.stack([e[0] for e in self.episodes])
        returns = np.array([e[1] for e in self.episodes])  # discounted: on the scale of V
        x0 = torch.as_tensor(np.stack([e[2] for e in self.episodes]), dtype=b_x.dtype, device=b_x.device)
        with torch.no_grad():  # V(x0_i, c_i): the current critic at each episode's initial observation
            v = agent.get_value(x0, torch.as_tensor(psi, dtype=torch.float32, device=b_x.device)).flatten()
        v = v.double().cpu()
        if not torch.isfinite(v).all():
            raise FloatingPointError(f"non-finite value estimates in the SPRL update at iteration {iteration}")
        # SPDL's alpha schedule: 0 for the first alpha_offset updates, then alpha KL(p || target) = zeta x the mean
        # discounted return, capped at 1e5 as SPDL; a negative mean return gives alpha = 0 (no target pull)
        if self.n_updates >= self.alpha_offset:
            self.alpha = min(self.zeta * max(float(returns.mean()), 0.0) / max(self.kl_to_target(), 1e-10), 1e5)
        c = f64(self.normalise(psi))
        logp_b = torch.stack([box_log_prob(c[i], f64(e[3][0]), f64(e[3][1])) for i, e in enumerate(self.episodes)])
        old, target = (f64(self.mu), f64(self.log_std)), tuple(map(f64, self.target))
        mu, log_std, kl, gain = sprl_step(*old, c, v, logp_b, self.alpha, target, self.eps, self.std_lower_bound)
        self.mu, self.log_std = mu.numpy().copy(), log_std.numpy().copy()
        if not (np.all(np.isfinite(self.mu)) and np.all(np.isfinite(self.log_std))):
            raise FloatingPointError(f"non-finite SPRL distribution mu={self.mu}, log_std={self.log_std}")
        self.n_updates += 1
        self.episodes = []
        return {**log, "updated": 1.0, "alpha": self.alpha, "kl_step": kl, "gain": gain}

    def describe(self):
        """The console progress line's view of the curriculum."""
        s = self.summary()
        dist = ", ".join(f"{n}={s[f'mu_{n}']:.4g}+-{s[f'sigma_{n}']:.2g}" for n in self.names)
        return f"N({dist}), alpha {self.alpha:.3g}"

    def summary(self):
        """mu and sigma in the env's units (the normalised distribution times the range), KL(p || target), alpha."""
        width = self.psi_max - self.psi_min
        out = {f"mu_{n}": float(v) for n, v in zip(self.names, self.psi_min + self.mu * width)}
        out.update({f"sigma_{n}": float(v) for n, v in zip(self.names, np.exp(self.log_std) * width)})
        return {**out, "kl_to_target": self.kl_to_target(), "alpha": float(self.alpha)}

    def state_dict(self):
        return {
            "mu": self.mu.tolist(),
            "log_std": self.log_std.tolist(),
            "n_updates": self.n_updates,
            "alpha": self.alpha,
            "episodes": [(p.copy(), r, x.copy(), (b[0].copy(), b[1].copy())) for p, r, x, b in self.episodes],
            "drawn_by": [(k, [(m.copy(), s.copy()) for m, s in v]) for k, v in self.drawn_by.items()],
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state):
        self.mu, self.log_std = np.array(state["mu"], dtype=np.float64), np.array(state["log_std"], dtype=np.float64)
        self.n_updates, self.alpha = state["n_updates"], state["alpha"]
        self.episodes = [(np.array(p), r, np.array(x), (np.array(b[0]), np.array(b[1]))) for p, r, x, b in state["episodes"]]
        self.drawn_by = {k: [(np.array(m), np.array(s)) for m, s in v] for k, v in state["drawn_by"]}
        self.rng.bit_generator.state = state["rng"]


# === shared block 2: identical in every training script (tests/test_consistency.py) ===
def stop_on_ctrl_c():
    """First Ctrl-C: finish the current update, write last.pt, stop. A second one stops at once."""
    requested = []

    def handler(signum, frame):
        if requested:
            raise KeyboardInterrupt
        requested.append(signum)
        print("\nCtrl-C: finishing this update to write last.pt (press again to stop at once)", file=sys.stderr, flush=True)

    signal.signal(signal.SIGINT, handler)
    return requested


def save_atomic(obj, path):
    """torch.save to a temp file in the same directory, then rename: a crash never leaves a half-written file."""
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path):
    try:
        return torch.load(path, map_location="cpu", weights_only=False)  # our own file: it holds RNG states and args
    except Exception as e:  # a truncated or foreign file: say which and why, not a pickle traceback
        raise UsageError(f"cannot read checkpoint {path}: {type(e).__name__}: {e}") from None


def checkpoint_note(run_dir):
    """What a run stopped by an error can continue from, for its error message."""
    path = os.path.join(run_dir, "last.pt")
    if not os.path.exists(path):
        return f"no checkpoint was written yet (last.pt comes every --checkpoint-freq updates) in {run_dir}"
    return f"the last good checkpoint is {path} (step {load_checkpoint(path)['global_step']})"


def policy(agent, device, obs_key):
    """The deterministic policy obs -> actions (mean action), for evaluation."""

    def act(obs):
        with torch.no_grad():
            x, psi = torch.as_tensor(obs[obs_key], device=device), torch.as_tensor(obs["params"], device=device)
            return agent.act(x, psi).cpu().numpy()

    return act


def evaluate_policy(agent, device, pairs, args):
    name = env_name(args)
    act = policy(agent, device, envs.OBS_KEYS[name])
    return envs.evaluate(
        act, name, pairs, num_envs=args.eval_envs, asynchronous=args.async_envs, max_steps=args.max_episode_steps
    )


def record_video(agent, device, pair, args, path, max_frames=300):
    """One deterministic episode on (psi, seed), rendered to an animated GIF (every k-th frame, <= max_frames)."""
    from PIL import Image  # only needed here

    env = gym.make(
        args.env_id,
        render_mode="rgb_array",
        **({} if args.max_episode_steps is None else {"max_episode_steps": args.max_episode_steps}),
    )
    act, (psi, seed) = policy(agent, device, envs.OBS_KEYS[env_name(args)]), pair
    obs, _ = env.reset(seed=int(seed), options={"params": psi})
    frames, done = [env.render()], False
    while not done:
        batch = {k: v[None] for k, v in obs.items()}
        obs, _, terminated, truncated, _ = env.step(np.clip(act(batch)[0], env.action_space.low, env.action_space.high))
        frames.append(env.render())
        done = terminated or truncated
    env.close()
    every = math.ceil(len(frames) / max_frames)
    images = [Image.fromarray(f) for f in frames[::every]]
    os.makedirs(os.path.dirname(path), exist_ok=True)
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=int(1000 * every / env.metadata["render_fps"]), loop=0
    )


def main(args):
    # run setup (a resumed run continues in its own directory with its own arguments)
    ckpt = None
    if args.resume is not None:
        ckpt = load_checkpoint(args.resume)
        runs_dir, run_name = os.path.split(os.path.dirname(os.path.abspath(args.resume)))  # wherever the run now lies
        overrides = {"resume": args.resume, "runs_dir": runs_dir, "run_name": run_name}
        if args.total_timesteps is not None:  # given with --resume: the run is extended (or shortened)
            overrides["total_timesteps"] = args.total_timesteps
        args = Args(**{**ckpt["args"], **overrides})
    args = fill_defaults(args)
    if args.total_timesteps is None:
        args.total_timesteps = 1_000_000  # the paper's 1M steps per run
    check_args(args)
    name = env_name(args)
    obs_key = envs.OBS_KEYS[name]  # the observation x ("state" or "image"); psi is obs["params"]
    args.batch_size = int(args.num_envs * args.num_steps)
    args.num_iterations = max(1, args.total_timesteps // args.batch_size)
    if args.run_name is None:
        args.run_name = f"{name}__{method_name(args)}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join(args.runs_dir, args.run_name)
    os.makedirs(run_dir, exist_ok=True)
    writer = SummaryWriter(run_dir)
    atexit.register(writer.close)  # every exit, an error's included, flushes the TensorBoard events
    if ckpt is None:
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()))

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
    assert isinstance(vec.single_action_space, gym.spaces.Box), "only continuous action space is supported"
    x_space, psi_space = vec.single_observation_space[obs_key], vec.single_observation_space["params"]

    agent = make_agent(args, vec.single_observation_space, vec.single_action_space).to(device)
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)  # fused: ~20% faster steps
    curriculum = Curriculum(args)
    eval_pairs = envs.eval_set(name)[: args.eval_episodes]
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
    global_step, start_iteration, progress = 0, 1, {"eval_curve": [], "curriculum_curve": [], "best": None, "train_time": 0.0}
    vec.set_attr("next_params", list(curriculum.sample(args.num_envs)))  # psi of each env's first episode
    next_obs, _ = vec.reset(seed=args.seed)
    queued = curriculum.sample(args.num_envs)  # psi of each env's next episode (taken at its autoreset)
    vec.set_attr("next_params", list(queued))
    if ckpt is not None:
        agent.load_state_dict(ckpt["agent"])
        optimizer.load_state_dict(ckpt["optimizer"])
        curriculum.load_state_dict(ckpt["curriculum"])
        global_step, start_iteration, progress = ckpt["global_step"], ckpt["iteration"] + 1, ckpt["progress"]
        random.setstate(ckpt["rng"]["python"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        if device.type == "cuda" and ckpt["rng"]["cuda"]:
            torch.cuda.set_rng_state_all(ckpt["rng"]["cuda"])
        for i, record in enumerate(ckpt["env_records"]):
            next_obs, _ = vec.reset(options={"reset_mask": np.arange(args.num_envs) == i, "replay": record})
        queued = np.array(ckpt["queued"])
        vec.set_attr("next_params", list(queued))
        print(f"resumed {args.resume} at step {global_step}", flush=True)
    episode_x0 = [next_obs[obs_key][i].copy() for i in range(args.num_envs)] if ckpt is None else ckpt["episode_x0"]
    next_done = torch.zeros(args.num_envs).to(device)
    timers = dict.fromkeys(["env", "inference", "update", "curriculum", "eval"], 0.0)
    start_time, start_step, last_print, train_time_before = time.time(), global_step, 0.0, progress["train_time"]
    stop_requested = stop_on_ctrl_c()

    def checkpoint(name, iteration):
        state = {
            "agent": agent.state_dict(),
            "optimizer": optimizer.state_dict(),
            "curriculum": curriculum.state_dict(),
            "global_step": global_step,
            "iteration": iteration,
            "rng": {"python": random.getstate(), "torch": torch.get_rng_state(), "cuda": torch.cuda.get_rng_state_all()},
            "args": asdict(args),
            "progress": progress,
            "env_records": vec.get_attr("record"),
            "queued": queued.tolist(),
            "episode_x0": episode_x0,
        }
        save_atomic(state, os.path.join(run_dir, name))

    def run_eval():
        t0 = time.time()
        records = evaluate_policy(agent, device, eval_pairs, args)
        if args.capture_video:
            record_video(agent, device, eval_pairs[0], args, os.path.join(run_dir, "videos", f"eval_{global_step}.gif"))
        returns = np.array([r["return"] for r in records])
        progress["eval_curve"].append((global_step, float(returns.mean()), float(returns.std())))
        writer.add_scalar("eval/mean_return", returns.mean(), global_step)
        writer.add_scalar("eval/std_return", returns.std(), global_step)
        writer.add_scalar("eval/iqm_return", envs.iqm(returns), global_step)
        if progress["best"] is None or returns.mean() > progress["best"][1]:
            progress["best"] = (global_step, float(returns.mean()))
            save_atomic(
                {"agent": agent.state_dict(), "global_step": global_step, "args": asdict(args)},
                os.path.join(run_dir, "best.pt"),
            )
        timers["eval"] += time.time() - t0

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
            t0 = time.time()
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(obs_x[step], obs_psi[step])
                values[step] = value.flatten()
            actions[step] = action
            logprobs[step] = logprob
            t1 = time.time()

            # TRY NOT TO MODIFY: execute the game and log data.
            next_obs, reward, terminations, truncations, infos = vec.step(np.clip(action.cpu().numpy(), act_low, act_high))
            timers["env"] += time.time() - t1
            timers["inference"] += t1 - t0
            next_done_np = np.logical_or(terminations, truncations)
            truncated_only = truncations & ~terminations
            if truncated_only.any():  # a time limit is not a terminal state: bootstrap with V(final observation)
                final = infos["final_obs"][truncated_only]
                with torch.no_grad():
                    fx = torch.as_tensor(np.stack([o[obs_key] for o in final]), device=device)
                    fpsi = torch.as_tensor(np.stack([o["params"] for o in final]), device=device)
                    reward = reward.astype(np.float64)
                    reward[truncated_only] += args.gamma * agent.get_value(fx, fpsi).flatten().cpu().numpy()
            rewards[step] = torch.as_tensor(reward, device=device).view(-1)
            next_done = torch.as_tensor(next_done_np, dtype=torch.float32, device=device)
            if next_done_np.any():
                final_info = infos["final_info"]
                for i in np.flatnonzero(next_done_np):
                    ep_return, ep_length = float(final_info["episode"]["r"][i]), int(final_info["episode"]["l"][i])
                    writer.add_scalar("charts/episodic_return", ep_return, global_step)
                    writer.add_scalar("charts/episodic_length", ep_length, global_step)
                    disc_return = float(final_info["discounted_return"][i])
                    curriculum.record_episode(final_info["params"][i], ep_return, disc_return, episode_x0[i])
                    episode_x0[i] = next_obs[obs_key][i].copy()
                    progress["last_return"] = ep_return
                queued[next_done_np] = curriculum.sample(int(next_done_np.sum()))
                vec.set_attr("next_params", list(queued))

        # bootstrap value if not done
        t0 = time.time()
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
        clipfracs = []
        for epoch in range(args.update_epochs):
            b_inds = torch.randperm(args.batch_size, device=device)
            for mb_inds in torch.tensor_split(b_inds, args.num_minibatches):  # 1000 / 16: minibatches of 63 and 62
                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_x[mb_inds], b_psi[mb_inds], b_actions[mb_inds])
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

                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()

            if args.target_kl is not None and approx_kl > args.target_kl:
                break

        if not all(torch.isfinite(v).all() for v in (loss, b_values, *agent.parameters())):
            msg = f"non-finite loss, values or weights after the update at step {global_step}"
            raise FloatingPointError(f"{msg}; {checkpoint_note(run_dir)}")
        y_pred, y_true = b_values.cpu().numpy(), b_returns.cpu().numpy()
        var_y = np.var(y_true)
        explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
        timers["update"] += time.time() - t0

        # CURRICULUM: move psi_t with the value's gradient, then give the envs' next episodes the new bounds
        t0 = time.time()
        try:
            cur_log = curriculum.update(agent, b_x, b_psi, iteration, args.num_iterations)
        except FloatingPointError as e:
            raise FloatingPointError(f"{e}; {checkpoint_note(run_dir)}") from None
        queued = curriculum.sample(args.num_envs)
        vec.set_attr("next_params", list(queued))
        summary = curriculum.summary()
        progress["curriculum_curve"].append((global_step, summary))
        for k, v in {**summary, **cur_log}.items():
            writer.add_scalar(f"curriculum/{k}", v, global_step)
        timers["curriculum"] += time.time() - t0

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
        writer.add_scalar("losses/old_approx_kl", old_approx_kl.item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/clipfrac", np.mean(clipfracs), global_step)
        writer.add_scalar("losses/explained_variance", explained_var, global_step)
        elapsed = time.time() - start_time
        sps = int((global_step - start_step) / max(elapsed - timers["eval"], 1e-9))
        writer.add_scalar("charts/SPS", sps, global_step)
        for k, v in timers.items():
            writer.add_scalar(f"time/{k}_s", v, global_step)

        # evaluation on E_eval, best.pt, last.pt
        is_last = iteration == args.num_iterations
        if global_step // args.eval_freq > (global_step - args.batch_size) // args.eval_freq or is_last:
            run_eval()
        progress["train_time"] = train_time_before + time.time() - start_time
        if iteration % args.checkpoint_freq == 0 or is_last or stop_requested:
            checkpoint("last.pt", iteration)
        if stop_requested and not is_last:
            print(f"stopped at step {global_step}; continue with --resume {os.path.join(run_dir, 'last.pt')}", file=sys.stderr)
            raise SystemExit(130)
        if time.time() - last_print > 10 or is_last:
            last_print = time.time()
            eta = (args.num_iterations - iteration) * elapsed / max(iteration - start_iteration + 1, 1)
            best, last = progress["best"][1] if progress["best"] else float("nan"), progress.get("last_return", float("nan"))
            print(
                f"step {global_step}/{args.total_timesteps} | SPS {sps} | return {last:.1f} | best eval {best:.1f}"
                f" | {curriculum.describe()} | ETA {eta / 60:.1f} min",
                flush=True,
            )
    vec.close()
    signal.signal(signal.SIGINT, signal.default_int_handler)  # from here on, Ctrl-C stops at once

    # final test of best.pt on E_test, results.json
    best = torch.load(os.path.join(run_dir, "best.pt"), map_location=device, weights_only=False)
    agent.load_state_dict(best["agent"])
    t0 = time.time()
    records = evaluate_policy(agent, device, envs.test_set(name)[: args.test_episodes], args)
    test = envs.aggregate(records, name)
    for k, v in test.items():
        writer.add_scalar(f"test/{k}", v, global_step)
    path = envs.write_results(
        os.path.join(run_dir, "results.json"),
        args=asdict(args),
        env=name,
        method=method_name(args),
        seed=args.seed,
        train_time_s=progress["train_time"],
        eval_curve=progress["eval_curve"],
        curriculum_curve=progress["curriculum_curve"],
        best_step=best["global_step"],
        test=test,
        test_episodes=records,
        extra={"timers_s": timers, "test_time_s": time.time() - t0},
    )
    writer.close()
    print(f"test on {len(records)} E_test episodes: mean {test['mean']:.1f} +- {test['std']:.1f}, IQM {test['iqm']:.1f}")
    print(f"results: {path}")
    return path


if __name__ == "__main__":
    cli_args = tyro.cli(Args)
    script = os.path.basename(__file__)
    try:
        main(cli_args)
    except UsageError as e:
        print(f"{script}: error: {e}", file=sys.stderr)
        sys.exit(2)
    except FloatingPointError as e:  # the NaN guard: its message says which checkpoint holds the last good state
        sys.exit(f"{script}: error: {e}")
    except KeyboardInterrupt:  # a second Ctrl-C: last.pt is the last one written (every --checkpoint-freq updates)
        sys.exit(f"{script}: interrupted; continue with --resume <run dir>/last.pt")
# === end of shared block 2 ===
