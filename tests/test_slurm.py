"""experiments/sweep.py --launcher slurm: the batch scripts, a task's own time-limit requeue, and a tiny grid on a
real Slurm (experiments/slurm/local_cluster.sh) with a task requeued mid-run that must end as an uninterrupted run.

The real-Slurm test needs a cluster that `sinfo` reaches (SLURM_CONF set as `local_cluster.sh up` prints). Without
one it is skipped, except under CI=true, where `.ci/run` brings the cluster up and a skip would hide a failure."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import ENV, ROOT, run_script

import envs

sys.path.insert(0, str(ROOT / "experiments"))
import sweep  # noqa: E402  (a dataclass module: it must be in sys.modules)

TINY = ["--eval-episodes", "1", "--test-episodes", "2", "--max-episode-steps", "100"]


def test_batch_scripts_carry_each_envs_resources_and_only_unfinished_runs(tmp_path, capsys):
    done = tmp_path / "walker__vanilla__0"
    done.mkdir()
    (done / "results.json").write_text("{}")
    argv = ["--launcher", "slurm", "--env", "both", "--methods", "vanilla,reparam", "--seeds", "0", "--dry-run"]
    argv += ["--runs-dir", str(tmp_path), "--partition", "cpu", "--account", "lab", "--sbatch-arg=--qos=long"]
    assert sweep.main([*argv, "--", "--eval-freq", "5000"]) == 0
    out = capsys.readouterr().out
    walker, carracing = out.split("#!/bin/bash")[1:]
    assert "runs=(walker__reparam__0)" in walker and "--array=0-0" in walker  # vanilla seed 0 is finished
    assert "runs=(carracing__vanilla__0 carracing__reparam__0)" in carracing and "--array=0-1" in carracing
    for script, cpus, mem, limit in ((walker, 1, "2G", "2:00:00"), (carracing, 2, "4G", "6:00:00")):
        for option in (f"--cpus-per-task={cpus}", f"--mem={mem}", f"--time={limit}", "--requeue", "--signal=B:USR1@300"):
            assert f"#SBATCH {option}\n" in script, option
        for option in ("--partition=cpu", "--account=lab", "--qos=long"):
            assert f"#SBATCH {option}\n" in script, option
        assert "--gres" not in script
        assert f'--task "$run" --runs-dir {tmp_path} --total-timesteps 1000000 -- --eval-freq 5000 >>' in script
        assert f'{tmp_path}/"$run"/slurm.log 2>&1' in script  # the task's output in its run directory
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walker__vanilla__0"]  # a dry run writes nothing

    argv = ["--launcher", "slurm", "--env", "carracing", "--methods", "reparam", "--seeds", "0", "--dry-run"]
    assert sweep.main([*argv, "--runs-dir", str(tmp_path), "--time", "1:00:00", "--mem", "3G", "--", "--cuda"]) == 0
    script = capsys.readouterr().out
    assert "#SBATCH --gres=gpu:1\n" in script and "#SBATCH --time=1:00:00\n" in script and "#SBATCH --mem=3G\n" in script


@pytest.mark.parametrize(
    "bad, message",
    [
        (["--cpus", "0"], "--cpus must be > 0"),
        (["--task", "walker__foo__1"], "is not a run of the grid"),
        (["--partition", "cpu\n#SBATCH --no-requeue"], "--partition 'cpu\\n#SBATCH --no-requeue': an #SBATCH value"),
        (["--time", "4:00:00 "], "--time '4:00:00 ': an #SBATCH value must be non-empty, without whitespace"),
        (["--sbatch-arg=--qos=long\n"], "--sbatch-arg '--qos=long\\n'"),
        (["--account", ""], "--account '': an #SBATCH value must be non-empty"),
        (["--runs-dir", "runs/my runs"], "cannot hold whitespace, quotes, backslashes or '%'"),
        (["--runs-dir", "runs/100%"], "cannot hold whitespace, quotes, backslashes or '%'"),
    ],
)
def test_bad_slurm_input_is_one_clear_line(tmp_path, capsys, bad, message):
    with pytest.raises(SystemExit) as e:
        sweep.main(["--launcher", "slurm", "--runs-dir", str(tmp_path), *bad, "--dry-run"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err, err


def test_no_sbatch_is_one_clear_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no sbatch
    assert sweep.main(["--launcher", "slurm", "--env", "walker", "--runs-dir", str(tmp_path)]) == 2
    assert "no sbatch on PATH" in capsys.readouterr().err


def test_task_near_its_time_limit_stops_the_script_and_requeues_itself(tmp_path):
    """SIGUSR1 (sbatch --signal=B:USR1@300): the script writes last.pt and exits, the task runs `scontrol requeue`
    for its own job. A stand-in scontrol on PATH records the call."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "scontrol").write_text(f'#!/bin/sh\necho "$@" > {tmp_path / "scontrol.args"}\n')
    (bin_dir / "scontrol").chmod(0o755)
    env = {**ENV, "PATH": f"{bin_dir}{os.pathsep}{ENV['PATH']}", "SLURM_JOB_ID": "4242", "SLURM_RESTART_COUNT": "0"}
    runs = tmp_path / "runs"
    cmd = [sys.executable, str(ROOT / "experiments" / "sweep.py"), "--task", "walker__reparam__1", "--runs-dir", str(runs)]
    cmd += ["--total-timesteps", "200000", "--", *TINY, "--checkpoint-freq", "1"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    last = runs / "walker__reparam__1" / "last.pt"
    deadline = time.time() + 120
    while not last.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    proc.send_signal(signal.SIGUSR1)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1, out
    assert "SIGUSR1, stopping the script" in out and "time limit near, requeueing job 4242" in out
    assert (tmp_path / "scontrol.args").read_text().split() == ["requeue", "4242"]
    log = (runs / "walker__reparam__1" / "train.log").read_text()
    assert "SIGTERM: finishing this update" in log and "continue with --resume" in log
    assert last.exists() and not (last.parent / "results.json").exists()


def test_sigterm_to_every_process_of_a_run_with_env_workers_still_writes_last_pt(tmp_path):
    """Slurm signals every process of a task, the AsyncVectorEnv workers too: they must leave it to the trainer,
    which needs them to write last.pt. The resumed run ends as an uninterrupted one."""
    script = ROOT / "reparam_ppo_walker.py"
    args = [*TINY, "--async-envs", "--total-timesteps", "3000", "--eval-freq", "1000", "--checkpoint-freq", "100"]
    run_script(script, args, tmp_path, "whole")  # asserts exit 0
    cmd = [sys.executable, str(script), *args, "--runs-dir", str(tmp_path), "--run-name", "run"]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    assert proc.stdout.readline().startswith("step 1000/3000")
    os.killpg(proc.pid, signal.SIGTERM)  # the trainer and its env workers
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr[-2000:]
    last = tmp_path / "run" / "last.pt"
    assert last.exists() and not (tmp_path / "run" / "results.json").exists()
    run_script(script, ["--resume", str(last)], tmp_path, "ignored")  # the run continues in its own directory
    a, b = (envs.read_results(tmp_path / name / "results.json") for name in ("whole", "run"))
    assert a["eval_curve"] == b["eval_curve"] and a["test_episodes"] == b["test_episodes"]


def slurm_up() -> str | None:
    """None where a Slurm cluster answers, else why not."""
    if shutil.which("sinfo") is None:
        return "no Slurm client (sinfo) on PATH"
    out = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True, timeout=30)
    if out.returncode != 0 or not out.stdout.strip():
        return f"sinfo reaches no cluster ({out.stderr.strip() or 'no nodes'}); see experiments/slurm/local_cluster.sh"
    return None


