"""baselines/{vanilla,random_sampling,manual,frontier,reverse}.py: the curriculum rules, state round trips, env defaults,
bad input, and a smoke run of every script on both envs."""

import os
import shutil
import sys

import helpers
import numpy as np
import pytest
import torch
import tyro
from helpers import ROOT, check_run, kill_after_first_checkpoint, load_script, run_script

import envs

METHODS = {"vanilla": "vanilla", "random_sampling": "random", "manual": "manual", "frontier": "frontier", "reverse": "reverse"}
ENVS = ["carracing", "walker"]
SMOKE = ["--total-timesteps", "2000", "--eval-freq", "1000", "--eval-episodes", "1", "--test-episodes", "2"]
SMOKE += ["--max-episode-steps", "100", "--eval-envs", "2"]
# CarRacing: the Nature-CNN update and the subprocess round trips dominate a smoke run (8.7 s like this, 11.6 s with
# 2 epochs of 4 minibatches on 2 async envs); the default PPO settings are the Reparam tests' business
FAST_CNN = ["--update-epochs", "1", "--num-minibatches", "2", "--async-envs", "False", "--torch-threads", "1"]


@pytest.fixture(scope="module")
def bl():
    return {name: load_script(ROOT / "baselines" / f"{name}.py") for name in METHODS}


def make(module, env, **kw):
    return module.Curriculum(module.Args(env=env, **kw))


@pytest.fixture(scope="module")
def agents(bl):
    """One agent per env, built by a baseline's make_agent (the CNN's orthogonal init takes ~0.7 s: build it once)."""
    m, out = bl["frontier"], {}
    for env, e in (("carracing", envs.CarRacingObstacles()), ("walker", envs.BipedalWalkerTerrain())):
        torch.manual_seed(0)
        out[env] = m.make_agent(m.Args(env=env), e.observation_space, e.action_space)
    assert isinstance(out["carracing"], m.CNNAgent) and isinstance(out["walker"], m.MLPAgent)
    return out


def batch(env, n):
    """n random observations x of the env (images stay uint8)."""
    gen = torch.Generator().manual_seed(0)
    if env == "carracing":
        return torch.randint(0, 256, (n, 96, 96, 3), generator=gen, dtype=torch.uint8)
    return torch.randn(n, 24, generator=gen)


def toy_value(a, b):
    """V(x, psi) = sum_j a_j psi_j^2 + x . b, whose gradient in psi is 2 a psi."""
    return lambda x, psi: ((a * psi**2).sum(1) + x @ b).unsqueeze(1)


def toy_problem(seed=1, n=200):
    gen = torch.Generator().manual_seed(seed)
    a, b = torch.tensor([0.5, -3.0, 7.0], dtype=torch.float64), torch.randn(4, generator=gen, dtype=torch.float64)
    x, z = torch.randn(n, 4, generator=gen, dtype=torch.float64), torch.rand(n, 3, generator=gen, dtype=torch.float64)
    as_t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    sp = envs.param_space("walker")
    return a, b, x, z, as_t(sp.low), as_t(sp.high)


