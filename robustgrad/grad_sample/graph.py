"""The walk of a loss's autograd graph: the recorded calls of watched layers, and the broadcasts of bare parameters.

A forward hook leaves each watched layer call's input on the autograd node of its output (`record_call`); a
watched `nn.Linear`'s call is read off its `addmm`/`mm` node instead, which saved the input for the weight's
gradient. A parameter that no layer owns (a state-independent log-std) is found where it meets the batch through an
`expand` of an elementwise function of it (`Broadcast`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Optional, Sequence, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.graph import GradientEdge, Node, get_gradient_edge

from robustgrad import _compat
from robustgrad.grad_sample.registry import GRAD_SAMPLERS

__all__ = ["Record", "Broadcast", "Graph", "record_call", "watched", "walk", "broadcast_per_sample"]

RECORDS = "robustgrad.layer_calls"
"""Key, in the metadata of a layer output's autograd node, of that call's records (by output number)."""
MIXES = "robustgrad.mixes_samples"
"""Key, in the metadata of a train-mode BatchNorm output's node: samples mix below it."""


@dataclass(eq=False, slots=True)
class Record:
    """One recorded call of a registered layer: its input, detached, that input's version, and the autograd nodes of
    its tensor inputs that need a gradient (where a walk of the graph goes on below the layer)."""

    module: nn.Module
    activations: Tensor
    version: int
    sources: tuple[Optional[Node], ...]
    flat: bool = False  # an nn.Linear's sequence input [N, T, in] as F.linear flattened it: [N·T, in]

    def intact(self) -> bool:
        """False when the input was modified in place after the forward."""
        return _compat.version(self.activations) == self.version

    def unflattened(self, delta: Tensor) -> Optional[tuple[Record, Tensor]]:
        """A flat record and the gradient `delta` of the view over its matmul, shaped for the layer rules: a
        sequence call `[N·T, in]` with `delta` `[N, T, out]` (F.linear keeps the sample-major order of the
        rows) gets its input viewed as `[N, T, in]`; a 2-D call `[N, in]` whose output was viewed afterwards
        keeps its input and gets `delta` as `[N, out]`. None if neither fits."""
        a = self.activations
        if delta.shape[0] == a.shape[0]:
            return Record(self.module, a, self.version, self.sources), delta.reshape(a.shape[0], -1)
        if delta.dim() < 3 or delta.shape[:-1].numel() != a.shape[0]:
            return None
        return Record(self.module, a.view(*delta.shape[:-1], a.shape[-1]), self.version, self.sources), delta

    def in_common_dtype(self, delta: Tensor) -> tuple[Record, Tensor]:
        """The record and `delta` in one dtype, at least the layer's parameters': under `torch.autocast` a
        layer's float32 parameters meet bfloat16 inputs and output gradients, and the rules then compute the
        gradients in float32, the dtype autograd gives them. Integer inputs (Embedding's indices) are kept, and
        a record whose input was modified in place is returned as it is (not intact)."""
        a, weight = self.activations, _compat.own_parameter(self.module, "weight")
        if a.dtype == delta.dtype and (weight is None or weight.dtype == a.dtype) or not self.intact():
            return self, delta  # one dtype, the common case, checked cheaply first (GMOM's hot path)
        floating = a.is_floating_point()
        params = self.module.parameters(recurse=False)
        dtypes = {delta.dtype, *(p.dtype for p in params), *([a.dtype] if floating else [])}
        dtype = functools.reduce(torch.promote_types, dtypes)
        a = a.to(dtype) if floating else a
        return Record(self.module, a, _compat.version(a), self.sources, self.flat), delta.to(dtype)


def record_call(module: nn.Module, inputs: tuple, output: object) -> None:
    """Forward hook body: keep a registered layer's input on the autograd node of its output (or mark a
    train-mode BatchNorm's), where a walk of the loss's graph finds it; the record is freed with the graph.

    The node is the layer's own result even if the output is later modified in place, so the gradient
    flowing into it is the `delta` the layer rules need."""
    if not isinstance(output, Tensor) or output.grad_fn is None:  # no graph: no-grad mode, or no parameter
        return
    if type(module) not in GRAD_SAMPLERS:
        if module.training:
            output.grad_fn.metadata[MIXES] = True  # type: ignore[index]  # torch types Node.metadata as a method
        return
    if inputs and isinstance(inputs[0], Tensor):
        sources = tuple(get_gradient_edge(x).node for x in inputs if isinstance(x, Tensor) and x.requires_grad)
        a = _compat.recorded(inputs[0])
        metadata: dict[str, Any] = output.grad_fn.metadata  # type: ignore[assignment]  # a property, not a method
        metadata.setdefault(RECORDS, {})[output.output_nr] = Record(module, a, _compat.version(a), sources)


