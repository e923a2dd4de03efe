"""nn.Embedding: group gradients of the table, summed over the positions that look each row up."""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

from robustgrad.grad_sample.groups import SampleGroups
from robustgrad.grad_sample.registry import register_per_sample_grad


@register_per_sample_grad(nn.Embedding)
def _embedding_grads(
    layer: nn.Embedding, ids: Tensor, delta: Tensor, groups: SampleGroups
) -> Optional[dict[Tensor, Tensor]]:
    if layer.sparse or layer.scale_grad_by_freq or layer.max_norm is not None:
        return None
    # grad of row v for group g = sum of delta over the positions of group g that look up v
    n, dim = ids.shape[0], layer.embedding_dim
    ids_g = groups.stack(ids.reshape(n, -1)).flatten(1)
    d_g = groups.stack(delta.reshape(n, -1, dim)).flatten(1, 2)
    rows = ids_g + layer.num_embeddings * torch.arange(groups.num_groups, device=ids.device)[:, None]
    grads = delta.new_zeros(groups.num_groups * layer.num_embeddings, dim)
    grads.index_add_(0, rows.flatten(), d_g.reshape(-1, dim))
    grads = grads.view(groups.num_groups, layer.num_embeddings, dim)
    if layer.padding_idx is not None:
        grads[:, layer.padding_idx] = 0
    return {layer.weight: grads}
