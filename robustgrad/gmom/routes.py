r"""From the pending block gradients to the block estimators' estimates: one pure function per route.

[`RobustOptimizer.backward`][robustgrad.gmom.optimizer.RobustOptimizer.backward] chooses the route once, as a
`Pending` value; [`step`][robustgrad.gmom.optimizer.RobustOptimizer.step] hands it to the route's function:

- `compiled`: Linear layers and broadcasts on the CPU, one geometric median of every parameter: block
  gradients, Gram matrix, Weiszfeld and the median's combination in one compiled call (`robustgrad._kernels`);
- `gram`: the geometric medians on the blocks' `b x b` Gram matrices (`GroupGrams`), then only their
  combinations of the block gradients are formed;
- `dense`: formed block directions `[b, *shape]` (a stateful inner optimizer, a coordinate-wise estimator,
  or blocks dropped by `on_nonfinite="skip"`).

Each returns `{param: estimate}` and the [`GMOMStepInfo`][robustgrad.gmom.routes.GMOMStepInfo] of its geometric medians
(empty unless asked).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, Literal, Optional, Union, cast

import numpy as np
import torch
from torch import Tensor

from robustgrad._kernels import NOT_FINITE, block_median
from robustgrad.gmom.estimators import Spec
from robustgrad.grad_sample import GroupGrams, LinearFactors
from robustgrad.median import (
    DEFAULT_EPS,
    DEFAULT_TOL,
    GeometricMedianInfo,
    Tolerance,
    geometric_median,
    geometric_median_weights,
)

__all__ = [
    "GMOMStepInfo",
    "Median",
    "Pending",
    "Route",
    "Unit",
    "all_finite",
    "compiled",
    "dense",
    "finite_blocks",
    "gram",
    "kept_blocks",
    "median_options",
    "raise_nonfinite",
]

Route = Literal["compiled", "gram", "dense"]
Unit = tuple[Spec, dict[str, Any], list[Tensor]]
"""A block estimator, its options, and the parameters it aggregates together (one geometric median; the
coordinate-wise estimators take each coordinate alone whatever the unit)."""


@dataclass(frozen=True)
class GMOMStepInfo:
    """Diagnostics of one median (one per scope unit), exposed by `RobustOptimizer.last_step`.

    Attributes:
        block_grad_norms: `[b]` L2 norms of the block update directions (NaN for skipped blocks).
        weights: `[b]` the median as a convex combination of the directions (0 for skipped blocks).
        iterations: geometric-median iterations used.
        converged: whether the step-size criterion was met before `max_iter`.
        mean_median_distance: `|mean - median|` of the directions, 0-dim tensor.
        path: how the step aggregated: `"compiled"` (block gradients, Gram matrix, median and combination in one
            compiled call), `"gram"` (the median on the blocks' Gram matrix, only its combination formed) or
            `"dense"` (block directions formed: a stateful inner optimizer, a coordinate-wise estimator beside
            it, or blocks dropped by `on_nonfinite="skip"`).
    """

    block_grad_norms: Tensor
    weights: Tensor
    iterations: int
    converged: bool
    mean_median_distance: Tensor
    path: Route


@dataclass(frozen=True)
class Median:
    """The settings every route needs: the number of blocks `b` and whether to record diagnostics."""

    num_blocks: int
    diagnostics: bool


def median_options(options: dict[str, Any]) -> tuple[int, Tolerance]:
    """A geometric median's `max_iter` and its `tol` as a keyword (none: the median's default)."""
    return options["max_iter"], {} if options["tol"] is None else {"tol": options["tol"]}


@dataclass
class Pending:
    """The block gradients [`backward`][robustgrad.gmom.optimizer.RobustOptimizer.backward] left for `step`, and their
    route.

    Attributes:
        route: the route chosen for them.
        blocks: `GroupGrams` (`"compiled"`, `"gram"`) or formed gradients `{param: [b, *shape]}`.
        scales: each parameter group's rescaling by its inner step (the `"compiled"`/`"gram"` routes: plain SGD
            or the identity, with which the median commutes).
    """

    route: Route
    blocks: Union[GroupGrams, dict[Tensor, Tensor]]
    scales: tuple[float, ...] = ()


@functools.lru_cache(maxsize=16)
def _uniform(b: int) -> np.ndarray:
    """`(b,)` float64 weights `1 / b`, read-only."""
    weights = np.full(b, 1.0 / b)
    weights.flags.writeable = False
    return weights


def all_finite(tensors: dict[Tensor, Tensor]) -> bool:
    """One cheap check: NaN/Inf anywhere make the total non-finite (an overflow only costs the detailed check)."""
    return bool(torch.isfinite(torch.stack([t.sum() for t in tensors.values()]).sum()))


def finite_blocks(grads: dict[Tensor, Tensor]) -> Tensor:
    """`[b]` bool: blocks whose gradient is finite in every parameter."""
    return torch.stack([torch.isfinite(g.flatten(1)).all(1) for g in grads.values()]).all(0)


def raise_nonfinite(finite: Tensor) -> None:
    """`ValueError` naming the blocks that are not `finite`, if any."""
    bad = torch.nonzero(~finite).flatten().tolist()
    if bad:
        raise ValueError(
            f"block gradients of blocks {bad} hold NaN/Inf; nothing was changed. Fix the loss, "
            f"or pass on_nonfinite='skip' to leave such blocks out of the aggregation"
        )


def kept_blocks(grads: dict[Tensor, Tensor], on_nonfinite: str) -> Optional[Tensor]:
    """Indices of the blocks entering the estimate; `None` means all (the common case)."""
    if on_nonfinite == "raise" or all_finite(grads):
        return None
    finite = finite_blocks(grads)
    if bool(finite.all()):
        return None
    if not bool(finite.any()):
        raise ValueError("every block gradient holds NaN/Inf; nothing was changed")
    return torch.nonzero(finite).flatten()


def compiled(
    grams: GroupGrams, scale: float, options: dict[str, Any], median: Median, workspace: Optional[np.ndarray]
) -> tuple[Optional[dict[Tensor, Tensor]], list[GMOMStepInfo], np.ndarray]:
    """Alg. 1 lines 2–5 for Linear layers and broadcasts on the CPU, one median of every parameter: block
    gradients, Gram matrix, Weiszfeld and the combination in one compiled call (`robustgrad._kernels`).

    Returns the estimates (None, with nothing changed, if a block gradient holds NaN/Inf: the `gram` route
    then deals with it), the diagnostics, and the workspace for the block gradients (`workspace` reused if it
    fits: the caller keeps it from step to step)."""
    factors, groups = cast(LinearFactors, grams.packed), grams.groups  # the compiled route: packed factors
    shape, dtype = (groups.num_groups, factors.width), factors.deltas.dtype
    if workspace is None or workspace.shape != shape or workspace.dtype != dtype:
        workspace = np.empty(shape, dtype)
    out = np.empty(factors.width, dtype)
    tol = DEFAULT_TOL if options["tol"] is None else float(options["tol"])
    lam, iterations, converged, point, gram_matrix = block_median(
        factors.acts,
        factors.deltas,
        factors.layers,
        groups.bounds(),
        _uniform(groups.num_groups),
        options["max_iter"],
        tol,
        DEFAULT_EPS,
        workspace,
        out,
    )
    if point == NOT_FINITE:
        return None, [], workspace
    if scale != 1.0:  # the median commutes with the inner step's rescaling
        out *= scale
    infos = []
    if median.diagnostics:
        info = GeometricMedianInfo(torch.from_numpy(lam), iterations, converged)
        infos = [_gram_info(torch.from_numpy(gram_matrix * scale**2), info, None, "compiled", median.num_blocks)]
    return factors.split(out), infos, workspace


def gram(
    grams: GroupGrams, units: list[Unit], scale_of: dict[int, float], median: Median, on_nonfinite: str
) -> tuple[dict[Tensor, Tensor], list[GMOMStepInfo]]:
    """Alg. 1 lines 3–5 for rescaling inner steps: Weiszfeld on each unit's Gram matrix of the blocks, then only
    the median's combination of the block gradients is formed (`scale_of`: each parameter's rescaling, by id)."""
    scales = {p: scale_of[id(p)] for p in grams.params}
    unit_grams = [grams.gram(unit, scales).cpu().numpy() for _, _, unit in units]  # read on the host by the median
    keep = None
    if not math.isfinite(sum(float(k.trace()) for k in unit_grams)):  # NaN/Inf in a block shows on the diagonal
        finite = np.logical_and.reduce([np.isfinite(k.diagonal()) for k in unit_grams])
        if on_nonfinite == "raise":
            raise_nonfinite(torch.from_numpy(finite))
        if not finite.any():
            raise ValueError("every block gradient holds NaN/Inf; nothing was changed")
        keep = torch.from_numpy(np.flatnonzero(finite))
    coefficients: dict[Tensor, Tensor] = {}
    infos: list[GMOMStepInfo] = []
    b = median.num_blocks
    for (_, options, unit), unit_gram in zip(units, unit_grams):
        kept = unit_gram if keep is None else unit_gram[np.ix_(keep.numpy(), keep.numpy())]
        max_iter, tol = median_options(options)
        info = geometric_median_weights(kept, max_iter=max_iter, **tol)
        lam = info.weights if keep is None else torch.zeros(b, dtype=torch.float64).index_copy(0, keep, info.weights)
        scaled = {scale: lam if scale == 1.0 else lam * scale for scale in {scale_of[id(p)] for p in unit}}
        coefficients.update({p: scaled[scale_of[id(p)]] for p in unit})
        if median.diagnostics:
            infos.append(_gram_info(torch.from_numpy(kept), info, keep, "gram", b))
    return grams.combine(coefficients), infos


def dense(
    directions: dict[Tensor, Tensor], units: list[Unit], keep: Optional[Tensor], median: Median
) -> tuple[dict[Tensor, Tensor], list[GMOMStepInfo]]:
    """Alg. 1 line 5 and the other block estimators on formed block directions `{param: [b, *shape]}`
    (`keep`: the blocks that enter, None for all): one estimate per unit, by its estimator's function (the
    geometric median with its diagnostics)."""
    estimates: dict[Tensor, Tensor] = {}
    infos: list[GMOMStepInfo] = []
    kept = median.num_blocks if keep is None else len(keep)
    for spec, options, unit in units:
        unit = [p for p in unit if p in directions.keys()]
        if not unit:
            continue
        points = torch.cat([directions[p].flatten(1) for p in unit], dim=1)
        if keep is not None:
            points = points[keep]
            _check_kept(spec, options, kept)
        if spec.geometric:
            max_iter, tol = median_options(options)
            estimate, info = geometric_median(points, max_iter=max_iter, **tol, return_info=True)
            if median.diagnostics:
                infos.append(_dense_info(points, estimate, info, keep, median.num_blocks))
        else:
            estimate = cast(Callable[..., Tensor], spec.function)(points, **options)  # a block estimator's
        estimates.update({p: flat.view_as(p) for p, flat in zip(unit, estimate.split([p.numel() for p in unit]))})
    return estimates, infos


def _check_kept(spec: Spec, options: dict[str, Any], kept: int) -> None:
    """`ValueError` if the blocks left after dropping non-finite ones are too few for the estimator's options."""
    for name, value in options.items():
        try:
            spec.options[name].check(value, kept)
        except ValueError as exc:
            raise ValueError(
                f"only {kept} finite block gradients are left, too few for {name}={value} ({exc}); nothing was changed"
            ) from None


