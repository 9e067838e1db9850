"""Tables and figures of the paper from the runs' results.json files (and nothing else).

    python experiments/report.py runs/sweep --out report                  # every env, method and seed found
    python experiments/report.py runs/sweep --out report --methods all --seeds 0-4   # and flag what is missing
    python experiments/report.py runs/sweep --out report --env walker --bootstrap 5000

Reads every ``results.json`` below RUNS_DIR (recursively, with ``envs.read_results``) and writes to ``--out``:

* ``report.md``: everything below for every env, with the figures and the warnings;
* ``paper_<env>.md`` / ``.tex``: ours beside the paper's tables 1-2 ("ours / paper" in each cell);
* ``table_<env>.md`` / ``.tex``: paper tables 1-2, one row per method in the paper's order: training time,
  test reward (mean over seeds of each seed's mean ± std over seeds), the env's metrics;
* ``per_seed_<env>.md`` / ``.tex``: paper tables 5-6, per seed mean ± std and IQM of the test returns, and
  their average;
* ``by_param_<env>.md`` / ``.tex``: the test return by parameter (each parameter's range in thirds), which shows
  where on the test set a method fails;
* ``orderings_<env>.md`` / ``.tex``: which of the paper's orderings hold here: every method's reward minus the
  paper's best method's (and each of its variants'), Vanilla's and Random's, with a bootstrap CI, beside the
  paper's difference;
* ``paired_<env>.md`` / ``.tex``: every method against Vanilla and Random on the seeds both ran, seed by seed:
  the mean of the per-seed differences with a paired bootstrap CI, and on how many seeds the method was ahead
  (the seed's own luck, shared by both methods of a seed, drops out of the difference);
* ``variants_<env>.md`` / ``.tex`` (only where a report holds a variant and the method it varies, e.g.
  ``reparam+normalized`` and ``reparam``; else the nearest method it varies by its last options, e.g.
  ``reparam-m+normalized+box+unitpsi`` and ``reparam-m+normalized``): each variant against that method on the seeds
  both ran, paired as above, so what the options change is read seed by seed;
* ``iqm_ci_<env>.md`` / ``.tex`` / ``.png``: the IQM of each method with a 95% stratified-bootstrap confidence
  interval (seeds resampled, then the episodes within each seed);
* ``eval_curves_<env>.png``: E_eval return during training: every method's mean over seeds, smoothed (paper figure
  4), and one panel per method with the mean ± 1 SEM over seeds and each seed (its appendix figures);
* ``curriculum_<env>.png``: the curriculum's bounds (upper/lower) or distribution means per method and
  parameter over training, mean over seeds (paper figure 5);
* ``summary.json``: the numbers of the tables, and the git commit of every run.

Several RUNS_DIRs may be given (e.g. ``results/walker results/walker_normalized``). A run trained with a
variant of its method's defaults is a method of its own: ``--bound-rule normalized`` makes ``reparam`` the method
``reparam+normalized`` ("Reparam (normalized)"), ``--beta-pull`` adds ``+pull``, and for the CarRacing screen's runs
the options since retired ``--policy beta`` ``+beta``, ``--policy tanh-mean`` ``+tanhmean``, ``--norm-reward``
``+normrew``; ``--box-coef`` above 0 adds ``+box``, ``--psi-input unit`` ``+unitpsi``. Such a row sits after its
base method's, and its "paper" cells are its base method's (the paper's claim about the method). ``--methods``
takes these names too. In ``paired_<env>`` a row is paired with the Vanilla and Random that share its options
(``+box``, ``+unitpsi``, ...; a bound rule is the curriculum's own), so ``reparam-m+normalized+box+unitpsi`` meets
``vanilla+box+unitpsi``; where the report has no such reference its cell is empty.

``--readme README.md`` also writes each table into that file, between the lines ``<!-- report:NAME -->`` and
``<!-- /report:NAME -->`` (NAME: a table above, e.g. ``paper_walker``), so a README's table is the report's.
``--check`` writes nothing: it regenerates the report in a temporary directory and exits 1, naming each file,
when ``--out`` (or a README block) differs from what the results.json files give. Figures are compared by
their pixels, so a PNG re-saved with other metadata still matches.

An incomplete grid (a method without some seed, relative to the methods and seeds found in that env, or to
``--methods``/``--seeds`` when given) is printed as a warning and marked in the tables, e.g. "(3/5 seeds)".
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from sweep import ENVS, METHODS, UsageError, parse_envs, parse_methods, parse_seeds  # noqa: E402

import envs  # noqa: E402

LABELS = {
    "vanilla": "Vanilla",
    "random": "Random",
    "manual": "Manual",
    "sprl": "SPRL",
    "alpgmm": "ALP-GMM",
    "frontier": "Frontier",
    "reparam-r": "Reparam-R",
    "reparam": "Reparam",
    "reparam-m": "Reparam-M",
    "reparam-a": "Reparam-A",
}
# Below the "Ablations" line of tables 1-2: the paper's best CarRacing method is Reparam-M, so there Reparam is
# the ablation, and the rows follow each table's order.
ABLATIONS = {"carracing": ("reparam", "reparam-a"), "walker": ("reparam-m", "reparam-a")}
# results.json "method" -> the paper's name (the reverse baseline calls itself "reverse")
ALIASES = {"reverse": "reparam-r", "alp-gmm": "alpgmm", "alp_gmm": "alpgmm", "random_sampling": "random"}
ENV_TITLES = {"carracing": "CarRacing", "walker": "BipedalWalker"}
# (key of the test aggregates, column title, format): the paper's metrics (§4.1)
METRICS = {
    "carracing": [
        ("collisions", "collisions", "{:.3f}"),
        ("collision_ratio", "collision ratio", "{:.4f}"),
        ("tiles_visited", "tiles visited", "{:.1f}"),
        ("grass_ratio", "grass ratio", "{:.4f}"),
    ],
    "walker": [
        ("pit_fall_ratio", "pit-fall ratio", "{:.4f}"),
        ("slope_failure_ratio", "slope-failure ratio", "{:.4f}"),
        ("slip_failure_ratio", "slip-failure ratio", "{:.4f}"),
        ("walking_steps", "walking steps", "{:.1f}"),
    ],
}
CURVE_PREFIXES = ("upper_", "lower_", "mu_", "mean_")  # plotted per parameter; SPREAD shades each +- its spread
SPREAD = {"mu_": "sigma_", "mean_": "std_"}  # SPRL's sigma of its Gaussian, ALP-GMM's std of the psi it drew
NO_CURRICULUM = ("vanilla", "random")  # the default psi, the full range: nothing grows
PAPER_TEST_EPISODES = 500
# The paper's tables 1-2 (training time, reward mean ± its ± , the METRICS in order) and the IQM averages of its
# per-seed tables 5-6, for the side-by-side table. Time: hours (CarRacing), minutes (walker), as the paper gives it.
PAPER_TIME_UNIT = {"carracing": "h", "walker": "min"}
PAPER = {
    "carracing": {  # time, reward, ±, IQM, collisions, collision ratio, tiles visited, grass ratio
        "vanilla": (3.825, 540, 178, 565, 1.8484, 0.4234, 213, 0.3611),
        "random": (3.798, 557, 174, 574, 1.1752, 0.1429, 208, 0.3737),
        "manual": (3.729, 617, 166, 653, 0.3892, 0.0470, 214, 0.20737),
        "sprl": (3.669, 528, 133, 537, 0.846, 0.10189, 195, 0.2810),
        "alpgmm": (3.716, 508, 148, 528, 1.078, 0.1295, 192, 0.7895),
        "frontier": (4.653, 500, 160, 511, 0.528, 0.0634, 182, 0.4826),
        "reparam-r": (4.596, 542, 147, 567, 0.6516, 0.0779, 197, 0.5633),
        "reparam": (4.5912, 448, 122, 474, 0.5784, 0.0691, 167, 1.8453),
        "reparam-m": (4.714, 650, 134, 673, 0.601, 0.0729, 227, 0.2449),
        "reparam-a": (4.548, 623, 153, 652, 0.5484, 0.0648, 218, 0.2059),
    },
    "walker": {  # time, reward, ±, IQM, pit-fall rate, slope-failure rate, slip-failure rate, steps covered
        "vanilla": (9.638, 90, 144, 69, 0.0723, 0.362, 0.351, 110),
        "random": (10.552, 111, 132, 125, 0.0997, 0.3944, 0.3852, 125),
        "manual": (10.219, 117, 142, 125, 0.0855, 0.325, 0.311, 125),
        "sprl": (10.526, 88, 142, 74, 0.1068, 0.380, 0.386, 110),
        "alpgmm": (10.394, 116, 139, 125, 0.0916, 0.327, 0.310, 127),
        "frontier": (10.772, 93, 139, 82, 0.1111, 0.368, 0.399, 113),
        "reparam-r": (11.358, 109, 128, 121, 0.1022, 0.418, 0.422, 124),
        "reparam": (10.428, 127, 136, 141, 0.1093, 0.379, 0.374, 128),
        "reparam-m": (10.514, 112, 131, 122, 0.1076, 0.367, 0.374, 122),
        "reparam-a": (10.529, 110, 137, 112, 0.141, 0.336, 0.327, 123),
    },
}


# -- reading ----------------------------------------------------------------------------------------------------
# a variant -> its label's words
VARIANTS = {
    "normalized": "normalized",
    "pull": "beta pull",
    "beta": "Beta policy",
    "tanhmean": "tanh mean",
    "normrew": "reward scaling",
    "box": "box penalty",
    "unitpsi": "psi input in [0, 1]",
}


def canonical_method(name: str) -> str:
    return ALIASES.get(name, name)


def run_method(r: dict) -> str:
    """The grid's method of a results.json: its method, with a ``+<variant>`` of VARIANTS for each variant it ran."""
    args = r.get("args") or {}
    suffix = "+normalized" * (args.get("bound_rule") == "normalized") + "+pull" * bool(args.get("beta_pull"))
    suffix += {"beta": "+beta", "tanh-mean": "+tanhmean"}.get(args.get("policy"), "")
    suffix += "+normrew" * bool(args.get("norm_reward"))
    suffix += "+box" * bool(args.get("box_coef"))
    suffix += "+unitpsi" * (args.get("psi_input") == "unit")
    return canonical_method(r["method"]) + suffix


