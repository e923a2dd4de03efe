"""Gradients of groups of samples from one backward: the engine behind GMOM and the probe.

Block-GMOM (Sec. 5, Alg. 1) needs the gradient of every block-mean loss; the tail probe (Sec. 3,
App. E) needs the gradient of every single sample. Both are "gradients of groups of samples":
``b`` contiguous blocks for GMOM, ``N`` groups of one for the probe.

Fast path. A forward hook keeps each known layer's input ``a``; ONE backward of ``sum_n l_n``
gives the layer's output gradients ``delta``. For a Linear layer the gradient of group ``g`` is

.. math::  \\nabla_W \\frac{1}{|B_g|}\\sum_{n \\in B_g} \\ell_n = \\frac{1}{|B_g|}\\sum_{n \\in B_g} \\delta_n a_n^\\top ,

one batched matmul over groups: the same FLOPs as the ordinary weight gradient, which the backward
no longer computes. Per-sample squared norms even skip the matmul: ``|g_n|^2 = |a_n|^2 |delta_n|^2``.

Exact path. Parameters that no registered layer owns (a bare log-std ``nn.Parameter``, an unknown
layer, weights used functionally) take batched autograd over their own part of the graph:
``autograd.grad(l, params, grad_outputs=M, is_grads_batched=True)`` with ``M[g, n] = 1/|B_g|``.

Assumption of the fast path, as for every per-sample gradient library: sample ``n``'s loss depends
on sample ``n``'s activations only (no train-mode BatchNorm, no batch statistics inside the loss).
Train-mode BatchNorm is detected and switches to the exact path; pass ``exact=True`` for any other
batch-mixing model. Layers see the batch on dim 0.

New layer types plug in with :func:`register_per_sample_grad`.
"""

from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass
from functools import cached_property
from typing import Callable, Iterable, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "SampleGroups",
    "GroupGradients",
    "register_per_sample_grad",
    "register_per_sample_sq_norm",
    "GRAD_SAMPLERS",
    "SQ_NORM_SAMPLERS",
]

# (layer, activations [N, ...], backprops [N, ...] already scaled by 1/|B_g|, groups) -> {param: [G, *param.shape]},
# or None when this layer's configuration is not supported (its parameters then take the exact path).
GradSampler = Callable[[nn.Module, Tensor, Tensor, "SampleGroups"], Optional[dict[nn.Parameter, Tensor]]]
# (layer, activations, backprops) -> {param: [N]} squared norms of the per-sample gradients, or None.
SqNormSampler = Callable[[nn.Module, Tensor, Tensor], Optional[dict[nn.Parameter, Tensor]]]

GRAD_SAMPLERS: dict[type[nn.Module], GradSampler] = {}
SQ_NORM_SAMPLERS: dict[type[nn.Module], SqNormSampler] = {}


def register_per_sample_grad(*layer_types: type[nn.Module]) -> Callable[[GradSampler], GradSampler]:
    """Register ``fn(layer, activations, backprops, groups) -> {param: grads [G, *shape]}`` for layer types."""

    def decorator(fn: GradSampler) -> GradSampler:
        for layer_type in layer_types:
            GRAD_SAMPLERS[layer_type] = fn
        return fn

    return decorator


def register_per_sample_sq_norm(*layer_types: type[nn.Module]) -> Callable[[SqNormSampler], SqNormSampler]:
    """Register ``fn(layer, activations, backprops) -> {param: squared per-sample norms [N]}`` for layer types."""

    def decorator(fn: SqNormSampler) -> SqNormSampler:
        for layer_type in layer_types:
            SQ_NORM_SAMPLERS[layer_type] = fn
        return fn

    return decorator


