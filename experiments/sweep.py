"""Run the paper's grid (methods x envs x seeds) of training scripts, in parallel, resumably.

    python experiments/sweep.py --env both --methods all --seeds 0-4                # the paper's grid, 1M steps each
    python experiments/sweep.py --env walker --methods reparam,reparam-m --seeds 1,2 --workers 2
    python experiments/sweep.py --env walker --methods all --seeds 1-5 --dry-run     # print the commands only
    python experiments/sweep.py --env walker --methods reparam --seeds 1 -- --eval-freq 5000   # flags for the scripts

Every run has its own deterministic directory ``<runs-dir>/<env>__<method>__<seed>`` (the script gets
``--runs-dir <runs-dir> --run-name <env>__<method>__<seed>``), with the script's stdout and stderr in
``train.log`` there. Running the same sweep again resumes the grid:

* a run whose ``results.json`` exists is skipped;
* a run with a ``last.pt`` and no ``results.json`` (killed) continues with ``--resume <dir>/last.pt``: the script
  then uses the arguments saved in its checkpoint, its own total steps included, whatever this sweep's
  ``--total-timesteps`` (a run that changed T mid-way would change alpha_t, Manual's schedule and the lr
  annealing at the resume step; to extend a run, resume it by hand with ``--total-timesteps``);
* any other run starts from scratch.

``--status`` prints the state of every run of the grid (done, running, resumable, failed, not started) from the
run directories, with the last step each log reached (and each run's Slurm state, where Slurm is there).

``--launcher slurm`` submits the same runs to Slurm instead: one ``sbatch`` job array per env (the envs need
different resources: walker 1 CPU, CarRacing 2), one array task per run, each running the per-run logic above
at the time it starts (``sweep.py --task <run>``). A pre-empted or requeued task continues from its ``last.pt``;
one that reaches its time limit is warned 5 minutes before (SIGUSR1), stops cleanly and requeues itself.
Submitting again submits only the runs that are neither finished nor queued. ``--dry-run`` prints the batch
scripts. The task's output is ``slurm.log`` in its run directory, beside the script's ``train.log``.

With ``--results DIR`` (the committed results, e.g. ``results/walker``) a run whose ``DIR/<run>/results.json``
exists is skipped as well, and every run that finishes has its ``results.json`` copied there: on a fresh clone
the sweep redoes nothing that is committed, and what it finishes is ready to commit.

With more than one worker the runs share the cores, and get ``OMP_WAIT_POLICY=PASSIVE`` unless it is set:
OpenMP's idle threads then sleep instead of spinning, which made a CarRacing update beside another busy
process about 2x faster (``docs/performance.md``); a run alone on its cores is faster with the spinning default.

A failing run (non-zero exit, a missing script, or no ``results.json`` at the end) is reported with the tail
of its log and does not stop the others. At the end a summary table (run, status, wall time) is printed;
the exit status is 1 if any run failed, 2 for bad arguments, 130 when interrupted (Ctrl-C; killed runs
resume from their ``last.pt`` next time). A script stopped by a signal of its own (``kill -INT`` or ``kill`` of
the script, not of the sweep) has written its ``last.pt``: it is reported as interrupted, not failed, and the
sweep exits with 1 since its grid is not done. Then: ``python experiments/report.py <runs-dir> --out <dir>``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# method -> (script, extra flags); "{env}" is replaced by the env name, a dict gives flags per env.
# The order is the paper's (tables 1-2): baselines, Reparam-R, Reparam, then the ablations.
METHODS: dict[str, tuple[str, str | dict[str, str]]] = {
    "vanilla": ("baselines/vanilla.py", "--env {env}"),
    "random": ("baselines/random_sampling.py", "--env {env}"),
    "manual": ("baselines/manual.py", "--env {env}"),
    "sprl": ("baselines/sprl.py", "--env {env}"),
    "alpgmm": ("baselines/alpgmm.py", "--env {env}"),
    "frontier": ("baselines/frontier.py", "--env {env}"),
    "reparam-r": ("baselines/reverse.py", "--env {env}"),  # its results.json says method "reverse"
    "reparam": ("reparam_ppo_{env}.py", ""),
    "reparam-m": ("reparam_ppo_{env}.py", "--beta 1.0"),
    # Reparam-A is built on the best Reparam of each env: beta 1.0 on CarRacing, 0.0 on the walker.
    "reparam-a": ("reparam_ppo_{env}.py", {"walker": "--bidirectional", "carracing": "--bidirectional --beta 1.0"}),
}
ENVS = ("walker", "carracing")
DEFAULT_TOTAL_TIMESTEPS = 1_000_000  # the scripts' default (paper: 1M steps)
LOG_NAME = "train.log"
TAIL_LINES = 20
# Slurm resources per run, with room to spare (docs/design.md); --cpus/--mem/--time override them.
SLURM_RESOURCES = {
    "walker": {"cpus": 1, "mem": "2G", "time": "2:00:00"},
    "carracing": {"cpus": 2, "mem": "4G", "time": "6:00:00"},
}
SLURM_WARNING_S = 300  # SIGUSR1 this long before the time limit: the script stops cleanly and the task requeues itself
SLURM_JOBS = "jobs.json"  # <runs-dir>/slurm/jobs.json: the runs of every array submitted, by array job id
# A script's exit status after it wrote last.pt on a signal (envs.training.stop_on_signals: 128 + the signal)
STOPPED_BY = {128 + signal.SIGINT: "SIGINT", 128 + signal.SIGTERM: "SIGTERM"}
# Set by the sweep itself; after `--` they would contradict the run directory or the resume logic.
RESERVED_FLAGS = ("--seed", "--runs-dir", "--run-name", "--resume", "--total-timesteps", "--env")


class UsageError(Exception):
    """Bad command-line input: one line, exit code 2."""


def parse_seeds(spec: str) -> list[int]:
    """``"1,2,3"``, ``"1-5"`` or a mix (``"0-2,7"``) -> distinct seeds in the given order."""
    seeds: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:  # a range; a leading "-" would be a negative number
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise UsageError(f"--seeds: empty range {part!r} (write low-high)")
                values = range(lo, hi + 1)
            else:
                values = [int(part)]
        except ValueError:
            raise UsageError(f"--seeds: cannot read {part!r} in {spec!r}; expected e.g. 1,2,3 or 1-5") from None
        for s in values:
            if s < 0:
                raise UsageError(f"--seeds: seeds must be >= 0, got {s}")
            if s not in seeds:
                seeds.append(s)
    return seeds


def parse_methods(spec: str) -> list[str]:
    if spec.strip() == "all":
        return list(METHODS)
    methods = [m.strip() for m in spec.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise UsageError(f"--methods: unknown method(s) {unknown or [spec]}; choose from {', '.join(METHODS)} or 'all'")
    return list(dict.fromkeys(methods))


def parse_envs(spec: str) -> list[str]:
    if spec == "both":
        return list(ENVS)
    if spec not in ENVS:
        raise UsageError(f"--env must be one of {', '.join(ENVS)}, both; got {spec!r}")
    return [spec]


@dataclass
class Run:
    env: str
    method: str
    seed: int
    run_dir: Path
    cmd: list[str]
    script: Path
    action: str  # "start", "resume" or "skip"
    status: str = "pending"
    wall_s: float = 0.0
    note: str = ""
    tail: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.run_dir.name


def script_command(method: str, env: str) -> tuple[Path, list[str]]:
    """The script of ``method`` on ``env`` (relative to the repo root unless absolute) and its method flags."""
    script, flags = METHODS[method]
    if isinstance(flags, dict):
        flags = flags[env]
    return Path(script.format(env=env)), shlex.split(flags.format(env=env))


def finished_results(run_dir: Path, results_dir: Path | None) -> Path | None:
    """The results.json of a finished run: in its run directory, else among the committed results."""
    for path in (run_dir / "results.json", None if results_dir is None else results_dir / run_dir.name / "results.json"):
        if path is not None and path.exists():
            return path
    return None


def plan(
    envs: list[str],
    methods: list[str],
    seeds: list[int],
    runs_dir: Path,
    total: int,
    extra: list[str],
    results_dir: Path | None = None,
) -> list[Run]:
    runs = []
    for env in envs:
        for seed in seeds:
            for method in methods:
                script, flags = script_command(method, env)
                run_dir = runs_dir / f"{env}__{method}__{seed}"
                base = [sys.executable, str(script)]
                if finished_results(run_dir, results_dir) is not None:
                    action, cmd = "skip", []
                elif (run_dir / "last.pt").exists():
                    # The script continues with the arguments saved in the checkpoint, its total steps included.
                    # A baseline serves both envs, so its required --env is given again (the checkpoint's must match).
                    env_flag = ["--env", env] if "--env" in flags else []
                    cmd = [*base, *env_flag, "--resume", str(run_dir / "last.pt")]
                    action = "resume"
                else:
                    action = "start"
                    cmd = [*base, *flags, "--seed", str(seed), "--total-timesteps", str(total)]
                    cmd += ["--runs-dir", str(runs_dir), "--run-name", run_dir.name, *extra]
                runs.append(Run(env, method, seed, run_dir, cmd, script, action))
    return runs


def script_path(script: Path) -> Path:
    return script if script.is_absolute() else ROOT / script


def log_tail(path: Path, n: int = TAIL_LINES) -> list[str]:
    try:
        return path.read_text(errors="replace").splitlines()[-n:]
    except OSError:
        return []


class Sweep:
    """Launches runs from a thread pool; every thread waits on its own subprocess."""

    def __init__(self, results_dir: Path | None = None, workers: int = 1):
        self.results_dir = results_dir
        self.lock = threading.Lock()
        self.procs: set[subprocess.Popen] = set()
        self.stopping = threading.Event()
        self.env = {**os.environ, "SDL_VIDEODRIVER": os.environ.get("SDL_VIDEODRIVER", "dummy")}
        # `python baselines/x.py` must find envs/; one BLAS/OpenMP thread per run: the runs share the cores.
        self.env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            self.env.setdefault(var, "1")
        if workers > 1:  # runs beside each other: an idle OpenMP thread that spins takes a core from another run
            self.env.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    def execute(self, run: Run) -> Run:
        if self.stopping.is_set():
            run.status = "not started"
            return run
        if not script_path(run.script).is_file():
            run.status, run.note = "failed", f"script {run.script} does not exist (not written yet?)"
            return run
        run.run_dir.mkdir(parents=True, exist_ok=True)
        log_path = run.run_dir / LOG_NAME
        start = time.monotonic()
        with open(log_path, "a") as log:
            log.write(f"# sweep {time.strftime('%Y-%m-%d %H:%M:%S')} ({run.action}): {shlex.join(run.cmd)}\n")
            log.flush()
            with self.lock:  # no new process once stop() has begun
                if self.stopping.is_set():
                    run.status = "not started"
                    return run
                try:  # a session of its own: a terminal's Ctrl-C reaches the sweep alone, which passes one SIGINT on
                    proc = subprocess.Popen(
                        run.cmd, cwd=ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
                    )
                except OSError as e:
                    run.status, run.note = "failed", f"could not start: {e}"
                    return run
                self.procs.add(proc)
            rc = proc.wait()
            with self.lock:
                self.procs.discard(proc)
        run.wall_s = time.monotonic() - start
        if rc == 0 and (run.run_dir / "results.json").exists():
            run.status = "resumed" if run.action == "resume" else "done"
            if self.results_dir is not None:
                copy_atomic(run.run_dir / "results.json", self.results_dir / run.name / "results.json")
        elif self.stopping.is_set():
            run.status, run.note = "interrupted", f"exit code {rc}; continues from its last.pt next time"
        elif rc in STOPPED_BY and (run.run_dir / "last.pt").exists():  # Ctrl-C or kill of the script itself
            run.status = "interrupted"
            run.note = f"stopped by {STOPPED_BY[rc]} from outside the sweep; continues from its last.pt next time"
        elif rc != 0:
            run.status, run.note = "failed", f"exit code {rc}"
        else:
            run.status, run.note = "failed", "exit code 0 but no results.json"
        if run.status == "failed":
            run.tail = log_tail(log_path)
        return run

    def forward(self, signum: int) -> list[subprocess.Popen]:
        """Start nothing new; pass ``signum`` on to the running scripts (SIGINT, SIGTERM: they finish the update and
        write last.pt). Returns the scripts signalled."""
        with self.lock:
            self.stopping.set()
            procs = list(self.procs)
        for p in procs:
            if p.poll() is None:
                p.send_signal(signum)
        return procs

    def stop(self) -> None:
        """Start nothing new; interrupt the running scripts (SIGINT: they exit cleanly, last.pt stays), then kill."""
        procs = self.forward(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def write_atomic(dst: Path, data: bytes) -> None:
    """``dst`` holds either its old content or ``data``, never a part: a temporary file, then a rename."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.parent / f".{dst.name}.{os.getpid()}.tmp"
    tmp.write_bytes(data)
    os.replace(tmp, dst)