def base_method(method: str) -> str:
    return method.split("+")[0]


def label(method: str) -> str:
    base, *variants = method.split("+")
    text = LABELS.get(base, base)
    return f"{text} ({', '.join(VARIANTS.get(v, v) for v in variants)})" if variants else text


def method_order(env: str, methods) -> list[str]:
    """The paper's order (sweep.METHODS, the env's ablations last), each method's variants after it, then any other
    method names found, alphabetically."""
    ablations = ABLATIONS.get(env, ())
    bases = [m for m in METHODS if m not in ablations] + [m for m in ablations]
    known = [m for b in bases for m in sorted(x for x in methods if base_method(x) == b)]
    return known + sorted(m for m in methods if m not in known)


def parse_report_methods(spec: str) -> list[str]:
    """As the sweep's --methods, but a method may carry variants (``reparam+normalized``)."""
    out = []
    for name in spec.split(","):
        base, *variants = name.strip().split("+")
        bad = [v for v in variants if v not in VARIANTS]
        if bad:
            raise UsageError(f"--methods: unknown variant {bad[0]!r} in {name.strip()!r}; variants: {', '.join(VARIANTS)}")
        out += [m + "".join(f"+{v}" for v in variants) for m in parse_methods(base)]
    return out


def load_runs(runs_dirs, warnings: list[str]) -> dict:
    """``{env: {method: {seed: results}}}`` from every results.json below each of ``runs_dirs``."""
    grid: dict = {}
    paths: dict = {}
    runs_dirs = [runs_dirs] if isinstance(runs_dirs, (str, Path)) else runs_dirs
    for path in sorted(p for d in runs_dirs for p in Path(d).rglob("results.json")):
        try:
            r = envs.read_results(path)
        except (envs.ResultsError, OSError, UnicodeDecodeError) as e:
            warnings.append(f"skipped an unreadable results file: {e}")
            continue
        env, method, seed = r["env"], run_method(r), r["seed"]
        key = (env, method, seed)
        if key in paths:  # two runs of one grid cell: keep the newer, say so
            old = paths[key]
            keep = path if path.stat().st_mtime >= old.stat().st_mtime else old
            warnings.append(f"{env}/{method}/seed {seed}: two results ({old}, {path}); using the newer, {keep}")
            if keep == old:
                continue
        paths[key] = path
        r["_path"] = str(path)
        grid.setdefault(env, {}).setdefault(method, {})[seed] = r
    return grid


# -- statistics -------------------------------------------------------------------------------------------------
def _iqm_rows(x: np.ndarray) -> np.ndarray:
    """IQM of every row of ``x`` (as envs.iqm: drop int(n/4) values at each end, average the rest)."""
    x = np.sort(x, axis=1)
    k = int(0.25 * x.shape[1])
    return x[:, k : x.shape[1] - k].mean(axis=1)


def _mean_rows(x: np.ndarray) -> np.ndarray:
    return x.mean(axis=1)


def _bootstrap_draws(seeds: list[np.ndarray], row_stat, n_boot: int, rng, pick: np.ndarray | None = None) -> np.ndarray:
    """``n_boot`` stratified-bootstrap draws of the mean over seeds of ``row_stat`` (a per-row statistic).

    Each resample draws as many seeds as there are, with replacement, and for each drawn seed (independently,
    also when a seed is drawn twice) its episodes with replacement; its statistic is the mean over the drawn
    seeds of ``row_stat`` of their resampled episodes. ``pick`` (``(n_boot, n)`` seed indices) gives the drawn
    seeds instead, so that two methods' draws can share them (a paired comparison).
    """
    n = len(seeds)
    if pick is None:
        pick = rng.integers(0, n, size=(n_boot, n))  # which seed fills each slot of each resample
    total = np.zeros(n_boot)
    for s, x in enumerate(seeds):
        rows, _ = np.nonzero(pick == s)
        if rows.size:
            boot = row_stat(x[rng.integers(0, x.size, size=(rows.size, x.size))])  # one episode resample per slot
            total += np.bincount(rows, weights=boot, minlength=n_boot)
    return total / n


def _percentile_ci(stats: np.ndarray, level: float) -> tuple[float, float]:
    alpha = (1.0 - level) / 2.0
    low, high = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(low), float(high)


def _as_seeds(per_seed_returns: list, what: str) -> list[np.ndarray]:
    seeds = [np.asarray(x, dtype=np.float64) for x in per_seed_returns]
    if not seeds or any(x.size == 0 for x in seeds):
        raise ValueError(f"{what} needs at least one seed, each with at least one episode")
    return seeds


def bootstrap_iqm(per_seed_returns: list[np.ndarray], n_boot: int = 2000, rng=None, level: float = 0.95):
    """Point estimate and percentile CI of the mean over seeds of the per-seed IQM, by a stratified bootstrap
    (``_bootstrap_draws``). Returns ``(iqm, low, high)``."""
    rng = np.random.default_rng(0) if rng is None else rng
    seeds = _as_seeds(per_seed_returns, "bootstrap_iqm")
    point = float(np.mean([envs.iqm(x) for x in seeds]))
    return (point, *_percentile_ci(_bootstrap_draws(seeds, _iqm_rows, n_boot, rng), level))


def bootstrap_difference(a: list[np.ndarray], b: list[np.ndarray], n_boot: int = 2000, rng=None, level: float = 0.95):
    """Point estimate and percentile CI of reward(a) - reward(b), the reward being the mean over seeds of each
    seed's mean test return (the tables' reward); the two methods' runs are resampled independently, each by the
    stratified bootstrap of ``_bootstrap_draws``. Returns ``(difference, low, high)``."""
    rng = np.random.default_rng(0) if rng is None else rng
    a, b = _as_seeds(a, "bootstrap_difference"), _as_seeds(b, "bootstrap_difference")
    point = float(np.mean([x.mean() for x in a]) - np.mean([x.mean() for x in b]))
    stats = _bootstrap_draws(a, _mean_rows, n_boot, rng) - _bootstrap_draws(b, _mean_rows, n_boot, rng)
    return (point, *_percentile_ci(stats, level))


