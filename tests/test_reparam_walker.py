"""reparam_ppo_walker.py: the curriculum math, end-to-end smoke runs, determinism, resume and bad input."""

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import helpers
import numpy as np
import pytest
import torch
from helpers import ENV, ROOT, check_run, kill_after_first_checkpoint, load_script, run_script

import envs

SCRIPT = ROOT / "reparam_ppo_walker.py"
SMOKE = ["--total-timesteps", "2000", "--eval-freq", "1000", "--eval-episodes", "2", "--test-episodes", "2"]
SMOKE += ["--max-episode-steps", "200", "--eval-envs", "2"]


@pytest.fixture(scope="module")
def rp():
    return load_script(SCRIPT)


def run(args, runs_dir, name, check=True):
    return run_script(SCRIPT, args, runs_dir, name, check=check)


# runs that several tests read: each is made once per xdist worker, so the tests that read one keep to one worker
SHARED = pytest.mark.xdist_group("reparam_walker_runs")
# the kill and SIGTERM tests' runs: checkpoints after every update; the normalized rule (the default, named: its
# running RMS must resume)
RESUMED = [*SMOKE, "--total-timesteps", "4000", "--checkpoint-freq", "1", "--bound-rule", "normalized"]


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """A SMOKE run with the script's defaults; a test that changes its files works on a copy."""
    runs = tmp_path_factory.mktemp("walker_smoke")
    run(SMOKE, runs, "run")
    return runs / "run"


@pytest.fixture(scope="module")
def whole_run(tmp_path_factory):
    """The uninterrupted RESUMED run that an interrupted and resumed one must reproduce."""
    runs = tmp_path_factory.mktemp("walker_whole")
    run(RESUMED, runs, "whole")
    return envs.read_results(runs / "whole" / "results.json")


def copy_run(run_dir, tmp_path):
    return Path(shutil.copytree(run_dir, tmp_path / run_dir.name))


def walker_agent(rp):
    env = envs.BipedalWalkerTerrain()
    return rp.Agent(env.observation_space, env.action_space)


# -- curriculum math ------------------------------------------------------------------------------------------
def toy_value(a, b):
    """V(x, psi) = sum_j a_j psi_j^2 + x . b, whose gradient in psi is 2 a psi."""
    return lambda x, psi: ((a * psi**2).sum(1) + x @ b).unsqueeze(1)


def test_dpsi_i_dpsi_t_is_z(rp):
    psi_min, psi_t = torch.tensor([2.0, 0.0, 0.0]), torch.tensor([2.1, 0.02, 0.001], requires_grad=True)
    z = torch.rand(5, 3, generator=torch.Generator().manual_seed(0))
    psi_i = psi_min + z * (psi_t - psi_min)
    for i in range(5):
        for j in range(3):
            (grad,) = torch.autograd.grad(psi_i[i, j], psi_t, retain_graph=True)
            expected = torch.zeros(3)
            expected[j] = z[i, j]
            torch.testing.assert_close(grad, expected)


@pytest.mark.parametrize("beta", [0.0, 1.0])
def test_gradient_matches_the_papers_closed_form(rp, beta):
    gen = torch.Generator().manual_seed(1)
    n, d = 200, 3
    a, b = torch.tensor([0.5, -3.0, 7.0], dtype=torch.float64), torch.randn(4, generator=gen, dtype=torch.float64)
    x = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    z = torch.rand(n, d, generator=gen, dtype=torch.float64)
    psi_min = torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64)
    psi_t = torch.tensor([2.3, 0.05, 0.004], dtype=torch.float64)
    psi_prev = torch.tensor([2.2, 0.04, 0.002], dtype=torch.float64)
    L, g = rp.reparam_gradient(toy_value(a, b), x, z, psi_t, psi_prev, psi_min, beta)
    psi_i = psi_min + z * (psi_t - psi_min)
    psi_i_prev = psi_min + z * (psi_prev - psi_min)
    # Appendix: dL/dpsi_t[j] = 1/n sum_i (dV/dpsi_i[j] - 2 beta (psi_i[j] - psi_i_prev[j])) z_i[j]
    closed = ((2 * a * psi_i - 2 * beta * (psi_i - psi_i_prev)) * z).mean(0)
    torch.testing.assert_close(g, closed)
    value = (a * psi_i**2).sum(1) + x @ b
    torch.testing.assert_close(L, (value - beta * ((psi_i - psi_i_prev) ** 2).sum(1)).mean())


def test_beta_term_vanishes_at_the_first_update(rp):
    a, b = torch.tensor([1.0, 2.0, 3.0]), torch.zeros(2)
    x, z = torch.zeros(10, 2), torch.rand(10, 3)
    psi_min, psi_t = torch.tensor([2.0, 0.0, 0.0]), torch.tensor([2.1, 0.02, 0.001])
    _, g0 = rp.reparam_gradient(toy_value(a, b), x, z, psi_t, psi_t, psi_min, 0.0)
    _, g1 = rp.reparam_gradient(toy_value(a, b), x, z, psi_t, psi_t, psi_min, 5.0)
    torch.testing.assert_close(g0, g1)