def copy_atomic(src: Path, dst: Path) -> None:
    write_atomic(dst, src.read_bytes())


def format_wall(seconds: float) -> str:
    if seconds <= 0:
        return "-"
    m, s = divmod(seconds, 60)
    h, m = divmod(int(m), 60)
    return f"{h}:{m:02d}:{s:04.1f}" if h else f"{m}:{s:04.1f}"


def print_summary(runs: list[Run]) -> None:
    width = max([len("run"), *(len(r.name) for r in runs)])
    print(f"\n{'run':<{width}}  {'status':<11}  {'wall':>9}  note")
    for r in runs:
        print(f"{r.name:<{width}}  {r.status:<11}  {format_wall(r.wall_s):>9}  {r.note}")
    counts: dict[str, int] = {}
    for r in runs:
        counts[r.status] = counts.get(r.status, 0) + 1
    print("total: " + ", ".join(f"{n} {s}" for s, n in counts.items()))


def skip_note(run: Run, total: int, results_dir: Path | None) -> str:
    try:
        done = json.loads(finished_results(run.run_dir, results_dir).read_text())["args"]["total_timesteps"]
    except (OSError, ValueError, KeyError, TypeError):
        return ""
    return "" if done == total else f"results.json has --total-timesteps {done}, not {total}"