# -- env-dependent defaults -----------------------------------------------------------------------------------
@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("name", METHODS)
def test_args_take_the_envs_defaults(bl, name, env):
    m = bl[name]
    args = m.Args(env=env)
    assert args.env == env and args.env_id == envs.ENV_IDS[env]
    # CarRacing: the stable PPO (lr 1e-4 annealed) for every method; the walker: the paper's (3e-4, constant)
    assert (args.learning_rate, args.anneal_lr, args.async_envs, args.torch_threads) == (
        {"carracing": 1e-4, "walker": 3e-4}[env],
        env == "carracing",
        env == "carracing",
        2 if env == "carracing" else 1,
    )
    if name in ("frontier", "reverse"):
        sp = envs.param_space(env)
        # the bound rule of the env's Reparam script, normalized on both (one lr, ratios 1)
        assert args.bound_rule == "normalized"
        assert args.curriculum_lr == 0.01 and args.curriculum_lr_ratio == (1.0,) * sp.dim
        paper = m.Args(env=env, bound_rule="paper")
        assert paper.curriculum_lr == 2e-4
        assert paper.curriculum_lr_ratio == {"carracing": (1.0, 8.0), "walker": (2.0, 4.0, 1.0)}[env]
        envs.check_args(paper, m.curriculum_checks)
        assert args.beta == (1.0 if env == "carracing" else 0.0)
        bound = sp.init_bound if name == "frontier" else sp.reverse_init_bound
        assert args.init_bound == tuple(bound.tolist())
    if name == "frontier":
        assert args.delta == {"carracing": (0.001, 0.0001), "walker": (0.001, 0.0001, 0.0001)}[env]
    envs.check_args(args, m.curriculum_checks)  # the defaults are valid
    if name in ("frontier", "reverse"):
        norm = m.Args(env=env, bound_rule="normalized")
        assert norm.curriculum_lr == 0.01 and norm.curriculum_lr_ratio == (1.0,) * envs.param_space(env).dim
        envs.check_args(norm, m.curriculum_checks)
    assert m.Args(env=env, learning_rate=1e-3, async_envs=False).learning_rate == 1e-3
    assert m.Args(env=env, async_envs=False).async_envs is False
    assert m.Args(env=env, anneal_lr=env != "carracing").anneal_lr is (env != "carracing")
    assert m.method_name(args) == METHODS[name]
    with pytest.raises(envs.UsageError, match="--env must be one of"):
        m.Args(env="mars")  # Args built in Python: tyro would reject it on the command line


@pytest.mark.parametrize("env", ENVS)
def test_psi_input_unit_gives_make_agent_the_curriculum_range(bl, env):
    m, sp = bl["random_sampling"], envs.param_space(env)
    e = envs.CarRacingObstacles() if env == "carracing" else envs.BipedalWalkerTerrain()
    assert m.make_agent(m.Args(env=env), e.observation_space, e.action_space).psi_low is None  # the default: raw psi
    agent = m.make_agent(m.Args(env=env, psi_input="unit"), e.observation_space, e.action_space)
    corners = torch.as_tensor(np.stack([sp.low, sp.high]), dtype=torch.float32)
    np.testing.assert_allclose(agent.psi_in(corners), [[0.0] * sp.dim, [1.0] * sp.dim])


# -- Vanilla, Random, Manual ----------------------------------------------------------------------------------
@pytest.mark.parametrize("env", ENVS)
def test_vanilla_trains_on_the_default_only(bl, env):
    cur, sp = make(bl["vanilla"], env), envs.param_space(env)
    assert cur.update(None, None, 1, 10) == {}
    np.testing.assert_array_equal(cur.sample(50), np.tile(sp.default, (50, 1)))
    assert list(cur.summary().values()) == sp.default.tolist()


@pytest.mark.parametrize("env", ENVS)
def test_random_covers_the_whole_range(bl, env):
    cur, sp = make(bl["random_sampling"], env), envs.param_space(env)
    psi = cur.sample(20_000)
    width = sp.high - sp.low
    assert np.all(psi >= sp.low) and np.all(psi <= sp.high)
    assert np.all(psi.min(0) - sp.low < 0.001 * width) and np.all(sp.high - psi.max(0) < 0.001 * width)
    assert np.all(np.abs(psi.mean(0) - (sp.low + sp.high) / 2) < 0.01 * width)  # 4 standard errors
    assert cur.update(None, None, 1, 10) == {}


