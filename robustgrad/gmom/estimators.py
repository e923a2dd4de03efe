r"""Robust estimators of a minibatch gradient: pure functions on block means or per-sample norms.

[`RobustOptimizer`][robustgrad.gmom.optimizer.RobustOptimizer] picks one per parameter group by name ([`ESTIMATORS`][robustgrad.gmom.estimators.ESTIMATORS]):

======================  ===================================================================================
name                    the gradient handed to the outer optimizer
======================  ===================================================================================
`"mean"`              the minibatch mean $\frac1N\sum_n g_n$ (the reference)
`"gmom"`              the geometric median of the `b` block means (Sec. 5, Alg. 1; `robustgrad.median`)
`"coordinate-median"` [`coordinate_median`][robustgrad.gmom.estimators.coordinate_median] of the block means
`"trimmed-mean"`      [`trimmed_mean`][robustgrad.gmom.estimators.trimmed_mean] of the block means
`"clipped-mean"`      $\frac1N\sum_n w_n g_n$ with [`clip_weights`][robustgrad.gmom.estimators.clip_weights] of the per-sample norms
======================  ===================================================================================

The block estimators ([`BLOCK_ESTIMATORS`][robustgrad.gmom.estimators.BLOCK_ESTIMATORS]) take the `b` block means of contiguous blocks split like
`torch.tensor_split`; the coordinate-wise ones act on each coordinate alone, so they equal each
other whatever the grouping of coordinates. Every function here is pure and records no autograd history.

References:
    Minsker (2015), geometric median-of-means; Yin et al. (2018), coordinate-wise median and trimmed mean of
    gradients; Abadi et al. (2016) and Andrew et al. (2021), per-sample clipping at a quantile of the norms.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from robustgrad.gmom.names import BLOCK_ESTIMATORS, DEFAULT_CLIP_FACTOR, ESTIMATORS, Estimator

__all__ = [
    "BLOCK_ESTIMATORS", "DEFAULT_CLIP_FACTOR", "ESTIMATORS", "Estimator", "check_clip_factor", "check_estimator",
    "coordinate_median", "trimmed_mean",
]

def middle(x: Tensor) -> Tensor:
    """The median along dim 0 of `x` `[n, ...]`; even `n`: the mean of the two middle values."""
    n = x.shape[0]
    ordered = x.sort(dim=0).values
    return ordered[(n - 1) // 2:n // 2 + 1].mean(0)


def coordinate_median(blocks: Tensor) -> Tensor:
    r"""Coordinate-wise median of the block means `blocks` `[b, D]` → `[D]`.

    $$
    \hat\mu_j = \mathrm{median}(\hat\mu_{1j}, \dots, \hat\mu_{bj})
    $$

    Even `b`: the mean of the two middle values.
    """
    return middle(blocks)


def trimmed_mean(blocks: Tensor, trim: int) -> Tensor:
    r"""Coordinate-wise trimmed mean of the block means `blocks` `[b, D]` → `[D]`.

    $$
    \hat\mu_j = \frac{1}{b - 2t}\sum_{i=t+1}^{b-t} \hat\mu_{(i)j}
    $$

    $\hat\mu_{(i)j}$ the `i`-th smallest of coordinate `j`, `t = trim` (`2 t < b`).
    """
    b = blocks.shape[0]
    check_trim(trim, b)
    return blocks.sort(dim=0).values[trim:b - trim].mean(0)


def clip_weights(norms: Tensor, clip_factor: float) -> Tensor:
    r"""Per-sample weights of the clipped mean from the per-sample gradient norms `norms` `[N]`.

    $$
    w_n = \min\Big(1, \frac{c}{\lVert g_n\rVert}\Big), \qquad c = \text{clip\_factor}\cdot
          \mathrm{median}(\lVert g_1\rVert, \dots, \lVert g_N\rVert)
    $$

    so that $w_n g_n$ has norm at most `c`; a zero gradient keeps weight 1.
    """
    c = clip_factor * middle(norms)
    return torch.where(norms > c, c / norms, torch.ones_like(norms))


def check_estimator(name: object, where: str = "estimator") -> str:
    """`name` if it is one of [`ESTIMATORS`][robustgrad.gmom.estimators.ESTIMATORS], else `ValueError` naming the choices."""
    if not isinstance(name, str) or name not in ESTIMATORS:
        raise ValueError(f"{where} must be one of {', '.join(map(repr, ESTIMATORS))}, got {name!r}")
    return name


def check_trim(trim: object, num_blocks: int) -> int:
    """`trim` if it is an integer with `0 <= trim < num_blocks / 2`, else `ValueError` saying what fits."""
    if isinstance(trim, bool) or not isinstance(trim, int) or trim < 0 or 2 * trim >= num_blocks:
        raise ValueError(
            f"trim must be an integer with 0 <= trim < num_blocks / 2 (num_blocks={num_blocks}: at most "
            f"{(num_blocks - 1) // 2}), got {trim!r}: the trimmed mean keeps num_blocks - 2 * trim block means"
        )
    return trim


def check_clip_factor(clip_factor: object) -> float:
    """`clip_factor` as a float if it is a finite number > 0, else `ValueError`."""
    if isinstance(clip_factor, bool) or not isinstance(clip_factor, (int, float)) or not (
        math.isfinite(clip_factor) and clip_factor > 0
    ):
        raise ValueError(
            f"clip_factor must be a finite number > 0 (the clip norm is clip_factor times the median per-sample "
            f"norm), got {clip_factor!r}"
        )
    return float(clip_factor)