STEP_LINE = re.compile(r"^step (\d+)/(\d+) ")
RUNNING_WITHIN_S = 120  # a run whose log was written this recently counts as running


def run_status(run_dir: Path, results_dir: Path | None, now: float) -> tuple[str, str]:
    """(status, progress) of one run from its directory: done, running, resumable (a last.pt to resume), failed
    (its log ends in an error) or not started."""
    if finished_results(run_dir, results_dir) is not None:
        return "done", ""
    log = run_dir / LOG_NAME
    lines = log_tail(log, 200)
    steps = [m.groups() for m in map(STEP_LINE.match, lines) if m]
    progress = f"step {steps[-1][0]}/{steps[-1][1]}" if steps else ""
    if log.exists() and now - log.stat().st_mtime < RUNNING_WITHIN_S:
        return "running", progress
    if lines and any(w in lines[-1] for w in ("error", "Error", "Traceback", "Killed")):
        return "failed", lines[-1][:100]
    if (run_dir / "last.pt").exists():
        return "resumable", progress
    return ("failed", "no last.pt, no results.json") if run_dir.exists() else ("not started", "")


def print_status(runs_dir: Path, results_dir: Path | None, planned: list[Run]) -> None:
    """The table of ``--status``: every planned run, and any other run directory found under runs_dir."""
    names = [r.name for r in planned]
    for d in (runs_dir, results_dir):
        if d is not None and d.is_dir():
            names += sorted(p.name for p in d.iterdir() if p.is_dir() and p.name.count("__") == 2 and p.name not in names)
    now, counts, queued = time.time(), {}, slurm_active(runs_dir)
    width = max([len("run"), *map(len, names)])
    print(f"{'run':<{width}}  {'status':<11}  progress")
    for name in names:
        status, progress = run_status(runs_dir / name, results_dir, now)
        if name in queued:
            status = "queued" if queued[name] == "PENDING" and status != "running" else status
            progress = f"{progress} (Slurm: {queued[name]})".strip()
        counts[status] = counts.get(status, 0) + 1
        print(f"{name:<{width}}  {status:<11}  {progress}")
    print("total: " + ", ".join(f"{n} {s}" for s, n in counts.items()))


