"""Block-GMOM's aggregation of Linear layers in one compiled call on the CPU (Sec. 5, Alg. 1, lines 2–5).

Given the per-sample factors of every layer, its inputs ``a_n`` and output gradients ``delta_n`` (one backward,
:mod:`robustgrad.grad_sample`), the call forms the block gradients ``W_g = sum_{n in B_g} delta_n a_n^T`` (and
``b_g = sum_{n in B_g} delta_n``) side by side in one ``(G, D)`` matrix, takes their ``G x G`` Gram matrix in
float64, runs the geometric median on it (:mod:`robustgrad._weiszfeld`) and writes the median's combination of the
block gradients. The same work in torch ops costs ~25 small kernel launches with Python in between, ~3x longer for
the PPO networks (64-64 MLPs, 8 blocks of 8 samples).

A parameter that reaches the batch through a broadcast (a state-independent log-std) is a bias alone, a "layer"
with no inputs: its per-sample gradients are its deltas.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from robustgrad._weiszfeld import NOT_FINITE, gram_median

__all__ = ["LAYER_COLUMNS", "block_median"]

LAYER_COLUMNS = ("acts_offset", "inputs", "deltas_offset", "outputs", "bias", "column")
"""The int64 columns of the ``layers`` table: where the layer's ``(N, inputs)`` inputs and ``(N, outputs)`` output
gradients start in the flat ``acts`` and ``deltas`` buffers, whether it has a bias, and where its weight (then its
bias) starts in the block-gradient layout. A broadcast parameter is a bias alone (0 inputs)."""


@njit(cache=True)
def block_median(acts, deltas, layers, bounds, a, max_iter, tol, eps, blocks, out):
    """The geometric median of the ``G`` block gradients of the layers in ``layers``, written into ``out`` (D,).

    Args:
        acts, deltas: the layers' ``(N, inputs)`` inputs and ``(N, outputs)`` output gradients, each flattened
            (row-major), one after the other (one dtype).
        layers: ``(L, 6)`` int64 table, columns :data:`LAYER_COLUMNS`.
        bounds: ``(G + 1,)`` int64 sample boundaries of the blocks.
        a: ``(G,)`` float64 normalised weights of the blocks.
        max_iter, tol, eps: as :func:`robustgrad.median.geometric_median`.
        blocks: ``(G, D)`` workspace of the inputs' dtype, overwritten with the block gradients.

    Returns:
        ``(lam, iterations, converged, point, gram)``: the median ``sum_g lam_g X_g`` (``point`` a block that is
        the median, else -1, or ``NOT_FINITE`` with nothing written if a block gradient holds NaN/Inf) and the
        float64 Gram matrix of the blocks.
    """
    _block_gradients(acts, deltas, layers, bounds, blocks)
    x = blocks.astype(np.float64)
    gram = x @ x.T
    lam, iterations, converged, point = gram_median(gram, a, max_iter, tol, eps)
    if point != NOT_FINITE:
        out[:] = lam @ x
    return lam, iterations, converged, point, gram


@njit(cache=True)
def _block_gradients(acts, deltas, layers, bounds, blocks):
    """Row g of ``blocks``: ``W_g = D_g^T A_g`` (row-major) then ``b_g = D_g^T 1`` of every layer."""
    n = bounds[-1]
    for layer in range(layers.shape[0]):
        acts_offset, inputs, deltas_offset, outputs, bias, column = layers[layer]
        a = acts[acts_offset:acts_offset + n * inputs].reshape(n, inputs)
        d = deltas[deltas_offset:deltas_offset + n * outputs].reshape(n, outputs)
        for g in range(len(bounds) - 1):
            lo, hi = bounds[g], bounds[g + 1]
            if inputs:
                np.dot(d[lo:hi].T, a[lo:hi], blocks[g, column:column + outputs * inputs].reshape(outputs, inputs))
            if bias:
                blocks[g, column + outputs * inputs:column + outputs * (inputs + 1)] = d[lo:hi].sum(axis=0)
