"""RobustOptimizer: robust estimators of the minibatch gradient (Block-GMOM, Sec. 5, Alg. 1, and others) as a
wrapper of any torch optimizer; GMOMOptimizer is its Block-GMOM preset."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Literal, Optional, Union

import numpy as np
import torch
from torch import Tensor, nn
from torch.optim import Optimizer

from robustgrad._kernels import NOT_FINITE, block_median
from robustgrad._compat import hooked_step
from robustgrad.gmom import estimators
from robustgrad.gmom.names import BLOCK_ESTIMATORS, DEFAULT_CLIP_FACTOR, Estimator
from robustgrad.grad_sample import GroupGradients, GroupGrams, SampleGroups, check_per_sample_loss
from robustgrad.median import (
    DEFAULT_EPS,
    DEFAULT_TOL,
    GeometricMedianInfo,
    geometric_median,
    geometric_median_weights,
)

__all__ = ["GMOMOptimizer", "GMOMStepInfo", "RobustOptimizer"]

InnerFactory = Callable[[list[dict[str, Any]]], Optimizer]
Scope = Literal["group", "all", "tensor"]
Path = Literal["compiled", "gram", "dense"]
_SCOPES = ("group", "all", "tensor")
_ON_NONFINITE = ("raise", "skip")


@functools.lru_cache(maxsize=16)
def _uniform(b: int) -> np.ndarray:
    """``(b,)`` float64 weights ``1 / b``, read-only."""
    weights = np.full(b, 1.0 / b)
    weights.flags.writeable = False
    return weights


@dataclass(frozen=True)
class GMOMStepInfo:
    """Diagnostics of one median (one per scope unit), exposed by ``GMOMOptimizer.last_step``.

    Attributes:
        block_grad_norms: ``[b]`` L2 norms of the block update directions (NaN for skipped blocks).
        weights: ``[b]`` the median as a convex combination of the directions (0 for skipped blocks).
        iterations: geometric-median iterations used.
        converged: whether the step-size criterion was met before ``max_iter``.
        mean_median_distance: ``|mean - median|`` of the directions, 0-dim tensor.
        path: how the step aggregated: ``"compiled"`` (block gradients, Gram matrix, median and combination in one
            compiled call), ``"gram"`` (the median on the blocks' Gram matrix, only its combination formed) or
            ``"dense"`` (block directions formed: a stateful inner optimizer, or blocks dropped by
            ``on_nonfinite="skip"``).
    """

    block_grad_norms: Tensor
    weights: Tensor
    iterations: int
    converged: bool
    mean_median_distance: Tensor
    path: Path


class RobustOptimizer(Optimizer):
    r"""A robust estimator of the minibatch gradient around any optimizer (Garg et al. 2021, Sec. 5).

    Each step turns a per-sample loss ``[N]`` into one gradient per parameter group, by that group's estimator
    (:mod:`robustgrad.gmom.estimators`): the group's own ``"estimator"`` key, as ``lr`` is read from a group in
    torch, else ``estimator``. Then the wrapped optimizer :math:`\mathcal{O}_G` steps on it.

    - ``"mean"``: the minibatch mean :math:`\frac1N\sum_n \nabla\ell_n` (the reference).
    - The block estimators split the ``N`` samples into ``b`` contiguous blocks like :func:`torch.tensor_split`
      (the first ``N % b`` blocks hold one sample more), take the gradient of each block-mean loss through that
      block's own inner optimizer :math:`\mathcal{O}_B^{(i)}`, and aggregate the ``b`` results:

      .. math::
          \hat\mu_i = \mathcal{O}_B^{(i)}\Big(\tfrac{1}{|B_i|}\sum_{x_j \in B_i} \nabla_\theta \ell(f_\theta, x_j)\Big),
          \qquad \theta \leftarrow \mathcal{O}_G\big(\mathrm{agg}(\hat\mu_1, \dots, \hat\mu_b)\big)

      with agg the geometric median (``"gmom"``, Block-GMOM, Alg. 1; Weiszfeld, App. C), the coordinate-wise
      median (``"coordinate-median"``; even ``b``: the mean of the two middle values) or the coordinate-wise mean
      after dropping the ``trim`` smallest and largest (``"trimmed-mean"``).
    - ``"clipped-mean"``: :math:`\frac1N\sum_n g_n\min(1, c/\lVert g_n\rVert)`, :math:`\lVert g_n\rVert` the
      norm of sample ``n``'s gradient over the group's parameters and ``c = clip_factor`` times the median of
      the ``N`` norms: the norms from one backward (:meth:`GroupGradients.per_sample_sq_norms
      <robustgrad.grad_sample.GroupGradients.per_sample_sq_norms>`), the clipped mean from a second, weighted one.

    ``backward(per_sample_loss)`` computes these gradients (the block gradients from one forward graph and one
    backward, see :mod:`robustgrad.grad_sample`); ``step()`` runs **inner updates** -> **aggregation** -> **write
    p.grad** -> **outer step**.

    The wrapper is a genuine :class:`torch.optim.Optimizer`: ``param_groups``, ``state`` and
    ``defaults`` are the wrapped optimizer's own objects, so lr schedulers and step hooks work on it.

    Inner optimizers see zero-valued stand-ins for the parameters, so their update (minus sign removed) is the
    block's direction and the model is never touched by them; weight decay in an inner optimizer therefore has no
    effect. Identity and plain SGD (no momentum, no weight decay) only rescale, and every block estimator commutes
    with a positive rescaling: then no inner step runs. For ``"gmom"`` the median iteration then runs on the
    blocks' ``b x b`` Gram matrix, which one backward gives layer by layer (from per-sample factors for wide
    layers, whose block gradients are never formed), and only the median's combination of the blocks is built
    (:meth:`~robustgrad.grad_sample.GroupGradients.group_grams`). On the CPU, when the loss reaches only Linear
    layers and broadcast parameters (an MLP policy and its log-std) and one median covers them all, block
    gradients, Gram matrix, median and combination run in one compiled call (:mod:`robustgrad._kernels`; numba
    compiles it once per installation, ~20 s, then loads it in ~1 s).

    Gradients accumulate as with ``Tensor.backward``: ``step()`` *adds* the estimate to whatever ``p.grad`` holds
    (an L2 term or an auxiliary loss backpropagated before or after ``backward``), so call ``zero_grad()`` before
    each ``backward`` as usual. ``state_dict()`` holds ``{"outer": ..., "inner": [per block], "num_blocks": b}``;
    ``copy.deepcopy`` and ``pickle`` work as for the wrapped optimizer (between ``backward`` and ``step`` they
    raise: the pending gradients are not copied).

    Args:
        optimizer: the outer optimizer :math:`\mathcal{O}_G`, already built on the parameters; a group's
            ``"estimator"`` key overrides ``estimator`` for that group.
        estimator: one of :data:`~robustgrad.gmom.estimators.ESTIMATORS`.
        num_blocks: ``b``, the number of blocks of the block estimators (paper: 8).
        inner: class or factory of the per-block optimizer :math:`\mathcal{O}_B` (called with a
            list of parameter-group dicts), e.g. ``functools.partial(torch.optim.SGD, lr=1.0)``;
            ``None`` is the identity.
        max_iter: geometric-median iterations at most (paper: 100 Weiszfeld iterations).
        tol: the median iteration stops when a step is below ``tol`` relative to the iterate;
            ``None`` keeps :func:`~robustgrad.median.geometric_median`'s default.
        trim: ``"trimmed-mean"``: block means dropped at each end (``0 <= trim < num_blocks / 2``).
        clip_factor: ``"clipped-mean"``: the clip norm as a multiple of the median per-sample norm (> 0).
        scope: ``"gmom"``: one geometric median per parameter ``"group"`` (default; the paper's actor and
            critic as two groups or two wrappers), over ``"all"`` its groups' parameters, or per ``"tensor"``.
        on_nonfinite: ``"raise"`` (default) stops before any parameter changes when the loss or a
            gradient holds NaN/Inf; ``"skip"`` drops such blocks from a block estimator (and their
            inner optimizers do not step), raising only when every block is bad (or, for the coordinate-wise
            estimators, when too few are left); ``"mean"`` and ``"clipped-mean"`` raise in either mode.
        exact: compute block gradients and per-sample norms with batched autograd only (for models that
            mix samples).
        diagnostics: record :class:`GMOMStepInfo` of every geometric median in ``last_step`` after ``step()``.
        modules: the model (or models) whose parameters the optimizer holds. Given, only their layers
            are watched in forwards; by default one global module forward hook watches every module
            call in the process (also in no-grad rollouts, where it costs ~2 µs per call).

    Example:
        >>> net, log_std = torch.nn.Linear(4, 2), torch.nn.Parameter(torch.zeros(2))
        >>> adam = torch.optim.Adam([{"params": net.parameters()}, {"params": [log_std], "estimator": "mean"}])
        >>> opt = RobustOptimizer(adam, estimator="coordinate-median", num_blocks=4)
        >>> x, a = torch.randn(32, 4), torch.randn(32, 2)
        >>> opt.zero_grad()
        >>> opt.backward(((a - net(x)) / log_std.exp()).pow(2).sum(1) / 2 + log_std.sum())
        >>> opt.step()
    """

    def __init__(
        self,
        optimizer: Optimizer,
        *,
        estimator: Estimator = "gmom",
        num_blocks: int = 8,
        inner: Optional[Union[type[Optimizer], InnerFactory]] = None,
        max_iter: int = 100,
        tol: Optional[float] = None,
        trim: int = 1,
        clip_factor: float = DEFAULT_CLIP_FACTOR,
        scope: Scope = "group",
        on_nonfinite: Literal["raise", "skip"] = "raise",
        exact: bool = False,
        diagnostics: bool = False,
        modules: Optional[Union[nn.Module, Iterable[nn.Module]]] = None,
    ) -> None:
        if not isinstance(optimizer, Optimizer) or isinstance(optimizer, RobustOptimizer):
            raise TypeError(
                f"optimizer must be a torch.optim.Optimizer instance to wrap (not a {type(self).__name__}), "
                f"got {type(optimizer).__name__}: build it first, e.g. torch.optim.Adam(model.parameters())"
            )
        if isinstance(num_blocks, bool) or not isinstance(num_blocks, int) or num_blocks < 1:
            raise ValueError(f"num_blocks must be an integer >= 1, got {num_blocks!r}")
        if inner is not None and not callable(inner):
            raise TypeError(f"inner must be an optimizer class, a factory or None, got {inner!r}")
        if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
            raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
        if tol is not None and not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol >= 0):
            raise ValueError(f"tol must be a finite number >= 0 or None, got {tol!r}")
        if scope not in _SCOPES:
            raise ValueError(f"scope must be one of {_SCOPES}, got {scope!r}")
        if on_nonfinite not in _ON_NONFINITE:
            raise ValueError(f"on_nonfinite must be one of {_ON_NONFINITE}, got {on_nonfinite!r}")
        self.optimizer = optimizer
        self.estimator = estimators.check_estimator(estimator)
        self.num_blocks = num_blocks
        self.inner = inner
        self.max_iter = max_iter
        self.tol = tol
        self.trim = trim
        self.clip_factor = estimators.check_clip_factor(clip_factor)
        self.scope = scope
        self.on_nonfinite = on_nonfinite
        self.diagnostics = diagnostics
        self.last_step: Optional[list[GMOMStepInfo]] = None
        self._inner_optimizers: list[Optimizer] = []
        self._stand_ins: dict[Tensor, list[Tensor]] = {}
        self._pending: Optional[Union[dict[Tensor, Tensor], GroupGrams]] = None
        self._pending_direct: Optional[dict[Tensor, Tensor]] = None  # "mean" and "clipped-mean" groups' gradients
        self._compiled: Optional[float] = None  # the compiled path's rescaling, when backward() chose that path
        self._pending_scales: list[float] = []  # the inner steps' rescaling per group, with GroupGrams pending
        self._blocks: Optional[np.ndarray] = None  # the compiled path's workspace for the block gradients
        self._exact = exact
        self._modules = modules
        self._assignment: tuple[str, ...] = ()
        self._engine: Optional[GroupGradients] = None  # the block estimators' parameters
        self._sample_engine: Optional[GroupGradients] = None  # the clipped-mean groups' parameters
        self._open_engines()
        self._wrapping = True  # torch's own set-up below must not touch the wrapped optimizer
        super().__init__(optimizer.param_groups, optimizer.defaults)
        self._wrapping = False

    # The wrapped optimizer's objects, aliased (schedulers read and write them through the wrapper).
    @property
    def param_groups(self) -> list[dict[str, Any]]:  # type: ignore[override]
        return self.optimizer.param_groups

    @param_groups.setter
    def param_groups(self, value: list[dict[str, Any]]) -> None:
        if not self._wrapping:
            self.optimizer.param_groups = value

    @property
    def state(self) -> dict:  # type: ignore[override]
        return self.optimizer.state

    @state.setter
    def state(self, value: dict) -> None:
        if not self._wrapping:
            self.optimizer.state = value

    @property
    def defaults(self) -> dict[str, Any]:  # type: ignore[override]
        return self.optimizer.defaults

    @defaults.setter
    def defaults(self, value: dict[str, Any]) -> None:
        if not self._wrapping:
            self.optimizer.defaults = value

    def __repr__(self) -> str:
        inner = getattr(self.inner, "__name__", repr(self.inner))
        return (
            f"{type(self).__name__}(estimator={self.estimator!r}, num_blocks={self.num_blocks}, inner={inner}, "
            f"max_iter={self.max_iter}, scope={self.scope!r}, optimizer={self.optimizer!r})"
        )

    def _params(self) -> list[Tensor]:
        return [p for group in self.optimizer.param_groups for p in group["params"]]

    def _estimators(self) -> tuple[str, ...]:
        """Each parameter group's estimator: its own ``"estimator"`` key, else the default (checked)."""
        names = tuple(
            estimators.check_estimator(group.get("estimator", self.estimator), f"param group {i}'s 'estimator'")
            for i, group in enumerate(self.optimizer.param_groups)
        )
        if "trimmed-mean" in names:
            estimators.check_trim(self.trim, self.num_blocks)
        return names

    def _params_of(self, wanted: Iterable[str]) -> list[Tensor]:
        """The parameters of the groups whose estimator is one of ``wanted``."""
        wanted = tuple(wanted)
        return [p for g, name in zip(self.optimizer.param_groups, self._assignment) if name in wanted for p in g["params"]]

    def _open_engines(self) -> None:
        """The engines of the groups' estimators, (re)built when that assignment changes: one over the block
        estimators' parameters (block gradients), one over the ``"clipped-mean"`` groups' (per-sample norms)."""
        assignment = self._estimators()
        if assignment == self._assignment:
            return
        for engine in (self._engine, self._sample_engine):
            if engine is not None:
                engine.close()
        self._assignment = assignment
        block, clipped = self._params_of(BLOCK_ESTIMATORS), self._params_of(("clipped-mean",))
        options = dict(exact=self._exact, modules=self._modules)
        self._engine = GroupGradients(block, **options) if block else None
        self._sample_engine = GroupGradients(clipped, **options) if clipped else None

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Add a parameter group to the wrapped optimizer (and to every inner optimizer)."""
        if self._wrapping:
            return
        self.optimizer.add_param_group(param_group)
        new = self.optimizer.param_groups[-1]["params"]
        self._open_engines()
        for i, inner in enumerate(self._inner_optimizers):
            inner.add_param_group({"params": [self._stand_in(p, i) for p in new]})

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Clear the wrapped optimizer's gradients and any gradients not yet used by ``step``."""
        self.optimizer.zero_grad(set_to_none=set_to_none)
        self._pending = None
        self._pending_direct = None

    # ------------------------------------------------------------------------------------------
    # Stage 1: block gradients, mean and clipped-mean gradients
    # ------------------------------------------------------------------------------------------

    def backward(self, per_sample_loss: Tensor) -> None:
        """The gradients of a per-sample loss ``[N]`` that :meth:`step` aggregates; accumulates like
        ``Tensor.backward``.

        ``"mean"`` and ``"clipped-mean"`` groups get their gradients here; the block estimators their block
        gradients (Alg. 1, lines 1–2). With ``"gmom"`` alone and a rescaling inner step (identity, plain SGD)
        the block gradients are kept in factored form (:meth:`~robustgrad.grad_sample.GroupGradients.group_grams`)
        and checked for NaN/Inf by :meth:`step`, before any parameter changes; otherwise they are formed and
        checked here.

        Raises:
            TypeError: if the loss is not a tensor.
            ValueError: if it is not 1-D, has fewer than ``num_blocks`` samples (with a block estimator), is not
                attached to the parameters, or (with ``on_nonfinite="raise"``, or for ``"mean"`` and
                ``"clipped-mean"`` groups) holds NaN/Inf or yields a non-finite gradient; if a group's
                estimator or ``trim`` is invalid. Nothing is changed when it raises.
        """
        self._open_engines()
        loss = self._check_loss(per_sample_loss)
        direct = self._direct_gradients(loss)
        if self._engine is not None:
            self._block_gradients(loss)
        if direct:
            pending = self._pending_direct or {}
            self._pending_direct = {p: pending[p] + g if p in pending.keys() else g for p, g in direct.items()}

    def _direct_gradients(self, loss: Tensor) -> dict[Tensor, Tensor]:
        """The ``"mean"`` and ``"clipped-mean"`` groups' gradients (the graph is kept for the block gradients)."""
        mean = self._params_of(("mean",))
        grads = _grads(loss.mean(), mean) if mean else {}
        for group, name in zip(self.optimizer.param_groups, self._assignment):
            if name == "clipped-mean":
                grads.update(self._clipped_mean(loss, group["params"]))
        if grads and not self._all_finite(grads):
            raise ValueError(
                "the 'mean' or 'clipped-mean' gradient holds NaN/Inf; nothing was changed. Fix the loss (these "
                "estimators have no blocks to leave out)"
            )
        return grads

    def _clipped_mean(self, loss: Tensor, params: list[Tensor]) -> dict[Tensor, Tensor]:
        """``"clipped-mean"`` of one group: its per-sample norms from one backward, then the weighted backward of
        ``sum_n w_n l_n / N`` (:func:`~robustgrad.gmom.estimators.clip_weights`)."""
        sq_norms = self._sample_engine.per_sample_sq_norms(loss, retain_graph=True)
        ids = {id(p) for p in params}
        reached = [norms for p, norms in sq_norms.items() if id(p) in ids]
        if not reached:
            return {}
        weights = estimators.clip_weights(torch.stack(reached).sum(0).sqrt(), self.clip_factor)
        return _grads((loss * (weights.to(loss.dtype) / loss.shape[0])).sum(), params)

    def _block_gradients(self, loss: Tensor) -> None:
        """Alg. 1, lines 1–2: the block gradients of the block estimators' parameters, pending for :meth:`step`."""
        groups = SampleGroups(loss.shape[0], self.num_blocks)
        self._build_inner()
        only_gmom = all(name == "gmom" for name in self._assignment if name in BLOCK_ESTIMATORS)
        if self._pending is None and only_gmom and (scales := self._rescales()) is not None:
            # a pure rescale per block (identity, plain SGD): the median needs only the blocks' Gram matrix
            grams = self._engine.group_grams(loss, groups)  # block gradients checked in step()
            self._pending, self._pending_scales = grams, scales
            block_scales = [s for s, name in zip(scales, self._assignment) if name == "gmom"]
            one_median = self.scope == "all" or (self.scope == "group" and len(block_scales) == 1)
            compiled = grams.packed is not None and one_median and len(set(block_scales)) == 1
            self._compiled = block_scales[0] if compiled else None
            return
        grads = self._engine.group_gradients(loss, groups)
        if self.on_nonfinite == "raise" and not self._all_finite(grads):
            self._raise_nonfinite(self._finite_blocks(grads))
        self._compiled = None
        if isinstance(self._pending, GroupGrams):
            self._pending = self._pending.dense()
        if self._pending is None:
            self._pending = grads
        else:
            for p, g in grads.items():
                self._pending[p] = self._pending[p] + g if p in self._pending.keys() else g

    @staticmethod
    def _raise_nonfinite(finite: Tensor) -> None:
        bad = torch.nonzero(~finite).flatten().tolist()
        if bad:
            raise ValueError(
                f"block gradients of blocks {bad} hold NaN/Inf; nothing was changed. Fix the loss, "
                f"or pass on_nonfinite='skip' to leave such blocks out of the aggregation"
            )

    def _check_loss(self, loss: Tensor) -> Tensor:
        blocks = self._engine is not None
        why = f"one per block (num_blocks={self.num_blocks}): use a larger batch or fewer blocks"
        loss = check_per_sample_loss(loss, min_samples=self.num_blocks if blocks else 1, why=why)
        if (self.on_nonfinite == "raise" or not blocks) and not self._finite(loss):
            where = torch.nonzero(~torch.isfinite(loss)).flatten()[:10].tolist()
            fix = ", or pass on_nonfinite='skip' to leave the affected blocks out" if blocks else ""
            raise ValueError(
                f"per_sample_loss holds NaN/Inf (first indices {where}); nothing was changed. Fix the loss{fix}"
            )
        return loss

    @staticmethod
    def _finite(loss: Tensor) -> bool:
        """No NaN/Inf in the loss: its sum first (one cheap op), element by element only if that overflows or is NaN."""
        return math.isfinite(loss.detach().sum().item()) or bool(torch.isfinite(loss).all())

    @staticmethod
    def _all_finite(tensors: dict[Tensor, Tensor]) -> bool:
        """One cheap check: NaN/Inf anywhere make the total non-finite (an overflow only costs the detailed check)."""
        return bool(torch.isfinite(torch.stack([t.sum() for t in tensors.values()]).sum()))

    @staticmethod
    def _finite_blocks(grads: dict[Tensor, Tensor]) -> Tensor:
        """``[b]`` bool: blocks whose gradient is finite in every parameter."""
        return torch.stack([torch.isfinite(g.flatten(1)).all(1) for g in grads.values()]).all(0)

    # ------------------------------------------------------------------------------------------
    # step: inner updates -> geometric median -> write p.grad -> outer step
    # ------------------------------------------------------------------------------------------

    @hooked_step
    def step(self, closure: Optional[Callable[[], Tensor]] = None) -> Optional[Tensor]:  # type: ignore[override]
        """One step: inner updates -> aggregation -> write p.grad -> outer step (Alg. 1, lines 3–5, for ``"gmom"``).

        Args:
            closure: optional callable returning the per-sample loss ``[N]``; it is passed to
                :meth:`backward` first.

        Returns:
            The closure's per-sample loss, or ``None``.
        """
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
            self.backward(loss)
        if self._pending is None and self._pending_direct is None:
            raise RuntimeError(
                "step() needs the gradients of a per-sample loss: call opt.backward(per_sample_loss) after "
                "zero_grad() and before step() (or pass a closure that returns the per-sample loss)"
            )
        pending, self._pending = self._pending, None
        direct, self._pending_direct = self._pending_direct, None
        self.last_step = None
        with torch.no_grad():
            estimates = self._aggregate(pending) if pending is not None else {}
            self._write_grads({**estimates, **(direct or {})})
        self.optimizer.step()
        return loss

    def _aggregate(self, pending: Union[dict[Tensor, Tensor], GroupGrams]) -> dict[Tensor, Tensor]:
        """The block estimators' estimates from the pending block gradients, by the route :meth:`backward` chose."""
        estimates = self._compiled_median(pending, self._compiled) if self._compiled is not None else None
        if estimates is None and isinstance(pending, GroupGrams):
            return self._gram_medians(pending)
        if estimates is None:
            keep = self._kept_blocks(pending)
            directions = self._inner_updates(pending, keep)
            estimates = self._block_estimates(directions, keep)
        return estimates

    def _kept_blocks(self, grads: dict[Tensor, Tensor]) -> Optional[Tensor]:
        """Indices of the blocks entering the median; ``None`` means all (the common case)."""
        if self.on_nonfinite == "raise" or self._all_finite(grads):
            return None
        finite = self._finite_blocks(grads)
        if bool(finite.all()):
            return None
        if not bool(finite.any()):
            raise ValueError("every block gradient holds NaN/Inf; nothing was changed")
        return torch.nonzero(finite).flatten()

    def _stand_in(self, p: Tensor, block: int) -> Tensor:
        """Zero-valued stand-in of ``p`` for block ``block``'s inner optimizer."""
        stand_ins = self._stand_ins.setdefault(p, [])
        while len(stand_ins) <= block:
            stand_ins.append(torch.zeros_like(p, memory_format=torch.preserve_format))
        return stand_ins[block]

    def _build_inner(self) -> None:
        if self.inner is None or self._inner_optimizers:
            return
        for i in range(self.num_blocks):
            groups = [{"params": [self._stand_in(p, i) for p in g["params"]]} for g in self.optimizer.param_groups]
            inner = self.inner(groups)
            if not isinstance(inner, Optimizer):
                raise TypeError(f"inner must build a torch.optim.Optimizer, got {type(inner).__name__}")
            self._inner_optimizers.append(inner)

    def _rescales(self) -> Optional[list[float]]:
        """Per-group factor if each block's inner step is a pure rescale (identity, or momentum-free,
        decay-free SGD); ``None`` for stateful inner optimizers."""
        if self.inner is None:
            return [1.0] * len(self.optimizer.param_groups)
        lrs = None
        for inner in self._inner_optimizers:
            if type(inner) is not torch.optim.SGD:
                return None
            for g in inner.param_groups:
                if g["momentum"] != 0 or g["weight_decay"] != 0 or g["maximize"]:
                    return None
            current = [float(g["lr"]) for g in inner.param_groups]
            if lrs is not None and current != lrs:
                return None
            lrs = current
        return lrs

    def _inner_updates(self, grads: dict[Tensor, Tensor], keep: Optional[Tensor]) -> dict[Tensor, Tensor]:
        """Alg. 1 line 3: block ``i``'s direction is ``O_B^(i)``'s update of its gradient."""
        lrs = self._rescales()
        if lrs is not None:  # geometric median commutes with this rescaling
            return {
                p: g if lr == 1.0 else g * lr
                for lr, group in zip(lrs, self.optimizer.param_groups)
                for p in group["params"]
                if (g := grads.get(p)) is not None
            }
        blocks = range(self.num_blocks) if keep is None else keep.tolist()
        directions = {p: torch.zeros_like(g) for p, g in grads.items()}
        for i in blocks:
            for p, g in grads.items():
                s = self._stand_in(p, i)
                s.zero_()
                s.grad = g[i]
            for p in self._params():
                if p not in grads.keys():
                    self._stand_in(p, i).grad = None
            self._inner_optimizers[i].step()
            for p in grads:
                directions[p][i] = self._stand_in(p, i).neg()
        return directions

    def _scope_units(self, present: Iterable[Tensor]) -> list[list[Tensor]]:
        """The ``"gmom"`` groups' parameters in ``present``, one list per geometric median (``scope``)."""
        present = set(id(p) for p in present)
        groups = [[p for p in g["params"] if id(p) in present]
                  for g, name in zip(self.optimizer.param_groups, self._assignment) if name == "gmom"]
        if self.scope == "all":
            units = [[p for g in groups for p in g]]
        elif self.scope == "tensor":
            units = [[p] for g in groups for p in g]
        else:
            units = groups
        return [u for u in units if u]

    def _block_estimates(self, directions: dict[Tensor, Tensor], keep: Optional[Tensor]) -> dict[Tensor, Tensor]:
        """Alg. 1 line 5 and its coordinate-wise counterparts: each parameter's estimate from its ``b`` directions
        (the coordinate-wise estimators parameter by parameter: they act on each coordinate alone)."""
        estimates = self._geometric_medians(directions, keep)
        kept = self.num_blocks if keep is None else len(keep)
        for group, name in zip(self.optimizer.param_groups, self._assignment):
            if name not in ("coordinate-median", "trimmed-mean"):
                continue
            if name == "trimmed-mean" and 2 * self.trim >= kept:
                raise ValueError(
                    f"only {kept} finite block gradients are left, too few for trim={self.trim}; nothing was changed"
                )
            for p in group["params"]:
                if p in directions.keys():
                    blocks = directions[p] if keep is None else directions[p][keep]
                    estimates[p] = (estimators.coordinate_median(blocks) if name == "coordinate-median"
                                    else estimators.trimmed_mean(blocks, self.trim))
        return estimates

    def _geometric_medians(self, directions: dict[Tensor, Tensor], keep: Optional[Tensor]) -> dict[Tensor, Tensor]:
        """Alg. 1 line 5: Weiszfeld over the ``b`` directions, one median per scope unit."""
        medians: dict[Tensor, Tensor] = {}
        infos: list[GMOMStepInfo] = []
        for unit in self._scope_units(directions.keys()):
            points = torch.cat([directions[p].flatten(1) for p in unit], dim=1)
            if keep is not None:
                points = points[keep]
            median, info = geometric_median(points, max_iter=self.max_iter, **self._tol(), return_info=True)
            if self.diagnostics:
                infos.append(self._info(points, median, info, keep))
            for p, flat in zip(unit, median.split([p.numel() for p in unit])):
                medians[p] = flat.view_as(p)
        self.last_step = infos if self.diagnostics else None
        return medians

    def _gram_medians(self, grams: GroupGrams) -> dict[Tensor, Tensor]:
        """Alg. 1 lines 3–5 for rescaling inner steps: Weiszfeld on the blocks' Gram matrix, then only
        the median's combination of the block gradients is formed."""
        group_scales = self._pending_scales
        scale_of = {id(p): lr for lr, g in zip(group_scales, self.optimizer.param_groups) for p in g["params"]}
        units = self._scope_units(grams.params)
        scales = {p: scale_of[id(p)] for p in grams.params}
        unit_grams = [grams.gram(unit, scales).cpu().numpy() for unit in units]  # read on the host by the median
        keep = None
        if not math.isfinite(sum(float(k.trace()) for k in unit_grams)):  # NaN/Inf in a block shows on the diagonal
            finite = np.logical_and.reduce([np.isfinite(k.diagonal()) for k in unit_grams])
            if self.on_nonfinite == "raise":
                self._raise_nonfinite(torch.from_numpy(finite))
            if not finite.any():
                raise ValueError("every block gradient holds NaN/Inf; nothing was changed")
            keep = torch.from_numpy(np.flatnonzero(finite))
        coefficients: dict[Tensor, Tensor] = {}
        infos: list[GMOMStepInfo] = []
        for unit, gram in zip(units, unit_grams):
            kept = gram if keep is None else gram[np.ix_(keep.numpy(), keep.numpy())]
            info = geometric_median_weights(kept, max_iter=self.max_iter, **self._tol())
            lam = info.weights if keep is None else torch.zeros(self.num_blocks, dtype=torch.float64).index_copy(0, keep, info.weights)
            scaled = {scale: lam if scale == 1.0 else lam * scale for scale in {scale_of[id(p)] for p in unit}}
            coefficients.update({p: scaled[scale_of[id(p)]] for p in unit})
            if self.diagnostics:
                infos.append(self._gram_info(torch.from_numpy(kept), info, keep, "gram"))
        self.last_step = infos if self.diagnostics else None
        return grams.combine(coefficients)

    def _compiled_median(self, grams: GroupGrams, scale: float) -> Optional[dict[Tensor, Tensor]]:
        """Alg. 1 lines 2–5 for Linear layers and broadcasts on the CPU, one median of every parameter: block
        gradients, Gram matrix, Weiszfeld and the combination in one compiled call (:mod:`robustgrad._kernels`).
        None, with nothing changed, if a block gradient holds NaN/Inf (the Gram path then deals with it)."""
        factors, groups = grams.packed, grams.groups
        shape, dtype = (groups.num_groups, factors.width), factors.deltas.dtype
        if self._blocks is None or self._blocks.shape != shape or self._blocks.dtype != dtype:
            self._blocks = np.empty(shape, dtype)  # reused from step to step: never seen outside
        out = np.empty(factors.width, dtype)
        tol = DEFAULT_TOL if self.tol is None else float(self.tol)
        lam, iterations, converged, point, gram = block_median(
            factors.acts, factors.deltas, factors.layers, groups.bounds(), _uniform(groups.num_groups), self.max_iter,
            tol, DEFAULT_EPS, self._blocks, out,
        )
        if point == NOT_FINITE:
            return None
        if scale != 1.0:  # the median commutes with the inner step's rescaling
            out *= scale
        self.last_step = None
        if self.diagnostics:
            info = GeometricMedianInfo(torch.from_numpy(lam), iterations, converged)
            self.last_step = [self._gram_info(torch.from_numpy(gram * scale**2), info, None, "compiled")]
        return factors.split(out)

    def _gram_info(self, gram: Tensor, info: Any, keep: Optional[Tensor], path: Path) -> GMOMStepInfo:
        lam = info.weights.to(gram.device)
        offset = torch.full_like(lam, 1.0 / len(lam)) - lam  # mean minus median, as weights of the blocks
        distance = (offset @ gram @ offset).clamp_min(0).sqrt()
        norms, weights = gram.diagonal().clamp_min(0).sqrt(), lam
        if keep is not None:
            norms = torch.full((self.num_blocks,), float("nan"), dtype=gram.dtype, device=gram.device).index_copy(0, keep, norms)
            weights = torch.zeros(self.num_blocks, dtype=gram.dtype, device=gram.device).index_copy(0, keep, weights)
        return GMOMStepInfo(norms, weights, int(info.iterations), bool(info.converged), distance, path)

    def _tol(self) -> dict[str, float]:
        return {} if self.tol is None else {"tol": self.tol}

    def _info(self, points: Tensor, median: Tensor, info: Any, keep: Optional[Tensor]) -> GMOMStepInfo:
        norms = points.norm(dim=1)
        weights = info.weights.to(points.dtype)
        if keep is not None:
            full_norms = points.new_full((self.num_blocks,), float("nan"))
            full_weights = points.new_zeros(self.num_blocks)
            norms, weights = full_norms.index_copy(0, keep, norms), full_weights.index_copy(0, keep, weights)
        return GMOMStepInfo(
            block_grad_norms=norms,
            weights=weights,
            iterations=int(info.iterations),
            converged=bool(info.converged),
            mean_median_distance=(points.mean(0) - median).norm(),
            path="dense",
        )

    def _write_grads(self, estimates: dict[Tensor, Tensor]) -> None:
        """The estimates into ``p.grad``, added to what it holds (as ``Tensor.backward`` accumulates)."""
        for p, estimate in estimates.items():
            estimate = estimate if estimate.dtype == p.dtype else estimate.to(p.dtype)
            if p.grad is None:
                p.grad = estimate
            else:
                p.grad.add_(estimate)

    # ------------------------------------------------------------------------------------------
    # Checkpoints and copies
    # ------------------------------------------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        """Everything but the engines (hooks and weak references: rebuilt by ``__setstate__``); for
        ``copy.deepcopy`` and ``pickle``."""
        if self._pending is not None or self._pending_direct is not None:
            raise RuntimeError(
                f"cannot copy or pickle a {type(self).__name__} between backward() and step(): its pending "
                f"gradients are not copied. Call step() (or zero_grad()) first"
            )
        state = self.__dict__.copy()
        for name in ("_engine", "_sample_engine", "_assignment"):
            del state[name]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._assignment, self._engine, self._sample_engine = (), None, None
        self._open_engines()

    def state_dict(self) -> dict[str, Any]:  # type: ignore[override]
        """``{"outer": wrapped state_dict, "inner": [inner state_dict per block], "num_blocks": b}``."""
        return {
            "outer": self.optimizer.state_dict(),
            "inner": [inner.state_dict() for inner in self._inner_optimizers],
            "num_blocks": self.num_blocks,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:  # type: ignore[override]
        """Restore the outer and every inner optimizer from :meth:`state_dict`'s output."""
        if not isinstance(state_dict, dict) or not {"outer", "inner", "num_blocks"} <= state_dict.keys():
            raise ValueError(
                f"not a {type(self).__name__} state_dict (expected keys 'outer', 'inner', 'num_blocks'); to load a "
                "plain optimizer's state use opt.optimizer.load_state_dict(...)"
            )
        if state_dict["num_blocks"] != self.num_blocks:
            raise ValueError(
                f"state_dict was saved with num_blocks={state_dict['num_blocks']}, this optimizer has "
                f"num_blocks={self.num_blocks}"
            )
        inner_states = state_dict["inner"]
        if inner_states:
            if self.inner is None:
                raise ValueError("state_dict holds inner optimizer state but this optimizer has inner=None")
            self._build_inner()
            if len(inner_states) != len(self._inner_optimizers):
                raise ValueError(f"state_dict holds {len(inner_states)} inner states, expected {self.num_blocks}")
        self.optimizer.load_state_dict(state_dict["outer"])
        for inner, inner_state in zip(self._inner_optimizers, inner_states):
            inner.load_state_dict(inner_state)


