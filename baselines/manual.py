# Manual curriculum (psi_t linear from psi_min to psi_max) + PPO on --env carracing|walker. See README "Baselines".
import atexit
import os
import random
import sys
from dataclasses import dataclass
from typing import Annotated, Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.optim as optim
import tyro
from torch.distributions.normal import Normal

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # `python baselines/x.py`: envs/ is one up
import envs  # noqa: E402

# the defaults that depend on --env (paper tables 3-4, CarRacing's PPO aside): each fills the Args field left at None
ENV_DEFAULTS = {
    "carracing": dict(env_id="CarRacingObstacles-v0", learning_rate=1e-4, anneal_lr=True, async_envs=True, torch_threads=2),
    "walker": dict(env_id="BipedalWalkerTerrain-v0", learning_rate=3e-4, anneal_lr=False, async_envs=False, torch_threads=1),
}


@dataclass
class Args(envs.RunArgs):  # with the run's and the evaluation protocol's arguments
    env: Literal["carracing", "walker"]
    """the benchmark: carracing (CarRacingObstacles-v0, psi = (kappa, p)) or walker (BipedalWalkerTerrain-v0,
    psi = (f, rho, s)); also required with --resume, where the saved run's env is used"""
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    torch_threads: Optional[int] = None
    """torch CPU threads (default: carracing 2, walker 1; docs/performance.md)"""

    # Algorithm specific arguments
    env_id: Optional[str] = None
    """the id of the environment (default: carracing CarRacingObstacles-v0, walker BipedalWalkerTerrain-v0)"""
    total_timesteps: Optional[int] = None
    """total timesteps of the experiments (default 1M; a resumed run keeps its own unless this is given)"""
    learning_rate: Optional[float] = None
    """the learning rate of the optimizer (default: carracing 1e-4, walker 3e-4; the paper's carracing 5e-4: docs/design.md)"""
    num_envs: int = 4
    """the number of parallel game environments"""
    num_steps: int = 250
    """the number of steps to run in each environment per policy rollout (4 x 250 = the paper's 1000 per update)"""
    async_envs: Optional[bool] = None
    """True: the envs run in subprocesses (AsyncVectorEnv), False: in this process (default: carracing True, walker False)"""
    max_episode_steps: Optional[int] = None
    """override the env's time limit (carracing 1000, walker 1600); for smoke tests only"""
    anneal_lr: Annotated[Optional[bool], tyro.conf.DisallowNone] = None
    """toggle learning rate annealing for policy and value networks (default: carracing on, walker off as the paper)"""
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

    # Curriculum arguments (paper baseline "Manual Curriculum")
    manual_fraction: float = 1.0
    """psi_t grows linearly from psi_min to psi_max over this fraction of the PPO updates, then stays at psi_max
    (1.0: over all of training, the paper's schedule)"""

    # to be filled in runtime
    batch_size: int = 0
    """the batch size (computed in runtime)"""
    num_iterations: int = 0
    """the number of iterations (computed in runtime)"""

    def __post_init__(self):  # the defaults that depend on --env: every field left at None takes its env's value
        if self.env not in ENV_DEFAULTS:  # tyro rejects it on the command line; this is for Args built in Python
            raise envs.UsageError(f"--env must be one of {sorted(ENV_DEFAULTS)}, got {self.env!r}")
        for k, v in ENV_DEFAULTS[self.env].items():
            if getattr(self, k) is None:
                setattr(self, k, v)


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


class MLPAgent(nn.Module):
    """MLP actor-critic on concat(x, psi); psi is a separate input so that V(x, psi) is differentiable in psi. The
    policy is a diagonal Normal, its samples clipped to the action box by the env step (the paper's PPO)."""

    def __init__(self, obs_space, action_space, psi_range=None):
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
        for k in ("low", "high"):  # the action box, for box_excess (not in the state_dict: not learned)
            self.register_buffer(f"act_{k}", torch.as_tensor(getattr(action_space, k)), persistent=False)
        # with psi_range = (psi_min, psi_max) the networks see u = (psi - psi_min) / (psi_max - psi_min), else raw psi
        low, high = (None, None) if psi_range is None else (torch.tensor(r, dtype=torch.float32) for r in psi_range)
        self.register_buffer("psi_low", low, persistent=False)  # not in the state_dict: the range is the run's argument
        self.register_buffer("psi_width", None if low is None else high - low, persistent=False)

    def psi_in(self, psi):
        """psi as the networks see it: u in [0, 1] over the curriculum range with a psi_range, else unchanged."""
        return psi if self.psi_low is None else (psi - self.psi_low) / self.psi_width

    def get_value(self, x, psi):
        return self.critic(torch.cat([x, self.psi_in(psi)], 1))

    def get_action_and_value(self, x, psi, action=None):
        h = torch.cat([x, self.psi_in(psi)], 1)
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
        return self.actor_mean(torch.cat([x, self.psi_in(psi)], 1))


