"""Heavy-tail statistics of gradient samples (Garg et al., 2021, Sec. 2.1 and App. B).

Pure functions on tensors: kurtosis, the alpha-index of Mohammadi et al. (2015), the Anderson-Darling
statistic and the random-projection Gaussianity test of Panigrahi et al. (2019), plus the Hill estimator.

Conventions shared by every function here:

* **Input.** A ``torch.Tensor`` or a ``numpy.ndarray`` of a floating dtype (float16, bfloat16, float32,
  float64). Integer, bool and complex inputs raise ``TypeError``: cast them yourself (``x.double()``), so
  that a tensor of counts or labels is never mistaken for a sample. Empty and 0-dim inputs, NaN and Inf
  raise ``ValueError``.
* **Arithmetic.** Everything is computed in float64 on the input's device; tensor results are float64 on
  that device (numpy input gives CPU tensors). ``gaussian_fraction`` returns a Python ``float``.
* **Degenerate samples.** A sample that is constant along the reduced dimension has no defined kurtosis,
  alpha-index or A² (0/0): it raises ``ValueError`` rather than returning NaN.
* **Sample size.** Each estimator states its smallest N; smaller samples raise ``ValueError``.
"""

from __future__ import annotations

import math
import operator
from typing import Literal, Optional, Union

import numpy as np
import torch

__all__ = [
    "kurtosis",
    "alpha_index",
    "anderson_darling",
    "anderson_darling_critical",
    "gaussian_fraction",
    "gaussian_fraction_gram",
    "hill",
]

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


