"""Shared helpers of the script tests: run a script (in the warm script server or a fresh interpreter), load one as a
module, check a run."""

import importlib.util
import json
import os
import signal
import subprocess
import sys
import tempfile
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
    """`python SCRIPT ARGS --runs-dir .. --run-name ..` from the repository root: its exit status and output. With
    check it must succeed (`run_python`); without, it runs in a fresh interpreter, so that its stderr is all a user
    would see (an import-time warning included)."""
    argv = [str(script), *args, "--runs-dir", str(runs_dir), "--run-name", name]
    return run_python(argv, timeout) if check else _fresh_run(argv, timeout)


def run_python(argv, timeout=300):
    """`python ARGV` from the repository root, which must exit 0, in a fork of the warm script server
    (tests/script_server.py): the interpreter start and imports are spared. REPARAM_TESTS_FRESH=1: a fresh one."""
    argv = [str(a) for a in argv]
    out = _fresh_run(argv, timeout) if os.environ.get("REPARAM_TESTS_FRESH") else _server_run(argv, timeout)
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def _fresh_run(argv, timeout):
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=timeout)


_server = None


def _server_run(argv, timeout):
    global _server
    if _server is None or _server.poll() is not None:
        cmd = [sys.executable, str(ROOT / "tests" / "script_server.py")]
        _server = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, cwd=ROOT, env=ENV, text=True)
    with tempfile.TemporaryDirectory() as tmp:
        files = {k: os.path.join(tmp, k) for k in ("stdout", "stderr")}
        _server.stdin.write(json.dumps({"argv": argv, "timeout": timeout, **files}) + "\n")
        _server.stdin.flush()
        line = _server.stdout.readline()
        if not line:
            raise RuntimeError(f"the script server died (exit status {_server.wait()}) running {argv}")
        answer, (stdout, stderr) = json.loads(line), (Path(files[k]).read_text() for k in ("stdout", "stderr"))
    if answer.get("timeout"):
        raise subprocess.TimeoutExpired([sys.executable, *argv], timeout, stdout, stderr)
    return subprocess.CompletedProcess([sys.executable, *argv], answer["returncode"], stdout, stderr)


def cli_error(module, argv, capsys) -> tuple[int, str]:
    """A training script's command line ``argv`` that must fail, run in this process as the script's last line runs
    it (tyro, then envs.run_script): its exit status and stderr. No interpreter start: seconds less per case."""
    import pytest
    import tyro

    with pytest.raises(SystemExit) as exit_info:
        envs.run_script(module.main, tyro.cli(module.Args, args=argv), f"{module.__name__}.py")
    return exit_info.value.code, capsys.readouterr().err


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


# -- the bound rules on a toy critic (tests/test_reparam_walker.py, tests/test_baselines.py) -----------------------
class ToyCritic:
    """V(x, psi) = scale * sum_j w_j sin(3 u_j + x_j), u = (psi - low) / width: its gradient's sign varies with x, u."""

    def __init__(self, low, width, scale=1.0):
        import torch

        self.low, self.width, self.scale = torch.tensor(low), torch.tensor(width), scale
        self.w = torch.tensor([-2.0, 0.7, -0.05])

    def get_value(self, x, psi):
        import torch

        u = (psi - self.low) / self.width
        return self.scale * (self.w * torch.sin(3 * u + x[:, :3])).sum(1, keepdim=True)


def u_trajectory(curriculum, width_factor=1.0, value_scale=1.0, updates=60):
    """A walker curriculum's bound in [0, 1] coordinates after each of ``updates`` updates on ToyCritic, with f's
    range widened ``width_factor`` times (its bound and, for Frontier, its window with it)."""
    import torch

    cur = curriculum
    width = cur.psi_max - cur.psi_min
    u0 = (cur.psi_t - cur.psi_min) / width
    scale = np.array([width_factor, 1.0, 1.0])
    width = width * scale
    cur.psi_max = cur.psi_min + width
    cur.psi_t = cur.psi_prev = cur.psi_min + u0 * width
    if hasattr(cur, "delta"):
        cur.delta = cur.delta * scale
    critic = ToyCritic(cur.psi_min.astype(np.float32), width.astype(np.float32), value_scale)
    x = torch.randn(1000, 24, generator=torch.Generator().manual_seed(0))
    out = []
    for it in range(1, updates + 1):
        cur.update(critic, x, it, updates)
        out.append((cur.psi_t - cur.psi_min) / width)
    return np.array(out)
