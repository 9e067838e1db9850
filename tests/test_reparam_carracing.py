"""reparam_ppo_carracing.py: the multi-input agent, end-to-end smoke runs, resume, bad input."""

import helpers
import numpy as np
import pytest
import torch
from helpers import ROOT, check_run, kill_after_first_checkpoint, load_script, run_script

import envs

SCRIPT = ROOT / "reparam_ppo_carracing.py"
# the baselines' smoke settings (tests/test_baselines.py): 2 updates of 1000 steps, 100-step episodes, 1 E_eval episode
SMOKE = ["--total-timesteps", "2000", "--eval-freq", "1000", "--eval-episodes", "1", "--test-episodes", "2"]
SMOKE += ["--max-episode-steps", "100", "--eval-envs", "2"]
# and their FAST_CNN (the Nature-CNN update dominates a smoke run; 2 torch threads are many times slower on a busy core)
FAST_CNN = ["--update-epochs", "1", "--num-minibatches", "2", "--no-async-envs", "--torch-threads", "1"]


@pytest.fixture(scope="module")
def rc():
    return load_script(SCRIPT)


REPARAM = [*SMOKE, "--beta", "0.0", *FAST_CNN]
SHARED = pytest.mark.xdist_group("reparam_carracing_run")  # the tests that read reparam_run keep to one xdist worker


@pytest.fixture(scope="module")
def reparam_run(tmp_path_factory):
    """An uninterrupted REPARAM run: the smoke test checks it, the kill test's resumed run must reproduce it."""
    runs = tmp_path_factory.mktemp("carracing_reparam")
    run_script(SCRIPT, REPARAM, runs, "run")
    return runs / "run"


def make_agent(rc):
    env = envs.CarRacingObstacles()
    return rc.Agent(env.observation_space, env.action_space), env


def test_agent_shapes_and_uint8_input(rc):
    agent, env = make_agent(rc)
    obs, _ = env.reset(seed=0)
    x = torch.as_tensor(np.stack([obs["image"]] * 5))
    psi = torch.as_tensor(np.stack([obs["params"]] * 5))
    assert x.dtype == torch.uint8
    action, logprob, entropy, value, _ = agent.get_action_and_value(x, psi)
    assert action.shape == (5, 3) and logprob.shape == (5,) and entropy.shape == (5,) and value.shape == (5, 1)
    assert agent.get_value(x, psi).shape == (5, 1) and agent.act(x, psi).shape == (5, 3)
    _, logprob2, _, _, _ = agent.get_action_and_value(x, psi, action)
    torch.testing.assert_close(logprob, logprob2)
    conv_out = agent.cnn[:-2](x.permute(0, 3, 1, 2).float() / 255)
    assert conv_out.shape == (5, 64 * 8 * 8)  # the Nature CNN on 96 x 96 images


def test_value_gradient_in_psi_is_finite_and_nonzero(rc):
    agent, env = make_agent(rc)
    obs, _ = env.reset(seed=1)
    x = torch.as_tensor(np.stack([obs["image"]] * 4))
    psi = torch.tensor([[0.4, 0.08]] * 4, requires_grad=True)
    (g,) = torch.autograd.grad(agent.get_value(x, psi).sum(), psi)
    assert torch.isfinite(g).all() and (g.abs() > 0).all()


def test_unit_psi_input_is_the_raw_cnn_shown_u(rc):
    """--psi-input unit on the CNN: the psi MLP sees u = (psi - psi_min) / (psi_max - psi_min), the image is as before."""
    raw, env = make_agent(rc)
    unit = rc.Agent(env.observation_space, env.action_space, psi_range=envs.psi_range(rc.Args(psi_input="unit")))
    unit.load_state_dict(raw.state_dict())
    obs, _ = env.reset(seed=2)
    x, psi = torch.as_tensor(np.stack([obs["image"]] * 3)), torch.tensor([[0.31, 0.05], [0.51, 0.09], [0.71, 0.13]])
    u = torch.tensor([[0.0, 0.0], [0.5, 0.5], [1.0, 1.0]])
    torch.testing.assert_close(unit.get_value(x, psi), raw.get_value(x, u))
    torch.testing.assert_close(unit.act(x, psi), raw.act(x, u))