# -- Slurm ------------------------------------------------------------------------------------------------------
def parse_run_name(name: str) -> tuple[str, str, int]:
    """``walker__reparam-m__2`` -> ("walker", "reparam-m", 2)."""
    parts = name.split("__")
    if len(parts) != 3 or parts[0] not in ENVS or parts[1] not in METHODS or not parts[2].isdigit():
        raise UsageError(f"--task: {name!r} is not a run of the grid (<env>__<method>__<seed>)")
    return parts[0], parts[1], int(parts[2])


def run_task(name: str, runs_dir: Path, results_dir: Path | None, total: int, extra: list[str]) -> int:
    """One array task: the run's own skip / resume / start decision, made now, then the run. SIGTERM (pre-emption,
    scancel, requeue) reaches the script, which writes last.pt; SIGUSR1 (the time limit is near) does the same,
    and the task then requeues itself, so that it continues from last.pt."""
    env, method, seed = parse_run_name(name)
    (run,) = plan([env], [method], [seed], runs_dir, total, extra, results_dir)
    restarts = os.environ.get("SLURM_RESTART_COUNT", "0")
    print(f"# task {name}: {run.action} (Slurm job {os.environ.get('SLURM_JOB_ID', '-')}, restarts {restarts})", flush=True)
    if run.action == "skip":
        if results_dir is not None and not (results_dir / name / "results.json").exists():
            copy_atomic(run.run_dir / "results.json", results_dir / name / "results.json")
        return 0
    sweep, received = Sweep(results_dir), []

    def on_signal(signum, frame):  # only a note: the handler may interrupt code that holds sweep.lock or stdout's lock
        received.append(signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGUSR1, on_signal)
    worker = threading.Thread(target=sweep.execute, args=(run,), daemon=True)  # the main thread watches `received`
    worker.start()
    forwarded = 0
    while worker.is_alive():
        worker.join(timeout=0.1)
        for signum in received[forwarded:]:
            forwarded += 1
            print(f"# task {name}: {signal.Signals(signum).name}, stopping the script", flush=True)
            sweep.forward(signal.SIGTERM)
    near_limit = [s == signal.SIGUSR1 for s in received]
    print(f"# task {name}: {run.status} {format_wall(run.wall_s)} {run.note}".rstrip(), flush=True)
    if run.tail:
        print("\n".join(run.tail), flush=True)
    if run.status in ("done", "resumed"):
        return 0
    if any(near_limit) and (run.run_dir / "last.pt").exists():
        job = os.environ.get("SLURM_JOB_ID")
        print(f"# task {name}: time limit near, requeueing job {job} to continue from last.pt", flush=True)
        subprocess.run(["scontrol", "requeue", str(job)], check=False)
    return 1


