"""Gaussianity of gradient samples (App. B): the Anderson-Darling statistic and the random-projection test of
Panigrahi et al. (2019)."""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch

from robustgrad.tails._inputs import (
    _AD_ASYMPTOTIC_CRITICAL,
    _DIRECT_LOG_NDTR_MAX_N,
    _MIN_N_ANDERSON_DARLING,
    ArrayLike,
    _as_float64,
    _check_int,
    _check_sample_size,
    _normalize_dim,
    _raise_if_constant,
    _unit_scale,
)


def _anderson_darling(x: torch.Tensor, dim: int, fn: str) -> torch.Tensor:
    """A^2 along `dim` of a validated float64 tensor."""
    dim = _normalize_dim(x, dim, fn)
    n = x.shape[dim]
    _check_sample_size(n, _MIN_N_ANDERSON_DARLING, fn, dim, "the finite-n critical values are tabulated for n >= 8")
    rows = x.movedim(dim, -1)
    if rows.device.type == "cpu":  # numpy sorts many short rows ~3x faster than torch on the CPU
        ordered = torch.from_numpy(np.sort(rows.numpy(), axis=-1))
    else:
        ordered = rows.sort(dim=-1).values
    _raise_if_constant(ordered[..., 0] == ordered[..., -1], dim, fn)
    ordered = _unit_scale(ordered, -1)  # A^2 is scale-free; this avoids overflow in the mean and variance
    w = (ordered - ordered.mean(-1, keepdim=True)) / ordered.std(-1, correction=1, keepdim=True)
    weights = (2 * torch.arange(1, n + 1, dtype=torch.float64, device=x.device) - 1) / n
    # Anderson & Darling (1954), Stephens (1974): A^2 = -N - sum_i (2i-1)/N [log Phi(w_(i)) + log(1 - Phi(w_(N+1-i)))]
    if n <= _DIRECT_LOG_NDTR_MAX_N:  # |w| <= (n-1)/sqrt(n) < 32: Phi(-|w|) > 1e-220, so log(Phi) is exact and 2x faster
        log_cdf, log_sf_reversed = torch.special.ndtr(w).log(), torch.special.ndtr(-w).log().flip(-1)
    else:
        log_cdf, log_sf_reversed = torch.special.log_ndtr(w), torch.special.log_ndtr(-w).flip(-1)
    return -n - (weights * (log_cdf + log_sf_reversed)).sum(-1)


def anderson_darling(x: ArrayLike, dim: int = 0) -> torch.Tensor:
    r"""Anderson-Darling statistic $A^2$ for normality, mean and variance estimated, along `dim`.

    With the sorted sample $X_{(1)} \le \dots \le X_{(N)}$ standardised as
    $w_{(i)} = (X_{(i)} - \bar X)/s$ ($s$ with `ddof = 1`) and $\Phi$ the standard
    normal CDF,

    $$
    A^2 = -N - \frac{1}{N}\sum_{i=1}^{N}(2i - 1)
          \left[\log\Phi(w_{(i)}) + \log\left(1 - \Phi(w_{(N+1-i)})\right)\right].
    $$

    Equal to `scipy.stats.anderson(column, dist='norm').statistic` per column (to ~1e-12), vectorised.
    Reject normality at level $a$ when $A^2$ exceeds `anderson_darling_critical(N, a)`.

    Args:
      x: samples, any shape; a tensor or numpy array of a floating dtype.
      dim: the sample dimension, reduced away.

    Returns:
      float64 tensor of shape `x.shape` without `dim`, on `x`'s device.

    Raises:
      TypeError: `x` is not a floating tensor/array.
      ValueError: `x` is empty, 0-dim, has NaN/Inf, has N < 8 along `dim` (the critical values are
        tabulated for n >= 8, as in R's `nortest::ad.test`), or is constant along `dim`.

    Examples:
      >>> import torch
      >>> from robustgrad.tails import anderson_darling, anderson_darling_critical
      >>> g = torch.Generator().manual_seed(0)
      >>> x = torch.randn(64, 3, generator=g)
      >>> a2 = anderson_darling(x)  # one A^2 per column
      >>> a2.shape
      torch.Size([3])
      >>> bool((anderson_darling(x.exp()) > anderson_darling_critical(64)).all())  # lognormal columns rejected
      True

    References:
      Anderson and Darling, 1954, A Test of Goodness of Fit, JASA 49(268), 765-769.

      Stephens, 1974, EDF Statistics for Goodness of Fit and Some Comparisons, JASA 69(347), 730-737.
    """
    fn = "anderson_darling"
    return _anderson_darling(_as_float64(x, fn), dim, fn)


