"""BipedalWalkerTerrain-v0: fidelity to gymnasium, determinism, parameter effects, metrics, bad input."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs.walker import SLOPE_THRESHOLD, X_STARTPAD, BipedalWalkerTerrain, calibrate_slope_threshold

INFO_KEYS = {"failure", "pits", "pits_encountered", "pit_falls", "walking_steps", "distance", "params"}


def rollout(env, seed, actions, options=None):
    """Observations (state), rewards and the last info of one episode driven by ``actions``."""
    obs, info = env.reset(seed=seed, options=options)
    states, rewards = [obs["state"]], []
    for a in actions:
        obs, r, terminated, truncated, info = env.step(a)
        states.append(obs["state"])
        rewards.append(r)
        if terminated or truncated:
            break
    return np.array(states), np.array(rewards), info


def stance(state: np.ndarray) -> np.ndarray:
    """A PD controller that tries to hold hips and knees at 0 rad (the walker stands, then slowly topples)."""
    hip0, hip0_v, knee0, knee0_v = state[4], state[5], state[6] - 1.0, state[7]
    hip1, hip1_v, knee1, knee1_v = state[9], state[10], state[11] - 1.0, state[12]
    a = -8.0 * np.array([hip0, knee0, hip1, knee1]) - np.array([hip0_v, knee0_v, hip1_v, knee1_v])
    return np.clip(a, -1, 1).astype(np.float32)


def test_check_env():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(gym.make("BipedalWalkerTerrain-v0"), skip_render_check=False)
        check_env(gym.make("BipedalWalkerTerrain-v0").unwrapped)


def test_registered_with_time_limit():
    assert envs.ENV_IDS["walker"] == "BipedalWalkerTerrain-v0"
    assert gym.spec("BipedalWalkerTerrain-v0").max_episode_steps == 1600


def test_default_params_reproduce_gymnasium():
    """(2.5, 0, 0): identical observations and rewards to BipedalWalker-v3 for >= 500 steps."""
    seed = 1
    actions = (0.5 * np.random.default_rng(seed).uniform(-1, 1, size=(1600, 4))).astype(np.float32)
    ours = gym.make("BipedalWalkerTerrain-v0")
    ref = gym.make("BipedalWalker-v3")
    s_ours, r_ours, _ = rollout(ours, seed, actions)
    ref_obs, _ = ref.reset(seed=seed)
    s_ref, r_ref = [ref_obs], []
    for a in actions[: len(r_ours)]:
        obs, r, terminated, truncated, _ = ref.step(a)
        s_ref.append(obs)
        r_ref.append(r)
    assert len(r_ours) >= 500
    np.testing.assert_array_equal(s_ours, np.array(s_ref))
    np.testing.assert_array_equal(r_ours, np.array(r_ref))


def test_deterministic_on_reused_instance():
    actions = np.random.default_rng(0).uniform(-1, 1, size=(400, 4)).astype(np.float32)
    psi = (2.2, 0.2, 0.01)
    env = BipedalWalkerTerrain()
    first = rollout(env, 7, actions, {"params": psi})
    for seed in (1, 2, 3):  # other episodes on the same instance, with other parameters
        rollout(env, seed, actions[::-1], {"params": (3.0, 0.1, 0.0)})
    again = rollout(env, 7, actions, {"params": psi})
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    assert first[2] == {**again[2], "params": first[2]["params"]}


def test_friction_reaches_every_terrain_fixture():
    env = BipedalWalkerTerrain()
    for f in (0.3, 2.0, 3.0):
        env.reset(seed=0, options={"params": (f, 0.2, 0.0)})
        frictions = {round(fx.friction, 6) for body in env.terrain for fx in body.fixtures}
        assert frictions == {round(f, 6)}


def test_pits_grow_with_rho_and_stay_before_the_finish():
    env = BipedalWalkerTerrain()
    means = {}
    for rho in (0.0, 0.05, 0.2):
        counts = []
        for seed in range(20):
            _, info = env.reset(seed=seed, options={"params": (2.5, rho, 0.0)})
            counts.append(info["pits"])
            assert all(x1 < envs.walker.X_FINISH for _, x1, _ in env.pits)
            assert all(x0 >= X_STARTPAD - 1e-9 for x0, _, _ in env.pits)
        means[rho] = np.mean(counts)
    assert means[0.0] == 0
    assert 0 < means[0.05] < means[0.2]
    assert means[0.2] >= 3  # "several" pits per course at the top of the paper's range


def test_coupled_sampling_rho_and_s_keep_the_start_and_base_stream():
    """Changing rho or s changes neither the initial state nor the terrain before the first pit."""
    env = BipedalWalkerTerrain()
    obs0, _ = env.reset(seed=5, options={"params": (2.5, 0.0, 0.0)})
    ys0 = np.array(env.terrain_y)
    obs1, _ = env.reset(seed=5, options={"params": (2.5, 0.2, 0.0)})
    first_pit_step = int(round(env.pits[0][0] / envs.walker.TERRAIN_STEP))
    np.testing.assert_array_equal(obs0["state"], obs1["state"])
    np.testing.assert_array_equal(ys0[:first_pit_step], np.array(env.terrain_y)[:first_pit_step])
    obs2, _ = env.reset(seed=5, options={"params": (2.5, 0.0, 0.01)})
    np.testing.assert_array_equal(obs0["state"][:14], obs2["state"][:14])  # lidar may see the incline


def test_higher_rho_only_adds_pits_at_the_same_segment_ends():
    """The k-th grass-segment end gets a pit at rho iff u_k < rho: pits at rho=0.05 are also pits at rho=0.2."""
    env = BipedalWalkerTerrain()
    for seed in range(10):
        env.reset(seed=seed, options={"params": (2.5, 0.05, 0.0)})
        low = env.pits
        env.reset(seed=seed, options={"params": (2.5, 0.2, 0.0)})
        high = env.pits
        assert len(high) >= len(low)
        if low:  # the first pit sits at the same place (nothing earlier has changed)
            assert high[0][0] <= low[0][0]


def test_incline_rises_by_s_per_metre_after_the_start_pad():
    env = BipedalWalkerTerrain()
    env.reset(seed=3, options={"params": (2.5, 0.0, 0.0)})
    xs, flat = np.array(env.terrain_x), np.array(env.terrain_y)
    for s in (0.01, 0.1):
        env.reset(seed=3, options={"params": (2.5, 0.0, s)})
        rise = np.array(env.terrain_y) - flat
        pad = xs <= X_STARTPAD
        np.testing.assert_array_equal(rise[pad], 0.0)
        np.testing.assert_allclose(np.diff(rise[~pad]) / np.diff(xs[~pad]), s, rtol=1e-9)


def test_instances_do_not_leak_parameters():
    a = BipedalWalkerTerrain(params=(2.0, 0.2, 0.01))
    b = BipedalWalkerTerrain()
    _, ia = a.reset(seed=0)
    _, ib = b.reset(seed=0)
    _, ia2 = a.reset(seed=0)
    np.testing.assert_array_equal(ia["params"], np.float32([2.0, 0.2, 0.01]))
    np.testing.assert_array_equal(ib["params"], np.float32([2.5, 0.0, 0.0]))
    assert ia == {**ia2, "params": ia["params"]} and ib["pits"] == 0 and ia["pits"] > 0
    assert {fx.friction for body in b.terrain for fx in body.fixtures} == {2.5}


def test_queued_params_are_used_once_and_options_take_precedence():
    env = BipedalWalkerTerrain()
    env.next_params = (2.9, 0.1, 0.005)
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["params"], np.float32([2.9, 0.1, 0.005]))
    np.testing.assert_array_equal(obs["params"], info["params"])
    _, info = env.reset(seed=0)  # the queue is empty again: defaults
    np.testing.assert_array_equal(info["params"], np.float32([2.5, 0.0, 0.0]))
    env.next_params = (2.9, 0.1, 0.005)
    _, info = env.reset(seed=0, options={"params": (2.1, 0.0, 0.0)})
    np.testing.assert_array_equal(info["params"], np.float32([2.1, 0.0, 0.0]))
    assert env.next_params is None


def test_vector_env_autoreset_takes_queued_params():
    vec = gym.make_vec(
        "BipedalWalkerTerrain-v0",
        2,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
    )
    vec.reset(seed=0)
    vec.set_attr("next_params", [(2.0, 0.1, 0.0), (3.0, 0.2, 0.01)])
    new_params, final_params = [None, None], [None, None]
    for _ in range(1600):  # zero torque: both walkers collapse within a few hundred steps
        _, _, terminated, truncated, info = vec.step(np.zeros((2, 4), np.float32))
        for i in np.flatnonzero(terminated | truncated):
            if new_params[i] is None:  # SAME_STEP: the new episode already started, with the queued params
                new_params[i], final_params[i] = info["params"][i], info["final_info"]["params"][i]
        if all(p is not None for p in new_params):
            break
    np.testing.assert_array_equal(new_params, np.float32([[2.0, 0.1, 0.0], [3.0, 0.2, 0.01]]))
    np.testing.assert_array_equal(final_params, np.float32([[2.5, 0, 0], [2.5, 0, 0]]))
    vec.close()


def test_info_has_running_metrics_every_step_including_truncation():
    env = gym.make("BipedalWalkerTerrain-v0", max_episode_steps=60)
    obs, info = env.reset(seed=1, options={"params": (2.5, 0.2, 0.0)})
    assert set(info) == INFO_KEYS
    actions = (0.5 * np.random.default_rng(1).uniform(-1, 1, size=(60, 4))).astype(np.float32)
    for a in actions:
        obs, _, terminated, truncated, info = env.step(a)
        assert set(info) == INFO_KEYS
    assert truncated and not terminated
    assert info["failure"] == "none" and info["pits"] > 0
    assert info["distance"] == pytest.approx(env.unwrapped.hull.position.x - envs.walker.X_INIT)
    assert obs["params"].dtype == np.float32 and env.observation_space.contains(obs)


def _drop_at(env: BipedalWalkerTerrain, x: float, height: float = 2.0) -> dict:
    """Lift the whole walker to ``height`` m above the ground at ``x`` and let it fall with zero torque."""
    ground = float(np.interp(x, env.terrain_x, env._surface))
    dx, dy = x - env.hull.position.x, ground + height - env.hull.position.y
    for body in [env.hull, *env.legs]:
        body.position = (body.position.x + dx, body.position.y + dy)
        body.linearVelocity = (0, 0)
    for _ in range(300):
        _, reward, terminated, _, info = env.step(np.zeros(4, np.float32))
        if terminated:
            assert reward == -100
            return info
    raise AssertionError("the walker never fell")


def test_walker_dropped_into_a_pit_is_a_pit_fall():
    env = BipedalWalkerTerrain()
    env.reset(seed=0, options={"params": (2.5, 1.0, 0.0)})
    x0, x1, _ = env.pits[0]
    info = _drop_at(env, (x0 + x1) / 2)
    assert info["failure"] == "pit" and info["pit_falls"] == 1
    assert info["pits_encountered"] >= 1


def test_fall_on_flat_ground_is_not_a_pit_fall():
    """Pits exist on the course (rho=1) but the zero-torque walker collapses on the start pad."""
    env = BipedalWalkerTerrain()
    env.reset(seed=0, options={"params": (2.5, 1.0, 0.0)})
    assert env.pits[0][0] > env.hull.position.x + 3
    for _ in range(1600):
        _, reward, terminated, _, info = env.step(np.zeros(4, np.float32))
        if terminated:
            break
    assert reward == -100
    assert info["failure"] == "other" and info["pit_falls"] == 0 and info["pits_encountered"] == 0


def test_feet_skating_on_ice_is_a_slip_failure():
    """On near-frictionless ground (f=0.05, mu=0.1) the standing walker's feet slide apart until it falls."""
    env = BipedalWalkerTerrain(params=(0.05, 0.0, 0.0))
    obs, _ = env.reset(seed=0)
    for _ in range(1600):
        obs, reward, terminated, _, info = env.step(stance(obs["state"]))
        if terminated:
            break
    assert reward == -100 and info["failure"] == "slip"


