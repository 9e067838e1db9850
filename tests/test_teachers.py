"""baselines/sprl.py and baselines/alpgmm.py: the teachers' math (EM, AIC, ALP, the SPRL trust-region step), their
state round trip, and end-to-end smoke runs of both scripts on both envs."""

import io
import itertools
import math

import numpy as np
import pytest
import torch
from helpers import ROOT, check_run, cli_error, load_script, run_script

import envs

SPRL, ALPGMM = ROOT / "baselines" / "sprl.py", ROOT / "baselines" / "alpgmm.py"


@pytest.fixture(scope="module")
def sp():
    return load_script(SPRL)


@pytest.fixture(scope="module")
def ag():
    return load_script(ALPGMM)


def t64(a):
    return torch.as_tensor(a, dtype=torch.float64)


def mixture(rng, means, std, n_per):
    return np.concatenate([rng.normal(m, std, (n_per, len(m))) for m in means])


def matched_error(found, true):
    """The largest distance between true and found means under the best matching of components."""
    return min(max(np.linalg.norm(found[list(p)] - true, axis=1)) for p in itertools.permutations(range(len(true))))


# -- ALP-GMM: EM, AIC, ALP -------------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [2, 3])
def test_em_recovers_a_known_mixture(ag, k):
    rng = np.random.default_rng(k)
    true = np.array([[0.2, 0.2, 0.1], [0.8, 0.3, 0.5], [0.4, 0.9, 0.9]])[:k]
    gmm = ag.fit_gmm(mixture(rng, true, 0.05, 150), k, np.random.default_rng(0))
    assert matched_error(gmm["means"], true) < 0.02
    np.testing.assert_allclose(gmm["weights"], 1 / k, atol=0.02)
    np.testing.assert_allclose(np.sqrt(np.diagonal(gmm["covs"], axis1=1, axis2=2)), 0.05, rtol=0.25)


def test_aic_picks_the_right_k(ag):
    rng = np.random.default_rng(5)
    true = np.array([[0.1, 0.1, 0.1, 0.0], [0.9, 0.1, 0.5, 0.5], [0.5, 0.9, 0.9, 1.0]])
    best = ag.fit_best_gmm(mixture(rng, true, 0.04, 60), range(2, 11), np.random.default_rng(0))
    assert len(best["weights"]) == 3
    assert matched_error(best["means"], true) < 0.03
    n_params = 3 * 4 * 5 / 2 + 3 * 4 + 3 - 1  # k D(D+1)/2 + k D + k - 1 with D = 4
    assert best["aic"] == pytest.approx(-2 * best["log_likelihood"] + 2 * n_params)


def test_responsibilities_sum_to_one(ag):
    rng = np.random.default_rng(0)
    X = rng.random((50, 3))
    gmm = ag.gmm_m_step(X, rng.dirichlet(np.ones(4), size=50))
    resp, ll = ag.gmm_e_step(X, gmm)
    assert resp.shape == (50, 4) and np.all(resp >= 0)
    np.testing.assert_allclose(resp.sum(1), 1.0)
    # the mean log-likelihood is the log of the mixture density, computed directly
    dens = sum(w * mvn_pdf(X, m, c) for w, m, c in zip(gmm["weights"], gmm["means"], gmm["covs"]))
    assert ll == pytest.approx(np.log(dens).mean())


def mvn_pdf(X, mean, cov):
    diff = X - mean
    maha = np.einsum("ni,ij,nj->n", diff, np.linalg.inv(cov), diff)
    return np.exp(-0.5 * maha) / np.sqrt((2 * np.pi) ** len(mean) * np.linalg.det(cov))