def test_unidirectional_rule(rp):
    psi_min, psi_max = np.array([2.0, 0.0, 0.0]), np.array([3.0, 0.2, 0.01])
    psi_t = np.array([2.5, 0.05, 0.004])
    lr, alpha = np.array([4e-4, 8e-4, 2e-4]), 1.5
    g = np.array([-10.0, 3.0, -0.5])
    new = rp.bound_step(psi_t, g, lr, alpha, psi_min, psi_max, bidirectional=False)
    eta = (psi_t - psi_min) / (psi_max - psi_min)
    np.testing.assert_allclose(new[[0, 2]], psi_t[[0, 2]] + lr[[0, 2]] / alpha * eta[[0, 2]] * np.abs(g[[0, 2]]))
    assert new[1] == psi_t[1]  # g >= 0: unchanged
    assert rp.bound_step(psi_t, np.zeros(3), lr, alpha, psi_min, psi_max, False).tolist() == psi_t.tolist()


def test_bidirectional_may_lower_and_bounds_are_clipped(rp):
    psi_min, psi_max = np.array([2.0, 0.0, 0.0]), np.array([3.0, 0.2, 0.01])
    psi_t = np.array([2.5, 0.05, 0.0099])
    lr = np.array([4e-4, 8e-4, 2e-4])
    new = rp.bound_step(psi_t, np.array([10.0, 3.0, -1e6]), lr, 1.0, psi_min, psi_max, bidirectional=True)
    assert new[0] < psi_t[0] and new[1] < psi_t[1]
    assert new[2] == psi_max[2]  # a huge step is clipped at psi_max
    huge_up = rp.bound_step(psi_t, np.array([1e9, 1e9, 0.0]), lr, 1.0, psi_min, psi_max, bidirectional=True)
    np.testing.assert_array_equal(huge_up[:2], psi_min[:2])  # and at psi_min


# -- the normalized bound rule ---------------------------------------------------------------------------------
def u_trajectory(rp, rule, width_factor=1.0, value_scale=1.0, **kw):
    return helpers.u_trajectory(rp.Curriculum(rp.Args(seed=0, bound_rule=rule, **kw)), width_factor, value_scale)


def test_normalized_rule_does_not_depend_on_units_or_the_scale_of_v(rp):
    base = u_trajectory(rp, "normalized")
    assert base[-1, 0] > base[0, 0] + 0.01  # f moved (else the test would be empty)
    np.testing.assert_allclose(u_trajectory(rp, "normalized", width_factor=100.0), base, rtol=0, atol=1e-6)
    np.testing.assert_allclose(u_trajectory(rp, "normalized", value_scale=1000.0), base, rtol=0, atol=1e-6)
    # the paper's raw-unit step is not so: a 100x wider f moves 10^4 times slower as a fraction of its range
    paper, paper_wide = u_trajectory(rp, "paper"), u_trajectory(rp, "paper", width_factor=100.0)
    assert paper[-1, 0] - paper[0, 0] > 100 * (paper_wide[-1, 0] - paper_wide[0, 0])


@pytest.mark.parametrize("bidirectional", [False, True])
def test_normalized_rule_moves_no_bound_by_more_than_a_tenth_of_its_range(rp, bidirectional):
    kw = dict(curriculum_lr=50.0, bidirectional=bidirectional)  # a lr that would jump without the cap
    u = u_trajectory(rp, "normalized", value_scale=1e6, **kw)
    steps = np.abs(np.diff(u, axis=0))
    assert steps.max() <= rp.MAX_STEP + 1e-12 and steps.max() > 0.05
    assert np.all(u >= 0) and np.all(u <= 1)


def test_normalized_step_with_a_steady_gradient(rp):
    psi_min, psi_max = np.array([2.0, 0.0, 0.0]), np.array([3.0, 0.2, 0.01])
    psi_t, g = np.array([2.5, 0.05, 0.004]), np.array([-4.0, 3.0, -0.001])
    lr = np.full(3, 0.01)
    new = rp.normalized_bound_step(psi_t, g, g**2, lr, 2.0, psi_min, psi_max, bidirectional=False)
    u, u_new = (psi_t - psi_min) / (psi_max - psi_min), (new - psi_min) / (psi_max - psi_min)
    # |g| = its RMS: each bound whose g < 0 moves by lr / alpha_t * eta of its range, whatever the size of g
    np.testing.assert_allclose(u_new[[0, 2]], u[[0, 2]] + 0.005 * u[[0, 2]])
    assert new[1] == psi_t[1]
    assert (
        rp.normalized_bound_step(psi_t, np.zeros(3), np.zeros(3), lr, 1.0, psi_min, psi_max, False).tolist() == psi_t.tolist()
    )


