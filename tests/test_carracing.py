"""CarRacingObstacles-v0: fidelity to gymnasium, determinism, parameter effects, metrics, bad input."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d.car_racing import TRACK_WIDTH, CarRacing
from gymnasium.utils.env_checker import check_env

import envs
import envs.carracing as cr
from envs.carracing import (
    COLLISION_PENALTY,
    ENCOUNTER_RADIUS,
    MAX_TRACK_ATTEMPTS,
    CarRacingObstacles,
    centre_line,
    self_overlapping,
)

INFO_KEYS = {
    "collisions",
    "obstacles",
    "obstacles_encountered",
    "collision_ratio",
    "tiles_visited",
    "tiles_total",
    "grass_ratio",
    "params",
}
NO_OBSTACLES = {"params": (0.31, 0.0)}


def wandering(n: int, seed: int) -> np.ndarray:
    """Smoothly wandering steering with gas and the odd brake: the car leaves the road and comes back."""
    rng = np.random.default_rng(seed)
    actions = np.zeros((n, 3), np.float32)
    actions[:, 0] = np.clip(np.cumsum(rng.normal(0, 0.15, n)), -1, 1)
    actions[:, 1] = rng.uniform(0.2, 1.0, n)
    actions[:, 2] = 0.5 * (rng.random(n) < 0.05)
    return actions


def pursuit(env, lookahead: int = 4, speed: float = 16.0, detour=range(0)) -> np.ndarray:
    """Steer towards the centre line ``lookahead`` tiles ahead (beside the road on ``detour`` tiles)."""
    hull = env.unwrapped.car.hull
    track = env.unwrapped.track
    x, y = hull.position
    xy = np.array([(p[2], p[3]) for p in track])
    j = (int(np.argmin(((xy - (x, y)) ** 2).sum(1))) + lookahead) % len(xy)
    tx, ty = xy[j]
    if j in detour:  # aim 4 m beyond the road edge: all four wheels leave the tiles
        beta = track[j][1]
        tx, ty = tx + (TRACK_WIDTH + 4) * math.cos(beta), ty + (TRACK_WIDTH + 4) * math.sin(beta)
    fx, fy = -math.sin(hull.angle), math.cos(hull.angle)
    dx, dy = tx - x, ty - y
    error = math.atan2(fx * dy - fy * dx, fx * dx + fy * dy)
    v = hull.linearVelocity.length
    return np.array([np.clip(-2.0 * error, -1, 1), 0.5 if v < speed else 0.0, 0.3 if v > speed + 3 else 0.0], np.float32)


def rollout(env, seed, actions, options=None):
    """Images, rewards and infos of one episode driven by ``actions``."""
    obs, info = env.reset(seed=seed, options=options)
    images, rewards, infos = [obs["image"]], [], [info]
    for a in actions:
        obs, r, terminated, truncated, info = env.step(a)
        images.append(obs["image"])
        rewards.append(r)
        infos.append(info)
        if terminated or truncated:
            break
    return np.array(images), np.array(rewards), infos


def no_render(env) -> None:
    """Skip drawing the observation (for long drives that test only the game logic)."""
    env._render_state_pixels = lambda: np.zeros((96, 96, 3), np.uint8)


def test_check_env():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(gym.make("CarRacingObstacles-v0").unwrapped)
        check_env(gym.make("CarRacingObstacles-v0"), skip_render_check=True)


def test_registered_with_time_limit():
    assert envs.ENV_IDS["carracing"] == "CarRacingObstacles-v0"
    assert gym.spec("CarRacingObstacles-v0").max_episode_steps == 1000


def test_default_track_params_reproduce_gymnasium():
    """kappa=0.31, p=0: the same track and rewards as a fresh CarRacing-v3, images within mean |delta| < 1."""
    seed = 3
    actions = wandering(400, seed)
    ours = gym.make("CarRacingObstacles-v0")
    images, rewards, _ = rollout(ours, seed, actions, NO_OBSTACLES)
    ref = gym.make("CarRacing-v3")
    obs, _ = ref.reset(seed=seed)
    ref_images, ref_rewards = [obs], []
    for a in actions[: len(rewards)]:
        obs, r, *_ = ref.step(a)
        ref_images.append(obs)
        ref_rewards.append(r)
    assert len(rewards) == 400
    np.testing.assert_array_equal(np.array(ours.unwrapped.track), np.array(ref.unwrapped.track))
    np.testing.assert_array_equal(rewards, np.array(ref_rewards))
    delta = np.abs(images.astype(int) - np.array(ref_images).astype(int)).mean(axis=(1, 2, 3))
    assert delta.max() < 1.0 and delta.mean() < 1.0


def test_lap_completes_on_returning_to_tile_zero():
    """gymnasium 1.4.0 never fires its lap check; here the lap ends at tile 0 with > 95% of the tiles visited.

    A pursuit driver leaves the road for a stretch (skipping a few tiles) and completes the lap; gymnasium,
    driven in lock-step, gives the same rewards all the way but does not end the episode.
    """
    ours, ref = CarRacingObstacles(params=(0.31, 0.0)), CarRacing()
    ours.reset(seed=0)
    ref.reset(seed=0)
    no_render(ours)
    ref._render = lambda mode: np.zeros((96, 96, 3), np.uint8)
    for _ in range(5000):
        a = pursuit(ours, detour=range(60, 68))
        _, r, terminated, _, info = ours.step(a)
        _, r_ref, ref_terminated, _, _ = ref.step(a)
        assert r == r_ref and not ref_terminated
        if terminated:
            break
    assert terminated and info["lap_finished"]
    assert 0.95 * info["tiles_total"] < info["tiles_visited"] < info["tiles_total"]
    assert any(w.tiles and 0 in {t.idx for t in w.tiles} for w in ours.car.wheels)
    assert info["grass_ratio"] > 0  # the detour


def test_deterministic_on_reused_instance():
    actions = wandering(200, 1)
    psi = {"params": (0.6, 0.13)}
    env = CarRacingObstacles()
    first = rollout(env, 7, actions, psi)
    for seed in (1, 2):  # other episodes on the same instance, with other parameters
        rollout(env, seed, actions[::-1], {"params": (0.4, 0.5)})
    again = rollout(env, 7, actions, psi)
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    assert [{**i, "params": None} for i in first[2]] == [{**i, "params": None} for i in again[2]]


def _heading_changes(track) -> np.ndarray:
    beta = np.array([p[1] for p in track])
    return np.abs((np.diff(beta) + np.pi) % (2 * np.pi) - np.pi)


def test_kappa_sharpens_only_the_hairpins():
    """Same seed: the cap on the heading change per step rises, typical turns and track length do not change."""
    env = CarRacingObstacles()
    for seed in range(6):
        tracks = {}
        for kappa in (0.31, 0.71):
            env.reset(seed=seed, options={"params": (kappa, 0.0)})
            assert env.track_attempts == 1  # so both tracks come from the same checkpoints
            tracks[kappa] = env.track
        low, high = _heading_changes(tracks[0.31]), _heading_changes(tracks[0.71])
        assert low.max() <= 0.31 + 1e-12 and high.max() > 0.45
        assert (high > 0.31 + 1e-9).mean() < 0.1  # only a few percent of the steps turn faster than before
        assert high.mean() == pytest.approx(low.mean(), rel=0.1)
        assert len(tracks[0.71]) == pytest.approx(len(tracks[0.31]), rel=0.1)


def test_curbs_use_the_default_threshold_at_every_kappa():
    env = CarRacingObstacles()
    env.reset(seed=4, options={"params": (0.71, 0.0)})
    flags = cr.curbs(env.track)
    assert cr.CURB_THRESHOLD == 0.31 * 0.2
    assert sum(flags) == len(env.road_poly) - len(env.track) > 0  # one curb polygon per flagged tile


def test_higher_p_only_adds_obstacles_on_the_same_track():
    env = CarRacingObstacles()
    for seed in range(5):
        sets, tracks = {}, []
        for p in (0.0, 0.05, 0.13, 0.5):
            _, info = env.reset(seed=seed, options={"params": (0.31, p)})
            sets[p] = {(ob.tile, ob.x, ob.y) for ob in env.obstacles}
            tracks.append(env.track)
            assert info["obstacles"] == len(sets[p])
            n = len(env.track)
            assert all(cr.OBSTACLE_SKIP_START <= tile < n - cr.OBSTACLE_SKIP_END for tile, _, _ in sets[p])
        assert all(track == tracks[0] for track in tracks)  # p never changes the track
        assert not sets[0.0] and sets[0.05] <= sets[0.13] <= sets[0.5] and len(sets[0.5]) > len(sets[0.05])


def test_obstacle_count_is_p_times_eligible_tiles():
    env = CarRacingObstacles()
    counts, expected = 0, 0.0
    for seed in range(12):
        _, info = env.reset(seed=seed, options={"params": (0.31, 0.3)})
        counts += info["obstacles"]
        expected += 0.3 * (info["tiles_total"] - cr.OBSTACLE_SKIP_START - cr.OBSTACLE_SKIP_END)
    assert counts == pytest.approx(expected, rel=0.1)  # ~3500 tiles: binomial sd ~0.03 relative


def test_obstacles_lie_on_the_road():
    env = CarRacingObstacles(params=(0.71, 0.5))
    env.reset(seed=2)
    xy = np.array([(p[2], p[3]) for p in env.track])
    for ob in env.obstacles:
        assert np.sqrt(((xy - (ob.x, ob.y)) ** 2).sum(1)).min() <= cr.OBSTACLE_LATERAL * TRACK_WIDTH + 2.0


def test_instances_do_not_leak_parameters():
    a = CarRacingObstacles(params=(0.71, 0.13))
    b = CarRacingObstacles()
    _, ia = a.reset(seed=0)
    _, ib = b.reset(seed=0)
    track_a = a.track
    _, ia2 = a.reset(seed=0)
    np.testing.assert_array_equal(ia["params"], np.float32([0.71, 0.13]))
    np.testing.assert_array_equal(ib["params"], np.float32([0.31, 0.05]))
    assert a.track == track_a and b.track != track_a
    assert ia == {**ia2, "params": ia["params"]} and ia["obstacles"] > ib["obstacles"]


def test_queued_params_are_used_once_and_options_take_precedence():
    env = CarRacingObstacles()
    env.next_params = (0.5, 0.1)
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["params"], np.float32([0.5, 0.1]))
    np.testing.assert_array_equal(obs["params"], info["params"])
    _, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["params"], np.float32([0.31, 0.05]))
    env.next_params = (0.5, 0.1)
    _, info = env.reset(seed=0, options={"params": (0.4, 0.0)})
    np.testing.assert_array_equal(info["params"], np.float32([0.4, 0.0]))
    assert env.next_params is None


def test_vector_env_autoreset_takes_queued_params_and_info_every_step():
    vec = gym.vector.SyncVectorEnv(
        [lambda: gym.make("CarRacingObstacles-v0", max_episode_steps=15)] * 2,
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    vec.reset(seed=0)
    vec.set_attr("next_params", [(0.5, 0.1), (0.7, 0.13)])
    for _ in range(15):
        obs, _, terminated, truncated, info = vec.step(np.tile(np.float32([0.0, 0.5, 0.0]), (2, 1)))
        assert INFO_KEYS <= set(info)
    assert truncated.all() and not terminated.any()
    assert INFO_KEYS <= set(info["final_info"])
    np.testing.assert_array_equal(info["params"], np.float32([[0.5, 0.1], [0.7, 0.13]]))
    np.testing.assert_array_equal(obs["params"], info["params"])
    np.testing.assert_array_equal(info["final_info"]["params"], np.float32([[0.31, 0.05]] * 2))
    vec.close()


def _drive(env, seed, steps, obstacles=None):
    """Pursuit-drive ``steps`` steps on seed's obstacle-free track, with ``obstacles`` placed after reset."""
    env.reset(seed=seed, options=NO_OBSTACLES)
    if obstacles is not None:
        env._build_obstacles(obstacles)
    positions, rewards, infos, images = [], [], [], []
    for _ in range(steps):
        obs, r, terminated, _, info = env.step(pursuit(env))
        positions.append(tuple(env.car.hull.position))
        rewards.append(r)
        infos.append(info)
        images.append(obs["image"])
        assert not terminated
    return np.array(positions), np.array(rewards), infos, images