@pytest.mark.parametrize("fraction", [1.0, 0.5])
@pytest.mark.parametrize("env", ENVS)
def test_manual_bound_is_linear_and_reaches_psi_max_at_the_fraction(bl, env, fraction):
    cur, sp, T = make(bl["manual"], env, manual_fraction=fraction), envs.param_space(env), 20
    np.testing.assert_array_equal(cur.psi_t, sp.low)  # t = 0
    bounds = [cur.psi_t]
    for t in range(1, T + 1):
        log = cur.update(None, None, t, T)
        assert log["progress"] == pytest.approx(min(1.0, t / (fraction * T)))
        bounds.append(cur.psi_t)
        psi = cur.sample(200)
        assert np.all(psi >= sp.low) and np.all(psi <= cur.psi_t)
    bounds, t_full = np.array(bounds), int(fraction * T)
    np.testing.assert_allclose(np.diff(bounds[: t_full + 1], axis=0), np.tile((sp.high - sp.low) / t_full, (t_full, 1)))
    np.testing.assert_array_equal(bounds[t_full:], np.tile(sp.high, (T - t_full + 1, 1)))  # exactly psi_max from then on
    assert np.all(bounds[t_full - 1] < sp.high)


# -- Frontier -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("env", ENVS)
def test_frontier_samples_lie_in_the_window_below_psi_t(bl, env):
    cur, sp = make(bl["frontier"], env), envs.param_space(env)
    for psi_t in (sp.init_bound, (sp.low + sp.high) / 2, sp.high):
        cur.psi_t = np.array(psi_t)
        psi = cur.sample(5000)
        assert np.all(psi >= cur.psi_t - cur.delta) and np.all(psi < cur.psi_t)
        assert np.all(psi.max(0) - psi.min(0) > 0.99 * cur.delta)  # and fill it


def test_frontier_dpsi_i_dpsi_t_is_one(bl):
    fr = bl["frontier"]
    psi_min, psi_max = torch.tensor([2.0, 0.0, 0.0]), torch.tensor([3.0, 0.2, 0.01])
    psi_t, delta = torch.tensor([2.3, 0.05, 0.004], requires_grad=True), torch.tensor([0.001, 0.0001, 0.0001])
    psi_i = fr.frontier_window(psi_t, torch.rand(5, 3), delta, psi_min, psi_max)
    for i in range(5):
        for j in range(3):
            (grad,) = torch.autograd.grad(psi_i[i, j], psi_t, retain_graph=True)
            torch.testing.assert_close(grad, torch.eye(3)[j])


@pytest.mark.parametrize("beta", [0.0, 1.0])
def test_frontier_gradient_matches_the_closed_form(bl, beta):
    a, b, x, z, psi_min, psi_max = toy_problem()
    psi_t, psi_prev = (
        torch.tensor([2.3, 0.05, 0.004], dtype=torch.float64),
        torch.tensor([2.2, 0.04, 0.002], dtype=torch.float64),
    )
    delta = torch.tensor([0.001, 0.0001, 0.0001], dtype=torch.float64)
    L, g = bl["frontier"].frontier_gradient(toy_value(a, b), x, z, psi_t, psi_prev, psi_min, psi_max, delta, beta)
    psi_i, psi_i_prev = psi_t - delta + z * delta, psi_prev - delta + z * delta
    # Reparam's dL/dpsi_t[j] with dpsi_i/dpsi_t = 1 in place of z_i: 1/n sum_i (dV/dpsi_i[j] - 2 beta (psi_i - psi_i_prev)[j])
    torch.testing.assert_close(g, (2 * a * psi_i - 2 * beta * (psi_i - psi_i_prev)).mean(0))
    value = (a * psi_i**2).sum(1) + x @ b
    torch.testing.assert_close(L, (value - beta * ((psi_i - psi_i_prev) ** 2).sum(1)).mean())


def test_frontier_window_is_clipped_at_psi_min(bl):
    fr = bl["frontier"]
    a, b, x, z, psi_min, psi_max = toy_problem()
    delta = torch.tensor([0.001, 0.0001, 0.0001], dtype=torch.float64)
    psi_t = psi_min + delta / 2  # half the window lies below psi_min
    psi_i = fr.frontier_window(psi_t, z, delta, psi_min, psi_max)
    assert torch.all(psi_i >= psi_min) and torch.all(psi_i < psi_t) and torch.any(psi_i == psi_min)
    np.testing.assert_array_equal(fr.frontier_window(psi_t.numpy(), z.numpy(), delta.numpy(), psi_min.numpy(), 9.0), psi_i)
    _, g = fr.frontier_gradient(toy_value(a, b), x, z, psi_t, psi_t, psi_min, psi_max, delta, 0.0)
    inside = (psi_t - delta + z * delta >= psi_min).double()  # a clipped psi_i does not move with psi_t
    torch.testing.assert_close(g, (2 * a * psi_i * inside).mean(0))