@dataclass(frozen=True)
class SampleGroups:
    """``N`` samples split into ``G`` contiguous near-equal groups.

    Like :func:`torch.tensor_split`: the first ``N % G`` groups hold ``ceil(N / G)`` samples, the
    others ``floor(N / G)``. ``SampleGroups(N, N)`` is one group per sample.
    """

    num_samples: int
    num_groups: int

    def __post_init__(self) -> None:
        if self.num_groups < 1:
            raise ValueError(f"num_groups must be >= 1, got {self.num_groups}")
        if self.num_samples < self.num_groups:
            raise ValueError(
                f"cannot split {self.num_samples} samples into {self.num_groups} groups: "
                f"use a batch of at least {self.num_groups} samples or fewer groups"
            )

    @cached_property
    def sizes(self) -> tuple[int, ...]:
        small, extra = divmod(self.num_samples, self.num_groups)
        return tuple(small + 1 if g < extra else small for g in range(self.num_groups))

    @property
    def max_size(self) -> int:
        return -(-self.num_samples // self.num_groups)

    def stack(self, x: Tensor) -> Tensor:
        """``[N, ...] -> [G, max_size, ...]``, the shorter groups padded with zero rows."""
        n, g, m = self.num_samples, self.num_groups, self.max_size
        if n == g * m:
            return x.reshape(g, m, *x.shape[1:])
        big = n % g
        head = x[: big * m].reshape(big, m, *x.shape[1:])
        tail = x[big * m :].reshape(g - big, m - 1, *x.shape[1:])
        tail = torch.cat([tail, x.new_zeros(g - big, 1, *x.shape[1:])], dim=1)
        return torch.cat([head, tail], dim=0)

    def sample_weights(self, like: Tensor) -> Tensor:
        """``[N]``: ``1 / |B_g|`` of each sample's group (the block-mean weights)."""
        return _sample_weights(self.num_samples, self.num_groups, like.dtype, like.device)

    def mean_matrix(self, like: Tensor) -> Tensor:
        """``[G, N]`` with ``M[g, n] = 1/|B_g|`` for ``n`` in group ``g``: block means as ``M @ l``."""
        return _mean_matrix(self.num_samples, self.num_groups, like.dtype, like.device)


@functools.lru_cache(maxsize=64)
def _mean_matrix(n: int, g: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    sizes = torch.tensor(SampleGroups(n, g).sizes, device=device)
    group_of = torch.repeat_interleave(torch.arange(g, device=device), sizes)
    return F.one_hot(group_of, g).T.to(dtype) / sizes.to(dtype)[:, None]


@functools.lru_cache(maxsize=64)
def _sample_weights(n: int, g: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    return _mean_matrix(n, g, dtype, device).sum(0)


@dataclass
class _Capture:
    module: nn.Module
    activations: Tensor
    output: Tensor
    versions: tuple[int, int]

    def intact(self) -> bool:
        """False when the input or output was modified in place after the forward."""
        return (self.activations._version, self.output._version) == self.versions


class GroupGradients:
    """Per-group gradients of a per-sample loss for a fixed set of parameters.

    Creating the engine installs a global module forward hook (removed by :meth:`close` or when the
    engine is garbage collected) that records the input of every registered layer owning one of
    ``params``, while grad mode is on. Records are consumed, and dropped, by the next
    :meth:`group_gradients` or :meth:`per_sample_sq_norms` call.

    Args:
        params: the parameters whose gradients are wanted.
        exact: skip the fast path and use batched autograd for every parameter.

    Example:
        >>> model = nn.Linear(3, 2)
        >>> engine = GroupGradients(model.parameters())
        >>> x = torch.randn(8, 3)
        >>> grads = engine.group_gradients(model(x).pow(2).sum(1), SampleGroups(8, 4))
        >>> grads[model.weight].shape
        torch.Size([4, 2, 3])
    """

    def __init__(self, params: Iterable[Tensor], *, exact: bool = False) -> None:
        self.params: list[Tensor] = list(params)
        self.exact = exact
        self._ids = {id(p) for p in self.params}
        self._captures: list[_Capture] = []
        self._batch_mixing = False
        handle = nn.modules.module.register_module_forward_hook(self._on_forward)
        self._finalizer = weakref.finalize(self, handle.remove)

    def close(self) -> None:
        """Remove the forward hook and drop the records."""
        self._finalizer()
        self._captures.clear()

    def track(self, params: Iterable[Tensor]) -> None:
        """Add parameters (e.g. a new optimizer parameter group)."""
        for p in params:
            if id(p) not in self._ids:
                self.params.append(p)
                self._ids.add(id(p))

    def _on_forward(self, module: nn.Module, inputs: tuple, output: object) -> None:
        if self.exact or not torch.is_grad_enabled():
            return
        if isinstance(module, nn.modules.batchnorm._BatchNorm) and module.training:
            self._batch_mixing = True
            return
        if type(module) not in GRAD_SAMPLERS or not inputs or not isinstance(inputs[0], Tensor):
            return
        if not isinstance(output, Tensor) or not output.requires_grad:
            return
        if not any(id(p) in self._ids for p in module.parameters(recurse=False)):
            return
        a = inputs[0].detach()
        self._captures.append(_Capture(module, a, output, (a._version, output._version)))

    def _take_captures(self, n: int) -> list[_Capture]:
        """Consume the records: those in a graph with the batch on dim 0, none if samples mix."""
        captures, mixing = self._captures, self._batch_mixing
        self._captures, self._batch_mixing = [], False
        if self.exact or mixing:
            return []
        return [c for c in captures if c.output.grad_fn is not None and c.output.shape[:1] == (n,)]

    def _backprops(self, loss: Tensor, captures: list[_Capture]) -> list[tuple[_Capture, Tensor]]:
        """One backward of ``sum_n l_n`` to every recorded layer output in the graph of ``loss``."""
        if not captures:
            return []
        deltas = torch.autograd.grad(
            loss.sum(), [c.output for c in captures], allow_unused=True, retain_graph=True
        )
        return [(c, d) for c, d in zip(captures, deltas) if d is not None]

    def _layer_gradients(
        self, pairs: list[tuple[_Capture, Tensor]], groups: SampleGroups, weights: Optional[Tensor] = None
    ) -> dict[Tensor, Tensor]:
        """Fast-path gradients, summed over a layer's calls; a layer with any unusable record is left out."""
        by_module: dict[int, list[tuple[_Capture, Tensor]]] = {}
        for capture, delta in pairs:
            by_module.setdefault(id(capture.module), []).append((capture, delta))
        result: dict[Tensor, Tensor] = {}
        for records in by_module.values():
            module = records[0][0].module
            summed: dict[Tensor, Tensor] = {}
            for capture, delta in records:
                if weights is not None:
                    delta = delta * weights.view(-1, *([1] * (delta.dim() - 1)))
                grads = GRAD_SAMPLERS[type(module)](module, capture.activations, delta, groups) if capture.intact() else None
                if grads is None:
                    summed = {}
                    break
                for p, g in grads.items():
                    summed[p] = summed[p] + g if p in summed.keys() else g
            result.update({p: g for p, g in summed.items() if id(p) in self._ids and p.requires_grad})
        return result

    def _exact_gradients(self, loss: Tensor, params: list[Tensor], groups: SampleGroups) -> dict[Tensor, Optional[Tensor]]:
        """Batched autograd over the graph from ``loss`` to ``params``: rows of ``M @ l`` (see module doc)."""
        if not params:
            return {}
        grads = torch.autograd.grad(
            loss, params, grad_outputs=groups.mean_matrix(loss), is_grads_batched=True, allow_unused=True
        )
        return dict(zip(params, grads))

    def _remaining(self, done: dict[Tensor, Tensor]) -> list[Tensor]:
        return [p for p in self.params if p.requires_grad and p not in done.keys()]

    def group_gradients(self, loss: Tensor, groups: SampleGroups) -> dict[Tensor, Tensor]:
        """Gradients of the group-mean losses ``(1/|B_g|) sum_{n in B_g} l_n``.

        Args:
            loss: per-sample loss ``[N]`` attached to the parameters' graph.
            groups: how the ``N`` samples are grouped.

        Returns:
            ``{param: [G, *param.shape]}`` for every tracked parameter that requires grad, in
            tracking order; parameters the loss does not reach are left out (as autograd leaves
            their ``.grad`` at ``None``).

        Raises:
            ValueError: if the loss does not depend on any tracked parameter.
        """
        pairs = self._backprops(loss, self._take_captures(loss.shape[0]))
        result = self._layer_gradients(pairs, groups, groups.sample_weights(loss))
        exact = self._exact_gradients(loss, self._remaining(result), groups)
        result.update({p: g for p, g in exact.items() if g is not None})
        if not result:
            raise ValueError(_NOT_ATTACHED)
        return {p: result[p] for p in self.params if p in result.keys()}

    def per_sample_sq_norms(self, loss: Tensor) -> dict[Tensor, Tensor]:
        """Squared norms ``|nabla_p l_n|^2`` ``[N]`` per tracked parameter.

        Layers with a registered norm rule, called once in the graph, give the norms without any
        per-sample tensor; the others fall back to per-sample gradients (fast path, then exact).
        """
        n = loss.shape[0]
        pairs = self._backprops(loss, self._take_captures(n))
        calls: dict[int, int] = {}
        for capture, _ in pairs:
            calls[id(capture.module)] = calls.get(id(capture.module), 0) + 1
        norms: dict[Tensor, Tensor] = {}
        pending: list[tuple[_Capture, Tensor]] = []
        for capture, delta in pairs:
            rule = SQ_NORM_SAMPLERS.get(type(capture.module))
            single = calls[id(capture.module)] == 1 and capture.intact()
            sq = rule(capture.module, capture.activations, delta) if (rule and single) else None
            if sq is None:
                pending.append((capture, delta))
            else:
                norms.update({p: v for p, v in sq.items() if id(p) in self._ids and p.requires_grad})
        per_sample = SampleGroups(n, n)
        grads: dict[Tensor, Optional[Tensor]] = dict(self._layer_gradients(pending, per_sample))
        grads.update(self._exact_gradients(loss, [p for p in self._remaining(norms) if p not in grads.keys()], per_sample))
        norms.update({p: g.flatten(1).pow(2).sum(1) for p, g in grads.items() if g is not None})
        if not norms:
            raise ValueError(_NOT_ATTACHED)
        return {p: norms[p] for p in self.params if p in norms.keys()}


_NOT_ATTACHED = (
    "the per-sample loss does not depend on any of the parameters: compute it from the model's "
    "output with grad enabled (not under torch.no_grad() or from detached tensors)"
)


def _flat_batch(x: Tensor, features: int) -> Tensor:
    """``[N, *, features] -> [N, T, features]``."""
    return x.reshape(x.shape[0], -1, features)


# ----------------------------------------------------------------------------------------------
# Layer rules
# ----------------------------------------------------------------------------------------------


@register_per_sample_grad(nn.Linear)
def _linear_grads(layer: nn.Linear, a: Tensor, delta: Tensor, groups: SampleGroups) -> dict[nn.Parameter, Tensor]:
    # grad_W(group g) = sum_{n in g} delta_n^T a_n: one bmm over groups
    a_g = groups.stack(_flat_batch(a, layer.in_features)).flatten(1, 2)
    d_g = groups.stack(_flat_batch(delta, layer.out_features)).flatten(1, 2)
    grads = {layer.weight: torch.bmm(d_g.transpose(1, 2), a_g)}
    if layer.bias is not None:
        grads[layer.bias] = d_g.sum(1)
    return grads


@register_per_sample_sq_norm(nn.Linear)
def _linear_sq_norms(layer: nn.Linear, a: Tensor, delta: Tensor) -> dict[nn.Parameter, Tensor]:
    a3, d3 = _flat_batch(a, layer.in_features), _flat_batch(delta, layer.out_features)
    if a3.shape[1] == 1:  # |delta_n a_n^T|_F^2 = |a_n|^2 |delta_n|^2 (DESIGN.md §4)
        d_sq = d3.pow(2).sum((1, 2))
        norms = {layer.weight: a3.pow(2).sum((1, 2)) * d_sq}
        if layer.bias is not None:
            norms[layer.bias] = d_sq
        return norms
    # sequences: |sum_t delta_t a_t^T|^2 = sum_{t,s} (delta_t . delta_s)(a_t . a_s)
    norms = {layer.weight: (d3 @ d3.transpose(1, 2) * (a3 @ a3.transpose(1, 2))).sum((1, 2))}
    if layer.bias is not None:
        norms[layer.bias] = d3.sum(1).pow(2).sum(1)
    return norms


@register_per_sample_grad(nn.LayerNorm)
def _layer_norm_grads(
    layer: nn.LayerNorm, a: Tensor, delta: Tensor, groups: SampleGroups
) -> Optional[dict[nn.Parameter, Tensor]]:
    if layer.weight is None:
        return None
    # grad_gamma = sum delta * x_hat, grad_beta = sum delta, over everything but the normalised dims
    x_hat = F.layer_norm(a, layer.normalized_shape, eps=layer.eps)
    shape = layer.normalized_shape
    d_g = groups.stack(delta.reshape(delta.shape[0], -1, *shape)).flatten(1, 2)
    x_g = groups.stack(x_hat.reshape(x_hat.shape[0], -1, *shape)).flatten(1, 2)
    grads = {layer.weight: (d_g * x_g).sum(1)}
    if layer.bias is not None:
        grads[layer.bias] = d_g.sum(1)
    return grads


@register_per_sample_grad(nn.Embedding)
def _embedding_grads(
    layer: nn.Embedding, ids: Tensor, delta: Tensor, groups: SampleGroups
) -> Optional[dict[nn.Parameter, Tensor]]:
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


@register_per_sample_grad(nn.Conv2d)
def _conv2d_grads(
    layer: nn.Conv2d, a: Tensor, delta: Tensor, groups: SampleGroups
) -> Optional[dict[nn.Parameter, Tensor]]:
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
