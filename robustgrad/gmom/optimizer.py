"""RobustOptimizer: robust estimators of the minibatch gradient (Block-GMOM, Sec. 5, Alg. 1, and others) as a
wrapper of any torch optimizer; GMOMOptimizer is its Block-GMOM preset."""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Any, Callable, Iterable, Literal, Optional, Union, cast

import numpy as np
import torch
from torch import Tensor, nn
from torch.optim import Optimizer

from robustgrad._compat import hooked_step
from robustgrad.gmom import routes
from robustgrad.gmom.estimators import (
    BLOCK,
    DEFAULT_CLIP_FACTOR,
    GMOM,
    MEAN,
    OPTIONS,
    PER_SAMPLE,
    Spec,
    check_estimator,
)
from robustgrad.gmom.inner import InnerFactory, InnerOptimizers
from robustgrad.gmom.routes import GMOMStepInfo, Pending
from robustgrad.grad_sample import GroupGradients, GroupGrams, SampleGroups, check_per_sample_loss

__all__ = ["GMOMOptimizer", "GMOMStepInfo", "RobustOptimizer"]

Scope = Literal["group", "all", "tensor"]
_SCOPES = ("group", "all", "tensor")
_ON_NONFINITE = ("raise", "skip")


class RobustOptimizer(Optimizer):
    r"""A robust estimator of the minibatch gradient around any optimizer (Garg et al. 2021, Sec. 5).

    Each step turns a per-sample loss `[N]` into one gradient per parameter group, by that group's estimator (the table
    [`ESTIMATORS`][robustgrad.gmom.estimators.ESTIMATORS]): the group's own `"estimator"` key, as `lr` is read from a
    group in torch, else `estimator`; likewise each of the estimator's options (`trim`, `clip_factor`, `max_iter`,
    `tol`, `huber_k`): the group's own key, else the wrapper's keyword argument. Both are read at every step, so a
    scheduler or a hand edit of `param_groups` changes them. Then the wrapped optimizer $\mathcal{O}_G$ steps on it.

    - `"mean"`: the minibatch mean $\frac1N\sum_n \nabla\ell_n$ (the reference).
    - The block estimators split the `N` samples into `b` contiguous blocks like `torch.tensor_split`
        (the first `N % b` blocks hold one sample more), take the gradient of each block-mean loss through that
        block's own inner optimizer $\mathcal{O}_B^{(i)}$, and aggregate the `b` results:

        $$
        \hat\mu_i = \mathcal{O}_B^{(i)}\Big(\tfrac{1}{|B_i|}\sum_{x_j \in B_i} \nabla_\theta \ell(f_\theta, x_j)\Big),
        \qquad \theta \leftarrow \mathcal{O}_G\big(\mathrm{agg}(\hat\mu_1, \dots, \hat\mu_b)\big)
        $$

        with agg the geometric median (`"gmom"`, Block-GMOM, Alg. 1; Weiszfeld, App. C), the coordinate-wise
        median (`"coordinate-median"`; even `b`: the mean of the two middle values), the coordinate-wise mean
        after dropping the `trim` smallest and largest (`"trimmed-mean"`) or the coordinate-wise Huber
        M-estimate (`"huber"`, bound `huber_k` robust scales).
    - `"clipped-mean"`: $\frac1N\sum_n g_n\min(1, c/\lVert g_n\rVert)$, $\lVert g_n\rVert$ the norm of sample `n`'s
      gradient over the group's parameters and `c = clip_factor` times the median of the `N` norms: the norms from one
      backward (`GroupGradients.per_sample_sq_norms`), the clipped mean from a second, weighted one.

    `backward(per_sample_loss)` computes these gradients (the block gradients from one forward graph and one
    backward, see `robustgrad.grad_sample`); `step()` runs **inner updates** -> **aggregation** -> **write
    p.grad** -> **outer step**.

    The wrapper is a genuine `torch.optim.Optimizer`: `param_groups`, `state` and `defaults` are the wrapped optimizer's
    own objects, so lr schedulers and step hooks work on it.

    Inner optimizers see zero-valued stand-ins for the parameters, so their update (minus sign removed) is the block's
    direction and the model is never touched by them; weight decay in an inner optimizer therefore has no effect.
    Identity and plain SGD (no momentum, no weight decay) only rescale, and every block estimator commutes with a
    positive rescaling: then no inner step runs. For `"gmom"` the median iteration then runs on the blocks' `b x b` Gram
    matrix, which one backward gives layer by layer (from per-sample factors for wide layers, whose block gradients are
    never formed), and only the median's combination of the blocks is built (`group_grams`). On the CPU, when the loss
    reaches only Linear layers and broadcast parameters (an MLP policy and its log-std) and one median covers them all,
    block gradients, Gram matrix, median and combination run in one compiled call (`robustgrad._kernels`; numba compiles
    it once per installation, ~20 s, then loads it in ~1 s).

    **The inner lr is Adam's ε in disguise.** With `inner=SGD(lr=k)` every block direction is `k` times the block mean,
    so the estimate is `k` times the estimate at `lr=1`. Adam ignores the scale of its gradient except through ε,
    exactly: $\mathrm{Adam}(k g, \varepsilon) = \mathrm{Adam}(g, \varepsilon / k)$. An inner `SGD(lr=k)` under
    `Adam(eps=ε)` therefore takes the steps of an inner `SGD(lr=1)` under `Adam(eps=ε / k)`: at `k = 8e-5` (the paper's
    model lr) and torch's `ε = 1e-5`, ε acts as 0.125 on the raw gradient and damps every coordinate whose gradient's
    RMS is below it. The paper (Sec. 5) gives no lr for its block SGD; docs/RESULTS.md, "Which Robust-PPO-NoClip the
    paper ran", runs both readings and the control with that ε on the plain mean.

    Gradients accumulate as with `Tensor.backward`: `step()` *adds* the estimate to whatever `p.grad` holds (an L2 term
    or an auxiliary loss backpropagated before or after `backward`), so call `zero_grad()` before each `backward` as
    usual. `state_dict()` holds `{"outer": ..., "inner": [per block], "num_blocks": b}`; `copy.deepcopy` and `pickle`
    work as for the wrapped optimizer (between `backward` and `step` they raise: the pending gradients are not copied).

    Args:
        optimizer: the outer optimizer $\mathcal{O}_G$, already built on the parameters; a group's
            `"estimator"` key overrides `estimator` for that group.
        estimator: a name of [`ESTIMATORS`][robustgrad.gmom.estimators.ESTIMATORS].
        num_blocks: `b`, the number of blocks of the block estimators (paper: 8).
        inner: class or factory of the per-block optimizer $\mathcal{O}_B$ (called with a list of parameter-group
            dicts), e.g. `functools.partial(torch.optim.SGD, lr=1.0)`; `None` is the identity.
        max_iter: geometric-median iterations at most (paper: 100 Weiszfeld iterations).
        tol: the median iteration stops when a step is below `tol` relative to the iterate;
            `None` keeps [`geometric_median`][robustgrad.median.geometric_median]'s default.
        trim: `"trimmed-mean"`: block means dropped at each end (`0 <= trim < num_blocks / 2`).
        clip_factor: `"clipped-mean"`: the clip norm as a multiple of the median per-sample norm (> 0).
        **options: the other estimators' options of [`OPTIONS`][robustgrad.gmom.estimators.OPTIONS] (`huber_k`).
        scope: `"gmom"`: one geometric median per parameter `"group"` (default; the paper's actor and
            critic as two groups or two wrappers), over `"all"` its groups' parameters, or per `"tensor"`.
        on_nonfinite: `"raise"` (default) stops before any parameter changes when the loss or a
            gradient holds NaN/Inf; `"skip"` drops such blocks from a block estimator (and their
            inner optimizers do not step), raising only when every block is bad (or, for the coordinate-wise
            estimators, when too few are left); `"mean"` and `"clipped-mean"` raise in either mode.
        exact: compute block gradients and per-sample norms with batched autograd only (for models that mix samples).
        diagnostics: record [`GMOMStepInfo`][robustgrad.gmom.routes.GMOMStepInfo] of every geometric median in
            `last_step` after `step()`.
        modules: the model (or models) whose parameters the optimizer holds. Given, only their layers
            are watched in forwards; by default one global module forward hook watches every module
            call in the process (also in no-grad rollouts, where it costs ~2 µs per call).

    Examples:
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
        estimator: str = GMOM,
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
        **options: Any,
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
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise TypeError(f"unknown estimator options {unknown}; the estimators' options are {sorted(OPTIONS)}")
        given = {"max_iter": max_iter, "tol": tol, "trim": trim, "clip_factor": clip_factor, **options}
        for name, value in given.items():  # the defaults are checked where they are used (trim needs the blocks)
            if value is not OPTIONS[name].default and value != OPTIONS[name].default:
                OPTIONS[name].check(value, num_blocks)
        if scope not in _SCOPES:
            raise ValueError(f"scope must be one of {_SCOPES}, got {scope!r}")
        if on_nonfinite not in _ON_NONFINITE:
            raise ValueError(f"on_nonfinite must be one of {_ON_NONFINITE}, got {on_nonfinite!r}")
        self.optimizer = optimizer
        self.estimator = check_estimator(estimator).name
        self.num_blocks = num_blocks
        self.inner = inner
        self.estimator_options: dict[str, Any] = {**{k: o.default for k, o in OPTIONS.items()}, **given}
        """Every estimator option's default for the groups (a group's own key overrides it)."""
        self.scope = scope
        self.on_nonfinite = on_nonfinite
        self.diagnostics = diagnostics
        self.last_step: Optional[list[GMOMStepInfo]] = None
        self._inner = InnerOptimizers(inner, num_blocks)
        self._pending: Optional[Pending] = None  # the block estimators' block gradients and their route
        self._pending_direct: Optional[dict[Tensor, Tensor]] = None  # the mean and per-sample groups' gradients
        self._workspace: Optional[np.ndarray] = None  # the compiled route's block gradients, reused step to step
        self._exact = exact
        self._modules = modules
        self._assignment: tuple[Spec, ...] = ()
        self._engine: Optional[GroupGradients] = None  # the block estimators' parameters
        self._sample_engine: Optional[GroupGradients] = None  # the clipped-mean groups' parameters
        self._open_engines()
        self._wrapping = True  # torch's own set-up below must not touch the wrapped optimizer
        super().__init__(optimizer.param_groups, optimizer.defaults)
        self._wrapping = False

    # The wrapped optimizer's objects, aliased (schedulers read and write them through the wrapper).
    @property
    def param_groups(self) -> list[dict[str, Any]]:
        return self.optimizer.param_groups

    @param_groups.setter
    def param_groups(self, value: list[dict[str, Any]]) -> None:
        if not self._wrapping:
            self.optimizer.param_groups = value

    @property
    def state(self) -> defaultdict[Tensor, Any]:
        return self.optimizer.state

    @state.setter
    def state(self, value: defaultdict[Tensor, Any]) -> None:
        if not self._wrapping:
            self.optimizer.state = value

    @property
    def defaults(self) -> dict[str, Any]:
        return self.optimizer.defaults

    @defaults.setter
    def defaults(self, value: dict[str, Any]) -> None:
        if not self._wrapping:
            self.optimizer.defaults = value

    max_iter = property(lambda self: self.estimator_options["max_iter"], doc="The groups' default `max_iter`.")
    tol = property(lambda self: self.estimator_options["tol"], doc="The groups' default `tol`.")
    trim = property(lambda self: self.estimator_options["trim"], doc="The groups' default `trim`.")
    clip_factor = property(lambda self: self.estimator_options["clip_factor"], doc="The groups' default `clip_factor`.")

    def __repr__(self) -> str:
        inner = getattr(self.inner, "__name__", repr(self.inner))
        return (
            f"{type(self).__name__}(estimator={self.estimator!r}, num_blocks={self.num_blocks}, inner={inner}, "
            f"max_iter={self.max_iter}, scope={self.scope!r}, optimizer={self.optimizer!r})"
        )

    def _estimators(self) -> tuple[Spec, ...]:
        """Each parameter group's estimator: its own `"estimator"` key, else the default (checked, with its options)."""
        specs = tuple(
            check_estimator(group.get("estimator", self.estimator), f"param group {i}'s 'estimator'")
            for i, group in enumerate(self.optimizer.param_groups)
        )
        for i, (group, spec) in enumerate(zip(self.optimizer.param_groups, specs)):
            try:
                self._options(group, spec)
            except ValueError as exc:
                raise ValueError(f"param group {i} ({spec.name}): {exc}") from None
        return specs

    def _options(self, group: dict[str, Any], spec: Spec) -> dict[str, Any]:
        """`spec`'s options for `group`: the group's own keys, else the wrapper's defaults (checked)."""
        return {
            name: option.check(group.get(name, self.estimator_options[name]), self.num_blocks)
            for name, option in spec.options.items()
        }

    def _params_of(self, kind: str) -> list[Tensor]:
        """The parameters of the groups whose estimator is of `kind`."""
        groups = zip(self.optimizer.param_groups, self._assignment)
        return [p for g, spec in groups if spec.kind == kind for p in g["params"]]

    def _open_engines(self) -> None:
        """The engines of the groups' estimators, (re)built when that assignment changes: one over the block
        estimators' parameters (block gradients), one over the per-sample estimators' (per-sample norms)."""
        assignment = self._estimators()
        if assignment == self._assignment:
            return
        for engine in (self._engine, self._sample_engine):
            if engine is not None:
                engine.close()
        self._assignment = assignment
        block, clipped = self._params_of(BLOCK), self._params_of(PER_SAMPLE)
        options: dict[str, Any] = dict(exact=self._exact, modules=self._modules)
        self._engine = GroupGradients(block, **options) if block else None
        self._sample_engine = GroupGradients(clipped, **options) if clipped else None

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Add a parameter group to the wrapped optimizer (and to every inner optimizer)."""
        if self._wrapping:
            return
        self.optimizer.add_param_group(param_group)
        new = self.optimizer.param_groups[-1]["params"]
        self._open_engines()
        self._inner.add_group(new)

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Clear the wrapped optimizer's gradients and any gradients not yet used by `step`."""
        self.optimizer.zero_grad(set_to_none=set_to_none)
        self._pending = None
        self._pending_direct = None

    # -- Stage 1: block gradients, mean and clipped-mean gradients -----------------------------------------------------

    def backward(self, per_sample_loss: Tensor) -> None:
        """The gradients of a per-sample loss `[N]` that [`step`][robustgrad.gmom.optimizer.RobustOptimizer.step]
        aggregates; accumulates like `Tensor.backward`.

        `"mean"` and `"clipped-mean"` groups get their gradients here; the block estimators their block gradients
        (Alg. 1, lines 1–2). With `"gmom"` alone and a rescaling inner step (identity, plain SGD) the block gradients
        are kept in factored form (`group_grams`) and checked for NaN/Inf by
        [`step`][robustgrad.gmom.optimizer.RobustOptimizer.step], before any parameter changes; otherwise they are
        formed and checked here.

        Raises:
            TypeError: if the loss is not a tensor.
            ValueError: if it is not 1-D, has fewer than `num_blocks` samples (with a block estimator), is not
                attached to the parameters, or (with `on_nonfinite="raise"`, or for `"mean"` and
                `"clipped-mean"` groups) holds NaN/Inf or yields a non-finite gradient; if a group's
                estimator or `trim` is invalid. Nothing is changed when it raises.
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
        """The mean and per-sample estimators' gradients (the graph is kept for the block gradients)."""
        mean = self._params_of(MEAN)
        grads = _grads(loss.mean(), mean) if mean else {}
        for group, spec in zip(self.optimizer.param_groups, self._assignment):
            if spec.kind == PER_SAMPLE:
                grads.update(self._weighted_mean(loss, group, spec))
        if grads and not routes.all_finite(grads):
            names = sorted({spec.name for spec in self._assignment if spec.kind in (MEAN, PER_SAMPLE)})
            raise ValueError(
                f"the {' or '.join(map(repr, names))} gradient holds NaN/Inf; nothing was changed. Fix the loss "
                "(these estimators have no blocks to leave out)"
            )
        return grads

    def _weighted_mean(self, loss: Tensor, group: dict[str, Any], spec: Spec) -> dict[Tensor, Tensor]:
        """A per-sample estimator of one group from ONE backward (Opacus's ghost clipping): the per-sample norms
        over the group's parameters, the estimator's weights of them, then only the weighted sum
        `sum_n w_n g_n / N` from the factors that backward left (`GroupGradients.per_sample_sums`)."""
        engine = cast(GroupGradients, self._sample_engine)  # a per-sample group: _open_engines built it
        sums = engine.per_sample_sums(loss, retain_graph=True)
        ids = {id(p) for p in group["params"]}
        reached = [p for p in sums.sq_norms if id(p) in ids]
        if not reached:
            return {}
        norms = torch.stack([sums.sq_norms[p] for p in reached]).sum(0).sqrt()
        weights = cast(Callable[..., Tensor], spec.function)(norms, **self._options(group, spec)) / loss.shape[0]
        return sums.weighted(weights, reached)

    def _block_gradients(self, loss: Tensor) -> None:
        """Alg. 1, lines 1–2: the block gradients of the block estimators' parameters, pending for
        [`step`][robustgrad.gmom.optimizer.RobustOptimizer.step] with the route they take (`robustgrad.gmom.routes`)."""
        groups = SampleGroups(loss.shape[0], self.num_blocks)
        self._inner.build(self.optimizer.param_groups)
        only_median = all(spec.geometric for spec in self._assignment if spec.kind == BLOCK)
        scales = self._inner.rescales(len(self.optimizer.param_groups))
        engine = cast(GroupGradients, self._engine)  # a block group: _open_engines built it
        if self._pending is None and only_median and scales is not None:
            # a pure rescale per block (identity, plain SGD): the median needs only the blocks' Gram matrix
            grams = engine.group_grams(loss, groups)  # block gradients checked in step()
            gmom_scales = {s for s, spec in zip(scales, self._assignment) if spec.geometric}
            medians = sum(spec.geometric for spec in self._assignment)
            one_median = self.scope == "all" or (self.scope == "group" and medians == 1)
            compiled = grams.packed is not None and one_median and len(gmom_scales) == 1
            self._pending = Pending("compiled" if compiled else "gram", grams, scales)
            return
        grads = engine.group_gradients(loss, groups)
        if self.on_nonfinite == "raise" and not routes.all_finite(grads):
            routes.raise_nonfinite(routes.finite_blocks(grads))
        if self._pending is None:
            self._pending = Pending("dense", grads)
            return
        pending = self._pending.blocks
        merged = dict(pending) if isinstance(pending, dict) else pending.dense()
        for p, g in grads.items():
            merged[p] = merged[p] + g if p in merged.keys() else g
        self._pending = Pending("dense", merged)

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

    # -- step: inner updates -> geometric median -> write p.grad -> outer step -----------------------------------------

    @hooked_step
    def step(self, closure: Optional[Callable[[], Tensor]] = None) -> Optional[Tensor]:  # type: ignore[override]
        """One step: inner updates -> aggregation -> write p.grad -> outer step (Alg. 1, lines 3–5, for `"gmom"`).

        Args:
            closure: optional callable returning the per-sample loss `[N]`; it is passed to
                [`backward`][robustgrad.gmom.optimizer.RobustOptimizer.backward] first.

        Returns:
            The closure's per-sample loss, or `None`.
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

    def _aggregate(self, pending: Pending) -> dict[Tensor, Tensor]:
        """The block estimators' estimates: the route's function (`robustgrad.gmom.routes`) on the pending
        block gradients (the compiled route hands a block gradient with NaN/Inf to the gram route)."""
        settings = routes.Median(self.num_blocks, self.diagnostics)
        infos: list[GMOMStepInfo] = []
        estimates = None
        if pending.route == "compiled":
            grams = cast(GroupGrams, pending.blocks)  # the "compiled" and "gram" routes hold GroupGrams
            scale = next(s for s, spec in zip(pending.scales, self._assignment) if spec.geometric)
            ((_, options, _),) = self._units(grams.params)
            estimates, infos, self._workspace = routes.compiled(grams, scale, options, settings, self._workspace)
        if estimates is None and pending.route != "dense":
            grams = cast(GroupGrams, pending.blocks)
            groups = self.optimizer.param_groups
            scale_of = {id(p): s for s, g in zip(pending.scales, groups) for p in g["params"]}
            units = self._units(grams.params)
            estimates, infos = routes.gram(grams, units, scale_of, settings, self.on_nonfinite)
        elif estimates is None:
            blocks = cast("dict[Tensor, Tensor]", pending.blocks)  # the "dense" route: formed block gradients
            keep = routes.kept_blocks(blocks, self.on_nonfinite)
            directions = self._inner.directions(blocks, keep, self.optimizer.param_groups)
            estimates, infos = routes.dense(directions, self._units(directions.keys()), keep, settings)
        self.last_step = infos if self.diagnostics else None
        return estimates

    def _units(self, present: Iterable[Tensor]) -> list[routes.Unit]:
        """The block estimators' units among `present`, each with its estimator and options: the geometric
        median's groups' parameters, one unit per median (`scope`), then each coordinate-wise group."""
        ids = set(id(p) for p in present)
        groups = [
            (spec, self._options(g, spec), [p for p in g["params"] if id(p) in ids])
            for g, spec in zip(self.optimizer.param_groups, self._assignment)
            if spec.kind == BLOCK
        ]
        medians = [group for group in groups if group[0].geometric]
        if self.scope == "all" and medians:
            if any(options != medians[0][1] for _, options, _ in medians):
                raise ValueError(
                    f"scope='all' takes one geometric median over every group, but the groups' options differ "
                    f"({[options for _, options, _ in medians]}): give them the same max_iter and tol, or use "
                    f"scope='group'"
                )
            medians = [(medians[0][0], medians[0][1], [p for _, _, params in medians for p in params])]
        elif self.scope == "tensor":
            medians = [(spec, options, [p]) for spec, options, params in medians for p in params]
        units = medians + [group for group in groups if not group[0].geometric]
        return [unit for unit in units if unit[2]]

    def _write_grads(self, estimates: dict[Tensor, Tensor]) -> None:
        """The estimates into `p.grad`, added to what it holds (as `Tensor.backward` accumulates)."""
        for p, estimate in estimates.items():
            estimate = estimate if estimate.dtype == p.dtype else estimate.to(p.dtype)
            if p.grad is None:
                p.grad = estimate
            else:
                p.grad.add_(estimate)

    # -- Checkpoints and copies ----------------------------------------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        # everything but the engines (hooks and weak references: rebuilt by __setstate__), for deepcopy and pickle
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
        # a copy from before `estimator_options` holds its options as attributes; options added since: defaults
        given = {name: state.pop(name) for name in ("max_iter", "tol", "trim", "clip_factor") if name in state}
        options = {**{k: o.default for k, o in OPTIONS.items()}, **given, **state.get("estimator_options", {})}
        state["estimator_options"] = options
        self.__dict__.update(state)
        self._assignment, self._engine, self._sample_engine = (), None, None
        self._open_engines()

    def state_dict(self) -> dict[str, Any]:  # type: ignore[override]
        """`{"outer": wrapped state_dict, "inner": [inner state_dict per block], "num_blocks": b}`."""
        return {"outer": self.optimizer.state_dict(), "inner": self._inner.state_dicts(), "num_blocks": self.num_blocks}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:  # type: ignore[override]
        """Restore the outer and every inner optimizer from
        [`state_dict`][robustgrad.gmom.optimizer.RobustOptimizer.state_dict]'s output."""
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
        self._inner.check_states(state_dict["inner"], self.optimizer.param_groups)
        self.optimizer.load_state_dict(state_dict["outer"])
        self._inner.load_states(state_dict["inner"])


