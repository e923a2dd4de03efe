"""GroupGradients: gradients of groups of samples, their Gram matrices and per-sample norms from one backward.

Every request runs one pipeline (`GroupGradients._pipeline`): one backward to the recorded layer calls and
broadcasts (`graph`), then per call a shortcut rule where the request has one (a
norm or Gram rule that forms no per-sample tensor), else the layer's gradient rule; the broadcast path; and the
exact path (batched autograd) for the parameters left.
"""

from __future__ import annotations

import functools
import weakref
from typing import Callable, Iterable, Literal, Optional, Union, cast

import torch
from torch import Tensor, nn

from robustgrad import _compat
from robustgrad.grad_sample.grams import FactorPacker, GroupGrams, SampleSums, factoring_is_cheaper
from robustgrad.grad_sample.graph import Broadcast, Record, broadcast_per_sample, walk
from robustgrad.grad_sample.groups import NOT_ATTACHED, SampleGroups
from robustgrad.grad_sample.hooks import Watch, close_engine, global_hook_installed, open_engine, release
from robustgrad.grad_sample.registry import GRAD_SAMPLERS, GRAM_SAMPLERS, SQ_NORM_SAMPLERS

__all__ = ["GroupGradients", "SampleRoute"]

SampleRoute = Literal["rule", "layer", "broadcast", "factors", "exact"]
Calls = list[tuple[Record, Tensor]]  # recorded layer calls and the gradients of their outputs
Broadcasts = list[tuple[Broadcast, Tensor]]  # broadcasts and the gradients of the expanded tensors
# (record, delta, single call with intact input) -> {param: result} without any per-group tensor, or None
Shortcut = Callable[[Record, Tensor, bool], Optional[dict[Tensor, Tensor]]]