def test_degenerate_data_gives_no_nan(ag):
    X = np.full((30, 4), 0.5)
    best = ag.fit_best_gmm(X, range(2, 11), np.random.default_rng(0))
    for key in ("weights", "means", "covs", "aic"):
        assert np.all(np.isfinite(best[key])), key
    np.testing.assert_allclose(best["means"], 0.5, atol=1e-6)
    assert len(ag.fit_best_gmm(X[:3], range(2, 11), np.random.default_rng(0))["weights"]) <= 3  # k <= n points
    # the teacher on an all-equal history (same task, same return: ALP 0 everywhere)
    cur = ag.Curriculum(ag.Args(env="walker", seed=0, fit_rate=20, random_fraction=0.0))
    for _ in range(20):
        cur.record_episode(np.array([2.5, 0.1, 0.005]), 10.0, 10.0, None)
    assert cur.gmm is not None and np.all(np.isfinite(cur.gmm["covs"]))
    samples = cur.sample(50)
    assert np.all(np.isfinite(samples))
    space = envs.param_space("walker")
    np.testing.assert_allclose((samples - space.low) / (space.high - space.low), 0.5, atol=0.01)  # reg 1e-6: std 1e-3


def test_alp_of_a_known_history(ag):
    cur = ag.Curriculum(ag.Args(env="walker", seed=0))
    sp = envs.param_space("walker")
    # normalised tasks c; returns chosen so that every ALP is distinct
    cs = [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5], [0.0, 1.0, 0.0], [1.0, 0.0, 1.0], [0.2, 0.2, 0.2]]
    cs += [[0.45, 0.5, 0.55], [0.9, 0.05, 0.9], [0.15, 0.15, 0.15]]
    returns = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 0.0, -5.0, 100.0]
    for c, r in zip(cs, returns):
        cur.record_episode(sp.low + np.array(c) * (sp.high - sp.low), r, r, None)
    # no ALP for the first 6 episodes; then |r - r_nn| with nn the nearest previous task in [0, 1]^d
    expected = [0.0] * 6 + [abs(0.0 - 4.0), abs(-5.0 - 16.0), abs(100.0 - 32.0)]
    np.testing.assert_allclose(cur.alps[: cur.n], expected)


def test_alp_nearest_neighbour_is_taken_in_normalised_units(ag):
    tasks = np.array([[0.0, 0.5], [0.4, 0.0], [1.0, 1.0], [0.9, 0.9], [0.8, 0.8], [0.7, 0.7]])
    returns = np.array([10.0, 20.0, 0.0, 0.0, 0.0, 0.0])
    assert ag.empirical_alp(tasks, returns, np.array([0.0, 0.0]), 11.0) == pytest.approx(9.0)  # nn: [0.4, 0] -> 20
    assert ag.empirical_alp(tasks[:5], returns[:5], np.array([0.0, 0.0]), 11.0) == 0.0  # <= 5 previous tasks
    # walker: rho spans 0.2 and s 0.01, so raw-unit distances would all but ignore s; the teacher normalises first
    cur = ag.Curriculum(ag.Args(env="walker", seed=0))
    for psi, r in [((2.0, 0.0, 0.0), 0.0), ((2.0, 0.1, 0.01), 50.0)] + [((3.0, 0.2, 0.0), 0.0)] * 4:
        cur.record_episode(np.array(psi), r, r, None)
    cur.record_episode(np.array([2.0, 0.0, 0.01]), 45.0, 45.0, None)  # raw nn: (2, 0, 0); normalised nn: (2, 0.1, 0.01)
    assert cur.alps[6] == pytest.approx(5.0)


def test_alpgmm_bootstrap_fit_schedule_and_alp_proportional_sampling(ag):
    cur = ag.Curriculum(ag.Args(env="carracing", seed=1, fit_rate=40, random_fraction=0.0))
    sp = envs.param_space("carracing")
    rng = np.random.default_rng(0)
    for i in range(40):
        assert cur.gmm is None  # uniform bootstrap until fit_rate episodes
        c = rng.random(2)
        hot = c[0] > 0.7  # learning progress only where kappa is high: the returns there jump around
        cur.record_episode(
            sp.low + c * (sp.high - sp.low), (100.0 * (i % 2) if hot else 5.0), (100.0 * (i % 2) if hot else 5.0), None
        )
    assert cur.gmm is not None and 2 <= len(cur.gmm["weights"]) <= 10
    kappa = cur.sample(400)[:, 0]
    assert np.all((kappa >= sp.low[0]) & (kappa <= sp.high[0]))
    assert np.mean(kappa > sp.low[0] + 0.6 * (sp.high[0] - sp.low[0])) > 0.8  # mostly the high-ALP region
    s = cur.summary()
    assert s["n_components"] == len(cur.gmm["weights"]) and s["mean_alp"] == pytest.approx(cur.alps[:40].mean())


