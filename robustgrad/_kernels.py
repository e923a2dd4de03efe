"""The compiled kernels (numba): the geometric median's b x b loop, and Block-GMOM's whole aggregation of Linear
layers in one call (App. C, Alg. 3; Sec. 5, Alg. 1, lines 2–5).

**The median** (`gram_median`, `centred_median`): Weiszfeld's iteration with Newton steps and
Vardi–Zhang's test, on the Gram matrix of the points, for `robustgrad.median`. The arrays are tiny (b = 8
points in GMOM): interpreted NumPy spent ~100 calls of ~1 µs each per median, far more than the arithmetic. Inputs
are float64 host arrays; `point = -1` stands for "no data point is the median".

**Block-GMOM's aggregation** (`block_median`): given the per-sample factors of every layer, its inputs `a_n`
and output gradients `delta_n` (one backward, `robustgrad.grad_sample`), the call forms the block gradients
`W_g = sum_{n in B_g} delta_n a_n^T` (and `b_g = sum_{n in B_g} delta_n`) side by side in one `(G, D)`
matrix, takes their `G x G` Gram matrix in float64, runs the median on it and writes the median's combination of
the block gradients. The same work in torch ops costs ~25 small kernel launches with Python in between, ~3x longer
for the PPO networks (64-64 MLPs, 8 blocks of 8 samples). A parameter that reaches the batch through a broadcast (a
state-independent log-std) is a bias alone, a "layer" with no inputs: its per-sample gradients are its deltas.

**Compilation.** Every kernel lives in this one file: numba's disk cache is keyed by the file of each function, so
an edit here invalidates all of them (a cached kernel calling one in another file would keep running its old
compiled callee). The cache sits in `__pycache__` next to this file or in numba's user-wide cache; where neither
is writable (a read-only install, an unwritable HOME or `NUMBA_CACHE_DIR`) the kernels compile on each import's
first call, with one warning, instead of failing the import. `scripts/setup.sh` runs `warm_up` once (~20 s),
so the first training step does not stall; `NUMBA_DISABLE_JIT=1` runs them as plain Python (the same numbers).
"""

from __future__ import annotations

import math
import warnings
from typing import Callable

import numba
import numpy as np

__all__ = ["gram_median", "centred_median", "block_median", "LAYER_COLUMNS", "NOT_FINITE", "warm_up"]


def _njit(fn: Callable) -> Callable:
    """`numba.njit(cache=True)`, or uncached (one warning per process) where numba finds no writable cache."""
    try:
        return numba.njit(cache=True)(fn)
    except RuntimeError as error:  # "cannot cache function ...: no locator available for file ..."
        if not _uncached:
            warnings.warn(
                f"robustgrad: numba cannot cache its compiled kernels here ({error}); they compile again in each "
                f"process (~20 s on first use). Make __pycache__ next to robustgrad, or NUMBA_CACHE_DIR, writable.",
                RuntimeWarning,
                stacklevel=2,
            )
        _uncached.append(fn.__name__)
        return numba.njit(fn)


_uncached: list[str] = []
"""Kernels compiled without a disk cache in this process."""


NOT_FINITE = -2
"""`point` returned by `gram_median` when the Gram matrix holds NaN or Inf."""


@_njit
def gram_median(gram, a, max_iter, tol, eps):
    """The median of the points with Gram matrix `K = gram` (b, b) and normalised weights `a`:
    `(lam, iterations, converged, point)` with `z = sum_j lam_j x_j`; `point = NOT_FINITE` if K is not finite.

    Centring by the weighted mean: `C C^T = (I - 1 a^T) K (I - a 1^T)`, `C mean = (I - 1 a^T) K a`,
    `||mean||^2 = a^T K a`."""
    if not np.isfinite(gram).all():
        return a.copy(), 0, False, NOT_FINITE
    ka = gram.dot(a)
    mean_sq = a.dot(ka)
    b = len(a)
    centred = np.empty((b, b))
    for i in range(b):
        for j in range(b):
            centred[i, j] = gram[i, j] - ka[i] - ka[j] + mean_sq
    return centred_median(centred, ka - mean_sq, mean_sq, a, max_iter, tol, eps)