def test_defaults_are_the_stable_ppo_and_the_normalized_rule(rc):
    args = rc.Args()  # lr 1e-4 annealed and the normalized rule (lr 0.01 of each range, ratios 1:1)
    assert (args.learning_rate, args.anneal_lr, args.bound_rule) == (1e-4, True, "normalized")
    assert args.curriculum_lr == 0.01 and args.curriculum_lr_ratio == (1.0, 1.0)
    paper = rc.Args(learning_rate=5e-4, anneal_lr=False, bound_rule="paper")  # the paper's settings (table 3)
    assert paper.curriculum_lr == 2e-4 and paper.curriculum_lr_ratio == (1.0, 8.0)
    assert args.n_critic_samples == 200 and args.num_envs * args.num_steps == 1000
    assert args.async_envs is True and args.torch_threads == 2  # the smoke runs use 1 thread, sync envs but in Reparam-M
    np.testing.assert_array_equal(rc.Curriculum(args).psi_t, [0.32, 0.051])
    np.testing.assert_allclose(rc.Curriculum(paper).lr, [2e-4, 16e-4])


@pytest.mark.parametrize(
    "extra, method",
    [
        pytest.param([], "reparam", marks=SHARED),  # reparam_run
        # the user's command on the default AsyncVectorEnv (the only CarRacing training run of the suite with it)
        (["--beta", "1.0", "--update-epochs", "1", "--num-minibatches", "2", "--torch-threads", "1"], "reparam-m"),
        (["--bidirectional", *FAST_CNN], "reparam-a"),
    ],
)
def test_smoke(tmp_path, extra, method, request):
    if extra:
        run_script(SCRIPT, [*SMOKE, *extra], tmp_path, "run")
    results = check_run(
        tmp_path / "run" if extra else request.getfixturevalue("reparam_run"), "carracing", method, [1000, 2000], 2
    )
    assert {"collisions", "collision_ratio", "tiles_visited", "grass_ratio"} <= set(results["test"])
    args = results["args"]
    assert args["async_envs"] is ("--no-async-envs" not in (extra or REPARAM))
    assert (args["beta"], args["bidirectional"]) == (1.0 if method == "reparam-m" else 0.0, method == "reparam-a")
    # each update moved psi_t[j] up where g_j < 0 and (Reparam-A only) down where g_j > 0, else not at all
    sp = envs.param_space("carracing")
    assert [s for s, _ in results["curriculum_curve"]] == [1000, 2000]  # one entry per update
    prev = sp.init_bound
    for step, summary in results["curriculum_curve"]:
        bound, g = (np.array([summary[f"{k}_{n}"] for n in sp.names]) for k in ("upper", "grad"))
        assert np.all(np.isfinite(g)) and np.all(g != 0), summary
        moved = np.sign(-g) if method == "reparam-a" else np.where(g < 0, 1.0, 0.0)
        where = f"sign of the step of {sp.names} at {step}: {prev} -> {summary}"
        np.testing.assert_array_equal(np.sign(bound - prev), moved, err_msg=where)
        prev = bound


def test_bf16_run_end_to_end_and_its_warning_on_a_cpu_without_bf16(rc, tmp_path):
    """--bf16 through the whole script: rollout, update, curriculum, evaluation, test. Small, because where the CPU
    has no bfloat16 units (an AVX2-only CPU) autocast emulates it, many times slower, and the script says so."""
    tiny = ["--total-timesteps", "200", "--num-envs", "2", "--num-steps", "50", "--n-critic-samples", "100"]
    tiny += ["--eval-freq", "100", "--eval-episodes", "1", "--test-episodes", "1", "--max-episode-steps", "50"]
    tiny += ["--eval-envs", "1", "--beta", "1.0", "--bf16", *FAST_CNN]
    out = run_script(SCRIPT, tiny, tmp_path, "run")
    results = check_run(tmp_path / "run", "carracing", "reparam-m", [100, 200], 1)
    assert results["args"]["bf16"] is True and np.isfinite(results["test"]["mean"])
    emulated = envs.training.bf16_is_emulated(rc.Args(bf16=True))  # the run's own device: the CPU (no --cuda)
    assert ("warning: --bf16 on a CPU without bfloat16 units" in out.stderr) is emulated, out.stderr[-2000:]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_run_end_to_end_and_its_checkpoint_plays_on_the_cpu(tmp_path):
    """--cuda: the env workers on the CPU, the rollout's policy, the update, the curriculum gradient and the
    evaluations on the GPU; the record names the GPU, and the best.pt it wrote plays on a CPU-only agent."""
    run_script(SCRIPT, [*SMOKE, "--beta", "1.0", "--cuda", "--update-epochs", "1", "--num-minibatches", "2"], tmp_path, "run")
    results = check_run(tmp_path / "run", "carracing", "reparam-m", [1000, 2000], 2)
    assert results["args"]["cuda"] is True and np.isfinite(results["test"]["mean"])
    assert all(row["gpu"] for row in results["extra"]["machines"]), results["extra"]["machines"]
    play = load_script(ROOT / "experiments" / "play.py")
    assert play.main([str(tmp_path / "run" / "best.pt"), "--max-episode-steps", "50"]) == 0