# -- SPRL -------------------------------------------------------------------------------------------------------
def test_gaussian_kl_and_log_prob_match_torch(sp):
    mu0, ls0, mu1, ls1 = t64([0.1, 0.5]), t64([-3.0, -1.0]), t64([0.3, 0.4]), t64([-2.0, -1.5])
    p, q = torch.distributions.Normal(mu0, ls0.exp()), torch.distributions.Normal(mu1, ls1.exp())
    torch.testing.assert_close(sp.gauss_kl(mu0, ls0, mu1, ls1), torch.distributions.kl_divergence(p, q).sum())
    c = t64(np.random.default_rng(0).random((7, 2)))
    torch.testing.assert_close(sp.gauss_log_prob(c, mu0, ls0), p.log_prob(c).sum(1))


def step(sp, mu, std, c, v, alpha=0.0, eps=0.1, lb=0.02):
    target = (t64(np.full(len(mu), 0.5)), t64(np.full(len(mu), math.log(0.25))))
    mu, ls = t64(mu), t64(np.log(std))
    logp_b = sp.box_log_prob(t64(c), mu, ls)  # drawn from the current distribution
    new_mu, new_ls, kl, gain = sp.sprl_step(mu, ls, t64(c), t64(v), logp_b, alpha, target, eps, lb)
    return mu, ls, new_mu, new_ls, kl, gain


@pytest.mark.parametrize("eps", [0.01, 0.1, 0.5])
def test_sprl_step_respects_the_trust_region(sp, eps):
    rng = np.random.default_rng(int(eps * 100))
    for trial in range(5):
        c = rng.normal(0.3, 0.1, (40, 3))
        v = rng.normal(0, 10, 40) + 50 * c[:, trial % 3]
        mu, ls, new_mu, new_ls, kl, gain = step(sp, [0.3] * 3, [0.1] * 3, c, v, alpha=float(trial), eps=eps)
        assert gain > 0  # a step was taken ...
        assert float(sp.gauss_kl(mu, ls, new_mu, new_ls)) == pytest.approx(kl) and kl <= eps  # ... inside the region
        assert kl > eps / 4  # and not a negligible one: at most two halvings of the natural-gradient step


def test_sprl_large_alpha_moves_the_mean_to_the_target(sp):
    c = np.abs(np.random.default_rng(0).normal(0.0, 0.05, (30, 2)))
    _, _, new_mu, new_ls, _, gain = step(sp, [0.0, 0.0], [0.05, 0.05], c, np.ones(30), alpha=1e3)
    assert gain > 0 and np.all(new_mu.numpy() > 0.004)
    assert np.all(new_ls.exp().numpy() > 0.05)  # and widens towards the target's 0.25


def test_sprl_mean_follows_an_increasing_value(sp):
    c = np.random.default_rng(1).normal(0.5, 0.1, (200, 3))
    _, _, new_mu, _, _, gain = step(sp, [0.5] * 3, [0.1] * 3, c, 100 * (c[:, 1] - 0.5))
    shift = new_mu.numpy() - 0.5
    assert gain > 0 and shift[1] > 0.02 and np.all(np.abs(shift[[0, 2]]) < shift[1] / 3)


def test_sprl_std_never_below_its_bound(sp):
    rng = np.random.default_rng(2)
    mu, std = np.full(2, 0.5), np.full(2, 0.05)
    for _ in range(30):  # a value peaked at the mean pulls sigma down, update after update
        c = mu + std * rng.standard_normal((50, 2))
        _, _, new_mu, new_ls, _, _ = step(sp, mu, std, c, 100 * np.exp(-((c - 0.5) ** 2).sum(1) / 2e-3), lb=0.02)
        mu, std = new_mu.numpy(), new_ls.exp().numpy()
        assert np.all(std >= 0.02 - 1e-12)
    assert np.all(std < 0.021)  # it did reach the bound


