"""The benchmark protocol: fixed sets, evaluation runner, IQM and aggregates, results.json."""

import dataclasses
import json
import math
import multiprocessing
import os
import stat
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import envs
from envs.results import SCHEMA_VERSION

NAMES = ["walker", "carracing"]  # the sets need only the parameter spaces, not the environments
ROOT = Path(__file__).resolve().parents[1]


# -- sets --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_sets_sizes_types_and_ranges(name):
    space = envs.param_space(name)
    for pairs, size in ((envs.eval_set(name), 10), (envs.test_set(name), 500)):
        assert len(pairs) == size
        for psi, seed in pairs:
            assert isinstance(psi, np.ndarray) and psi.dtype == np.float64 and psi.shape == (space.dim,)
            assert type(seed) is int and 0 <= seed < 2**31
        psi = np.array([p for p, _ in pairs])
        assert np.all(psi >= space.low) and np.all(psi <= space.high)
    # 500 uniform draws cover most of every dimension's range
    psi = np.array([p for p, _ in envs.test_set(name)])
    span = space.high - space.low
    assert np.all(psi.min(0) < space.low + 0.05 * span) and np.all(psi.max(0) > space.high - 0.05 * span)


@pytest.mark.parametrize("name", NAMES)
def test_sets_disjoint_seeds(name):
    eval_seeds = [s for _, s in envs.eval_set(name)]
    test_seeds = [s for _, s in envs.test_set(name)]
    assert len(set(eval_seeds)) == 10 and len(set(test_seeds)) == 500
    assert not set(eval_seeds) & set(test_seeds)


def _as_json(pairs):
    return [[psi.tolist(), seed] for psi, seed in pairs]


@pytest.mark.parametrize("name", NAMES)
def test_sets_stable_across_calls_and_copies(name):
    a, b = envs.test_set(name), envs.test_set(name)
    assert _as_json(a) == _as_json(b)
    a[0][0][:] = 0.0  # a caller mutating its copy does not change the set
    assert _as_json(envs.test_set(name)) == _as_json(b)
    assert _as_json(envs.eval_set(name)) == _as_json(envs.eval_set(name))


def test_sets_stable_across_processes():
    code = (
        "import json, envs; "
        "print(json.dumps({n: [[[p.tolist(), s] for p, s in f(n)] for f in (envs.eval_set, envs.test_set)] "
        "for n in ('walker', 'carracing')}))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345", "SDL_VIDEODRIVER": "dummy"}  # a different hash salt
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    theirs = json.loads(out.stdout.strip().splitlines()[-1])
    for name in NAMES:
        assert theirs[name] == [_as_json(envs.eval_set(name)), _as_json(envs.test_set(name))]


def test_sets_pinned():
    # Regression guard: these numbers define E_eval/E_test; any change invalidates published results.
    psi, seed = envs.eval_set("walker")[0]
    np.testing.assert_allclose(psi, [2.7236538391883816, 0.17332641625728087, 0.00029819597177433766], rtol=1e-12)
    assert seed == 1129562887
    psi, seed = envs.test_set("carracing")[-1]
    np.testing.assert_allclose(psi, [0.6582269881959233, 0.09013922724679829], rtol=1e-12)
    assert seed == 890777450


def test_sets_unknown_env():
    with pytest.raises(ValueError, match="unknown"):
        envs.eval_set("pong")


# -- IQM and aggregates ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "values, expected",
    [
        ([5.0], 5.0),  # n < 4: nothing trimmed
        ([1.0, 3.0], 2.0),
        ([3.0, 1.0, 2.0], 2.0),
        ([4.0, 1.0, 3.0, 2.0], 2.5),  # trim 1 each end
        ([1.0, 2.0, 3.0, 4.0, 100.0], 3.0),  # n = 5: int(1.25) = 1
        ([7, 1, 3, 5, 2, 6, 4], 4.0),  # n = 7: int(1.75) = 1, mean of 2..6
        ([1, 1, 1, 2, 2, 3, 10, 10], 2.0),  # ties: sorted 1 1 | 1 2 2 3 | 10 10
        (list(range(10)), 4.5),  # n = 10: trim 2, mean of 2..7
        ([-1.0, -1.0, -1.0, -1.0, -1.0, -1.0], -1.0),
    ],
)
def test_iqm(values, expected):
    assert envs.iqm(values) == pytest.approx(expected)
    assert envs.iqm(np.array(values)) == pytest.approx(expected)


def test_iqm_empty():
    with pytest.raises(ValueError):
        envs.iqm([])


