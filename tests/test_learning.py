"""The learner itself: reparam_ppo_walker.py's GAE, truncation bootstrap, value loss and a short training run.

The real script trains in-process on TinyContext-v0 (tests/tiny_task.py), a few-step contextual task with the walker's
observation and action spaces: every step of a rollout is logged by the env, so the advantages can be recomputed
independently, and the task is learnt within seconds by a correct PPO and not at all by a broken one. The script's
evaluation and final test still run on the walker (kept cheap: one episode of --max-episode-steps steps each).
"""

import copy
import time

import numpy as np
import pytest
import torch
from helpers import ROOT, load_script
from tiny_task import TIME_LIMIT, TinyContext, register

SCRIPT = ROOT / "reparam_ppo_walker.py"
ENV_ID = register()


@pytest.fixture(scope="module")
def rp():
    return load_script(SCRIPT)


def train(rp, tmp_path, **overrides):
    """One in-process run of the script on the tiny task (evaluation and test: one short walker episode)."""
    kwargs = dict(env_id=ENV_ID, seed=0, max_episode_steps=TIME_LIMIT, eval_freq=10**9, eval_episodes=1)
    kwargs.update(test_episodes=1, eval_envs=1, runs_dir=str(tmp_path), run_name="run")
    TinyContext.instances.clear()
    rp.main(rp.Args(**{**kwargs, **overrides}))
    return [env.log for env in TinyContext.instances]


def record_rollout(rp, monkeypatch):
    """Wrap the agent's class and compute_gae: the first GAE call's inputs, outputs and a copy of the agent at that
    moment (the weights that produced the rollout: the update comes after)."""
    agents, calls = [], []
    agent_class, compute_gae = rp.Agent, rp.compute_gae

    def recording_agent(*a, **kw):
        agents.append(agent_class(*a, **kw))
        return agents[-1]

    def recording_compute_gae(rewards, values, dones, next_value, next_done, gamma, gae_lambda):
        advantages, returns = compute_gae(rewards, values, dones, next_value, next_done, gamma, gae_lambda)
        inputs = [t.clone() for t in (rewards, values, dones, next_value, next_done)]
        calls.append({"inputs": inputs, "advantages": advantages.clone(), "returns": returns.clone()})
        calls[-1]["agent"] = copy.deepcopy(agents[-1])
        return advantages, returns

    monkeypatch.setattr(rp, "Agent", recording_agent)
    monkeypatch.setattr(rp, "compute_gae", recording_compute_gae)
    return agents, calls


def episode_returns(logs):
    """The returns of the finished episodes of the envs' logs (by ``transitions``), in the order they ended (envs
    step in lockstep: the step count orders them, the env's index breaks ties, as the training loop meets them)."""
    ended = []
    for i, log in enumerate(logs):
        ret = 0.0
        for t, (_, _, reward, _, done) in enumerate(transitions(log)):
            ret += reward
            if done:
                ended.append((t + 1, i, ret))
                ret = 0.0
    return [r for _, _, r in sorted(ended)]


def transitions(log):
    """(obs, next_obs, reward, terminated, done) of each step of one sub-env, from the env's own log. next_obs is the
    step's observation (the final one where the episode ended); done = terminated, or a reset followed (TimeLimit)."""
    out, obs, length = [], None, 0
    for k, entry in enumerate(log):
        if entry[0] == "reset":
            obs, length = entry[1], 0
            continue
        _, next_obs, reward, terminated = entry
        length += 1
        ended = k + 1 < len(log) and log[k + 1][0] == "reset"
        assert ended or not terminated, "a terminated episode was not reset"
        assert length <= TIME_LIMIT and (ended or length < TIME_LIMIT), f"an episode ran {length} steps: no TimeLimit"
        assert terminated or not ended or length == TIME_LIMIT, f"a reset after {length} steps without a termination"
        out.append((obs, next_obs, reward, terminated, ended))
        obs = next_obs
    return out


def reference_gae(agent, steps, gamma, lam):
    """delta_t = r_t + gamma (1 - terminated_t) V(next_obs_t) - V(obs_t), A_t = delta_t + gamma lam (1 - done_t) A_t+1,
    in float64 from the raw rewards: a truncation bootstraps with V(final observation), a termination does not."""

    def value(observations):
        x = torch.as_tensor(np.stack([o["state"] for o in observations]))
        psi = torch.as_tensor(np.stack([o["params"] for o in observations]))
        with torch.no_grad():
            return agent.get_value(x, psi).flatten().double().numpy()

    v, v_next = value([s[0] for s in steps]), value([s[1] for s in steps])
    reward, terminated, done = (np.array([s[k] for s in steps], dtype=np.float64) for k in (2, 3, 4))
    advantages, last = np.zeros(len(steps)), 0.0
    for t in reversed(range(len(steps))):
        delta = reward[t] + gamma * (1 - terminated[t]) * v_next[t] - v[t]
        advantages[t] = last = delta + gamma * lam * (1 - done[t]) * last
    return advantages, v