class FakeCritic:
    """V(x, psi) = x . w + g(psi), recording what the teacher passed in."""

    def __init__(self, value_of_psi, x_dim=24):
        self.value_of_psi, self.w, self.calls = value_of_psi, torch.linspace(-1, 1, x_dim), []

    def get_value(self, x, psi):
        self.calls.append((x.dtype, psi.dtype, tuple(psi.shape)))
        return (x.float().reshape(len(x), -1)[:, : len(self.w)] @ self.w + self.value_of_psi(psi)).unsqueeze(1)


def test_sprl_update_schedule_and_negative_returns(sp):
    args = sp.Args(env="walker", seed=0, update_offset=2, alpha_offset=1, min_episodes=3)
    cur, b_x = sp.Curriculum(args), torch.zeros(8, 24)
    critic = FakeCritic(lambda psi: -200.0 - 100 * psi[:, 1])  # negative values everywhere
    mu0 = cur.mu.copy()
    for i in range(5):
        psi = cur.sample(1)[0]
        cur.record_episode(psi, -120.0, -120.0, np.full(24, 0.1, dtype=np.float32))
    assert cur.update(critic, b_x, 1, 100)["updated"] == 0.0  # the update offset
    assert cur.update(critic, b_x, 2, 100)["updated"] == 0.0
    np.testing.assert_array_equal(cur.mu, mu0)
    log = cur.update(critic, b_x, 3, 100)
    assert log["updated"] == 1.0 and log["n_episodes"] == 5.0 and not cur.episodes
    assert critic.calls == [(torch.float32, torch.float32, (5, 3))]
    cur.record_episode(cur.sample(1)[0], -120.0, -120.0, np.zeros(24, dtype=np.float32))
    assert cur.update(critic, b_x, 4, 100)["updated"] == 0.0 and len(cur.episodes) == 1  # too few: kept
    for it in range(5, 25):  # negative returns: alpha stays 0 after the offset, and nothing becomes NaN
        for psi in cur.sample(4):
            cur.record_episode(psi, -100.0 - it, -100.0 - it, np.zeros(24, dtype=np.float32))
        log = cur.update(critic, b_x, it, 100)
        assert log["alpha"] == 0.0 and all(math.isfinite(v) for v in log.values())
        assert np.all(np.isfinite(cur.mu)) and np.all(np.exp(cur.log_std) >= 0.02 - 1e-12)
    assert all(math.isfinite(v) for v in cur.summary().values())
    sp_ = envs.param_space("walker")
    samples = cur.sample(200)
    assert np.all((samples >= sp_.low) & (samples <= sp_.high))


def test_sprl_alpha_follows_zeta_times_the_mean_discounted_return(sp):
    cur = sp.Curriculum(sp.Args(env="walker", seed=0, update_offset=0, alpha_offset=0, min_episodes=1, zeta=0.5))
    kl_before = cur.kl_to_target()
    for psi, discounted in zip(cur.sample(4), [30.0, 40.0, 50.0, 40.0]):
        cur.record_episode(psi, 400.0, discounted, np.zeros(24, dtype=np.float32))  # undiscounted 400: not used
    log = cur.update(FakeCritic(lambda psi: 50.0 + 0 * psi[:, 0]), torch.zeros(1, 24), 1, 10)
    assert log["alpha"] == pytest.approx(0.5 * 40.0 / kl_before)
    assert cur.kl_to_target() < kl_before  # constant value: only the target term acts


def test_sprl_control_variate_a_constant_value_moves_nothing(sp):
    """A critic that is negative everywhere (early training) must not push p out of [0, 1]^d: V_i - mean(V)."""
    c = np.abs(np.random.default_rng(0).normal(0.0, 0.05, (40, 3)))
    for v in (-50.0, 0.0, 1e3):
        mu, ls, new_mu, new_ls, kl, gain = step(sp, [0.0] * 3, [0.05] * 3, c, np.full(40, v))
        assert gain == 0.0 and kl == 0.0  # no improvement is possible: p stays
        torch.testing.assert_close(new_mu, mu)
    args = sp.Args(env="walker", seed=0, update_offset=0, alpha_offset=1000, min_episodes=4)
    cur, critic = sp.Curriculum(args), FakeCritic(lambda psi: -50.0 + 0 * psi[:, 0], x_dim=0)
    for it in range(1, 31):
        for psi in cur.sample(8):
            cur.record_episode(psi, -80.0, -50.0, np.zeros(24, dtype=np.float32))
        mu_old, ls_old = cur.mu.copy(), cur.log_std.copy()
        log = cur.update(critic, torch.zeros(1, 24), it, 100)
        assert log["kl_step"] <= args.kl_eps and log["at_psi_min"] == 0.0
        assert float(sp.gauss_kl(t64(mu_old), t64(ls_old), t64(cur.mu), t64(cur.log_std))) <= args.kl_eps + 1e-12
        assert np.all((cur.mu >= 0) & (cur.mu <= 1))