def _walker_record(ret, length, failure, pits, encountered, falls, steps, distance):
    return dict(
        {"return": ret, "length": length, "params": [2.5, 0.1, 0.0], "seed": 0},
        failure=failure,
        pits=pits,
        pits_encountered=encountered,
        pit_falls=falls,
        walking_steps=steps,
        distance=distance,
    )


def test_aggregate_walker():
    records = [
        _walker_record(10.0, 100, "pit", 3, 2, 1, 10, 5.0),
        _walker_record(20.0, 200, "slip", 0, 0, 0, 20, 10.0),
        _walker_record(30.0, 300, "slope", 1, 1, 0, 30, 15.0),
        _walker_record(np.float64(100.0), 1600, "none", 2, 1, 0, 40, 90.0),
    ]
    agg = envs.aggregate(records, "walker")
    assert agg["n"] == 4
    assert agg["mean"] == pytest.approx(40.0)
    assert agg["std"] == pytest.approx(math.sqrt(1250.0))  # population std: (900 + 400 + 100 + 3600) / 4
    assert agg["iqm"] == pytest.approx(25.0)
    assert agg["length"] == pytest.approx(550.0)
    assert agg["pit_fall_ratio"] == pytest.approx(0.25)  # 1 fall / 4 pits encountered
    assert agg["slope_failure_ratio"] == pytest.approx(0.25)
    assert agg["slip_failure_ratio"] == pytest.approx(0.25)
    assert agg["walking_steps"] == pytest.approx(25.0)
    assert agg["distance"] == pytest.approx(30.0)
    assert all(type(v) in (int, float) for v in agg.values())  # plain Python: JSON-ready
    no_pits = envs.aggregate([_walker_record(1.0, 10, "other", 0, 0, 0, 0, 1.0)], "walker")
    assert no_pits["pit_fall_ratio"] == 0.0 and no_pits["std"] == 0.0 and no_pits["slope_failure_ratio"] == 0.0


def _car_record(ret, collisions, obstacles, encountered, visited, total, grass):
    return dict(
        {"return": ret, "length": 1000, "params": [0.31, 0.05], "seed": 0},
        collisions=collisions,
        obstacles=obstacles,
        obstacles_encountered=encountered,
        collision_ratio=collisions / max(1, encountered),
        tiles_visited=visited,
        tiles_total=total,
        grass_ratio=grass,
    )


def test_aggregate_carracing():
    records = [
        _car_record(500.0, 2, 10, 4, 200, 300, 0.1),
        _car_record(700.0, 0, 8, 6, 150, 250, 0.3),
        _car_record(600.0, 1, 12, 0, 280, 280, 0.2),
    ]
    agg = envs.aggregate(records, "carracing")
    assert agg["n"] == 3
    assert agg["mean"] == pytest.approx(600.0)
    assert agg["std"] == pytest.approx(math.sqrt(20000.0 / 3))
    assert agg["iqm"] == pytest.approx(600.0)  # n = 3: nothing trimmed
    assert agg["collisions"] == pytest.approx(1.0)
    assert agg["collision_ratio"] == pytest.approx(0.3)  # 3 collisions / 10 encountered, not the mean of per-episode ratios
    assert agg["tiles_visited"] == pytest.approx(210.0)
    assert agg["tiles_visited_fraction"] == pytest.approx((2 / 3 + 0.6 + 1.0) / 3)
    assert agg["grass_ratio"] == pytest.approx(0.2)


def test_aggregate_errors():
    with pytest.raises(ValueError, match="unknown environment"):
        envs.aggregate([_walker_record(1.0, 10, "other", 0, 0, 0, 0, 1.0)], "pong")
    with pytest.raises(ValueError):
        envs.aggregate([], "walker")


# -- evaluate ----------------------------------------------------------------------------------------------------
MAX_STEPS = 200


def _policy(obs):
    """Deterministic and observation-dependent: kneel and hold on high friction, go limp (and fall) otherwise."""
    state, psi = np.asarray(obs["state"]), np.asarray(obs["params"])
    angles, speeds = state[..., [4, 6, 9, 11]], state[..., [5, 7, 10, 12]]
    hold = np.clip(10.0 * (np.array([0.1, 1.0, -0.1, 1.0]) - angles) - 0.5 * speeds, -1.0, 1.0)
    return np.where(psi[..., :1] > 2.5, hold, 0.0)