def anderson_darling_critical(n: int, level: float = 0.05) -> float:
    r"""Critical value of $A^2$ (normal, mean and variance estimated) at significance `level`.

    $$
    A^2_{\mathrm{crit}}(n, a) = \frac{A^2_\infty(a)}{1 + 0.75/n + 2.25/n^2},
    $$

    with $A^2_\infty$ = 0.561, 0.631, 0.752, 0.873, 1.035 for $a$ = 0.15, 0.10, 0.05, 0.025,
    0.01 (Stephens, 1986, Table 4.7; the same table as `scipy.stats.anderson`, which rounds the result
    to three decimals). At n = 64 and the 5% level: 0.743.

    Args:
      n: sample size, at least 8 (the table's range of validity).
      level: significance level, one of 0.15, 0.10, 0.05, 0.025, 0.01.

    Returns:
      The critical value as a float.

    Raises:
      TypeError: `n` is not an int.
      ValueError: `n` < 8, or `level` is not in the table.

    Examples:
      >>> from robustgrad.tails import anderson_darling_critical
      >>> round(anderson_darling_critical(64), 3)
      0.743

    References:
      Stephens, 1986, Tests Based on EDF Statistics, in D'Agostino and Stephens (eds.), Goodness-of-Fit
      Techniques, Marcel Dekker, Table 4.7.

      Stephens, 1974, EDF Statistics for Goodness of Fit and Some Comparisons, JASA 69(347), 730-737.
    """
    fn = "anderson_darling_critical"
    n = _check_int(n, "n", fn, _MIN_N_ANDERSON_DARLING)
    # Stephens (1986), Table 4.7: A^2_crit = A^2_inf(level) / (1 + 0.75/n + 2.25/n^2).
    for tabulated, asymptotic in _AD_ASYMPTOTIC_CRITICAL.items():
        if isinstance(level, (int, float)) and not isinstance(level, bool) and math.isclose(level, tabulated):
            return asymptotic / (1.0 + 0.75 / n + 2.25 / n**2)
    raise ValueError(f"{fn}: level={level!r} is not tabulated; use one of {sorted(_AD_ASYMPTOTIC_CRITICAL)}.")


def gaussian_fraction(
    samples: ArrayLike,
    n_directions: int = 100,
    level: float = 0.05,
    generator: Optional[torch.Generator] = None,
) -> float:
    r"""Fraction of random 1-D projections of `samples` that pass the Anderson-Darling normality test.

    The Gaussianity test of Panigrahi et al. (2019) as the paper uses it (App. B): centre the samples
    $G \in \mathbb{R}^{N \times D}$ (e.g. N per-sample gradients of D parameters), draw
    $M$ = `n_directions` directions $u_k$ uniformly on the unit sphere, and report

    $$
    \frac{1}{M}\sum_{k=1}^{M} \mathbb{1}\left[A^2\big((G - \bar G)\,u_k\big) < A^2_{\mathrm{crit}}(N, a)\right].
    $$

    Gaussian noise gives about $1 - a$; heavy-tailed noise gives less. One matmul
    `[N, D] @ [D, M]` and the vectorised $A^2$ over the M columns; memory is
    $O((N + M) D)$ float64.

    Args:
      samples: tensor or numpy array of shape `[N, D]`, floating dtype, N >= 8.
      n_directions: number of random directions M (Panigrahi et al. use 1000).
      level: significance level of each test, one of 0.15, 0.10, 0.05, 0.025, 0.01.
      generator: `torch.Generator` for the directions (seed it for reproducible fractions). The
        directions are `torch.randn(D, M, generator=generator)` (float32 draws, used in float64), made
        on the generator's device and moved to `samples`' device; `None` uses the global RNG of
        `samples`' device.

    Returns:
      The fraction of accepted directions, a Python float in [0, 1].

    Raises:
      TypeError: `samples` is not a floating tensor/array, or `generator` is not a `torch.Generator`.
      ValueError: `samples` is not 2-D, is empty or has NaN/Inf, N < 8, `n_directions` < 1, `level`
        is not tabulated, or all N samples are identical (every projection constant).

    Examples:
      >>> import torch
      >>> from robustgrad.tails import gaussian_fraction
      >>> g = torch.Generator().manual_seed(0)
      >>> noise = torch.randn(64, 1000, generator=g)
      >>> gaussian_fraction(noise, generator=g) > 0.85
      True
      >>> heavy = torch.exp(1.5 * torch.randn(64, 1, generator=g)) * noise  # lognormal scale x Gaussian
      >>> gaussian_fraction(heavy, generator=g) < 0.3
      True

    References:
      Panigrahi, Somani, Goyal and Netrapalli, 2019, Non-Gaussianity of Stochastic Gradient Noise
      (https://arxiv.org/abs/1910.09626).
    """
    fn = "gaussian_fraction"
    x = _as_float64(samples, fn, "samples")
    if x.ndim != 2:
        raise ValueError(
            f"{fn}: samples must have shape [N, D], got shape {tuple(x.shape)}; flatten each sample first."
        )
    n, d = x.shape
    _check_sample_size(n, _MIN_N_ANDERSON_DARLING, fn, 0, "the finite-n critical values are tabulated for n >= 8")
    n_directions = _check_int(n_directions, "n_directions", fn, 1)
    critical = anderson_darling_critical(n, level)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"{fn}: generator must be a torch.Generator or None, got {type(generator).__name__}.")
    if bool((x.amax(0) == x.amin(0)).all()):
        raise ValueError(f"{fn}: all {n} samples are identical, so every projection is constant and A^2 is undefined.")
    device = x.device if generator is None else generator.device
    # Gaussian directions are uniform on the sphere once normalised, and A^2 is scale-invariant, so the norm
    # is left out; float32 draws are ~5x cheaper than float64 ones and precise enough for a random direction.
    directions = torch.randn(d, n_directions, generator=generator, device=device).to(x.device, torch.float64)
    # App. B, Panigrahi et al. (2019): fraction of projections (G - mean G) u_k with A^2 below the critical value.
    x = _unit_scale(x)  # one overall factor keeps the projections proportional (A^2 is scale-free), avoids overflow
    projections = (x - x.mean(0, keepdim=True)) @ directions  # [N, M]
    return float((_anderson_darling(projections, 0, fn) < critical).double().mean())


