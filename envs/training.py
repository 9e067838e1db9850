"""Run bookkeeping, what every training script shares and is not the algorithm: the run's arguments (``RunArgs``)
and their checks, Ctrl-C/SIGTERM handling, phase timers, the machine rows, the run directory and its lock, the
progress line, a run's evaluations on E_eval and its final test on E_test, ``Run`` (all of these around the
training loop: what a script's ``main`` calls besides the algorithm), and the command line's errors (``run_script``)."""

from __future__ import annotations

import atexit
import dataclasses
import fcntl
import os
import signal
import socket
import sys
import time
from collections.abc import Callable, Iterable
from typing import Any, Optional

import numpy as np

from envs.base import UsageError, save_atomic, usable_cores
from envs.checkpoints import checkpoint_note, load_checkpoint, save_checkpoint
from envs.params import param_space
from envs.protocol import EvaluationStopped, aggregate, eval_set, evaluate_agent, iqm, record_gif, test_set
from envs.results import write_results


@dataclasses.dataclass(kw_only=True)
class RunArgs:
    """The arguments every training script's ``Args`` inherits: the device, the run directory and resuming, and the
    paper's evaluation protocol (E_eval during training, the final test on E_test). Not the algorithm."""

    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = False
    """if toggled, cuda will be used when available"""
    capture_video: bool = False
    """if toggled, the first E_eval episode of every evaluation is saved as a GIF under `runs/{run_name}/videos`"""
    runs_dir: str = "runs"
    """directory of the runs (TensorBoard events, checkpoints, results.json)"""
    run_name: Optional[str] = None
    """name of the run directory (default: `{env}__{method}__{seed}__{timestamp}`)"""
    resume: Optional[str] = None
    """continue the run saved in this `last.pt` with its saved arguments (and --total-timesteps where given)"""
    eval_freq: int = 10_000
    """evaluate on E_eval every this many steps (and at the end)"""
    eval_episodes: int = 10
    """the number of E_eval pairs per evaluation (the first k of envs.eval_set)"""
    test_episodes: int = 500
    """the number of E_test pairs of the final test of best.pt (the first k of envs.test_set)"""
    eval_envs: int = 4
    """the number of parallel envs in evaluation and test"""
    checkpoint_freq: int = 10
    """write last.pt every this many updates"""


def check_args(args, curriculum_checks: Callable[[Any, int], Iterable[tuple[str, bool, Any]]] | None = None) -> None:
    """Reject impossible PPO and protocol settings with one clear line instead of a traceback deep in the loop.

    ``curriculum_checks(args, batch_size)``: the script's own ``(message, ok, value)`` triples (it may also raise a
    ``ValueError`` that names a parameter and its range); the first failure is reported.
    """
    param_space(args.env)  # an unknown env is a ValueError naming the known ones
    batch_size = args.num_envs * args.num_steps
    n_eval, n_test = len(eval_set(args.env)), len(test_set(args.env))
    positive = ["num_envs", "num_steps", "num_minibatches", "update_epochs", "learning_rate", "clip_coef", "max_grad_norm"]
    positive += ["eval_freq", "eval_episodes", "test_episodes", "eval_envs", "checkpoint_freq", "torch_threads"]
    checks = [(f"--{n} must be > 0", getattr(args, n) > 0, getattr(args, n)) for n in positive]
    checks += [(f"--{n} must be in (0, 1]", 0 < getattr(args, n) <= 1, getattr(args, n)) for n in ["gamma", "gae_lambda"]]
    checks += [(f"--{n} must be >= 0", getattr(args, n) >= 0, getattr(args, n)) for n in ["ent_coef", "vf_coef", "box_coef"]]
    limit, total = args.max_episode_steps, args.total_timesteps
    checks += [
        ("--total-timesteps must be > 0", total is None or total > 0, total),  # None: 1M, or a resumed run's own
        (  # advantage normalisation takes a std over the minibatch: one sample would give NaN
            f"--num-minibatches must be <= {batch_size // 2} (batch size {batch_size}: minibatches of >= 2 samples)",
            2 * args.num_minibatches <= batch_size,
            args.num_minibatches,
        ),
        ("--max-episode-steps must be > 0", limit is None or limit > 0, limit),
        ("--bf16 is for the Nature CNN (--env carracing)", not getattr(args, "bf16", False) or args.env == "carracing", True),
        (f"--eval-episodes must be <= {n_eval}", args.eval_episodes <= n_eval, args.eval_episodes),
        (f"--test-episodes must be <= {n_test}", args.test_episodes <= n_test, args.test_episodes),
    ]
    try:  # a parameter space's own message names the parameter and its range
        checks += list(curriculum_checks(args, batch_size)) if curriculum_checks is not None else []
    except ValueError as e:
        raise UsageError(str(e)) from None
    for message, ok, value in checks:
        if not ok:
            raise UsageError(f"{message.replace('_', '-')}, got {value}")
    if getattr(args, "bf16", False) and bf16_is_emulated(args):
        print(
            "warning: --bf16 on a CPU without bfloat16 units (no AVX512-BF16, no AMX): emulated, the CNN runs many "
            "times slower than in fp32 (docs/performance.md)",
            file=sys.stderr,
            flush=True,
        )


