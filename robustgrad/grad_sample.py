"""Gradients of groups of samples from one backward: the engine behind GMOM and the probe.

Block-GMOM (Sec. 5, Alg. 1) needs the gradient of every block-mean loss; the tail probe (Sec. 3,
App. E) needs the gradient of every single sample. Both are "gradients of groups of samples":
``b`` contiguous blocks for GMOM, ``N`` groups of one for the probe.

Fast path. A forward hook leaves the input ``a`` of each call of a known layer on the autograd
node of its output (an ``nn.Linear`` of a model given as ``modules`` needs no hook: its ``addmm`` node
already saved ``a`` for the weight gradient); a walk of the loss's graph finds these records, and ONE backward of
``sum_n l_n`` with the layers' outputs as its inputs returns their gradients ``delta``. For a
Linear layer the gradient of group ``g`` is

.. math::  \\nabla_W \\frac{1}{|B_g|}\\sum_{n \\in B_g} \\ell_n = \\frac{1}{|B_g|}\\sum_{n \\in B_g} \\delta_n a_n^\\top ,

one batched matmul over groups: the same FLOPs as the ordinary weight gradient, which that
backward does not compute (it asks for the layers' outputs, not their parameters).
Per-sample squared norms even skip the matmul: ``|g_n|^2 = |a_n|^2 |delta_n|^2``. The records hang
on the autograd graph and are freed with it; with ``retain_graph=True`` the same forward can be
measured again and then backpropagated by its owner.

Broadcast path. A parameter that no layer owns, such as a state-independent log-std, usually meets
the batch through an ``expand`` (``log_std.expand_as(mean)``, or ``torch.distributions.Normal(mean,
log_std.exp())``, which broadcasts its arguments). The same walk finds such expands whose input
is the parameter itself or an elementwise function ``h`` of it; the same backward returns the
gradient ``delta`` of the expanded tensor, and sample ``n``'s gradient is ``h'(p) * delta_n`` summed
over the expanded dimensions. A parameter that also reaches the loss another way is not taken here.

Exact path. The other parameters (a bare parameter used some other way, an unknown layer, weights
used functionally, a layer's parameter that also meets the loss outside the layer's calls: tied weights, a
decay term inside the per-sample loss) take batched autograd over their own part of the graph:
``autograd.grad(l, params, grad_outputs=M, is_grads_batched=True)`` with ``M[g, n] = 1/|B_g|``.

Assumption of the fast path, as for every per-sample gradient library: sample ``n``'s loss depends
on sample ``n``'s activations only (no train-mode BatchNorm, no batch statistics inside the loss).
A train-mode BatchNorm in the loss's graph is detected (its forward marks its output's node) and
switches to the exact path; pass ``exact=True`` for any other batch-mixing model. Layers see the
batch on dim 0.

New layer types plug in with :func:`register_per_sample_grad`; :func:`register_per_sample_sq_norm`
and :func:`register_per_sample_gram` add shortcuts to their per-sample gradient norms and Gram
matrices (used by the probe, :mod:`robustgrad.probe`) that need no per-sample tensor.
"""

from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass
from functools import cached_property
from typing import Callable, Iterable, Optional, Union

import numpy as np
import torch
import torch.nn.functional as F
from scipy.linalg import blas
from torch import Tensor, nn
from torch.autograd.graph import GradientEdge, Node, _engine_run_backward, get_gradient_edge

