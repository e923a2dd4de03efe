"""nn.Linear: group gradients as one batched matmul, per-sample norms and Grams from one backward (no
per-sample tensor: `|delta_n a_n^T|^2 = |a_n|^2 |delta_n|^2`)."""

from __future__ import annotations

from typing import Optional, cast

import torch
from torch import Tensor, nn

from robustgrad import _compat
from robustgrad.grad_sample.groups import SampleGroups
from robustgrad.grad_sample.registry import (
    register_per_sample_grad,
    register_per_sample_gram,
    register_per_sample_sq_norm,
)


@register_per_sample_grad(nn.Linear)
def _linear_grads(layer: nn.Linear, a: Tensor, delta: Tensor, groups: SampleGroups) -> dict[Tensor, Tensor]:
    # grad_W(group g) = sum_{n in g} delta_n^T a_n: one bmm over groups (one matmul for a single group)
    weight, bias = _weight_and_bias(layer)
    if groups.num_groups == 1:
        a_1, d_1 = a.reshape(-1, layer.in_features), delta.reshape(-1, layer.out_features)
        grads = {weight: (d_1.T @ a_1).unsqueeze(0)}
        if bias is not None:
            grads[bias] = d_1.sum(0, keepdim=True)
        return grads
    if a.dim() > 2:  # sequences: every position of a sample belongs to its group
        a_g = groups.stack(_flat_batch(a, layer.in_features)).flatten(1, -2)
        d_g = groups.stack(_flat_batch(delta, layer.out_features)).flatten(1, -2)
    else:
        a_g, d_g = groups.stack(a), groups.stack(delta)
    grads = {weight: torch.bmm(d_g.mT, a_g)}
    if bias is not None:
        grads[bias] = d_g.sum(1)
    return grads


@register_per_sample_sq_norm(nn.Linear)
def _linear_sq_norms(layer: nn.Linear, a: Tensor, delta: Tensor) -> dict[Tensor, Tensor]:
    weight, bias = _weight_and_bias(layer)
    if a.dim() == 2:  # |delta_n a_n^T|_F^2 = |a_n|^2 |delta_n|^2
        d_sq = torch.linalg.vecdot(delta, delta)
        norms = {weight: torch.linalg.vecdot(a, a) * d_sq}
        if bias is not None:
            norms[bias] = d_sq
        return norms
    a3, d3 = _flat_batch(a, layer.in_features), _flat_batch(delta, layer.out_features)
    # sequences: |sum_t delta_t a_t^T|^2 = sum_{t,s} (delta_t . delta_s)(a_t . a_s)
    norms = {weight: (d3 @ d3.transpose(1, 2) * (a3 @ a3.transpose(1, 2))).sum((1, 2))}
    if bias is not None:
        norms[bias] = d3.sum(1).pow(2).sum(1)
    return norms


@register_per_sample_gram(nn.Linear)
def _linear_grams(layer: nn.Linear, a: Tensor, delta: Tensor) -> Optional[dict[Tensor, Tensor]]:
    if a.dim() != 2:  # sequences: per-sample gradients are the cheaper way to the Gram matrix
        return None
    # <delta_n a_n^T, delta_m a_m^T>_F = (delta_n . delta_m)(a_n . a_m)
    weight, bias = _weight_and_bias(layer)
    dd = delta @ delta.T
    grams = {weight: dd * (a @ a.T)}
    if bias is not None:
        grams[bias] = dd
    return grams


def _weight_and_bias(layer: nn.Linear) -> tuple[Tensor, Optional[Tensor]]:
    """The layer's parameters, read without `nn.Module.__getattr__` (the hot path: see `robustgrad._compat`)."""
    weight = cast(Tensor, _compat.own_parameter(layer, "weight"))  # a Linear always holds its weight
    return weight, _compat.own_parameter(layer, "bias")


def _flat_batch(x: Tensor, features: int) -> Tensor:
    """`[N, *, features] -> [N, T, features]`."""
    return x.reshape(x.shape[0], -1, features)