def check_sbatch_values(args) -> None:
    """Each value goes into an ``#SBATCH`` line: a newline would end the block there (and drop --requeue after it),
    whitespace would split it; in the runs directory, which names --output, Slurm reads ``%`` as a pattern."""
    values = [("--partition", args.partition), ("--account", args.account), ("--time", args.time), ("--mem", args.mem)]
    values += [("--sbatch-arg", v) for v in args.sbatch_arg]
    for flag, value in values:
        if value is not None and (value == "" or any(c.isspace() or not c.isprintable() for c in value)):
            raise UsageError(f"{flag} {value!r}: an #SBATCH value must be non-empty, without whitespace or control characters")
    runs_dir = str(Path(args.runs_dir).resolve())
    if any(c.isspace() or not c.isprintable() or c in "%'\"\\" for c in runs_dir):
        raise UsageError(
            f"--runs-dir {runs_dir!r}: with --launcher slurm it names the tasks' --output, which cannot hold whitespace, "
            "quotes, backslashes or '%' (a Slurm filename pattern); choose another directory"
        )


def slurm_script(env: str, names: list[str], args, extra: list[str], runs_dir: Path, results_dir: Path | None) -> str:
    """The batch script of one env's job array: task i runs ``names[i]`` through ``sweep.py --task``."""
    res = SLURM_RESOURCES[env]
    log_dir = runs_dir / "slurm"
    q = shlex.quote
    options = [
        f"--job-name=reparam-{env}",
        f"--array=0-{len(names) - 1}",
        f"--cpus-per-task={args.cpus or res['cpus']}",
        f"--mem={args.mem or res['mem']}",
        f"--time={args.time or res['time']}",
        "--requeue",
        "--open-mode=append",
        f"--signal=B:USR1@{SLURM_WARNING_S}",
        f"--output={log_dir}/%x-%A_%a.out",  # what the batch shell prints before it becomes the task
    ]
    options += [f"--partition={args.partition}"] * bool(args.partition) + [f"--account={args.account}"] * bool(args.account)
    if "--cuda" in extra:
        options.append("--gres=gpu:1")
    options += args.sbatch_arg
    task = [sys.executable, str(ROOT / "experiments" / "sweep.py"), "--task", "$run", "--runs-dir", str(runs_dir)]
    task += ["--total-timesteps", str(args.total_timesteps)]
    task += ["--results", str(results_dir)] if results_dir is not None else []
    task += ["--", *extra] if extra else []
    command = " ".join('"$run"' if a == "$run" else q(a) for a in task)
    lines = ["#!/bin/bash", "# experiments/sweep.py --launcher slurm: one array task per run of the grid"]
    lines += [f"#SBATCH {o}" for o in options]
    lines += [
        f"runs=({' '.join(names)})",
        'run="${runs[$SLURM_ARRAY_TASK_ID]}"',
        f'mkdir -p {q(str(runs_dir))}/"$run"',
        f"cd {q(str(ROOT))}",
        f'exec {command} >>{q(str(runs_dir))}/"$run"/slurm.log 2>&1',
    ]
    return "\n".join(lines) + "\n"