@SHARED
def test_killed_run_resumes_to_the_same_result(tmp_path, reparam_run):
    """Killed after its first update (checkpoints every update, which change nothing of the record), resumed to
    2000 steps: the record of the uninterrupted run."""
    last = kill_after_first_checkpoint(SCRIPT, [*REPARAM, "--checkpoint-freq", "1"], tmp_path, "killed")
    run_script(SCRIPT, ["--resume", str(last)], tmp_path, "ignored")
    whole = envs.read_results(reparam_run / "results.json")
    resumed = envs.read_results(tmp_path / "killed" / "results.json")
    assert resumed["curriculum_curve"] == whole["curriculum_curve"]
    assert resumed["eval_curve"] == whole["eval_curve"]
    assert resumed["test_episodes"] == whole["test_episodes"]


@pytest.mark.parametrize(
    "bad, needle",
    [
        (["--curriculum-lr-ratio", "1", "8", "2"], "--curriculum-lr-ratio needs 2 values >= 0"),
        (["--init-bound", "0.9", "0.06"], "kappa=0.9 is outside the curriculum range [0.31, 0.71]"),
        (["--num-steps", "-5"], "--num-steps must be > 0"),
    ],
)
def test_bad_cli_input_is_one_clear_line(rc, tmp_path, capsys, bad, needle):
    """The first case through a subprocess (the real command line), the others in this process."""
    if bad[0] == "--curriculum-lr-ratio":
        out = run_script(SCRIPT, [*SMOKE, *bad], tmp_path, "bad", check=False)
        code, err = out.returncode, out.stderr
    else:
        code, err = helpers.cli_error(rc, [*SMOKE, *bad, "--runs-dir", str(tmp_path)], capsys)
    assert code == 2 and err.strip().count("\n") == 0 and needle in err, err
    assert not list(tmp_path.iterdir())  # refused before the run directory exists


def test_bf16_cnn_agrees_with_fp32_on_a_fixed_batch(rc):
    """--bf16 runs the Nature CNN under bfloat16 autocast: same loss to ~1e-5, gradients within bf16's precision."""
    env = envs.CarRacingObstacles()
    obs, _ = env.reset(seed=0, options={"params": (0.5, 0.1)})
    rng, images, psis = np.random.default_rng(0), [], []
    for t in range(63 * 3):  # 63 real frames (a minibatch), every third of a random drive
        obs, *_ = env.step(rng.uniform([-1, 0, 0], [1, 1, 1]).astype(np.float32))
        if t % 3 == 0:
            images.append(obs["image"])
            psis.append(obs["params"])
    x, psi = torch.as_tensor(np.stack(images)), torch.as_tensor(np.stack(psis))
    actions = torch.as_tensor(rng.uniform(-1, 1, (63, 3)), dtype=torch.float32)
    returns = torch.as_tensor(rng.normal(0, 10, 63), dtype=torch.float32)
    torch.manual_seed(0)
    fp32 = rc.Agent(env.observation_space, env.action_space)
    bf16 = rc.Agent(env.observation_space, env.action_space, bf16=True)
    bf16.load_state_dict(fp32.state_dict())

    def loss_and_grads(agent):
        _, logprob, _, value, _ = agent.get_action_and_value(x, psi, actions)
        loss = -(logprob * (returns - returns.mean())).mean() + ((value.view(-1) - returns) ** 2).mean()
        loss.backward()
        return loss.item(), [p.grad.flatten() for p in agent.parameters()]

    (l32, g32), (l16, g16) = loss_and_grads(fp32), loss_and_grads(bf16)
    assert bf16.cnn[0].weight.dtype == torch.float32  # autocast: the weights stay fp32
    assert abs(l16 - l32) <= 1e-4 * abs(l32)  # measured: 7e-6 relative
    cos = [torch.nn.functional.cosine_similarity(a, b, dim=0).item() for a, b in zip(g16, g32) if b.norm() > 0]
    assert min(cos) > 0.98  # measured: the conv layers' gradients within ~10% (cosine >= 0.995), the heads within 0.5%
    assert torch.nn.functional.cosine_similarity(torch.cat(g16), torch.cat(g32), dim=0) > 0.999

    # PPO's ratio starts at 1 under bf16 too: the rollout's log-probabilities (batches of num_envs = 4) equal the
    # update's (a minibatch of 63) for the same weights and inputs. Measured: at most 3.8e-6 apart.
    with torch.no_grad():
        whole = bf16.get_action_and_value(x, psi, actions)
        parts = [bf16.get_action_and_value(x[i : i + 4], psi[i : i + 4], actions[i : i + 4]) for i in range(0, 63, 4)]
    assert torch.allclose(torch.cat([p[1] for p in parts]), whole[1], atol=1e-4)
    assert torch.allclose(torch.cat([p[3] for p in parts]), whole[3], atol=1e-4)
    env.close()
