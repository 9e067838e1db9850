"""EpisodeReplay: a vector env rebuilt from its records continues exactly like the original."""

import gymnasium as gym
import numpy as np
import pytest

import envs

SAME_STEP = gym.vector.AutoresetMode.SAME_STEP


def make(params):
    def thunk():
        env = gym.make("BipedalWalkerTerrain-v0", max_episode_steps=120, params=params)
        return envs.EpisodeReplay(gym.wrappers.RecordEpisodeStatistics(env))

    return thunk


def vec_env(async_=False):
    fns = [make((2.2, 0.2, 0.005)), make((2.9, 0.1, 0.0))]
    cls = gym.vector.AsyncVectorEnv if async_ else gym.vector.SyncVectorEnv
    return cls(fns, autoreset_mode=SAME_STEP)


def run(vec, actions):
    out = []
    for a in actions:
        obs, r, term, trunc, info = vec.step(a)
        out.append((obs["state"].copy(), r.copy(), term.copy(), trunc.copy()))
        if "episode" in info:
            out.append(("episode", info["episode"]["r"].copy(), info["_episode"].copy()))
    return out


@pytest.mark.parametrize("async_", [False, True])
def test_rebuilt_vector_env_continues_identically(async_):
    actions = np.random.default_rng(0).uniform(-1, 1, size=(500, 2, 4)).astype(np.float32)
    original = vec_env(async_)
    original.reset(seed=3)
    run(original, actions[:250])  # several autoresets (120-step limit) and an unfinished episode in each env
    records = original.get_attr("record")
    assert all(0 < len(r["actions"]) < 120 for r in records)
    expected = run(original, actions[250:])

    rebuilt = vec_env(async_)
    rebuilt.reset(seed=99)  # anything: the records override it
    for i, record in enumerate(records):
        mask = np.arange(2) == i
        obs, _ = rebuilt.reset(options={"reset_mask": mask, "replay": record})
    got = run(rebuilt, actions[250:])
    assert len(got) == len(expected)
    for g, e in zip(got, expected, strict=True):
        for a, b in zip(g, e, strict=True):
            np.testing.assert_array_equal(a, b)
    original.close()
    rebuilt.close()


def test_record_of_another_episode_is_rejected():
    env = make((2.5, 0.0, 0.0))()
    env.reset(seed=0)
    for _ in range(100):
        env.step(np.zeros(4, np.float32))
    record = env.record
    record["actions"] = record["actions"] * 3  # longer than the 120-step limit allows
    with pytest.raises(ValueError, match="ended at replayed step"):
        env.reset(options={"replay": record})
    with pytest.raises(ValueError, match="not an EpisodeReplay record"):
        env.reset(options={"replay": {"seed": 1}})


def test_discounted_return_is_the_sum_of_discounted_rewards_and_survives_a_replay():
    def make_discounted():
        env = gym.make("BipedalWalkerTerrain-v0", max_episode_steps=80, params=(2.5, 0.1, 0.0))
        return envs.EpisodeReplay(envs.DiscountedReturn(env, gamma=0.9))

    actions = np.random.default_rng(1).uniform(-1, 1, size=(80, 4)).astype(np.float32)
    env = make_discounted()
    env.reset(seed=5)
    rewards, info, k = [], {}, 0
    while "discounted_return" not in info:
        _, r, _, _, info = env.step(actions[k])
        rewards.append(float(r))
        k += 1
        if k == 30:  # mid-episode: rebuild a second env from the record, as a resume does
            other = make_discounted()
            other.reset(options={"replay": env.record})
    assert info["discounted_return"] == pytest.approx(sum(r * 0.9**t for t, r in enumerate(rewards)), rel=1e-12)
    assert k >= 30, "the episode ended before the replay point"
    for t in range(30, k):
        _, _, _, _, other_info = other.step(actions[t])
    assert other_info["discounted_return"] == info["discounted_return"]
    with pytest.raises(ValueError, match="gamma"):
        envs.DiscountedReturn(env, gamma=0.0)


# -- durable checkpoints ----------------------------------------------------------------------------------------
def fsynced_paths(monkeypatch):
    """Record the path of every descriptor os.fsync is called on."""
    import os

    seen, real = [], os.fsync

    def spy(fd):
        seen.append(os.readlink(f"/proc/self/fd/{fd}"))
        return real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    return seen


def test_save_atomic_fsyncs_the_file_and_its_directory(tmp_path, monkeypatch):
    import torch

    seen = fsynced_paths(monkeypatch)
    path = tmp_path / "last.pt"
    envs.save_atomic({"step": 7}, path)
    assert torch.load(path)["step"] == 7
    assert any(p.startswith(f"{path}.tmp") for p in seen), seen  # the data, before the rename
    assert str(tmp_path) in seen  # the rename, after it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


def test_a_failed_save_leaves_the_old_file_and_no_temp_file(tmp_path):
    import pickle

    import torch

    path = tmp_path / "last.pt"
    envs.save_atomic({"step": 1}, path)
    with pytest.raises((pickle.PicklingError, AttributeError)):  # a lambda cannot be pickled
        envs.save_atomic({"step": 2, "unpicklable": lambda: 0}, path)
    assert torch.load(path)["step"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


def test_results_json_rename_is_fsynced(tmp_path, monkeypatch):
    from test_protocol import _write

    seen = fsynced_paths(monkeypatch)
    _write(tmp_path / "run" / "results.json")
    assert str(tmp_path / "run") in seen