def slurm_active(runs_dir: Path, strict: bool = False) -> dict[str, str]:
    """Run name -> Slurm state (PENDING, RUNNING, ...) of the tasks this sweep submitted that Slurm still lists.

    Where squeue fails or times out the states are unknown: ``strict`` (a submission, which would otherwise submit
    running runs again, two trainers in one run directory) raises a UsageError; else a warning and ``{}``."""
    try:
        jobs = json.loads((runs_dir / "slurm" / SLURM_JOBS).read_text())
    except (OSError, ValueError):
        return {}  # nothing submitted from this runs directory yet
    try:
        out = subprocess.run(["squeue", "-h", "-r", "-o", "%F %K %T"], capture_output=True, text=True, timeout=30)
        failure = f"exit code {out.returncode}: {out.stderr.strip()}" if out.returncode != 0 else None
    except (OSError, subprocess.SubprocessError) as e:
        failure = f"{type(e).__name__}: {e}"
    if failure is not None:
        message = f"squeue failed ({failure}), so which runs are queued or running is unknown"
        if strict:
            raise UsageError(f"{message}: nothing submitted (submit again when squeue answers)")
        print(f"sweep: warning: {message}", file=sys.stderr)
        return {}
    active = {}
    for line in out.stdout.splitlines():
        job, task, state = line.split()
        if job in jobs and task.isdigit() and int(task) < len(jobs[job]):
            active[jobs[job][int(task)]] = state
    return active