class FlatCritic:
    def get_value(self, x, psi):
        return torch.zeros(len(x), 1) + 0 * psi.sum(1, keepdim=True)


@pytest.mark.parametrize("rule", ["paper", "normalized"])
def test_beta_term_continues_a_move_and_beta_pull_stops_it(rp, rule):
    """On a flat value, after a rise, the paper's beta term alone says "harder" again; --beta-pull says "easier"."""
    moved = {}
    for pull in (False, True):
        cur = rp.Curriculum(rp.Args(seed=0, beta=1.0, beta_pull=pull, bound_rule=rule))
        cur.psi_prev = cur.psi_t - np.array([0.05, 0.01, 0.0005])  # the last update raised every bound
        before = cur.psi_t.copy()
        cur.update(FlatCritic(), torch.zeros(1000, 24), 1, 10)
        assert np.all(cur.g < 0) if not pull else np.all(cur.g > 0)
        moved[pull] = cur.psi_t - before
    assert np.all(moved[False] > 0) and np.all(moved[True] == 0)


def test_rule_defaults(rp):
    assert rp.Args().bound_rule == "normalized"  # the walker's default since its grid (results/walker_normalized)
    paper, norm = rp.Args(bound_rule="paper"), rp.Args()
    assert (paper.curriculum_lr, paper.curriculum_lr_ratio) == (2e-4, (2.0, 4.0, 1.0))
    assert (norm.curriculum_lr, norm.curriculum_lr_ratio) == (0.01, (1.0, 1.0, 1.0))
    assert rp.Args(bound_rule="normalized", curriculum_lr=0.02).curriculum_lr == 0.02
    with pytest.raises(envs.UsageError, match="--bound-rule must be one of"):
        rp.Args(bound_rule="raw")


def test_curriculum_update_only_moves_psi_t(rp):
    args = rp.Args(seed=0)
    agent = walker_agent(rp)
    before = [p.detach().clone() for p in agent.parameters()]
    cur = rp.Curriculum(args)
    b_x = torch.randn(1000, 24)
    log = cur.update(agent, b_x, iteration=1, num_iterations=1000)
    assert all(torch.equal(p, q) for p, q in zip(before, agent.parameters()))
    assert all(p.grad is None for p in agent.parameters())
    assert log["alpha_t"] == pytest.approx(1.001)
    sp = envs.param_space("walker")
    assert np.all(cur.psi_t >= sp.init_bound) and np.all(cur.psi_t <= sp.high)
    np.testing.assert_array_equal(cur.psi_prev, sp.init_bound)
    samples = cur.sample(1000)
    assert np.all(samples >= sp.low) and np.all(samples <= cur.psi_t)


@pytest.mark.parametrize("rule", ["paper", "normalized"])
def test_curriculum_state_round_trip(rp, rule):
    agent, x = walker_agent(rp), torch.randn(1000, 24)
    cur = rp.Curriculum(rp.Args(seed=3, bound_rule=rule))
    cur.update(agent, x, 1, 10)
    other = rp.Curriculum(rp.Args(seed=99, bound_rule=rule))
    other.load_state_dict(cur.state_dict())
    np.testing.assert_array_equal(other.sample(5), cur.sample(5))
    np.testing.assert_array_equal(other.psi_t, cur.psi_t)
    cur.update(agent, x, 2, 10)
    other.update(agent, x, 2, 10)  # the running RMS of the normalized rule is part of the state
    np.testing.assert_array_equal(other.psi_t, cur.psi_t)


def test_agent_value_is_differentiable_in_psi(rp):
    agent = walker_agent(rp)
    x, psi = torch.randn(8, 24), torch.tensor([[2.5, 0.1, 0.005]] * 8, requires_grad=True)
    action, logprob, entropy, value, _ = agent.get_action_and_value(x, psi)
    assert action.shape == (8, 4) and logprob.shape == (8,) and entropy.shape == (8,) and value.shape == (8, 1)
    (g,) = torch.autograd.grad(agent.get_value(x, psi).sum(), psi)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_unit_psi_input_is_the_raw_agent_shown_u(rp):
    """--psi-input unit: weight for weight, the agent is the raw one shown u = (psi - psi_min) / (psi_max - psi_min),
    and V's gradient in psi is its gradient in u over the width; the range is not in the state_dict."""
    space = envs.param_space("walker")
    low, high = torch.tensor(space.low, dtype=torch.float32), torch.tensor(space.high, dtype=torch.float32)
    raw, env = walker_agent(rp), envs.BipedalWalkerTerrain()
    unit = rp.Agent(env.observation_space, env.action_space, psi_range=envs.psi_range(rp.Args(psi_input="unit")))
    unit.load_state_dict(raw.state_dict())
    assert unit.state_dict().keys() == raw.state_dict().keys()
    x = torch.randn(8, 24)
    psi = (low + torch.rand(8, 3, generator=torch.Generator().manual_seed(0)) * (high - low)).requires_grad_(True)
    u = ((psi - low) / (high - low)).detach().requires_grad_(True)
    torch.testing.assert_close(unit.act(x, psi), raw.act(x, u))
    action = torch.zeros(8, 4)
    for a, b in zip(unit.get_action_and_value(x, psi, action)[1:4], raw.get_action_and_value(x, u, action)[1:4]):
        torch.testing.assert_close(a, b)
    (g_psi,) = torch.autograd.grad(unit.get_value(x, psi).sum(), psi)
    (g_u,) = torch.autograd.grad(raw.get_value(x, u).sum(), u)
    torch.testing.assert_close(g_psi, g_u / (high - low))
    assert not torch.allclose(unit.get_value(x, psi), raw.get_value(x, psi))  # raw psi is not u: the option acts
    assert envs.psi_range(rp.Args()) is None  # the default: raw psi, the paper's
    with pytest.raises(ValueError, match=r"--psi-input must be one of \['raw', 'unit'\], got 'z'"):
        envs.psi_range(rp.Args(psi_input="z"))


