"""nn.LayerNorm: group gradients of its affine parameters."""

from __future__ import annotations

from typing import Optional

import torch.nn.functional as F
from torch import Tensor, nn

from robustgrad.grad_sample.groups import SampleGroups
from robustgrad.grad_sample.registry import register_per_sample_grad


@register_per_sample_grad(nn.LayerNorm)
def _layer_norm_grads(
    layer: nn.LayerNorm, a: Tensor, delta: Tensor, groups: SampleGroups
) -> Optional[dict[Tensor, Tensor]]:
    if layer.weight is None:
        return None
    # grad_gamma = sum delta * x_hat, grad_beta = sum delta, over everything but the normalised dims
    x_hat = F.layer_norm(a, layer.normalized_shape, eps=layer.eps)
    shape = layer.normalized_shape
    d_g = groups.stack(delta.reshape(delta.shape[0], -1, *shape)).flatten(1, 2)
    x_g = groups.stack(x_hat.reshape(x_hat.shape[0], -1, *shape)).flatten(1, 2)
    grads: dict[Tensor, Tensor] = {layer.weight: (d_g * x_g).sum(1)}
    if layer.bias is not None:
        grads[layer.bias] = d_g.sum(1)
    return grads