def submit_slurm(runs: list[Run], args, extra: list[str], runs_dir: Path, results_dir: Path | None) -> int:
    """One job array per env of the runs not finished and not already queued; prints the job ids."""
    if not args.dry_run and shutil.which("sbatch") is None:
        raise UsageError("--launcher slurm: no sbatch on PATH (is this a Slurm login node?)")
    active = {} if args.dry_run else slurm_active(runs_dir, strict=True)
    for name, state in active.items():
        print(f"# {name}: already in Slurm ({state}), not submitted again")
    for env in ENVS:
        names = [r.name for r in runs if r.env == env and r.action != "skip" and r.name not in active]
        if not names:
            continue
        script = slurm_script(env, names, args, extra, runs_dir, results_dir)
        if args.dry_run:
            print(script)
            continue
        (runs_dir / "slurm").mkdir(parents=True, exist_ok=True)
        path = runs_dir / "slurm" / f"{env}-{time.strftime('%Y%m%d-%H%M%S')}.sbatch"
        path.write_text(script)
        out = subprocess.run(["sbatch", "--parsable", str(path)], capture_output=True, text=True)
        if out.returncode != 0:
            print(f"sweep: sbatch failed for {path}: {out.stderr.strip()}", file=sys.stderr)
            return 1
        job = out.stdout.strip().split(";")[0]
        jobs_file = runs_dir / "slurm" / SLURM_JOBS
        jobs = json.loads(jobs_file.read_text()) if jobs_file.exists() else {}
        jobs[job] = names
        write_atomic(jobs_file, json.dumps(jobs, indent=1).encode())  # --status and the next submission read it
        print(f"submitted job array {job}: {len(names)} {env} runs ({path}); watch: squeue -j {job}")
    return 0