def watched(module: nn.Module) -> bool:
    """Layers whose calls are recorded: registered types, and BatchNorms (which may mix samples)."""
    return type(module) in GRAD_SAMPLERS or _compat.is_batch_norm(module)


# Elementwise functions of one tensor (their output has their input's shape), and those of two (a tensor operand could
# enlarge the output; with a Python number, `...Backward1`, they act on one tensor).
_UNARY = tuple(
    "Exp Exp2 Expm1 Log Log2 Log10 Log1p Sqrt Rsqrt Reciprocal Neg Abs Tanh Sigmoid Softplus Elu Sin Cos Clamp "
    "ClampMin ClampMax Pow Clone ToCopy".split()
)
_BINARY = ("Mul", "Div", "Add", "Sub", "Rsub")
# Autograd nodes of elementwise ops with one differentiable input: when the output has the input's
# shape, their Jacobian is diagonal (a bare parameter may pass through them before its expand).
_ELEMENTWISE = frozenset(f"{name}Backward{k}" for name in _UNARY + _BINARY for k in (0, 1))
# The subset whose output always has the input's shape (no tensor operand that could enlarge it): the chain of a
# parameter that meets the batch through a product (SB3's ``ones_like(mean) * log_std.exp()``).
_SHAPE_PRESERVING = frozenset(
    {f"{name}Backward0" for name in _UNARY} | {f"{name}Backward1" for name in _BINARY}  # Backward1: with a number
)
_KINDS: dict[tuple[type, frozenset[str]], bool] = {}


def _one_of(node: Node, names: frozenset[str]) -> bool:
    """Whether `node` is one of the autograd functions `names`, decided once per node class (`name()` builds a
    string at every call, on the walk's hot path)."""
    key = (type(node), names)
    kind = _KINDS.get(key)
    if kind is None:
        kind = _KINDS[key] = node.name() in names
    return kind


@dataclass(eq=False)
class Broadcast:
    """Where a leaf `p` reaches the batch: an `expand` of `h(p)`, or a product `factor * h(p)` that
    broadcasts it (`h` elementwise); `chain` is the edge of `h(p)`, `None` when `h` is the identity;
    `factor` the product's other operand (`None` for an expand)."""

    param: Tensor
    chain: Optional[GradientEdge]
    factor: Optional[Tensor] = None

    def per_sample(self, delta: Tensor) -> Optional[Tensor]:
        """`[N, *p.shape]`: the gradients w.r.t. `h(p)` of each sample, from the gradient `delta` of
        the expand's (or product's) output; `None` if that output's dim 0 is not a new (batch) dimension."""
        if self.factor is not None:
            if self.factor.shape[:1] not in ((delta.shape[0],), (1,)) or self.factor.dim() != delta.dim():
                return None
            delta = delta * self.factor  # d(factor * h) / dh, per element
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
        """`h'(p)`, the diagonal of the chain's Jacobian (`None` for the identity); needs the graph."""
        if self.chain is None:
            return None
        return torch.autograd.grad([self.chain], [self.param], [torch.ones_like(self.param)], retain_graph=True)[0]


@functools.cache
def _node_types() -> tuple[type, type, type]:
    """The classes of autograd's `ExpandBackward0`, `AccumulateGrad` (leaf) and `MulBackward0` nodes."""
    leaf = torch.zeros(1, requires_grad=True)
    expand = cast(Node, leaf.expand(2).grad_fn)  # an expand of a leaf that requires grad has a node
    return type(expand), type(expand.next_functions[0][0]), type((torch.ones(2) * leaf).grad_fn)


@functools.cache
def _linear_node_types() -> tuple[type, type, type, type, type]:
    """The classes of autograd's `AddmmBackward0` and `MmBackward0` (`F.linear` on a 2-D input, with and
    without bias), of the `TBackward0` of the weight's transpose, and of the `ViewBackward0` and
    `UnsafeViewBackward0` that shape F.linear's output back on a sequence input (with and without bias)."""
    x, w, b = torch.zeros(1, 1), torch.zeros(1, 1, requires_grad=True), torch.zeros(1, requires_grad=True)
    sequence = torch.zeros(1, 2, 1)
    return (
        type(F.linear(x, w, b).grad_fn),
        type(F.linear(x, w).grad_fn),
        type(w.t().grad_fn),
        type(F.linear(sequence, w, b).grad_fn),
        type(F.linear(sequence, w).grad_fn),
    )


