"""The Gram matrices of group gradients, and the per-sample factors of Linear layers that GMOM's compiled path
takes: `GroupGradients.group_grams` returns them."""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from functools import cached_property
from typing import Callable, Iterable, Literal, Optional, Union, cast

import numpy as np
import torch
from scipy.linalg import blas
from torch import Tensor, nn

from robustgrad.grad_sample.graph import Broadcast, Record, broadcast_per_sample
from robustgrad.grad_sample.groups import SampleGroups
from robustgrad.grad_sample.registry import GRAD_SAMPLERS

__all__ = ["GroupGrams", "LinearFactors", "FactorLayout", "FactorPacker", "SampleSums", "factoring_is_cheaper"]


class GroupGrams:
    """What `GroupGradients.group_grams` returns: the group gradients, held as per-sample Gram factors
    (wide layers) or formed, side by side in one `[G, D]` matrix; or, when Linear layers and broadcasts are all
    the loss reaches on the CPU, as their per-sample factors (`packed`), formed only if a method needs them.

    Attributes:
        params: the parameters the loss reaches, in tracking order.
        groups: the grouping of the samples.
        packed: the `LinearFactors`, or None.
    """

    def __init__(
        self,
        params: list[Tensor],
        groups: SampleGroups,
        per_sample: dict[Tensor, Tensor],
        factored: list[tuple[Record, Tensor, list[Tensor]]],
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
        """The formed group gradients side by side, `[G, D]`, and each parameter's columns (built on first use)."""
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
    def _flat(self) -> Tensor:
        """The formed group gradients `[G, D]`, read only for parameters with columns (so never None there)."""
        return cast(Tensor, self._formed[0])

    @property
    def _columns(self) -> dict[int, tuple[int, int]]:
        return self._formed[1]

    def _runs(self, params: Iterable[Tensor], key: Callable[[Tensor], object]) -> list[tuple[int, int, list[Tensor]]]:
        """The formed `params` as runs `(start, stop, params)` of adjacent columns with equal `key`."""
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
        """`[G, G]` float64 Gram matrix of the group gradients of `params` (concatenated), each
        parameter's gradient multiplied by `scales[p]` if given."""
        params = list(params)
        scale_of = None if scales is None else {id(p): s for p, s in scales.items()}

        def scale(p: Tensor) -> float:
            return 1.0 if scale_of is None else scale_of[id(p)]

        factored = [
            self._per_sample[id(p)] if scale(p) == 1.0 else scale(p) ** 2 * self._per_sample[id(p)]
            for p in params
            if id(p) in self._per_sample
        ]
        total = _block_sums(torch.stack(factored).sum(0), self.groups) if factored else None
        for start, stop, run in self._runs(params, scale):
            k = _row_gram(self._flat[:, start:stop])
            k = k if scale(run[0]) == 1.0 else scale(run[0]) ** 2 * k
            total = k if total is None else total + k
        return cast(Tensor, total)  # the units asked for hold parameters the loss reaches: something was summed

    def combine(self, coefficients: dict[Tensor, Tensor]) -> dict[Tensor, Tensor]:
        """`{param: sum_g c_g grad_g}` for `{param: c [G]}` (parameters sharing one `c` tensor share
        the work); the rows of groups with `c_g = 0` are ignored even if they hold NaN/Inf."""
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
                rule = GRAD_SAMPLERS[type(record.module)]  # a shortcut's layer (Linear): its rule gives gradients
                grads = cast(dict[Tensor, Tensor], rule(record.module, record.activations, scaled, everything))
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
        """The group gradients themselves, `{param: [G, *shape]}` (for stateful aggregators)."""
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


class SampleSums:
    """What `GroupGradients.per_sample_sums` returns:
    the per-sample squared norms, and `weighted` sums of the per-sample gradients from the factors that one
    backward left (no per-sample tensor of a Linear layer is formed).

    Attributes:
        sq_norms: `{param: [N]}`, in tracking order.
    """

    def __init__(
        self,
        sq_norms: dict[Tensor, Tensor],
        factored: list[tuple[Record, Tensor, list[Tensor]]],
        formed: dict[Tensor, Tensor],
    ) -> None:
        self.sq_norms = sq_norms
        self._factored = factored
        self._formed = formed

    def weighted(self, weights: Tensor, params: Iterable[Tensor]) -> dict[Tensor, Tensor]:
        """`{p: sum_n weights[n] * nabla_p l_n}` for `params` (those the loss reaches); `weights` `[N]`."""
        wanted = {id(p) for p in params}
        everything = SampleGroups(weights.shape[0], 1)
        result: dict[Tensor, Tensor] = {}
        for record, delta, taken in self._factored:
            mine = [p for p in taken if id(p) in wanted]
            if mine:
                w = weights.to(delta.device, delta.dtype).view(-1, *([1] * (delta.dim() - 1)))
                rule = GRAD_SAMPLERS[type(record.module)]  # a shortcut's layer (Linear): its rule gives gradients
                grads = cast(dict[Tensor, Tensor], rule(record.module, record.activations, delta * w, everything))
                result.update({p: grads[p][0] for p in mine})
        for p, per_sample in self._formed.items():
            if id(p) in wanted:
                result[p] = (weights.to(per_sample.device, per_sample.dtype) @ per_sample.flatten(1)).view_as(p)
        return result


@dataclass(frozen=True, eq=False)
class FactorLayout:
    """Where the factors of a sequence of Linear layers and broadcast parameters go in `LinearFactors`, and
    their parameters in the group-gradient layout; built once per sequence (`key`: `N` and `G`, then the
    parameters' ids, `-1` after each layer's; the parameters are held in `columns`, so no id in it is reused)."""

    key: list[int]
    layers: np.ndarray
    columns: tuple[tuple[Tensor, int, int, tuple[int, ...]], ...]  # (param, start, stop, shape)
    covered: frozenset[int]
    width: int
    packable: bool  # each layer called once, none so wide that its factored Gram matrix is twice cheaper

    @staticmethod
    def of(
        key: list[int], linears: list[tuple[Tensor, ...]], broadcast: list[Tensor], groups: SampleGroups
    ) -> "FactorLayout":
        """The layout of Linear layers `(weight, bias)` or `(weight,)` then broadcast parameters (a bias alone:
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
        wide = any(factoring_is_cheaper(n, w.shape[1], w.shape[0], groups, by=2.0) for w, *_ in linears)
        packable = len(covered) == len(columns) and not wide
        return FactorLayout(key, layers, tuple(columns), covered, width, packable)


@dataclass(eq=False)
class LinearFactors:
    """The per-sample factors of the group gradients of Linear layers and broadcast parameters, side by side: the
    input of `robustgrad._kernels.block_median`, which forms those gradients itself.

    Attributes:
        acts: the layers' `(N, inputs)` inputs, flattened one after the other (float32 or float64).
        deltas: the layers' `(N, outputs)` output gradients (times `1 / |B_g|`), then the broadcast parameters'
            `(N, numel)` per-sample gradients, flattened one after the other.
    """

    acts: np.ndarray
    deltas: np.ndarray
    _layout: FactorLayout

    @property
    def layers(self) -> np.ndarray:
        """`(L, 6)` int64 table of the layers (`robustgrad._kernels.LAYER_COLUMNS`), read-only."""
        return self._layout.layers

    @property
    def width(self) -> int:
        """The length `D` of the group-gradient layout."""
        return self._layout.width

    @property
    def covered(self) -> frozenset[int]:
        """The ids of the parameters the factors give the group gradients of."""
        return self._layout.covered

    def split(self, flat: np.ndarray) -> dict[Tensor, Tensor]:
        """A `(D,)` array in the group-gradient layout as `{param: tensor of its part, shaped like param}`
        (sharing `flat`'s memory)."""
        return {p: torch.from_numpy(flat[start:stop].reshape(shape)) for p, start, stop, shape in self._layout.columns}


class FactorPacker:
    """Packs an engine's recorded Linear calls and broadcasts as `LinearFactors` (GMOM's compiled path), the
    layout built once per sequence of layers (a new packer for new tracked parameters)."""

    def __init__(self) -> None:
        self._linears: weakref.WeakKeyDictionary[nn.Module, Optional[tuple[Tensor, ...]]] = weakref.WeakKeyDictionary()
        self._layout: Optional[FactorLayout] = None  # of the last LinearFactors

    def _linear_params(
        self, module: nn.Module, owned: Callable[[], tuple[Tensor, ...]]
    ) -> Optional[tuple[Tensor, ...]]:
        """`(weight, bias)` or `(weight,)` of an `nn.Linear` whose parameters are all tracked (`owned()`: those
        it holds), else None."""
        params: Union[tuple[Tensor, ...], None, Literal[False]] = self._linears.get(module, False)
        if params is False:
            held = owned()
            linear = type(module) is nn.Linear and len(held) == len(list(module.parameters(recurse=False)))
            params = self._linears[module] = held if linear else None
        return params

    def pack(
        self,
        pairs: list[tuple[Record, Tensor]],
        broadcasts: list[tuple[Broadcast, Tensor]],
        groups: SampleGroups,
        tracked: list[Tensor],
        owned_by: Callable[[nn.Module], tuple[Tensor, ...]],
    ) -> Optional[LinearFactors]:
        """`pairs` and `broadcasts` side by side on the CPU, if they are all there is of the `tracked`
        parameters: single calls of Linear layers on `[N, in]` inputs, with every parameter tracked, and broadcast
        parameters (`owned_by`: the tracked parameters a layer holds itself); else None. None too
        when some layer is so wide that its factored Gram matrix is twice cheaper (`factoring_is_cheaper`)."""
        dtype = pairs[0][1].dtype if pairs else broadcasts[0][1].dtype if broadcasts else None
        if dtype not in (torch.float32, torch.float64):
            return None
        key: list[int] = [groups.num_samples, groups.num_groups]
        for record, delta in pairs:
            params = self._linear_params(record.module, lambda: owned_by(record.module))
            if params is None or record.activations.dim() != 2 or not record.intact():
                return None
            if not all(p.requires_grad for p in params) or not _on_cpu(dtype, record.activations, delta):
                return None
            key += [id(p) for p in params] + [-1]
        summed, failed = broadcast_per_sample(broadcasts, groups.num_samples)
        if failed or not all(_on_cpu(dtype, per_sample) for _, per_sample in summed.values()):
            return None
        key += [id(p) for p, _ in summed.values()]
        layout = self._layout
        if layout is None or layout.key != key:
            # every pair's layer is a Linear with its parameters (checked above): no None among them
            linears = cast(list[tuple[Tensor, ...]], [self._linears[record.module] for record, _ in pairs])
            layout = self._layout = FactorLayout.of(key, linears, [p for p, _ in summed.values()], groups)
        if not layout.packable or any(p.requires_grad and id(p) not in layout.covered for p in tracked):
            return None
        acts = [record.activations.numpy().ravel() for record, _ in pairs]
        deltas = [delta.numpy().ravel() for _, delta in pairs] + [d.numpy().ravel() for _, d in summed.values()]
        flat_acts = np.concatenate(acts) if acts else np.empty(0, deltas[0].dtype)
        return LinearFactors(flat_acts, np.concatenate(deltas), layout)


def _on_cpu(dtype: torch.dtype, a: Tensor, b: Optional[Tensor] = None) -> bool:
    """`a` (and `b`) are CPU tensors of `dtype`."""
    return a.is_cpu and a.dtype == dtype and (b is None or (b.is_cpu and b.dtype == dtype))


def factoring_is_cheaper(n: int, d_in: int, d_out: int, groups: SampleGroups, by: float = 1.0) -> bool:
    """Whether a layer's group Gram matrix costs `by` times fewer multiplications from its two `N x N`
    per-sample factors, `N^2 (d_in + d_out)`, than from its `G` group gradients, `(N + G^2) d_in d_out` (at
    `N = 64, G = 8`: wide layers take the factors, 64-wide ones the group gradients; the compiled path, which
    forms them all, is taken unless some layer's factors are twice cheaper)."""
    return by * n * n * (d_in + d_out) < (n + groups.num_groups**2) * d_in * d_out


def _row_gram(x: Tensor) -> Tensor:
    """`x x^T` in float64. On the CPU through BLAS's `gemm` of the column-major transpose: for a few long
    rows (8 x 5,700 here) 3x faster than `x @ x.T`, which BLAS runs as `syrk`."""
    x = x.detach().double()
    if x.device.type != "cpu":
        return x @ x.T
    rows = x.numpy()
    return torch.from_numpy(blas.dgemm(1.0, rows.T, rows.T, trans_a=1))


def _block_sums(k: Tensor, groups: SampleGroups) -> Tensor:
    """`[G, G]` sums of `K [N, N]` within pairs of groups (`M K M^T` of the groups' indicators): NaN in one
    sample's row stays in its group."""
    g, m = groups.num_groups, groups.max_size
    if groups.num_samples == g * m:
        return k.view(g, m, g, m).sum((1, 3))
    return groups.stack(groups.stack(k).sum(1).transpose(0, 1)).sum(1)