def test_slope_threshold_calibration_is_reproducible():
    assert calibrate_slope_threshold() == pytest.approx(SLOPE_THRESHOLD, abs=5e-5)
    assert calibrate_slope_threshold(seed=1000) == pytest.approx(SLOPE_THRESHOLD, rel=0.05)  # not a fluke of seeds


def test_fall_on_a_steep_incline_is_a_slope_failure():
    """The same collapse mid-course is a slope failure at s=0.2 and not at s=0 (f=10: the feet do not slide)."""
    labels = {}
    for s in (0.0, 0.2):
        env = BipedalWalkerTerrain()
        env.reset(seed=0, options={"params": (10.0, 0.0, s)})
        labels[s] = _drop_at(env, 30.0)["failure"]
    assert labels == {0.0: "other", 0.2: "slope"}


@pytest.mark.parametrize(
    "psi, match",
    [
        ((2.5, 0.0), "length 3"),
        ((2.5, 0.0, 0.0, 0.0), "length 3"),
        ((float("nan"), 0.0, 0.0), r"f=nan is outside its valid range \[0.05, 10\]"),
        ((2.5, 1.5, 0.0), r"rho=1.5 is outside its valid range \[0, 1\]"),
        ((2.5, 0.0, -0.01), r"s=-0.01 is outside its valid range \[0, 0.2\]"),
        (("a", 0, 0), "must be 3 numbers"),
    ],
)
def test_bad_params_raise_clear_errors(psi, match):
    env = BipedalWalkerTerrain()
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options={"params": psi})
    with pytest.raises(ValueError, match=match):
        env.next_params = psi
    with pytest.raises(ValueError, match=match):
        BipedalWalkerTerrain(params=psi)