def parse_args(argv: list[str]):
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1 :]
    else:
        extra = []
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], epilog="Flags after `--` go to every training script of the sweep."
    )
    parser.add_argument("--env", default="both", help="walker, carracing or both (default: both)")
    parser.add_argument("--methods", default="all", help=f"comma list of {', '.join(METHODS)}, or all (default)")
    parser.add_argument("--seeds", default="0-4", help="seeds, e.g. 1,2,3,4,5 or 1-5 (default: 0-4, the paper's five)")
    parser.add_argument("--total-timesteps", type=int, default=DEFAULT_TOTAL_TIMESTEPS, help="steps per run (default: 1M)")
    parser.add_argument(
        "--workers", type=int, default=max(1, (os.cpu_count() or 1) // 2), help="parallel runs (default: one per 2 cores)"
    )
    parser.add_argument("--runs-dir", default="runs/sweep", help="directory of the run directories (default: runs/sweep)")
    parser.add_argument(
        "--results",
        default=None,
        help="committed results (e.g. results/walker): skip the runs there, copy finished ones there",
    )
    parser.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    parser.add_argument(
        "--status", action="store_true", help="print each run's state (done, running, resumable, failed, not started) and exit"
    )
    parser.add_argument("--launcher", choices=("local", "slurm"), default="local", help="local processes (default) or Slurm")
    slurm = parser.add_argument_group(
        "Slurm (with --launcher slurm; defaults per env: walker 1 CPU, 2G, 2 h; CarRacing 2, 4G, 6 h)"
    )
    slurm.add_argument("--partition", help="sbatch --partition")
    slurm.add_argument("--account", help="sbatch --account")
    slurm.add_argument("--time", help="sbatch --time of every task, e.g. 4:00:00")
    slurm.add_argument("--mem", help="sbatch --mem of every task, e.g. 4G")
    slurm.add_argument("--cpus", type=int, help="sbatch --cpus-per-task of every task")
    slurm.add_argument(
        "--sbatch-arg", action="append", default=[], help="any other sbatch option, e.g. --sbatch-arg=--qos=long (repeatable)"
    )
    parser.add_argument("--task", help=argparse.SUPPRESS)  # inside a Slurm array task: run this one run
    args = parser.parse_args(argv)
    try:
        envs, methods, seeds = parse_envs(args.env), parse_methods(args.methods), parse_seeds(args.seeds)
        if args.total_timesteps <= 0:
            raise UsageError(f"--total-timesteps must be > 0, got {args.total_timesteps}")
        if args.workers <= 0:
            raise UsageError(f"--workers must be > 0, got {args.workers}")
        if args.cpus is not None and args.cpus <= 0:
            raise UsageError(f"--cpus must be > 0, got {args.cpus}")
        if args.task is not None:
            parse_run_name(args.task)
        if args.launcher == "slurm":
            check_sbatch_values(args)
        for flag in extra:
            if flag.split("=", 1)[0] in RESERVED_FLAGS or flag.split("=", 1)[0].replace("_", "-") in RESERVED_FLAGS:
                raise UsageError(f"{flag} after `--`: the sweep sets it (use the sweep's own --seeds/--total-timesteps/...)")
    except UsageError as e:
        parser.error(str(e))
    return args, envs, methods, seeds, extra


def main(argv: list[str] | None = None) -> int:
    args, envs, methods, seeds, extra = parse_args(sys.argv[1:] if argv is None else argv)
    runs_dir = Path(args.runs_dir).resolve()
    results_dir = None if args.results is None else Path(args.results).resolve()
    if args.task is not None:
        return run_task(args.task, runs_dir, results_dir, args.total_timesteps, extra)
    runs = plan(envs, methods, seeds, runs_dir, args.total_timesteps, extra, results_dir)
    todo = [r for r in runs if r.action != "skip"]
    for r in runs:
        if r.action == "skip":
            r.status, r.note = "skipped", skip_note(r, args.total_timesteps, results_dir) or "results.json exists"
    where = "" if args.status else ", Slurm" if args.launcher == "slurm" else f", {args.workers} workers"
    print(f"sweep: {len(runs)} runs ({len(todo)} to run, {len(runs) - len(todo)} done) in {runs_dir}{where}")
    if args.status:
        print_status(runs_dir, results_dir, runs)
        return 0
    if args.launcher == "slurm":
        try:
            return submit_slurm(runs, args, extra, runs_dir, results_dir)
        except UsageError as e:
            print(f"sweep: {e}", file=sys.stderr)
            return 2
    if args.dry_run:
        print(f"# commands (run from {ROOT}):")
        for r in runs:
            if r.action == "skip":
                print(f"# {r.name}: results.json exists, skipped")
            else:
                missing = "" if script_path(r.script).is_file() else f"  # {r.script} does not exist yet"
                print(shlex.join(r.cmd) + missing)
        return 0

    sweep = Sweep(results_dir, args.workers)
    pool = ThreadPoolExecutor(max_workers=args.workers)
    finished, received = 0, []

    def on_sigterm(signum, frame):  # kill, timeout, a session's end: as Ctrl-C (the scripts run in sessions of their
        received.append(signum)  # own, so only the sweep can tell them to write last.pt; they would run on unseen)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        futures = [pool.submit(sweep.execute, r) for r in todo]
        for future in as_completed(futures):
            r = future.result()
            finished += 1
            print(f"[{finished}/{len(todo)}] {r.name}: {r.status} {format_wall(r.wall_s)} {r.note}".rstrip(), flush=True)
            if r.status == "failed" and r.tail:
                print("\n".join(f"    | {line}" for line in r.tail), flush=True)
    except KeyboardInterrupt:
        why = "SIGTERM" if received else "interrupted"
        print(f"sweep: {why}, stopping the running scripts ...", file=sys.stderr, flush=True)
        sweep.stop()
        pool.shutdown(wait=True, cancel_futures=True)
        for r in todo:
            if r.status == "pending":
                r.status = "not started"
        print_summary(runs)
        return 128 + (received[0] if received else signal.SIGINT)
    finally:
        signal.signal(signal.SIGTERM, previous)  # main() may run inside another program (the tests call it)
    pool.shutdown()
    print_summary(runs)
    failed = [r for r in runs if r.status == "failed"]
    if failed:
        print(f"sweep: {len(failed)} run(s) failed: " + ", ".join(r.name for r in failed), file=sys.stderr)
        for r in failed:
            print(f"  {r.name}: {r.note}; log: {r.run_dir / LOG_NAME}", file=sys.stderr)
    stopped = [r for r in runs if r.status == "interrupted"]
    if stopped:  # named beside any failures: the same command resumes these, and only these
        print(
            f"sweep: {len(stopped)} run(s) stopped from outside the sweep: "
            + ", ".join(r.name for r in stopped)
            + "; the same command resumes them",
            file=sys.stderr,
        )
    return 1 if failed or stopped else 0


if __name__ == "__main__":
    sys.exit(main())
