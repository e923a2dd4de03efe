"""Advantage estimation and advantage clipping (Garg et al., ICML 2021, Sec. 3 and 4.1).

Three pieces:

- [`gae`][robustgrad.advantages.gae] computes GAE(γ, λ) advantages over a time-major rollout, bootstrapping at
  truncations and not at terminations.
- [`clip_advantages`][robustgrad.advantages.clip_advantages] clamps advantages to fixed bounds or to a robust automatic
  threshold (`auto_threshold`).
- [`AdvantageClipping`][robustgrad.advantages.AdvantageClipping] wraps any advantage estimator and clips what it
  returns. That is its only job.

The paper finds that on-policy heavy tails in PPO's gradients come from the advantages, mostly
from the negative ones (Sec. 3, App. G). Clipping the negative advantages at a threshold tuned
per environment improved 5 of 8 MuJoCo tasks (Sec. 4.1, App. I). `"auto"` removes that tuning
step: the threshold is set from the median and the MAD, so outliers do not move it, and Gaussian
advantages are left untouched.

References:
    Schulman, Moritz, Levine, Jordan, Abbeel. High-dimensional continuous control using generalized
    advantage estimation. arXiv:1506.02438 (2015b).
    Garg, Zhanson, Parisotto, Prasad, Kolter, Lipton, Balakrishnan, Salakhutdinov, Ravikumar. On proximal
    policy optimization's heavy-tailed gradients. ICML 2021.
"""

from __future__ import annotations

import functools
import numbers
from typing import Any, Callable, Literal, Optional, Union

import torch
from torch import Tensor

__all__ = [
    "AUTO_K",
    "AdvantageClipping",
    "auto_threshold",
    "clip_advantages",
    "gae",
]

Bound = Union[None, float, Literal["auto"]]

#: Multiplier k of the robust scale in the ``"auto"`` threshold ``median ± k·σ̂``. At k = 4 an
#: N(0, 1) batch of 2048 loses 0.004% of its samples on one side (about 0.08 samples). 92% of such
#: batches are not changed at all. A planted heavy tail is still cut: 5% |Cauchy| outliers take the
#: kurtosis from about 900 to 4.8. k = 3, the usual Hampel identifier, clips 0.14% of Gaussian
#: samples and changes 93% of Gaussian batches (by 0.4σ at the median).
AUTO_K: float = 4.0

#: Maps the MAD to σ for Gaussian data: 1 / Φ⁻¹(3/4). With it, 1.4826·MAD estimates σ.
_MAD_TO_SIGMA: float = 1.4826022185056018

_ALLOWED_BOUNDS = "None, a real number, or 'auto'"


# --------------------------------------------------------------------------------------------------
# GAE
# --------------------------------------------------------------------------------------------------


