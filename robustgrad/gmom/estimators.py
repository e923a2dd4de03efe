r"""Robust estimators of a minibatch gradient, as one table: [`ESTIMATORS`][robustgrad.gmom.estimators.ESTIMATORS].

Each entry ([`Spec`][robustgrad.gmom.estimators.Spec]) is an estimator's name, its kind, its pure function, its
options (defaults and checks) and its label for records. Everything else reads the table:
[`RobustOptimizer`][robustgrad.gmom.optimizer.RobustOptimizer]'s dispatch and per-group options, the PPO's
`--aggregator` choices and its checks, `RobustPPO`, and the results' row labels. A new estimator is one entry here
(and its oracle test); nothing outside this module names an estimator.

The kinds:

- `"mean"`: the minibatch mean $\frac1N\sum_n g_n$ (the reference), from one backward of the mean loss;
- `"block"`: a function of the `b` block means `[b, D]` → `[D]`, the blocks contiguous and split like
  `torch.tensor_split`, each block mean through its own inner optimizer (Sec. 5, Alg. 1). The `geometric`
  one (the geometric median) aggregates all coordinates of a unit together, so `scope` applies to it and it
  runs on the blocks' Gram matrix when the inner step only rescales; the others act on each coordinate alone;
- `"per-sample"`: a function of the `N` per-sample gradient norms → `N` weights, the estimate
  $\frac1N\sum_n w_n g_n$ (one backward for the norms, one weighted backward).

Importing this module imports no torch (the CLI's `--help` reads the table); the functions take tensors.

References:
    Minsker (2015), geometric median-of-means; Yin et al. (2018), coordinate-wise median and trimmed mean of
    gradients; Abadi et al. (2016) and Andrew et al. (2021), per-sample clipping at a quantile of the norms;
    Huber (1964), "Robust estimation of a location parameter", Ann. Math. Statist. 35(1), the Huber M-estimator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Literal, Mapping, Optional, get_args

if TYPE_CHECKING:
    from torch import Tensor

    from robustgrad.median import Tolerance

__all__ = [
    "BLOCK",
    "DEFAULT_CLIP_FACTOR",
    "ESTIMATORS",
    "GMOM",
    "HUBER_K",
    "Kind",
    "MEAN",
    "OPTIONS",
    "Option",
    "PER_SAMPLE",
    "REFERENCE",
    "Spec",
    "check_estimator",
    "clip_weights",
    "coordinate_median",
    "geometric_median_of_means",
    "huber_mean",
    "label",
    "options_of",
    "trimmed_mean",
]

Kind = Literal["mean", "block", "per-sample"]
MEAN, BLOCK, PER_SAMPLE = get_args(Kind)
DEFAULT_CLIP_FACTOR = 2.0
"""`"clipped-mean"`: clip at this multiple of the median per-sample norm (docs/RESULTS.md, "Which aggregator")."""
HUBER_K = 1.345
"""`"huber"`: the tuning constant k in units of the robust scale: 95 % efficiency at the Gaussian (Huber 1964)."""


@dataclass(frozen=True)
class Option:
    """An estimator's option: its default, its check (`check(value, num_blocks)` returns the value or raises
    `ValueError` saying what fits) and the letter of its record label (`"t"` prints `t=1`; empty: not printed)."""

    default: Any
    check: Callable[[Any, int], Any]
    letter: str = ""


@dataclass(frozen=True)
class Spec:
    """One estimator of the table.

    Attributes:
        name: what `estimator=`, a group's `"estimator"` key and `--aggregator` take.
        kind: `"mean"`, `"block"` or `"per-sample"` (module docstring).
        function: the pure function (`"block"`: block means `[b, D]` and the options → `[D]`; `"per-sample"`:
            norms `[N]` and the options → weights `[N]`; `"mean"`: none).
        options: name → [`Option`][robustgrad.gmom.estimators.Option], the keyword arguments of `function`.
        geometric: the geometric median of all coordinates of a unit together (`scope` applies; its Gram-matrix
            and compiled routes when the inner step only rescales).
    """

    name: str
    kind: Kind
    function: Optional[Callable[..., Tensor]]
    options: Mapping[str, Option] = field(default_factory=dict)
    geometric: bool = False


def _middle(x: Tensor) -> Tensor:
    """The median along dim 0 of `x` `[n, ...]`; even `n`: the mean of the two middle values."""
    n = x.shape[0]
    return x.sort(dim=0).values[(n - 1) // 2 : n // 2 + 1].mean(0)


def geometric_median_of_means(blocks: Tensor, max_iter: int = 100, tol: Optional[float] = None) -> Tensor:
    r"""The geometric median of the block means `blocks` `[b, D]` → `[D]` (Sec. 5, Alg. 1; Weiszfeld, App. C):
    [`geometric_median`][robustgrad.median.geometric_median] with at most `max_iter` iterations.

    $$
    \hat\mu = \arg\min_z \sum_{i=1}^b \lVert z - \hat\mu_i\rVert
    $$
    """
    from robustgrad.median import geometric_median

    tolerance: Tolerance = {} if tol is None else {"tol": tol}
    return geometric_median(blocks, max_iter=max_iter, **tolerance)


def coordinate_median(blocks: Tensor) -> Tensor:
    r"""Coordinate-wise median of the block means `blocks` `[b, D]` → `[D]`.

    $$
    \hat\mu_j = \mathrm{median}(\hat\mu_{1j}, \dots, \hat\mu_{bj})
    $$

    Even `b`: the mean of the two middle values.
    """
    return _middle(blocks)


def trimmed_mean(blocks: Tensor, trim: int = 1) -> Tensor:
    r"""Coordinate-wise trimmed mean of the block means `blocks` `[b, D]` → `[D]`.

    $$
    \hat\mu_j = \frac{1}{b - 2t}\sum_{i=t+1}^{b-t} \hat\mu_{(i)j}
    $$

    $\hat\mu_{(i)j}$ the `i`-th smallest of coordinate `j`, `t = trim` (`2 t < b`).
    """
    b = blocks.shape[0]
    _check_trim(trim, b)
    return blocks.sort(dim=0).values[trim : b - trim].mean(0)


def huber_mean(blocks: Tensor, huber_k: float = HUBER_K) -> Tensor:
    r"""Coordinate-wise Huber M-estimate of the mean of the block means `blocks` `[b, D]` → `[D]` (Huber 1964).

    $$
    f_j(m) = \sum_{i=1}^b \psi_k\Big(\frac{\hat\mu_{ij} - m}{s_j}\Big) = 0, \qquad
    \psi_k(u) = \max(-k, \min(k, u)), \qquad s_j = 1.4826\,\mathrm{MAD}_j
    $$

    the scale $s_j$ the normalised median absolute deviation of coordinate `j` (consistent for σ at the
    Gaussian), `k = huber_k`: block means within `k` scales of the estimate count fully, farther ones as if
    they lay at `k`. Solved exactly, without iterating: $f_j$ is piecewise linear and non-increasing, with its
    breaks at $\hat\mu_{ij} \pm k s_j$; it is evaluated at those `2 b` breaks and its root interpolated in the
    segment where it changes sign. Where the root is not unique ($f_j = 0$ on a stretch: an even number of block
    means, all more than `k` scales away, as many on each side) the estimate is the stretch's middle, as the
    median takes the middle of its two middle values. A coordinate with $s_j = 0$ (more than half its block
    means equal) keeps its median.
    """
    center = _middle(blocks)
    scale = 1.482602218505602 * _middle((blocks - center).abs())
    spread = scale.where(scale > 0, scale.new_ones(()))
    sides = blocks.new_tensor([-1.0, 1.0]).view(2, 1, 1)
    breaks = (blocks + sides * huber_k * spread).flatten(0, 1).sort(dim=0).values  # [2b, D]
    f = ((blocks[None] - breaks[:, None]) / spread).clamp(-huber_k, huber_k).sum(1)  # f_j at each break
    first = (f > 0).sum(0, keepdim=True)  # the first break where f_j <= 0 (f_j > 0 at the lowest, < 0 at the top)
    zeros = (f == 0).sum(0, keepdim=True)
    low, high = breaks.gather(0, first - 1), breaks.gather(0, first)
    f_low, f_high = f.gather(0, first - 1), f.gather(0, first)
    root = low + f_low * (high - low) / (f_low - f_high)
    stretch = (high + breaks.gather(0, first + zeros.clamp(min=1) - 1)) / 2  # the middle of the breaks where f_j = 0
    return root.where(zeros == 0, stretch)[0].where(scale > 0, center)


def clip_weights(norms: Tensor, clip_factor: float = DEFAULT_CLIP_FACTOR) -> Tensor:
    r"""Per-sample weights of the clipped mean from the per-sample gradient norms `norms` `[N]`.

    $$
    w_n = \min\Big(1, \frac{c}{\lVert g_n\rVert}\Big), \qquad c = \text{clip\_factor}\cdot
          \mathrm{median}(\lVert g_1\rVert, \dots, \lVert g_N\rVert)
    $$

    so that $w_n g_n$ has norm at most `c`; a zero gradient keeps weight 1.
    """
    c = clip_factor * _middle(norms)
    return (c / norms).where(norms > c, norms.new_ones(()))


def _check_trim(trim: object, num_blocks: int) -> int:
    if isinstance(trim, bool) or not isinstance(trim, int) or trim < 0 or 2 * trim >= num_blocks:
        raise ValueError(
            f"trim must be an integer with 0 <= trim < num_blocks / 2 (num_blocks={num_blocks}: at most "
            f"{(num_blocks - 1) // 2}), got {trim!r}: the trimmed mean keeps num_blocks - 2 * trim block means"
        )
    return trim


def _positive(name: str, what: str) -> Callable[[Any, int], float]:
    def check(value: object, num_blocks: int) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0 ({what}), got {value!r}")
        return float(value)

    return check


def _iterations(value: object, num_blocks: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"max_iter must be an integer >= 1, got {value!r}")
    return value


def _tolerance(value: object, num_blocks: int) -> Optional[float]:
    if value is not None and (
        isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0)
    ):
        raise ValueError(f"tol must be a finite number >= 0 or None, got {value!r}")
    return None if value is None else float(value)


_MAX_ITER = Option(100, _iterations)
ESTIMATORS: dict[str, Spec] = {
    spec.name: spec
    for spec in (
        Spec("mean", MEAN, None),
        Spec(
            "gmom",
            BLOCK,
            geometric_median_of_means,
            {"max_iter": _MAX_ITER, "tol": Option(None, _tolerance)},
            geometric=True,
        ),
        Spec("coordinate-median", BLOCK, coordinate_median),
        Spec("trimmed-mean", BLOCK, trimmed_mean, {"trim": Option(1, _check_trim, "t")}),
        Spec(
            "clipped-mean",
            PER_SAMPLE,
            clip_weights,
            {
                "clip_factor": Option(
                    DEFAULT_CLIP_FACTOR,
                    _positive("clip_factor", "the clip norm is clip_factor times the median per-sample norm"),
                    "c",
                )
            },
        ),
        Spec(
            "huber",
            BLOCK,
            huber_mean,
            {
                "huber_k": Option(
                    HUBER_K, _positive("huber_k", "the Huber bound in units of the block means' normalised MAD"), "k"
                )
            },
        ),
    )
}
"""The estimators, by name."""
REFERENCE, GMOM = "mean", "gmom"
"""The plain mean's name (PPO's estimator) and Block-GMOM's (the paper's, Sec. 5)."""
OPTIONS: dict[str, Option] = {name: option for spec in ESTIMATORS.values() for name, option in spec.options.items()}
"""Every estimator's options, by name (an option shared by two estimators is one option)."""


