"""The layer rules' registry: per layer type, its group gradients, and shortcuts to per-sample norms and Grams."""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Optional

from torch import Tensor, nn

if TYPE_CHECKING:
    from robustgrad.grad_sample.groups import SampleGroups

__all__ = [
    "GradSampler",
    "SqNormSampler",
    "GramSampler",
    "GRAD_SAMPLERS",
    "SQ_NORM_SAMPLERS",
    "GRAM_SAMPLERS",
    "register_per_sample_grad",
    "register_per_sample_sq_norm",
    "register_per_sample_gram",
]

# (layer, activations [N, ...], backprops [N, ...] already scaled by 1/|B_g|, groups) -> {param: [G, *param.shape]},
# or None when this layer's configuration is not supported (its parameters then take the exact path).
GradSampler = Callable[[nn.Module, Tensor, Tensor, "SampleGroups"], Optional[dict[nn.Parameter, Tensor]]]
# (layer, activations, backprops) -> {param: [N]} squared norms of the per-sample gradients, or None.
SqNormSampler = Callable[[nn.Module, Tensor, Tensor], Optional[dict[nn.Parameter, Tensor]]]
# (layer, activations, backprops) -> {param: [N, N]} Gram matrices <g_n, g_m> of the per-sample gradients, or None.
GramSampler = Callable[[nn.Module, Tensor, Tensor], Optional[dict[nn.Parameter, Tensor]]]

GRAD_SAMPLERS: dict[type[nn.Module], GradSampler] = {}
SQ_NORM_SAMPLERS: dict[type[nn.Module], SqNormSampler] = {}
GRAM_SAMPLERS: dict[type[nn.Module], GramSampler] = {}


def _registrar(table: dict[type[nn.Module], Callable], layer_types: tuple[type[nn.Module], ...]) -> Callable:
    def decorator(fn: Callable) -> Callable:
        for layer_type in layer_types:
            table[layer_type] = fn
        return fn

    return decorator


def register_per_sample_grad(*layer_types: type[nn.Module]) -> Callable[[GradSampler], GradSampler]:
    """Register `fn(layer, activations, backprops, groups) -> {param: grads [G, *shape]}` for layer types."""
    return _registrar(GRAD_SAMPLERS, layer_types)


def register_per_sample_sq_norm(*layer_types: type[nn.Module]) -> Callable[[SqNormSampler], SqNormSampler]:
    """Register `fn(layer, activations, backprops) -> {param: squared per-sample norms [N]}` for layer types."""
    return _registrar(SQ_NORM_SAMPLERS, layer_types)


def register_per_sample_gram(*layer_types: type[nn.Module]) -> Callable[[GramSampler], GramSampler]:
    """Register `fn(layer, activations, backprops) -> {param: Gram matrix [N, N]}` for layer types."""
    return _registrar(GRAM_SAMPLERS, layer_types)