def test_gae_and_truncation_bootstrap_match_a_reference(rp, tmp_path, monkeypatch):
    _, calls = record_rollout(rp, monkeypatch)
    num_envs, num_steps, gamma, lam = 4, 64, 0.97, 0.9  # not the defaults: a hard-coded 0.99 / 0.95 would show
    sizes = dict(num_envs=num_envs, num_steps=num_steps, total_timesteps=num_envs * num_steps, update_epochs=1)
    logs = train(rp, tmp_path, gamma=gamma, gae_lambda=lam, **sizes)
    assert len(calls) == 1 and len(logs) == num_envs
    (call,) = calls
    n_term = n_trunc = 0
    for i in range(num_envs):
        steps = transitions(logs[i])
        assert len(steps) == num_steps
        n_term += sum(s[3] for s in steps)
        n_trunc += sum(s[4] and not s[3] for s in steps)
        advantages, v = reference_gae(call["agent"], steps, gamma, lam)
        script = {k: call[k][:, i].double().numpy() for k in ("advantages", "returns")}
        values = call["inputs"][1][:, i].double().numpy()
        close = dict(rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(values, v, **close, err_msg=f"rollout values of sub-env {i}: not the recorded agent's")
        np.testing.assert_allclose(script["advantages"], advantages, **close, err_msg=f"advantages of sub-env {i}")
        np.testing.assert_allclose(script["returns"], advantages + v, **close, err_msg=f"returns of sub-env {i}")
    assert n_term >= 10 and n_trunc >= 10, f"the rollout needs both: {n_term} terminations, {n_trunc} truncations"


def test_value_loss_is_sb3_scale(rp, tmp_path, monkeypatch):
    """With one minibatch and one epoch, V_new = the rollout's values and d loss / d (critic output bias) =
    2 vf_coef mean(V - R) = -2 vf_coef mean(A): SB3's vf_coef * mean((V - R)^2), not CleanRL's halved loss."""
    agents, calls = record_rollout(rp, monkeypatch)
    grads, clip_grad_norm = [], rp.nn.utils.clip_grad_norm_

    def recording_clip(*a, **kw):
        if not grads:  # right after the first minibatch's loss.backward()
            grads.append(agents[-1].critic[-1].bias.grad.detach().clone())
        return clip_grad_norm(*a, **kw)

    monkeypatch.setattr(rp.nn.utils, "clip_grad_norm_", recording_clip)
    vf_coef = 0.7
    train(rp, tmp_path, num_steps=64, total_timesteps=256, num_minibatches=1, update_epochs=1, vf_coef=vf_coef)
    (call,) = calls
    mean_adv = call["advantages"].double().mean().item()
    assert abs(mean_adv) > 0.1  # an untrained critic: far from the returns, so a factor 2 shows
    assert grads[0].item() == pytest.approx(-2 * vf_coef * mean_adv, rel=1e-4)


def test_ppo_learns_the_tiny_task(rp, tmp_path):
    """~2200 episodes (64 updates of 128 steps). Measured (seeds 0-9): the mean return of the first / last 20% of the
    episodes rises from -2.2 .. -2.5 to -0.5 .. -0.8 (margin +1.53 .. +1.83); seeds 0-4 with a flipped policy-gradient
    sign or the log-prob of another action: it falls (margins < -0.07, last < -4.7); with the log-prob of one action
    dimension only: it rises by < 0.39, to < -2.5."""
    t0 = time.time()
    sizes = dict(num_steps=32, total_timesteps=8192, num_minibatches=4, update_epochs=10, n_critic_samples=64)
    returns = episode_returns(train(rp, tmp_path, learning_rate=3e-3, **sizes))
    k = len(returns) // 5
    first, last = np.mean(returns[:k]), np.mean(returns[-k:])
    print(f"{len(returns)} episodes in {time.time() - t0:.1f} s: mean return {first:.3f} -> {last:.3f}")
    assert k > 300, f"only {len(returns)} episodes"
    msg = f"mean return of the first / last 20% of the episodes: {first:.3f} -> {last:.3f}"
    assert last - first > 1.0 and last > -1.5, msg  # the initial policy (mean 0, std 1) gets about -3.2