@_njit
def centred_median(gram, centred_dot_mean, mean_sq, a, max_iter, tol, eps):
    """The median from `gram = C C^T` (b, b) of the centred points, `centred_dot_mean = C mean` (b,),
    `mean_sq = ||mean||^2` and the normalised weights `a`: `(lam, iterations, converged, point)`.

    Points of weight zero do not count: the iteration runs on the others."""
    kept = np.flatnonzero(a)
    if len(kept) == len(a):
        return _median(np.ascontiguousarray(gram), centred_dot_mean, mean_sq, a, max_iter, tol, eps)
    sub = np.ascontiguousarray(gram[kept][:, kept])
    lam, iterations, converged, point = _median(sub, centred_dot_mean[kept], mean_sq, a[kept], max_iter, tol, eps)
    full = np.zeros(len(a))
    full[kept] = lam
    return full, iterations, converged, point if point < 0 else kept[point]


@_njit
def _median(gram, centred_dot_mean, mean_sq, a, max_iter, tol, eps):
    """`centred_median` on every point: the iteration (Weiszfeld step, Newton step where it descends,
    Vardi–Zhang's test at a vertex) in one loop, kept whole on purpose: its steps share the iterate, the distances
    and the objective, which separate functions would pass back and forth every iteration."""
    diagonal = np.diag(gram).copy()
    spread_sq = diagonal.max()
    if spread_sq <= 0.0:  # all points coincide: the mean is the median
        return a.copy(), 0, True, 0
    threshold = eps * math.sqrt(spread_sq)
    # Explicit coordinates: the rows of P (b, r), P P^T = gram, are the centred points in an orthonormal
    # basis Q of their span (directions narrower than eps * s dropped); the iterate is z = mean + Q y.
    values, vectors = np.linalg.eigh(gram)  # ascending eigenvalues
    first = int((values <= threshold * threshold).sum())
    root = np.sqrt(values[first:])
    basis = np.ascontiguousarray(vectors[:, first:])
    points = basis * root
    mean_along = centred_dot_mean.dot(basis) / root  # Q^T mean, for ||z||^2

    # Start: Vardi & Zhang (2000) at the data point with the smallest objective, the only one that can be the
    # median; if it is not, its step away from that point, or the weighted mean (y = 0) if that is lower.
    b = len(a)
    pairwise = np.empty((b, b))  # ||x_k - x_j||
    for i in range(b):
        for j in range(b):
            pairwise[i, j] = math.sqrt(max(diagonal[i] + diagonal[j] - 2.0 * gram[i, j], 0.0))
    best = int(np.argmin(pairwise.dot(a)))
    y, moved = _vardi_zhang_step(points, a, best, threshold, pairwise[best])
    if not moved:
        return _vertex_weights(a, pairwise[best], threshold), 0, True, best
    offsets, distance, objective = _seen_from(y, points, a)
    from_mean = np.sqrt(diagonal)  # ||x_j - mean||
    if a.dot(from_mean) < objective:
        y, offsets, distance, objective = np.zeros(len(root)), -points, from_mean, a.dot(from_mean)

    converged = False
    iteration = 0
    newton_step_sq = 0.0  # the previous step's squared size if it was a Newton step, else 0
    for iteration in range(1, max_iter + 1):
        nearest = int(np.argmin(distance))
        newton_taken = False
        if distance[nearest] <= threshold:  # on a data point: the median, or Vardi & Zhang's step away from it
            to_nearest = _row_norms(points - points[nearest])
            new, moved = _vardi_zhang_step(points, a, nearest, threshold, to_nearest)
            if not moved:
                return _vertex_weights(a, to_nearest, threshold), iteration - 1, True, nearest
            offsets, distance, objective = _seen_from(new, points, a)
        else:
            new, offsets, distance, objective, newton_taken = _descent_step(points, a, y, offsets, distance, objective)
            if not newton_taken:  # Newton fails next to a kink of f: the data point there may be the median
                to_nearest = _row_norms(points - points[nearest])
                _, moved = _vardi_zhang_step(points, a, nearest, threshold, to_nearest)
                if not moved:
                    return _vertex_weights(a, to_nearest, threshold), iteration - 1, True, nearest
        step = new - y
        y = new
        step_sq, norm_sq = step.dot(step), max(mean_sq + 2.0 * mean_along.dot(y) + y.dot(y), 0.0)  # ||z_t||^2
        # Stop when ||z_t - z_{t-1}|| <= tol * ||z_t||, or when two Newton steps in a row, the first already
        # within 0.1 ||z_t||, converge quadratically (s_{t+1} ~ s_t^3 / s_{t-1}^2) and the next would be that small.
        quadratic = newton_taken and newton_step_sq <= 0.01 * norm_sq
        if step_sq <= tol * tol * norm_sq or (quadratic and step_sq**3 <= tol * tol * norm_sq * newton_step_sq**2):
            converged = True
            break
        newton_step_sq = step_sq if newton_taken else 0.0
    near = distance <= threshold
    if near.any():
        return _vertex_weights(a, distance, threshold), iteration, converged, -1
    # The weights of z as a convex combination: those of one more Weiszfeld step (its fixed point is the
    # median), with the distances ||x_i - z||^2 = K_ii - 2 (K lam)_i + lam^T K lam from the Gram matrix itself
    # (the coordinates lose accuracy when the points' scales differ by many orders of magnitude).
    pull = a / distance
    lam = pull / pull.sum()
    gram_lam = gram.dot(lam)
    distance = np.sqrt(np.maximum(diagonal - 2.0 * gram_lam + lam.dot(gram_lam), 0.0))
    pull = a / np.maximum(distance, threshold)
    return pull / pull.sum(), iteration, converged, -1


