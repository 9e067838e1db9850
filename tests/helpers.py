"""Shared helpers of the script tests: run a training script in a subprocess, load one as a module, check a run."""

import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import envs

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "SDL_VIDEODRIVER": "dummy", "OMP_NUM_THREADS": "1"}  # equal thread counts: equal float sums


def load_script(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_script(script: Path, args, runs_dir, name, check=True, timeout=300):
    cmd = [sys.executable, str(script), *args, "--runs-dir", str(runs_dir), "--run-name", name]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=timeout)
    if check:
        assert out.returncode == 0, out.stderr[-3000:]
    return out


def kill_after_first_checkpoint(script: Path, args, runs_dir, name) -> Path:
    """Start a run, SIGKILL it as soon as its first last.pt exists (before its end), return that last.pt."""
    cmd = [sys.executable, str(script), *args, "--runs-dir", str(runs_dir), "--run-name", name]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last = Path(runs_dir) / name / "last.pt"
    deadline = time.time() + 120
    while not last.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert last.exists() and not (last.parent / "results.json").exists(), "the run was not stopped mid-way"
    return last


def check_run(run_dir: Path, env_name: str, method: str, eval_steps: list[int], n_test: int) -> dict:
    """The files of a finished run exist and results.json is valid, with the curriculum inside its range."""
    results = envs.read_results(run_dir / "results.json")
    assert results["method"] == method and results["env"] == env_name
    assert list(run_dir.glob("events.out.tfevents.*"))
    assert (run_dir / "last.pt").exists() and (run_dir / "best.pt").exists()
    assert [s for s, _, _ in results["eval_curve"]] == eval_steps
    assert results["test"]["n"] == n_test and len(results["test_episodes"]) == n_test
    sp = envs.param_space(env_name)
    for _, summary in results["curriculum_curve"]:
        bounds = [summary[k] for k in summary if k.startswith(("upper_", "lower_"))]
        if bounds:
            assert len(bounds) == sp.dim and np.all(sp.low <= bounds) and np.all(bounds <= sp.high)
    return results