def _gram_info(
    gram_matrix: Tensor, info: GeometricMedianInfo, keep: Optional[Tensor], path: Route, b: int
) -> GMOMStepInfo:
    lam = info.weights.to(gram_matrix.device)
    offset = torch.full_like(lam, 1.0 / len(lam)) - lam  # mean minus median, as weights of the blocks
    distance = (offset @ gram_matrix @ offset).clamp_min(0).sqrt()
    norms, weights = gram_matrix.diagonal().clamp_min(0).sqrt(), lam
    if keep is not None:
        like: dict[str, Any] = dict(dtype=gram_matrix.dtype, device=gram_matrix.device)
        norms = torch.full((b,), float("nan"), **like).index_copy(0, keep, norms)
        weights = torch.zeros(b, **like).index_copy(0, keep, weights)
    return GMOMStepInfo(norms, weights, int(info.iterations), bool(info.converged), distance, path)


def _dense_info(
    points: Tensor, estimate: Tensor, info: GeometricMedianInfo, keep: Optional[Tensor], b: int
) -> GMOMStepInfo:
    norms = points.norm(dim=1)
    weights = info.weights.to(points.dtype)
    if keep is not None:
        norms = points.new_full((b,), float("nan")).index_copy(0, keep, norms)
        weights = points.new_zeros(b).index_copy(0, keep, weights)
    return GMOMStepInfo(
        norms, weights, int(info.iterations), bool(info.converged), (points.mean(0) - estimate).norm(), "dense"
    )