class GroupGradients:
    """Per-group gradients of a per-sample loss for a fixed set of parameters.

    Creating the engine opens it: a global module forward hook (shared by all open engines) sees the
    layer calls until `close` or garbage collection; given `modules`, their layers alone are watched
    (other modules' calls then cost nothing), their Linear layers through the graph itself, without a hook.
    While grad mode is on and `recording` is true, each call of a hooked layer leaves its input on the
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
        modules: the model (or models) holding `params`, if known: only their layers of registered
            types (and BatchNorms) are watched: Linear layers through the graph (no hook), the others through
            hooks that a call of the model attaches when grad is enabled and detaches when not (no-grad
            forwards then cost ~1 µs, not a hook call per layer); layers outside them, or registered later,
            take the exact path.

    Attributes:
        last_routes: `{param: route}` of the last request: `"rule"` (a layer's norm or Gram rule, no per-sample
            tensor), `"layer"` (a layer's gradient rule), `"broadcast"`, `"factors"` (Linear factors for GMOM's
            compiled path) or `"exact"` (batched autograd: a slow path).
        recording: record layer calls in forwards (default `True`); a caller that measures only some
            steps, or runs forwards that no measurement uses, turns it off in between: given `modules`, those
            then carry no hook at all.

    Examples:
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
        self._watch: Optional[Watch] = None
        self._packer = FactorPacker()
        self._routes: list[tuple[SampleRoute, list[Tensor]]] = []
        if exact:
            return
        if modules is None:
            open_engine(self)
            weakref.finalize(self, release)
        else:
            self._watch = Watch(self, [modules] if isinstance(modules, nn.Module) else list(modules))
            weakref.finalize(self, self._watch.pause)

    @property
    def last_routes(self) -> dict[Tensor, SampleRoute]:
        """`{param: route}` of the last request (see the class doc), in tracking order."""
        table = {p: route for route, params in self._routes for p in params}
        return {p: table[p] for p in self.params if p in table.keys()}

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
        close_engine(self)
        if self._watch is not None:
            self._watch.pause()

    def _owned_by(self, module: nn.Module) -> tuple[Tensor, ...]:
        """The tracked parameters a layer holds itself."""
        owned = self._owns.get(module)
        if owned is None:
            owned = self._owns[module] = tuple(p for p in module.parameters(recurse=False) if id(p) in self._ids)
        return owned

    def _backprops(self, loss: Tensor, groups: SampleGroups) -> tuple[Calls, Broadcasts]:
        """One backward of `sum_n w_n l_n` (`w_n = 1 / |B_g|`, the block-mean weights) to the outputs of the
        recorded calls of layers owning tracked parameters and to the broadcasts of the other tracked parameters:
        their gradients, sample `n`'s already times `w_n`. Nothing when the graph holds a train-mode BatchNorm
        (samples mix)."""
        if self.exact or self._closed or loss.grad_fn is None:
            return [], []
        watch = self._watch
        hooked = watch is None or watch.hooks_layers or global_hook_installed()
        graph = walk(loss.grad_fn, None if watch is None else watch.linears, hooked)
        if graph.mixes:
            return [], []
        n = loss.shape[0]
        broadcast = {id(b.param) for _, b in graph.broadcasts}
        calls, called = [], set()
        for edge, r in graph.calls:  # a layer whose parameter is also used outside its calls: exact path
            params = [id(p) for p in self._owned_by(r.module)]
            called.update(params)
            alone = graph.direct.isdisjoint(params) and broadcast.isdisjoint(params)
            samples = r.activations.shape[0] % n == 0 if r.flat else r.activations.shape[:1] == (n,)
            if params and alone and samples:
                calls.append((edge, r))
        broadcasts = [
            (edge, b)
            for edge, b in graph.broadcasts
            if id(b.param) in self._ids
            and id(b.param) not in called
            and id(b.param) not in graph.direct
            and b.param.requires_grad
        ]
        edges = [edge for edge, _ in calls] + [edge for edge, _ in broadcasts]
        if not edges:
            return [], []
        weights = torch.ones_like(loss) if groups.singletons else groups.sample_weights(loss)
        deltas = _compat.grad_to(loss, weights, edges)
        pairs = [
            r.unflattened(d) if r.flat else (r, d)
            for (_, r), d in zip(calls, deltas)
            if d is not None and d.shape[:1] == (n,)
        ]
        records = [r.in_common_dtype(d) for r, d in filter(None, pairs)]  # a flat call that did not match: exact
        return records, [(b, d) for (_, b), d in zip(broadcasts, deltas[len(calls) :]) if d is not None]

    def _pipeline(
        self,
        loss: Tensor,
        groups: SampleGroups,
        backprops: tuple[Calls, Broadcasts],
        shortcut: Optional[Shortcut],
        retain_graph: bool,
    ) -> tuple[dict[Tensor, Tensor], list[tuple[Record, Tensor, list[Tensor]]], dict[Tensor, Tensor]]:
        """The one pipeline of every request: per recorded call, `shortcut` where it applies, else the layer's
        gradient rule; then the broadcast path; then the exact path for the trainable tracked parameters left.

        Returns:
            the shortcut's results `{param: value}`, the calls it took `(record, delta, params)`, and the group
            gradients formed `{param: [G, *shape]}`; `last_routes` says which route each parameter took.
        """
        pairs, broadcasts = backprops
        reduced: dict[Tensor, Tensor] = {}
        taken: list[tuple[Record, Tensor, list[Tensor]]] = []
        pending: Calls = []
        if shortcut is None:
            pending = list(pairs)
        else:
            modules = [record.module for record, _ in pairs]
            for record, delta in pairs:
                out = shortcut(record, delta, modules.count(record.module) == 1 and record.intact())
                out = {p: v for p, v in (out or {}).items() if id(p) in self._ids and p.requires_grad}
                if out:
                    reduced.update(out)
                    taken.append((record, delta, list(out)))
                else:
                    pending.append((record, delta))
        layers = layer_gradients(pending, groups, self._ids)
        broadcast = broadcast_gradients(broadcasts, groups)
        formed = {**layers, **broadcast}
        exact = self._exact_gradients(loss, self._remaining(reduced, formed), groups, retain_graph)
        formed.update(exact)
        self._routes = [
            ("exact", list(exact)),
            ("broadcast", list(broadcast)),
            ("layer", list(layers)),
            ("rule", list(reduced)),
        ]  # later routes win: the table is built only when asked for
        if not reduced and not formed:
            raise ValueError(NOT_ATTACHED)
        return reduced, taken, formed

    def _exact_gradients(
        self, loss: Tensor, params: list[Tensor], groups: SampleGroups, retain_graph: bool
    ) -> dict[Tensor, Tensor]:
        """Batched autograd over the graph from `loss` to `params`: rows of `M @ l` (see the package doc);
        parameters the loss does not reach are left out."""
        if not params:
            return {}
        grads = torch.autograd.grad(
            loss,
            params,
            grad_outputs=groups.mean_matrix(loss),
            is_grads_batched=True,
            allow_unused=True,
            retain_graph=retain_graph,
        )
        return {p: g for p, g in zip(params, grads) if g is not None}

    def _remaining(self, *done: dict[Tensor, Tensor]) -> list[Tensor]:
        """The trainable tracked parameters in none of `done` (by identity: tensors hash in Python)."""
        ids = {id(p) for d in done for p in d}
        return [p for p in self.params if p.requires_grad and id(p) not in ids]

    def _in_order(self, result: dict[Tensor, Tensor]) -> dict[Tensor, Tensor]:
        return {p: result[p] for p in self.params if p in result.keys()}

    def group_gradients(
        self, loss: Tensor, groups: SampleGroups, *, retain_graph: bool = False
    ) -> dict[Tensor, Tensor]:
        """Gradients of the group-mean losses `(1/|B_g|) sum_{n in B_g} l_n`.

        Args:
            loss: per-sample loss `[N]` attached to the parameters' graph.
            groups: how the `N` samples are grouped.
            retain_graph: keep the graph of `loss` for a later backward (like `Tensor.backward`).

        Returns:
            `{param: [G, *param.shape]}` for every tracked parameter that requires grad, in
            tracking order; parameters the loss does not reach are left out (as autograd leaves
            their `.grad` at `None`).

        Raises:
            ValueError: if the loss does not depend on any tracked parameter.
        """
        if not loss.requires_grad:
            raise ValueError(NOT_ATTACHED)
        _, _, formed = self._pipeline(loss, groups, self._backprops(loss, groups), None, retain_graph)
        return self._in_order(formed)

    def group_grams(self, loss: Tensor, groups: SampleGroups) -> GroupGrams:
        """Gram matrices of the group-mean gradients, without forming those gradients where a layer rule applies.

        On the CPU, when the loss reaches only Linear layers (each called once on `[N, in]` inputs) and
        broadcast parameters, nothing is formed: the result holds their per-sample factors
        (`GroupGrams.packed`, for GMOM's compiled path), unless a layer is so wide that the factored route
        below is twice cheaper. Otherwise: for a Linear layer the per-sample Gram matrix is
        `K^(n) = (Delta Delta^T) * (A A^T)` from one backward, and the group Gram matrix is `M K^(n) M^T`
        with `M` the block-mean matrix; this factored route is taken where it needs fewer multiplications
        than forming the layer's group gradients (wide layers). The other parameters are formed as group
        gradients `X` (fast path, then exact) and give `X X^T`. `GroupGrams.combine` then forms only
        the weighted sum `sum_g c_g grad_g` that an aggregator needs: one weighted weight-gradient per
        factored layer.

        Args:
            loss: per-sample loss `[N]` attached to the parameters' graph.
            groups: how the `N` samples are grouped.

        Raises:
            ValueError: if the loss does not depend on any tracked parameter.
        """
        if not loss.requires_grad:
            raise ValueError(NOT_ATTACHED)
        pairs, broadcasts = backprops = self._backprops(loss, groups)  # deltas carry 1 / |B_g|
        packed = self._packer.pack(pairs, broadcasts, groups, self.params, self._owned_by)
        if packed is not None:  # group gradients formed only if asked for (GMOM's compiled path needs none)
            params = [p for p in self.params if id(p) in packed.covered]
            self._routes = [("factors", params)]
            formed = functools.partial(formed_gradients, pairs, broadcasts, groups, frozenset(self._ids))
            return GroupGrams(params, groups, {}, [], formed, packed)

        def factored_gram(record: Record, delta: Tensor, single: bool) -> Optional[dict[Tensor, Tensor]]:
            rule = GRAM_SAMPLERS.get(type(record.module))
            n = record.activations.shape[0]
            if rule is None or not single:
                return None
            if not factoring_is_cheaper(n, record.activations.numel() // n, delta.numel() // n, groups):
                return None
            return rule(record.module, record.activations.double(), delta.double())

        per_sample, factored, dense = self._pipeline(loss, groups, backprops, factored_gram, False)
        params = [p for p in self.params if p in per_sample.keys() or p in dense.keys()]
        return GroupGrams(params, groups, per_sample, factored, dense)

    def per_sample_sq_norms(self, loss: Tensor, *, retain_graph: bool = False) -> dict[Tensor, Tensor]:
        """Squared norms `|nabla_p l_n|^2` `[N]` per tracked parameter.

        Layers with a registered norm rule, called once in the graph, give the norms without any
        per-sample tensor; the others fall back to per-sample gradients (fast path, then exact).

        Args:
            loss: per-sample loss `[N]` attached to the parameters' graph.
            retain_graph: keep the graph of `loss` for a later backward (like `Tensor.backward`).

        Returns:
            `{param: [N]}` for every tracked parameter the loss reaches, in tracking order.

        Raises:
            ValueError: if the loss does not depend on any tracked parameter.
        """
        return self.per_sample_sums(loss, retain_graph=retain_graph).sq_norms

    def per_sample_sums(self, loss: Tensor, *, retain_graph: bool = False) -> SampleSums:
        """Per-sample squared norms (as `per_sample_sq_norms`, from the same one backward) and what forms
        weighted sums `sum_n w_n nabla_p l_n` afterwards without a second backward (`SampleSums`: a
        Linear layer's is `(w * Delta)^T A`, from the output gradients and inputs that backward left): clipped
        per-sample means, as Opacus's ghost clipping.

        Args:
            loss: per-sample loss `[N]` attached to the parameters' graph.
            retain_graph: keep the graph of `loss` for a later backward (like `Tensor.backward`).

        Raises:
            ValueError: if the loss does not depend on any tracked parameter.
        """
        if not loss.requires_grad:
            raise ValueError(NOT_ATTACHED)

        def rule(record: Record, delta: Tensor, single: bool) -> Optional[dict[Tensor, Tensor]]:
            reducer = SQ_NORM_SAMPLERS.get(type(record.module))
            return reducer(record.module, record.activations, delta) if reducer is not None and single else None

        per_sample = SampleGroups(loss.shape[0], loss.shape[0])
        reduced, taken, grads = self._pipeline(loss, per_sample, self._backprops(loss, per_sample), rule, retain_graph)
        reduced.update({p: _sq_norms(g.flatten(1)) for p, g in grads.items()})
        return SampleSums(self._in_order(reduced), taken, grads)

    def per_sample_grams(self, loss: Tensor, *, retain_graph: bool = False) -> dict[Tensor, Tensor]:
        """Gram matrices `K[n, m] = <nabla_p l_n, nabla_p l_m>` `[N, N]` per tracked parameter.

        The sufficient statistic of random projections: for `u ~ N(0, I)`, the projections
        `(g_n . u)_n` of the per-sample gradients are `N(0, K)`. A Linear layer gives
        `K = (Delta Delta^T) * (A A^T)` from one backward, without per-sample tensors; other layers
        fall back to per-sample gradients `G` (fast path, then exact) and `G G^T`.

        Args:
            loss: per-sample loss `[N]` attached to the parameters' graph.
            retain_graph: keep the graph of `loss` for a later backward (like `Tensor.backward`).

        Returns:
            `{param: [N, N]}` for every tracked parameter the loss reaches, in tracking order.

        Raises:
            ValueError: if the loss does not depend on any tracked parameter.
        """
        return self._per_sample_reduced(loss, GRAM_SAMPLERS, _grams, retain_graph)

    def _per_sample_reduced(
        self,
        loss: Tensor,
        rules: dict[type[nn.Module], Callable],
        reduce: Callable[[Tensor], Tensor],
        retain_graph: bool,
    ) -> dict[Tensor, Tensor]:
        """Per-parameter reductions of the per-sample gradients: a layer's rule where one applies (a layer
        called once in the graph, input intact), else `reduce` of the per-sample gradients."""
        if not loss.requires_grad:
            raise ValueError(NOT_ATTACHED)

        def rule(record: Record, delta: Tensor, single: bool) -> Optional[dict[Tensor, Tensor]]:
            reducer = rules.get(type(record.module))
            return reducer(record.module, record.activations, delta) if reducer is not None and single else None

        per_sample = SampleGroups(loss.shape[0], loss.shape[0])
        reduced, _, grads = self._pipeline(loss, per_sample, self._backprops(loss, per_sample), rule, retain_graph)
        reduced.update({p: reduce(g.flatten(1)) for p, g in grads.items()})
        return self._in_order(reduced)


def _sq_norms(g: Tensor) -> Tensor:
    """`[N, D] -> [N]`: squared row norms."""
    return g.pow(2).sum(1)


def _grams(g: Tensor) -> Tensor:
    """`[N, D] -> [N, N]`: inner products of the rows."""
    return g @ g.T


def formed_gradients(
    pairs: Calls, broadcasts: Broadcasts, groups: SampleGroups, ids: frozenset[int]
) -> dict[Tensor, Tensor]:
    """Group gradients by the layer rules and the broadcast path (of the parameters with `ids`)."""
    return {**layer_gradients(pairs, groups, ids), **broadcast_gradients(broadcasts, groups)}


def broadcast_gradients(broadcasts: Broadcasts, groups: SampleGroups) -> dict[Tensor, Tensor]:
    """Broadcast-path gradients `[G, *p.shape]`, summed over a parameter's expands; a parameter with an
    expand that does not add the batch dimension is left out (to the exact path)."""
    summed, failed = broadcast_per_sample(broadcasts, groups.num_samples)
    return {
        p: per_sample if groups.singletons else groups.stack(per_sample).sum(1)
        for key, (p, per_sample) in summed.items()
        if key not in failed
    }


def layer_gradients(pairs: Calls, groups: SampleGroups, ids: Iterable[int]) -> dict[Tensor, Tensor]:
    """Fast-path gradients of the trainable parameters with `ids`, summed over a layer's calls; a layer with
    any unusable record is left out."""
    ids = ids if isinstance(ids, (set, frozenset)) else set(ids)
    by_module: dict[int, Calls] = {}
    for record, delta in pairs:
        by_module.setdefault(id(record.module), []).append((record, delta))
    result: dict[Tensor, Tensor] = {}
    for records in by_module.values():
        module = records[0][0].module
        rule = GRAD_SAMPLERS[type(module)]
        formed = [rule(module, r.activations, delta, groups) if r.intact() else None for r, delta in records]
        calls = [grads for grads in formed if grads is not None]
        if len(calls) < len(formed):
            continue
        for p, g in calls[0].items():
            if id(p) in ids and p.requires_grad:  # sum's start 0 added to a tensor is a tensor
                result[p] = g if len(calls) == 1 else cast(Tensor, sum(grads[p] for grads in calls))
    return result