def test_sprl_growing_skill_moves_p_to_the_target(sp):
    """Values and returns rising over the updates (the agent gets better): alpha > 0 pulls p to the target."""
    args = sp.Args(env="walker", seed=1, update_offset=0, alpha_offset=2, min_episodes=4)
    cur, kls = sp.Curriculum(args), []
    for it in range(1, 41):
        skill = 2.0 * it
        critic = FakeCritic(lambda psi, s=skill: s - 5.0 * psi[:, 1], x_dim=0)  # harder at high rho
        for psi in cur.sample(8):
            cur.record_episode(psi, 10 * skill, skill, np.zeros(24, dtype=np.float32))
        cur.update(critic, torch.zeros(1, 24), it, 100)
        kls.append(cur.kl_to_target())
        assert np.all((cur.mu >= 0) & (cur.mu <= 1))
    assert kls[-1] < 0.2 * kls[0] and all(b <= a + 1e-9 for a, b in zip(kls[2:], kls[3:]))
    assert np.all(cur.mu > 0.1)


def test_sprl_ratio_uses_the_density_that_drew_each_episode(sp, monkeypatch):
    args = sp.Args(env="walker", seed=0, update_offset=0, alpha_offset=10, min_episodes=1)
    cur = sp.Curriculum(args)
    early = cur.sample(2)  # drawn under p_0
    behaviour = (cur.mu.copy(), cur.log_std.copy())
    cur.mu, cur.log_std = np.full(3, 0.3), np.full(3, math.log(0.1))  # an update in between
    late = cur.sample(2)
    for psi in [*early, *late]:  # the env reports psi in float32
        cur.record_episode(psi.astype(np.float32), 0.0, 0.0, np.zeros(24, dtype=np.float32))
    seen = {}
    real_step = sp.sprl_step
    monkeypatch.setattr(sp, "sprl_step", lambda *a, **k: seen.setdefault("args", a) and real_step(*a, **k))
    cur.update(FakeCritic(lambda psi: 10 * psi[:, 0]), torch.zeros(1, 24), 1, 10)
    c = t64(cur.normalise(np.concatenate([early, late]).astype(np.float32).astype(np.float64)))
    expected = torch.cat(
        [
            sp.box_log_prob(c[:2], t64(behaviour[0]), t64(behaviour[1])),
            sp.box_log_prob(c[2:], t64([0.3] * 3), t64([math.log(0.1)] * 3)),
        ]
    )
    torch.testing.assert_close(seen["args"][4], expected)
    with pytest.raises(RuntimeError, match="did not draw"):
        cur.record_episode(np.array([2.5, 0.1, 0.005]), 0.0, 0.0, np.zeros(24, dtype=np.float32))


def test_box_log_prob_is_the_truncated_density(sp):
    mu, ls = t64([0.0, 0.7]), t64([math.log(0.05), math.log(0.3)])
    grid = torch.linspace(0, 1, 2001, dtype=torch.float64)
    for j in range(2):  # each coordinate's density integrates to 1 over [0, 1]
        c = torch.zeros(len(grid), 2, dtype=torch.float64) + t64([0.0, 0.7])
        c[:, j] = grid
        other = 1 - j
        marg = sp.box_log_prob(c, mu, ls) - sp.box_log_prob(c[:1, :], mu, ls)[0]  # relative to the first point
        dens = marg.exp() * sp.box_log_prob(c[:1], mu, ls).exp()
        mass_other = torch.distributions.Normal(mu[other], ls[other].exp())
        p_other = (mass_other.cdf(t64(1.0)) - mass_other.cdf(t64(0.0))).item()
        q_other = math.exp(float(torch.distributions.Normal(mu[other], ls[other].exp()).log_prob(c[0, other]))) / p_other
        assert float(torch.trapezoid(dens, grid)) / q_other == pytest.approx(1.0, rel=1e-3)