def bootstrap_paired_difference(a: list[np.ndarray], b: list[np.ndarray], n_boot: int = 2000, rng=None, level=0.95):
    """Point estimate and percentile CI of the mean over seeds of mean(a[s]) - mean(b[s]), where a[s] and b[s] are
    two methods' test returns on one seed s. Each resample draws the seeds with replacement, the same seeds for both
    methods (the pairing), and within each drawn seed each method's episodes with replacement. Returns
    ``(difference, low, high)``."""
    rng = np.random.default_rng(0) if rng is None else rng
    a, b = _as_seeds(a, "bootstrap_paired_difference"), _as_seeds(b, "bootstrap_paired_difference")
    if len(a) != len(b):
        raise ValueError(f"bootstrap_paired_difference needs the same seeds of both methods, got {len(a)} and {len(b)}")
    point = float(np.mean([x.mean() - y.mean() for x, y in zip(a, b)]))
    pick = rng.integers(0, len(a), size=(n_boot, len(a)))  # the same seeds for both methods
    stats = _bootstrap_draws(a, _mean_rows, n_boot, rng, pick) - _bootstrap_draws(b, _mean_rows, n_boot, rng, pick)
    return (point, *_percentile_ci(stats, level))


def _mean(values) -> float:
    values = [float(v) for v in values if v is not None]
    return float(np.mean(values)) if values else math.nan


def _std(values) -> float:
    """Sample standard deviation (ddof 1); NaN for fewer than two values."""
    values = [float(v) for v in values if v is not None]
    return float(np.std(values, ddof=1)) if len(values) > 1 else math.nan


def seed_returns(runs: list) -> list[np.ndarray]:
    """Each run's test returns (an empty array for a run without test episodes)."""
    return [np.array([float(e["return"]) for e in r["test_episodes"]]) for r in runs]


def selection(run: dict) -> tuple[float, float, float]:
    """(best step in thousands, the E_eval mean that chose best.pt, the last E_eval mean) of one run; NaN if absent."""
    curve, best = run.get("eval_curve") or [], run.get("best_step")
    at_best = [mean for step, mean, _ in curve if step == best]
    return (
        math.nan if best is None else best / 1000,
        at_best[0] if at_best else math.nan,
        curve[-1][1] if curve else math.nan,
    )


LATE_WINDOW = 100_000  # the per-run table's late median: the evaluations of a run's last 100k steps


def late_median(run: dict, window: int = LATE_WINDOW) -> float:
    """Median E_eval mean of the evaluations in the run's last ``window`` steps (those after its last evaluation's
    step minus ``window``: 10 at the default --eval-freq of 10k); NaN without evaluations. A policy that collapsed
    after its best evaluation shows here, where best.pt hides it."""
    curve = run.get("eval_curve") or []
    if not curve:
        return math.nan
    end = curve[-1][0]
    return float(np.median([mean for step, mean, _ in curve if step > end - window]))


def method_stats(env: str, method: str, by_seed: dict, expected_seeds: list, n_boot: int, boot_seed: int, warnings: list):
    seeds = sorted(s for s in by_seed if s in expected_seeds)
    runs = [by_seed[s] for s in seeds]
    missing = [s for s in expected_seeds if s not in by_seed]
    out = {
        "method": method,
        "label": label(method),
        "seeds": seeds,
        "missing_seeds": missing,
        "n_expected": len(expected_seeds),
        "per_seed": {
            str(s): {k: r["test"].get(k) for k in ("mean", "std", "iqm", "n")}
            | {"train_time_min": r["train_time_s"] / 60, "commit": str(r.get("git_commit"))[:7]}
            | dict(zip(("best_step_k", "eval_best", "eval_last"), selection(r)), eval_late_median=late_median(r))
            for s, r in zip(seeds, runs)
        },
    }
    means = [r["test"].get("mean") for r in runs]
    out["train_time_min"] = _mean(r["train_time_s"] / 60 for r in runs)
    out["mean"], out["std"] = _mean(means), _std(means)
    out["episode_std"] = _mean(r["test"].get("std") for r in runs)
    out["iqm"] = _mean(r["test"].get("iqm") for r in runs)
    out["metrics"] = {}
    for key, _, _ in METRICS.get(env, []):
        values = [r["test"].get(key) for r in runs]
        if runs and any(v is None for v in values):
            warnings.append(f"{env}/{method}: metric {key!r} missing in {sum(v is None for v in values)} of {len(runs)} runs")
        out["metrics"][key] = _mean(values)
    episodes = seed_returns(runs)
    with_episodes = [x for x in episodes if x.size]
    if len(with_episodes) < len(episodes):
        lacking = len(episodes) - len(with_episodes)
        warnings.append(f"{env}/{method}: {lacking} run(s) without test episodes, left out of the CI")
    out["episodes"] = int(sum(x.size for x in with_episodes))
    out["by_param"] = returns_by_param(env, runs)
    picked = out["per_seed"].values()  # each run's selection(), taken once above
    out["selection"] = {k: _mean(p[k] for p in picked) for k in ("best_step_k", "eval_best", "eval_last")}
    if with_episodes:
        rng = np.random.default_rng(np.random.SeedSequence([boot_seed, *f"{env}/{method}".encode()]))
        _, out["ci_low"], out["ci_high"] = bootstrap_iqm(with_episodes, n_boot=n_boot, rng=rng)
    else:
        out["ci_low"] = out["ci_high"] = math.nan
    return out


BINS = 3  # the test return by parameter: thirds of each parameter's range


def param_bins(env: str) -> list[tuple[int, str, float, float, bool]]:
    """(parameter index, name, low, high, closed) of every bin: BINS equal parts of each parameter's range, in the
    space's order; a bin is [low, high), the last of a parameter [low, high] (closed), to hold the range's top."""
    space = envs.param_space(env)
    bins = []
    for j, (name, lo, hi) in enumerate(zip(space.names, space.low, space.high)):
        edges = np.linspace(lo, hi, BINS + 1)
        bins += [(j, name, float(edges[b]), float(edges[b + 1]), b == BINS - 1) for b in range(BINS)]
    return bins


def in_bin(value: float, low: float, high: float, closed: bool) -> bool:
    """Whether a parameter value lies in a bin of ``param_bins``."""
    return low <= value < high or (closed and value == high)


def bin_label(name: str, low: float, high: float, closed: bool) -> str:
    return f"{name} [{low:.3g}, {high:.3g}{']' if closed else ')'}"


def returns_by_param(env: str, runs: list) -> list[float]:
    """Per bin of ``param_bins``: the mean over seeds of each seed's mean return of its test episodes whose psi
    falls in the bin. E_test is one fixed set of environments, so every method and seed is scored on the same
    episodes of each bin."""
    out = []
    for j, _, lo, hi, closed in param_bins(env):
        per_seed = [[float(e["return"]) for e in r["test_episodes"] if in_bin(e["params"][j], lo, hi, closed)] for r in runs]
        out.append(_mean(np.mean(x) for x in per_seed if x))
    return out


def paper_best(env: str, methods) -> str | None:
    """The method with the highest reward in the paper's table, among ``methods``: the paper's headline."""
    return max((m for m in methods if m in PAPER.get(env, {})), key=lambda m: PAPER[env][m][1], default=None)


def ordering(low: float, high: float, paper: float | None) -> str:
    """How our CI of a difference of rewards meets the paper's difference: "holds" (our CI excludes 0, on the
    paper's side), "reversed" (excludes 0, on the other side) or "within noise" (our CI holds 0)."""
    if low <= 0.0 <= high:
        return "within noise"
    if paper is None or paper == 0:
        return "ours higher" if low > 0 else "ours lower"
    return "holds" if (low > 0) == (paper > 0) else "reversed"


def comparisons(env: str, methods: list, found: dict, seeds: list, n_boot: int, boot_seed: int) -> dict:
    """``{reference: {method: {diff, low, high, paper, ordering, paper_in_ci}}}``: every method's reward minus the
    reference's, with a bootstrap CI, against the paper's difference; references: the paper's best method and its
    variants (the paper's claim is about the method, whichever option it ran with), Vanilla and Random (domain
    randomisation, the method a curriculum has to beat), where they were run."""
    returns = {}
    for m in methods:
        runs = [found[m][s] for s in seeds if s in found.get(m, {})]
        returns[m] = [x for x in seed_returns(runs) if x.size]
    paper = PAPER.get(env, {})
    best = paper_best(env, methods)
    variants = [m for m in methods if best is not None and m != best and base_method(m) == best]  # Reparam (normalized)
    wanted = (best, *variants, "vanilla", "random")
    references = [r for r in dict.fromkeys(wanted) if r in methods and returns[r]]
    out = {}
    for ref in references:
        out[ref] = {}
        for m in methods:
            if m == ref or not returns[m]:
                continue
            rng = np.random.default_rng(np.random.SeedSequence([boot_seed, *f"{env}/{m}-{ref}".encode()]))
            diff, low, high = bootstrap_difference(returns[m], returns[ref], n_boot=n_boot, rng=rng)
            m0, ref0 = base_method(m), base_method(ref)
            theirs = paper[m0][1] - paper[ref0][1] if m0 in paper and ref0 in paper and m0 != ref0 else None
            out[ref][m] = {
                "diff": diff,
                "low": low,
                "high": high,
                "paper": theirs,
                "ordering": ordering(low, high, theirs),
                "paper_in_ci": None if theirs is None else bool(low <= theirs <= high),
            }
    return out


