"""The b x b loop of :mod:`robustgrad.median`, compiled: Weiszfeld's iteration with Newton steps and Vardi–Zhang's
test, on the Gram matrix of the points (App. C, Alg. 3).

The arrays are tiny (b = 8 points in GMOM): interpreted NumPy spent ~100 calls of ~1 µs each per median, far
more than the arithmetic, so the loop is compiled with numba (cached on disk after the first call). Inputs are
float64 host arrays; ``point = -1`` stands for "no data point is the median".
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["gram_median", "centred_median"]

NOT_FINITE = -2
"""``point`` returned by :func:`gram_median` when the Gram matrix holds NaN or Inf."""


@njit(cache=True)
def gram_median(gram, a, max_iter, tol, eps):
    """The median of the points with Gram matrix ``K = gram`` (b, b) and normalised weights ``a``:
    ``(lam, iterations, converged, point)`` with ``z = sum_j lam_j x_j``; ``point = NOT_FINITE`` if K is not finite.

    Centring by the weighted mean: ``C C^T = (I - 1 a^T) K (I - a 1^T)``, ``C mean = (I - 1 a^T) K a``,
    ``||mean||^2 = a^T K a``."""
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


@njit(cache=True)
def centred_median(gram, centred_dot_mean, mean_sq, a, max_iter, tol, eps):
    """The median from ``gram = C C^T`` (b, b) of the centred points, ``centred_dot_mean = C mean`` (b,),
    ``mean_sq = ||mean||^2`` and the normalised weights ``a``: ``(lam, iterations, converged, point)``.

    Points of weight zero do not count: the iteration runs on the others."""
    kept = np.flatnonzero(a)
    if len(kept) == len(a):
        return _median(np.ascontiguousarray(gram), centred_dot_mean, mean_sq, a, max_iter, tol, eps)
    sub = np.ascontiguousarray(gram[kept][:, kept])
    lam, iterations, converged, point = _median(sub, centred_dot_mean[kept], mean_sq, a[kept], max_iter, tol, eps)
    full = np.zeros(len(a))
    full[kept] = lam
    return full, iterations, converged, point if point < 0 else kept[point]


@njit(cache=True)
def _median(gram, centred_dot_mean, mean_sq, a, max_iter, tol, eps):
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


@njit(cache=True)
def _descent_step(points, a, y, offsets, distance, objective):
    """One step on f(y) = sum_j w_j ||y - P_j|| from ``y`` (off the data points): Newton's if it lowers f, else
    Weiszfeld's. Returns the new point, its offsets ``y - P``, distances and objective, and whether Newton's was taken.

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


@njit(cache=True)
def _cholesky_solve(h, g):
    """``(h^-1 g, True)`` for a symmetric positive definite ``h`` (Cholesky, ``h = L L^T``), else ``(g, False)``."""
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


@njit(cache=True)
def _seen_from(y, points, a):
    """Offsets ``y - P_j``, distances ``||y - P_j||`` and objective ``sum_j w_j ||y - P_j||`` at ``y``."""
    offsets = y - points
    distance = _row_norms(offsets)
    return offsets, distance, a.dot(distance)


@njit(cache=True)
def _row_norms(offsets):
    return np.sqrt((offsets * offsets).sum(axis=1))


@njit(cache=True)
def _vardi_zhang_step(points, a, k, threshold, distance):
    """Vardi & Zhang (2000) at data point ``k`` (``distance``: of every point from it), with the points within
    ``threshold`` of it (weight eta): ``(point, False)`` if they are the median (the pull r = ||sum_j w_j (x_j - y)
    / ||x_j - y|| || of the others is at most eta), else ``(y + (1 - eta / r)(T - y), True)``, the step towards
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


@njit(cache=True)
def _vertex_weights(a, distance, threshold):
    """Convex weights of a data point as the median (``distance``: of every point from it): the points
    within ``threshold`` of it, by weight."""
    weights = np.where(distance <= threshold, a, 0.0)
    return weights / weights.sum()