def test_frontier_bound_step_is_reparams_unidirectional_rule(bl):
    fr, sp = bl["frontier"], envs.param_space("walker")
    psi_t, lr, alpha = np.array([2.5, 0.05, 0.0099]), np.array([4e-4, 8e-4, 2e-4]), 1.5
    new = fr.bound_step(psi_t, np.array([-10.0, 3.0, -1e9]), lr, alpha, sp.low, sp.high)
    eta = (psi_t - sp.low) / (sp.high - sp.low)
    assert new[0] == pytest.approx(psi_t[0] + lr[0] / alpha * eta[0] * 10.0)
    assert new[1] == psi_t[1] and new[2] == sp.high[2]  # g >= 0: unchanged; a huge step is clipped at psi_max


# -- Reverse --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("env", ENVS)
def test_reverse_samples_lie_between_psi_t_and_psi_max(bl, env):
    cur, sp = make(bl["reverse"], env), envs.param_space(env)
    for psi_t in (sp.reverse_init_bound, (sp.low + sp.high) / 2, sp.low):
        cur.psi_t = np.array(psi_t)
        psi = cur.sample(5000)
        assert np.all(psi >= cur.psi_t) and np.all(psi <= sp.high)
        assert np.all(psi.max(0) - psi.min(0) > 0.99 * (sp.high - cur.psi_t))


def test_reverse_dpsi_i_dpsi_t_is_one_minus_z(bl):
    psi_max, psi_t = torch.tensor([3.0, 0.2, 0.01]), torch.tensor([2.9, 0.18, 0.009], requires_grad=True)
    z = torch.rand(5, 3, generator=torch.Generator().manual_seed(0))
    for i in range(5):  # through the script's own objective, with V = n * psi_i[j] of sample i only: g = dpsi_i[j]/dpsi_t
        for j in range(3):
            value_fn = lambda x, psi, i=i, j=j: 5 * (psi[:, j] * (torch.arange(5) == i)).unsqueeze(1)  # noqa: E731
            _, g = bl["reverse"].reverse_gradient(value_fn, torch.zeros(5, 1), z, psi_t, psi_t, psi_max, 0.0)
            torch.testing.assert_close(g, (1 - z[i, j]) * torch.eye(3)[j])


@pytest.mark.parametrize("beta", [0.0, 1.0])
def test_reverse_gradient_matches_the_closed_form(bl, beta):
    a, b, x, z, psi_min, psi_max = toy_problem()
    psi_t, psi_prev = (
        torch.tensor([2.8, 0.15, 0.008], dtype=torch.float64),
        torch.tensor([2.9, 0.18, 0.009], dtype=torch.float64),
    )
    L, g = bl["reverse"].reverse_gradient(toy_value(a, b), x, z, psi_t, psi_prev, psi_max, beta)
    psi_i, psi_i_prev = psi_t + z * (psi_max - psi_t), psi_prev + z * (psi_max - psi_prev)
    # dL/dpsi_t[j] = 1/n sum_i (dV/dpsi_i[j] - 2 beta (psi_i - psi_i_prev)[j]) (1 - z_i[j])
    torch.testing.assert_close(g, ((2 * a * psi_i - 2 * beta * (psi_i - psi_i_prev)) * (1 - z)).mean(0))
    value = (a * psi_i**2).sum(1) + x @ b
    torch.testing.assert_close(L, (value - beta * ((psi_i - psi_i_prev) ** 2).sum(1)).mean())