def test_sprl_update_with_the_real_agents(sp):
    """x0 goes to the critic with b_x's dtype: float32 states (walker), uint8 images (carracing)."""
    for name, x0 in [("walker", np.zeros(24, dtype=np.float32)), ("carracing", np.zeros((96, 96, 3), dtype=np.uint8))]:
        env = envs.BipedalWalkerTerrain() if name == "walker" else envs.CarRacingObstacles()
        args = sp.Args(env=name, seed=0, update_offset=0, min_episodes=2)
        agent, cur = sp.make_agent(args, env.observation_space, env.action_space), sp.Curriculum(args)
        for psi in cur.sample(3):
            cur.record_episode(psi, 1.0, 1.0, x0)
        b_x = torch.zeros((1,) + x0.shape, dtype=torch.uint8 if name == "carracing" else torch.float32)
        log = cur.update(agent, b_x, 1, 10)
        assert log["n_episodes"] == 3.0 and all(math.isfinite(v) for v in log.values())
        env.close()


def test_sprl_initial_samples_sit_at_the_easy_corner(sp):
    cur = sp.Curriculum(sp.Args(env="carracing", seed=0))
    space = envs.param_space("carracing")
    c = (cur.sample(2000) - space.low) / (space.high - space.low)
    assert np.all((c >= 0) & (c <= 1))
    assert np.mean(c == 0) < 0.01  # rejection sampling, not clipping: a half-normal at the corner
    np.testing.assert_allclose(c.mean(0), 0.05 * math.sqrt(2 / math.pi), rtol=0.1)


# -- state round trip ------------------------------------------------------------------------------------------
def torch_round_trip(state):
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=False)


def test_sprl_state_round_trip(sp):
    make = lambda seed: sp.Curriculum(sp.Args(env="walker", seed=seed, update_offset=0, alpha_offset=1, min_episodes=2))  # noqa: E731
    a, critic = make(3), FakeCritic(lambda psi: 10 * psi[:, 0])
    for it in range(1, 4):
        for psi in a.sample(3):
            a.record_episode(psi, 20.0, 20.0, np.ones(24, dtype=np.float32))
        a.update(critic, torch.zeros(1, 24), it, 10)
    a.record_episode(a.sample(1)[0], 5.0, 5.0, np.ones(24, dtype=np.float32))  # a pending episode is part of the state
    b = make(99)
    b.load_state_dict(torch_round_trip(a.state_dict()))
    np.testing.assert_array_equal(b.sample(5), a.sample(5))
    for cur in (a, b):
        cur.record_episode(cur.sample(1)[0], 30.0, 30.0, np.ones(24, dtype=np.float32))
        cur.update(critic, torch.zeros(1, 24), 4, 10)
    np.testing.assert_array_equal(b.mu, a.mu)
    np.testing.assert_array_equal(b.sample(5), a.sample(5))
    assert b.summary() == a.summary()


def test_alpgmm_state_round_trip(ag):
    make = lambda seed: ag.Curriculum(ag.Args(env="carracing", seed=seed, fit_rate=15))  # noqa: E731
    a, rng = make(3), np.random.default_rng(0)
    for _ in range(20):  # one fit, and 5 episodes of the next window
        a.record_episode(a.sample(1)[0], float(rng.normal(100, 30)), float(rng.normal(100, 30)), None)
    b = make(99)
    b.load_state_dict(torch_round_trip(a.state_dict()))
    np.testing.assert_array_equal(b.sample(8), a.sample(8))
    for _ in range(10):  # the next fit (at 30 episodes) is the same in both
        r = float(rng.normal(100, 30))
        for cur in (a, b):
            cur.record_episode(cur.sample(1)[0], r, r, None)
    np.testing.assert_array_equal(b.gmm["means"], a.gmm["means"])
    np.testing.assert_array_equal(b.sample(8), a.sample(8))
    assert b.summary() == a.summary()