# ---------------------------------------------------------------------------------------------------------------------
# Input checks
# ---------------------------------------------------------------------------------------------------------------------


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
    """Raises if any slice is constant; ``constant`` holds one flag per slice of the input along ``dim``."""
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
    """Divides by max |x| (along ``dim``, or overall): the statistics here are scale-free, and this keeps sums and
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


# ---------------------------------------------------------------------------------------------------------------------
# Kurtosis
# ---------------------------------------------------------------------------------------------------------------------


def kurtosis(x: ArrayLike, dim: int = 0, root: bool = True) -> torch.Tensor:
    r"""Kurtosis (fourth standardised moment) of samples along ``dim``, the paper's heavy-tail measure.

    .. math::

        \kappa = \frac{m_4}{m_2^2}, \qquad m_k = \frac{1}{N}\sum_{i=1}^N (X_i - \bar X)^k,

    the biased (1/N) central moments, with no ``- 3`` (not excess kurtosis), where :math:`X_i` runs over
    ``dim``. With ``root=True`` the function returns :math:`\kappa^{1/4}`, which the paper also calls
    kurtosis: a Gaussian gives :math:`3^{1/4} \approx 1.316`; a sample of size N cannot exceed
    :math:`(N - 2 + 1/(N - 1))^{1/4}` (2.806 at N = 64, one outlier). The paper applies it to per-sample
    gradient norms.

    Args:
      x: samples, any shape; a tensor or numpy array of a floating dtype.
      dim: the sample dimension, reduced away.
      root: return :math:`\kappa^{1/4}` (the paper's convention) instead of :math:`\kappa`.

    Returns:
      float64 tensor of shape ``x.shape`` without ``dim`` (0-dim for 1-D input), on ``x``'s device.

    Raises:
      TypeError: ``x`` is not a floating tensor/array.
      ValueError: ``x`` is empty, 0-dim, has NaN/Inf, has N < 2 along ``dim`` (one value has no spread),
        or is constant along ``dim``.

    Example:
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
    return _kurtosis(x, dim, root)


def _kurtosis(x: torch.Tensor, dim: int, root: bool) -> torch.Tensor:
    """:func:`kurtosis` of a sample already validated (float64, finite, N >= 2); NaN where it is constant."""
    # Sec. 2.1 / App. B (kurtosis): kappa = m4 / m2^2, on rescaled values (kappa is scale-free), so that 4th powers
    # neither overflow (huge values) nor underflow (tiny ones).
    u = _unit_scale(x, dim)
    squares = (u - u.mean(dim, keepdim=True)).square()
    m2 = squares.mean(dim)
    m4 = squares.square().mean(dim)
    kappa = m4 / m2.square()
    return kappa.pow(0.25) if root else kappa


# ---------------------------------------------------------------------------------------------------------------------
# Alpha-index (Mohammadi et al., 2015)
# ---------------------------------------------------------------------------------------------------------------------


def _largest_divisor_up_to_sqrt(n: int) -> int:
    return max(d for d in range(1, math.isqrt(n) + 1) if n % d == 0)


def _mean_log_abs(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of log|v| over the last dimension, leaving out exact zeros; also returns the count used."""
    a = v.abs()
    count = (a > 0).sum(-1)
    total = a.log().nan_to_num_(neginf=0.0).sum(-1)  # log 0 = -inf, left out (finite v: no NaN, no +inf)
    return total / count, count


def alpha_index(
    x: ArrayLike,
    k1: Optional[int] = None,
    dim: int = 0,
    center: Literal["median", "mean", None] = "median",
) -> torch.Tensor:
    r"""Tail index :math:`\alpha` of a symmetric :math:`\alpha`-stable sample (Mohammadi et al., 2015).

    The estimator used by Simsekli et al. (2019) and in the paper's App. B. Split the N centred samples
    :math:`X_1, \dots, X_N` along ``dim`` into :math:`K_2` consecutive blocks of :math:`K_1` (so
    :math:`N = K_1 K_2`) with block sums :math:`Y_i = \sum_{j=1}^{K_1} X_{j + (i-1) K_1}`; then

    .. math::

        \frac{1}{\hat\alpha} = \frac{1}{\log K_1}\left(\frac{1}{K_2}\sum_{i=1}^{K_2}\log|Y_i|
            - \frac{1}{N}\sum_{j=1}^{N}\log|X_j|\right),

    because a sum of :math:`K_1` i.i.d. stable variables is :math:`K_1^{1/\alpha}` times one of them.
    (App. B prints :math:`1/n` before the second sum; the average over all N samples is meant.)
    Gaussian samples give about 2, Cauchy about 1; the paper applies it to per-sample gradient norms. The
    value is not clipped to :math:`(0, 2]`: values outside it (even negative or infinite) mean the sample
    is far from the stable model.

    Choices:
      * ``k1`` defaults to the largest divisor of N not above :math:`\sqrt N` (N = 64: 8 x 8;
        N = 64,000: 250 x 256). A prime N has no such split with :math:`K_1 \ge 2` and raises.
      * ``center="median"`` (default) subtracts the sample median (mean of the two middle values for even
        N). The paper centres the samples; Simsekli et al. subtract the mean gradient, but the mean of an
        :math:`\alpha`-stable sample does not converge for :math:`\alpha \le 1` (at N = 64,000,
        mean-centring reports 0.97 for :math:`\alpha = 0.7` and 0.99 for 0.5; median-centring 0.70 and
        0.50). ``"mean"`` reproduces Simsekli et al.; ``None`` uses ``x`` as given.
      * Exact zeros carry no scale information and have :math:`\log 0 = -\infty`; they are left out of
        the averages (median-centring an odd-N sample makes its median exactly zero).

    Args:
      x: samples, any shape; a tensor or numpy array of a floating dtype.
      k1: block length :math:`K_1`, a divisor of N with :math:`2 \le K_1 \le N`; ``None`` picks the
        default above.
      dim: the sample dimension, reduced away; blocks are consecutive along it.
      center: ``"median"``, ``"mean"`` or ``None``, see above.

    Returns:
      float64 tensor :math:`\hat\alpha` of shape ``x.shape`` without ``dim``, on ``x``'s device.

    Raises:
      TypeError: ``x`` is not a floating tensor/array, or ``k1`` is not an int.
      ValueError: ``x`` is empty, 0-dim, has NaN/Inf, has N < 4 along ``dim`` (the smallest split with
        :math:`K_1, K_2 \ge 2`), N is prime and ``k1`` is not given, ``k1`` does not divide N, ``center``
        is unknown, ``x`` is constant along ``dim``, or every block sum is exactly zero.

    Example:
      >>> import torch
      >>> from robustgrad.tails import alpha_index
      >>> g = torch.Generator().manual_seed(0)
      >>> x = torch.randn(64_000, generator=g, dtype=torch.float64)
      >>> round(alpha_index(x).item(), 1)  # Gaussian: alpha = 2
      2.0

    References:
      Mohammadi, Mohammadpour and Ogata, 2015, On estimating the tail index and the spectral measure of
      multivariate alpha-stable distributions, Metrika 78(5), 549-561.

      Simsekli, Sagun and Gurbuzbalaban, 2019, A Tail-Index Analysis of Stochastic Gradient Noise in Deep
      Neural Networks, ICML (https://arxiv.org/abs/1901.06053).
    """
    fn = "alpha_index"
    x = _as_float64(x, fn)
    dim = _normalize_dim(x, dim, fn)
    n = x.shape[dim]
    _check_sample_size(n, _MIN_N_ALPHA_INDEX, fn, dim, "the smallest split N = K1*K2 with K1, K2 >= 2 is 2*2")
    if k1 is None:
        k1 = _largest_divisor_up_to_sqrt(n)
        if k1 < 2:
            k1_hint = _largest_divisor_up_to_sqrt(n - 1)
            raise ValueError(
                f"{fn}: N={n} is prime, so it has no split N = K1*K2 with 2 <= K1 <= sqrt(N); drop one sample "
                f"(N={n - 1} = {k1_hint}*{(n - 1) // k1_hint}) or pass k1={n} explicitly (a single block)."
            )
    else:
        k1 = _check_int(k1, "k1", fn, 2, n)
        if n % k1:
            raise ValueError(
                f"{fn}: k1={k1} does not divide N={n}; pass a divisor of N (default: "
                f"{_largest_divisor_up_to_sqrt(n)}) or trim the sample to {n - n % k1} values."
            )
    if center not in _CENTERS:
        raise ValueError(f"{fn}: center={center!r} is not one of {_CENTERS}.")
    _check_not_constant(x, dim, fn)
    alpha = _alpha_index(x, k1, dim, center)
    if alpha is None:
        raise ValueError(f"{fn}: every block sum of {k1} consecutive samples is exactly zero; try another k1.")
    return alpha


def _alpha_index(x: torch.Tensor, k1: int, dim: int, center: Literal["median", "mean", None]) -> Optional[torch.Tensor]:
    """:func:`alpha_index` of a sample already validated (float64, finite, ``k1`` divides N); ``None`` when
    every block sum is exactly zero (as for a constant sample)."""
    n = x.shape[dim]
    samples = _unit_scale(x.movedim(dim, -1), -1)  # the estimate is scale-free; this avoids overflow in the sums
    if center == "median":
        middle = samples.sort(dim=-1).values[..., (n - 1) // 2 : n // 2 + 1]  # one or two middle values
        samples = samples - middle.mean(-1, keepdim=True)
    elif center == "mean":
        samples = samples - samples.mean(-1, keepdim=True)
    block_sums = samples.reshape(*samples.shape[:-1], n // k1, k1).sum(-1)
    # App. B: 1/alpha = (mean log|Y_i| - mean log|X_j|) / log K1.
    mean_log_y, count_y = _mean_log_abs(block_sums)
    mean_log_x, _ = _mean_log_abs(samples)
    if not bool(count_y.all()):
        return None
    return math.log(k1) / (mean_log_y - mean_log_x)


# ---------------------------------------------------------------------------------------------------------------------
# Anderson-Darling and the random-projection Gaussianity test
# ---------------------------------------------------------------------------------------------------------------------


def _anderson_darling(x: torch.Tensor, dim: int, fn: str) -> torch.Tensor:
    """A^2 along ``dim`` of a validated float64 tensor."""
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
    r"""Anderson-Darling statistic :math:`A^2` for normality, mean and variance estimated, along ``dim``.

    With the sorted sample :math:`X_{(1)} \le \dots \le X_{(N)}` standardised as
    :math:`w_{(i)} = (X_{(i)} - \bar X)/s` (:math:`s` with ``ddof = 1``) and :math:`\Phi` the standard
    normal CDF,

    .. math::

        A^2 = -N - \frac{1}{N}\sum_{i=1}^{N}(2i - 1)
              \left[\log\Phi(w_{(i)}) + \log\left(1 - \Phi(w_{(N+1-i)})\right)\right].

    Equal to ``scipy.stats.anderson(column, dist='norm').statistic`` per column (to ~1e-12), vectorised.
    Reject normality at level :math:`a` when :math:`A^2` exceeds ``anderson_darling_critical(N, a)``.

    Args:
      x: samples, any shape; a tensor or numpy array of a floating dtype.
      dim: the sample dimension, reduced away.

    Returns:
      float64 tensor of shape ``x.shape`` without ``dim``, on ``x``'s device.

    Raises:
      TypeError: ``x`` is not a floating tensor/array.
      ValueError: ``x`` is empty, 0-dim, has NaN/Inf, has N < 8 along ``dim`` (the critical values are
        tabulated for n >= 8, as in R's ``nortest::ad.test``), or is constant along ``dim``.

    Example:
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
    r"""Critical value of :math:`A^2` (normal, mean and variance estimated) at significance ``level``.

    .. math::

        A^2_{\mathrm{crit}}(n, a) = \frac{A^2_\infty(a)}{1 + 0.75/n + 2.25/n^2},

    with :math:`A^2_\infty` = 0.561, 0.631, 0.752, 0.873, 1.035 for :math:`a` = 0.15, 0.10, 0.05, 0.025,
    0.01 (Stephens, 1986, Table 4.7; the same table as ``scipy.stats.anderson``, which rounds the result
    to three decimals). At n = 64 and the 5% level: 0.743.

    Args:
      n: sample size, at least 8 (the table's range of validity).
      level: significance level, one of 0.15, 0.10, 0.05, 0.025, 0.01.

    Returns:
      The critical value as a float.

    Raises:
      TypeError: ``n`` is not an int.
      ValueError: ``n`` < 8, or ``level`` is not in the table.

    Example:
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
    r"""Fraction of random 1-D projections of ``samples`` that pass the Anderson-Darling normality test.

    The Gaussianity test of Panigrahi et al. (2019) as the paper uses it (App. B): centre the samples
    :math:`G \in \mathbb{R}^{N \times D}` (e.g. N per-sample gradients of D parameters), draw
    :math:`M` = ``n_directions`` directions :math:`u_k` uniformly on the unit sphere, and report

    .. math::

        \frac{1}{M}\sum_{k=1}^{M} \mathbb{1}\left[A^2\big((G - \bar G)\,u_k\big) < A^2_{\mathrm{crit}}(N, a)\right].

    Gaussian noise gives about :math:`1 - a`; heavy-tailed noise gives less. One matmul
    ``[N, D] @ [D, M]`` and the vectorised :math:`A^2` over the M columns; memory is
    :math:`O((N + M) D)` float64.

    Args:
      samples: tensor or numpy array of shape ``[N, D]``, floating dtype, N >= 8.
      n_directions: number of random directions M (Panigrahi et al. use 1000).
      level: significance level of each test, one of 0.15, 0.10, 0.05, 0.025, 0.01.
      generator: ``torch.Generator`` for the directions (seed it for reproducible fractions). The
        directions are ``torch.randn(D, M, generator=generator)`` (float32 draws, used in float64), made
        on the generator's device and moved to ``samples``' device; ``None`` uses the global RNG of
        ``samples``' device.

    Returns:
      The fraction of accepted directions, a Python float in [0, 1].

    Raises:
      TypeError: ``samples`` is not a floating tensor/array, or ``generator`` is not a ``torch.Generator``.
      ValueError: ``samples`` is not 2-D, is empty or has NaN/Inf, N < 8, ``n_directions`` < 1, ``level``
        is not tabulated, or all N samples are identical (every projection constant).

    Example:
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


# ---------------------------------------------------------------------------------------------------------------------
# Hill estimator
# ---------------------------------------------------------------------------------------------------------------------


def gaussian_fraction_gram(
    gram: ArrayLike,
    n_directions: int = 100,
    level: float = 0.05,
    generator: Optional[torch.Generator] = None,
) -> float:
    r""":func:`gaussian_fraction` from the ``N x N`` Gram matrix of the samples, with no ``D``-sized draw.

    For a Gaussian direction :math:`u \sim \mathcal N(0, I_D)` the projections of the centred samples
    :math:`C = G - \bar G` are :math:`Cu \sim \mathcal N(0, CC^\top)`. So drawing
    :math:`L z` with :math:`LL^\top = CC^\top = HKH` (:math:`K = GG^\top`, :math:`H = I - \tfrac{1}{N}\mathbf 1\mathbf 1^\top`)
    and :math:`z \sim \mathcal N(0, I_N)` gives projections with exactly the law of Panigrahi et al.'s
    test (App. B) — the same test, at ``O(N^3 + N^2 M)`` instead of ``O(NDM)`` once ``K`` is known.
    :class:`~robustgrad.GradientTailProbe` gets ``K`` of per-sample gradients layer by layer without
    forming them.

    Args:
      gram: ``[N, N]`` symmetric positive semi-definite matrix ``K = G G^T`` of the (uncentred) samples.
      n_directions: number of random directions M.
      level: significance level of each test (as :func:`anderson_darling_critical`).
      generator: ``torch.Generator`` for the draws (on ``gram``'s device, or ``None``).

    Returns:
      The fraction of accepted directions, a Python float in [0, 1].

    Raises:
      TypeError: ``gram`` is not a floating tensor/array.
      ValueError: ``gram`` is not square, N < 8, has NaN/Inf, or is constant after centring (identical samples).

    Example:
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


def hill(x: ArrayLike, k: Optional[int] = None, dim: int = 0) -> torch.Tensor:
    r"""Hill estimator of the tail index of :math:`|X|` from its ``k`` largest values along ``dim``.

    With the order statistics :math:`|X|_{(1)} \ge |X|_{(2)} \ge \dots \ge |X|_{(N)}`,

    .. math::

        \hat\alpha = \left(\frac{1}{k}\sum_{i=1}^{k}\log|X|_{(i)} - \log|X|_{(k+1)}\right)^{-1},

    the maximum-likelihood estimate of :math:`\alpha` for :math:`P(|X| > t) \propto t^{-\alpha}` above
    :math:`|X|_{(k+1)}`. Unlike the alpha-index it assumes no stability or symmetry (only a power-law
    tail); the samples are not centred (it is meant for magnitudes such as gradient norms). The choice
    of k trades bias (k too large reaches into the body) against variance (:math:`\approx \alpha/\sqrt k`).

    Args:
      x: samples, any shape; a tensor or numpy array of a floating dtype.
      k: number of upper order statistics, ``1 <= k <= N - 1``; ``None`` uses
        :math:`\lfloor\sqrt N\rfloor`, a common rule of thumb.
      dim: the sample dimension, reduced away.

    Returns:
      float64 tensor of shape ``x.shape`` without ``dim``, on ``x``'s device.

    Raises:
      TypeError: ``x`` is not a floating tensor/array, or ``k`` is not an int.
      ValueError: ``x`` is empty, 0-dim, has NaN/Inf, N < 2, ``k`` is out of range,
        :math:`|X|_{(k+1)} = 0` (fewer than k + 1 non-zero values), or the k + 1 largest :math:`|X|`
        are all equal (no tail to fit).

    Example:
      >>> import torch
      >>> from robustgrad.tails import hill
      >>> x = torch.tensor([8.0, 4.0, 2.0, 1.0])  # k = 2: 1 / (mean(log 8, log 4) - log 2) = 1 / (1.5 log 2)
      >>> round(hill(x, k=2).item(), 4)
      0.9618

    References:
      Hill, 1975, A Simple General Approach to Inference About the Tail of a Distribution, Annals of
      Statistics 3(5), 1163-1174.
    """
    fn = "hill"
    x = _as_float64(x, fn)
    dim = _normalize_dim(x, dim, fn)
    n = x.shape[dim]
    _check_sample_size(n, _MIN_N_HILL, fn, dim, "k largest values plus the threshold value need k + 1 >= 2")
    k = math.isqrt(n) if k is None else _check_int(k, "k", fn, 1, n - 1)
    top = x.abs().movedim(dim, -1).topk(k + 1, dim=-1).values  # descending: |X|_(1) ... |X|_(k+1)
    threshold = top[..., k]
    if bool((threshold == 0).any()):
        raise ValueError(f"{fn}: |X|_(k+1) is 0 for k={k}: fewer than k + 1 non-zero values; reduce k.")
    if bool((top[..., 0] == threshold).any()):
        raise ValueError(f"{fn}: the {k + 1} largest |X| are all equal, so there is no tail to fit; increase k.")
    # Hill (1975): 1/alpha = mean_{i<=k} log|X|_(i) - log|X|_(k+1).
    return 1.0 / (top[..., :k].log().mean(-1) - threshold.log())