def _check_table() -> None:
    """At import: every kind known, every block and per-sample estimator with a function, options unique."""
    for spec in ESTIMATORS.values():
        if spec.kind not in get_args(Kind):
            raise TypeError(f"estimator {spec.name!r} has an unknown kind {spec.kind!r}; kinds: {get_args(Kind)}")
        if (spec.function is None) != (spec.kind == MEAN):
            raise TypeError(f"estimator {spec.name!r} of kind {spec.kind!r} needs a function (and 'mean' none)")
        if spec.geometric and spec.kind != BLOCK:
            raise TypeError(f"estimator {spec.name!r}: only a block estimator can be the geometric median")
    if ESTIMATORS[REFERENCE].kind != MEAN or not ESTIMATORS[GMOM].geometric:
        raise TypeError("the table needs the plain mean and the geometric median")
    for name, option in OPTIONS.items():
        if any(spec.options.get(name, option) is not option for spec in ESTIMATORS.values()):
            raise TypeError(f"option {name!r} is defined twice with different defaults or checks")


_check_table()


def check_estimator(name: object, where: str = "estimator") -> Spec:
    """The table's entry for `name`, else `ValueError` naming the choices."""
    if not isinstance(name, str) or name not in ESTIMATORS:
        raise ValueError(f"{where} must be one of {', '.join(map(repr, ESTIMATORS))}, got {name!r}")
    return ESTIMATORS[name]


def options_of(name: str, given: Mapping[str, Any], num_blocks: int) -> dict[str, Any]:
    """Estimator `name`'s options: those in `given` (a param group, a config), else the defaults; each checked."""
    spec = check_estimator(name)
    return {key: option.check(given.get(key, option.default), num_blocks) for key, option in spec.options.items()}


def label(name: str, given: Mapping[str, Any]) -> str:
    """The record label of estimator `name` with the options in `given`: `"trimmed-mean t=1"`,
    `"clipped-mean c=2"`, `"gmom"` (options without a letter are not printed; missing ones: the defaults)."""
    spec = check_estimator(name)
    shown = [
        f"{option.letter}={given.get(key, option.default):g}" for key, option in spec.options.items() if option.letter
    ]
    return " ".join([name, *shown])