class CNNAgent(nn.Module):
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


def make_agent(args, obs_space, action_space):
    """The walker's MLP or CarRacing's multi-input CNN, as in reparam_ppo_walker.py / reparam_ppo_carracing.py."""
    if args.env == "carracing":
        return CNNAgent(obs_space, action_space, bf16=args.bf16, psi_range=envs.psi_range(args))
    return MLPAgent(obs_space, action_space, psi_range=envs.psi_range(args))


# === the curriculum: Manual (paper baseline "Manual Curriculum") ===
def method_name(args):
    return "manual"


def curriculum_checks(args, batch_size):
    """(message, ok, value) for the curriculum's arguments; `check_args` reports the first failure."""
    return [("--manual_fraction must be in (0, 1]", 0 < args.manual_fraction <= 1, args.manual_fraction)]


def manual_bound(t, num_iterations, fraction, psi_min, psi_max):
    """psi_t = psi_min + min(1, t / (fraction * T)) * (psi_max - psi_min), t = PPO updates done, T = num_iterations.

    Linear in t (and so in steps), psi_max from t = fraction * T on. Written as (1 - a) psi_min + a psi_max so that
    both ends are exact in floating point; the clip keeps rounding inside [psi_min, psi_max].
    """
    a = min(1.0, t / (fraction * num_iterations))
    return np.clip((1.0 - a) * psi_min + a * psi_max, psi_min, psi_max)


class Curriculum:
    """Manual curriculum: a scheduled upper bound psi_t, linear in the update index; episodes draw psi ~ U[psi_min, psi_t]."""

    def __init__(self, args):
        space = envs.param_space(args.env)
        self.names, self.psi_min, self.psi_max = space.names, space.low.copy(), space.high.copy()
        self.fraction = args.manual_fraction
        self.psi_t = self.psi_min.copy()  # t = 0: the first rollout trains on psi_min
        self.rng = np.random.default_rng(args.seed)

    def sample(self, k):
        return self.psi_min + self.rng.random((k, len(self.psi_t))) * (self.psi_t - self.psi_min)

    def record_episode(self, psi, episodic_return, discounted_return, x0):
        pass  # the schedule ignores the agent

    def update(self, agent, b_x, iteration, num_iterations):
        self.psi_t = manual_bound(iteration, num_iterations, self.fraction, self.psi_min, self.psi_max)
        return {"progress": min(1.0, iteration / (self.fraction * num_iterations))}

    def describe(self):
        """The console progress line's view of the curriculum."""
        return "psi_t (" + ", ".join(f"{n}={v:.4g}" for n, v in zip(self.names, self.psi_t)) + ")"

    def summary(self):
        return {f"upper_{n}": float(v) for n, v in zip(self.names, self.psi_t)}

    def state_dict(self):
        return {"psi_t": self.psi_t.tolist(), "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state):
        self.psi_t = np.array(state["psi_t"], dtype=np.float64)
        self.rng.bit_generator.state = state["rng"]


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

    agent = make_agent(args, vec.single_observation_space, vec.single_action_space).to(device)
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
    episode_x0 = [next_obs[obs_key][i].copy() for i in range(args.num_envs)] if ckpt is None else ckpt["episode_x0"]  # SPRL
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
                    discounted = float(final_info["discounted_return"][i])  # SPRL compares it with V
                    curriculum.record_episode(final_info["params"][i], ep_return, discounted, episode_x0[i])
                    episode_x0[i] = next_obs[obs_key][i].copy()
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
        loop["episode_x0"] = episode_x0  # SPRL: the first observation of each env's running episode
        run.end_iteration(iteration, global_step, losses, optimizer.param_groups[0]["lr"], curriculum, loop)
    vec.close()
    return run.final_test(global_step)  # best.pt on E_test (paper §5), results.json


if __name__ == "__main__":
    envs.run_script(main, tyro.cli(Args), os.path.basename(__file__))
# === end of shared block 3 ===