def bf16_is_emulated(args) -> bool:
    """Whether bfloat16 would be emulated: the run is not on a GPU and the CPU has neither AVX512-BF16 nor AMX
    (torch's detection)."""
    import torch

    if getattr(args, "cuda", False) and torch.cuda.is_available():
        return False
    return not (torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())


def machine(step: int, device) -> dict:
    """The machine that trains a run from ``step`` on: a row of results.json's ``extra.machines``, one per process
    (a resumed run adds one), so that a run's training time can be read against the CPUs it ran on."""
    import platform

    import torch

    cpuinfo = {}
    try:  # the first processor's block: the CPU's name, and its family and model as lscpu shows them
        with open("/proc/cpuinfo") as f:
            first = f.read().split("\n\n")[0]
    except OSError:  # not Linux
        first = ""
    for line in first.splitlines():
        key, _, value = line.partition(":")
        cpuinfo[key.strip()] = value.strip()
    return {
        "from_step": int(step),
        "started_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "cpu": cpuinfo.get("model name") or platform.processor() or platform.machine(),
        "cpu_family_model": [cpuinfo.get("cpu family"), cpuinfo.get("model")],
        "cpus": usable_cores(),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "gpu": torch.cuda.get_device_name(device) if torch.device(device).type == "cuda" else None,
    }


def _kind(row: dict) -> tuple:
    return row["cpu"], tuple(row["cpu_family_model"]), row["torch_cpu_capability"], row["gpu"]


def note_machine(progress: dict, step: int, device) -> dict:
    """Add this process's :func:`machine` row to ``progress["machines"]``. A resumed run on another kind of machine
    than the one it started on (CPU model, torch's CPU capability, GPU) says so on stderr and in its row
    (``other_kind_than_start``): floating-point kernels differ between kinds, so from ``step`` on the run is no
    longer the one an uninterrupted process would have made (bit-exact only on one kind; docs/design.md)."""
    rows = progress.setdefault("machines", [])
    row = machine(step, device)
    if rows and _kind(row) != _kind(rows[0]):
        row["other_kind_than_start"] = True
        was, now = rows[0], row
        print(
            f"warning: this run started on {was['cpu']} ({was['torch_cpu_capability']}) and goes on from step {step} on "
            f"{now['cpu']} ({now['torch_cpu_capability']}): from here it is not the run one machine of the first kind "
            "would have made (the same statistically, not bit for bit)",
            file=sys.stderr,
            flush=True,
        )
    rows.append(row)
    return row


def stop_on_signals() -> list:
    """The first Ctrl-C (SIGINT) or SIGTERM (``kill``, a cluster's pre-emption notice): the loop finishes its update,
    writes last.pt and exits with 128 + the signal's number (the list holds it). A second Ctrl-C stops at once."""
    requested: list = []

    def handler(signum, frame):
        if requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        if not requested:
            name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
            print(
                f"\n{name}: finishing this update to write last.pt (Ctrl-C again stops at once)", file=sys.stderr, flush=True
            )
        requested.append(signum)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return requested