# -- end to end ------------------------------------------------------------------------------------------------
SMOKE = ["--total-timesteps", "2000", "--eval-freq", "1000", "--eval-episodes", "1", "--test-episodes", "2"]
SMOKE += ["--eval-envs", "2", "--max-episode-steps", "100"]
# carracing: cheaper updates, no subprocesses, one torch thread (two spin-wait ~8x slower when the other core is busy)
CHEAP = {"walker": [], "carracing": ["--update-epochs", "2", "--num-minibatches", "4", "--async-envs", "False"]}
CHEAP["carracing"] += ["--torch-threads", "1"]
TEACHER = {  # exercise the update paths within 2 updates: SPRL updates (alpha from the 2nd), ALP-GMM fits
    "sprl": ["--update-offset", "0", "--alpha-offset", "1", "--min-episodes", "1"],
    "alpgmm": ["--fit-rate", "4"],
}


def check_teacher_run(run_dir, method, env_name):
    """check_run, and the teacher visibly at work in the curriculum curve."""
    results = check_run(run_dir, env_name, method, [1000, 2000], 2)
    space = envs.param_space(env_name)
    steps, summaries = zip(*results["curriculum_curve"])
    assert list(steps) == [1000, 2000]
    last = summaries[-1]
    if method == "sprl":
        mu = np.array([last[f"mu_{n}"] for n in space.names])
        sigma = np.array([last[f"sigma_{n}"] for n in space.names])
        assert not np.allclose(mu, space.low)  # the distribution moved
        assert np.all(sigma >= 0.02 * (space.high - space.low) - 1e-9) and last["kl_to_target"] > 0
    else:
        assert last["n_components"] >= 2  # a GMM was fitted
        mean = np.array([last[f"mean_{n}"] for n in space.names])
        assert np.all((mean >= space.low) & (mean <= space.high))
    assert results["args"]["env"] == env_name and results["args"]["env_id"] == envs.ENV_IDS[env_name]


@pytest.mark.parametrize("method", ["sprl", "alpgmm"])
def test_smoke_carracing(tmp_path, method):
    script = SPRL if method == "sprl" else ALPGMM
    run_script(script, ["--env", "carracing", *SMOKE, *CHEAP["carracing"], *TEACHER[method]], tmp_path, "run")
    check_teacher_run(tmp_path / "run", method, "carracing")


@pytest.mark.parametrize("method", ["sprl", "alpgmm"])
def test_smoke_walker_and_resume_with_the_same_teacher(tmp_path, method):
    """A 2000-step smoke run, resumed from its last.pt to 3000 steps, ends as a 3000-step run does."""
    script = SPRL if method == "sprl" else ALPGMM
    args = ["--env", "walker", *SMOKE, *TEACHER[method]]
    run_script(script, args, tmp_path, "part")
    check_teacher_run(tmp_path / "part", method, "walker")
    run_script(script, [*args, "--total-timesteps", "3000"], tmp_path, "whole")
    resume = ["--env", "walker", "--resume", str(tmp_path / "part" / "last.pt"), "--total-timesteps", "3000"]  # --env: tyro
    assert "resumed" in run_script(script, resume, tmp_path, "ignored-on-resume").stdout
    whole, resumed = (envs.read_results(tmp_path / name / "results.json") for name in ("whole", "part"))
    assert resumed["curriculum_curve"] == whole["curriculum_curve"] and len(whole["curriculum_curve"]) == 3
    assert resumed["eval_curve"] == whole["eval_curve"]
    assert resumed["test_episodes"] == whole["test_episodes"]


@pytest.mark.parametrize(
    "script, bad, needle",
    [
        (SPRL, ["--init-std", "0.01"], "--init-std must be >= --std-lower-bound, got 0.01"),
        (ALPGMM, ["--random-fraction", "1.5"], "--random-fraction must be in [0, 1], got 1.5"),
    ],
    ids=["sprl", "alpgmm"],
)
def test_bad_teacher_arguments_are_one_clear_line(tmp_path, capsys, request, script, bad, needle):
    module = request.getfixturevalue("sp" if script == SPRL else "ag")  # in this process, as the script runs it
    code, err = cli_error(module, ["--env", "walker", *SMOKE, *bad, "--runs-dir", str(tmp_path)], capsys)
    assert code == 2 and err.strip().count("\n") == 0 and needle in err, err