def _grads(loss: Tensor, params: list[Tensor]) -> dict[Tensor, Tensor]:
    """``{p: d loss / d p}`` for the trainable ``params`` that ``loss`` reaches (the graph is kept)."""
    params = [p for p in params if p.requires_grad]
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True) if params else ()
    return {p: g for p, g in zip(params, grads) if g is not None}


class GMOMOptimizer(RobustOptimizer):
    r"""Block-GMOM around any optimizer (Garg et al. 2021, Sec. 5, Alg. 1): :class:`RobustOptimizer` with
    ``estimator="gmom"`` (a group's own ``"estimator"`` key still overrides it), the same numbers.

    Each step splits the per-sample loss of a batch into ``b`` contiguous blocks and, per block
    :math:`B_i`, takes the gradient of the block-mean loss through that block's own inner optimizer
    :math:`\mathcal{O}_B^{(i)}`; the geometric median of the ``b`` results (Weiszfeld, App. C) is
    the gradient handed to the wrapped optimizer :math:`\mathcal{O}_G`:

    .. math::
        \hat\mu_i = \mathcal{O}_B^{(i)}\Big(\tfrac{1}{|B_i|}\sum_{x_j \in B_i} \nabla_\theta \ell(f_\theta, x_j)\Big),
        \qquad \theta \leftarrow \mathcal{O}_G\big(\mathrm{Weiszfeld}(\hat\mu_1, \dots, \hat\mu_b)\big).

    Args: those of :class:`RobustOptimizer`, without ``estimator``, ``trim`` and ``clip_factor``.

    Example:
        >>> import functools
        >>> model = torch.nn.Linear(4, 1)
        >>> opt = GMOMOptimizer(torch.optim.Adam(model.parameters(), lr=1e-2), num_blocks=4,
        ...                     inner=functools.partial(torch.optim.SGD, lr=1.0))
        >>> x, y = torch.randn(32, 4), torch.randn(32, 1)
        >>> opt.zero_grad()
        >>> opt.backward((model(x) - y).pow(2).squeeze(1))
        >>> opt.step()
    """

    def __init__(
        self,
        optimizer: Optimizer,
        *,
        num_blocks: int = 8,
        inner: Optional[Union[type[Optimizer], InnerFactory]] = None,
        max_iter: int = 100,
        tol: Optional[float] = None,
        scope: Scope = "group",
        on_nonfinite: Literal["raise", "skip"] = "raise",
        exact: bool = False,
        diagnostics: bool = False,
        modules: Optional[Union[nn.Module, Iterable[nn.Module]]] = None,
    ) -> None:
        super().__init__(optimizer, estimator="gmom", num_blocks=num_blocks, inner=inner, max_iter=max_iter, tol=tol,
                         scope=scope, on_nonfinite=on_nonfinite, exact=exact, diagnostics=diagnostics, modules=modules)