def test_rgb_array_shows_pits_and_slope():
    env = gym.make("BipedalWalkerTerrain-v0", render_mode="rgb_array")
    frames = {}
    for psi in ((2.5, 0.0, 0.0), (2.5, 1.0, 0.0), (2.5, 0.0, 0.1)):
        env.reset(seed=0, options={"params": psi})  # the first view spans x = 0.7 .. 20.7 m, the pad ends at 9.3 m
        frames[psi] = env.render()
    flat = frames[(2.5, 0.0, 0.0)]
    assert flat.shape == (400, 600, 3) and flat.dtype == np.uint8
    assert np.abs(frames[(2.5, 1.0, 0.0)].astype(int) - flat).mean() > 0.5
    assert np.abs(frames[(2.5, 0.0, 0.1)].astype(int) - flat).mean() > 0.5


@pytest.mark.parametrize("psi, seed", [((3.0, 0.2, 0.0), 14), ((2.5, 0.1, 0.005), 15)])
def test_a_pit_fall_counts_its_pit_as_encountered(psi, seed):
    """gymnasium's heuristic walker lands in a pit just before the encounter rule would count it, on these courses."""
    from gymnasium.envs.box2d.bipedal_walker import BipedalWalkerHeuristics

    env, controller = envs.BipedalWalkerTerrain(), BipedalWalkerHeuristics()
    obs, info = env.reset(seed=seed, options={"params": psi})
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(controller.step_heuristic(obs["state"]))
        assert info["pit_falls"] <= info["pits_encountered"] <= info["pits"]
        done = terminated or truncated
    assert info["failure"] == "pit" and info["pit_falls"] == 1