__all__ = [
    "check_per_sample_loss",
    "SampleGroups",
    "GroupGradients",
    "GroupGrams",
    "LinearFactors",
    "register_per_sample_grad",
    "register_per_sample_sq_norm",
    "register_per_sample_gram",
    "GRAD_SAMPLERS",
    "SQ_NORM_SAMPLERS",
    "GRAM_SAMPLERS",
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


def register_per_sample_gram(*layer_types: type[nn.Module]) -> Callable[[GramSampler], GramSampler]:
    """Register ``fn(layer, activations, backprops) -> {param: Gram matrix [N, N]}`` for layer types."""

    def decorator(fn: GramSampler) -> GramSampler:
        for layer_type in layer_types:
            GRAM_SAMPLERS[layer_type] = fn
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

    def bounds(self) -> np.ndarray:
        """``(G + 1,)`` int64, read-only: group ``g`` is samples ``bounds[g]:bounds[g + 1]``."""
        return _bounds(self.num_samples, self.num_groups)

    def sample_weights(self, like: Tensor) -> Tensor:
        """``[N]``: ``1 / |B_g|`` of each sample's group (the block-mean weights)."""
        return _sample_weights(self.num_samples, self.num_groups, like.dtype, like.device)

    def group_index(self, like: Tensor) -> Tensor:
        """``[N]``: the group of each sample."""
        return _group_index(self.num_samples, self.num_groups, like.device)

    def mean_matrix(self, like: Tensor) -> Tensor:
        """``[G, N]`` with ``M[g, n] = 1/|B_g|`` for ``n`` in group ``g``: block means as ``M @ l``."""
        return _mean_matrix(self.num_samples, self.num_groups, like.dtype, like.device)


@functools.lru_cache(maxsize=64)
def _bounds(n: int, g: int) -> np.ndarray:
    bounds = np.cumsum((0, *SampleGroups(n, g).sizes), dtype=np.int64)
    bounds.flags.writeable = False
    return bounds


@functools.lru_cache(maxsize=64)
def _mean_matrix(n: int, g: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    sizes = torch.tensor(SampleGroups(n, g).sizes, device=device)
    group_of = torch.repeat_interleave(torch.arange(g, device=device), sizes)
    return F.one_hot(group_of, g).T.to(dtype) / sizes.to(dtype)[:, None]


@functools.lru_cache(maxsize=64)
def _group_index(n: int, g: int, device: torch.device) -> Tensor:
    return torch.repeat_interleave(torch.arange(g, device=device), torch.tensor(SampleGroups(n, g).sizes, device=device))


@functools.lru_cache(maxsize=64)
def _sample_weights(n: int, g: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    return _mean_matrix(n, g, dtype, device).sum(0)


_RECORDS = "robustgrad.layer_calls"
"""Key, in the metadata of a layer output's autograd node, of that call's records (by output number)."""
_MIXES = "robustgrad.mixes_samples"
"""Key, in the metadata of a train-mode BatchNorm output's node: samples mix below it."""


@dataclass(eq=False, slots=True)
class _Record:
    """One recorded call of a registered layer: its input, detached, that input's version, and the autograd nodes of
    its tensor inputs that need a gradient (where a walk of the graph goes on below the layer)."""

    module: nn.Module
    activations: Tensor
    version: int
    sources: tuple[Optional[Node], ...]

    def intact(self) -> bool:
        """False when the input was modified in place after the forward."""
        return self.activations._version == self.version


def _record_call(module: nn.Module, inputs: tuple, output: object) -> None:
    """Forward hook body: keep a registered layer's input on the autograd node of its output (or mark a
    train-mode BatchNorm's), where a walk of the loss's graph finds it; the record is freed with the graph.

    The node is the layer's own result even if the output is later modified in place, so the gradient
    flowing into it is the ``delta`` the layer rules need."""
    if not isinstance(output, Tensor) or output.grad_fn is None:  # no graph: no-grad mode, or no parameter
        return
    if type(module) not in GRAD_SAMPLERS:
        if module.training:
            output.grad_fn.metadata[_MIXES] = True
        return
    if inputs and isinstance(inputs[0], Tensor):
        sources = tuple(get_gradient_edge(x).node for x in inputs if isinstance(x, Tensor) and x.requires_grad)
        a = inputs[0].detach()
        output.grad_fn.metadata.setdefault(_RECORDS, {})[output.output_nr] = _Record(module, a, a._version, sources)


def _watched(module: nn.Module) -> bool:
    """Layers whose calls are recorded: registered types, and BatchNorms (which may mix samples)."""
    return type(module) in GRAD_SAMPLERS or isinstance(module, nn.modules.batchnorm._BatchNorm)


# Autograd nodes of elementwise ops with one differentiable input: when the output has the input's
# shape, their Jacobian is diagonal (a bare parameter may pass through them before its expand).
_ELEMENTWISE = frozenset(
    f"{name}Backward{k}"
    for name in (
        "Exp", "Exp2", "Expm1", "Log", "Log2", "Log10", "Log1p", "Sqrt", "Rsqrt", "Reciprocal", "Neg", "Abs",
        "Tanh", "Sigmoid", "Softplus", "Elu", "Sin", "Cos", "Clamp", "ClampMin", "ClampMax",
        "Mul", "Div", "Add", "Sub", "Rsub", "Pow", "Clone", "ToCopy",
    )
    for k in (0, 1)
)


@dataclass(eq=False)
class _Broadcast:
    """An ``expand`` through which a leaf ``p`` reaches the batch: its input is ``h(p)``, ``h`` elementwise;
    ``chain`` is the expand's input edge, ``None`` when ``h`` is the identity."""

    param: Tensor
    chain: Optional[GradientEdge]

    def per_sample(self, delta: Tensor) -> Optional[Tensor]:
        """``[N, *p.shape]``: the gradients w.r.t. ``h(p)`` of each sample, from the gradient ``delta`` of
        the expand's output; ``None`` if that output's dim 0 is not a new (batch) dimension."""
        shape, rest = tuple(self.param.shape), tuple(delta.shape[1:])
        if len(shape) == len(rest) + 1 and shape[:1] == (1,):
            shape = shape[1:]
        elif len(shape) > len(rest):
            return None
        if rest == shape:  # one copy of p per sample: nothing to sum
            return delta if shape == tuple(self.param.shape) else delta.view(delta.shape[0], *self.param.shape)
        per_row = (1,) * (len(rest) - len(shape)) + shape
        return delta.sum_to_size((delta.shape[0], *per_row)).reshape(delta.shape[0], *self.param.shape)

    def derivative(self) -> Optional[Tensor]:
        """``h'(p)``, the diagonal of the chain's Jacobian (``None`` for the identity); needs the graph."""
        if self.chain is None:
            return None
        return torch.autograd.grad([self.chain], [self.param], [torch.ones_like(self.param)], retain_graph=True)[0]


@functools.cache
def _node_types() -> tuple[type, type]:
    """The classes of autograd's ``ExpandBackward0`` and ``AccumulateGrad`` (leaf) nodes."""
    leaf = torch.zeros(1, requires_grad=True)
    expand = leaf.expand(2).grad_fn
    return type(expand), type(expand.next_functions[0][0])


@functools.cache
def _linear_node_types() -> tuple[type, type, type]:
    """The classes of autograd's ``AddmmBackward0`` and ``MmBackward0`` (``F.linear`` on a 2-D input, with and
    without bias) and of the ``TBackward0`` of the weight's transpose."""
    x, w, b = torch.zeros(1, 1), torch.zeros(1, 1, requires_grad=True), torch.zeros(1, requires_grad=True)
    return type(F.linear(x, w, b).grad_fn), type(F.linear(x, w).grad_fn), type(w.t().grad_fn)


def _linear_call(
    node: Node, children: tuple[tuple[Optional[Node], int], ...], linears: dict[int, tuple[nn.Linear, Optional[Tensor]]]
) -> Optional[_Record]:
    """The record of a watched ``nn.Linear``'s call on a 2-D input, read off its ``addmm``/``mm`` node (whose
    ``next_functions`` are ``children``): the input that the node saved for the weight's gradient (no forward hook
    needed). None if the node is no such call (a walk then goes through it: a weight used some other way is a use
    outside its layer)."""
    addmm, _, transpose_type = _linear_node_types()
    transpose = children[-1][0]
    if type(transpose) is not transpose_type:
        return None
    watched = linears.get(id(getattr(transpose.next_functions[0][0], "variable", None)))
    if watched is None:
        return None
    layer, bias = watched
    if type(node) is addmm:
        plain = node._saved_alpha == 1 and node._saved_beta == 1
        if not plain or bias is None or getattr(children[0][0], "variable", None) is not bias:
            return None
        a = node._saved_mat1
    elif bias is None:
        a = node._saved_self
    else:
        return None
    a = a.detach()
    return _Record(layer, a, a._version, (children[-2][0],))


def _as_broadcast(expand: Node) -> Optional[_Broadcast]:
    """The :class:`_Broadcast` of an ``ExpandBackward0`` node, if its input is an elementwise function of one leaf."""
    edge = expand.next_functions[0]
    node = edge[0]
    leaf_type = _node_types()[1]
    while node is not None and type(node) is not leaf_type:
        inputs = [f for f, _ in node.next_functions if f is not None]
        if node.name() not in _ELEMENTWISE or len(inputs) != 1:
            return None
        node = inputs[0]
    if node is None:
        return None
    param = node.variable
    # elementwise ops only broadcast: an expand input of the parameter's shape means no constant enlarged it
    if tuple(getattr(expand, "_saved_self_sym_sizes", ())) != tuple(param.shape) or param.dim() == 0:
        return None
    return _Broadcast(param, None if edge[0] is node else GradientEdge(*edge))


@dataclass
class _Graph:
    """What one walk of a loss's autograd graph finds."""

    calls: list[tuple[GradientEdge, _Record]]  # recorded layer calls: their output edge and record
    broadcasts: list[tuple[GradientEdge, _Broadcast]]  # expands of an elementwise function of a leaf
    direct: set[int]  # ids of the leaves reached some other way than inside those calls and through those expands
    mixes: bool  # a train-mode BatchNorm lies in the graph


def _walk(
    root: Node, linears: Optional[dict[int, tuple[nn.Linear, Optional[Tensor]]]] = None, hooked: bool = True
) -> _Graph:
    """Every node below ``root`` once: layer calls (of ``linears``, the watched Linear layers and their biases by
    weight, read off their nodes; and, if ``hooked``, those that forward hooks left in the nodes' metadata),
    broadcasts of leaves, other uses of leaves. Below a call the walk goes on from the layer's input: the nodes in
    between are the layer's own, and a parameter of it met anywhere else is another use. Unhooked, no metadata is
    read: reading it creates a dict on each node."""
    expand_type, leaf_type = _node_types()
    linear_types = _linear_node_types()[:2] if linears else ()
    graph = _Graph([], [], set(), False)
    seen, stack = {root}, [root]
    while stack:
        node = stack.pop()
        records = None
        if hooked and (metadata := node.metadata):
            records = metadata.get(_RECORDS)
            graph.mixes |= _MIXES in metadata
        if records:
            graph.calls += [(GradientEdge(node, nr), r) for nr, r in records.items()]
            children = [(source, 0) for r in records.values() for source in r.sources]
        else:
            children = node.next_functions
            call = _linear_call(node, children, linears) if type(node) in linear_types else None
            if call is not None:
                graph.calls.append((GradientEdge(node, 0), call))
                children = [(source, 0) for source in call.sources]
        for child, _ in children:
            if child is None:
                continue
            if type(child) is leaf_type:
                graph.direct.add(id(child.variable))
                continue
            if child in seen:
                continue
            seen.add(child)
            broadcast = _as_broadcast(child) if type(child) is expand_type else None
            if broadcast is None:
                stack.append(child)
            else:
                graph.broadcasts.append((GradientEdge(child, 0), broadcast))
    return graph


# One global module forward hook serves every open engine without modules: it is installed while any
# such engine is open, and a forward in no-grad mode (a rollout, an evaluation) costs one check per module call.
_OPEN_ENGINES: "weakref.WeakSet[GroupGradients]" = weakref.WeakSet()
_forward_hook: Optional[torch.utils.hooks.RemovableHandle] = None


def _record_forward(module: nn.Module, inputs: tuple, output: object) -> None:
    if _watched(module) and any(engine.recording for engine in _OPEN_ENGINES):
        _record_call(module, inputs, output)


def _open(engine: GroupGradients) -> None:
    global _forward_hook
    _OPEN_ENGINES.add(engine)
    if _forward_hook is None:
        _forward_hook = nn.modules.module.register_module_forward_hook(_record_forward)


def _release() -> None:
    """Remove the global hook once no engine is open (iteration skips engines being collected)."""
    global _forward_hook
    if _forward_hook is not None and not any(True for _ in _OPEN_ENGINES):
        _forward_hook.remove()
        _forward_hook = None


class _LayerHook:
    """Forward hook on one layer of a given model, which does not keep its engine alive."""

    def __init__(self, engine: GroupGradients) -> None:
        self._engine = weakref.ref(engine)

    def __call__(self, module: nn.Module, inputs: tuple, output: object) -> None:
        engine = self._engine()
        if engine is not None and engine.recording:
            _record_call(module, inputs, output)


def _remove_all(handles: list[torch.utils.hooks.RemovableHandle]) -> None:
    for handle in handles:
        handle.remove()
    handles.clear()


class _Watch:
    """What watches given models: their ``nn.Linear`` layers by weight (their calls are read off the graph, no
    hook), and forward hooks on the other watched layers, attached only while the models run with grad enabled
    and the engine records: a forward pre-hook on each model (if it has such layers) switches them. A no-grad
    forward (a rollout, an evaluation) then costs one check per model call; paused, nothing. Holds its engine
    weakly."""

    def __init__(self, engine: GroupGradients, roots: list[nn.Module]) -> None:
        self._engine = weakref.ref(engine)
        self._hook = _LayerHook(engine)
        watched = {id(m): m for root in roots for m in root.modules() if _watched(m)}.values()
        # their calls are read off the graph; a weight or bias replaced later is not found there: the exact path
        self.linears = {id(m.weight): (m, m.bias) for m in watched if type(m) is nn.Linear}
        self._layers = [m for m in watched if type(m) is not nn.Linear]
        self._roots = roots if self._layers else []
        self._attached: list[torch.utils.hooks.RemovableHandle] = []
        self._switches: list[torch.utils.hooks.RemovableHandle] = []
        self.resume()

    @property
    def hooks_layers(self) -> bool:
        """Whether some watched layer is hooked (else no call is recorded in the nodes' metadata)."""
        return bool(self._layers)

    def _switch(self, module: nn.Module, inputs: tuple) -> None:
        engine = self._engine()
        self._attach(engine is not None and engine.recording and torch.is_grad_enabled())

    def _attach(self, on: bool) -> None:
        if on and not self._attached:
            self._attached += [m.register_forward_hook(self._hook) for m in self._layers]
        elif not on and self._attached:
            _remove_all(self._attached)

    def resume(self) -> None:
        """Switches on the models, the layer hooks attached."""
        if not self._switches:
            self._switches += [root.register_forward_pre_hook(self._switch) for root in self._roots]
        self._attach(True)

    def pause(self) -> None:
        """No hook left on the models."""
        _remove_all(self._switches)
        _remove_all(self._attached)


class GroupGradients:
    """Per-group gradients of a per-sample loss for a fixed set of parameters.

    Creating the engine opens it: a global module forward hook (shared by all open engines) sees the
    layer calls until :meth:`close` or garbage collection; given ``modules``, their layers alone are watched
    (other modules' calls then cost nothing), their Linear layers through the graph itself, without a hook.
    While grad mode is on and :attr:`recording` is true, each call of a hooked layer leaves its input on the
    autograd node of its output.
    The record lives on the graph, so it is freed with the graph: nothing accumulates across
    training steps, and several measurements of one graph (e.g. two losses built from one forward) all
    take the fast path. A measurement walks the loss's graph once, collecting the records of layers
    owning tracked parameters and the broadcasts of the other tracked parameters, then takes ONE
    backward with those layers' outputs and broadcasts as its inputs. Layer calls not recorded take
    the exact path.

    Args:
        params: the parameters whose gradients are wanted.
        exact: skip the fast path and use batched autograd for every parameter.
        modules: the model (or models) holding ``params``, if known: only their layers of registered
            types (and BatchNorms) are watched: Linear layers through the graph (no hook), the others through
            hooks that a call of the model attaches when grad is enabled and detaches when not (no-grad
            forwards then cost ~1 µs, not a hook call per layer); layers outside them, or registered later,
            take the exact path.

    Attributes:
        recording: record layer calls in forwards (default ``True``); a caller that measures only some
            steps, or runs forwards that no measurement uses, turns it off in between: given ``modules``, those
            then carry no hook at all.

    Example:
        >>> model = nn.Linear(3, 2)
        >>> engine = GroupGradients(model.parameters())
        >>> x = torch.randn(8, 3)
        >>> grads = engine.group_gradients(model(x).pow(2).sum(1), SampleGroups(8, 4))
        >>> grads[model.weight].shape
        torch.Size([4, 2, 3])
    """

    def __init__(
        self,
        params: Iterable[Tensor],
        *,
        exact: bool = False,
        modules: Optional[Union[nn.Module, Iterable[nn.Module]]] = None,
    ) -> None:
        self.params: list[Tensor] = list(params)
        self.exact = exact
        self._recording = True
        self._ids = {id(p) for p in self.params}
        self._closed = False
        self._owns: weakref.WeakKeyDictionary[nn.Module, tuple[Tensor, ...]] = weakref.WeakKeyDictionary()
        self._linears: weakref.WeakKeyDictionary[nn.Module, Optional[tuple[Tensor, ...]]] = weakref.WeakKeyDictionary()
        self._watch: Optional[_Watch] = None
        self._layout: Optional[_FactorLayout] = None  # of the last LinearFactors
        if exact:
            return
        if modules is None:
            _open(self)
            weakref.finalize(self, _release)
        else:
            self._watch = _Watch(self, [modules] if isinstance(modules, nn.Module) else list(modules))
            weakref.finalize(self, self._watch.pause)

    @property
    def recording(self) -> bool:
        return self._recording

    @recording.setter
    def recording(self, on: bool) -> None:
        self._recording = bool(on)
        if self._watch is not None and not self._closed:
            if on:
                self._watch.resume()
            else:
                self._watch.pause()

    def close(self) -> None:
        """Stop seeing layer calls; those recorded so far are ignored from now on (the exact path)."""
        self._closed = True
        _OPEN_ENGINES.discard(self)
        _release()
        if self._watch is not None:
            self._watch.pause()

    def track(self, params: Iterable[Tensor]) -> None:
        """Add parameters (e.g. a new optimizer parameter group)."""
        for p in params:
            if id(p) not in self._ids:
                self.params.append(p)
                self._ids.add(id(p))
        self._owns = weakref.WeakKeyDictionary()
        self._linears = weakref.WeakKeyDictionary()
        self._layout = None

    def _owned_by(self, module: nn.Module) -> tuple[Tensor, ...]:
        """The tracked parameters a layer holds itself."""
        owned = self._owns.get(module)
        if owned is None:
            owned = self._owns[module] = tuple(p for p in module.parameters(recurse=False) if id(p) in self._ids)
        return owned

    def _linear_params(self, module: nn.Module) -> Optional[tuple[Tensor, ...]]:
        """``(weight, bias)`` or ``(weight,)`` of an ``nn.Linear`` whose parameters are all tracked, else None."""
        params = self._linears.get(module, False)
        if params is False:
            owned = self._owned_by(module)
            linear = type(module) is nn.Linear and len(owned) == len(list(module.parameters(recurse=False)))
            params = self._linears[module] = owned if linear else None
        return params

    def _backprops(
        self, loss: Tensor, weights: Optional[Tensor] = None
    ) -> tuple[list[tuple[_Record, Tensor]], list[tuple[_Broadcast, Tensor]]]:
        """One backward of ``sum_n w_n l_n`` (``w = 1`` by default; the block means use ``1 / |B_g|``) to the
        outputs of the recorded calls of layers owning tracked parameters and to the broadcasts of the
        other tracked parameters: their gradients, sample ``n``'s already times ``w_n``. None when the graph
        holds a train-mode BatchNorm (samples mix)."""
        if self.exact or self._closed or loss.grad_fn is None:
            return [], []
        watch = self._watch
        hooked = watch is None or watch.hooks_layers or _forward_hook is not None
        graph = _walk(loss.grad_fn, None if watch is None else watch.linears, hooked)
        if graph.mixes:
            return [], []
        n = loss.shape[0]
        broadcast = {id(b.param) for _, b in graph.broadcasts}
        calls, called = [], set()
        for edge, r in graph.calls:  # a layer whose parameter is also used outside its calls: exact path
            params = [id(p) for p in self._owned_by(r.module)]
            called.update(params)
            alone = graph.direct.isdisjoint(params) and broadcast.isdisjoint(params)
            if params and alone and r.activations.shape[:1] == (n,):
                calls.append((edge, r))
        broadcasts = [
            (edge, b) for edge, b in graph.broadcasts
            if id(b.param) in self._ids and id(b.param) not in called and id(b.param) not in graph.direct
            and b.param.requires_grad
        ]
        edges = [edge for edge, _ in calls] + [edge for edge, _ in broadcasts]
        if not edges:
            return [], []
        deltas = _grad_to(loss, torch.ones_like(loss) if weights is None else weights, edges)
        records = [(r, d) for (_, r), d in zip(calls, deltas) if d is not None and d.shape[:1] == (n,)]
        return records, [(b, d) for (_, b), d in zip(broadcasts, deltas[len(calls):]) if d is not None]

    def _broadcast_gradients(
        self, broadcasts: list[tuple[_Broadcast, Tensor]], groups: SampleGroups
    ) -> dict[Tensor, Tensor]:
        """Broadcast-path gradients ``[G, *p.shape]``, summed over a parameter's expands; a parameter with an
        expand that does not add the batch dimension is left out (to the exact path)."""
        summed, failed = _broadcast_per_sample(broadcasts, groups.num_samples)
        return {
            p: per_sample if groups.num_groups == groups.num_samples else groups.stack(per_sample).sum(1)
            for key, (p, per_sample) in summed.items()
            if key not in failed
        }

    def _layer_gradients(
        self, pairs: list[tuple[_Record, Tensor]], groups: SampleGroups
    ) -> dict[Tensor, Tensor]:
        """Fast-path gradients, summed over a layer's calls; a layer with any unusable record is left out."""
        by_module: dict[int, list[tuple[_Record, Tensor]]] = {}
        for record, delta in pairs:
            by_module.setdefault(id(record.module), []).append((record, delta))
        result: dict[Tensor, Tensor] = {}
        for records in by_module.values():
            module = records[0][0].module
            rule = GRAD_SAMPLERS[type(module)]
            calls = [rule(module, r.activations, delta, groups) if r.intact() else None for r, delta in records]
            if any(grads is None for grads in calls):
                continue
            for p, g in calls[0].items():
                if id(p) in self._ids and p.requires_grad:
                    result[p] = g if len(calls) == 1 else sum(grads[p] for grads in calls)
        return result

    def _exact_gradients(
        self, loss: Tensor, params: list[Tensor], groups: SampleGroups, retain_graph: bool
    ) -> dict[Tensor, Optional[Tensor]]:
        """Batched autograd over the graph from ``loss`` to ``params``: rows of ``M @ l`` (see module doc)."""
        if not params:
            return {}
        grads = torch.autograd.grad(
            loss, params, grad_outputs=groups.mean_matrix(loss), is_grads_batched=True, allow_unused=True,
            retain_graph=retain_graph,
        )
        return dict(zip(params, grads))

    def _remaining(self, *done: dict[Tensor, Tensor]) -> list[Tensor]:
        """The trainable tracked parameters in none of ``done`` (by identity: tensors hash in Python)."""
        ids = {id(p) for d in done for p in d}
        return [p for p in self.params if p.requires_grad and id(p) not in ids]

    def group_gradients(self, loss: Tensor, groups: SampleGroups, *, retain_graph: bool = False) -> dict[Tensor, Tensor]:
        """Gradients of the group-mean losses ``(1/|B_g|) sum_{n in B_g} l_n``.

        Args:
            loss: per-sample loss ``[N]`` attached to the parameters' graph.
            groups: how the ``N`` samples are grouped.
            retain_graph: keep the graph of ``loss`` for a later backward (like ``Tensor.backward``).

        Returns:
            ``{param: [G, *param.shape]}`` for every tracked parameter that requires grad, in
            tracking order; parameters the loss does not reach are left out (as autograd leaves
            their ``.grad`` at ``None``).

        Raises:
            ValueError: if the loss does not depend on any tracked parameter.
        """
        if not loss.requires_grad:
            raise ValueError(_NOT_ATTACHED)
        pairs, broadcasts = self._backprops(loss, groups.sample_weights(loss))
        result = self._layer_gradients(pairs, groups)
        result.update(self._broadcast_gradients(broadcasts, groups))
        exact = self._exact_gradients(loss, self._remaining(result), groups, retain_graph)
        result.update({p: g for p, g in exact.items() if g is not None})
        if not result:
            raise ValueError(_NOT_ATTACHED)
        return {p: result[p] for p in self.params if p in result.keys()}

    def group_grams(self, loss: Tensor, groups: SampleGroups) -> "GroupGrams":
        """Gram matrices of the group-mean gradients, without forming those gradients where a layer rule applies.

        On the CPU, when the loss reaches only Linear layers (each called once on ``[N, in]`` inputs) and
        broadcast parameters, nothing is formed: the result holds their per-sample factors
        (:attr:`GroupGrams.packed`, for GMOM's compiled path), unless a layer is so wide that the factored route
        below is twice cheaper. Otherwise: for a Linear layer the per-sample Gram matrix is
        ``K^(n) = (Delta Delta^T) * (A A^T)`` from one backward, and the group Gram matrix is ``M K^(n) M^T``
        with ``M`` the block-mean matrix; this factored route is taken where it needs fewer multiplications
        than forming the layer's group gradients (wide layers). The other parameters are formed as group
        gradients ``X`` (fast path, then exact) and give ``X X^T``. :meth:`GroupGrams.combine` then forms only
        the weighted sum ``sum_g c_g grad_g`` that an aggregator needs: one weighted weight-gradient per
        factored layer.

        Args:
            loss: per-sample loss ``[N]`` attached to the parameters' graph.
            groups: how the ``N`` samples are grouped.

        Raises:
            ValueError: if the loss does not depend on any tracked parameter.
        """
        if not loss.requires_grad:
            raise ValueError(_NOT_ATTACHED)
        pairs, broadcasts = self._backprops(loss, groups.sample_weights(loss))  # deltas carry 1 / |B_g|
        packed = self._linear_factors(pairs, broadcasts, groups)
        if packed is not None:  # group gradients formed only if asked for (GMOM's compiled path needs none)
            params = [p for p in self.params if id(p) in packed._layout.covered]
            return GroupGrams(params, groups, {}, [], lambda: self._formed(pairs, broadcasts, groups), packed)
        calls: dict[int, int] = {}
        for record, _ in pairs:
            calls[id(record.module)] = calls.get(id(record.module), 0) + 1
        per_sample: dict[Tensor, Tensor] = {}
        factored: list[tuple[_Record, Tensor, list[Tensor]]] = []
        pending: list[tuple[_Record, Tensor]] = []
        for record, delta in pairs:
            rule = GRAM_SAMPLERS.get(type(record.module))
            single = calls[id(record.module)] == 1 and record.intact()
            n = record.activations.shape[0]
            cheaper = single and _factoring_is_cheaper(n, record.activations.numel() // n, delta.numel() // n, groups)
            out = rule(record.module, record.activations.double(), delta.double()) if (rule and cheaper) else None
            out = {p: k for p, k in (out or {}).items() if id(p) in self._ids and p.requires_grad}
            if not out:
                pending.append((record, delta))
                continue
            per_sample.update(out)
            factored.append((record, delta, list(out)))
        dense = self._formed(pending, broadcasts, groups)
        rest = self._remaining(per_sample, dense)
        dense.update({p: g for p, g in self._exact_gradients(loss, rest, groups, False).items() if g is not None})
        if not per_sample and not dense:
            raise ValueError(_NOT_ATTACHED)
        reached = {id(p) for d in (per_sample, dense) for p in d}
        params = [p for p in self.params if id(p) in reached]
        return GroupGrams(params, groups, per_sample, factored, dense)

    def _formed(
        self, pairs: list[tuple[_Record, Tensor]], broadcasts: list[tuple[_Broadcast, Tensor]], groups: SampleGroups
    ) -> dict[Tensor, Tensor]:
        """Group gradients by the layer rules and the broadcast path."""
        dense = self._layer_gradients(pairs, groups)
        dense.update(self._broadcast_gradients(broadcasts, groups))
        return dense

    def _linear_factors(
        self, pairs: list[tuple[_Record, Tensor]], broadcasts: list[tuple[_Broadcast, Tensor]], groups: SampleGroups
    ) -> Optional["LinearFactors"]:
        """``pairs`` and ``broadcasts`` side by side on the CPU, if they are all there is: single calls of Linear
        layers on ``[N, in]`` inputs, with every parameter tracked, and broadcast parameters; else None. None too
        when some layer is so wide that its factored Gram matrix is twice cheaper (:func:`_factoring_is_cheaper`)."""
        dtype = pairs[0][1].dtype if pairs else broadcasts[0][1].dtype if broadcasts else None
        if dtype not in (torch.float32, torch.float64):
            return None
        key: list[int] = [groups.num_samples, groups.num_groups]
        for record, delta in pairs:
            params = self._linear_params(record.module)
            if params is None or record.activations.dim() != 2 or not record.intact():
                return None
            if not all(p.requires_grad for p in params) or not _on_cpu(dtype, record.activations, delta):
                return None
            key += [id(p) for p in params] + [-1]
        summed, failed = _broadcast_per_sample(broadcasts, groups.num_samples)
        if failed or not all(_on_cpu(dtype, per_sample) for _, per_sample in summed.values()):
            return None
        key += [id(p) for p, _ in summed.values()]
        layout = self._layout
        if layout is None or layout.key != key:
            linears = [self._linear_params(record.module) for record, _ in pairs]
            layout = self._layout = _FactorLayout.of(key, linears, [p for p, _ in summed.values()], groups)
        if not layout.packable or any(p.requires_grad and id(p) not in layout.covered for p in self.params):
            return None
        acts = [record.activations.numpy().ravel() for record, _ in pairs]
        deltas = [delta.numpy().ravel() for _, delta in pairs] + [d.numpy().ravel() for _, d in summed.values()]
        flat_acts = np.concatenate(acts) if acts else np.empty(0, deltas[0].dtype)
        return LinearFactors(flat_acts, np.concatenate(deltas), layout)

    def per_sample_sq_norms(self, loss: Tensor, *, retain_graph: bool = False) -> dict[Tensor, Tensor]:
        """Squared norms ``|nabla_p l_n|^2`` ``[N]`` per tracked parameter.

        Layers with a registered norm rule, called once in the graph, give the norms without any
        per-sample tensor; the others fall back to per-sample gradients (fast path, then exact).

        Args:
            loss: per-sample loss ``[N]`` attached to the parameters' graph.
            retain_graph: keep the graph of ``loss`` for a later backward (like ``Tensor.backward``).

        Returns:
            ``{param: [N]}`` for every tracked parameter the loss reaches, in tracking order.

        Raises:
            ValueError: if the loss does not depend on any tracked parameter.
        """
        return self._per_sample_reduced(loss, SQ_NORM_SAMPLERS, _sq_norms, retain_graph)

    def per_sample_grams(self, loss: Tensor, *, retain_graph: bool = False) -> dict[Tensor, Tensor]:
        """Gram matrices ``K[n, m] = <nabla_p l_n, nabla_p l_m>`` ``[N, N]`` per tracked parameter.

        The sufficient statistic of random projections: for ``u ~ N(0, I)``, the projections
        ``(g_n . u)_n`` of the per-sample gradients are ``N(0, K)``. A Linear layer gives
        ``K = (Delta Delta^T) * (A A^T)`` from one backward, without per-sample tensors; other layers
        fall back to per-sample gradients ``G`` (fast path, then exact) and ``G G^T``.

        Args:
            loss: per-sample loss ``[N]`` attached to the parameters' graph.
            retain_graph: keep the graph of ``loss`` for a later backward (like ``Tensor.backward``).

        Returns:
            ``{param: [N, N]}`` for every tracked parameter the loss reaches, in tracking order.

        Raises:
            ValueError: if the loss does not depend on any tracked parameter.
        """
        return self._per_sample_reduced(loss, GRAM_SAMPLERS, _grams, retain_graph)

    def _per_sample_reduced(
        self,
        loss: Tensor,
        rules: dict[type[nn.Module], SqNormSampler],  # or GramSampler: the same signature
        reduce: Callable[[Tensor], Tensor],
        retain_graph: bool,
    ) -> dict[Tensor, Tensor]:
        """Per-parameter reductions of the per-sample gradients: a layer rule where one applies (a layer
        called once in the graph, input intact), else ``reduce`` of the per-sample gradients."""
        if not loss.requires_grad:
            raise ValueError(_NOT_ATTACHED)
        n = loss.shape[0]
        pairs, broadcasts = self._backprops(loss)
        calls: dict[int, int] = {}
        for record, _ in pairs:
            calls[id(record.module)] = calls.get(id(record.module), 0) + 1
        reduced: dict[Tensor, Tensor] = {}
        pending: list[tuple[_Record, Tensor]] = []
        for record, delta in pairs:
            rule = rules.get(type(record.module))
            single = calls[id(record.module)] == 1 and record.intact()
            out = rule(record.module, record.activations, delta) if (rule and single) else None
            if out is None:
                pending.append((record, delta))
            else:
                reduced.update({p: v for p, v in out.items() if id(p) in self._ids and p.requires_grad})
        per_sample = SampleGroups(n, n)
        grads: dict[Tensor, Optional[Tensor]] = dict(self._layer_gradients(pending, per_sample))
        grads.update(self._broadcast_gradients(broadcasts, per_sample))
        rest = self._remaining(reduced, grads)
        grads.update(self._exact_gradients(loss, rest, per_sample, retain_graph))
        reduced.update({p: reduce(g.flatten(1)) for p, g in grads.items() if g is not None})
        if not reduced:
            raise ValueError(_NOT_ATTACHED)
        return {p: reduced[p] for p in self.params if p in reduced.keys()}


class GroupGrams:
    """What :meth:`GroupGradients.group_grams` returns: the group gradients, held as per-sample Gram factors
    (wide layers) or formed, side by side in one ``[G, D]`` matrix; or, when Linear layers and broadcasts are all
    the loss reaches on the CPU, as their per-sample factors (``packed``), formed only if a method needs them.

    Attributes:
        params: the parameters the loss reaches, in tracking order.
        groups: the grouping of the samples.
        packed: the :class:`LinearFactors`, or None.
    """

    def __init__(
        self,
        params: list[Tensor],
        groups: SampleGroups,
        per_sample: dict[Tensor, Tensor],
        factored: list[tuple[_Record, Tensor, list[Tensor]]],
        dense: Union[dict[Tensor, Tensor], Callable[[], dict[Tensor, Tensor]]],
        packed: Optional["LinearFactors"] = None,
    ) -> None:
        self.params = params
        self.groups = groups
        self.packed = packed
        self._per_sample = {id(p): k for p, k in per_sample.items()}  # maps by identity: tensors hash in Python
        self._factored = factored
        self._dense = dense

    @cached_property
    def _formed(self) -> tuple[Optional[Tensor], dict[int, tuple[int, int]]]:
        """The formed group gradients side by side, ``[G, D]``, and each parameter's columns (built on first use)."""
        dense = self._dense() if callable(self._dense) else self._dense
        by_id = {id(p): g for p, g in dense.items()}
        formed = [p for p in self.params if id(p) in by_id]
        flat = torch.cat([by_id[id(p)].flatten(1) for p in formed], 1) if formed else None
        columns: dict[int, tuple[int, int]] = {}
        start = 0
        for p in formed:
            columns[id(p)] = (start, start + p.numel())
            start += p.numel()
        return flat, columns

    @property
    def _flat(self) -> Optional[Tensor]:
        return self._formed[0]

    @property
    def _columns(self) -> dict[int, tuple[int, int]]:
        return self._formed[1]

    def _runs(self, params: Iterable[Tensor], key: Callable[[Tensor], object]) -> list[tuple[int, int, list[Tensor]]]:
        """The formed ``params`` as runs ``(start, stop, params)`` of adjacent columns with equal ``key``."""
        runs: list[tuple[int, int, list[Tensor]]] = []
        for p in params:
            columns = self._columns.get(id(p))
            if columns is None:
                continue
            if runs and runs[-1][1] == columns[0] and key(runs[-1][2][0]) == key(p):
                runs[-1] = (runs[-1][0], columns[1], runs[-1][2] + [p])
            else:
                runs.append((*columns, [p]))
        return runs

    def gram(self, params: Iterable[Tensor], scales: Optional[dict[Tensor, float]] = None) -> Tensor:
        """``[G, G]`` float64 Gram matrix of the group gradients of ``params`` (concatenated), each
        parameter's gradient multiplied by ``scales[p]`` if given."""
        params = list(params)
        scale_of = None if scales is None else {id(p): s for p, s in scales.items()}

        def scale(p: Tensor) -> float:
            return 1.0 if scale_of is None else scale_of[id(p)]

        factored = [self._per_sample[id(p)] if scale(p) == 1.0 else scale(p) ** 2 * self._per_sample[id(p)]
                    for p in params if id(p) in self._per_sample]
        total = _block_sums(torch.stack(factored).sum(0), self.groups) if factored else None
        for start, stop, run in self._runs(params, scale):
            k = _row_gram(self._flat[:, start:stop])
            k = k if scale(run[0]) == 1.0 else scale(run[0]) ** 2 * k
            total = k if total is None else total + k
        return total

    def combine(self, coefficients: dict[Tensor, Tensor]) -> dict[Tensor, Tensor]:
        """``{param: sum_g c_g grad_g}`` for ``{param: c [G]}`` (parameters sharing one ``c`` tensor share
        the work); the rows of groups with ``c_g = 0`` are ignored even if they hold NaN/Inf."""
        result: dict[Tensor, Tensor] = {}
        everything = SampleGroups(self.groups.num_samples, 1)
        coefficient_of = {id(p): c for p, c in coefficients.items()}
        # sum_g c_g grad_g is the gradient of sum_n (c_g(n) / |B_g(n)|) l_n: each layer's rule on re-weighted deltas
        sample_weights: dict[int, tuple[Tensor, bool]] = {}
        for record, delta, params in self._factored:
            by_coefficients: dict[int, list[Tensor]] = {}
            for p in params:
                if id(p) in coefficient_of:
                    by_coefficients.setdefault(id(coefficient_of[id(p)]), []).append(p)
            for key, same in by_coefficients.items():
                if key not in sample_weights:
                    c = coefficient_of[id(same[0])].to(delta.device, delta.dtype)
                    weights = c[self.groups.group_index(delta)]  # the deltas already carry 1 / |B_g|
                    sample_weights[key] = weights, bool((c == 0).any())
                weights, skips = sample_weights[key]
                weights = weights.view(-1, *([1] * (delta.dim() - 1)))
                scaled = delta * weights
                if skips:
                    scaled = torch.where(weights != 0, scaled, 0.0)
                grads = GRAD_SAMPLERS[type(record.module)](record.module, record.activations, scaled, everything)
                result.update({p: grads[p][0] for p in same})
        wanted = [p for p in self.params if id(p) in coefficient_of]
        for start, stop, run in self._runs(wanted, lambda p: id(coefficient_of[id(p)])):  # one product per run
            flat = self._flat[:, start:stop]
            c = coefficient_of[id(run[0])]
            if 0.0 in (c.tolist() if c.device.type == "cpu" else [float(c.all())]):  # weight 0: the row may be NaN/Inf
                kept = torch.nonzero(c).flatten()
                c, flat = c[kept], flat[kept]
            combined = c.to(flat.device, flat.dtype) @ flat
            chunks = combined.split_with_sizes([p.numel() for p in run])
            result.update({p: g.view_as(p) for p, g in zip(run, chunks)})
        return result

    def dense(self) -> dict[Tensor, Tensor]:
        """The group gradients themselves, ``{param: [G, *shape]}`` (for stateful aggregators)."""
        g = self.groups.num_groups
        eye = torch.eye(g, dtype=torch.float64)
        rows = [self.combine({p: eye[i] for p in self.params if id(p) in self._per_sample}) for i in range(g)]
        result = {}
        for p in self.params:
            if id(p) in self._columns:
                start, stop = self._columns[id(p)]
                result[p] = self._flat[:, start:stop].reshape(g, *p.shape)
            else:
                result[p] = torch.stack([row[p] for row in rows])
        return result


@dataclass(frozen=True, eq=False)
class _FactorLayout:
    """Where the factors of a sequence of Linear layers and broadcast parameters go in :class:`LinearFactors`, and
    their parameters in the group-gradient layout; built once per sequence (``key``: ``N`` and ``G``, then the
    parameters' ids, ``-1`` after each layer's; the parameters are held in ``columns``, so no id in it is reused)."""

    key: list[int]
    layers: np.ndarray
    columns: tuple[tuple[Tensor, int, int, tuple[int, ...]], ...]  # (param, start, stop, shape)
    covered: frozenset[int]
    width: int
    packable: bool  # each layer called once, none so wide that its factored Gram matrix is twice cheaper

    @staticmethod
    def of(
        key: list[int], linears: list[tuple[Tensor, ...]], broadcast: list[Tensor], groups: SampleGroups
    ) -> "_FactorLayout":
        """The layout of Linear layers ``(weight, bias)`` or ``(weight,)`` then broadcast parameters (a bias alone:
        no inputs)."""
        n = groups.num_samples
        rows: list[tuple[int, int, int, int, bool, int]] = []
        columns: list[tuple[Tensor, int, int, tuple[int, ...]]] = []
        width = acts_size = deltas_size = 0
        for weight, *bias in linears:
            n_out, n_in = weight.shape
            rows.append((acts_size, n_in, deltas_size, n_out, bool(bias), width))
            for p in (weight, *bias):
                columns.append((p, width, width + p.numel(), tuple(p.shape)))
                width += p.numel()
            acts_size, deltas_size = acts_size + n * n_in, deltas_size + n * n_out
        for p in broadcast:
            rows.append((acts_size, 0, deltas_size, p.numel(), True, width))
            columns.append((p, width, width + p.numel(), tuple(p.shape)))
            deltas_size, width = deltas_size + n * p.numel(), width + p.numel()
        layers = np.array(rows, dtype=np.int64).reshape(len(rows), 6)
        layers.flags.writeable = False
        covered = frozenset(id(c[0]) for c in columns)
        wide = any(_factoring_is_cheaper(n, w.shape[1], w.shape[0], groups, by=2.0) for w, *_ in linears)
        packable = len(covered) == len(columns) and not wide
        return _FactorLayout(key, layers, tuple(columns), covered, width, packable)


@dataclass(eq=False)
class LinearFactors:
    """The per-sample factors of the group gradients of Linear layers and broadcast parameters, side by side: the
    input of :func:`robustgrad._block_median.block_median`, which forms those gradients itself.

    Attributes:
        acts: the layers' ``(N, inputs)`` inputs, flattened one after the other (float32 or float64).
        deltas: the layers' ``(N, outputs)`` output gradients (times ``1 / |B_g|``), then the broadcast parameters'
            ``(N, numel)`` per-sample gradients, flattened one after the other.
    """

    acts: np.ndarray
    deltas: np.ndarray
    _layout: _FactorLayout

    @property
    def layers(self) -> np.ndarray:
        """``(L, 6)`` int64 table of the layers (:data:`robustgrad._block_median.LAYER_COLUMNS`), read-only."""
        return self._layout.layers

    @property
    def width(self) -> int:
        """The length ``D`` of the group-gradient layout."""
        return self._layout.width

    def split(self, flat: np.ndarray) -> dict[Tensor, Tensor]:
        """A ``(D,)`` array in the group-gradient layout as ``{param: tensor of its part, shaped like param}``
        (sharing ``flat``'s memory)."""
        return {p: torch.from_numpy(flat[start:stop].reshape(shape)) for p, start, stop, shape in self._layout.columns}


def _broadcast_per_sample(
    broadcasts: list[tuple[_Broadcast, Tensor]], n: int
) -> tuple[dict[int, tuple[Tensor, Tensor]], set[int]]:
    """``{id(p): (p, [N, *p.shape])}``: each broadcast parameter's per-sample gradients, summed over its expands;
    and the ids of the parameters with an expand that does not add the batch dimension."""
    summed: dict[int, tuple[Tensor, Tensor]] = {}
    failed: set[int] = set()
    for broadcast, delta in broadcasts:
        p = broadcast.param
        per_sample = broadcast.per_sample(delta) if delta.shape[:1] == (n,) else None
        if per_sample is None:
            failed.add(id(p))
            continue
        derivative = broadcast.derivative()
        if derivative is not None:
            per_sample = per_sample * derivative
        summed[id(p)] = (p, per_sample + summed[id(p)][1] if id(p) in summed else per_sample)
    return summed, failed


def _grad_to(loss: Tensor, weights: Tensor, edges: list[GradientEdge]) -> tuple[Optional[Tensor], ...]:
    """``torch.autograd.grad(loss, edges, weights, retain_graph=True, allow_unused=True)`` through the engine call
    that it wraps: its argument checks (``weights`` has ``loss``'s shape here by construction) cost ~25 µs a call, a
    fifth of GMOM's backward on the PPO networks."""
    return _engine_run_backward((loss,), (weights,), True, False, tuple(edges), True, False)


def _on_cpu(dtype: torch.dtype, a: Tensor, b: Optional[Tensor] = None) -> bool:
    """``a`` (and ``b``) are CPU tensors of ``dtype``."""
    return a.is_cpu and a.dtype == dtype and (b is None or (b.is_cpu and b.dtype == dtype))


def _factoring_is_cheaper(n: int, d_in: int, d_out: int, groups: SampleGroups, by: float = 1.0) -> bool:
    """Whether a layer's group Gram matrix costs ``by`` times fewer multiplications from its two ``N x N``
    per-sample factors, ``N^2 (d_in + d_out)``, than from its ``G`` group gradients, ``(N + G^2) d_in d_out`` (at
    ``N = 64, G = 8``: wide layers take the factors, 64-wide ones the group gradients; the compiled path, which
    forms them all, is taken unless some layer's factors are twice cheaper)."""
    return by * n * n * (d_in + d_out) < (n + groups.num_groups**2) * d_in * d_out


def _row_gram(x: Tensor) -> Tensor:
    """``x x^T`` in float64. On the CPU through BLAS's ``gemm`` of the column-major transpose: for a few long
    rows (8 x 5,700 here) 3x faster than ``x @ x.T``, which BLAS runs as ``syrk``."""
    x = x.detach().double()
    if x.device.type != "cpu":
        return x @ x.T
    rows = x.numpy()
    return torch.from_numpy(blas.dgemm(1.0, rows.T, rows.T, trans_a=1))


def _block_sums(k: Tensor, groups: SampleGroups) -> Tensor:
    """``[G, G]`` sums of ``K [N, N]`` within pairs of groups (``M K M^T`` of the groups' indicators): NaN in one
    sample's row stays in its group."""
    g, m = groups.num_groups, groups.max_size
    if groups.num_samples == g * m:
        return k.view(g, m, g, m).sum((1, 3))
    return groups.stack(groups.stack(k).sum(1).transpose(0, 1)).sum(1)


def _sq_norms(g: Tensor) -> Tensor:
    """``[N, D] -> [N]``: squared row norms."""
    return g.pow(2).sum(1)


def _grams(g: Tensor) -> Tensor:
    """``[N, D] -> [N, N]``: inner products of the rows."""
    return g @ g.T


_NOT_ATTACHED = (
    "the per-sample loss does not depend on any of the parameters: compute it from the model's "
    "output with grad enabled (not under torch.no_grad() or from detached tensors)"
)


def check_per_sample_loss(loss: object, *, min_samples: int, why: str) -> Tensor:
    """Validate a per-sample loss ``[N]`` on a graph (GMOMOptimizer and GradientTailProbe take one).

    Args:
        loss: the candidate.
        min_samples: the smallest N the caller can use.
        why: what needs ``min_samples`` samples and what to do, for the error message.

    Raises:
        TypeError: not a tensor. ValueError: not 1-D, fewer than ``min_samples`` samples, or not
        attached to a graph (``requires_grad=False``).
    """
    if not isinstance(loss, Tensor):
        raise TypeError(f"per_sample_loss must be a torch.Tensor of shape [N], got {type(loss).__name__}")
    if loss.dim() != 1:
        raise ValueError(
            f"per_sample_loss must be 1-D [N] (one loss per sample, not reduced), got shape "
            f"{tuple(loss.shape)}: drop the .mean()/.sum(), or flatten extra dims"
        )
    if loss.shape[0] < min_samples:
        raise ValueError(f"per_sample_loss has N={loss.shape[0]} samples, at least {min_samples} are needed: {why}")
    if not loss.requires_grad:
        raise ValueError(
            "per_sample_loss does not depend on the model (requires_grad=False): compute it from the "
            "model's output with grad enabled, not under torch.no_grad() or from detached tensors"
        )
    return loss


def _flat_batch(x: Tensor, features: int) -> Tensor:
    """``[N, *, features] -> [N, T, features]``."""
    return x.reshape(x.shape[0], -1, features)


# ----------------------------------------------------------------------------------------------
# Layer rules
# ----------------------------------------------------------------------------------------------


@register_per_sample_grad(nn.Linear)
def _linear_grads(layer: nn.Linear, a: Tensor, delta: Tensor, groups: SampleGroups) -> dict[nn.Parameter, Tensor]:
    # grad_W(group g) = sum_{n in g} delta_n^T a_n: one bmm over groups (one matmul for a single group)
    if groups.num_groups == 1:
        a_1, d_1 = a.reshape(-1, layer.in_features), delta.reshape(-1, layer.out_features)
        grads = {layer.weight: (d_1.T @ a_1).unsqueeze(0)}
        if layer.bias is not None:
            grads[layer.bias] = d_1.sum(0, keepdim=True)
        return grads
    if a.dim() > 2:  # sequences: every position of a sample belongs to its group
        a_g = groups.stack(_flat_batch(a, layer.in_features)).flatten(1, -2)
        d_g = groups.stack(_flat_batch(delta, layer.out_features)).flatten(1, -2)
    else:
        a_g, d_g = groups.stack(a), groups.stack(delta)
    grads = {layer.weight: torch.bmm(d_g.mT, a_g)}
    if layer.bias is not None:
        grads[layer.bias] = d_g.sum(1)
    return grads


@register_per_sample_sq_norm(nn.Linear)
def _linear_sq_norms(layer: nn.Linear, a: Tensor, delta: Tensor) -> dict[nn.Parameter, Tensor]:
    if a.dim() == 2:  # |delta_n a_n^T|_F^2 = |a_n|^2 |delta_n|^2 (DESIGN.md §4)
        d_sq = torch.linalg.vecdot(delta, delta)
        norms = {layer.weight: torch.linalg.vecdot(a, a) * d_sq}
        if layer.bias is not None:
            norms[layer.bias] = d_sq
        return norms
    a3, d3 = _flat_batch(a, layer.in_features), _flat_batch(delta, layer.out_features)
    # sequences: |sum_t delta_t a_t^T|^2 = sum_{t,s} (delta_t . delta_s)(a_t . a_s)
    norms = {layer.weight: (d3 @ d3.transpose(1, 2) * (a3 @ a3.transpose(1, 2))).sum((1, 2))}
    if layer.bias is not None:
        norms[layer.bias] = d3.sum(1).pow(2).sum(1)
    return norms


@register_per_sample_gram(nn.Linear)
def _linear_grams(layer: nn.Linear, a: Tensor, delta: Tensor) -> Optional[dict[nn.Parameter, Tensor]]:
    if a.dim() != 2:  # sequences: per-sample gradients are the cheaper way to the Gram matrix
        return None
    # <delta_n a_n^T, delta_m a_m^T>_F = (delta_n . delta_m)(a_n . a_m)
    dd = delta @ delta.T
    grams = {layer.weight: dd * (a @ a.T)}
    if layer.bias is not None:
        grams[layer.bias] = dd
    return grams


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