def test_reverse_bound_only_moves_down(bl):
    rv, sp = bl["reverse"], envs.param_space("walker")
    lr, rng = np.array([4e-4, 8e-4, 2e-4]), np.random.default_rng(0)
    for _ in range(500):  # any sign and size of g
        psi_t = sp.low + rng.random(3) * (sp.high - sp.low)
        g = rng.standard_normal(3) * 10.0 ** rng.uniform(-3, 9, 3)
        new = rv.lower_bound_step(psi_t, g, lr, 1.0 + rng.random(), sp.low, sp.high)
        assert np.all(new <= psi_t) and np.all(new >= sp.low)
        assert np.all(new[g >= 0] == psi_t[g >= 0])
    psi_t, g, alpha = np.array([2.9, 0.18, 0.009]), np.array([-10.0, 3.0, -1e9]), 1.5
    new = rv.lower_bound_step(psi_t, g, lr, alpha, sp.low, sp.high)
    eta = (sp.high - psi_t) / (sp.high - sp.low)
    assert new[0] == pytest.approx(psi_t[0] - lr[0] / alpha * eta[0] * 10.0)
    assert new[1] == psi_t[1] and new[2] == sp.low[2]  # clipped at psi_min


# -- the normalized bound rule (as Reparam's: tests/test_reparam_walker.py) -----------------------------------
def u_trajectory(m, rule, width_factor=1.0, value_scale=1.0, **kw):
    return helpers.u_trajectory(m.Curriculum(m.Args(env="walker", seed=0, bound_rule=rule, **kw)), width_factor, value_scale)


@pytest.mark.parametrize("name", ["frontier", "reverse"])
def test_normalized_rule_does_not_depend_on_units_or_the_scale_of_v(bl, name):
    m, v = bl[name], 1.0 if name == "frontier" else -1.0  # -1: a toy whose value falls where Reverse's bound is
    base = u_trajectory(m, "normalized", value_scale=v)
    assert abs(base[-1, 0] - base[0, 0]) > 0.005  # f moved (else the test would be empty)
    np.testing.assert_allclose(u_trajectory(m, "normalized", 100.0, v), base, rtol=0, atol=1e-6)
    np.testing.assert_allclose(u_trajectory(m, "normalized", value_scale=1000.0 * v), base, rtol=0, atol=1e-6)
    paper, paper_wide = u_trajectory(m, "paper", value_scale=v), u_trajectory(m, "paper", 100.0, v)
    assert abs(paper[-1, 0] - paper[0, 0]) > 100 * abs(paper_wide[-1, 0] - paper_wide[0, 0])
    capped = u_trajectory(m, "normalized", value_scale=1e6 * v, curriculum_lr=50.0)
    steps = np.abs(np.diff(capped, axis=0))
    assert m.MAX_STEP + 1e-12 >= steps.max() > 0.05 and np.all(capped >= 0) and np.all(capped <= 1)


# -- gradient curricula on the real agents, and every curriculum's state round trip ---------------------------
@pytest.mark.parametrize("rule", ["paper", "normalized"])
@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("name", ["frontier", "reverse"])
def test_curriculum_update_only_moves_psi_t(bl, agents, name, env, rule):
    m, sp = bl[name], envs.param_space(env)
    agent, b_x = agents[env], batch(env, 400)
    before = [p.detach().clone() for p in agent.parameters()]
    cur = make(m, env, bound_rule=rule)
    init = cur.psi_t.copy()
    log = cur.update(agent, b_x, iteration=1, num_iterations=1000)
    assert all(torch.equal(p, q) for p, q in zip(before, agent.parameters()))
    assert all(p.grad is None for p in agent.parameters())
    assert log["alpha_t"] == pytest.approx(1.001) and np.isfinite(log["objective"])
    assert np.all(cur.psi_t >= init) if name == "frontier" else np.all(cur.psi_t <= init)
    assert np.all(sp.low <= cur.psi_t) and np.all(cur.psi_t <= sp.high)
    np.testing.assert_array_equal(cur.psi_prev, init)
    assert set(cur.summary()) == {f"{'upper' if name == 'frontier' else 'lower'}_{n}" for n in sp.names} | {
        f"grad_{n}" for n in sp.names
    }