def test_driving_through_an_obstacle_costs_one_collision():
    """An obstacle on the car's path (from an obstacle-free drive) is hit once: -50, one encounter; one placed
    5 m beside the path is encountered but not hit. Sensors leave the car's motion unchanged."""
    env = CarRacingObstacles()
    path, free_rewards, _, _ = _drive(env, 0, 200)
    k, j = 150, 90
    direction = (path[j + 1] - path[j - 1]) / np.hypot(*(path[j + 1] - path[j - 1]))
    side = path[j] + 5.0 * np.array([direction[1], -direction[0]])  # 5 m to the right of the path
    assert 3.0 < np.hypot(*(path - side).T).min() < ENCOUNTER_RADIUS - 1  # near, but never touched
    on_path, beside = (9, *path[k], 0.0), (10, *side, 0.0)
    path2, rewards, infos, images = _drive(env, 0, 200, [on_path, beside])
    np.testing.assert_array_equal(path, path2)
    diff = rewards - free_rewards
    hit = np.flatnonzero(np.abs(diff) > 1e-9)
    assert len(hit) == 1 and diff[hit[0]] == pytest.approx(-COLLISION_PENALTY, abs=1e-9)
    final = infos[-1]
    assert final["collisions"] == 1 and final["obstacles"] == 2
    assert final["obstacles_encountered"] == 2 and final["collision_ratio"] == 0.5
    assert [ob.hit for ob in env.obstacles] == [True, False]
    first_seen = next(i for i, info in enumerate(infos) if info["obstacles_encountered"] == 2)
    assert first_seen < hit[0]  # the on-path obstacle is within ENCOUNTER_RADIUS before the car touches it
    assert np.hypot(*(path[hit[0]] - path[k])) < ENCOUNTER_RADIUS
    # both are drawn in yellow ahead of the car before it reaches them
    yellow = [((im[..., 0] > 200) & (im[..., 1] > 170) & (im[..., 2] < 90)).sum() for im in images[60 : hit[0] - 5]]
    assert min(yellow) > 0