def test_box_penalty_pulls_the_mean_back_into_the_box(rp):
    """--box-coef: the squared distance of the mean beyond the action box by more than 2 stds, 0 nearer; with the
    coefficient on, the update moves such a mean towards the box, where the paper's loss (coefficient 0) leaves it
    (zero advantages and returns equal to the values: the other terms have no gradient in the mean)."""
    agent = walker_agent(rp)  # std 1 in every dimension, the box [-1, 1]
    x, psi = torch.randn(64, 24), torch.tensor([[2.5, 0.1, 0.005]] * 64)
    assert torch.all(agent.get_action_and_value(x, psi)[4] == 0)  # a fresh mean is ~0, inside the box
    with torch.no_grad():
        agent.actor_mean[-1].bias.copy_(torch.tensor([2.5, -2.5, 0.0, 0.0]))  # 1.5 beyond: within the 2 stds
    assert torch.all(agent.get_action_and_value(x, psi)[4] == 0)
    with torch.no_grad():
        agent.actor_mean[-1].bias.copy_(torch.tensor([5.0, -5.0, 0.0, 0.0]))  # 4 beyond: 2 past the 2 stds
    action, logprob, _, value, excess = agent.get_action_and_value(x, psi)
    np.testing.assert_allclose(excess.detach().numpy(), 8.0, rtol=0.05)  # 2^2 + 2^2
    (g_std,) = torch.autograd.grad(excess.mean(), agent.actor_logstd, allow_unused=True)
    assert g_std is None  # the std is held fixed: the penalty cannot be met by widening it

    def outside_after(box_coef):
        trained = walker_agent(rp)
        trained.load_state_dict(agent.state_dict())
        args = rp.Args(box_coef=box_coef, update_epochs=1, num_minibatches=1, batch_size=64, clip_coef=0.2)
        optimizer = torch.optim.Adam(trained.parameters(), lr=1e-2)
        zero = torch.zeros(64)
        batch = (x, psi, action.detach(), logprob.detach(), zero, value.detach().view(-1), value.detach().view(-1))
        losses = rp.ppo_update(trained, optimizer, batch, args)
        assert losses["beyond_box"] == 1.0 and losses["box_excess"] == pytest.approx(8.0, rel=0.05)
        return trained.get_action_and_value(x, psi)[4].mean().item()

    assert outside_after(0.0) == pytest.approx(8.0, rel=0.05)
    assert outside_after(1.0) < 7.5  # one Adam step of lr 1e-2 on the last layer (64 weights and a bias per dimension)


# -- end to end -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "extra, method",
    [
        pytest.param([], "reparam", marks=SHARED),  # the shared smoke run
        (["--beta", "1.0", "--capture-video"], "reparam-m"),
        (["--bidirectional", "--async-envs", "--box-coef", "0.5"], "reparam-a"),  # the penalty runs end to end
        (["--psi-input", "unit"], "reparam"),
    ],
)
def test_smoke(tmp_path, extra, method, request):
    if extra:
        run([*SMOKE, *extra], tmp_path, "run")
    run_dir = tmp_path / "run" if extra else request.getfixturevalue("smoke_run")
    results = check_run(run_dir, "walker", method, [1000, 2000], 2)
    assert results["args"]["beta"] == (1.0 if "--beta" in extra else 0.0)
    assert results["args"]["box_coef"] == (0.5 if "--box-coef" in extra else 0.0)
    assert results["args"]["psi_input"] == ("unit" if "--psi-input" in extra else "raw")
    agent = load_script(ROOT / "experiments" / "play.py").load_run(str(run_dir / "best.pt"))[0]
    assert (agent.psi_low is not None) == ("--psi-input" in extra)  # a checkpoint rebuilds the agent its run trained
    gifs = sorted((run_dir / "videos").glob("*.gif"))
    if "--capture-video" in extra:
        from PIL import Image

        assert [g.name for g in gifs] == ["eval_1000.gif", "eval_2000.gif"]
        assert Image.open(gifs[0]).n_frames > 10
    else:
        assert not gifs