def _single_env_records(pairs):
    env = gym.make(envs.ENV_IDS["walker"], max_episode_steps=MAX_STEPS)
    records = []
    for psi, seed in pairs:
        obs, _ = env.reset(seed=seed, options={"params": psi})
        total, length = 0.0, 0
        while True:
            batch = {k: v[None] for k, v in obs.items()}
            obs, reward, terminated, truncated, info = env.step(_policy(batch)[0].astype(np.float32))
            total += float(reward)
            length += 1
            if terminated or truncated:
                break
        records.append((total, length, terminated, truncated, info))
    env.close()
    return records


@pytest.fixture(scope="module")
def walker_pairs():
    pairs = envs.eval_set("walker")[:5]
    # both regimes, in an order where episodes finish out of order: long (held) and short (limp) ones
    pairs[0] = (np.array([2.9, 0.1, 0.005]), pairs[0][1])
    pairs[1] = (np.array([2.1, 0.1, 0.005]), pairs[1][1])
    pairs[3] = (np.array([2.2, 0.2, 0.0]), pairs[3][1])
    return pairs


@pytest.fixture(scope="module")
def reference(walker_pairs):
    return _single_env_records(walker_pairs)


# (num_envs, asynchronous, processes): in this process; one sub-env here and one in a worker; two here and two in a
# worker; one here and two workers of one sub-env each
LAYOUTS = [(1, False, None), (2, False, None), (2, True, 2), (4, True, 2), (3, True, 3)]


@pytest.mark.parametrize("num_envs, asynchronous, processes", LAYOUTS)
def test_evaluate_matches_single_env(walker_pairs, reference, num_envs, asynchronous, processes):
    records = envs.evaluate(
        _policy, "walker", walker_pairs, num_envs=num_envs, asynchronous=asynchronous, processes=processes, max_steps=MAX_STEPS
    )
    assert len(records) == len(walker_pairs)
    lengths = {r["length"] for r in records}
    assert MAX_STEPS in lengths and min(lengths) < MAX_STEPS  # the test covers both truncation and termination
    for rec, (psi, seed), (total, length, terminated, truncated, info) in zip(records, walker_pairs, reference, strict=True):
        assert rec["seed"] == seed and rec["params"] == psi.tolist()
        assert rec["return"] == total  # bit-identical episodes
        assert (rec["length"], rec["terminated"], rec["truncated"]) == (length, terminated, truncated)
        for key in ("failure", "pits", "pits_encountered", "pit_falls", "walking_steps", "distance"):
            assert rec[key] == info[key], key
        assert all(type(v) in (int, float, bool, str, list) for v in rec.values())
    json.dumps(records)  # plain Python


def test_evaluate_more_envs_than_pairs_and_progress(walker_pairs, reference, capsys):
    records = envs.evaluate(
        _policy, "walker", walker_pairs[:2], num_envs=4, asynchronous=False, max_steps=MAX_STEPS,
        progress=True, progress_interval_s=0.0, desc="test",
    )  # fmt: skip
    assert [r["return"] for r in records] == [ref[0] for ref in reference[:2]]
    err = capsys.readouterr().err
    assert "test 1/2" in err and "test 2/2" in err


class _CountSteps(gym.Wrapper):
    calls: list = []

    def step(self, action):
        _CountSteps.calls.append(1)
        return self.env.step(action)


def test_evaluate_steps_only_live_episodes(walker_pairs, reference, monkeypatch):
    """A sub-env whose episode is over is stepped no more: env steps = the episodes' lengths, with 4 sub-envs on 5
    episodes of different lengths (a gymnasium vector env would step the idle ones too)."""
    real = envs.protocol._make_env
    monkeypatch.setattr(envs.protocol, "_make_env", lambda env_id, kwargs: _CountSteps(real(env_id, kwargs)))
    _CountSteps.calls = []
    records = envs.evaluate(_policy, "walker", walker_pairs, num_envs=4, asynchronous=False, max_steps=MAX_STEPS)
    assert [r["return"] for r in records] == [ref[0] for ref in reference]
    assert len(_CountSteps.calls) == sum(r["length"] for r in records)


class _FailAtStep(gym.Wrapper):
    def __init__(self, env, at: int, how: str):
        super().__init__(env)
        self.at, self.how, self.steps = at, how, 0

    def step(self, action):
        self.steps += 1
        if self.steps == self.at:
            if self.how == "die":
                os._exit(3)  # a crash: the worker process is gone without an answer
            raise ValueError("a broken env")
        return self.env.step(action)


