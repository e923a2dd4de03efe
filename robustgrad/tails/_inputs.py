"""Input checks and sample-size limits shared by the tail statistics (the conventions of
[`robustgrad.tails`][robustgrad.tails])."""

from __future__ import annotations

import operator
from typing import Optional, Union

import numpy as np
import torch

ArrayLike = Union[torch.Tensor, np.ndarray]

# Smallest sample size per estimator (see each docstring for the reason).
_MIN_N_KURTOSIS = 2
_MIN_N_ALPHA_INDEX = 4
_MIN_N_ANDERSON_DARLING = 8
_MIN_N_HILL = 2
_DIRECT_LOG_NDTR_MAX_N = 1000

# Asymptotic upper-tail points of A^2 for the normal case with mean and variance estimated, used with the
# finite-n correction 1 / (1 + 0.75/n + 2.25/n^2): Stephens (1986), Table 4.7 (the table scipy.stats.anderson uses).
_AD_ASYMPTOTIC_CRITICAL = {0.15: 0.561, 0.10: 0.631, 0.05: 0.752, 0.025: 0.873, 0.01: 1.035}

_CENTERS = ("median", "mean", None)


def _as_float64(x: ArrayLike, fn: str, name: str = "x") -> torch.Tensor:
    """Validates a floating tensor or array and returns it as float64 on its own device."""
    if isinstance(x, np.ndarray):
        if x.dtype.kind != "f":
            raise TypeError(
                f"{fn}: {name} has dtype {x.dtype}, expected a floating dtype; "
                f"cast it first, e.g. {name}.astype(np.float64)."
            )
        x = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))
    elif isinstance(x, torch.Tensor):
        if not x.is_floating_point():
            raise TypeError(
                f"{fn}: {name} has dtype {x.dtype}, expected a floating dtype; cast it first, e.g. {name}.double()."
            )
    else:
        raise TypeError(f"{fn}: {name} must be a torch.Tensor or numpy.ndarray, got {type(x).__name__}.")
    if x.ndim == 0:
        raise ValueError(f"{fn}: {name} is 0-dimensional (a scalar); pass a sample with at least one dimension.")
    if x.numel() == 0:
        raise ValueError(f"{fn}: {name} is empty (shape {tuple(x.shape)}); pass a non-empty sample.")
    x = x.to(torch.float64)
    # One reduction in the common case: a NaN/Inf makes the float64 sum non-finite (so, rarely, does overflow).
    if not bool(torch.isfinite(x.sum())):
        n_bad = int((~torch.isfinite(x)).sum())
        if n_bad:
            raise ValueError(
                f"{fn}: {name} contains {n_bad} NaN/Inf value(s) of {x.numel()}; "
                "drop or replace them before estimating tails."
            )
    return x


def _normalize_dim(x: torch.Tensor, dim: int, fn: str) -> int:
    if isinstance(dim, bool) or not isinstance(dim, int):
        raise TypeError(f"{fn}: dim must be an int, got {dim!r}.")
    if not -x.ndim <= dim < x.ndim:
        raise ValueError(
            f"{fn}: dim={dim} is out of range for an input with {x.ndim} dimension(s) (shape {tuple(x.shape)})."
        )
    return dim % x.ndim


def _check_sample_size(n: int, min_n: int, fn: str, dim: int, why: str) -> None:
    if n < min_n:
        raise ValueError(f"{fn}: needs at least {min_n} samples along dim={dim}, got N={n} ({why}).")


def _check_not_constant(x: torch.Tensor, dim: int, fn: str) -> None:
    _raise_if_constant(x.amax(dim) == x.amin(dim), dim, fn)


def _raise_if_constant(constant: torch.Tensor, dim: int, fn: str) -> None:
    """Raises if any slice is constant; `constant` holds one flag per slice of the input along `dim`."""
    n_constant = int(constant.sum())
    if n_constant:
        where = ""
        if constant.ndim:
            first = tuple(torch.nonzero(constant)[0].tolist())
            where = f" ({n_constant} of {constant.numel()} slices, first at index {first})"
        raise ValueError(
            f"{fn}: the sample is constant along dim={dim}{where}, so the statistic is 0/0 and undefined; "
            "drop constant slices before calling."
        )


def _unit_scale(x: torch.Tensor, dim: Optional[int] = None) -> torch.Tensor:
    """Divides by max |x| (along `dim`, or overall): the statistics here are scale-free, and this keeps sums and
    fourth powers of huge values from overflowing. Call it after the constant check (all-zero slices are constant)."""
    peak = x.abs().amax() if dim is None else x.abs().amax(dim, keepdim=True)
    return x / peak


def _check_int(value: int, name: str, fn: str, low: int, high: Optional[int] = None) -> int:
    if isinstance(value, bool):
        raise TypeError(f"{fn}: {name} must be an int, got {value!r}.")
    try:
        value = operator.index(value)
    except TypeError:
        raise TypeError(f"{fn}: {name} must be an int, got {value!r}.") from None
    if value < low or (high is not None and value > high):
        expected = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{fn}: {name}={value} must be {expected}.")
    return value