def _grads(loss: Tensor, params: list[Tensor]) -> dict[Tensor, Tensor]:
    """`{p: d loss / d p}` for the trainable `params` that `loss` reaches (the graph is kept)."""
    params = [p for p in params if p.requires_grad]
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True) if params else ()
    return {p: g for p, g in zip(params, grads) if g is not None}


class GMOMOptimizer(RobustOptimizer):
    r"""Block-GMOM around any optimizer (Garg et al. 2021, Sec. 5, Alg. 1):
    [`RobustOptimizer`][robustgrad.gmom.optimizer.RobustOptimizer] with `estimator="gmom"` (a group's own `"estimator"`
    key still overrides it), the same numbers.

    Each step splits the per-sample loss of a batch into `b` contiguous blocks and, per block $B_i$, takes the gradient
    of the block-mean loss through that block's own inner optimizer $\mathcal{O}_B^{(i)}$; the geometric median of the
    `b` results (Weiszfeld, App. C) is the gradient handed to the wrapped optimizer $\mathcal{O}_G$:

    $$
    \hat\mu_i = \mathcal{O}_B^{(i)}\Big(\tfrac{1}{|B_i|}\sum_{x_j \in B_i} \nabla_\theta \ell(f_\theta, x_j)\Big),
    \qquad \theta \leftarrow \mathcal{O}_G\big(\mathrm{Weiszfeld}(\hat\mu_1, \dots, \hat\mu_b)\big).
    $$

    Args:
        optimizer: the outer optimizer $\mathcal{O}_G$, already built on the parameters (paper: Adam).
        num_blocks: $b$, the number of blocks (paper: 8); a minibatch needs at least that many samples.
        inner: class or factory of the per-block optimizer $\mathcal{O}_B$ (paper: SGD; e.g.
            `functools.partial(torch.optim.SGD, lr=1.0)`); `None` is the identity. Its lr reaches Adam's update
            only through ε ([`RobustOptimizer`][robustgrad.gmom.optimizer.RobustOptimizer], "The inner lr").
        max_iter: Weiszfeld iterations at most (paper: 100).
        tol: the median iteration stops when a step is below `tol` relative to the iterate; `None` keeps
            [`geometric_median`][robustgrad.median.geometric_median]'s default.
        scope: one geometric median per parameter `"group"` (default), over `"all"` groups, or per `"tensor"`.
        on_nonfinite: `"raise"` (default) stops before any parameter changes on a NaN/Inf loss or gradient;
            `"skip"` drops such blocks.
        exact: block gradients with batched autograd only (for models that mix samples).
        diagnostics: record the median's [`GMOMStepInfo`][robustgrad.gmom.routes.GMOMStepInfo] in `last_step`.
        modules: the model(s) whose parameters the optimizer holds; given, only their layers are watched.

    Examples:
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
        super().__init__(
            optimizer,
            estimator=GMOM,
            num_blocks=num_blocks,
            inner=inner,
            max_iter=max_iter,
            tol=tol,
            scope=scope,
            on_nonfinite=on_nonfinite,
            exact=exact,
            diagnostics=diagnostics,
            modules=modules,
        )