def gae(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    truncated: Tensor,
    *,
    gamma: float = 0.99,
    lam: float = 0.95,
) -> Tensor:
    r"""Generalized advantage estimation, GAE(γ, λ) (Schulman et al. 2015b, Eq. 16).

    $$
    \delta_t = r_t + \gamma (1 - \mathrm{term}_t)\, V(s_{t+1}) - V(s_t), \qquad
    \hat A_t = \delta_t + \gamma\lambda (1 - \mathrm{done}_t)\, \hat A_{t+1},
    $$

    where $\mathrm{done}_t = \mathrm{term}_t \lor \mathrm{trunc}_t$ and
    $\hat A_T = 0$. Within an episode this equals Eq. 16,
    $\hat A_t = \sum_{l \ge 0} (\gamma\lambda)^l \delta_{t+l}$.

    A truncation (time limit) bootstraps from `next_values`, which there holds V(final
    observation). A termination does not bootstrap: `next_values` is not read at terminated
    steps, so it may hold anything there, including NaN. When both flags are set, the step counts
    as terminated. At the last step, `next_values[-1]` bootstraps the end of the rollout unless
    that step terminated.

    Args:
        rewards: r_t, shape `[T]` or `[T, E]` (time-major, E parallel envs), floating point.
        values: V(s_t), same shape as `rewards`.
        next_values: V(s_{t+1}), where s_{t+1} is the observation that followed step t. At a
            truncation it is V(final observation of the episode), not V(reset observation). Same
            shape.
        terminated: bool (or 0/1) flags, step t ended the episode in a terminal state. Same shape.
        truncated: bool (or 0/1) flags, step t ended the episode by truncation. Same shape.
        gamma: discount γ in [0, 1].
        lam: GAE parameter λ in [0, 1]. λ = 0 gives δ_t. λ = 1 gives discounted returns minus values.

    Returns:
        Advantages Â, with the shape, dtype and device of `rewards` (`values` and `next_values` are cast to
            that dtype); autograd flows through when the inputs require grad.

    Raises:
        TypeError: an input is not a tensor, the value tensors are not floating point, or
            gamma/lam is not a real number.
        ValueError: shapes or devices differ, a flag holds something other than 0/1, gamma/lam is
            outside [0, 1], or rewards/values/next_values (where it is read) are not finite.

    Examples:
        One episode of three steps that terminates. γ = 0.5, λ = 1, V = 0:

        >>> import torch
        >>> from robustgrad import gae
        >>> r = torch.tensor([1.0, 1.0, 1.0])
        >>> v = torch.zeros(3)
        >>> term = torch.tensor([False, False, True])
        >>> gae(r, v, v, term, torch.zeros(3, dtype=torch.bool), gamma=0.5, lam=1.0)
        tensor([1.7500, 1.5000, 1.0000])

        A truncation at step 0 that bootstraps from V(final observation) = 2:

        >>> gae(torch.tensor([1.0, 1.0]), torch.zeros(2), torch.tensor([2.0, 0.0]),
        ...     torch.tensor([False, True]), torch.tensor([True, False]), gamma=0.5, lam=1.0)
        tensor([2., 1.])
    """
    _check_unit_interval("gamma", gamma)
    _check_unit_interval("lam", lam)
    for name, x in (("rewards", rewards), ("values", values), ("next_values", next_values)):
        if not isinstance(x, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}; wrap it with torch.as_tensor")
        if not x.is_floating_point():
            raise TypeError(f"{name} must have a floating-point dtype, got {x.dtype}; cast it with .float()")
    if rewards.ndim not in (1, 2):
        raise ValueError(f"rewards must have shape [T] or [T, E], got shape {tuple(rewards.shape)}")
    term = _as_flags("terminated", terminated, rewards)
    trunc = _as_flags("truncated", truncated, rewards)
    for name, x in (("values", values), ("next_values", next_values)):
        _check_like(name, x, rewards)
    values = values.to(rewards.dtype)
    next_values = next_values.to(rewards.dtype)
    _check_finite("rewards", rewards)
    _check_finite("values", values)
    _check_finite("next_values", next_values, where=~term, note=" at non-terminated steps")

    # δ_t for all t at once. torch.where, not a multiply, so that next_values at terminated steps
    # (which may be NaN) is never read.
    bootstrap = torch.where(term, torch.zeros((), dtype=rewards.dtype, device=rewards.device), next_values)
    delta = rewards + gamma * bootstrap - values
    # γλ(1 − done_t): carries Â_{t+1} back to t only inside an episode.
    carry = (gamma * lam) * (~(term | trunc)).to(rewards.dtype)

    if delta.shape[0] == 0:
        return delta

    # Reverse scan Â_t = δ_t + carry_t · Â_{t+1}, starting from Â_T = 0: one fused op per step,
    # vectorised over the E envs.
    deltas, carries = delta.unbind(0), carry.unbind(0)
    advantages = list(deltas)  # overwritten below, from the last step back
    next_adv = torch.zeros_like(deltas[0])
    for t in range(len(deltas) - 1, -1, -1):
        next_adv = torch.addcmul(deltas[t], carries[t], next_adv)
        advantages[t] = next_adv
    return torch.stack(advantages)


def _check_unit_interval(name: str, x: Any) -> None:
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        raise TypeError(f"{name} must be a real number in [0, 1], got {x!r} of type {type(x).__name__}")
    if not 0.0 <= x <= 1.0:  # type: ignore[operator]  # typeshed's numbers.Real lacks float's reflected <=
        raise ValueError(f"{name} must be in [0, 1], got {x}")