@SHARED
def test_same_seed_same_result(tmp_path, smoke_run):
    run(SMOKE, tmp_path, "b")
    a, b = (envs.read_results(path / "results.json") for path in (smoke_run, tmp_path / "b"))
    assert a["curriculum_curve"] == b["curriculum_curve"]
    assert a["eval_curve"] == b["eval_curve"]
    assert a["test_episodes"] == b["test_episodes"]
    assert a["extra"]["loss_curve"] == b["extra"]["loss_curve"]
    # the PPO's diagnostics at each E_eval step: the entropy, KL and clip fraction a collapse shows in
    assert [row[0] for row in a["extra"]["loss_curve"]] == [row[0] for row in a["eval_curve"]]
    keys = {"value_loss", "policy_loss", "entropy", "approx_kl", "old_approx_kl", "clipfrac", "explained_variance"}
    keys |= {"box_excess", "beyond_box"}  # the policy mean over 2 stds beyond the action box: squared distance, share of rows
    assert all(set(losses) == keys and 0 <= losses["clipfrac"] <= 1 for _, losses in a["extra"]["loss_curve"])
    assert all(losses["box_excess"] >= 0 and 0 <= losses["beyond_box"] <= 1 for _, losses in a["extra"]["loss_curve"])
    assert a["extra"]["loss_curve"][0][1]["entropy"] == pytest.approx(4 * (0.5 + 0.5 * np.log(2 * np.pi)), abs=0.3)
    # the training episodes' returns between E_evals: 4 envs x 500 steps, episodes of at most 200 steps (>= 8 ended)
    assert a["extra"]["train_curve"] == b["extra"]["train_curve"]
    assert [row[0] for row in a["extra"]["train_curve"]] == [row[0] for row in a["eval_curve"]]
    summaries = [r for _, r in a["extra"]["train_curve"]]
    assert sum(r["n"] for r in summaries) >= 8
    assert all(r["min"] <= r["median"] <= r["max"] and r["min"] <= r["mean"] <= r["max"] for r in summaries if r["n"])


def test_a_resumed_run_keeps_the_training_returns_since_its_last_eval(tmp_path):
    args = [*SMOKE, "--total-timesteps", "4000", "--eval-freq", "2000", "--checkpoint-freq", "1"]
    run(args, tmp_path, "whole")
    last = kill_after_first_checkpoint(SCRIPT, args, tmp_path, "killed")
    # step 1000, between two E_evals: 4 envs x 250 steps with episodes of at most 200 steps, so >= 4 have ended
    assert len(torch.load(last, weights_only=False)["progress"]["returns_since_eval"]) >= 4
    run(["--resume", str(last)], tmp_path, "ignored")
    whole, resumed = (envs.read_results(tmp_path / n / "results.json")["extra"]["train_curve"] for n in ("whole", "killed"))
    assert resumed == whole and [step for step, _ in whole] == [2000, 4000]


@SHARED
def test_killed_run_resumes_to_the_same_result(tmp_path, whole_run):
    last = kill_after_first_checkpoint(SCRIPT, RESUMED, tmp_path, "killed")
    saved = torch.load(last, weights_only=False)
    saved_timers, saved_step = saved["progress"]["timers_s"], saved["global_step"]
    out = run(["--resume", str(last)], tmp_path, "ignored-on-resume")  # no --total-timesteps: the run's own 4000
    assert "resumed" in out.stdout
    whole, resumed = whole_run, envs.read_results(tmp_path / "killed" / "results.json")
    assert resumed["curriculum_curve"] == whole["curriculum_curve"]
    assert resumed["eval_curve"] == whole["eval_curve"]
    assert resumed["test_episodes"] == whole["test_episodes"]
    assert resumed["extra"]["loss_curve"] == whole["extra"]["loss_curve"]
    assert resumed["extra"]["train_curve"] == whole["extra"]["train_curve"]  # the returns since the last E_eval kept
    assert resumed["curriculum_curve"][-1][0] == 4000
    # the phase times go on from the checkpoint's: results.json times the whole run, not only its last process
    assert saved_timers["update"] > 0 and all(resumed["extra"]["timers_s"][k] > v for k, v in saved_timers.items())
    # each process names the machine it trained on from the step it started at
    assert [m["from_step"] for m in whole["extra"]["machines"]] == [0]
    assert [m["from_step"] for m in resumed["extra"]["machines"]] == [0, saved_step] and 0 < saved_step < 4000
    here = envs.machine(0, "cpu")
    for row in resumed["extra"]["machines"]:
        assert row["cpu"] == here["cpu"] and row["cpus"] == here["cpus"] >= 1 and row["gpu"] is None


