"""Geometric median of a few vectors: Weiszfeld's algorithm (Garg et al. 2021, App. C, Alg. 3).

The geometric median is the aggregation step of GMOM (Sec. 5): the robust mean of `b` block means.
Two functions compute it:

* `weiszfeld` is the textbook loop on the full `D`-dimensional vectors, a fixed number of iterations.
  It is the reference that the fast path is tested against, and the benchmark baseline.
* [`geometric_median`][robustgrad.median.geometric_median] iterates in the (at most `b - 1`)-dimensional span of the
  centred points, whose coordinates follow from their `b x b` Gram matrix. After one `O(b^2 D)` pass, each iteration
  costs `O(b^3)`, however large `D` is. Each iteration takes Newton's step on the objective when that lowers it,
  else Weiszfeld's step, so it converges quadratically where Weiszfeld crawls; it stops when the step gets
  small. Medians at data points get the optimality test of Vardi & Zhang (2000), first at the most
  central data point, later wherever Newton's step fails or an iterate lands on one: they come back exactly.
  The `b x b` loop itself is compiled (`robustgrad._kernels`).

Both functions are pure, and neither records autograd history.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Integral, Real
from typing import Literal, NamedTuple, TypedDict, overload

import numpy as np
import torch

from robustgrad import _kernels

__all__ = ["GeometricMedianInfo", "geometric_median", "geometric_median_weights", "weiszfeld"]

Points = torch.Tensor | Sequence[torch.Tensor]
Weights = torch.Tensor | Sequence[float] | np.ndarray

#: Relative step size at which :func:`geometric_median` stops: float32 resolution (its epsilon is 1.19e-7).
DEFAULT_TOL = 1e-7
#: Distances below ``eps * s`` count as zero, where ``s = max_i ||x_i - mean||`` is the spread of the points.
DEFAULT_EPS = 1e-7


class Tolerance(TypedDict, total=False):
    """The keyword `tol` of the medians as a caller passes it on: given, or left out for the default."""

    tol: float


class GeometricMedianInfo(NamedTuple):
    """What [`geometric_median`][robustgrad.median.geometric_median] returns next to the median when `return_info=True`.

    Attributes:
        weights: `(b,)` float64 (float32 on MPS) on the points' device. The median is
            `sum_j weights[j] * points[j]` (up to rounding); the weights are non-negative and sum to 1.
            They show how much each point contributes (a far outlier gets a small weight).
        iterations: iterations run (0 when a data point is the median, or all points coincide).
        converged: True if the median was found before `max_iter` ran out (step-size test or data point).
    """

    weights: torch.Tensor
    iterations: int
    converged: bool


def weiszfeld(
    points: Points,
    *,
    weights: Weights | None = None,
    max_iter: int = 100,
    eps: float = DEFAULT_EPS,
) -> torch.Tensor:
    r"""Weiszfeld's algorithm as printed: `max_iter` steps on the full vectors, with no early stop.

    The reference implementation (and benchmark baseline) for [`geometric_median`][robustgrad.median.geometric_median].
    It starts at the weighted mean and repeats

    $$
    d_j = \max(\lVert \mu - \mu_j \rVert_2,\ \epsilon s), \qquad
    \mu \leftarrow \frac{\sum_{j=1}^b (w_j / d_j)\, \mu_j}{\sum_{j=1}^b w_j / d_j},
    $$

    where $\mu_j$ are the `points`, $w_j$ the `weights` and
    $s = \max_j \lVert \mu_j - \bar\mu \rVert_2$ the spread around the weighted mean $\bar\mu$.
    Distances are floored at $\epsilon s$, so an iterate on a data point gives no division by zero.
    Near a point that is not the median, the floor slows the iteration down;
    [`geometric_median`][robustgrad.median.geometric_median] handles that case properly. Each iteration costs `O(b D)`
    and runs in the input dtype.

    Args:
        points: `(b, D)` tensor, or `(b, *shape)`, or a list/tuple of `b` tensors of the same shape.
        weights: Optional `(b,)` non-negative weights, not all zero. The default gives every point weight 1.
        max_iter: Number of iterations (the paper uses 100).
        eps: Relative distance floor, in (0, 1).

    Returns:
        The approximate geometric median, with the shape of one point and the input's dtype and device.

    Examples:
        >>> import torch
        >>> from robustgrad.median import weiszfeld
        >>> points = torch.tensor([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [100.0, 100.0]])
        >>> weiszfeld(points)
        tensor([1., 1.])

    References:
        Weiszfeld, `Sur le point pour lequel la somme des distances de n points donnés est minimum
        <https://doi.org/10.2748/tmj/1178245046>`_, Tohoku Math. J., 1937.

        Garg et al., `On Proximal Policy Optimization's Heavy-tailed Gradients
        <https://arxiv.org/abs/2102.10264>`_, ICML 2021 (App. C, Alg. 3).
    """
    matrix, shape = _as_matrix(points)
    _check_finite(matrix)
    _check_max_iter(max_iter)
    _check_eps(eps)
    a = _normalised_weights(weights, len(matrix)).to(matrix.device, matrix.dtype)
    with torch.no_grad():
        # App. C, Alg. 3 (Weiszfeld): mu <- sum_j mu_j / ||mu - mu_j|| / sum_j 1 / ||mu - mu_j||
        mu = a @ matrix
        spread = torch.linalg.vector_norm(matrix - mu, dim=1).amax()
        floor = (eps * spread).clamp_min(torch.finfo(matrix.dtype).tiny)
        for _ in range(max_iter):
            inverse_distance = a / torch.linalg.vector_norm(matrix - mu, dim=1).clamp_min(floor)
            mu = (inverse_distance / inverse_distance.sum()) @ matrix
    return mu.reshape(shape)


@overload
def geometric_median(
    points: Points,
    *,
    weights: Weights | None = ...,
    max_iter: int = ...,
    tol: float = ...,
    eps: float = ...,
    return_info: Literal[False] = ...,
) -> torch.Tensor: ...


@overload
def geometric_median(
    points: Points,
    *,
    weights: Weights | None = ...,
    max_iter: int = ...,
    tol: float = ...,
    eps: float = ...,
    return_info: Literal[True],
) -> tuple[torch.Tensor, GeometricMedianInfo]: ...


def geometric_median(
    points: Points,
    *,
    weights: Weights | None = None,
    max_iter: int = 100,
    tol: float = DEFAULT_TOL,
    eps: float = DEFAULT_EPS,
    return_info: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, GeometricMedianInfo]:
    r"""Geometric median of `b` points: Weiszfeld's iteration with Newton steps, from the Gram matrix, cost
    independent of `D`.

    Minimises the (weighted) sum of Euclidean distances

    $$
    \hat\mu = \operatorname*{arg\,min}_z \sum_{i=1}^b w_i \lVert z - x_i \rVert_2 .
    $$

    The median lies in the affine hull of the points. With the Gram matrix $G = C C^\top$ of the
    centred points $C = X - \bar x$ (computed once, in float64) and its eigendecomposition
    $G = V S V^\top$, the rows of $P = V S^{1/2}$ are the centred points in an orthonormal
    basis $Q$ of their span (directions narrower than $\epsilon s$ dropped), so the iterate is
    $z = \bar x + Q y$ with $y$ in at most `b - 1` dimensions, and with
    $d_i = \lVert y - P_i \rVert$, $\omega_i = w_i / d_i$, $W = \sum_i \omega_i$:

    $$
    y_{\mathrm{W}} = \frac{\sum_i \omega_i P_i}{W}, \qquad
    y_{\mathrm{N}} = y - H^{-1} W (y - y_{\mathrm{W}}), \quad
    H = \sum_i \omega_i \Big(I - \frac{(y - P_i)(y - P_i)^\top}{d_i^2}\Big).
    $$

    $y_{\mathrm{W}}$ is Weiszfeld's step (App. C, Alg. 3), which never increases the objective;
    $y_{\mathrm{N}}$ is Newton's, taken whenever it lowers the objective. Weiszfeld converges
    linearly, and slowly when the median is close to, but not at, a data point (there 100 iterations can
    leave ~1e-3 relative error); with the Newton steps the convergence is quadratic near the median. The
    iteration starts at the weighted mean $\bar x$ or a better point (below) and stops when
    $s_t = \lVert z_t - z_{t-1} \rVert \le \mathrm{tol} \cdot \lVert z_t \rVert$; after two Newton
    steps in a row, the first within $0.1 \lVert z_t \rVert$, it also stops when the next step that
    quadratic convergence predicts, $s_t^3 / s_{t-1}^2$, is that small (saving the step that would
    only confirm it); else after `max_iter` iterations. The result is returned as the convex
    combination $\sum_j \lambda_j x_j$ of one more Weiszfeld step, $\lambda = \omega / W$
    (its fixed point is the median).

    **Medians at data points.** Weiszfeld creeps towards a median that is a data point, and divides by
    zero on one. Both cases use the optimality test of Vardi & Zhang. Let $y$ be a data point,
    with the points within $\epsilon s$ of it (total weight $\eta$), where
    $s = \max_i \lVert x_i - \bar x \rVert$ is the spread. Then $y$ is the median iff the pull
    of the other points, $r = \lVert \sum_j w_j (x_j - y) / \lVert x_j - y \rVert \rVert$, is at
    most $\eta$. Only the data point with the smallest objective can be the median: it is tested
    first, and when it fails, its step $y + (1 - \eta / r)(T - y)$ towards the Weiszfeld point
    $T$ of the others starts the iteration if it beats the mean. Later, the data point nearest the
    iterate is tested whenever Newton's step fails (next to a kink of the objective) and whenever the
    iterate comes within $\epsilon s$ of it (which then takes that step). A data point that passes
    is returned exactly.

    **Cost and synchronisation.** The points are copied once to float64 on their device (`b x D`;
    float64 inputs are also divided by their largest magnitude, so no square can overflow). One
    `O(b^2 D)` pass computes $G$, and the end forms $z = \bar x + C^\top \lambda$.
    Nothing else touches `D`-sized data. The `b x b` loop runs **on the host** in float64 (compiled), after
    **one** device-to-host transfer of $G$, $C \bar x$ and $\lVert \bar x \rVert^2$.
    The same transfer reveals NaN/Inf in the points. On CUDA this is the only host synchronisation (plus
    one more if `weights` is a CUDA tensor: weights are validated on the host); the two small
    host-to-device copies (weights, $\lambda$) are non-blocking, and nothing syncs per iteration.
    `info.iterations` and `info.converged` are then plain Python values, free to read.

    Args:
        points: `(b, D)` tensor, or `(b, *shape)`, or a list/tuple of `b` tensors of the same shape.
            Must be floating point, finite, with `b >= 1` and `D >= 1`.
        weights: Optional `(b,)` non-negative weights $w$, not all zero (a tensor, sequence or
            array). The default gives every point weight 1.
        max_iter: Most iterations (the paper runs 100 Weiszfeld iterations). Must be at least 1.
        tol: Relative step-size tolerance, at least 0. The default 1e-7 is float32 resolution: the answer
            is then accurate to about 1e-7 relative (typically 2-6 iterations for `b = 8`). For float64
            inputs that need more, pass a smaller `tol`, down to about 1e-13 (the float64 noise floor of
            the Gram iteration). `tol=0` stops only at an exact fixed point; `info.converged` tells
            whether the tolerance was met.
        eps: Relative distance (times the spread $s$) below which the iterate counts as sitting on
            a data point, in (0, 1). The default 1e-7 is float32 resolution. That is well above the noise
            of distances computed from $G$ (about 1e-8 s), so a point under the iterate is always
            recognised. A median within 1e-7 s of a data point may come back as that point.
        return_info: Also return a `GeometricMedianInfo`.

    Returns:
        The geometric median, with the shape of one point and the input's dtype and device. If
        `return_info` is set, a tuple `(median, info)`. The result is not differentiable.

    Raises:
        TypeError: `points` is not a floating-point tensor or a list/tuple of tensors, or the list mixes
            dtypes or devices.
        ValueError: Empty or 0-/1-D `points`, mismatched shapes in a list, NaN/Inf values, bad
            `weights`, `max_iter < 1`, `tol < 0` or `eps` outside (0, 1).

    Examples:
        >>> import torch
        >>> from robustgrad import geometric_median
        >>> points = torch.tensor([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [100.0, 100.0]])
        >>> points.mean(0)  # dragged away by the outlier
        tensor([25.5000, 25.5000])
        >>> median, info = geometric_median(points, return_info=True)
        >>> median
        tensor([1., 1.])
        >>> info.weights.argmin().item(), info.converged
        (3, True)

    References:
        Weiszfeld, `Sur le point pour lequel la somme des distances de n points donnés est minimum
        <https://doi.org/10.2748/tmj/1178245046>`_, Tohoku Math. J., 1937.

        Vardi & Zhang, `The multivariate L1-median and associated data depth
        <https://doi.org/10.1073/pnas.97.4.1423>`_, PNAS, 2000.

        Minsker, `Geometric median and robust estimation in Banach spaces
        <https://arxiv.org/abs/1308.1334>`_, Bernoulli, 2015.

        Garg et al., `On Proximal Policy Optimization's Heavy-tailed Gradients
        <https://arxiv.org/abs/2102.10264>`_, ICML 2021 (Sec. 5; App. C, Alg. 3).
    """
    matrix, shape = _as_matrix(points)
    _check_max_iter(max_iter)
    _check_eps(eps)
    if not isinstance(tol, Real) or not math.isfinite(tol) or tol < 0:
        raise ValueError(f"tol must be a finite number >= 0 (relative step size), got {tol!r}; e.g. tol=1e-7")
    a = _normalised_weights(weights, len(matrix))
    b = len(matrix)
    # Sec. 5: mu_GMOM = argmin_mu sum_i ||mu - mu_i||, by App. C, Alg. 3 (Weiszfeld) on the Gram matrix.
    # One pass over the data, on its device: weighted mean, centred Gram matrix (MPS has no float64).
    work_dtype = torch.float32 if matrix.device.type == "mps" else torch.float64
    with torch.no_grad():
        x = torch.empty(b + 1, matrix.shape[1], dtype=work_dtype, device=matrix.device)
        centred, mean = x[:b], x[b]
        centred.copy_(matrix)
        scale = None
        if matrix.dtype == work_dtype:
            # Only inputs of the working precision can overflow its Gram matrix: divide by max|x_ij| first.
            scale = centred.abs().amax()
            centred /= torch.where(scale > 0, scale, torch.ones_like(scale))
        torch.mv(centred.T, a.to(x.device, work_dtype, non_blocking=True), out=mean)  # weighted mean
        centred -= mean  # C
        # [C; mean] [C; mean]^T holds G = C C^T, C mean and ||mean||^2.
        summary = (x @ x.T).cpu().numpy().astype(np.float64)  # the one device-to-host transfer
    if not np.isfinite(summary).all():
        raise ValueError("points contain NaN or Inf; drop or repair those points (e.g. torch.nan_to_num) first")
    gram, centred_dot_mean, mean_sq = summary[:b, :b], summary[:b, b], summary[b, b]

    lam, iterations, converged, point = _kernels.centred_median(
        np.ascontiguousarray(gram),
        np.ascontiguousarray(centred_dot_mean),
        float(mean_sq),
        a.numpy(),
        max_iter,
        float(tol),
        float(eps),
    )

    with torch.no_grad():
        lam_device = torch.from_numpy(lam).to(x.device, work_dtype, non_blocking=True)
        if point >= 0:  # a data point is the median: return it exactly
            median = matrix[point].clone()
        else:
            median = mean + lam_device @ centred  # z = mean + C^T lam
            if scale is not None:
                median *= scale
        median = median.to(matrix.dtype).reshape(shape)
    if return_info:
        return median, GeometricMedianInfo(lam_device, iterations, converged)
    return median


def geometric_median_weights(
    gram: torch.Tensor | np.ndarray,
    *,
    weights: Weights | None = None,
    max_iter: int = 100,
    tol: float = DEFAULT_TOL,
    eps: float = DEFAULT_EPS,
) -> GeometricMedianInfo:
    r"""Weiszfeld on a Gram matrix alone: the geometric median as convex weights of points never formed.

    For callers that hold the `b x b` Gram matrix $K_{ij} = \langle x_i, x_j\rangle$ but not the
    points (GMOMOptimizer gets the Gram matrix of block gradients from one backward, App. C, Alg. 3):
    the same iteration and stopping rule as [`geometric_median`][robustgrad.median.geometric_median], on the weights
    $\lambda$ of $z = \sum_j \lambda_j x_j$. With $\bar x = \sum_j w_j x_j$, the centred
    quantities follow from $K$: $C C^\top = (I - \mathbf 1 w^\top) K (I - w \mathbf 1^\top)$,
    $C \bar x = (I - \mathbf 1 w^\top) K w$, $\lVert \bar x\rVert^2 = w^\top K w$.

    Args:
        gram: `(b, b)` symmetric positive semi-definite Gram matrix (any device; read once on the host).
        weights: Optional `(b,)` non-negative point weights, not all zero.
        max_iter: iterations at most.
        tol: Relative step-size tolerance (the stopping rule of
            [`geometric_median`][robustgrad.median.geometric_median]).
        eps: Relative distance floor, in (0, 1).

    Returns:
        `GeometricMedianInfo` with the `(b,)` float64 weights (on the host), iterations and
        convergence.

    Raises:
        ValueError: `gram` is not square, is empty or holds NaN/Inf; bad `weights`, `max_iter`,
            `tol` or `eps`.

    Examples:
        >>> import torch
        >>> points = torch.tensor([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [100.0, 100.0]], dtype=torch.float64)
        >>> info = geometric_median_weights(points @ points.T)
        >>> (info.weights @ points).round(decimals=6)  # the median: the unit vectors to the points sum to 0 there
        tensor([1., 1.], dtype=torch.float64)
    """
    k = (
        gram.detach().to("cpu", torch.float64).numpy()
        if isinstance(gram, torch.Tensor)
        else np.asarray(gram, np.float64)
    )
    if k.ndim != 2 or k.shape[0] != k.shape[1] or k.shape[0] == 0:
        raise ValueError(f"gram must be a non-empty square (b, b) matrix, got shape {k.shape}")
    _check_max_iter(max_iter)
    _check_eps(eps)
    if not isinstance(tol, Real) or not math.isfinite(tol) or tol < 0:
        raise ValueError(f"tol must be a finite number >= 0 (relative step size), got {tol!r}; e.g. tol=1e-7")
    b = k.shape[0]
    a = np.full(b, 1.0 / b) if weights is None else _normalised_weights(weights, b).numpy()
    k = np.ascontiguousarray(k)
    lam, iterations, converged, point = _kernels.gram_median(k, a, max_iter, float(tol), float(eps))
    if point == _kernels.NOT_FINITE:
        raise ValueError("gram contains NaN or Inf: some point (block gradient) is not finite")
    return GeometricMedianInfo(torch.from_numpy(lam), iterations, converged)


def _as_matrix(points: Points) -> tuple[torch.Tensor, torch.Size]:
    """Return the points as a `(b, D)` tensor, plus the shape of one point."""
    if isinstance(points, torch.Tensor):
        if points.dim() < 2:
            raise ValueError(
                f"points must be a (b, D) tensor of b points, got a {points.dim()}-D tensor of shape "
                f"{tuple(points.shape)}; for a single point use points.unsqueeze(0), for b scalars "
                "points.unsqueeze(1), or pass a list of tensors"
            )
        matrix, shape = points.detach().reshape(len(points), math.prod(points.shape[1:])), points.shape[1:]
    elif isinstance(points, (list, tuple)):
        if not all(isinstance(p, torch.Tensor) for p in points):
            kinds = sorted({type(p).__name__ for p in points})
            raise TypeError(
                f"points as a list/tuple must hold torch.Tensors, got {kinds}; convert with torch.as_tensor"
            )
        if len(points) == 0:
            raise ValueError("points is an empty list; pass at least one tensor")
        shape = points[0].shape
        for i, p in enumerate(points):
            if p.shape != shape:
                raise ValueError(
                    f"points[{i}] has shape {tuple(p.shape)} but points[0] has shape {tuple(shape)}; "
                    "all points must have the same shape (flatten or pad them first)"
                )
            if p.dtype != points[0].dtype or p.device != points[0].device:
                raise TypeError(
                    f"points[{i}] is {p.dtype} on {p.device} but points[0] is {points[0].dtype} on "
                    f"{points[0].device}; move them to one dtype and device (e.g. p.to(points[0]))"
                )
        matrix = torch.stack([p.detach().reshape(-1) for p in points])
    else:
        raise TypeError(f"points must be a torch.Tensor or a list/tuple of tensors, got {type(points).__name__}")
    if not matrix.is_floating_point():
        raise TypeError(f"points must be floating point, got {matrix.dtype}; convert with .float() or .double()")
    if matrix.shape[0] == 0 or matrix.shape[1] == 0:
        raise ValueError(
            f"points must hold b >= 1 points of dimension D >= 1, got b={matrix.shape[0]}, "
            f"D={matrix.shape[1]} (point shape {tuple(shape)})"
        )
    return matrix, shape


def _check_finite(matrix: torch.Tensor) -> None:
    if not torch.isfinite(matrix).all():
        raise ValueError("points contain NaN or Inf; drop or repair those points (e.g. torch.nan_to_num) first")


def _check_max_iter(max_iter: int) -> None:
    if isinstance(max_iter, bool) or not isinstance(max_iter, Integral) or max_iter < 1:
        raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}; the paper uses max_iter=100")


def _check_eps(eps: float) -> None:
    if not isinstance(eps, Real) or not 0 < eps < 1:
        raise ValueError(
            f"eps must be a number in (0, 1) (relative distance floor), got {eps!r}; the default is {DEFAULT_EPS}"
        )


def _normalised_weights(weights: Weights | None, b: int) -> torch.Tensor:
    """Validate `weights` on the host; return them as a float64 CPU tensor summing to 1."""
    if weights is None:
        return torch.full((b,), 1.0 / b, dtype=torch.float64)
    if isinstance(weights, torch.Tensor):
        w = weights.detach().to("cpu", torch.float64)
    else:
        try:
            w = torch.as_tensor(np.asarray(weights, dtype=np.float64))
        except (TypeError, ValueError) as error:
            raise TypeError(f"weights must be a tensor or a sequence of numbers, got {weights!r}") from error
    if w.shape != (b,):
        raise ValueError(f"weights must have shape ({b},), one per point, got shape {tuple(w.shape)}")
    if not torch.isfinite(w).all() or (w < 0).any():
        raise ValueError(f"weights must be finite and >= 0, got {w.tolist()}; clip or drop the bad entries")
    total = w.sum()
    if total <= 0:
        raise ValueError("weights are all zero; give at least one point a positive weight")
    return w / total