def _check_like(name: str, x: Tensor, ref: Tensor) -> None:
    if x.shape != ref.shape:
        raise ValueError(
            f"{name} must have the shape of rewards {tuple(ref.shape)}, got {tuple(x.shape)}; "
            "all inputs are time-major [T] or [T, E] (squeeze a trailing critic dimension)"
        )
    if x.device != ref.device:
        raise ValueError(f"{name} is on {x.device} but rewards is on {ref.device}; move them to one device")


def _as_flags(name: str, x: Any, ref: Tensor) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of bool or 0/1 flags, got {type(x).__name__}")
    _check_like(name, x, ref)
    if x.dtype == torch.bool:
        return x
    if x.is_complex() or not bool(((x == 0) | (x == 1)).all()):
        raise ValueError(f"{name} must hold bool or 0/1 flags, got values outside {{0, 1}} (dtype {x.dtype})")
    return x != 0


def _check_finite(name: str, x: Tensor, where: Optional[Tensor] = None, note: str = "") -> None:
    bad = ~torch.isfinite(x)
    if where is not None:
        bad &= where
    n_bad = int(bad.sum())
    if n_bad:
        raise ValueError(f"{name} must be finite{note}, got {n_bad} NaN/inf value(s) out of {x.numel()}")


# --------------------------------------------------------------------------------------------------
# Clipping
# --------------------------------------------------------------------------------------------------


def auto_threshold(adv: Tensor, side: Literal["lower", "upper"] = "lower") -> float:
    r"""The automatic clipping threshold `median ∓ k·σ̂`, computed over all elements of `adv`.

    $$
    \tau_{\mathrm{lower}} = m - k \cdot 1.4826\,\mathrm{MAD}, \qquad
    \tau_{\mathrm{upper}} = m + k \cdot 1.4826\,\mathrm{MAD}, \qquad
    m = \mathrm{median}(A), \quad \mathrm{MAD} = \mathrm{median}(|A - m|),
    $$

    with k = `AUTO_K` = 4. The factor 1.4826 = 1/Φ⁻¹(3/4) makes 1.4826·MAD estimate σ for
    Gaussian data. The median and the MAD have a 50% breakdown point, so a heavy tail hardly moves
    the threshold. The mean and the standard deviation would follow the outliers. The median is
    the midpoint of the two middle values when the count is even.

    If MAD = 0, more than half of the advantages are equal and there is no scale to measure. The
    threshold is then the extreme value on that side (`adv.min()` or `adv.max()`), so nothing
    gets clipped.

    Args:
        adv: advantages, any shape, floating point, finite, non-empty.
        side: `"lower"` (the paper's choice, since negative advantages carry the heavy tail) or
            `"upper"`.

    Returns:
        The threshold as a Python float, ready to log.

    Raises:
        TypeError: `adv` is not a floating-point tensor.
        ValueError: `adv` is empty or not finite, or `side` is not `"lower"`/`"upper"`.

    Examples:
        >>> import torch
        >>> from robustgrad.advantages import auto_threshold
        >>> adv = torch.linspace(-1.0, 1.0, 101, dtype=torch.float64)  # median 0, MAD 0.5
        >>> adv[0] = -50.0  # an outlier moves neither the median nor the MAD
        >>> round(auto_threshold(adv), 4)  # -4 · 1.4826 · 0.5
        -2.9652
        >>> round(auto_threshold(adv, side="upper"), 4)
        2.9652
    """
    if side not in ("lower", "upper"):
        raise ValueError(f"side must be one of 'lower', 'upper'; got {side!r}")
    _check_advantages(adv)
    return _auto_threshold(adv, side)


def _auto_threshold(adv: Tensor, side: str) -> float:
    x = adv.detach().reshape(-1)
    m = _median(x)
    mad = _median((x - m).abs())
    if float(mad) == 0.0:  # more than half of the values tie: no scale, no clipping
        return float(x.min() if side == "lower" else x.max())
    half_width = AUTO_K * _MAD_TO_SIGMA * mad
    return float(m - half_width if side == "lower" else m + half_width)