def test_grass_ratio_counts_wheel_frames_off_the_tiles():
    env = CarRacingObstacles()
    env.reset(seed=1, options=NO_OBSTACLES)
    grass = road = 0
    for t in range(250):
        a = np.float32([0.0, 0.3, 0.0]) if t < 40 else np.float32([1.0, 0.6, 0.0])  # straight, then hard right
        _, _, terminated, _, info = env.step(a)
        off = sum(1 for w in env.car.wheels if not w.tiles)
        grass, road = grass + off, road + 4 - off
        assert info["grass_ratio"] == grass / max(1, road)
        if t == 39:
            assert info["grass_ratio"] == 0.0
    assert info["grass_ratio"] > 0.1
    assert info["tiles_visited"] == sum(t.road_visited for t in env.tiles) > 2


def test_rgb_array_and_human_modes_show_obstacles():
    env = gym.make("CarRacingObstacles-v0", render_mode="rgb_array")
    env.reset(seed=0, options={"params": (0.31, 0.5)})
    for _ in range(60):  # past gymnasium's zoom-in
        env.step(np.float32([0.0, 0.2, 0.0]))
    frame = env.render()
    assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8
    assert ((frame[..., 0] > 200) & (frame[..., 1] > 170) & (frame[..., 2] < 90)).sum() > 20
    human = gym.make("CarRacingObstacles-v0", render_mode="human")
    obs, _ = human.reset(seed=0)
    obs, *_ = human.step(np.float32([0.0, 1.0, 0.0]))
    assert obs["image"].shape == (96, 96, 3)
    human.close()  # quits pygame: other instances must still render (new score texts need a font)
    for _ in range(100):
        obs, *_ = env.step(np.float32([0.0, 1.0, 0.0]))
    assert obs["image"].shape == (96, 96, 3)