@SHARED
def test_a_run_stopped_in_its_final_test_resumes_to_the_test_alone(tmp_path, smoke_run):
    """last.pt of the last update, results.json not yet written (a kill during the 500-episode test): the resumed
    run trains no further and writes the results.json the whole run would have, phase times included. The last.pt
    is made as an earlier version wrote it, with the options since retired at their one remaining value."""
    run_dir = copy_run(smoke_run, tmp_path)
    whole = envs.read_results(run_dir / "results.json")
    (run_dir / "results.json").unlink()
    ckpt = envs.load_checkpoint(run_dir / "last.pt")
    ckpt["args"].update(policy="gaussian", norm_reward=False)
    ckpt["reward_scale"] = {"returns": [0.0] * 4, "mean": 0.0, "var": 1.0, "count": 1e-4}
    envs.save_atomic(ckpt, run_dir / "last.pt")
    out = run(["--resume", str(run_dir / "last.pt")], tmp_path, "ignored-on-resume")
    assert "resumed" in out.stdout and "step " not in out.stdout.replace("at step", "")  # no progress line: no update
    resumed = envs.read_results(run_dir / "results.json")
    for key in ("eval_curve", "curriculum_curve", "best_step", "test_episodes", "train_time_s"):
        assert resumed[key] == whole[key], key
    assert resumed["extra"]["timers_s"] == whole["extra"]["timers_s"] and whole["extra"]["timers_s"]["update"] > 0
    assert [m["from_step"] for m in resumed["extra"]["machines"]] == [0, 2000]  # the test's own process adds a row


@SHARED
def test_resume_without_best_pt_is_a_clear_error_before_training(tmp_path, smoke_run):
    """A last.pt carried to another machine without its best.pt: the final test would need it, so say so at once."""
    run_dir = copy_run(smoke_run, tmp_path)
    (run_dir / "best.pt").unlink()
    (run_dir / "results.json").unlink()
    out = run(["--resume", str(run_dir / "last.pt")], tmp_path, "ignored-on-resume", check=False)
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0
    assert "the run's best.pt (step " in out.stderr and f"is not beside it in {run_dir}" in out.stderr
    assert not (run_dir / "results.json").exists()


@SHARED
def test_a_checkpoint_of_a_retired_option_is_refused_by_name(tmp_path, smoke_run):
    """A last.pt of a run made with --policy beta or --norm-reward (options an earlier version had): a one-line error
    that names the option and the commit that has it, before anything runs; at their remaining value they load."""
    assert envs.current_args({"seed": 3, "policy": "gaussian", "norm_reward": False}, "x") == {"seed": 3}
    run_dir = copy_run(smoke_run, tmp_path)
    (run_dir / "results.json").unlink()
    ckpt = envs.load_checkpoint(run_dir / "last.pt")
    for option, flag in (({"policy": "beta"}, "--policy beta"), ({"norm_reward": True}, "--norm-reward")):
        envs.save_atomic({**ckpt, "args": {**ckpt["args"], **option}}, run_dir / "last.pt")
        out = run(["--resume", str(run_dir / "last.pt")], tmp_path, "ignored-on-resume", check=False)
        assert out.returncode == 2 and out.stderr.strip().count("\n") == 0, out.stderr
        assert f"was trained with {flag}, which this version no longer has (commit " in out.stderr
    assert not (run_dir / "results.json").exists()


@SHARED
def test_a_checkpoint_older_than_an_option_resumes_with_the_behaviour_it_had(rp, tmp_path, smoke_run):
    """A last.pt saved before --bound-rule and --beta-pull existed trained under the paper's rule with the paper's
    sign: it resumes so, not under today's default (normalized); one that names its rule keeps it."""
    run_dir = copy_run(smoke_run, tmp_path)
    ckpt = envs.load_checkpoint(run_dir / "last.pt")
    assert ckpt["args"]["bound_rule"] == "normalized" and rp.Args().bound_rule == "normalized"
    old = {k: v for k, v in ckpt["args"].items() if k not in ("bound_rule", "beta_pull")}
    envs.save_atomic({**ckpt, "args": old}, run_dir / "last.pt")
    args, _ = envs.resume_args(rp.Args(resume=str(run_dir / "last.pt")), rp.Args)
    assert args.bound_rule == "paper" and args.beta_pull is False
    assert args.curriculum_lr == ckpt["args"]["curriculum_lr"]  # saved values stay the run's own
    envs.save_atomic(ckpt, run_dir / "last.pt")
    assert envs.resume_args(rp.Args(resume=str(run_dir / "last.pt")), rp.Args)[0].bound_rule == "normalized"


