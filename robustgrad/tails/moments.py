"""Kurtosis, the paper's heavy-tail measure (Sec. 2.1): the fourth standardised moment of gradient norms."""

from __future__ import annotations

import torch

from robustgrad.tails._inputs import (
    _MIN_N_KURTOSIS,
    ArrayLike,
    _as_float64,
    _check_not_constant,
    _check_sample_size,
    _normalize_dim,
    _unit_scale,
)


def kurtosis(x: ArrayLike, dim: int = 0, root: bool = True) -> torch.Tensor:
    r"""Kurtosis (fourth standardised moment) of samples along `dim`, the paper's heavy-tail measure.

    $$
    \kappa = \frac{m_4}{m_2^2}, \qquad m_k = \frac{1}{N}\sum_{i=1}^N (X_i - \bar X)^k,
    $$

    the biased (1/N) central moments, with no `- 3` (not excess kurtosis), where $X_i$ runs over
    `dim`. With `root=True` the function returns $\kappa^{1/4}$, which the paper also calls
    kurtosis: a Gaussian gives $3^{1/4} \approx 1.316$; a sample of size N cannot exceed
    $(N - 2 + 1/(N - 1))^{1/4}$ (2.806 at N = 64, one outlier). The paper applies it to per-sample
    gradient norms.

    Args:
      x: samples, any shape; a tensor or numpy array of a floating dtype.
      dim: the sample dimension, reduced away.
      root: return $\kappa^{1/4}$ (the paper's convention) instead of $\kappa$.

    Returns:
      float64 tensor of shape `x.shape` without `dim` (0-dim for 1-D input), on `x`'s device.

    Raises:
      TypeError: `x` is not a floating tensor/array.
      ValueError: `x` is empty, 0-dim, has NaN/Inf, has N < 2 along `dim` (one value has no spread),
        or is constant along `dim`.

    Examples:
      >>> import torch
      >>> from robustgrad.tails import kurtosis
      >>> x = torch.tensor([0.0, 0.0, 0.0, 1.0])  # one outlier among N = 4: kappa = N - 2 + 1/(N - 1)
      >>> round(kurtosis(x, root=False).item(), 6)
      2.333333

    References:
      Garg et al., 2021, On Proximal Policy Optimization's Heavy-tailed Gradients, Sec. 2.1 and App. B
      (https://arxiv.org/abs/2102.10264).
    """
    fn = "kurtosis"
    x = _as_float64(x, fn)
    dim = _normalize_dim(x, dim, fn)
    _check_sample_size(x.shape[dim], _MIN_N_KURTOSIS, fn, dim, "one value has no spread")
    _check_not_constant(x, dim, fn)
    return raw_kurtosis(x, dim, root)


def raw_kurtosis(x: torch.Tensor, dim: int, root: bool) -> torch.Tensor:
    """[`kurtosis`][robustgrad.tails.moments.kurtosis] of a sample already validated (float64, finite, N >= 2); NaN
    where it is constant."""
    # Sec. 2.1 / App. B (kurtosis): kappa = m4 / m2^2, on rescaled values (kappa is scale-free), so that 4th powers
    # neither overflow (huge values) nor underflow (tiny ones).
    u = _unit_scale(x, dim)
    squares = (u - u.mean(dim, keepdim=True)).square()
    m2 = squares.mean(dim)
    m4 = squares.square().mean(dim)
    kappa = m4 / m2.square()
    return kappa.pow(0.25) if root else kappa
