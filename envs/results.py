"""``results.json``: one file per run, written atomically and read back with checks; the only input of the report."""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from envs.base import plain, write_atomic

SCHEMA_VERSION = 1


class ResultsError(ValueError):
    """A results file that cannot be read: malformed, truncated, or missing required keys."""


_REQUIRED = (
    "schema_version",
    "args",
    "git_commit",
    "env",
    "method",
    "seed",
    "train_time_s",
    "eval_curve",
    "curriculum_curve",
    "best_step",
    "test",
    "test_episodes",
)


def git_commit(path: str | os.PathLike | None = None) -> str:
    """The commit checked out in the repository containing ``path`` (default: this project), or ``"unknown"``."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def _git_dirty(path: Path) -> bool | None:
    """Whether tracked files differ from the commit (None outside a repository)."""
    try:
        out = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=path, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return bool(out.stdout.strip()) if out.returncode == 0 else None


def write_results(
    path: str | os.PathLike,
    *,
    args: Mapping | Any,
    env: str,
    method: str,
    seed: int,
    train_time_s: float,
    eval_curve: Sequence[tuple[int, float, float]],
    curriculum_curve: Sequence[tuple[int, Mapping]],
    best_step: int | None,
    test: Mapping,
    test_episodes: Sequence[Mapping],
    commit: str | None = None,
    extra: Mapping | None = None,
) -> Path:
    """Write a run's ``results.json`` atomically (temp file in the same directory, then ``os.replace``).

    ``args``: the run's arguments (a dict or a dataclass such as the tyro ``Args``). ``eval_curve``: ``(step, mean,
    std)`` of E_eval returns. ``curriculum_curve``: ``(step, {...})`` with the curriculum's bounds or distribution
    summary. ``test``: :func:`aggregate` of ``test_episodes`` (the records of :func:`evaluate` on E_test).
    ``commit`` defaults to :func:`git_commit`; ``extra`` is stored as is under ``"extra"``. numpy values become
    plain Python; NaN/Infinity are written as Python's json writes them (and reads them back).
    """
    path = Path(path)
    repo = Path(__file__).resolve().parent
    data = {
        "schema_version": SCHEMA_VERSION,
        "args": plain(args, "args"),
        "git_commit": commit if commit is not None else git_commit(repo),
        "git_dirty": _git_dirty(repo) if commit is None else None,
        "env": env,
        "method": method,
        "seed": plain(seed, "seed"),
        "train_time_s": float(train_time_s),
        "eval_curve": [[int(s), float(m), float(sd)] for s, m, sd in eval_curve],
        "curriculum_curve": [[int(s), plain(summary, "curriculum_curve")] for s, summary in curriculum_curve],
        "best_step": None if best_step is None else int(best_step),
        "test": plain(test, "test"),
        "test_episodes": plain(list(test_episodes), "test_episodes"),
        "extra": plain(extra, "extra") if extra is not None else {},
    }
    text = json.dumps(data, indent=1)  # serialise before touching the file: a failure leaves the old one intact
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda f: f.write((text + "\n").encode()))
    return path


def read_results(path: str | os.PathLike) -> dict:
    """Read a ``results.json``; raise :class:`ResultsError` naming the file if it is malformed or incomplete.

    Returns the stored dict (JSON types: curves are lists of lists).
    """
    path = Path(path)
    text = path.read_text()
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise ResultsError(f"{path}: not valid JSON (truncated or corrupt?): {e}") from None
    if not isinstance(data, dict):
        raise ResultsError(f"{path}: expected a JSON object, got {type(data).__name__}")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise ResultsError(f"{path}: missing required keys {missing}")
    if data["schema_version"] != SCHEMA_VERSION:
        raise ResultsError(f"{path}: schema_version {data['schema_version']!r}, this code reads {SCHEMA_VERSION}")
    if not isinstance(data["test"], dict) or not isinstance(data["test_episodes"], list):
        raise ResultsError(f"{path}: 'test' must be an object and 'test_episodes' a list")
    for key, width in (("eval_curve", 3), ("curriculum_curve", 2)):
        rows = data[key]
        if not isinstance(rows, list) or any(not isinstance(r, list) or len(r) != width for r in rows):
            raise ResultsError(f"{path}: {key!r} must be a list of {width}-element lists")
    if not all(isinstance(r[1], dict) for r in data["curriculum_curve"]):
        raise ResultsError(f"{path}: 'curriculum_curve' entries must be [step, {{...}}]")
    return data
