"""Statistics over runs, as Agarwal et al. (NeurIPS 2021, "Deep RL at the Edge of the Statistical Precipice")
recommend for a handful of seeds, computed with their package rliable (the checkout's `analysis` extra).

- **Per task**: the mean of the runs' scores with a 95 % percentile-bootstrap confidence interval over
  runs (`task_mean`).
- **Scores** of a family are a `[runs, tasks]` matrix, or a mapping task → its runs' scores, whose counts may
  differ: then every run enters (a pooled statistic weighs each task by its runs) and the stratified bootstrap,
  which rliable runs only on a matrix, runs here in NumPy the same way (each task's `n` runs resampled with
  replacement, `n` of them; percentile interval); equal counts go to rliable.
- **Across tasks**, on any per-run value `[runs, tasks]` (a change of kurtosis over training, a
  difference between two groups of samples): its mean with a stratified-bootstrap CI (`family_mean`).
- **Across tasks**, on normalised scores `[runs, tasks]`: the interquartile mean (the mean of the middle
  50 % of all run-task scores, `iqm`) with a stratified-bootstrap CI (runs resampled within each
  task), and the probability of improvement P(X > Y) (`probability_of_improvement`): for each task
  the probability that a run of X scores above a run of Y (ties count ½, the Mann-Whitney U statistic
  over m·n), averaged over tasks, with its CI (X's and Y's runs resampled independently).

With 2–3 runs a task, a bootstrap CI is wide and coarse (it can take only a few distinct values): read
it as the uncertainty these runs leave, not as a property of the algorithm.
"""

from __future__ import annotations

import os
import warnings
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterator, Mapping, Optional, Sequence

import numpy as np
import scipy.stats

if TYPE_CHECKING:
    from robustgrad.experiments.records import Run

__all__ = [
    "CONFIDENCE",
    "REPS",
    "Estimate",
    "family_mean",
    "improvement",
    "iqm",
    "mean_curve",
    "nan_mean_std",
    "normalised_returns",
    "probability_of_improvement",
    "task_mean",
]

REPS = 10_000
"""Bootstrap replications when a call gives none (rliable's default is 50,000; its examples use 2,000 for the
probability of improvement)."""
CONFIDENCE = 0.95


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its confidence interval."""

    value: float
    low: float
    high: float

    def __str__(self) -> str:
        return f"{self.value:.2f} [{self.low:.2f}, {self.high:.2f}]"


def _rliable() -> tuple[Any, Any]:
    # arch (rliable's bootstrap) jit-compiles its volatility models with numba when it can; the bootstrap uses none
    # of them, so reading results does without numba's import (unless the caller asked for it)
    os.environ.setdefault("ARCH_DISABLE_NUMBA", "1")
    try:
        from rliable import library, metrics
    except ImportError as exc:
        raise ImportError(
            f"the run statistics need rliable ({exc}): install the checkout's analysis extra, "
            "pip install -e '.[analysis]' in it"
        ) from None
    return library, metrics


def _matrix(scores: Any, name: str) -> np.ndarray:
    array = np.asarray(scores, dtype=np.float64)
    if array.ndim != 2 or min(array.shape) < 1:
        raise ValueError(f"{name} must be a [runs, tasks] matrix with at least one of each, got shape {array.shape}")
    _check_finite(array, name)
    return array


def _check_finite(array: np.ndarray, name: str) -> None:
    if not np.isfinite(array).all():
        raise ValueError(f"{name} holds NaN or infinite scores; drop the runs that have none")


def _tasks(scores: Any, name: str) -> list[np.ndarray]:
    """Per task, its runs' scores: the columns of a `[runs, tasks]` matrix, or the values of a mapping
    task → scores."""
    if not isinstance(scores, Mapping):
        return list(_matrix(scores, name).T)
    columns = [np.asarray(values, dtype=np.float64) for values in scores.values()]
    if not columns or any(column.ndim != 1 or column.size < 1 for column in columns):
        raise ValueError(
            f"{name} must map each task to a 1-D sequence of at least one run score, "
            f"got {dict(zip(scores, (np.shape(c) for c in columns)))}"
        )
    for column in columns:
        _check_finite(column, name)
    return columns


def _balanced(*groups: list[np.ndarray]) -> bool:
    return all(len({len(column) for column in columns}) == 1 for columns in groups)


def _estimate(data: Any, func: Callable[..., float], reps: Optional[int], seed: int) -> Estimate:
    """rliable's stratified bootstrap of `func`. Its stratified resampling draws from NumPy's global RNG
    (`np.random.choice`) whatever `random_state` says, so the global RNG is seeded for the call and
    restored after it: the same seed gives the same interval, and the caller's stream is untouched."""
    library, _ = _rliable()
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():  # arch >= 7 deprecates the random_state keyword that rliable passes
            warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
            points, intervals = library.get_interval_estimates(
                {"x": data},
                lambda *s: np.array([func(*s)]),
                reps=reps or REPS,
                confidence_interval_size=CONFIDENCE,
                random_state=np.random.RandomState(seed),
            )
    finally:
        np.random.set_state(state)
    return Estimate(float(points["x"][0]), float(intervals["x"][0, 0]), float(intervals["x"][1, 0]))