@pytest.fixture
def slurm():
    reason = slurm_up()
    if reason is not None:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI must run the Slurm test: {reason}")
        pytest.skip(reason)


def wait_for(paths: list[Path], timeout: float) -> None:
    deadline = time.time() + timeout
    while not all(p.exists() for p in paths):
        if time.time() > deadline:
            queue = subprocess.run(["squeue"], capture_output=True, text=True).stdout
            raise AssertionError(f"not there after {timeout} s: {[str(p) for p in paths if not p.exists()]}\n{queue}")
        time.sleep(0.5)


def test_grid_on_real_slurm_and_a_requeued_task_resumes_exactly(slurm, tmp_path, capsys, monkeypatch):
    for key, value in ENV.items():
        monkeypatch.setenv(key, value)  # sbatch passes the environment on: one thread per run, as the local run
    grid = ["--launcher", "slurm", "--env", "walker", "--mem", "1G", "--total-timesteps", "2000"]
    grid += ["--methods", "vanilla,reparam", "--seeds", "1", "--runs-dir", str(tmp_path / "grid")]
    long = ["--launcher", "slurm", "--env", "walker", "--mem", "1G", "--total-timesteps", "10000"]
    long += ["--methods", "reparam-m", "--seeds", "2", "--runs-dir", str(tmp_path / "requeued")]
    flags = ["--", *TINY, "--eval-freq", "2000", "--checkpoint-freq", "1"]
    assert sweep.main([*grid, *flags]) == 0 and sweep.main([*long, *flags]) == 0
    assert capsys.readouterr().out.count("submitted job array") == 2

    # requeue the long run's task once its first last.pt exists (mid-run)
    run = tmp_path / "requeued" / "walker__reparam-m__2"
    wait_for([run / "last.pt"], 180)
    (job,) = json.loads((tmp_path / "requeued" / "slurm" / "jobs.json").read_text())
    subprocess.run(["scontrol", "requeue", f"{job}_0"], check=True)

    finished = [tmp_path / "grid" / f"walker__{m}__1" / "results.json" for m in ("vanilla", "reparam")]
    wait_for([*finished, run / "results.json"], 300)
    for path, method in zip(finished, ("vanilla", "reparam")):
        results = envs.read_results(path)
        assert results["method"] == method and results["seed"] == 1 and results["test"]["n"] == 2
        assert [s for s, _, _ in results["eval_curve"]] == [2000]
        assert "done" in (path.parent / "slurm.log").read_text()
    task_log = (run / "slurm.log").read_text()
    assert "(Slurm job" in task_log and "restarts 1)" in task_log, task_log  # it ran a second time
    assert "resumed" in (run / "train.log").read_text()

    # the requeued run ends as an uninterrupted one (the local launcher, same flags)
    local = [a for a in long if a not in ("--launcher", "slurm", "--mem", "1G")]
    local[local.index(str(tmp_path / "requeued"))] = str(tmp_path / "local")
    assert sweep.main([*local, *flags]) == 0
    whole = envs.read_results(tmp_path / "local" / "walker__reparam-m__2" / "results.json")
    resumed = envs.read_results(run / "results.json")
    assert resumed["curriculum_curve"] == whole["curriculum_curve"] and resumed["eval_curve"] == whole["eval_curve"]
    assert resumed["test_episodes"] == whole["test_episodes"]

    # submitting the grid again submits nothing: every run is finished
    capsys.readouterr()
    assert sweep.main([*grid, *flags]) == 0
    out = capsys.readouterr().out
    assert "(0 to run, 2 done)" in out and "submitted" not in out