@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("name", METHODS)
def test_curriculum_state_round_trip(bl, agents, name, env, tmp_path):
    m = bl[name]
    agent, b_x = agents[env], batch(env, 50)
    kw = {"n_critic_samples": 20, "bound_rule": "normalized"} if name in ("frontier", "reverse") else {}  # cheap CNN
    cur = make(m, env, seed=3, **kw)
    cur.update(agent, b_x, 1, 10)
    cur.sample(7)
    torch.save(cur.state_dict(), tmp_path / "c.pt")  # as in last.pt
    other = make(m, env, seed=99, **kw)
    other.load_state_dict(torch.load(tmp_path / "c.pt", weights_only=False))
    assert other.summary() == cur.summary() and other.describe() == cur.describe()
    np.testing.assert_array_equal(other.sample(5), cur.sample(5))
    assert other.update(agent, b_x, 2, 10) == cur.update(agent, b_x, 2, 10)
    assert other.summary() == cur.summary()
    np.testing.assert_array_equal(other.sample(5), cur.sample(5))


@pytest.mark.parametrize("name", METHODS)
def test_anneal_lr_is_a_flag_with_the_envs_default(bl, name, monkeypatch):
    monkeypatch.setitem(sys.modules, bl[name].__name__, bl[name])
    cli = lambda *argv: tyro.cli(bl[name].Args, args=list(argv))  # noqa: E731
    assert cli("--env", "carracing").anneal_lr is True and cli("--env", "walker").anneal_lr is False
    assert cli("--env", "carracing", "--no-anneal-lr").anneal_lr is False  # the paper's constant rate
    assert cli("--env", "walker", "--anneal-lr").anneal_lr is True


# -- bad input ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", METHODS)
def test_env_is_required_and_checked(bl, name, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, bl[name].__name__, bl[name])  # tyro reads the field docstrings from the source
    for argv in (["--env", "cartpole"], []):
        with pytest.raises(SystemExit) as e:
            tyro.cli(bl[name].Args, args=argv)
        assert e.value.code != 0
        err = capsys.readouterr().err
        assert "--env" in err and "carracing" in err and "walker" in err


def test_bad_env_on_the_command_line_names_the_options(tmp_path):
    out = run_script(ROOT / "baselines" / "vanilla.py", ["--env", "cartpole"], tmp_path, "bad", check=False)
    assert out.returncode != 0 and "cartpole" in out.stderr and "carracing" in out.stderr and "walker" in out.stderr


@pytest.mark.parametrize(
    "name, env, bad, needle",
    [
        ("manual", "walker", {"manual_fraction": 0.0}, "--manual-fraction must be in (0, 1], got 0.0"),
        (
            "frontier",
            "carracing",
            {"delta": (0.001,)},
            "--delta needs 2 values > 0 and no wider than the curriculum range, got (0.001,)",
        ),
        ("frontier", "walker", {"delta": (0.001, 0.0, 0.0001)}, "--delta needs 3 values"),
        ("frontier", "walker", {"curriculum_lr_ratio": (1.0, 2.0)}, "--curriculum-lr-ratio needs 3"),
        ("reverse", "walker", {"init_bound": (2.9, 0.5, 0.0)}, "rho=0.5 is outside the curriculum range [0, 0.2]"),
        ("reverse", "carracing", {"beta": -1.0}, "--beta must be >= 0"),
        ("vanilla", "walker", {"bf16": True}, "--bf16 is for the Nature CNN (--env carracing), got True"),
    ],
)
def test_bad_curriculum_arguments_are_one_clear_line(bl, name, env, bad, needle):
    m = bl[name]
    with pytest.raises(envs.UsageError) as e:
        envs.check_args(m.Args(env=env, **bad), m.curriculum_checks)
    assert needle in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize(
    "avx512_bf16, amx, cuda, warned",
    [(False, False, False, True), (True, False, False, False), (False, True, False, False), (False, False, True, False)],
)
def test_bf16_warns_where_it_would_be_emulated(bl, monkeypatch, capsys, avx512_bf16, amx, cuda, warned):
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    m = bl["vanilla"]
    for bf16 in (False, True):
        envs.check_args(m.Args(env="carracing", bf16=bf16, cuda=True), m.curriculum_checks)
        err = capsys.readouterr().err
        assert ("warning: --bf16 on a CPU without bfloat16 units" in err) is (bf16 and warned), err