def test_phase_timer_adds_to_a_resumed_runs_totals():
    timer = envs.PhaseTimer(["env", "eval"], {"eval": 5.0})
    timer.lap()
    timer.lap("eval")
    assert timer.totals["env"] == 0.0 and 5.0 <= timer.totals["eval"] < 5.5
    assert 0.0 <= timer.this_process("eval") < 0.5  # what the SPS of this process discounts


@pytest.mark.parametrize(
    "bad, needle",
    [
        (["--num-envs", "0"], "--num-envs must be > 0, got 0"),
        (["--num-minibatches", "501"], "--num-minibatches must be <= 500 (batch size 1000: minibatches of >= 2"),
        (["--curriculum-lr-ratio", "1", "2"], "--curriculum-lr-ratio needs 3"),
        (["--init-bound", "2.5", "0.5", "0.0"], "rho=0.5 is outside the curriculum range [0, 0.2]"),
        (["--beta", "-1"], "--beta must be >= 0"),
        (["--box-coef", "-0.1"], "--box-coef must be >= 0, got -0.1"),
        (["--bound-rule", "normalized", "--curriculum-lr", "0"], "--curriculum-lr must be > 0, got 0.0"),
    ],
)
def test_bad_cli_input_is_one_clear_line(rp, tmp_path, capsys, bad, needle):
    """In this process (the corrupt-checkpoint and missing-best.pt tests run the CLI's errors in a subprocess)."""
    code, err = helpers.cli_error(rp, [*SMOKE, *bad, "--runs-dir", str(tmp_path)], capsys)
    assert code == 2 and err.strip().count("\n") == 0 and needle in err, err
    assert not list(tmp_path.iterdir())  # refused before the run directory exists


def test_a_second_trainer_on_a_run_directory_is_refused(rp, tmp_path, capsys):
    """A resubmitted job or a second --resume beside a running trainer would write the same files. The second
    trainer runs in this process."""
    args = [*SMOKE, "--total-timesteps", "200000", "--eval-freq", "100000"]
    cmd = [sys.executable, str(SCRIPT), *args, "--runs-dir", str(tmp_path), "--run-name", "run"]
    first = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert first.stdout.readline().startswith("step ")  # training, with the directory locked
        code, err = helpers.cli_error(rp, [*SMOKE, "--runs-dir", str(tmp_path), "--run-name", "run"], capsys)
        assert code == 2 and err.strip().count("\n") == 0, err
        assert f"{tmp_path / 'run'} is in use by another trainer (pid {first.pid} on " in err
    finally:
        first.kill()
        first.wait()
    envs.training.lock_run_dir(str(tmp_path / "run"))  # a killed trainer holds no lock (this process takes it now)


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    bad = tmp_path / "last.pt"
    bad.write_bytes(b"not a checkpoint")
    out = run(["--resume", str(bad)], tmp_path, "bad", check=False)
    assert out.returncode == 2 and f"cannot read checkpoint {bad}" in out.stderr
    assert out.stderr.strip().count("\n") == 0


@SHARED
def test_results_json_is_plain_json(smoke_run):
    data = json.loads((smoke_run / "results.json").read_text())
    assert data["best_step"] in (1000, 2000) and data["train_time_s"] > 0
    here = envs.machine(0, "cpu")  # the final test names its own CPU: its episodes are bit-exact on that kind
    assert data["extra"]["test_machine"]["cpu"] == here["cpu"] and data["extra"]["test_machine"]["from_step"] == 2000


def test_a_resume_on_another_kind_of_cpu_says_so(capsys, monkeypatch):
    progress = {}
    first = envs.note_machine(progress, 0, "cpu")
    assert "other_kind_than_start" not in first and capsys.readouterr().err == ""
    again = envs.note_machine(progress, 5000, "cpu")  # the same kind: nothing to say
    assert "other_kind_than_start" not in again and capsys.readouterr().err == ""
    progress["machines"][0] = {**first, "cpu": "Intel(R) Xeon(R) Platinum 8480+", "torch_cpu_capability": "AVX512"}
    other = envs.note_machine(progress, 9000, "cpu")
    err = capsys.readouterr().err
    assert other["other_kind_than_start"] is True and [r["from_step"] for r in progress["machines"]] == [0, 5000, 9000]
    assert "started on Intel(R) Xeon(R) Platinum 8480+ (AVX512) and goes on from step 9000 on" in err


def test_ctrl_c_finishes_the_update_writes_last_pt_and_resumes(tmp_path):
    """SIGINT to the whole process group (as a terminal sends it), async env workers included."""
    args = [*SMOKE, "--total-timesteps", "6000", "--checkpoint-freq", "100", "--async-envs"]
    cmd = [sys.executable, str(SCRIPT), *args, "--runs-dir", str(tmp_path), "--run-name", "run"]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    first_line = proc.stdout.readline()  # the progress line after the first update
    assert first_line.startswith("step 1000/6000"), first_line
    os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "continue with --resume" in stderr and "Traceback" not in stderr
    last = tmp_path / "run" / "last.pt"
    assert last.exists() and not (tmp_path / "run" / "results.json").exists()
    step = torch.load(last, weights_only=False)["global_step"]
    assert 1000 <= step < 6000
    run(["--resume", str(last), "--total-timesteps", "6000"], tmp_path, "ignored")
    assert envs.read_results(tmp_path / "run" / "results.json")["curriculum_curve"][-1][0] == 6000


