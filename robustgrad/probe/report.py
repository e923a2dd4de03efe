"""What the probe measures: [`TailReport`][robustgrad.probe.report.TailReport], and the statistics of per-sample
gradient norms it holds (pure functions of tensors; [`robustgrad.tails`][robustgrad.tails] does the estimating)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from torch import Tensor

from robustgrad import tails
from robustgrad.tails import moments, tail_index

__all__ = ["MIN_GAUSSIAN_FRACTION", "MIN_SAMPLES", "TailReport", "fraction_from_gram", "nonfinite", "statistics"]

MIN_SAMPLES = 4
"""Smallest batch the probe accepts, and smallest sign group that gets statistics: the alpha-index
needs N = K1·K2 with K1, K2 ≥ 2 (App. B)."""

MIN_GAUSSIAN_FRACTION = 8  # Anderson-Darling critical values are tabulated for n >= 8 (robustgrad.tails)
_SIGNS = ("neg", "pos")


@dataclass(frozen=True, repr=False)
class TailReport:
    r"""Tail statistics of the per-sample gradients of one parameter group on one batch.

    Statistics that are undefined on this batch (a constant sample, a sign group with fewer than
    `MIN_SAMPLES` samples, a Gaussian fraction with N < 8 or not requested) are `None` and left
    out of [`to_dict`][robustgrad.probe.report.TailReport.to_dict].

    Attributes:
        grad_norms: `[N]` L2 norms $\|g_i\|$ of the per-sample gradients (after per-sample
            clipping when `max_grad_norm` was given).
        kurtosis: $\kappa^{1/4}$ of `grad_norms` (Sec. 2.1: $\kappa = m_4/m_2^2$;
            Gaussian 1.316), [`robustgrad.tails.kurtosis`][robustgrad.tails.moments.kurtosis].
        alpha: alpha-index of `grad_norms` (App. B, Mohammadi et al. 2015; Gaussian 2, Cauchy 1),
            [`robustgrad.tails.alpha_index`][robustgrad.tails.tail_index.alpha_index]. For a prime N the last sample is
            left out (the estimator needs N = K1·K2). `None` (like every statistic) when undefined, e.g.
            constant norms, or infinite (norms that are almost all equal).
        gaussian_fraction: fraction of `n_directions` random projections of the gradient noise
            $g_i - \bar g$ accepted as Gaussian by Anderson-Darling (App. B, Panigrahi et al.
            2019): [`robustgrad.tails.gaussian_fraction_gram`][robustgrad.tails.gaussianity.gaussian_fraction_gram] of
            the per-sample gradients' Gram matrix, the same test as
            [`robustgrad.tails.gaussian_fraction`][robustgrad.tails.gaussianity.gaussian_fraction] on the gradients
            themselves (see `GradientTailProbe`); `None` for norm-only reports.
        scalars: per named scalar $c_i$ (e.g. advantages $\hat A_i$, ratios
            $\rho_i$): `"kurtosis"` (of $c_i$), `"grad_over_scalar_kurtosis"` (of
            $\|g_i\|/|c_i|$ over $c_i \ne 0$: the paper's "actor/Â", "critic/Â",
            "actor/ratios", Sec. 3), and, for a scalar with some $c_i < 0$ (advantages), `"neg"` /
            `"pos"`: the samples with $c_i < 0$ / $c_i > 0$ (App. F), each `{"count", "kurtosis",
            "grad_kurtosis", "grad_over_scalar_kurtosis"}` (`grad_kurtosis`: of $\|g_i\|$ in that
            group); a scalar that is never negative on the batch (a likelihood ratio) has no sign split, whose
            `"neg"` group would be empty.

    Examples:
        >>> import torch
        >>> from robustgrad import GradientTailProbe
        >>> model = torch.nn.Linear(5, 1)
        >>> x, y, adv = torch.randn(64, 5), torch.randn(64), torch.randn(64)
        >>> report = GradientTailProbe(model).measure(adv * (model(x).squeeze(1) - y) ** 2,
        ...                                           scalars={"advantage": adv})
        >>> report.grad_norms.shape
        torch.Size([64])
        >>> sorted(report.scalars["advantage"])
        ['grad_over_scalar_kurtosis', 'kurtosis', 'neg', 'pos']
        >>> "advantage/neg/kurtosis" in report.to_dict()
        True
    """

    grad_norms: Tensor
    kurtosis: Optional[float]
    alpha: Optional[float]
    gaussian_fraction: Optional[float]
    scalars: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def num_samples(self) -> int:
        """N, the batch size."""
        return self.grad_norms.shape[0]

    def to_dict(self) -> dict[str, float]:
        """Flat, JSON-able statistics: `"n"`, `"kurtosis"`, `"alpha"`, `"gaussian_fraction"`,
        `"<scalar>/kurtosis"`, `"<scalar>/grad_over_scalar_kurtosis"`, `"<scalar>/neg/count"`,
        `"<scalar>/neg/kurtosis"`, ... (`None` statistics left out; counts are ints)."""
        flat: dict[str, float] = {"n": self.num_samples}
        for key in ("kurtosis", "alpha", "gaussian_fraction"):
            value = getattr(self, key)
            if value is not None:
                flat[key] = value
        for name, stats in self.scalars.items():
            for key, value in stats.items():
                if isinstance(value, dict):
                    flat.update({f"{name}/{key}/{k}": v for k, v in value.items() if v is not None})
                elif value is not None:
                    flat[f"{name}/{key}"] = value
        return flat

    def __repr__(self) -> str:
        def fmt(value: Optional[float]) -> str:
            return "None" if value is None else f"{value:.3f}"

        return (
            f"TailReport(n={self.num_samples}, kurtosis={fmt(self.kurtosis)}, alpha={fmt(self.alpha)}, "
            f"gaussian_fraction={fmt(self.gaussian_fraction)}, scalars={list(self.scalars)})"
        )


def _masked_kurtoses(x: Tensor, mask: Tensor) -> Tensor:
    r"""$\kappa^{1/4}$ (Sec. 2.1) of the masked entries of every column, in one vectorised pass.

    Column `k` gives `tails.kurtosis(x[mask[:, k], k])` (biased moments, $\kappa = m_4 /
    m_2^2$, computed on values rescaled by their largest magnitude as there), or NaN where fewer than
    `MIN_SAMPLES` entries are selected or they are constant. One pass instead of one
    [`tails.kurtosis`][robustgrad.tails.moments.kurtosis] call per subset keeps the sign split (App. F) cheap.

    Args:
        x: `[N, K]` float64 samples; entries outside the mask may be anything, even infinite.
        mask: `[N, K]` bool, the entries of each column that form its sample.

    Returns:
        `[K]` float64.
    """
    count = mask.sum(0)
    u = torch.where(mask, x, 0.0)
    u = u / u.abs().amax(0).clamp(min=torch.finfo(x.dtype).tiny)  # kappa is scale-free; avoids over/underflow
    d2 = torch.where(mask, u - u.sum(0) / count, 0.0).square()
    m2 = d2.sum(0) / count
    kappa = d2.square().sum(0) / count / m2.square()  # 0/0 = NaN for empty or constant samples
    return torch.where((count >= MIN_SAMPLES) & (m2 > 0), kappa.pow(0.25), float("nan"))


def nonfinite(x: Tensor) -> list[int]:
    """The first (up to 10) indices of NaN/Inf entries of a 1-D tensor; one reduction when there are none."""
    if math.isfinite(float(x.sum())):  # NaN and Inf propagate into the sum
        return []
    return torch.nonzero(~torch.isfinite(x)).flatten()[:10].tolist()


def _is_prime(n: int) -> bool:
    return n > 1 and all(n % d for d in range(2, math.isqrt(n) + 1))


def _alpha(norms: Tensor) -> Optional[float]:
    """Alpha-index (App. B) of finite float64 norms, `None` if they are constant; a prime N drops the last sample."""
    g = norms[:-1] if _is_prime(norms.shape[0]) else norms
    alpha = tail_index.raw_alpha_index(
        g, tail_index.largest_divisor_up_to_sqrt(g.shape[0]), 0, "median"
    )  # None: constant
    return None if alpha is None else _optional(float(alpha))


def fraction_from_gram(
    gram: Optional[Tensor], n_directions: int, level: float, generator: Optional[torch.Generator]
) -> Optional[float]:
    """[`tails.gaussian_fraction_gram`][robustgrad.tails.gaussianity.gaussian_fraction_gram] of the `[N, N]` Gram
    matrix; `None` when not requested, N < 8, or all per-sample gradients are identical (a constant Gram matrix)."""
    if gram is None or gram.shape[0] < MIN_GAUSSIAN_FRACTION:
        return None
    k = gram.detach().double()
    low, high = torch.aminmax(k)
    if not bool(high > low):
        return None
    return tails.gaussian_fraction_gram(k, n_directions, level, generator)


def _optional(value: float) -> Optional[float]:
    """`None` for an undefined (NaN) or infinite statistic: reports stay JSON-able."""
    return value if math.isfinite(value) else None


_SCALAR_KEYS = ("kurtosis", "grad_over_scalar_kurtosis")
_SIGN_KEYS = ("kurtosis", "grad_kurtosis", "grad_over_scalar_kurtosis")


def _scalar_statistics(g: Tensor, scalars: dict[str, Tensor]) -> dict[str, dict[str, Any]]:
    """Per scalar c: kurtosis of c and of g/|c|, and, when some c < 0, per sign group (App. F) of c, g and g/|c|; one
    pass for all."""
    if not scalars:
        return {}
    c = torch.stack(list(scalars.values()), 1)  # [N, S]
    grad = g[:, None].expand_as(c)
    ratio = grad / c.abs()  # infinite where c == 0, masked out
    neg, pos = c < 0, c > 0
    # eight blocks of S columns: c, g/|c| | c, g, g/|c| on c < 0 | c, g, g/|c| on c > 0
    samples = torch.cat([c, ratio, c, grad, ratio, c, grad, ratio], 1)
    masks = torch.cat([torch.ones_like(neg), c != 0, neg, neg, neg, pos, pos, pos], 1)
    values = _masked_kurtoses(samples, masks).view(8, -1).T.tolist()
    counts = torch.stack([neg.sum(0), pos.sum(0)], 1).tolist()
    out: dict[str, dict[str, Any]] = {}
    for name, v, count in zip(scalars, values, counts):
        v = [_optional(x) for x in v]
        stats: dict[str, Any] = dict(zip(_SCALAR_KEYS, v[:2]))
        if count[0]:  # a scalar that is never negative (a likelihood ratio) has no sign split
            for s, sign in enumerate(_SIGNS):
                stats[sign] = {"count": count[s], **dict(zip(_SIGN_KEYS, v[2 + 3 * s : 5 + 3 * s]))}
        out[name] = stats
    return out


def statistics(norms: Tensor, scalars: dict[str, Tensor], gaussian_fraction: Optional[float]) -> TailReport:
    """The [`TailReport`][robustgrad.probe.report.TailReport] of one group from its norms `[N]`, scalars `name -> [N]`
    and Gaussian fraction."""
    g = norms.double()
    return TailReport(
        grad_norms=norms,
        kurtosis=_optional(float(moments.raw_kurtosis(g, 0, True))),  # NaN (0/0) when the norms are constant
        alpha=_alpha(g),
        gaussian_fraction=gaussian_fraction,
        scalars=_scalar_statistics(g, scalars),
    )
