"""Parameter spaces psi of the two benchmark environments (paper §5, tables 3-4; docs/envs.md).

Each space carries three nested ranges:

* ``low``/``high``: the paper's curriculum range [psi_min, psi_max]; the test set is drawn from it.
* ``valid_low``/``valid_high``: what the environment physically accepts (wider, so users can widen ranges).
* ``default``: the unmodified gymnasium environment.

plus the paper's initial curriculum bounds (tables 3-4): ``init_bound`` for Reparam's moving upper
bound psi_t and ``reverse_init_bound`` for Reparam-R's moving lower bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces


@dataclass(frozen=True)
class ParamSpace:
    """The parameters psi of one environment, with their ranges."""

    name: str
    names: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray
    default: np.ndarray
    valid_low: np.ndarray
    valid_high: np.ndarray
    init_bound: np.ndarray
    reverse_init_bound: np.ndarray

    @property
    def dim(self) -> int:
        return len(self.names)

    def validate(self, psi, *, what: str = "params") -> np.ndarray:
        """Return psi as a float64 array, or raise ``ValueError`` naming the parameter and its valid range."""
        try:
            arr = np.asarray(psi, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{self.name} {what} must be {self.dim} numbers {self.names}, got {psi!r}") from e
        if arr.shape != (self.dim,):
            raise ValueError(f"{self.name} {what} must have length {self.dim} {self.names}, got shape {arr.shape}: {psi!r}")
        for j, name in enumerate(self.names):
            v, lo, hi = arr[j], self.valid_low[j], self.valid_high[j]
            if not math.isfinite(v) or not lo <= v <= hi:
                raise ValueError(f"{self.name} parameter {name}={float(v)!r} is outside its valid range [{lo:g}, {hi:g}]")
        return arr

    def validate_in_range(self, psi, *, what: str = "params") -> np.ndarray:
        """As :meth:`validate`, but against the curriculum range [low, high] (e.g. for curriculum bounds)."""
        arr = self.validate(psi, what=what)
        for j, name in enumerate(self.names):
            v, lo, hi = float(arr[j]), self.low[j], self.high[j]
            if not lo <= v <= hi:
                raise ValueError(f"{self.name} {what} {name}={v!r} is outside the curriculum range [{lo:g}, {hi:g}]")
        return arr


def _space(name: str, names: tuple[str, ...], **ranges) -> ParamSpace:
    arrays = {}
    for key, values in ranges.items():
        arrays[key] = np.array(values, dtype=np.float64)
        arrays[key].setflags(write=False)  # shared module-level constants: nobody may mutate them in place
    return ParamSpace(name, tuple(names), **arrays)


_SPACES = {
    # CarRacing: kappa = track turn rate (gymnasium TRACK_TURN_RATE), p = obstacle probability per tile.
    "carracing": _space(
        "carracing",
        ("kappa", "p"),
        low=(0.31, 0.05),
        high=(0.71, 0.13),
        default=(0.31, 0.05),
        valid_low=(0.05, 0.0),
        valid_high=(1.0, 0.5),
        init_bound=(0.32, 0.051),
        reverse_init_bound=(0.70, 0.129),
    ),
    # BipedalWalker: f = terrain friction (gymnasium FRICTION), rho = pit frequency, s = slope dy/dx.
    "walker": _space(
        "walker",
        ("f", "rho", "s"),
        low=(2.0, 0.0, 0.0),
        high=(3.0, 0.2, 0.01),
        default=(2.5, 0.0, 0.0),
        valid_low=(0.05, 0.0, 0.0),
        valid_high=(10.0, 1.0, 0.2),
        init_bound=(2.1, 0.02, 0.001),
        reverse_init_bound=(2.9, 0.18, 0.009),
    ),
}


def param_space(name: str) -> ParamSpace:
    """The parameter space of ``"carracing"`` or ``"walker"``."""
    try:
        return _SPACES[name]
    except KeyError:
        raise ValueError(f"unknown environment {name!r}; expected one of {sorted(_SPACES)}") from None


PSI_INPUTS = ("raw", "unit")  # how psi enters a training script's networks (its --psi-input)


def psi_range(args) -> tuple[np.ndarray, np.ndarray] | None:
    """(psi_min, psi_max) of ``args.env`` for an agent that sees u = (psi - psi_min) / (psi_max - psi_min)
    (``args.psi_input == "unit"``); None where it sees raw psi (``"raw"``, and runs from before the option)."""
    mode = getattr(args, "psi_input", "raw")
    if mode not in PSI_INPUTS:
        raise ValueError(f"--psi-input must be one of {list(PSI_INPUTS)}, got {mode!r}")
    if mode == "raw":
        return None
    space = param_space(args.env)
    return space.low, space.high


class EpisodeParams:
    """Per-episode parameters psi for a gymnasium env (mixin; the class sets ``space``).

    psi comes from ``reset(options={"params": psi})``, else from ``next_params`` (queued beforehand, e.g. by
    ``envs.set_attr`` for vector-env autoreset, which passes no options; used once), else the defaults.
    """

    space: ParamSpace

    def _init_params(self, params) -> None:
        self.default_params = self.space.default.copy() if params is None else self.space.validate(params)
        self._next_params: np.ndarray | None = None
        self.psi = self.default_params.copy()

    def _params_box(self) -> spaces.Box:
        """The observation's ``params`` entry: the valid range, float32."""
        return spaces.Box(self.space.valid_low.astype(np.float32), self.space.valid_high.astype(np.float32))

    @property
    def next_params(self) -> np.ndarray | None:
        """Parameters queued for the next reset that is given none (vector-env autoreset); used once."""
        return self._next_params

    @next_params.setter
    def next_params(self, psi) -> None:
        self._next_params = None if psi is None else self.space.validate(psi, what="next_params")

    def _episode_params(self, options: dict | None) -> np.ndarray:
        if options is not None and options.get("params") is not None:
            self._next_params = None  # an explicit choice supersedes the queue
            return self.space.validate(options["params"])
        if self._next_params is not None:
            psi, self._next_params = self._next_params, None
            return psi
        return self.default_params.copy()
