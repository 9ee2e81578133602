"""Statistics over runs (seeds): interquartile mean, stratified bootstrap intervals, probability of
improvement, performance profiles and sample-efficiency curves.

These are the estimators of Agarwal et al. 2021 ("Deep Reinforcement Learning at the Edge of the
Statistical Precipice") as the ``rliable`` package implements them, with the same numbers: for the
same input and seed every function here returns what the named rliable 1.2.0 function returns after
``np.random.seed(seed)`` (tests/test_stats.py checks each one against rliable itself):

=============================  =========================================================================
here                           rliable
=============================  =========================================================================
``iqm``                        ``metrics.aggregate_iqm``
``aggregate``                  ``library.get_interval_estimates`` with ``aggregate_iqm``, ``aggregate_mean``
                               and ``aggregate_median`` (percentile method, 95%)
``probability_of_improvement`` ``library.get_interval_estimates({"x,y": [x, y]},
                               metrics.probability_of_improvement)``
``performance_profile``        ``library.create_performance_profile`` (score distributions)
``sample_efficiency``          ``library.get_interval_estimates`` with the IQM at each evaluation point
=============================  =========================================================================

The resampling is done here in vectorised NumPy rather than by calling rliable, which resamples in a
Python loop (seconds per interval at its own default of 50,000 resamples) and draws from NumPy's
global random state whatever ``random_state`` it is given. Here each variant is resampled from its own
``np.random.RandomState(seed)``: results are reproducible, a variant's interval does not depend on
which other variants are passed with it, and no global state is touched.

Shapes: scores are ``[runs, tasks]`` (one score per run and task, e.g. the final evaluation return
of each seed; one task is ``[runs, 1]``), curves are ``[runs, tasks, points]``. The bootstrap resamples
runs with replacement within each task (stratified by task; for curves also at each point), as rliable.
Results are plain dicts of floats and lists, ready for JSON.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import TypedDict

import numpy as np
from numpy.typing import ArrayLike

DEFAULT_REPS = 50_000
"""Bootstrap resamples of an interval (rliable's ``get_interval_estimates`` default)."""

PROFILE_REPS = 2_000
"""Bootstrap resamples of a performance profile (rliable's ``create_performance_profile`` default)."""

CONFIDENCE = 0.95
"""Coverage of every interval (percentile bootstrap)."""

_BLOCK_CELLS = 4_000_000
"""Resampled values held in memory at once; the resamples are drawn block by block in order."""

Statistic = Callable[[np.ndarray], np.ndarray]
"""Maps resampled scores ``[B, runs, ...]`` to one row of values per resample ``[B, K]``."""


class Aggregate(TypedDict):
    """Aggregate scores of one variant, each point estimate with its 95% interval ``[low, high]``."""

    iqm: float
    iqm_ci: list[float]
    mean: float
    mean_ci: list[float]
    median: float
    median_ci: list[float]
    runs: int
    tasks: int


class Improvement(TypedDict):
    """P(X > Y): chance that a run of X scores above a run of Y on the same task (ties count half)."""

    probability: float
    ci: list[float]


class Profile(TypedDict):
    """Fraction of all runs and tasks scoring above each threshold, with its 95% band."""

    taus: list[float]
    fraction: list[float]
    ci: list[list[float]]  # [low per tau, high per tau]


class Curve(TypedDict):
    """IQM over runs and tasks at each evaluation point, with its 95% band."""

    iqm: list[float]
    iqm_ci: list[list[float]]  # [low per point, high per point]


def iqm(scores: ArrayLike) -> float:
    """Interquartile mean of all values (runs and tasks pooled): the mean after cutting
    ``int(0.25 * n)`` values from each end, as ``scipy.stats.trim_mean(scores, 0.25, axis=None)``
    (rliable's ``aggregate_iqm``). Fewer than 4 values cut nothing: the IQM of 3 runs is their mean."""
    values = np.asarray(scores, dtype=np.float64).reshape(1, -1)
    if values.size == 0:
        raise ValueError("iqm: expected at least one score, got an empty array")
    return float(_iqm_rows(values)[0])


def normalise(returns: ArrayLike, low: ArrayLike, high: ArrayLike) -> np.ndarray:
    """``(returns - low) / (high - low)``: 0 at the ``low`` reference return (e.g. a random policy's),
    1 at ``high`` (e.g. an expert's). ``low`` and ``high`` are numbers or per-task arrays that
    broadcast against ``returns`` (``[tasks]`` for ``[runs, tasks]`` scores)."""
    r, lo, hi = (np.asarray(a, dtype=np.float64) for a in (returns, low, high))
    if np.any(hi == lo):
        raise ValueError(f"normalise: high and low reference returns must differ, got low={lo} high={hi}")
    return (r - lo) / (hi - lo)


def aggregate(
    scores_by_variant: Mapping[str, ArrayLike], reps: int = DEFAULT_REPS, seed: int = 0
) -> dict[str, Aggregate]:
    """IQM, mean and median (of the per-task means) of each variant's ``[runs, tasks]`` scores, each
    with its stratified bootstrap 95% interval (all three from the same ``reps`` resamples)."""
    checked = _check_variants(scores_by_variant, ("runs", "tasks"))
    out: dict[str, Aggregate] = {}
    for name, scores in checked.items():
        point = _aggregates(scores[None])[0]
        low, high = _interval(_bootstrap(scores, _aggregates, reps, seed))
        out[name] = Aggregate(
            iqm=float(point[0]),
            iqm_ci=[float(low[0]), float(high[0])],
            mean=float(point[1]),
            mean_ci=[float(low[1]), float(high[1])],
            median=float(point[2]),
            median_ci=[float(low[2]), float(high[2])],
            runs=scores.shape[0],
            tasks=scores.shape[1],
        )
    return out


def probability_of_improvement(x: ArrayLike, y: ArrayLike, reps: int = DEFAULT_REPS, seed: int = 0) -> Improvement:
    """P(X > Y) of scores ``x: [runs_x, tasks]`` over ``y: [runs_y, tasks]`` (same tasks), averaged
    over tasks, with a 95% interval from resampling the runs of X and of Y independently."""
    xs = _checked("x", x, ("runs", "tasks"))
    ys = _checked("y", y, ("runs", "tasks"))
    if xs.shape[1] != ys.shape[1]:
        raise ValueError(
            f"probability_of_improvement: x has {xs.shape[1]} tasks and y has {ys.shape[1]}; "
            "both must be [runs, tasks] over the same tasks"
        )
    _check_reps(reps)
    point = float(_improvement(xs[None], ys[None])[0])
    rs = np.random.RandomState(seed)
    cells = xs.shape[0] * ys.shape[0] * xs.shape[1]
    samples = [
        _improvement(_resample(xs, ix), _resample(ys, iy)) for ix, iy in _pair_index_blocks(rs, xs, ys, reps, cells)
    ]
    low, high = _interval(np.concatenate(samples)[:, None])
    return Improvement(probability=point, ci=[float(low[0]), float(high[0])])


def performance_profile(
    scores_by_variant: Mapping[str, ArrayLike], taus: ArrayLike, reps: int = PROFILE_REPS, seed: int = 0
) -> dict[str, Profile]:
    """Score distribution of each variant: the fraction of its runs (all tasks pooled) scoring above
    each threshold in ``taus``, with stratified bootstrap 95% bands."""
    thresholds = np.asarray(taus, dtype=np.float64)
    if thresholds.ndim != 1 or thresholds.size == 0:
        raise ValueError(f"performance_profile: taus must be a non-empty 1-D list of thresholds, got {thresholds}")
    checked = _check_variants(scores_by_variant, ("runs", "tasks"))

    def above(batch: np.ndarray) -> np.ndarray:  # [B, runs, tasks] -> [B, taus]
        flat = batch.reshape(batch.shape[0], -1)
        return (flat[:, :, None] > thresholds).mean(axis=1)

    out: dict[str, Profile] = {}
    for name, scores in checked.items():
        low, high = _interval(_bootstrap(scores, above, reps, seed, width=thresholds.size))
        out[name] = Profile(
            taus=thresholds.tolist(), fraction=above(scores[None])[0].tolist(), ci=[low.tolist(), high.tolist()]
        )
    return out


def sample_efficiency(
    curves_by_variant: Mapping[str, ArrayLike], reps: int = DEFAULT_REPS, seed: int = 0
) -> dict[str, Curve]:
    """IQM at each evaluation point of each variant's ``[runs, tasks, points]`` curves, with a
    stratified bootstrap 95% band (runs resampled within each task and point, as rliable)."""
    checked = _check_variants(curves_by_variant, ("runs", "tasks", "points"))

    def iqm_per_point(batch: np.ndarray) -> np.ndarray:  # [B, runs, tasks, points] -> [B, points]
        pooled = np.moveaxis(batch, -1, 1).reshape(batch.shape[0], batch.shape[-1], -1)
        return _iqm_rows(pooled.reshape(-1, pooled.shape[-1])).reshape(batch.shape[0], -1)

    out: dict[str, Curve] = {}
    for name, curves in checked.items():
        low, high = _interval(_bootstrap(curves, iqm_per_point, reps, seed))
        out[name] = Curve(iqm=iqm_per_point(curves[None])[0].tolist(), iqm_ci=[low.tolist(), high.tolist()])
    return out


# --- input checks ---------------------------------------------------------------------------------


def _checked(name: str, scores: ArrayLike, dims: tuple[str, ...]) -> np.ndarray:
    """``scores`` as float64 with the named dimensions, at least 2 runs and only finite values."""
    array = np.asarray(scores, dtype=np.float64)
    expected = "[" + ", ".join(dims) + "]"
    if array.ndim != len(dims) or 0 in array.shape:
        raise ValueError(f"variant {name!r}: expected scores of shape {expected}, got shape {array.shape}")
    if array.shape[0] < 2:
        raise ValueError(
            f"variant {name!r}: a bootstrap interval needs at least 2 runs, got {array.shape[0]} "
            f"(shape {array.shape}, expected {expected})"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(f"variant {name!r}: scores contain NaN or infinity")
    return array


def _check_variants(by_variant: Mapping[str, ArrayLike], dims: tuple[str, ...]) -> dict[str, np.ndarray]:
    if not by_variant:
        raise ValueError("expected scores of at least one variant, got an empty mapping")
    return {name: _checked(name, scores, dims) for name, scores in by_variant.items()}


def _check_reps(reps: int) -> None:
    if int(reps) != reps or reps < 1:
        raise ValueError(f"reps: expected a positive whole number of bootstrap resamples, got {reps}")


# --- statistics on batches of resampled scores ----------------------------------------------------


def _iqm_rows(values: np.ndarray) -> np.ndarray:
    """IQM of each row of ``values: [B, n]`` (``int(0.25 * n)`` values cut from each end)."""
    n = values.shape[1]
    cut = int(0.25 * n)
    return np.sort(values, axis=1)[:, cut : n - cut].mean(axis=1)


def _aggregates(batch: np.ndarray) -> np.ndarray:
    """``[B, runs, tasks]`` -> ``[B, 3]``: IQM (all runs and tasks), mean and median of the task means."""
    task_means = batch.mean(axis=1)
    iqms = _iqm_rows(batch.reshape(batch.shape[0], -1))
    return np.stack([iqms, task_means.mean(axis=1), np.median(task_means, axis=1)], axis=1)


def _improvement(xb: np.ndarray, yb: np.ndarray) -> np.ndarray:
    """``[B, runs_x, tasks]``, ``[B, runs_y, tasks]`` -> ``[B]``: per task the share of (x, y) run pairs
    with x > y, ties counting half (the Mann-Whitney U over runs_x * runs_y), averaged over tasks."""
    xv, yv = xb[:, :, None, :], yb[:, None, :, :]
    wins = (xv > yv).mean(axis=(1, 2)) + 0.5 * (xv == yv).mean(axis=(1, 2))
    return wins.mean(axis=1)


# --- the stratified bootstrap ---------------------------------------------------------------------


def _resample(scores: np.ndarray, run_index: np.ndarray) -> np.ndarray:
    """``scores: [runs, ...]`` and ``run_index: [B, runs, ...]`` -> ``[B, runs, ...]`` where each cell
    takes the run ``run_index`` names from the same task (and point): resampling within strata."""
    cell = np.arange(scores[0].size).reshape(scores.shape[1:])
    return scores.reshape(-1)[run_index * cell.size + cell]


def _blocks(reps: int, cells_per_rep: int) -> Iterator[int]:
    """Sizes of consecutive blocks of resamples that keep ``_BLOCK_CELLS`` values in memory."""
    size = max(1, _BLOCK_CELLS // max(cells_per_rep, 1))
    for start in range(0, reps, size):
        yield min(size, reps - start)


def _bootstrap(scores: np.ndarray, statistic: Statistic, reps: int, seed: int, width: int = 1) -> np.ndarray:
    """``reps`` values of ``statistic`` on stratified resamples of ``scores: [runs, ...]`` -> ``[reps, K]``.

    Resample ``r`` draws its run indices as rliable's ``StratifiedBootstrap`` does after
    ``np.random.seed(seed)``: ``choice(runs, scores.shape)`` (a ``randint``), one resample after the
    other, so drawing a block of them at once gives the same indices."""
    _check_reps(reps)
    rs = np.random.RandomState(seed)
    rows = [
        statistic(_resample(scores, rs.randint(0, scores.shape[0], (block, *scores.shape))))
        for block in _blocks(reps, scores.size * width)
    ]
    return np.concatenate(rows)


def _pair_index_blocks(
    rs: np.random.RandomState, xs: np.ndarray, ys: np.ndarray, reps: int, cells_per_rep: int
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Run indices of X and Y for each block of resamples, in rliable's order (per resample: X's
    ``choice(runs_x, x.shape)``, then Y's): one ``randint`` per block whose upper bound is ``runs_x``
    in X's cells and ``runs_y`` in Y's draws the same values as those calls one after the other."""
    bounds = np.concatenate([np.full(xs.size, xs.shape[0]), np.full(ys.size, ys.shape[0])])
    for block in _blocks(reps, cells_per_rep):
        flat = rs.randint(0, np.broadcast_to(bounds, (block, bounds.size)))
        yield flat[:, : xs.size].reshape(block, *xs.shape), flat[:, xs.size :].reshape(block, *ys.shape)


def _interval(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Percentile interval of each column of ``samples: [reps, K]`` (as rliable's ``method='percentile'``)."""
    alpha = (1.0 - CONFIDENCE) / 2
    low, high = np.percentile(samples, [100 * alpha, 100 * (1.0 - alpha)], axis=0)
    return low, high
