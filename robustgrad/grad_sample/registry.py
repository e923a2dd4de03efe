"""The layer rules' registry: per layer type, its group gradients, and shortcuts to per-sample norms and Grams."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Optional, TypeVar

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
GradSampler = Callable[[nn.Module, Tensor, Tensor, "SampleGroups"], Optional[dict[Tensor, Tensor]]]
# (layer, activations, backprops) -> {param: [N]} squared norms of the per-sample gradients, or None.
SqNormSampler = Callable[[nn.Module, Tensor, Tensor], Optional[dict[Tensor, Tensor]]]
# (layer, activations, backprops) -> {param: [N, N]} Gram matrices <g_n, g_m> of the per-sample gradients, or None.
GramSampler = Callable[[nn.Module, Tensor, Tensor], Optional[dict[Tensor, Tensor]]]

GRAD_SAMPLERS: dict[type[nn.Module], GradSampler] = {}
SQ_NORM_SAMPLERS: dict[type[nn.Module], SqNormSampler] = {}
GRAM_SAMPLERS: dict[type[nn.Module], GramSampler] = {}

# a rule of one layer type: its first argument is that type (a subtype of nn.Module), so the decorators keep the
# rule's own signature (a table looks rules up by the layer's type, which the aliases above cannot express)
_Rule = TypeVar("_Rule", bound=Callable[..., Optional[dict[Tensor, Tensor]]])


def _registrar(table: dict[type[nn.Module], Any], layer_types: tuple[type[nn.Module], ...]) -> Callable[[_Rule], _Rule]:
    def decorator(fn: _Rule) -> _Rule:
        for layer_type in layer_types:
            table[layer_type] = fn
        return fn

    return decorator


def register_per_sample_grad(*layer_types: type[nn.Module]) -> Callable[[_Rule], _Rule]:
    """Register `fn(layer, activations, backprops, groups) -> {param: grads [G, *shape]}` for layer types."""
    return _registrar(GRAD_SAMPLERS, layer_types)


def register_per_sample_sq_norm(*layer_types: type[nn.Module]) -> Callable[[_Rule], _Rule]:
    """Register `fn(layer, activations, backprops) -> {param: squared per-sample norms [N]}` for layer types."""
    return _registrar(SQ_NORM_SAMPLERS, layer_types)


def register_per_sample_gram(*layer_types: type[nn.Module]) -> Callable[[_Rule], _Rule]:
    """Register `fn(layer, activations, backprops) -> {param: Gram matrix [N, N]}` for layer types."""
    return _registrar(GRAM_SAMPLERS, layer_types)