@pytest.mark.parametrize("where, how, message", [
    ("worker", "raise", "evaluation sub-env 3: ValueError: a broken env"),
    ("here", "raise", "evaluation sub-env 2: ValueError: a broken env"),
    ("worker", "die", "evaluation worker process of sub-envs 1, 3 died"),
])  # fmt: skip
def test_evaluate_names_a_failing_sub_env_and_closes_the_others(walker_pairs, monkeypatch, where, how, message):
    """Sub-envs 0 and 2 run in this process, 1 and 3 in one worker: the second env built in either process fails
    at its 5th step. The error names it (or its worker), and no worker is left behind."""
    built = []  # per process: the worker is forked before this process builds its envs

    def make(env_id, kwargs):
        built.append(env_id)
        env = gym.make(env_id, **kwargs)
        in_worker = multiprocessing.parent_process() is not None
        return _FailAtStep(env, 5, how) if len(built) == 2 and in_worker == (where == "worker") else env

    monkeypatch.setattr(envs.protocol, "_make_env", make)
    with pytest.raises(RuntimeError, match=message):
        envs.evaluate(_policy, "walker", walker_pairs, num_envs=4, processes=2, max_steps=MAX_STEPS, context="fork")
    assert not multiprocessing.active_children()


def test_evaluate_default_layout_is_one_process_per_core(walker_pairs, reference, monkeypatch):
    """The scripts' call (asynchronous, no processes given): as many processes as cores, at most one per sub-env."""
    layouts = []
    real = envs.protocol._SubEnvs
    monkeypatch.setattr(
        envs.protocol, "_SubEnvs", lambda fns, processes, context: layouts.append(processes) or real(fns, processes, context)
    )
    for cores in (8, 2, 1):
        monkeypatch.setattr(envs.protocol, "usable_cores", lambda cores=cores: cores)
        records = envs.evaluate(_policy, "walker", walker_pairs, num_envs=3, max_steps=MAX_STEPS)
        assert [r["return"] for r in records] == [ref[0] for ref in reference]
    assert layouts == [3, 2, 1]
    monkeypatch.undo()
    monkeypatch.delattr(os, "sched_getaffinity", raising=False)  # e.g. macOS
    monkeypatch.setattr(os, "cpu_count", lambda: None)
    assert envs.base.usable_cores() == 1


def test_evaluate_carracing_records_do_not_depend_on_the_processes():
    """The CarRacing sub-envs render their images in whichever process holds them: same records in every layout."""
    pairs = envs.eval_set("carracing")[:3]

    def steer(obs):  # deterministic, depends on the image (so a wrong frame would change the actions)
        green = obs["image"][:, 60:84, :, 1].astype(np.float64).mean(axis=(1, 2)) / 255.0
        return np.stack([np.sin(8.0 * green), np.full_like(green, 0.3), np.zeros_like(green)], 1)

    layouts = [dict(asynchronous=False), dict(processes=2), dict(processes=3)]
    runs = [envs.evaluate(steer, "carracing", pairs, num_envs=3, max_steps=60, **kw) for kw in layouts]
    assert runs[0] == runs[1] == runs[2]
    assert len({r["return"] for r in runs[0]}) == 3  # three different episodes


def test_evaluate_errors(walker_pairs):
    assert envs.evaluate(_policy, "walker", []) == []
    with pytest.raises(ValueError, match="num_envs"):
        envs.evaluate(_policy, "walker", walker_pairs, num_envs=0)
    with pytest.raises(ValueError, match="processes must be >= 1"):
        envs.evaluate(_policy, "walker", walker_pairs, processes=0)
    with pytest.raises(ValueError, match="shape"):
        envs.evaluate(lambda obs: np.zeros(4), "walker", walker_pairs[:1], num_envs=1, max_steps=5)
    with pytest.raises(ValueError, match="outside its valid range"):
        envs.evaluate(_policy, "walker", [(np.array([99.0, 0.0, 0.0]), 1)], num_envs=1, max_steps=5)
    with pytest.raises(ValueError, match="unknown"):
        envs.evaluate(_policy, "pong", walker_pairs)


# -- results.json ------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Args:
    env: str = "walker"
    seed: int = 1
    total_timesteps: int = 1000
    resume: str | None = None


def _write(path, **overrides):
    records = [
        _walker_record(np.float64(-90.5), np.int64(120), "other", 2, 1, 0, 3, np.float32(2.25)),
        _walker_record(-80.0, 1600, "none", 1, 1, 0, 50, 30.0),
    ]
    kwargs = dict(
        args=_Args(),
        env="walker",
        method="reparam",
        seed=np.int64(1),
        train_time_s=np.float32(12.5),
        eval_curve=[(np.int64(10_000), np.float64(-95.0), np.float32(2.0)), (20_000, -90.0, 1.5)],
        curriculum_curve=[(0, {"bound": np.array([2.1, 0.02, 0.001])}), (np.int64(1000), {"bound": [2.2, 0.03, 0.002]})],
        best_step=np.int64(20_000),
        test=envs.aggregate(records, "walker"),
        test_episodes=records,
        commit="0123abc",
    )
    kwargs.update(overrides)
    return envs.write_results(path, **kwargs)