def test_every_training_episode_draws_psi_from_the_curriculum(rp, tmp_path, monkeypatch):
    """The first reset consumes the queued psi: each env's second episode must get a fresh draw, not the default."""
    seen = []  # the psi of every training step, from the batches PPO updates on
    real = rp.ppo_update
    monkeypatch.setattr(
        rp, "ppo_update", lambda agent, opt, batch, args: seen.append(batch[1].numpy()) or real(agent, opt, batch, args)
    )
    args = rp.Args(total_timesteps=1000, eval_episodes=1, test_episodes=1, eval_envs=1, max_episode_steps=60, seed=4)
    path = rp.main(rp.Args(**{**vars(args), "runs_dir": str(tmp_path), "run_name": "run"}))
    bound = envs.read_results(path)["curriculum_curve"][-1][1]
    psi = np.concatenate(seen)
    assert len(psi) == 1000 and len(np.unique(psi, axis=0)) >= 16  # 4 envs x episodes of at most 60 steps: >= 4 x 5
    space = envs.param_space("walker")
    upper = np.array([bound[f"upper_{n}"] for n in space.names], dtype=np.float32)
    assert np.all(psi <= upper) and np.all(psi >= space.low.astype(np.float32))


POISON = """
import runpy, sys, torch
real, calls = torch.nn.utils.clip_grad_norm_, [0]
def poisoned(params, max_norm, *a, **k):  # NaN gradients from the {n}th minibatch on: the NaN guard must stop the run
    params, calls[0] = list(params), calls[0] + 1
    if calls[0] >= {n}:
        for p in params:
            p.grad.fill_(float("nan"))
    return real(params, max_norm, *a, **k)
torch.nn.utils.clip_grad_norm_ = poisoned
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


@pytest.mark.parametrize("first_bad_update", [1, 2])
def test_nan_guard_names_what_exists_and_flushes_tensorboard(tmp_path, first_bad_update):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    n = 1 + (first_bad_update - 1) * 16 * 10  # 16 minibatches x 10 epochs per update
    args = [*SMOKE, "--total-timesteps", "3000", "--checkpoint-freq", "1", "--runs-dir", str(tmp_path), "--run-name", "run"]
    cmd = [sys.executable, "-c", POISON.replace("{n}", str(n)), str(SCRIPT), *args]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=300)
    assert out.returncode == 1 and out.stderr.count("\n") == 1, out.stderr
    assert f"non-finite loss, values or weights after the update at step {1000 * first_bad_update}" in out.stderr
    last = tmp_path / "run" / "last.pt"
    if first_bad_update == 1:
        assert "no checkpoint was written yet" in out.stderr and not last.exists()
    else:
        assert f"the last good checkpoint is {last} (step 1000)" in out.stderr
    events = EventAccumulator(str(tmp_path / "run"))
    events.Reload()
    assert events.Scalars("charts/episodic_return")  # written before the error and flushed at exit


@SHARED
def test_sigterm_writes_last_pt_exits_143_and_resumes_exactly(tmp_path, whole_run):
    """A cluster's pre-emption notice (SIGTERM): finish the update, write last.pt, exit 128 + 15; the resumed run
    ends as an uninterrupted one (whose checkpoints, every update, change nothing of its record)."""
    args = [*RESUMED, "--checkpoint-freq", "100"]  # no checkpoint but the one the signal asks for
    cmd = [sys.executable, str(SCRIPT), *args, "--runs-dir", str(tmp_path), "--run-name", "run"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().startswith("step 1000/4000")  # the progress line after the first update
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr
    assert "SIGTERM: finishing this update" in stderr and "Traceback" not in stderr
    last = tmp_path / "run" / "last.pt"
    assert last.exists() and not (tmp_path / "run" / "results.json").exists()
    # the signal came during update 2, whose E_eval is due: skipped (a stop takes one update), left to the resume
    saved = torch.load(last, weights_only=False)
    assert saved["global_step"] == 2000 and saved["eval_pending"] is True
    assert [s for s, _, _ in saved["progress"]["eval_curve"]] == [1000]
    run(["--resume", str(last)], tmp_path, "ignored")
    whole, resumed = whole_run, envs.read_results(tmp_path / "run" / "results.json")
    assert resumed["curriculum_curve"] == whole["curriculum_curve"] and resumed["eval_curve"] == whole["eval_curve"]
    assert resumed["test_episodes"] == whole["test_episodes"]