def _median(x: Tensor) -> Tensor:
    """Median of a 1-D tensor: the midpoint of the two middle values when the count is even."""
    n = x.numel()
    lo = x.kthvalue((n + 1) // 2).values
    hi = x.kthvalue(n // 2 + 1).values
    return (lo + hi) / 2


def clip_advantages(adv: Tensor, lower: Bound = None, upper: Bound = None) -> Tensor:
    """Clamp advantages to `[lower, upper]`. A bound can be a number, `"auto"` or `None`.

    The paper (Sec. 4.1) clips only the negative advantages, the ones that carry the heavy tail,
    at a threshold tuned per environment. `lower="auto"` does the same with no tuning: the
    threshold comes from `auto_threshold`, median − 4·1.4826·MAD over all of `adv`. On
    Gaussian advantages this is a no-op in all but a few batches. `upper="auto"` is the mirror
    image, median + 4·1.4826·MAD.

    Args:
        adv: advantages, any shape (e.g. `[T]` or `[T, E]`), floating point, finite, non-empty.
        lower: the lowest advantage to keep. `None` means no lower bound, `"auto"` means
            `auto_threshold` with `side="lower"`.
        upper: the highest advantage to keep. `None` means no upper bound, `"auto"` means
            `auto_threshold` with `side="upper"`.

    Returns:
        A new tensor with the shape, dtype and device of `adv`. When both bounds are `None` it is
        a copy, so a config can turn clipping off without a separate code path.

    Raises:
        TypeError: `adv` is not a floating-point tensor, or a bound is neither a real number, a
            string nor None.
        ValueError: a bound is a string other than `"auto"` or is NaN, the resolved lower bound
            is above the upper one, or `adv` is empty or not finite.

    Examples:
        >>> import torch
        >>> from robustgrad import clip_advantages
        >>> clip_advantages(torch.tensor([-3.0, -1.0, 0.0, 2.0]), lower=-2.0)
        tensor([-2., -1.,  0.,  2.])
        >>> adv = torch.linspace(-1.0, 1.0, 101, dtype=torch.float64)
        >>> adv[0] = -50.0
        >>> clipped = clip_advantages(adv, lower="auto")
        >>> round(clipped.min().item(), 4), bool((clipped[1:] == adv[1:]).all())
        (-2.9652, True)
    """
    _check_bound("lower", lower)
    _check_bound("upper", upper)
    _check_advantages(adv)
    clipped, _, _ = _clip(adv, lower, upper)
    return clipped


def _clip(adv: Tensor, lower: Bound, upper: Bound) -> tuple[Tensor, Optional[float], Optional[float]]:
    """Clamp validated `adv` to validated bounds; also return the bounds that were used."""
    lo = _auto_threshold(adv, "lower") if lower == "auto" else (None if lower is None else float(lower))
    hi = _auto_threshold(adv, "upper") if upper == "auto" else (None if upper is None else float(upper))
    if lo is not None and hi is not None and lo > hi:
        raise ValueError(
            f"lower must not exceed upper, got lower={lo} and upper={hi} (from lower={lower!r}, upper={upper!r})"
        )
    if lo is None and hi is None:
        return adv.clone(), None, None
    return adv.clamp(min=lo, max=hi), lo, hi


def _check_bound(name: str, value: Any) -> None:
    if value is None:
        return
    if isinstance(value, str):
        if value != "auto":
            raise ValueError(f"{name} must be {_ALLOWED_BOUNDS}; got the string {value!r} (allowed strings: 'auto')")
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be {_ALLOWED_BOUNDS}; got {value!r} of type {type(value).__name__}")
    if value != value:  # NaN
        raise ValueError(f"{name} must be {_ALLOWED_BOUNDS}; got NaN")


def _check_advantages(adv: Any) -> None:
    if not isinstance(adv, Tensor):
        raise TypeError(f"adv must be a torch.Tensor, got {type(adv).__name__}; wrap it with torch.as_tensor")
    if not adv.is_floating_point():
        raise TypeError(f"adv must have a floating-point dtype, got {adv.dtype}; cast it with .float()")
    if adv.numel() == 0:
        raise ValueError(f"adv must be non-empty, got shape {tuple(adv.shape)}")
    _check_finite("adv", adv)


# --------------------------------------------------------------------------------------------------
# Wrapper
# --------------------------------------------------------------------------------------------------


class AdvantageClipping:
    """Wraps an advantage estimator and clamps what it returns, like
    [`clip_advantages`][robustgrad.advantages.clip_advantages].

    The wrapper has one job, clipping. It calls `estimator(*args, **kwargs)` unchanged and
    clamps the result. With the default `lower="auto"` it follows the paper's recipe (Sec. 4.1),
    clipping the negative outliers, with the `auto_threshold` rule in place of a threshold
    tuned per environment.

    After each call, three attributes hold what PPO logs:

    - `last_lower`, `last_upper`: the bounds used as floats, `None` if unset. With
      `"auto"` they are the thresholds computed on that batch.
    - `last_clip_fraction`: the fraction of advantages that fell outside the bounds and were
      changed.

    All three are `None` before the first call.

    Args:
        estimator: any callable that returns an advantage tensor, e.g. [`gae`][robustgrad.advantages.gae] or
            `functools.partial(gae, gamma=0.99, lam=0.95)`.
        lower: `None`, a real number, or `"auto"`. The default is `"auto"`.
        upper: `None`, a real number, or `"auto"`. The default is `None`.

    Raises:
        TypeError: `estimator` is not callable, or a bound has the wrong type.
        ValueError: a bound is a string other than `"auto"` or is NaN, both bounds are None, or
            `lower > upper` (checked here for numbers, and on each call for `"auto"`).

    Examples:
        >>> import functools, torch
        >>> from robustgrad import AdvantageClipping, gae
        >>> estimate = AdvantageClipping(functools.partial(gae, gamma=0.5, lam=1.0), lower=-0.5)
        >>> estimate
        AdvantageClipping(partial(gae, gamma=0.5, lam=1.0), lower=-0.5, upper=None)
        >>> r = torch.tensor([1.0, -2.0, 1.0])
        >>> no = torch.zeros(3, dtype=torch.bool)
        >>> estimate(r, torch.zeros(3), torch.zeros(3), torch.tensor([False, False, True]), no)
        tensor([ 0.2500, -0.5000,  1.0000])
        >>> estimate.last_lower, estimate.last_clip_fraction
        (-0.5, 0.3333333333333333)

    Change logs:
        v0.1.0: initially added.
    """

    def __init__(self, estimator: Callable[..., Tensor], lower: Bound = "auto", upper: Bound = None) -> None:
        if not callable(estimator):
            raise TypeError(
                f"estimator must be callable (e.g. robustgrad.gae), "
                f"got {estimator!r} of type {type(estimator).__name__}"
            )
        _check_bound("lower", lower)
        _check_bound("upper", upper)
        if lower is None and upper is None:
            raise ValueError(
                "AdvantageClipping needs at least one bound, got lower=None and upper=None; "
                "pass lower='auto' (the paper clips negative advantages) or a number"
            )
        if isinstance(lower, numbers.Real) and isinstance(upper, numbers.Real) and lower > upper:
            raise ValueError(f"lower must not exceed upper, got lower={lower} and upper={upper}")
        self.estimator = estimator
        self.lower = lower
        self.upper = upper
        self.last_lower: Optional[float] = None
        self.last_upper: Optional[float] = None
        self.last_clip_fraction: Optional[float] = None

    def __call__(self, *args: Any, **kwargs: Any) -> Tensor:
        """Run the estimator with the given arguments and return its advantages, clipped."""
        adv = self.estimator(*args, **kwargs)
        if not isinstance(adv, Tensor):
            raise TypeError(
                f"the estimator {_describe(self.estimator)} returned {type(adv).__name__}, "
                "expected a torch.Tensor of advantages"
            )
        _check_advantages(adv)
        clipped, lo, hi = _clip(adv, self.lower, self.upper)
        self.last_lower, self.last_upper = lo, hi
        self.last_clip_fraction = int((clipped != adv).sum()) / adv.numel()  # those strictly outside the bounds
        return clipped

    def __repr__(self) -> str:
        return f"{type(self).__name__}({_describe(self.estimator)}, lower={self.lower!r}, upper={self.upper!r})"


def _describe(fn: Callable[..., Any]) -> str:
    """A short readable name for a callable: `gae`, `partial(gae, gamma=0.99)`, or its repr."""
    if isinstance(fn, functools.partial):
        parts = [_describe(fn.func)] + [repr(a) for a in fn.args] + [f"{k}={v!r}" for k, v in fn.keywords.items()]
        return f"partial({', '.join(parts)})"
    return getattr(fn, "__qualname__", None) or repr(fn)