def gaussian_fraction_gram(
    gram: ArrayLike,
    n_directions: int = 100,
    level: float = 0.05,
    generator: Optional[torch.Generator] = None,
) -> float:
    r"""[`gaussian_fraction`][robustgrad.tails.gaussianity.gaussian_fraction] from the `N x N` Gram matrix of the
    samples, with no `D`-sized draw.

    For a Gaussian direction $u \sim \mathcal N(0, I_D)$ the projections of the centred samples
    $C = G - \bar G$ are $Cu \sim \mathcal N(0, CC^\top)$. So drawing
    $L z$ with $LL^\top = CC^\top = HKH$ ($K = GG^\top$, $H = I - \tfrac{1}{N}\mathbf 1\mathbf 1^\top$)
    and $z \sim \mathcal N(0, I_N)$ gives projections with exactly the law of Panigrahi et al.'s
    test (App. B) — the same test, at `O(N^3 + N^2 M)` instead of `O(NDM)` once `K` is known.
    [`GradientTailProbe`][robustgrad.probe.probe.GradientTailProbe] gets `K` of per-sample gradients layer by layer
    without forming them.

    Args:
      gram: `[N, N]` symmetric positive semi-definite matrix `K = G G^T` of the (uncentred) samples.
      n_directions: number of random directions M.
      level: significance level of each test (as
          [`anderson_darling_critical`][robustgrad.tails.gaussianity.anderson_darling_critical]).
      generator: `torch.Generator` for the draws (on `gram`'s device, or `None`).

    Returns:
      The fraction of accepted directions, a Python float in [0, 1].

    Raises:
      TypeError: `gram` is not a floating tensor/array.
      ValueError: `gram` is not square, N < 8, has NaN/Inf, or is constant after centring (identical samples).

    Examples:
      >>> import torch
      >>> g = torch.Generator().manual_seed(0)
      >>> noise = torch.randn(64, 1000, generator=g, dtype=torch.float64)
      >>> gaussian_fraction_gram(noise @ noise.T, generator=g) > 0.85
      True
    """
    fn = "gaussian_fraction_gram"
    k = _as_float64(gram, fn, "gram")
    if k.ndim != 2 or k.shape[0] != k.shape[1]:
        raise ValueError(f"{fn}: gram must be a square [N, N] matrix, got shape {tuple(k.shape)}.")
    n = k.shape[0]
    _check_sample_size(n, _MIN_N_ANDERSON_DARLING, fn, 0, "the finite-n critical values are tabulated for n >= 8")
    n_directions = _check_int(n_directions, "n_directions", fn, 1)
    critical = anderson_darling_critical(n, level)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"{fn}: generator must be a torch.Generator or None, got {type(generator).__name__}.")
    k = _unit_scale(0.5 * (k + k.T))
    centred = k - k.mean(0, keepdim=True) - k.mean(1, keepdim=True) + k.mean()  # H K H
    if not bool(centred.diagonal().max() > 0):
        raise ValueError(f"{fn}: all {n} samples are identical, so every projection is constant and A^2 is undefined.")
    device = k.device if generator is None else generator.device
    z = torch.randn(n, n_directions, generator=generator, device=device).to(k.device, torch.float64)
    # A^2 ignores the common shift (mean G) u of all samples, so N(0, K) projections serve as well as N(0, HKH):
    # factor K by Cholesky when it is positive definite, else HKH by its eigendecomposition.
    factor, info = torch.linalg.cholesky_ex(k)
    if int(info) == 0:
        projections = factor @ z
    else:
        eigenvalues, eigenvectors = torch.linalg.eigh(centred)
        projections = eigenvectors @ (eigenvalues.clamp_min(0).sqrt()[:, None] * z)
    return float((_anderson_darling(projections, 0, fn) < critical).double().mean())  # App. B test per column