def paired_comparison(env: str, m: str, ref: str, found: dict, seeds: list, n_boot: int, boot_seed: int, tag: str):
    """``{seeds, diff, low, high, wins}`` of method ``m`` against ``ref`` on the seeds where both have test episodes,
    by ``bootstrap_paired_difference`` (the generator keyed by both names and ``tag``); wins: the seeds on which
    ``m``'s mean test return is the higher. None with fewer than three such seeds."""
    both = [s for s in seeds if all(s in found.get(k, {}) and found[k][s]["test_episodes"] for k in (m, ref))]
    if len(both) < 3:
        return None
    a, b = (seed_returns([found[k][s] for s in both]) for k in (m, ref))
    rng = np.random.default_rng(np.random.SeedSequence([boot_seed, *f"{env}/{m}-{ref}/{tag}".encode()]))
    diff, low, high = bootstrap_paired_difference(a, b, n_boot=n_boot, rng=rng)
    wins = int(sum(x.mean() > y.mean() for x, y in zip(a, b)))
    return {"seeds": both, "diff": diff, "low": low, "high": high, "wins": wins}


# variants only a curriculum has (a bound rule): Vanilla and Random have no bound to move
CURRICULUM_VARIANTS = ("normalized", "pull")


def matching_reference(method: str, ref: str) -> str:
    """``ref`` with the variants of ``method`` that every method can take (``reparam-m+normalized+box+unitpsi``,
    ``vanilla`` -> ``vanilla+box+unitpsi``), so that a paired difference is the curriculum's and not an option's."""
    return "+".join([ref, *(v for v in method.split("+")[1:] if v not in CURRICULUM_VARIANTS)])


def paired_comparisons(env: str, methods: list, found: dict, seeds: list, n_boot: int, boot_seed: int) -> dict:
    """``{reference: {method: {seeds, diff, low, high, wins}}}``: every method against Vanilla and Random with the
    same options (``matching_reference``; none where the report lacks it; its name under ``reference`` where it has
    options) on the seeds both ran (at least three), by ``paired_comparison``."""
    out = {}
    for ref in ("vanilla", "random"):
        if not any(base_method(m) == ref for m in methods):
            continue
        out[ref] = {}
        for m in methods:
            r = matching_reference(m, ref)
            c = None if r == m or r not in methods else paired_comparison(env, m, r, found, seeds, n_boot, boot_seed, "paired")
            if c is not None:
                out[ref][m] = c if r == ref else {"reference": r, **c}
    return out


def parent_method(method: str) -> str | None:
    """The method a variant varies by its last option (``reparam-m+normalized`` -> ``reparam-m``); None for a base."""
    return method.rsplit("+", 1)[0] if "+" in method else None


def nearest_parent(method: str, methods) -> str | None:
    """The method in ``methods`` that ``method`` varies by the fewest last options (``reparam-m+normalized+box+unitpsi``
    -> ``reparam-m+normalized+box``, else ``reparam-m+normalized``, else ``reparam-m``); None if there is none."""
    parent = parent_method(method)
    while parent is not None and parent not in methods:
        parent = parent_method(parent)
    return parent


def variant_comparisons(env: str, methods: list, found: dict, seeds: list, n_boot: int, boot_seed: int) -> dict:
    """``{variant: {parent, seeds, diff, low, high, wins}}``: each variant against the method it varies
    (``nearest_parent``) on the seeds both ran (at least three), by ``paired_comparison``."""
    out = {}
    for m in methods:
        parent = nearest_parent(m, methods)
        c = None if parent is None else paired_comparison(env, m, parent, found, seeds, n_boot, boot_seed, "variant")
        if c is not None:
            out[m] = {"parent": parent, **c}
    return out