@functools.cache
def _cast_node_type() -> type:
    """The class of autograd's `ToCopyBackward0`: `torch.autocast` casts a Linear's weight and bias with it."""
    return type(torch.zeros(1, requires_grad=True).to(torch.float64).grad_fn)


def _leaf_variable(node: Optional[Node]) -> Optional[Tensor]:
    """The leaf tensor of an `AccumulateGrad` node, also seen through one cast (autocast); None otherwise."""
    variable = getattr(node, "variable", None)
    if variable is None and node is not None and type(node) is _cast_node_type():
        return getattr(node.next_functions[0][0], "variable", None)
    return variable


def _linear_call(
    node: Node, children: Sequence[tuple[Optional[Node], int]], linears: dict[int, tuple[nn.Linear, Optional[Tensor]]]
) -> Optional[Record]:
    """The record of a watched `nn.Linear`'s call on a 2-D input, read off its `addmm`/`mm` node (whose
    `next_functions` are `children`): the input that the node saved for the weight's gradient (no forward hook
    needed). None if the node is no such call (a walk then goes through it: a weight used some other way is a use
    outside its layer)."""
    addmm, _, transpose_type, _, _ = _linear_node_types()
    transpose = children[-1][0]
    if transpose is None or type(transpose) is not transpose_type:
        return None
    watched = linears.get(id(_leaf_variable(transpose.next_functions[0][0])))
    if watched is None:
        return None
    layer, bias = watched
    if (type(node) is addmm) != (bias is not None):
        return None
    if bias is not None and _leaf_variable(children[0][0]) is not bias:
        return None
    saved = _compat.linear_input(node, bias is not None)
    if saved is None:
        return None
    return Record(layer, *saved, (children[-2][0],))


def _sequence_linear_call(
    view: Node,
    linears: dict[int, tuple[nn.Linear, Optional[Tensor]]],
    seen: set[Node],
    inner: dict[Node, list[int]],
    graph: Graph,
) -> Optional[Record]:
    """The flat record of a watched `nn.Linear`'s call on a sequence input `[N, T, in]`, read through the view
    that shapes F.linear's `[N·T, out]` matmul back to `[N, T, out]` (the gradient is taken at the view, so its
    samples are on dim 0). Should that matmul be met again in the walk (its result used outside the view), the
    layer's parameters count as used elsewhere: the exact path."""
    matmul = view.next_functions[0][0]
    if matmul is None or type(matmul) not in _linear_node_types()[:2]:
        return None
    call = _linear_call(matmul, matmul.next_functions, linears)
    if call is None:
        return None
    params = [id(p) for p in call.module.parameters(recurse=False)]
    if matmul in seen:
        graph.direct.update(params)
    seen.add(matmul)
    inner[matmul] = params
    return Record(call.module, call.activations, call.version, call.sources, flat=True)


def _leaf_below(node: Optional[Node], kinds: frozenset[str]) -> Optional[Node]:
    """The leaf (`AccumulateGrad`) node that `node` reaches through a chain of one-input nodes of `kinds`
    (`node` itself if it is a leaf); None if the chain leaves those kinds or branches."""
    leaf_type = _node_types()[1]
    while node is not None and type(node) is not leaf_type:
        if not _one_of(node, kinds):
            return None
        inputs: Sequence[tuple[Optional[Node], int]] = node.next_functions
        if len(inputs) != 1:  # an operand that needs no gradient is a None edge
            inputs = [edge for edge in inputs if edge[0] is not None]
            if len(inputs) != 1:
                return None
        node = inputs[0][0]
    return node


def _as_broadcast(expand: Node) -> Optional[Broadcast]:
    """The `Broadcast` of an `ExpandBackward0` node, if its input is an elementwise function of one leaf."""
    edge = expand.next_functions[0]
    node = _leaf_below(edge[0], _ELEMENTWISE)
    if node is None:
        return None
    param = node.variable  # type: ignore[attr-defined]  # an AccumulateGrad node: torch's Node type lacks it
    # elementwise ops only broadcast: an expand input of the parameter's shape means no constant enlarged it
    if _compat.expand_input_shape(expand) != tuple(param.shape) or param.dim() == 0:
        return None
    return Broadcast(param, None if edge[0] is node else GradientEdge(*cast(tuple[Node, int], edge)))  # node found