@pytest.mark.skipif(shutil.which("lscpu") is None, reason="needs lscpu to compare with")
def test_machine_names_the_cpu_as_lscpu_does():
    import subprocess

    out = subprocess.run(["lscpu"], capture_output=True, text=True, env={**os.environ, "LC_ALL": "C"}).stdout
    lscpu = {k.strip(): v.strip() for k, _, v in (line.partition(":") for line in out.splitlines())}
    row = envs.machine(5000, "cpu")
    assert row["from_step"] == 5000 and row["gpu"] is None and 1 <= row["cpus"] <= os.cpu_count()
    assert row["cpu"] == lscpu["Model name"] and row["cpu_family_model"] == [lscpu.get("CPU family"), lscpu.get("Model")]
    assert row["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()


def test_bad_curriculum_argument_exits_2_with_one_line(tmp_path):
    out = run_script(
        ROOT / "baselines" / "manual.py", ["--env", "walker", "--manual-fraction", "2"], tmp_path, "x", check=False
    )
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0
    assert "manual.py: error: --manual-fraction must be in (0, 1], got 2.0" in out.stderr


# -- end to end -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("name", METHODS)
def test_smoke(bl, tmp_path, name, env):
    run_script(
        ROOT / "baselines" / f"{name}.py", ["--env", env, *SMOKE, *(FAST_CNN if env == "carracing" else [])], tmp_path, "run"
    )
    results = check_run(tmp_path / "run", env, METHODS[name], [1000, 2000], 2)
    args, sp = results["args"], envs.param_space(env)
    assert args["env"] == env and args["env_id"] == envs.ENV_IDS[env]
    assert (args["learning_rate"], args["anneal_lr"]) == {"carracing": (1e-4, True), "walker": (3e-4, False)}[env]
    steps = [s for s, _ in results["curriculum_curve"]]
    side = "lower" if name == "reverse" else "upper"
    bounds = np.array([[summary[f"{side}_{n}"] for n in sp.names] for _, summary in results["curriculum_curve"]])
    assert steps == [1000, 2000]
    if name == "vanilla":
        np.testing.assert_array_equal(bounds, [sp.default] * 2)
    elif name == "random_sampling":
        np.testing.assert_array_equal(bounds, [sp.high] * 2)
    elif name == "manual":  # linear in steps: half way after 1000 of 2000 steps, psi_max at the end
        np.testing.assert_allclose(bounds, [(sp.low + sp.high) / 2, sp.high])
    elif name == "frontier":
        assert np.all(bounds[0] >= sp.init_bound) and np.all(bounds[1] >= bounds[0])
    else:
        assert np.all(bounds[0] <= sp.reverse_init_bound) and np.all(bounds[1] <= bounds[0])


def test_killed_frontier_run_resumes_to_the_same_result(tmp_path):
    """The baselines' own part of resume: the saved Args (with --env and the filled defaults) and the teacher's state."""
    script = ROOT / "baselines" / "frontier.py"
    args = ["--env", "walker", *SMOKE, "--total-timesteps", "3000", "--checkpoint-freq", "1", "--bound-rule", "normalized"]
    run_script(script, args, tmp_path, "whole")
    last = kill_after_first_checkpoint(script, args, tmp_path, "killed")
    resume = ["--env", "walker", "--resume", str(last), "--total-timesteps", "3000"]  # tyro requires --env here too
    out = run_script(script, resume, tmp_path, "ignored-on-resume")
    assert "resumed" in out.stdout
    whole, resumed = (envs.read_results(tmp_path / n / "results.json") for n in ("whole", "killed"))
    for key in ("curriculum_curve", "eval_curve", "test_episodes"):
        assert resumed[key] == whole[key]
    assert resumed["curriculum_curve"][-1][0] == 3000