@_njit
def _descent_step(points, a, y, offsets, distance, objective):
    """One step on f(y) = sum_j w_j ||y - P_j|| from `y` (off the data points): Newton's if it lowers f, else
    Weiszfeld's. Returns the new point, its offsets `y - P`, distances and objective, and whether Newton's was taken.

    App. C, Alg. 3 (Weiszfeld): y <- sum_j (w_j / d_j) P_j / sum_k (w_k / d_k), i.e. y - gradient / W, a step that
    never increases f. Newton's step (Hessian sum_j (w_j / d_j)(I - u_j u_j^T)) converges quadratically near the median.
    """
    pull = a / distance
    total = pull.sum()
    gradient = pull.dot(offsets)
    hessian = total * np.eye(len(y)) - (offsets.T * (pull / (distance * distance))).dot(offsets)
    newton, positive_definite = _cholesky_solve(hessian, gradient)  # not positive definite: collinear points
    if positive_definite:
        new = y - newton
        new_offsets, new_distance, new_objective = _seen_from(new, points, a)
        if new_objective < objective:
            return new, new_offsets, new_distance, new_objective, True
    new = y - gradient / total
    new_offsets, new_distance, new_objective = _seen_from(new, points, a)
    return new, new_offsets, new_distance, new_objective, False


@_njit
def _cholesky_solve(h, g):
    """`(h^-1 g, True)` for a symmetric positive definite `h` (Cholesky, `h = L L^T`), else `(g, False)`."""
    n = len(g)
    low = np.zeros((n, n))
    for j in range(n):
        pivot = h[j, j]
        for k in range(j):
            pivot -= low[j, k] * low[j, k]
        if not pivot > 0.0:
            return g, False
        low[j, j] = math.sqrt(pivot)
        for i in range(j + 1, n):
            entry = h[i, j]
            for k in range(j):
                entry -= low[i, k] * low[j, k]
            low[i, j] = entry / low[j, j]
    x = g.copy()
    for i in range(n):  # L u = g
        for k in range(i):
            x[i] -= low[i, k] * x[k]
        x[i] /= low[i, i]
    for i in range(n - 1, -1, -1):  # L^T x = u
        for k in range(i + 1, n):
            x[i] -= low[k, i] * x[k]
        x[i] /= low[i, i]
    return x, True


@_njit
def _seen_from(y, points, a):
    """Offsets `y - P_j`, distances `||y - P_j||` and objective `sum_j w_j ||y - P_j||` at `y`."""
    offsets = y - points
    distance = _row_norms(offsets)
    return offsets, distance, a.dot(distance)


@_njit
def _row_norms(offsets):
    return np.sqrt((offsets * offsets).sum(axis=1))


@_njit
def _vardi_zhang_step(points, a, k, threshold, distance):
    """Vardi & Zhang (2000) at data point `k` (`distance`: of every point from it), with the points within
    `threshold` of it (weight eta): `(point, False)` if they are the median (the pull r = ||sum_j w_j (x_j - y)
    / ||x_j - y|| || of the others is at most eta), else `(y + (1 - eta / r)(T - y), True)`, the step towards
    the others' Weiszfeld point T."""
    near = distance <= threshold
    pull = np.where(near, 0.0, a / np.maximum(distance, threshold))
    if near.sum() == 1:
        eta, vertex = a[k], points[k].copy()
    else:
        eta = a[near].sum()
        vertex = a[near].dot(points[near]) / eta
    pull_sum = pull.sum()
    towards = pull.dot(points) / pull_sum - vertex if pull_sum > 0 else np.zeros_like(vertex)
    r = pull_sum * math.sqrt(towards.dot(towards))
    if r > eta:
        return vertex + (1.0 - eta / r) * towards, True
    return vertex, False