def _ragged_estimate(
    groups: Sequence[list[np.ndarray]], statistic: Callable[..., np.ndarray], reps: Optional[int], seed: int
) -> Estimate:
    """The stratified bootstrap of rliable for tasks with different run counts: each task's runs (of each group)
    resampled with replacement, as many as it has, `reps` times; `statistic` takes per group a list of
    `[replicates, runs]` arrays, one per task, and returns one value per replicate; percentile interval."""
    rng = np.random.default_rng(seed)
    point = statistic(*([column[None, :] for column in columns] for columns in groups))
    draws = statistic(
        *(
            [column[rng.integers(0, len(column), (reps or REPS, len(column)))] for column in columns]
            for columns in groups
        )
    )
    tail = 50 * (1 - CONFIDENCE)
    low, high = np.percentile(draws, [tail, 100 - tail])
    return Estimate(float(point[0]), float(low), float(high))


def _pooled(statistic: Callable[[np.ndarray], np.ndarray]) -> Callable[[list[np.ndarray]], np.ndarray]:
    """`statistic` over every run of every task, per replicate (the last axis)."""
    return lambda columns: statistic(np.concatenate(columns, axis=-1))


def task_mean(scores: Sequence[float], *, reps: Optional[int] = None, seed: int = 0) -> Estimate:
    """Mean of one task's run scores with a 95 % percentile-bootstrap CI.

    Examples:
        >>> print(task_mean([1.0, 2.0, 3.0, 6.0]))
        3.00 [1.50, 5.00]
    """
    column = _matrix(np.asarray(scores, dtype=np.float64).reshape(-1, 1), "scores")
    return _estimate(column, np.mean, reps, seed)


def family_mean(values: Any, *, reps: Optional[int] = None, seed: int = 0) -> Estimate:
    """Mean of per-run values (`[runs, tasks]`, or task → values) over a family's tasks and runs, with a
    stratified-bootstrap 95 % CI (runs resampled within each task).

    Examples:
        >>> print(family_mean([[0.0, 2.0], [1.0, 2.0]]))  # task 1's runs differ, task 2's agree
        1.25 [1.00, 1.50]
    """
    columns = _tasks(values, "values")
    if _balanced(columns):
        return _estimate(np.stack(columns, axis=1), np.mean, reps, seed)
    return _ragged_estimate([columns], _pooled(lambda pooled: pooled.mean(axis=-1)), reps, seed)


def iqm(scores: Any, *, reps: Optional[int] = None, seed: int = 0) -> Estimate:
    """Interquartile mean (the 25 % trimmed mean of all run-task scores) of normalised scores (`[runs, tasks]`,
    or task → scores) with a stratified-bootstrap 95 % CI.

    Examples:
        >>> iqm([[1.0], [2.0], [3.0], [4.0], [5.0], [6.0], [7.0], [8.0]]).value  # mean of 3, 4, 5, 6
        4.5
        >>> iqm({"a": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0], "b": [7.0, 8.0]}).value  # every run counts
        4.5
    """
    columns = _tasks(scores, "scores")
    if _balanced(columns):
        _, metrics = _rliable()
        return _estimate(np.stack(columns, axis=1), metrics.aggregate_iqm, reps, seed)
    return _ragged_estimate([columns], _pooled(lambda pooled: scipy.stats.trim_mean(pooled, 0.25, axis=-1)), reps, seed)


