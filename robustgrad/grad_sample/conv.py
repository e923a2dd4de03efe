"""nn.Conv2d: group gradients as a matmul over unfolded patches."""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from robustgrad.grad_sample.groups import SampleGroups
from robustgrad.grad_sample.registry import register_per_sample_grad


@register_per_sample_grad(nn.Conv2d)
def _conv2d_grads(layer: nn.Conv2d, a: Tensor, delta: Tensor, groups: SampleGroups) -> Optional[dict[Tensor, Tensor]]:
    if layer.groups != 1 or layer.padding_mode != "zeros" or isinstance(layer.padding, str) or a.dim() != 4:
        return None
    # conv as a matmul over unfolded patches: grad_W(g) = sum_{n in g, l} delta_{n,l} patch_{n,l}^T
    patches = F.unfold(a, layer.kernel_size, dilation=layer.dilation, padding=layer.padding, stride=layer.stride)
    n, out = delta.shape[:2]
    p_g = groups.stack(patches.transpose(1, 2)).flatten(1, 2)  # [G, m*L, C*k*k]
    d_g = groups.stack(delta.reshape(n, out, -1).transpose(1, 2)).flatten(1, 2)  # [G, m*L, out]
    grads = {layer.weight: torch.bmm(d_g.transpose(1, 2), p_g).view(groups.num_groups, *layer.weight.shape)}
    if layer.bias is not None:
        grads[layer.bias] = d_g.sum(1)
    return grads
