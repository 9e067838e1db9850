"""What every other module of ``envs`` may use, and which imports nothing else of the project: the two benchmarks'
names, ids and observation keys, the error of bad input, the cores this process may use, signals in worker
processes, plain-Python values for JSON, and durable file writes."""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

OBS_KEYS = {"carracing": "image", "walker": "state"}  # the observation x beside psi = obs["params"]
ENV_IDS = {"carracing": "CarRacingObstacles-v0", "walker": "BipedalWalkerTerrain-v0"}


class UsageError(Exception):
    """Bad arguments or an unreadable checkpoint: the scripts report it as one line and exit with code 2."""


def leave_signals_to_parent() -> None:
    """In a worker process (a vector env's or an evaluation's sub-env): Ctrl-C and SIGTERM, which Slurm sends to
    every process of a job, are the parent's to handle; it closes its workers in order when it stops."""
    if multiprocessing.parent_process() is not None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


def plain(value: Any, where: str = "value") -> Any:
    """``value`` as plain Python (dict/list/str/int/float/bool/None), for records and JSON."""
    if isinstance(value, np.generic):  # before the float check: np.float64 subclasses float
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.ndarray):
        return plain(value.tolist(), where)
    if isinstance(value, Mapping):
        return {str(k): plain(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return plain(dataclasses.asdict(value), where)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{where}: cannot convert {type(value).__name__} to JSON")


def usable_cores() -> int:
    """The CPU cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def write_atomic(path, write) -> None:
    """``write(f)`` into a temp file in the same directory, fsync it, rename it over ``path`` and fsync the directory:
    neither a crash of the process nor one of the node leaves an empty or half-written file, and a failed write
    leaves no temp file behind (the previous file stays as it was)."""
    tmp = f"{path}.tmp{os.getpid()}"  # open(), not mkstemp: the umask's mode (0644), not 0600
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    fsync_dir(os.path.dirname(os.path.abspath(path)))


def save_atomic(obj, path) -> None:
    """torch.save ``obj`` to ``path`` with :func:`write_atomic` (checkpoints)."""
    import torch  # lazily: the environments themselves do not need torch

    write_atomic(path, lambda f: torch.save(obj, f))


def fsync_dir(directory) -> None:
    """Make a rename in ``directory`` durable (POSIX: the new name is on disk only once the directory is)."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
