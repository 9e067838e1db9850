"""A warm interpreter for the script tests (tests/helpers.py `run_script`): it imports once what every training script
imports (torch and its optimizer's lazy torch._dynamo, gymnasium, tyro, TensorBoard, envs), then runs each requested
script in a fork of itself, as `python SCRIPT ARGS` would run it from the server's cwd: its own process, argv and
sys.path[0], its output in two files, its exit status. A script run then costs its own work, not the interpreter
start and imports a fresh process spends first (2.6-4.4 s on a 2-vCPU AMD EPYC, docs/performance.md). The server
itself runs nothing but imports, so no thread and no OpenMP pool exists to be forked.

Requests are JSON lines on stdin: {"argv": [script, *args], "stdout": file, "stderr": file, "timeout": s};
each answer is a JSON line {"returncode": n} (-signal where a signal ended it, as subprocess reports) or
{"timeout": true} (the run and its process group were killed). EOF on stdin ends the server."""

import atexit
import json
import os
import runpy
import signal
import sys
import time
import traceback


def warm():
    import gymnasium  # noqa: F401
    import torch
    import tyro  # noqa: F401
    from torch.distributions.normal import Normal  # noqa: F401
    from torch.utils.tensorboard import SummaryWriter  # noqa: F401

    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    import envs  # noqa: F401

    sys.path.pop(0)
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # an optimizer's first use imports torch._dynamo (1-2 s)


def run_child(req, channels):
    """In the fork: become `python argv...` with its output in the request's files, then exit with its status."""
    os.setpgid(0, 0)  # its own group: a timeout kills the run and any env workers it started
    for fd in channels:
        os.close(fd)
    for fd, path, flags in ((0, os.devnull, os.O_RDONLY), (1, req["stdout"], os.O_WRONLY), (2, req["stderr"], os.O_WRONLY)):
        new = os.open(path, flags | (os.O_CREAT | os.O_TRUNC if fd else 0), 0o644)
        os.dup2(new, fd)
        os.close(new)
    script = os.path.abspath(req["argv"][0])
    sys.argv, sys.path[0] = list(req["argv"]), os.path.dirname(script)
    code = 0
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as e:  # as the interpreter treats it: None is 0, an int is the status, anything else is printed
        if e.code is None or isinstance(e.code, int):
            code = e.code or 0
        else:
            print(e.code, file=sys.stderr)
            code = 1
    except BaseException:
        traceback.print_exc()
        code = 1
    try:
        atexit._run_exitfuncs()  # the script's atexit handlers (its vector env's close) run as at a normal exit
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code & 0xFF)


def main():
    requests = os.fdopen(os.dup(0), "r")
    answers = os.fdopen(os.dup(1), "w")
    devnull = os.open(os.devnull, os.O_RDWR)
    os.dup2(devnull, 0)
    os.dup2(devnull, 1)  # nothing but answers on the answer channel
    warm()
    for line in requests:
        req = json.loads(line)
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            run_child(req, (requests.fileno(), answers.fileno()))
        deadline = time.monotonic() + req["timeout"]
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                answer = {"returncode": os.waitstatus_to_exitcode(status)}
                break
            if time.monotonic() > deadline:
                os.killpg(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                answer = {"timeout": True}
                break
            time.sleep(0.01)
        answers.write(json.dumps(answer) + "\n")
        answers.flush()


if __name__ == "__main__":
    main()