@_njit
def _vertex_weights(a, distance, threshold):
    """Convex weights of a data point as the median (`distance`: of every point from it): the points
    within `threshold` of it, by weight."""
    weights = np.where(distance <= threshold, a, 0.0)
    return weights / weights.sum()


LAYER_COLUMNS = ("acts_offset", "inputs", "deltas_offset", "outputs", "bias", "column")
"""The int64 columns of the `layers` table: where the layer's `(N, inputs)` inputs and `(N, outputs)` output
gradients start in the flat `acts` and `deltas` buffers, whether it has a bias, and where its weight (then its
bias) starts in the block-gradient layout. A broadcast parameter is a bias alone (0 inputs)."""


@_njit
def block_median(acts, deltas, layers, bounds, a, max_iter, tol, eps, blocks, out):
    """The geometric median of the `G` block gradients of the layers in `layers`, written into `out` (D,).

    Args:
        acts, deltas: the layers' `(N, inputs)` inputs and `(N, outputs)` output gradients, each flattened
            (row-major), one after the other (one dtype).
        layers: `(L, 6)` int64 table, columns `LAYER_COLUMNS`.
        bounds: `(G + 1,)` int64 sample boundaries of the blocks.
        a: `(G,)` float64 normalised weights of the blocks.
        max_iter, tol, eps: as [`robustgrad.median.geometric_median`][robustgrad.median.geometric_median].
        blocks: `(G, D)` workspace of the inputs' dtype, overwritten with the block gradients.

    Returns:
        `(lam, iterations, converged, point, gram)`: the median `sum_g lam_g X_g` (`point` a block that is
        the median, else -1, or `NOT_FINITE` with nothing written if a block gradient holds NaN/Inf) and the
        float64 Gram matrix of the blocks.
    """
    _block_gradients(acts, deltas, layers, bounds, blocks)
    x = blocks.astype(np.float64)
    gram = x @ x.T
    lam, iterations, converged, point = gram_median(gram, a, max_iter, tol, eps)
    if point != NOT_FINITE:
        out[:] = lam @ x
    return lam, iterations, converged, point, gram


@_njit
def _block_gradients(acts, deltas, layers, bounds, blocks):
    """Row g of `blocks`: `W_g = D_g^T A_g` (row-major) then `b_g = D_g^T 1` of every layer."""
    n = bounds[-1]
    for layer in range(layers.shape[0]):
        acts_offset, inputs, deltas_offset, outputs, bias, column = layers[layer]
        a = acts[acts_offset : acts_offset + n * inputs].reshape(n, inputs)
        d = deltas[deltas_offset : deltas_offset + n * outputs].reshape(n, outputs)
        for g in range(len(bounds) - 1):
            lo, hi = bounds[g], bounds[g + 1]
            if inputs:
                np.dot(d[lo:hi].T, a[lo:hi], blocks[g, column : column + outputs * inputs].reshape(outputs, inputs))
            if bias:
                blocks[g, column + outputs * inputs : column + outputs * (inputs + 1)] = d[lo:hi].sum(axis=0)


def warm_up() -> None:
    """Compile (or load from the cache) every kernel for the argument types robustgrad passes: float64 Gram
    matrices; float32 and float64 layer factors."""
    gram = np.array([[2.0, 0.5, 0.1], [0.5, 1.0, 0.2], [0.1, 0.2, 3.0]])
    a = np.full(3, 1.0 / 3.0)
    gram_median(gram, a, 10, 1e-7, 1e-10)
    ka = gram @ a
    mean_sq = float(a @ ka)
    centred_median(gram - ka[:, None] - ka[None, :] + mean_sq, ka - mean_sq, mean_sq, a, 10, 1e-7, 1e-10)
    layers = np.array([(0, 2, 0, 1, 1, 0)], dtype=np.int64)
    bounds = np.array([0, 2, 4, 6], dtype=np.int64)
    for dtype in (np.float32, np.float64):
        acts, deltas = np.linspace(-1.0, 1.0, 12).astype(dtype), np.linspace(0.5, -2.0, 6).astype(dtype)
        block_median(acts, deltas, layers, bounds, a, 10, 1e-7, 1e-10, np.empty((3, 3), dtype), np.empty(3, dtype))


if __name__ == "__main__":
    warm_up()