def curve_stats(curves: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per step (union over seeds): mean, SEM (ddof 1; 0 with one seed) and number of seeds, of ``{step: value}``."""
    steps = np.array(sorted(set().union(*curves))) if curves else np.array([])
    mean, sem, count = np.zeros(len(steps)), np.zeros(len(steps)), np.zeros(len(steps), dtype=int)
    for i, step in enumerate(steps):
        v = np.array([c[step] for c in curves if step in c and math.isfinite(c[step])])
        count[i] = v.size
        mean[i] = v.mean() if v.size else math.nan
        sem[i] = v.std(ddof=1) / math.sqrt(v.size) if v.size > 1 else 0.0
    return steps, mean, sem, count


def build(grid, envs_wanted, methods_wanted, seeds_wanted, n_boot: int, boot_seed: int, warnings: list, outside: list):
    """The report's summary per env; ``warnings`` about what it covers, ``outside`` naming the runs it leaves out
    (printed, not written: a run landing outside --methods or --seeds must not make a committed report stale)."""
    summary = {}
    for env in envs_wanted or sorted(grid):
        found = grid.get(env, {})
        if not found:
            warnings.append(f"{env}: no results found")
            continue
        if methods_wanted:
            others = sorted(m for m in found if m not in methods_wanted)
            if others:
                outside.append(f"{env}: ignored the runs of methods outside --methods: {', '.join(others)}")
        methods = method_order(env, methods_wanted or found)
        seeds = sorted(seeds_wanted) if seeds_wanted else sorted(set().union(*(found[m] for m in methods if m in found)))
        if seeds_wanted:
            others = sorted({s for m in methods for s in found.get(m, {}) if s not in seeds_wanted})
            if others:
                outside.append(f"{env}: ignored the runs of seeds outside --seeds: {others}")
        rows = [method_stats(env, m, found.get(m, {}), seeds, n_boot, boot_seed, warnings) for m in methods]
        for row in rows:
            if row["missing_seeds"]:
                warnings.append(
                    f"{env}/{row['method']}: {len(row['seeds'])}/{len(seeds)} seeds, missing seed(s) {row['missing_seeds']}"
                )
        used = [found[m][s] for m in methods for s in seeds if s in found.get(m, {})]
        test_n = sorted({r["test"].get("n", len(r["test_episodes"])) for r in used})
        if len(test_n) > 1:
            warnings.append(f"{env}: runs tested on different numbers of E_test episodes {test_n}: not comparable")
        steps = sorted({r["args"].get("total_timesteps") for r in used if isinstance(r.get("args"), dict)}, key=str)
        if len(steps) > 1:
            warnings.append(f"{env}: runs trained for different --total-timesteps {steps}")
        commits: dict[str, list[str]] = {}  # the git commit each run's results.json was written on -> its runs
        for m in methods:
            for seed in seeds:
                r = found.get(m, {}).get(seed)
                if r is not None:
                    dirty = " (uncommitted changes)" if r.get("git_dirty") else ""
                    commits.setdefault(f"{str(r.get('git_commit'))[:7]}{dirty}", []).append(f"{label(m)} {seed}")
        if any("uncommitted" in c for c in commits):
            warnings.append(f"{env}: some runs were made with uncommitted changes (see the commits line)")
        summary[env] = {"methods": methods, "seeds": seeds, "test_episodes": test_n, "total_timesteps": steps, "rows": rows}
        summary[env]["commits"] = commits
        summary[env]["comparisons"] = comparisons(env, methods, found, seeds, n_boot, boot_seed)
        summary[env]["paired"] = paired_comparisons(env, methods, found, seeds, n_boot, boot_seed)
        variants = variant_comparisons(env, methods, found, seeds, n_boot, boot_seed)
        if variants:  # only where a report holds a variant beside its method (older reports stay as they were)
            summary[env]["variants"] = variants
    return summary


# -- tables -----------------------------------------------------------------------------------------------------
def fmt(value, spec: str = "{:.1f}") -> str:
    return "n/a" if value is None or not math.isfinite(value) else spec.format(value)


def pm(mean, std, spec: str = "{:.1f}") -> str:
    if mean is None or not math.isfinite(mean):
        return "n/a"
    return spec.format(mean) + (f" ± {spec.format(std)}" if std is not None and math.isfinite(std) else "")


def signed(value: float) -> str:
    """A difference to the unit with its sign; one that rounds to zero is "0" (not "-0")."""
    text = f"{value:+.0f}"
    return "0" if text in ("+0", "-0") else text


def first_ablation(env: str, s: dict) -> int | None:
    """Index of the first ablation among the rows (one table row per method), where the "ablations" line goes."""
    return next((i for i, row in enumerate(s["rows"]) if base_method(row["method"]) in ABLATIONS.get(env, ())), None)


def row_label(row: dict) -> str:
    if not row["seeds"]:
        return f"{row['label']} (no runs, 0/{row['n_expected']} seeds)"
    if row["missing_seeds"]:
        return f"{row['label']} ({len(row['seeds'])}/{row['n_expected']} seeds)"
    return row["label"]


def episodes_note(s: dict) -> str:
    n = s["test_episodes"]
    text = f"{'/'.join(map(str, n))} E_test episodes per seed"
    return text + (f" (the paper: {PAPER_TEST_EPISODES}; not comparable to its numbers)" if n != [PAPER_TEST_EPISODES] else "")


def main_table(env: str, s: dict):
    """(caption, header, rows, index of the first ablation row or None) of tables 1-2."""
    caption = (
        f"{ENV_TITLES.get(env, env)}: test performance of each seed's best checkpoint (highest mean E_eval return), "
        f"{episodes_note(s)}, seeds {', '.join(map(str, s['seeds']))}. Training time: wall clock of training (without "
        "the final test), minutes, mean over seeds. Reward: mean over seeds of each seed's mean test return ± standard "
        "deviation over seeds (ddof 1). Episode std: mean over seeds of each seed's standard deviation over test "
        "episodes (the paper's ± convention). Metrics: mean over seeds of each seed's test aggregate. A row marked "
        "(k/n seeds) averages only the k seeds found."
    )
    header = ["method", "training time (min)", "reward (mean ± std over seeds)", "episode std"]
    header += [title for _, title, _ in METRICS.get(env, [])]
    rows = []
    for row in s["rows"]:
        cells = [row_label(row), fmt(row["train_time_min"], "{:.2f}"), pm(row["mean"], row["std"]), fmt(row["episode_std"])]
        cells += [fmt(row["metrics"].get(key), spec) for key, _, spec in METRICS.get(env, [])]
        rows.append(cells)
    return caption, header, rows, first_ablation(env, s)


def per_seed_table(env: str, s: dict):
    caption = (
        f"{ENV_TITLES.get(env, env)}: per-seed test returns, {episodes_note(s)}. Each cell: mean ± standard deviation "
        "over that seed's test episodes; (IQM): interquartile mean of the same episodes. Average: mean over seeds of "
        "the means ± mean over seeds of the standard deviations (the paper's convention), and the mean of the IQMs. "
        "'—': seed missing."
    )
    header = ["method", *(f"seed {seed}" for seed in s["seeds"]), "average"]
    rows = []
    for row in s["rows"]:
        by_seed = row["per_seed"]
        cells = [pm(by_seed[str(x)]["mean"], by_seed[str(x)]["std"]) if str(x) in by_seed else "—" for x in s["seeds"]]
        iqms = [fmt(by_seed[str(x)]["iqm"]) if str(x) in by_seed else "—" for x in s["seeds"]]
        rows.append([row_label(row), *cells, pm(row["mean"], row["episode_std"])])
        rows.append(["(IQM)", *iqms, fmt(row["iqm"])])
    return caption, header, rows, None


def ci_table(env: str, s: dict, n_boot: int, boot_seed: int):
    caption = (
        f"{ENV_TITLES.get(env, env)}: IQM of the test returns (mean over seeds of each seed's IQM, the per-seed table's "
        f"average) with a 95% stratified-bootstrap confidence interval: {n_boot} resamples (generator seed {boot_seed}), "
        "each drawing the seeds with replacement and then, within each drawn seed, its episodes with replacement; "
        "percentile interval. It covers seed-to-seed and episode-to-episode variation: methods whose intervals "
        "overlap are not clearly different."
    )
    header = ["method", "seeds", "episodes", "IQM", "95% CI"]
    rows = []
    for row in s["rows"]:
        ci = f"[{fmt(row['ci_low'])}, {fmt(row['ci_high'])}]" if math.isfinite(row["ci_low"]) else "n/a"
        rows.append([row_label(row), str(len(row["seeds"])), str(row["episodes"]), fmt(row["iqm"]), ci])
    return caption, header, rows, None


def by_param_table(env: str, s: dict):
    space = envs.param_space(env)
    ranges = ", ".join(f"{n} [{lo:g}, {hi:g}]" for n, lo, hi in zip(space.names, space.low, space.high))
    caption = (
        f"{ENV_TITLES.get(env, env)}: test return by parameter. Each parameter's range is cut into {BINS} equal parts; "
        "a cell is the mean over seeds of each seed's mean return of the test episodes whose parameter lies in that "
        f"part, whatever the other parameters. Ranges: {ranges}. E_test is one fixed set of environments, so each "
        f"column holds the same episodes for every method. {episodes_note(s)}."
    )
    header = ["method", *(bin_label(n, lo, hi, closed) for _, n, lo, hi, closed in param_bins(env))]
    rows = []
    for row in s["rows"]:
        rows.append([row_label(row), *(fmt(v) for v in row["by_param"])])
    return caption, header, rows, first_ablation(env, s)


def selection_table(env: str, s: dict):
    """How best.pt was chosen: its step, its E_eval score beside its test, and the last evaluation's score."""
    caption = (
        f"{ENV_TITLES.get(env, env)}: the choice of best.pt, means over seeds. The protocol keeps the weights with the "
        "highest mean return on the E_eval episodes, evaluated every --eval-freq steps; that maximum over many "
        "noisy evaluations overstates the weights' return, and the test on E_test measures it afresh (gap: E_eval "
        "of best.pt minus its test). Last E_eval: the final weights' score on the same E_eval episodes, which the "
        f"protocol does not test. {episodes_note(s)}."
    )
    header = ["method", "best step (k)", "E_eval of best.pt", "test of best.pt", "gap", "last E_eval"]
    rows = []
    for row in s["rows"]:
        sel = row["selection"]
        cells = [fmt(sel["best_step_k"], "{:.0f}"), fmt(sel["eval_best"]), fmt(row["mean"])]
        rows.append([row_label(row), *cells, fmt(sel["eval_best"] - row["mean"], "{:+.1f}"), fmt(sel["eval_last"])])
    return caption, header, rows, first_ablation(env, s)


def runs_table(env: str, s: dict):
    """One row per run: how its best.pt was chosen, what it did late in training, and its test."""
    caption = (
        f"{ENV_TITLES.get(env, env)}: every run. Best step and E_eval of best.pt: the evaluation that chose the weights "
        f"the protocol tests; late median: the median E_eval mean over the run's last {LATE_WINDOW // 1000}k steps "
        "(10 evaluations at the default --eval-freq), far below the best where the policy fell apart after it, which "
        f"best.pt hides; test: best.pt on E_test, mean ± standard deviation over episodes. {episodes_note(s)}."
    )
    header = ["method", "seed", "commit", "best step (k)", "E_eval of best.pt", "late median E_eval", "test of best.pt"]
    rows = []
    for row in s["rows"]:
        for seed in row["seeds"]:
            r = row["per_seed"][str(seed)]
            cells = [r["commit"], fmt(r["best_step_k"], "{:.0f}"), fmt(r["eval_best"]), fmt(r["eval_late_median"])]
            rows.append([row["label"], str(seed), *cells, pm(r["mean"], r["std"])])
    return caption, header, rows, None


METRICS_NOTE = {  # how our metric columns relate to the paper's (docs/envs.md defines ours)
    "walker": "The walker's last column is our walking steps beside the paper's 'steps covered'; our metrics are defined "
    "in docs/envs.md.",
    "carracing": "Our metrics are defined in docs/envs.md.",
}


def paper_table(env: str, s: dict):
    """Ours beside the paper's tables 1-2: each cell "ours / paper", the paper's ± convention for the reward."""
    unit = PAPER_TIME_UNIT[env]
    caption = (
        f"{ENV_TITLES.get(env, env)}: this repository's runs beside the paper's table {'1' if env == 'carracing' else '2'} "
        f"(ours / paper). Reward: mean over seeds of each seed's mean test return ± mean over seeds of its standard "
        f"deviation over the test episodes, the paper's convention (our std over seeds is in the main table). IQM: mean "
        f"over seeds of each seed's IQM, with our 95% bootstrap CI; the paper's from its per-seed table. Training time "
        f"in {unit}, on different hardware: ours is the wall clock of training, without the final test, on 2-vCPU VMs "
        f"whose speed differs (docs/performance.md). {METRICS_NOTE[env]} {episodes_note(s)}."
    )
    header = ["method", "reward", "IQM [95% CI]", *(title for _, title, _ in METRICS[env]), f"training time ({unit})"]
    rows = []
    for row in s["rows"]:
        paper = PAPER[env].get(base_method(row["method"]))
        ours_time = row["train_time_min"] / (60 if unit == "h" else 1)
        ci = f" [{fmt(row['ci_low'], '{:.0f}')}, {fmt(row['ci_high'], '{:.0f}')}]" if math.isfinite(row["ci_low"]) else ""
        both = lambda ours, theirs, spec: f"{ours} / {'n/a' if theirs is None else spec.format(theirs)}"  # noqa: E731
        cells = [
            row_label(row),
            both(pm(row["mean"], row["episode_std"], "{:.0f}"), paper and f"{paper[1]} ± {paper[2]}", "{}"),
            both(fmt(row["iqm"], "{:.0f}") + ci, paper and paper[3], "{}"),
        ]
        for k, (key, _, spec) in enumerate(METRICS[env]):
            cells.append(both(fmt(row["metrics"].get(key), spec), paper and paper[4 + k], spec))
        cells.append(both(fmt(ours_time, "{:.2f}"), paper and paper[0], "{:.2f}"))
        rows.append(cells)
    return caption, header, rows, first_ablation(env, s)


def orderings_table(env: str, s: dict, n_boot: int, boot_seed: int):
    """The paper's orderings against ours: each method's reward minus each reference's (``comparisons``)."""
    refs = list(s["comparisons"])
    caption = (
        f"{ENV_TITLES.get(env, env)}: which of the paper's orderings hold here. Δ: the row's reward minus the "
        "reference's (reward: the mean over seeds of each seed's mean test return, as in the tables) with a 95% "
        f"bootstrap CI ({n_boot} resamples, generator seed {boot_seed}; each method's seeds, then the episodes within "
        "each seed, resampled independently); paper: the same difference in the paper's table. Ordering: holds, our "
        "CI excludes 0 on the paper's side; reversed, it excludes 0 on the other side; within noise, it holds 0. "
        "Paper in CI: whether the paper's difference lies inside our CI (no: ours differs from the paper's by more "
        "than our noise; the paper gives no interval of its own). With few seeds the seed resampling is coarse, so "
        f"the intervals are rough. References: {', '.join(label(r) for r in refs) or 'none found'}. {episodes_note(s)}."
    )
    header = ["method"]
    for ref in refs:
        header += [f"Δ vs {label(ref)} [95% CI]", "paper", "ordering", "paper in CI"]
    rows = []
    for row in s["rows"]:
        cells = [row_label(row)]
        for ref in refs:
            c = s["comparisons"][ref].get(row["method"])
            if c is None:
                cells += ["—"] * 4
                continue
            cells += [
                f"{signed(c['diff'])} [{signed(c['low'])}, {signed(c['high'])}]",
                "n/a" if c["paper"] is None else signed(c["paper"]),
                c["ordering"],
                {None: "n/a", True: "yes", False: "no"}[c["paper_in_ci"]],
            ]
        rows.append(cells)
    return caption, header, rows, first_ablation(env, s)


def paired_table(env: str, s: dict, n_boot: int, boot_seed: int):
    """Each method against Vanilla and Random seed by seed, on the seeds both ran."""
    refs = list(s["paired"])
    caption = (
        f"{ENV_TITLES.get(env, env)}: each method against {' and '.join(label(r) for r in refs) or 'no reference'} "
        "on the same seeds. Δ: the mean over the seeds both ran (at least three) of the per-seed difference of mean "
        "test returns, "
        f"with a 95% paired bootstrap CI ({n_boot} resamples, generator seed {boot_seed}; the seeds resampled "
        "together for both methods, then the episodes within each seed). Ahead: on how many of those seeds the "
        "row's mean test return is the higher. With five to ten seeds the interval is rough; a CI that holds 0 "
        f"does not separate the two. {episodes_note(s)}."
    )
    matched = sorted({c["reference"] for cs in s["paired"].values() for c in cs.values() if "reference" in c})
    if matched:
        caption += (
            " A row with options every method can take is paired with the reference that has the same options ("
            + ", ".join(label(r) for r in matched)
            + "), so that Δ is the curriculum's and not an option's."
        )
    header = ["method"]
    for ref in refs:
        header += [f"Δ vs {label(ref)}, same seeds [95% CI]", "ahead"]
    rows = []
    for row in s["rows"]:
        cells = [row_label(row)]
        for ref in refs:
            c = s["paired"][ref].get(row["method"])
            if c is None:
                cells += ["—", "—"]
                continue
            cells += [f"{signed(c['diff'])} [{signed(c['low'])}, {signed(c['high'])}]", f"{c['wins']}/{len(c['seeds'])}"]
        rows.append(cells)
    return caption, header, rows, first_ablation(env, s)


def variants_table(env: str, s: dict, n_boot: int, boot_seed: int):
    """Each variant against the method it varies, seed by seed, on the seeds both ran."""
    caption = (
        f"{ENV_TITLES.get(env, env)}: each variant against the method it varies by one option, on the same seeds. "
        "Δ: the mean over the seeds both ran (at least three) of the per-seed difference of mean test returns "
        f"(variant minus method), with a 95% paired bootstrap CI ({n_boot} resamples, generator seed {boot_seed}; the "
        "seeds resampled together for both, then the episodes within each seed). Ahead: on how many of those seeds "
        f"the variant's mean test return is the higher. A CI that holds 0 does not separate the two. {episodes_note(s)}."
    )
    if any(parent_method(m) != c["parent"] for m, c in s["variants"].items()):
        caption += " Where the method it varies by one option is not in the report: the nearest one, by its last options."
    header = ["variant", "against", "seeds", "Δ, same seeds [95% CI]", "ahead"]
    rows = []
    for m, c in s["variants"].items():
        seeds = ", ".join(map(str, c["seeds"]))
        diff = f"{signed(c['diff'])} [{signed(c['low'])}, {signed(c['high'])}]"
        rows.append([label(m), label(c["parent"]), seeds, diff, f"{c['wins']}/{len(c['seeds'])}"])
    return caption, header, rows, None


def markdown(caption: str, header: list, rows: list, first_ablation) -> str:
    lines = [f"*{caption}*", "", "| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    for i, cells in enumerate(rows):
        if i == first_ablation:
            lines.append("| *ablations* |" + " |" * (len(header) - 1))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _tex(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#")):
        text = text.replace(a, b)
    return text.replace("±", r"$\pm$").replace("—", "--")


def latex(caption: str, header: list, rows: list, first_ablation, table_label: str) -> str:
    cols = "|" + "|".join("c" * len(header)) + "|"
    lines = [r"\begin{table*}[h!]", rf"\caption{{{_tex(caption)}}}", rf"\label{{{table_label}}}", r"\begin{center}"]
    lines += [rf"\begin{{tabular}}{{{cols}}}", r"\hline", " & ".join(rf"\textbf{{{_tex(h)}}}" for h in header) + r" \\"]
    lines.append(r"\hline")
    for i, cells in enumerate(rows):
        if i == first_ablation:
            lines += [rf"\multicolumn{{{len(header)}}}{{|c|}}{{Ablations}} \\", r"\hline"]
        lines += [" & ".join(_tex(c) for c in cells) + r" \\", r"\hline"]
    lines += [r"\end{tabular}", r"\end{center}", r"\end{table*}"]
    return "\n".join(lines) + "\n"


# -- figures ----------------------------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


SMOOTH = 5  # evaluations in the moving average of the overlay panel (5 x 10k steps)


def _moving_average(y: np.ndarray, k: int) -> np.ndarray:
    """Trailing mean over the last k points (fewer at the start), so a curve is never shifted ahead of its data."""
    c = np.cumsum(np.insert(y, 0, 0.0))
    lo = np.maximum(np.arange(y.size) + 1 - k, 0)  # window [lo, i] of point i
    return (c[1:] - c[lo]) / (np.arange(y.size) + 1 - lo)


def line_styles(methods: list) -> dict:
    """``{method: (colour index, line style)}`` of the curves: a variant after the method it varies
    (``nearest_parent``) takes that method's colour, each variant of one colour its own dash; every other method the next
    colour, solid (so a report without variants keeps the colours it had)."""
    style, k, shared = {}, 0, {}
    for m in methods:
        parent = nearest_parent(m, style)
        if parent is not None:
            colour = style[parent][0]
            shared[colour] = shared.get(colour, 0) + 1
            style[m] = (colour, ("--", ":", "-.")[(shared[colour] - 1) % 3])
        else:
            style[m], k = (k, "-"), k + 1
    return style


def plot_eval_curves(env: str, s: dict, grid: dict, path: Path) -> None:
    """Top: every method's mean over seeds, smoothed (the paper's figure 4). Below: one panel per method with the
    unsmoothed mean ± 1 SEM over seeds and each seed thin (its appendix figures), on a shared y axis."""
    plt = _pyplot()
    rows = [r for r in s["rows"] if r["seeds"]]
    cols = min(5, max(1, len(rows)))
    grid_rows = math.ceil(len(rows) / cols)
    fig = plt.figure(figsize=(max(3.2 * cols, 9.0), 4.2 + 2.4 * grid_rows), layout="constrained")  # 9 in: the title
    spec = fig.add_gridspec(1 + grid_rows, cols, height_ratios=[1.8] + [1.0] * grid_rows)
    top = fig.add_subplot(spec[0, :])
    colors = plt.get_cmap("tab10")
    style = line_styles([r["method"] for r in rows])
    panels = []
    for i, row in enumerate(rows):
        curves = [{int(st): float(m) for st, m, _ in grid[env][row["method"]][seed]["eval_curve"]} for seed in row["seeds"]]
        steps, mean, sem, _ = curve_stats([c for c in curves if c])
        if steps.size == 0:
            continue
        color, line = colors(style[row["method"]][0] % 10), style[row["method"]][1]
        top.plot(steps, _moving_average(mean, SMOOTH), color=color, linestyle=line, label=row_label(row), linewidth=1.4)
        ax = fig.add_subplot(spec[1 + i // cols, i % cols], sharey=panels[0] if panels else None)
        panels.append(ax)
        for c in curves:
            ax.plot(list(c), list(c.values()), color=color, linewidth=0.4, alpha=0.45)
        ax.plot(steps, mean, color=color, linewidth=1.2)
        ax.fill_between(steps, mean - sem, mean + sem, color=color, alpha=0.25, linewidth=0)
        ax.set_title(row_label(row), fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if i // cols == grid_rows - 1:
            ax.set_xlabel("training steps", fontsize=8)
    top.set_xlabel("training steps")
    top.set_ylabel("mean E_eval return")
    top.set_title(f"mean over seeds, trailing average of {SMOOTH} evaluations ({SMOOTH * 10}k steps)", fontsize=10)
    top.grid(alpha=0.3)
    top.legend(fontsize=8, ncol=2)
    title = "evaluation during training; panels: mean ± 1 SEM over seeds (unsmoothed), each seed thin"
    fig.suptitle(f"{ENV_TITLES.get(env, env)}: {title}", fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def curriculum_keys(env: str, s: dict, grid: dict) -> dict:
    """``{method: [prefix, ...]}`` of the curriculum keys that the method's runs log for the env's parameters."""
    names = envs.param_space(env).names
    out = {}
    for row in s["rows"]:
        if base_method(row["method"]) in NO_CURRICULUM:
            continue
        keys = set()
        for seed in row["seeds"]:
            for _, summary in grid[env][row["method"]][seed]["curriculum_curve"]:
                keys.update(summary)
        prefixes = [p for p in CURVE_PREFIXES if any(f"{p}{n}" in keys for n in names)]
        if prefixes:
            out[row["method"]] = prefixes
    return out


def plot_curriculum(env: str, s: dict, grid: dict, path: Path) -> bool:
    """Rows: methods with a curriculum; columns: parameters, in their units (left) and as a fraction of their range
    (right). Bounds: each seed thin, the mean over seeds thick. SPRL's mean and ALP-GMM's drawn psi: the mean over
    seeds, shaded ± the distribution's own spread (mean over seeds)."""
    space = envs.param_space(env)
    keys = curriculum_keys(env, s, grid)
    if not keys:
        return False
    plt = _pyplot()
    rows = [r for r in s["rows"] if r["method"] in keys]
    size = (max(3.6 * space.dim, 10.8), 2.3 * len(rows) + 0.5)  # 10.8 in: the title
    fig, axes = plt.subplots(len(rows), space.dim, figsize=size, squeeze=False, layout="constrained")
    for i, row in enumerate(rows):
        runs = [grid[env][row["method"]][seed]["curriculum_curve"] for seed in row["seeds"]]
        for j, name in enumerate(space.names):
            ax = axes[i][j]
            for prefix in keys[row["method"]]:
                key = f"{prefix}{name}"
                curves = [{int(st): float(v[key]) for st, v in run if key in v} for run in runs]
                steps, mean, sem, _ = curve_stats([c for c in curves if c])
                if steps.size == 0:
                    continue
                (line,) = ax.plot(steps, mean, label=prefix.rstrip("_"), linewidth=1.6)
                if prefix in SPREAD:
                    spread = f"{SPREAD[prefix]}{name}"
                    sig = [{int(st): float(v[spread]) for st, v in run if spread in v} for run in runs]
                    s_steps, s_mean, _, _ = curve_stats([c for c in sig if c])
                    if s_steps.size == len(steps) and np.array_equal(s_steps, steps):
                        ax.fill_between(steps, mean - s_mean, mean + s_mean, color=line.get_color(), alpha=0.2, linewidth=0)
                elif len(curves) > 1:
                    for c in curves:
                        ax.plot(list(c), list(c.values()), color=line.get_color(), linewidth=0.5, alpha=0.5)
            lo, hi = float(space.low[j]), float(space.high[j])
            ax.axhline(lo, color="grey", linestyle="--", linewidth=0.8)
            ax.axhline(hi, color="grey", linestyle="--", linewidth=0.8)
            frac = ax.secondary_yaxis(
                "right", functions=(lambda v, lo=lo, hi=hi: (v - lo) / (hi - lo), lambda u, lo=lo, hi=hi: lo + u * (hi - lo))
            )
            frac.tick_params(labelsize=6)
            ax.set_title(f"{row_label(row)}: {name}", fontsize=9)
            ax.tick_params(labelsize=7)
            if i == len(rows) - 1:
                ax.set_xlabel("training steps", fontsize=8)
            if len(keys[row["method"]]) > 1:
                ax.legend(fontsize=7)
    title = "curriculum over training\nbounds: each seed thin, mean over seeds thick; SPRL, ALP-GMM: mean ± the distribution's"
    title += " spread; dashed: the range; right axis: fraction of the range"
    fig.suptitle(f"{ENV_TITLES.get(env, env)}: {title}", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_ci(env: str, s: dict, path: Path) -> None:
    plt = _pyplot()
    rows = [r for r in s["rows"] if math.isfinite(r["ci_low"])]
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(rows) + 1.2))
    for i, row in enumerate(rows):
        ax.plot([row["ci_low"], row["ci_high"]], [i, i], color="tab:blue", linewidth=6, alpha=0.5, solid_capstyle="butt")
        ax.plot([row["iqm"]], [i], "k|", markersize=14)
    ax.set_yticks(range(len(rows)), [row_label(r) for r in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("IQM of test returns (95% stratified-bootstrap CI)")
    ax.set_title(ENV_TITLES.get(env, env))
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# -- main -------------------------------------------------------------------------------------------------------
def _jsonable(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    return value


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs_dir", nargs="+", help="directories searched recursively for results.json files")
    parser.add_argument("--out", required=True, help="output directory of the tables and figures")
    parser.add_argument("--env", default=None, help=f"{', '.join(ENVS)} or both (default: every env found)")
    parser.add_argument("--methods", default=None, help="expected methods (comma list or all): missing ones are flagged")
    parser.add_argument("--seeds", default=None, help="expected seeds, e.g. 1-5 or 1,2,3: missing ones are flagged")
    parser.add_argument("--bootstrap", type=int, default=2000, help="bootstrap resamples of the IQM CI (default 2000)")
    parser.add_argument("--bootstrap-seed", type=int, default=0, help="generator seed of the bootstrap (default 0)")
    parser.add_argument("--no-figures", action="store_true", help="tables only")
    parser.add_argument("--readme", default=None, help="also write the tables into this file's report blocks")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 where --out or --readme is stale")
    args = parser.parse_args(argv)
    try:
        envs_wanted = parse_envs(args.env) if args.env else None
        methods = parse_report_methods(args.methods) if args.methods else None
        seeds = parse_seeds(args.seeds) if args.seeds else None
        if args.bootstrap < 1:
            raise UsageError(f"--bootstrap must be >= 1, got {args.bootstrap}")
        for d in args.runs_dir:
            if not Path(d).is_dir():
                raise UsageError(f"RUNS_DIR {d} is not a directory")
        if args.readme and not Path(args.readme).is_file():
            raise UsageError(f"--readme {args.readme} is not a file")
        if args.check and not Path(args.out).is_dir():
            raise UsageError(f"--check: --out {args.out} is not a directory (nothing to check)")
    except UsageError as e:
        parser.error(str(e))
    return args, envs_wanted, methods, seeds


def generate(args, out: Path, envs_wanted, methods, seeds) -> int:
    """Every table and figure of the report, written to ``out``; 1 when no results.json is usable."""
    warnings: list[str] = []
    outside: list[str] = []
    grid = load_runs([Path(d) for d in args.runs_dir], warnings)
    summary = build(grid, envs_wanted, methods, seeds, args.bootstrap, args.bootstrap_seed, warnings, outside)
    for w in outside + warnings:
        print(f"report: warning: {w}", file=sys.stderr)
    if not summary:
        print(f"report: error: no usable results.json below {' '.join(args.runs_dir)}", file=sys.stderr)
        return 1

    doc = [f"# Results ({' '.join(args.runs_dir)})", ""]
    if warnings:
        doc += ["**Warnings** (incomplete or mixed grids are marked in the tables, never averaged silently):", ""]
        doc += [f"- {w}" for w in warnings] + [""]
    for env, s in summary.items():
        title = ENV_TITLES.get(env, env)
        doc += [f"## {title}", ""]
        doc += ["Commits the runs' results.json were written on (a resumed run's: where it finished): "]
        doc[-1] += "; ".join(f"`{c}`: {', '.join(runs)}" for c, runs in s["commits"].items()) + "."
        doc += [""]
        tables = {
            f"paper_{env}": paper_table(env, s),
            f"table_{env}": main_table(env, s),
            f"per_seed_{env}": per_seed_table(env, s),
            f"iqm_ci_{env}": ci_table(env, s, args.bootstrap, args.bootstrap_seed),
            f"by_param_{env}": by_param_table(env, s),
            f"orderings_{env}": orderings_table(env, s, args.bootstrap, args.bootstrap_seed),
            f"paired_{env}": paired_table(env, s, args.bootstrap, args.bootstrap_seed),
            f"selection_{env}": selection_table(env, s),
            f"runs_{env}": runs_table(env, s),
        }
        if s.get("variants"):
            tables[f"variants_{env}"] = variants_table(env, s, args.bootstrap, args.bootstrap_seed)
        for name, (caption, header, rows, first_ablation) in tables.items():
            md = markdown(caption, header, rows, first_ablation)
            (out / f"{name}.md").write_text(md)
            (out / f"{name}.tex").write_text(latex(caption, header, rows, first_ablation, f"tab:{name}"))
            doc += [md]
        if not args.no_figures:
            plot_ci(env, s, out / f"iqm_ci_{env}.png")
            plot_eval_curves(env, s, grid, out / f"eval_curves_{env}.png")
            doc += [f"![IQM CIs, {title}](iqm_ci_{env}.png)", "", f"![Evaluation curves, {title}](eval_curves_{env}.png)", ""]
            if plot_curriculum(env, s, grid, out / f"curriculum_{env}.png"):
                doc += [f"![Curriculum, {title}](curriculum_{env}.png)", ""]
            else:
                print(f"report: {env}: no curriculum bounds or means logged, no curriculum figure", file=sys.stderr)
    (out / "report.md").write_text("\n".join(doc))
    (out / "summary.json").write_text(json.dumps(_jsonable({"warnings": warnings, "envs": summary}), indent=1) + "\n")
    print(f"report: {', '.join(summary)}: {sum(len(s['rows']) for s in summary.values())} method rows -> {out}")
    return 0


# -- README blocks and --check ----------------------------------------------------------------------------------
BLOCK = re.compile(r"(<!-- report:([\w-]+) -->\n)(.*?)(<!-- /report:\2 -->)", re.DOTALL)


def fill_readme(text: str, out: Path) -> tuple[str, list[str]]:
    """``text`` with every report block replaced by the table of its name in ``out``; and the problems found.
    A block of an env this report does not cover (e.g. ``paper_carracing`` in a walker report) is another
    report's and is left as it is, so one README can hold the blocks of a report per env. The envs covered are
    those of the report just made (its ``summary.json``), whatever older tables ``out`` may hold."""
    problems, filled_blocks = [], []
    covered = set(json.loads((out / "summary.json").read_text())["envs"])

    def table(match):
        name = match.group(2)
        if name.rsplit("_", 1)[-1] in set(ENV_TITLES) - covered:
            return match.group(0)
        path = out / f"{name}.md"
        if not path.is_file():
            problems.append(f"block report:{name} names no table of this report")
            return match.group(0)
        filled_blocks.append(name)
        return match.group(1) + path.read_text().rstrip("\n") + "\n" + match.group(4)

    filled = BLOCK.sub(table, text)
    if not filled_blocks and not problems:
        envs = ", ".join(sorted(covered))
        problems.append(f"no <!-- report:NAME --> ... <!-- /report:NAME --> block of this report's envs ({envs})")
    return filled, problems


def _same(a: Path, b: Path) -> bool:
    """Equal bytes; for figures, equal pixels (PNG metadata may differ)."""
    if a.read_bytes() == b.read_bytes():
        return True
    if a.suffix != ".png":
        return False
    from PIL import Image, ImageChops

    with Image.open(a) as x, Image.open(b) as y:
        return (
            x.size == y.size and ImageChops.difference(x.convert("RGBA"), y.convert("RGBA")).getbbox(alpha_only=False) is None
        )


def check(fresh: Path, committed: Path) -> list[str]:
    """The files of ``committed`` that differ from, are missing in, or are not made by the regenerated ``fresh``."""
    made = {p.name for p in fresh.iterdir()}
    have = {p.name for p in committed.iterdir() if p.is_file()}
    stale = [
        f"{committed / n}: differs from the regenerated file"
        for n in sorted(made & have)
        if not _same(fresh / n, committed / n)
    ]
    stale += [f"{committed / n}: missing" for n in sorted(made - have)]
    stale += [f"{committed / n}: not made by the report (left from an older one?)" for n in sorted(have - made)]
    return stale


def main(argv=None) -> int:
    args, envs_wanted, methods, seeds = parse_args(sys.argv[1:] if argv is None else argv)
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            if generate(args, Path(tmp), envs_wanted, methods, seeds) != 0:
                return 1
            stale = check(Path(tmp), Path(args.out))
            if args.readme:
                text = Path(args.readme).read_text()
                filled, problems = fill_readme(text, Path(tmp))
                stale += [f"{args.readme}: {p}" for p in problems]
                if filled != text:
                    stale.append(f"{args.readme}: a report block differs from the regenerated table")
        for line in stale:
            print(f"report: stale: {line}", file=sys.stderr)
        if stale:
            print("report: --check failed; regenerate with the same command without --check", file=sys.stderr)
            return 1
        print(f"report: --check: {args.out}{' and ' + args.readme if args.readme else ''} match the results.json files")
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    code = generate(args, out, envs_wanted, methods, seeds)
    if code == 0 and args.readme:
        filled, problems = fill_readme(Path(args.readme).read_text(), out)
        if problems:
            print(f"report: error: {args.readme}: {'; '.join(problems)}", file=sys.stderr)
            return 1
        Path(args.readme).write_text(filled)
        print(f"report: tables written into {args.readme}")
    return code


if __name__ == "__main__":
    sys.exit(main())