def _as_product_broadcast(product: Node) -> Optional[Broadcast]:
    """The `Broadcast` of a `MulBackward0` node `factor * h(p)` (either order) whose `factor` needs no
    gradient and whose other operand is a shape-preserving function of one leaf `p`."""
    edges = product.next_functions
    (left, _), (right, _) = edges  # a tensor-tensor product: two operands
    if (left is None) == (right is None):
        return None
    side = 0 if right is None else 1
    node = _leaf_below(edges[side][0], _SHAPE_PRESERVING)
    if node is None:
        return None
    param = node.variable  # type: ignore[attr-defined]  # an AccumulateGrad node: torch's Node type lacks it
    factor = _compat.product_factor(product, side)
    if factor is None or param.dim() == 0:
        return None
    chain = None if edges[side][0] is node else GradientEdge(*cast(tuple[Node, int], edges[side]))  # node found
    return Broadcast(param, chain, factor.detach())


@dataclass
class Graph:
    """What one walk of a loss's autograd graph finds."""

    calls: list[tuple[GradientEdge, Record]]  # recorded layer calls: their output edge and record
    broadcasts: list[tuple[GradientEdge, Broadcast]]  # expands of an elementwise function of a leaf
    direct: set[int]  # ids of the leaves reached some other way than inside those calls and through those expands
    mixes: bool  # a train-mode BatchNorm lies in the graph


def walk(
    root: Node, linears: Optional[dict[int, tuple[nn.Linear, Optional[Tensor]]]] = None, hooked: bool = True
) -> Graph:
    """Every node below `root` once: layer calls (of `linears`, the watched Linear layers and their biases by
    weight, read off their nodes; and, if `hooked`, those that forward hooks left in the nodes' metadata),
    broadcasts of leaves, other uses of leaves. Below a call the walk goes on from the layer's input: the nodes in
    between are the layer's own, and a parameter of it met anywhere else is another use. Unhooked, no metadata is
    read: reading it creates a dict on each node."""
    expand_type, leaf_type, product_type = _node_types()
    linears = linears or {}  # an empty table reads no Linear call, as None does
    linear_types = _linear_node_types()[:2] if linears else ()
    view_types = _linear_node_types()[3:] if linears else ()
    graph = Graph([], [], set(), False)
    seen, stack = {root}, [root]
    inner: dict[Node, list[int]] = {}  # F.linear's matmul nodes read through its output view: their layer's params
    while stack:
        node = stack.pop()
        kind = type(node)
        records = None
        children: Sequence[tuple[Optional[Node], int]]
        if hooked and (metadata := cast("dict[str, Any]", node.metadata)):  # torch types this dict as a method
            records = metadata.get(RECORDS)
            graph.mixes |= MIXES in metadata
        if records:
            graph.calls += [(GradientEdge(node, nr), r) for nr, r in records.items()]
            children = [(source, 0) for r in records.values() for source in r.sources]
        else:
            children = node.next_functions
            call = None
            if kind in linear_types:
                call = _linear_call(node, children, linears)
            elif kind in view_types:
                call = _sequence_linear_call(node, linears, seen, inner, graph)
            if call is not None:
                graph.calls.append((GradientEdge(node, 0), call))
                children = [(source, 0) for source in call.sources]
        for child, _ in children:
            if child is None:
                continue
            kind = type(child)
            if kind is leaf_type:
                graph.direct.add(id(child.variable))  # type: ignore[union-attr]  # AccumulateGrad's leaf
                continue
            if child in seen:
                graph.direct.update(inner.get(child, ()))  # a matmul of a sequence call used elsewhere too
                continue
            seen.add(child)
            broadcast = (
                _as_broadcast(child)
                if kind is expand_type
                else _as_product_broadcast(child)
                if kind is product_type
                else None
            )
            if broadcast is None:
                stack.append(child)
            else:
                graph.broadcasts.append((GradientEdge(child, 0), broadcast))
    return graph


def broadcast_per_sample(
    broadcasts: list[tuple[Broadcast, Tensor]], n: int
) -> tuple[dict[int, tuple[Tensor, Tensor]], set[int]]:
    """`{id(p): (p, [N, *p.shape])}`: each broadcast parameter's per-sample gradients, summed over its expands;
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
