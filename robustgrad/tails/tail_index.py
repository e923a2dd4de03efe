"""Tail-index estimators (App. B): the alpha-index of Mohammadi et al. (2015) and the Hill estimator."""

from __future__ import annotations

import math
from typing import Literal, Optional

import torch

from robustgrad.tails._inputs import (
    _CENTERS,
    _MIN_N_ALPHA_INDEX,
    _MIN_N_HILL,
    ArrayLike,
    _as_float64,
    _check_int,
    _check_not_constant,
    _check_sample_size,
    _normalize_dim,
    _unit_scale,
)


def largest_divisor_up_to_sqrt(n: int) -> int:
    """The largest divisor of `n` not above √n: the default block size K1 of
    [`alpha_index`][robustgrad.tails.tail_index.alpha_index]."""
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
    r"""Tail index $\alpha$ of a symmetric $\alpha$-stable sample (Mohammadi et al., 2015).

    The estimator used by Simsekli et al. (2019) and in the paper's App. B. Split the N centred samples
    $X_1, \dots, X_N$ along `dim` into $K_2$ consecutive blocks of $K_1$ (so
    $N = K_1 K_2$) with block sums $Y_i = \sum_{j=1}^{K_1} X_{j + (i-1) K_1}$; then

    $$
    \frac{1}{\hat\alpha} = \frac{1}{\log K_1}\left(\frac{1}{K_2}\sum_{i=1}^{K_2}\log|Y_i|
        - \frac{1}{N}\sum_{j=1}^{N}\log|X_j|\right),
    $$

    because a sum of $K_1$ i.i.d. stable variables is $K_1^{1/\alpha}$ times one of them.
    (App. B prints $1/n$ before the second sum; the average over all N samples is meant.)
    Gaussian samples give about 2, Cauchy about 1; the paper applies it to per-sample gradient norms. The
    value is not clipped to $(0, 2]$: values outside it (even negative or infinite) mean the sample
    is far from the stable model.

    Choices:
      * `k1` defaults to the largest divisor of N not above $\sqrt N$ (N = 64: 8 x 8;
        N = 64,000: 250 x 256). A prime N has no such split with $K_1 \ge 2$ and raises.
      * `center="median"` (default) subtracts the sample median (mean of the two middle values for even
        N). The paper centres the samples; Simsekli et al. subtract the mean gradient, but the mean of an
        $\alpha$-stable sample does not converge for $\alpha \le 1$ (at N = 64,000,
        mean-centring reports 0.97 for $\alpha = 0.7$ and 0.99 for 0.5; median-centring 0.70 and
        0.50). `"mean"` reproduces Simsekli et al.; `None` uses `x` as given.
      * Exact zeros carry no scale information and have $\log 0 = -\infty$; they are left out of
        the averages (median-centring an odd-N sample makes its median exactly zero).

    Args:
      x: samples, any shape; a tensor or numpy array of a floating dtype.
      k1: block length $K_1$, a divisor of N with $2 \le K_1 \le N$; `None` picks the
        default above.
      dim: the sample dimension, reduced away; blocks are consecutive along it.
      center: `"median"`, `"mean"` or `None`, see above.

    Returns:
      float64 tensor $\hat\alpha$ of shape `x.shape` without `dim`, on `x`'s device.

    Raises:
      TypeError: `x` is not a floating tensor/array, or `k1` is not an int.
      ValueError: `x` is empty, 0-dim, has NaN/Inf, has N < 4 along `dim` (the smallest split with
        $K_1, K_2 \ge 2$), N is prime and `k1` is not given, `k1` does not divide N, `center`
        is unknown, `x` is constant along `dim`, or every block sum is exactly zero.

    Examples:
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
        k1 = largest_divisor_up_to_sqrt(n)
        if k1 < 2:
            k1_hint = largest_divisor_up_to_sqrt(n - 1)
            raise ValueError(
                f"{fn}: N={n} is prime, so it has no split N = K1*K2 with 2 <= K1 <= sqrt(N); drop one sample "
                f"(N={n - 1} = {k1_hint}*{(n - 1) // k1_hint}) or pass k1={n} explicitly (a single block)."
            )
    else:
        k1 = _check_int(k1, "k1", fn, 2, n)
        if n % k1:
            raise ValueError(
                f"{fn}: k1={k1} does not divide N={n}; pass a divisor of N (default: "
                f"{largest_divisor_up_to_sqrt(n)}) or trim the sample to {n - n % k1} values."
            )
    if center not in _CENTERS:
        raise ValueError(f"{fn}: center={center!r} is not one of {_CENTERS}.")
    _check_not_constant(x, dim, fn)
    alpha = raw_alpha_index(x, k1, dim, center)
    if alpha is None:
        raise ValueError(f"{fn}: every block sum of {k1} consecutive samples is exactly zero; try another k1.")
    return alpha


def raw_alpha_index(
    x: torch.Tensor, k1: int, dim: int, center: Literal["median", "mean", None]
) -> Optional[torch.Tensor]:
    """[`alpha_index`][robustgrad.tails.tail_index.alpha_index] of a sample already validated (float64, finite, `k1`
    divides N); `None` when every block sum is exactly zero (as for a constant sample)."""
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


def hill(x: ArrayLike, k: Optional[int] = None, dim: int = 0) -> torch.Tensor:
    r"""Hill estimator of the tail index of $|X|$ from its `k` largest values along `dim`.

    With the order statistics $|X|_{(1)} \ge |X|_{(2)} \ge \dots \ge |X|_{(N)}$,

    $$
    \hat\alpha = \left(\frac{1}{k}\sum_{i=1}^{k}\log|X|_{(i)} - \log|X|_{(k+1)}\right)^{-1},
    $$

    the maximum-likelihood estimate of $\alpha$ for $P(|X| > t) \propto t^{-\alpha}$ above
    $|X|_{(k+1)}$. Unlike the alpha-index it assumes no stability or symmetry (only a power-law
    tail); the samples are not centred (it is meant for magnitudes such as gradient norms). The choice
    of k trades bias (k too large reaches into the body) against variance ($\approx \alpha/\sqrt k$).

    Args:
      x: samples, any shape; a tensor or numpy array of a floating dtype.
      k: number of upper order statistics, `1 <= k <= N - 1`; `None` uses
        $\lfloor\sqrt N\rfloor$, a common rule of thumb.
      dim: the sample dimension, reduced away.

    Returns:
      float64 tensor of shape `x.shape` without `dim`, on `x`'s device.

    Raises:
      TypeError: `x` is not a floating tensor/array, or `k` is not an int.
      ValueError: `x` is empty, 0-dim, has NaN/Inf, N < 2, `k` is out of range,
        $|X|_{(k+1)} = 0$ (fewer than k + 1 non-zero values), or the k + 1 largest $|X|$
        are all equal (no tail to fit).

    Examples:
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