@pytest.mark.parametrize(
    "psi, match",
    [
        ((0.31,), "length 2"),
        ((0.31, 0.05, 0.0), "length 2"),
        ((float("nan"), 0.05), r"kappa=nan is outside its valid range \[0.05, 1\]"),
        ((1.5, 0.05), r"kappa=1.5 is outside its valid range \[0.05, 1\]"),
        ((0.31, -0.1), r"p=-0.1 is outside its valid range \[0, 0.5\]"),
        ((0.31, 0.6), r"p=0.6 is outside its valid range \[0, 0.5\]"),
        (("a", 0), "must be 2 numbers"),
    ],
)
def test_bad_params_raise_clear_errors(psi, match):
    env = CarRacingObstacles()
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options={"params": psi})
    with pytest.raises(ValueError, match=match):
        env.next_params = psi
    with pytest.raises(ValueError, match=match):
        CarRacingObstacles(params=psi)


def test_self_overlap_detection():
    circle = [(0.0, a, 100 * math.cos(a), 100 * math.sin(a)) for a in np.linspace(0, 2 * np.pi, 180, endpoint=False)]
    assert not self_overlapping(circle)
    # a long narrow spike: the way out and the way back run 10 m apart (< 2 * TRACK_WIDTH) for 30 steps
    spike = [(0.0, 0.0, 3.5 * i, 0.0) for i in range(30)] + [(0.0, 0.0, 3.5 * (29 - i), 10.0) for i in range(30)]
    assert self_overlapping(spike)
    assert not self_overlapping([(a, b, x, 2 * y) for a, b, x, y in spike])  # 20 m apart: fine


def test_self_overlapping_tracks_are_regenerated():
    """Seed 79 at kappa=1 first yields a track whose hairpin legs overlap; the env draws another one."""
    first = centre_line(np.random.default_rng(79), 1.0)
    assert first is not None and self_overlapping(first)
    env = CarRacingObstacles()
    env.reset(seed=79, options={"params": (1.0, 0.05)})
    assert env.track_attempts >= 2 and not self_overlapping(env.track)


def test_track_generation_gives_up_after_bounded_retries(monkeypatch):
    calls = []
    monkeypatch.setattr(cr, "self_overlapping", lambda track: calls.append(1) or True)
    env = CarRacingObstacles()
    with pytest.raises(RuntimeError, match=f"{MAX_TRACK_ATTEMPTS} attempts"):
        env.reset(seed=0)
    assert 0 < len(calls) <= MAX_TRACK_ATTEMPTS
    monkeypatch.undo()
    env.reset(seed=0)  # the instance is still usable