def test_results_round_trip(tmp_path):
    path = _write(tmp_path / "run" / "results.json")
    data = envs.read_results(path)
    assert data["schema_version"] == SCHEMA_VERSION
    assert data["args"] == {"env": "walker", "seed": 1, "total_timesteps": 1000, "resume": None}
    assert (data["git_commit"], data["env"], data["method"], data["seed"]) == ("0123abc", "walker", "reparam", 1)
    assert data["train_time_s"] == 12.5 and data["best_step"] == 20_000
    assert data["eval_curve"] == [[10_000, -95.0, 2.0], [20_000, -90.0, 1.5]]
    assert data["curriculum_curve"] == [[0, {"bound": [2.1, 0.02, 0.001]}], [1000, {"bound": [2.2, 0.03, 0.002]}]]
    assert data["test"]["n"] == 2 and data["test"]["mean"] == pytest.approx(-85.25)
    assert data["test_episodes"][0]["return"] == -90.5 and data["test_episodes"][0]["distance"] == 2.25
    assert data["test_episodes"][0]["length"] == 120
    assert os.listdir(path.parent) == ["results.json"]  # no temp file left behind
    assert envs.read_results(_write(path, commit=None))["git_commit"] != ""  # overwrite in place; commit looked up


def test_results_file_has_the_umask_mode(tmp_path):
    """results.json is readable by others as every other file of a run (a temp file from mkstemp would be 0600)."""
    old = os.umask(0o022)
    try:
        path = _write(tmp_path / "results.json")
        assert stat.S_IMODE(path.stat().st_mode) == 0o644
        os.umask(0o077)
        assert stat.S_IMODE(_write(tmp_path / "private.json").stat().st_mode) == 0o600
    finally:
        os.umask(old)


def test_results_failed_write_keeps_old_file(tmp_path):
    path = _write(tmp_path / "results.json")
    before = path.read_text()
    with pytest.raises(TypeError, match="args"):
        _write(path, args={"bad": object()})
    assert path.read_text() == before and os.listdir(tmp_path) == ["results.json"]


def test_results_truncated(tmp_path):
    path = _write(tmp_path / "results.json")
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(envs.ResultsError, match="results.json") as e:
        envs.read_results(path)
    assert isinstance(e.value, ValueError) and "truncated" in str(e.value)


def test_results_missing_key(tmp_path):
    path = _write(tmp_path / "results.json")
    data = json.loads(path.read_text())
    del data["test"]
    path.write_text(json.dumps(data))
    with pytest.raises(envs.ResultsError, match=r"results\.json.*missing required keys \['test'\]"):
        envs.read_results(path)
    path.write_text("[1, 2]")
    with pytest.raises(envs.ResultsError, match="JSON object"):
        envs.read_results(path)


def test_git_commit(tmp_path):
    commit = envs.git_commit()
    assert commit == "unknown" or len(commit) == 40
    assert envs.git_commit(tmp_path) == "unknown"  # not a repository


def test_a_stop_request_ends_an_evaluation_before_its_next_step(tmp_path):
    """A trainer asked to stop (SIGTERM) must not wait for a whole E_eval: the evaluation ends, nothing is recorded."""
    calls = []

    def act(obs):
        calls.append(1)
        return np.zeros((len(obs["state"]), 4))

    pairs = envs.eval_set("walker")[:4]
    with pytest.raises(envs.EvaluationStopped, match="stopped after 0 of 4 episodes"):
        envs.evaluate(act, "walker", pairs, num_envs=2, asynchronous=False, stop=lambda: len(calls) >= 5)
    assert len(calls) == 5  # it stopped at the first check after the request

    class Writer:
        def add_scalar(self, *a):
            raise AssertionError("nothing is recorded")

    class StandStill:
        def act(self, x, psi):
            return x[:, :4] * 0

    agent = StandStill()
    progress = {"eval_curve": [], "best": None}
    args = type("Args", (), {"capture_video": False})()
    done = envs.evaluate_during_training(
        agent,
        "walker",
        pairs,
        step=1000,
        progress=progress,
        run_dir=str(tmp_path),
        writer=Writer(),
        args=args,
        num_envs=2,
        asynchronous=False,
        stop=lambda: True,
    )
    assert done is False and progress == {"eval_curve": [], "best": None} and not (tmp_path / "best.pt").exists()