def probability_of_improvement(scores_x: Any, scores_y: Any, *, reps: Optional[int] = None, seed: int = 0) -> Estimate:
    """P(X > Y) averaged over tasks, for scores `[runs_x, tasks]` and `[runs_y, tasks]` (or task → scores,
    the same tasks in the same order), with a 95 % CI.

    Examples:
        >>> probability_of_improvement([[3.0], [4.0]], [[1.0], [3.5]]).value  # 3 of the 4 pairs
        0.75
    """
    x, y = _tasks(scores_x, "scores_x"), _tasks(scores_y, "scores_y")
    if len(x) != len(y):
        raise ValueError(f"scores_x and scores_y must cover the same tasks, got {len(x)} and {len(y)} columns")
    if isinstance(scores_x, Mapping) and isinstance(scores_y, Mapping) and list(scores_x) != list(scores_y):
        raise ValueError(
            f"scores_x and scores_y must cover the same tasks in the same order, got {list(scores_x)} "
            f"and {list(scores_y)}"
        )
    if _balanced(x, y):
        return _estimate([np.stack(x, axis=1), np.stack(y, axis=1)], improvement, reps, seed)
    return _ragged_estimate([x, y], lambda xs, ys: np.mean([_wins(a, b) for a, b in zip(xs, ys)], axis=0), reps, seed)


def improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """P(X > Y) + ½ P(X = Y) over all run pairs of each task, averaged over tasks: rliable's
    `metrics.probability_of_improvement` (U / m·n per task) in one vectorised comparison instead of a
    Mann-Whitney call per task, which makes its bootstrap ~100× faster."""
    return float(np.mean(_wins(scores_x.T, scores_y.T)))


def _wins(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + ½ P(X = Y) over the run pairs of `x [..., m]` and `y [..., n]` (the last axis: runs)."""
    a, b = x[..., :, None], y[..., None, :]
    return (a > b).mean(axis=(-2, -1)) + 0.5 * (a == b).mean(axis=(-2, -1))


def mean_curve(
    records: Sequence[dict[str, Any]], x_key: str, key: str, smooth: int = 1
) -> Optional[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(x, mean, std) of `key` over the runs: each run's value per x, then mean and std across runs; with
    `smooth`, each run's moving average over that many x first (over all its x if it has fewer)."""
    per_run: dict[int, dict[int, float]] = defaultdict(dict)
    for record in records:
        value = record.get(key)
        if isinstance(value, (int, float)) and np.isfinite(value):
            per_run[record["_run"]][record[x_key]] = float(value)
    if not per_run:
        return None
    xs = np.array(sorted({x for values in per_run.values() for x in values}))
    table = np.full((len(per_run), len(xs)), np.nan)
    for row, values in enumerate(per_run.values()):
        for col, x in enumerate(xs):
            table[row, col] = values.get(x, np.nan)
    smooth = min(smooth, len(xs))  # a run shorter than the window: one point, the mean of all it has
    if smooth > 1:
        kernel = np.ones(smooth) / smooth
        # numpy's stubs type nanmean's float64 as a `floating`, not the float that nan= takes
        filled = [np.nan_to_num(r, nan=np.nanmean(r)) for r in table]  # type: ignore[call-overload]
        table = np.stack([np.convolve(r, kernel, mode="valid") for r in filled])
        stride = max(1, smooth // 8)  # neighbours of a moving average are alike: keep every stride-th point
        xs, table = xs[smooth - 1 :: stride], table[:, ::stride]
    return (xs, *nan_mean_std(table))


@contextmanager
def _empty_slices_quiet() -> Iterator[None]:
    """numpy's NaN-aware reductions give NaN over a column with no finite value (iterations before a run's first
    episode) and warn ("Mean of empty slice", "All-NaN slice encountered"); `np.errstate` does not reach those
    warnings."""
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def nan_mean_std(table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column of `[runs, x]`, the mean and std over the runs' finite values (NaN where there is none)."""
    with _empty_slices_quiet():
        return np.nanmean(table, axis=0), np.nanstd(table, axis=0)


def normalised_returns(runs: Sequence["Run"], random: dict[str, float]) -> dict[int, np.ndarray]:
    """Per run index, (R − R_random)/(R_PPO,max − R_random) per iteration, with R_PPO,max the largest
    seed-averaged per-iteration return of the env's `ppo` runs (runs of an env without PPO runs or
    without a random return are left out)."""
    ppo_max: dict[str, float] = {}
    for env in {run.env for run in runs}:
        curves = [run.returns() for run in runs if run.env == env and run.group == "ppo" and run.metrics]
        if curves and env in random:
            length = min(len(c) for c in curves)
            with _empty_slices_quiet():
                ppo_max[env] = float(np.nanmax(np.nanmean(np.stack([c[:length] for c in curves]), axis=0)))
    return {
        i: (run.returns() - random[run.env]) / (ppo_max[run.env] - random[run.env])
        for i, run in enumerate(runs)
        if run.env in ppo_max and run.metrics
    }