def test_a_task_signalled_while_its_sweep_holds_the_lock_does_not_deadlock(tmp_path):
    """SIGTERM arriving while the task's own code holds the Sweep's lock (it does around every Popen): the handler
    must not take that lock itself. The stand-in execute signals its own process while holding the lock."""
    code = f"""
import os, signal, sys, time
sys.path.insert(0, {str(ROOT / "experiments")!r})
import sweep

def execute(self, run):
    with self.lock:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.5)
    while not self.stopping.is_set():
        time.sleep(0.05)
    run.status = "interrupted"
    return run

sweep.Sweep.execute = execute
sys.exit(sweep.run_task("walker__reparam__0", sweep.Path({str(tmp_path)!r}), None, 1000, []))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT, env=ENV)
    assert out.returncode == 1, out.stdout + out.stderr
    assert "# task walker__reparam__0: SIGTERM, stopping the script" in out.stdout


def test_a_failing_squeue_stops_the_submission(tmp_path, capsys, monkeypatch):
    """squeue's answer decides which runs are queued already; without it every unfinished run, running ones too,
    would be submitted again. Stand-ins on PATH: an squeue that fails, an sbatch that records any call."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "squeue").write_text("#!/bin/sh\necho 'slurm_load_jobs error: Socket timed out' >&2\nexit 1\n")
    (bin_dir / "sbatch").write_text(f'#!/bin/sh\necho "$@" >> {tmp_path / "sbatch.calls"}\necho 77\n')
    for tool in ("squeue", "sbatch"):
        (bin_dir / tool).chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    runs = tmp_path / "runs"
    (runs / "slurm").mkdir(parents=True)
    (runs / "slurm" / "jobs.json").write_text(json.dumps({"41": ["walker__reparam__0"]}))  # submitted before
    argv = ["--launcher", "slurm", "--env", "walker", "--methods", "reparam", "--seeds", "0", "--runs-dir", str(runs)]
    assert sweep.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "squeue failed (exit code 1: slurm_load_jobs error: Socket timed out)" in err
    assert "nothing submitted" in err and not (tmp_path / "sbatch.calls").exists()


@pytest.mark.skipif(os.geteuid() != 0, reason="local_cluster.sh runs as root")
@pytest.mark.parametrize("mode", [0o777, 0o755])
def test_local_cluster_refuses_a_directory_others_could_control(tmp_path, mode):
    """Another user who made the cluster's directory first would control slurm.conf (what root runs) and the pid
    files (what `down` kills as root): `up` and `down` refuse it before touching anything."""
    script = ROOT / "experiments" / "slurm" / "local_cluster.sh"
    planted = tmp_path / "reparam-slurm"
    planted.mkdir()
    planted.chmod(mode)
    (planted / "slurmd.pid").write_text("1\n")  # `down` would kill init
    env = {**ENV, "REPARAM_SLURM_DIR": str(planted)}
    for command in ("up", "down"):
        out = subprocess.run([str(script), command], capture_output=True, text=True, env=env, timeout=60)
        assert out.returncode == 1, out.stdout + out.stderr
        assert f"{planted} is not a directory of root's with mode 700" in out.stderr, out.stderr
    assert sorted(p.name for p in planted.iterdir()) == ["slurmd.pid"]  # nothing written, nothing removed
    link = tmp_path / "link"
    link.symlink_to(planted)
    out = subprocess.run([str(script), "up"], capture_output=True, text=True, env={**ENV, "REPARAM_SLURM_DIR": str(link)})
    assert out.returncode == 1 and "is a symlink" in out.stderr
