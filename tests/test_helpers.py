"""The warm script server (tests/script_server.py) that runs the scripts of the other tests: a script runs in it as in
a fresh interpreter, with the same record, exit status, output, argv, cwd and __name__."""

import json
import subprocess
import sys

import pytest
from helpers import ENV, ROOT, _server_run, run_script

import envs

TINY = ["--env", "walker", "--total-timesteps", "1000", "--eval-freq", "1000", "--eval-episodes", "1"]
TINY += ["--test-episodes", "2", "--max-episode-steps", "50"]


def test_a_run_in_the_server_has_the_record_of_a_run_in_a_fresh_interpreter(tmp_path, monkeypatch):
    script = ROOT / "baselines" / "random_sampling.py"
    run_script(script, TINY, tmp_path, "server")
    monkeypatch.setenv("REPARAM_TESTS_FRESH", "1")
    run_script(script, TINY, tmp_path, "fresh")
    warm, fresh = (envs.read_results(tmp_path / n / "results.json") for n in ("server", "fresh"))
    for key in ("curriculum_curve", "eval_curve", "test_episodes", "test", "best_step", "args"):
        if key == "args":
            warm[key].pop("run_name"), fresh[key].pop("run_name")
        assert warm[key] == fresh[key], key


@pytest.mark.parametrize(
    "body, code, out, err",
    [
        ("print('out'); print('err', file=sys.stderr); sys.exit(3)", 3, "out\n", "err\n"),
        ("sys.exit('a message')", 1, "", "a message\n"),
        ("raise ValueError('bad')", 1, "", "ValueError: bad\n"),
        ("atexit.register(lambda: print('at exit'))", 0, "at exit\n", ""),
        ("os.kill(os.getpid(), signal.SIGTERM)", -15, "", ""),
    ],
)
def test_exit_status_and_output_are_those_of_a_fresh_interpreter(tmp_path, body, code, out, err):
    script = tmp_path / "s.py"
    script.write_text(f"import atexit, os, signal, sys\n{body}\n")
    warm = _server_run([str(script)], timeout=60)
    fresh = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=ROOT, env=ENV)
    assert (warm.returncode, warm.stdout) == (fresh.returncode, fresh.stdout) == (code, out)
    assert warm.stderr.endswith(err) and fresh.stderr.endswith(err)


def test_argv_cwd_path_and_name_are_those_of_a_fresh_interpreter(tmp_path):
    script = tmp_path / "s.py"
    script.write_text("import json, os, sys\nprint(json.dumps([sys.argv, os.getcwd(), sys.path[0], __name__, __file__]))\n")
    warm = _server_run([str(script), "--a", "1"], timeout=60)
    fresh = subprocess.run([sys.executable, str(script), "--a", "1"], capture_output=True, text=True, cwd=ROOT, env=ENV)
    assert json.loads(warm.stdout) == json.loads(fresh.stdout)
    assert json.loads(warm.stdout)[:2] == [[str(script), "--a", "1"], str(ROOT)]


def test_a_run_past_its_timeout_is_killed_and_reported(tmp_path):
    script = tmp_path / "s.py"
    script.write_text("import time\nprint('started', flush=True)\ntime.sleep(60)\n")
    with pytest.raises(subprocess.TimeoutExpired) as info:
        _server_run([str(script)], timeout=3)
    assert info.value.output == "started\n"
    (tmp_path / "t.py").write_text("print('next')\n")
    assert _server_run([str(tmp_path / "t.py")], timeout=60).stdout == "next\n"  # the server goes on