def default_signals() -> None:
    """From here on (the final test), Ctrl-C and SIGTERM stop at once."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class PhaseTimer:
    """Wall time per phase of the loop: ``lap(name)`` adds the time since the previous lap to ``totals[name]``;
    ``lap()`` only restarts the clock. ``totals``: a dict to add to (a resumed run's, from its checkpoint), which
    the timer updates in place; a phase it lacks starts at 0."""

    def __init__(self, names: Iterable[str], totals: dict | None = None):
        self.totals = {} if totals is None else totals
        for name in names:
            self.totals.setdefault(name, 0.0)
        self._at_start = dict(self.totals)
        self._last = time.time()

    def lap(self, name: str | None = None) -> None:
        now = time.time()
        if name is not None:
            self.totals[name] += now - self._last
        self._last = now

    def this_process(self, name: str) -> float:
        """The time of phase ``name`` since this timer was made: this process's part of a resumed run."""
        return self.totals[name] - self._at_start[name]

    def log(self, writer, step: int) -> None:
        for k, v in self.totals.items():
            writer.add_scalar(f"time/{k}_s", v, step)


def open_run(args, method: str, resumed: bool):
    """The run directory ``runs_dir/run_name`` (default name ``{env}__{method}__{seed}__{timestamp}``) and its
    TensorBoard writer, closed (flushed) at every exit, an error's included; a new run logs its arguments."""
    from torch.utils.tensorboard import SummaryWriter  # lazily: the environments themselves do not need torch

    if args.run_name is None:
        args.run_name = f"{args.env}__{method}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join(args.runs_dir, args.run_name)
    os.makedirs(run_dir, exist_ok=True)
    lock_run_dir(run_dir)
    writer = SummaryWriter(run_dir)
    atexit.register(writer.close)
    if not resumed:
        table = "\n".join(f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items())
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
    return run_dir, writer


_LOCKS: list[int] = []  # the run directories' lock files this process holds, until it exits


def try_lock_run_dir(run_dir) -> tuple[int | None, str]:
    """``(fd, "")`` holding an exclusive flock on ``run_dir/.lock`` (closing fd releases it), or ``(None, holder)``
    where another process holds it: the holder as its trainer wrote itself into the file."""
    fd = os.open(os.path.join(run_dir, ".lock"), os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.read(fd, 200).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        return None, holder
    return fd, ""


def lock_run_dir(run_dir: str) -> None:
    """One trainer per run directory: an exclusive flock on ``run_dir/.lock``, released when the process ends (a
    kill included). A second trainer on the directory (a resubmitted job, a second resume) is a UsageError."""
    fd, holder = try_lock_run_dir(run_dir)
    if fd is None:
        raise UsageError(f"{run_dir} is in use by another trainer ({holder}): two processes would write one run")
    os.ftruncate(fd, 0)
    os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode())
    _LOCKS.append(fd)


def print_progress(step: int, total: int, sps: int, progress: dict, curriculum: str, eta_s: float) -> None:
    """The console line of a training run."""
    best, last = progress["best"][1] if progress["best"] else float("nan"), progress.get("last_return", float("nan"))
    line = (
        f"step {step}/{total} | SPS {sps} | return {last:.1f} | best eval {best:.1f} | {curriculum} | ETA {eta_s / 60:.1f} min"
    )
    print(line, flush=True)


# -- evaluations of a training run -------------------------------------------------------------------------------
def evaluate_during_training(agent, name: str, pairs, *, step: int, progress: dict, run_dir, writer, args, **kwargs):
    """One evaluation during training (paper §5): the deterministic policy on E_eval; its mean and std go to
    ``progress["eval_curve"]`` and TensorBoard, and a new best mean saves the weights as ``best.pt`` (model
    selection). With ``args.capture_video`` the first pair's episode is saved as a GIF. ``kwargs`` go to
    :func:`evaluate` (``device`` to the policy; ``stop``, a trainer's stop request). Returns False where ``stop``
    ended it early (nothing recorded: the resumed run evaluates this step first), else True."""
    try:
        returns = np.array([r["return"] for r in evaluate_agent(agent, name, pairs, **kwargs)])
    except EvaluationStopped:
        return False
    if args.capture_video:
        gif = os.path.join(run_dir, "videos", f"eval_{step}.gif")
        record_gif(agent, name, pairs[0], gif, device=kwargs.get("device", "cpu"), max_steps=kwargs.get("max_steps"))
    progress["eval_curve"].append((step, float(returns.mean()), float(returns.std())))
    writer.add_scalar("eval/mean_return", returns.mean(), step)
    writer.add_scalar("eval/std_return", returns.std(), step)
    writer.add_scalar("eval/iqm_return", iqm(returns), step)
    if progress["best"] is None or returns.mean() > progress["best"][1]:
        progress["best"] = (step, float(returns.mean()))
        weights = {"agent": agent.state_dict(), "global_step": step, "args": dataclasses.asdict(args)}
        save_atomic(weights, os.path.join(run_dir, "best.pt"))
    return True


def return_summary(returns: list[float]) -> dict:
    """``{n, mean, median, min, max}`` of some episodes' returns (``{n: 0}`` for none)."""
    if not returns:
        return {"n": 0}
    r = np.asarray(returns, dtype=np.float64)
    return {"n": len(r), "mean": float(r.mean()), "median": float(np.median(r)), "min": float(r.min()), "max": float(r.max())}


def final_test(agent, name: str, *, run_dir, args, method: str, progress: dict, writer, step: int, extra: dict, **kwargs):
    """The final test (paper §5): ``best.pt`` on the first ``args.test_episodes`` pairs of E_test, aggregated and
    written with the run's curves to ``results.json`` (``extra.loss_curve``: ``[step, {value_loss, policy_loss,
    entropy, approx_kl, old_approx_kl, clipfrac, box_excess, beyond_box, explained_variance}]`` of the update at each
    E_eval; ``extra.train_curve``: ``[step, {n, mean, median, min, max}]`` of the returns of the training episodes
    that ended since the previous E_eval, the stochastic policy on the curriculum's psi, beside E_eval's
    deterministic policy on fixed psi). ``kwargs`` go to :func:`evaluate`. Returns the path of ``results.json``."""
    best = load_checkpoint(os.path.join(run_dir, "best.pt"))
    agent.load_state_dict(best["agent"])
    test_machine = machine(step, kwargs.get("device", "cpu"))  # the test's own CPU: its records are bit-exact there
    t0 = time.time()
    records = evaluate_agent(agent, name, test_set(name)[: args.test_episodes], **kwargs)
    test = aggregate(records, name)
    for k, v in test.items():
        writer.add_scalar(f"test/{k}", v, step)
    path = write_results(
        os.path.join(run_dir, "results.json"),
        args=dataclasses.asdict(args),
        env=name,
        method=method,
        seed=args.seed,
        train_time_s=progress["train_time"],
        eval_curve=progress["eval_curve"],
        curriculum_curve=progress["curriculum_curve"],
        best_step=best["global_step"],
        test=test,
        test_episodes=records,
        extra={
            **extra,
            "machines": progress.get("machines", []),
            "test_machine": test_machine,
            "test_time_s": time.time() - t0,
            "loss_curve": progress.get("loss_curve", []),
            "train_curve": progress.get("train_curve", []),
        },
    )
    print(f"test on {test['n']} E_test episodes: mean {test['mean']:.1f} +- {test['std']:.1f}, IQM {test['iqm']:.1f}")
    print(f"results: {path}")
    return path


class Run:
    """A training run's bookkeeping, none of it the algorithm: the run directory and TensorBoard writer, the
    ``progress`` that last.pt and results.json keep (curves, best E_eval, phase times, machines), the phase timer,
    stop requests, the E_eval every ``eval_freq`` steps (paper §5: the best mean's weights are best.pt), last.pt
    every ``checkpoint_freq`` updates, the console line and the final test. ``start`` begins or resumes it."""

    PHASES = ("env", "inference", "update", "curriculum", "eval")

    def __init__(self, args, method: str, ckpt: dict | None):
        self.args, self.method = args, method
        self.run_dir, self.writer = open_run(args, method, resumed=ckpt is not None)  # TensorBoard events in run_dir

    def start(self, ckpt: dict | None, models: dict, device) -> PhaseTimer:
        """Fresh progress, or the checkpoint's; Ctrl-C and SIGTERM to stop after an update; an E_eval the stopped
        run still owed. ``models``: what last.pt holds besides the loop (agent, optimizer, curriculum, vec)."""
        args, self.models, self.agent = self.args, models, models["agent"]
        self.eval_pairs = eval_set(args.env)[: args.eval_episodes]
        self.eval_kwargs = dict(
            device=device, num_envs=args.eval_envs, asynchronous=args.async_envs, max_steps=args.max_episode_steps
        )
        fresh = {"eval_curve": [], "curriculum_curve": [], "best": None, "train_time": 0.0}
        self.progress = fresh if ckpt is None else ckpt["progress"]
        step = 0 if ckpt is None else ckpt["global_step"]
        # the phase totals live in progress, so last.pt keeps them and a resumed run goes on adding to them
        self.timer = PhaseTimer(self.PHASES, self.progress.setdefault("timers_s", {}))
        self.progress.setdefault("returns_since_eval", [])  # the training episodes' returns, for train_curve
        note_machine(self.progress, step, device)  # each process's CPU in results.json; another kind warns
        self.start_time, self.start_step, self.last_print = time.time(), step, 0.0
        self.train_time_before = self.progress["train_time"]
        self.logs = {"progress": self.progress, "run_dir": self.run_dir, "writer": self.writer, "args": args}
        self.stop_requested = stop_on_signals()  # Ctrl-C or SIGTERM: finish the update, write last.pt, stop
        if ckpt is not None and ckpt.get("eval_pending"):  # the run stopped before this step's E_eval: run it now
            self.evaluate(step)
        return self.timer

    def evaluate(self, step: int, stop=None) -> bool:
        """An E_eval (timed as "eval"); False where a stop request cut it short."""
        self.timer.lap()
        kwargs = {**self.eval_kwargs, **({} if stop is None else {"stop": stop})}
        done = evaluate_during_training(self.agent, self.args.env, self.eval_pairs, step=step, **self.logs, **kwargs)
        self.timer.lap("eval")
        return done

    def log_episode(self, step: int, ep_return: float, ep_length: int) -> None:
        self.writer.add_scalar("charts/episodic_return", ep_return, step)
        self.writer.add_scalar("charts/episodic_length", ep_length, step)
        self.progress["last_return"] = ep_return
        self.progress["returns_since_eval"].append(ep_return)

    def log_curriculum(self, step: int, summary: dict, extra: dict) -> None:
        """The curriculum's state after its update (``progress["curriculum_curve"]``) and its diagnostics."""
        self.progress["curriculum_curve"].append((step, summary))
        for k, v in {**summary, **extra}.items():
            self.writer.add_scalar(f"curriculum/{k}", v, step)

    def failed(self, error: FloatingPointError, step: int) -> FloatingPointError:
        """The NaN guard's error, saying which checkpoint holds the last good state."""
        return FloatingPointError(f"{error} at step {step}; {checkpoint_note(self.run_dir)}")

    def end_iteration(self, iteration: int, step: int, losses: dict, lr: float, curriculum, loop: dict) -> None:
        """After an update: its scalars, the E_eval where due, last.pt where due (``loop``: the rollout's state
        that a resumed run needs), a stop request (exit 128 + the signal), the console line every 10 s. A stop
        request skips or ends the evaluation (the resumed run does it first), so that a stop takes one update."""
        args, writer, progress = self.args, self.writer, self.progress
        writer.add_scalar("charts/learning_rate", lr, step)
        for k, v in losses.items():
            writer.add_scalar(f"losses/{k}", v, step)
        elapsed = time.time() - self.start_time
        sps = int((step - self.start_step) / max(elapsed - self.timer.this_process("eval"), 1e-9))
        writer.add_scalar("charts/SPS", sps, step)
        self.timer.log(writer, step)

        is_last, eval_pending = iteration == args.num_iterations, False
        if step // args.eval_freq > (step - args.batch_size) // args.eval_freq or is_last:
            progress.setdefault("loss_curve", []).append((step, losses))  # this update's diagnostics
            returns, progress["returns_since_eval"] = progress["returns_since_eval"], []
            progress.setdefault("train_curve", []).append((step, return_summary(returns)))
            eval_pending = not self.evaluate(step, stop=lambda: bool(self.stop_requested))
        progress["train_time"] = self.train_time_before + time.time() - self.start_time
        if iteration % args.checkpoint_freq == 0 or is_last or self.stop_requested:
            state = {"global_step": step, "iteration": iteration, "progress": progress, **loop}
            state["eval_pending"] = eval_pending  # a stop cut this step's E_eval short: the resumed run does it first
            save_checkpoint(os.path.join(self.run_dir, "last.pt"), args=args, **self.models, **state)
        if self.stop_requested:  # at the last update too: the final test is then the resumed run's
            last = os.path.join(self.run_dir, "last.pt")
            print(f"stopped at step {step}; continue with --resume {last}", file=sys.stderr)
            raise SystemExit(128 + self.stop_requested[0])
        if time.time() - self.last_print > 10 or is_last:
            self.last_print = time.time()
            done_here = (step - self.start_step) // args.batch_size  # the updates this process made
            eta = (args.num_iterations - iteration) * elapsed / max(done_here, 1)
            print_progress(step, args.total_timesteps, sps, progress, curriculum.describe(), eta)

    def final_test(self, step: int) -> str:
        """best.pt on E_test (paper §5) and results.json; Ctrl-C and SIGTERM stop at once from here on."""
        default_signals()
        extra = {"timers_s": self.timer.totals}
        path = final_test(
            self.agent, self.args.env, method=self.method, step=step, extra=extra, **self.logs, **self.eval_kwargs
        )
        self.writer.close()
        return path


def run_script(main: Callable, args, script: str):
    """A training script's command line: ``main(args)``, its errors as one line each (exit status 2 for bad usage)."""
    try:
        return main(args)
    except UsageError as e:
        print(f"{script}: error: {e}", file=sys.stderr)
        sys.exit(2)
    except FloatingPointError as e:  # the NaN guard: its message says which checkpoint holds the last good state
        sys.exit(f"{script}: error: {e}")
    except KeyboardInterrupt:  # a second Ctrl-C: last.pt is the last one written (every --checkpoint-freq updates)
        sys.exit(f"{script}: interrupted; continue with --resume <run dir>/last.pt")
