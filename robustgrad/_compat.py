"""Every private torch name the engine uses, each behind feature detection done once, with a public fallback.

The fast paths lean on six things torch does not promise to keep:

- `torch.autograd.graph._engine_run_backward`: the engine call under `torch.autograd.grad`, without its
  ~25 µs of argument checks per call (a fifth of GMOM's backward on the PPO networks). Fallback:
  `torch.autograd.grad`.
- the saved tensors of autograd's `addmm`/`mm`/`expand`/`mul` nodes (`_saved_mat1`, `_saved_self`,
  `_saved_alpha`, `_saved_beta`, `_saved_self_sym_sizes`, `_saved_other`), which let a watched
  `nn.Linear`'s input be read off the graph without a forward hook, and a broadcast parameter be found (through an
  `expand`, or a product with a batch tensor). Fallback: forward hooks on the Linear layers too; broadcast
  parameters take the exact path.
- `Tensor._version`, which tells whether a recorded input was modified in place after the forward. Fallback:
  hooks record a copy of the input; the graph read-off (which needs the version) is off.
- `nn.Module._parameters`, the dict of the parameters a module holds itself: the Linear rules read a layer's
  weight and bias from it, a dozen times per measurement; `layer.weight` costs ~1 µs (the instance lookup fails
  and raises before `nn.Module.__getattr__` runs), the dict ~0.2 µs. Fallback: `named_parameters(recurse=False)`.
- `torch.nn.modules.batchnorm._BatchNorm`, the base of the batch norms (which mix samples). Fallback: the
  public batch-norm classes.
- the optimizer's global hook dicts, `Optimizer._optimizer_step_code` and `torch.autograd._profiler_enabled`,
  with which GMOM runs the step hooks itself and opens its profiler range only while a profiler records (~40 µs
  per step otherwise). Fallback: `Optimizer.profile_hook_step`, torch's own public wrapper.

Each feature is checked once, on first use, against the public route on a tiny graph (so a renamed argument or a
changed signature is caught, not bound wrongly); a missing one gives ONE warning naming it and the public route
from then on: the same numbers, slower. `features` `.cache_clear()` makes the check run again.
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.graph import GradientEdge, Node
from torch.optim import Optimizer

__all__ = [
    "features",
    "grad_to",
    "reads_linear_inputs",
    "linear_input",
    "expand_input_shape",
    "product_factor",
    "version",
    "recorded",
    "own_parameter",
    "is_batch_norm",
    "hooked_step",
]

# The private names read off autograd nodes (a table, so that a test can play a torch release that renamed one:
# the node classes are immutable).
ADDMM_SAVED = ("_saved_mat1", "_saved_alpha", "_saved_beta")
MM_SAVED = "_saved_self"
EXPAND_SAVED = "_saved_self_sym_sizes"
MUL_SAVED = ("_saved_self", "_saved_other")
VERSION = "_version"
PARAMETERS = "_parameters"
_PUBLIC_BATCH_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm)


@dataclass(frozen=True)
class Features:
    """Which private routes this torch offers (each verified on a tiny graph)."""

    engine_backward: Optional[Callable[..., tuple[Optional[Tensor], ...]]]
    saved_linear_inputs: bool
    saved_expand_sizes: bool
    saved_product_operands: bool
    versions: bool
    parameter_dicts: bool
    batch_norm_base: Optional[type]
    step_hooks: Optional[tuple[dict, dict, Callable[[], bool]]]

    @property
    def missing(self) -> list[str]:
        """The private names this torch lacks (or whose behaviour differs)."""
        return [
            name
            for name, ok in (
                ("torch.autograd.graph._engine_run_backward", self.engine_backward is not None),
                ("the saved tensors of AddmmBackward0/MmBackward0", self.saved_linear_inputs),
                ("ExpandBackward0._saved_self_sym_sizes", self.saved_expand_sizes),
                ("MulBackward0._saved_self/_saved_other", self.saved_product_operands),
                ("Tensor._version", self.versions),
                ("nn.Module._parameters", self.parameter_dicts),
                ("torch.nn.modules.batchnorm._BatchNorm", self.batch_norm_base is not None),
                ("the optimizer's private step-hook machinery", self.step_hooks is not None),
            )
            if not ok
        ]


@functools.cache
def features() -> Features:
    """The private routes available, checked once; warns once, naming what is missing.

    The checks build small graphs, so they run with grad enabled whatever the caller's mode: the first call may
    come from inside a no-grad rollout (a probe's forward hook), and the answer is cached for every later call."""
    with torch.inference_mode(False), torch.enable_grad():
        found = Features(
            engine_backward=_checked(_engine_backward),
            saved_linear_inputs=bool(_checked(_saved_linear_inputs)),
            saved_expand_sizes=bool(_checked(_saved_expand_sizes)),
            saved_product_operands=bool(_checked(_saved_product_operands)),
            versions=bool(_checked(_versions)),
            parameter_dicts=bool(_checked(_parameter_dicts)),
            batch_norm_base=_checked(_batch_norm_base),
            step_hooks=_checked(_step_hooks),
        )
    if found.missing:
        warnings.warn(
            f"robustgrad: this torch ({torch.__version__}) lacks {'; '.join(found.missing)}. The per-sample engine "
            f"takes the public route instead: the same results, slower. Tested with torch 2.13.",
            RuntimeWarning,
            stacklevel=3,
        )
    return found


def _checked(probe: Callable[[], Any]) -> Any:
    """`probe()`, or None if it raises (a name that moved, an argument renamed)."""
    try:
        return probe()
    except Exception:  # noqa: BLE001 - any failure means: take the public route
        return None


def _engine_backward() -> Optional[Callable[..., tuple[Optional[Tensor], ...]]]:
    from torch.autograd.graph import _engine_run_backward, get_gradient_edge

    x = torch.tensor([[1.0, 2.0], [3.0, -1.0]], requires_grad=True)
    hidden = x * 3.0
    loss = hidden.pow(2).sum(1)
    weights = torch.tensor([0.5, 2.0])
    edge = get_gradient_edge(hidden)
    fast = _engine_run_backward(
        (loss,),
        grad_tensors=(weights,),
        keep_graph=True,
        create_graph=False,
        inputs=(edge,),
        allow_unreachable=True,
        accumulate_grad=False,
    )
    public = torch.autograd.grad(loss, (edge,), weights, retain_graph=True, allow_unused=True)
    return _engine_run_backward if torch.equal(fast[0], public[0]) and x.grad is None else None


def _saved_linear_inputs() -> bool:
    x, w, b = torch.tensor([[1.0, 2.0]]), torch.ones(3, 2, requires_grad=True), torch.ones(3, requires_grad=True)
    addmm, mm = F.linear(x, w, b).grad_fn, F.linear(x, w).grad_fn
    mat1, alpha, beta = (getattr(addmm, name) for name in ADDMM_SAVED)
    return torch.equal(mat1, x) and alpha == 1 and beta == 1 and torch.equal(getattr(mm, MM_SAVED), x)


def _saved_expand_sizes() -> bool:
    leaf = torch.zeros(1, 3, requires_grad=True)
    return tuple(getattr(leaf.expand(4, 3).grad_fn, EXPAND_SAVED)) == (1, 3)


def _saved_product_operands() -> bool:
    batch, leaf = torch.full((4, 3), 2.0), torch.ones(3, requires_grad=True)
    left, right = (batch * leaf).grad_fn, (leaf * batch).grad_fn
    return torch.equal(getattr(left, MUL_SAVED[0]), batch) and torch.equal(getattr(right, MUL_SAVED[1]), batch)


def _versions() -> bool:
    t = torch.zeros(2)
    before = getattr(t, VERSION)
    t.add_(1.0)
    return isinstance(before, int) and getattr(t, VERSION) > before


def _parameter_dicts() -> bool:
    layer = nn.Module()  # not an nn.Linear: its initialisation would draw from torch's global generator
    layer.register_parameter("weight", nn.Parameter(torch.zeros(2)))
    layer.register_parameter("bias", None)
    held = vars(layer)[PARAMETERS]
    return isinstance(held, dict) and held["weight"] is layer.weight and held["bias"] is None


def _batch_norm_base() -> Optional[type]:
    base = nn.modules.batchnorm._BatchNorm
    return base if all(issubclass(cls, base) for cls in (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)) else None


def _step_hooks() -> Optional[tuple[dict, dict, Callable[[], bool]]]:
    from torch.optim.optimizer import _global_optimizer_post_hooks, _global_optimizer_pre_hooks

    profiled = torch.autograd._profiler_enabled
    if not (callable(getattr(Optimizer, "_optimizer_step_code", None)) and isinstance(profiled(), bool)):
        return None
    if not (isinstance(_global_optimizer_pre_hooks, dict) and isinstance(_global_optimizer_post_hooks, dict)):
        return None
    return _global_optimizer_pre_hooks, _global_optimizer_post_hooks, profiled


# ----------------------------------------------------------------------------------------------
# The routes, fast where the feature is there
# ----------------------------------------------------------------------------------------------


def grad_to(loss: Tensor, weights: Tensor, edges: list[GradientEdge]) -> tuple[Optional[Tensor], ...]:
    """`torch.autograd.grad(loss, edges, weights, retain_graph=True, allow_unused=True)`, through the engine call it
    wraps where that is there (`weights` has `loss`'s shape here by construction)."""
    engine = features().engine_backward
    if engine is None:
        return torch.autograd.grad(loss, edges, weights, retain_graph=True, allow_unused=True)
    return engine(
        (loss,),
        grad_tensors=(weights,),
        keep_graph=True,
        create_graph=False,
        inputs=tuple(edges),
        allow_unreachable=True,
        accumulate_grad=False,
    )


def reads_linear_inputs() -> bool:
    """Whether a Linear layer's input can be read off its autograd node (else its calls need a forward hook)."""
    found = features()
    return found.saved_linear_inputs and found.versions


def linear_input(node: Node, bias: bool) -> Optional[tuple[Tensor, int]]:
    """The input a `F.linear` node saved for its weight's gradient (`addmm` with a bias, `mm` without),
    detached, and its version; None if the node is another use of the weight (`alpha`/`beta` not 1) or the
    read-off is not available. (One call per Linear layer of a walk: the walk's hot path.)"""
    found = features()
    if not (found.saved_linear_inputs and found.versions):
        return None
    if bias:
        mat1, alpha, beta = ADDMM_SAVED
        if getattr(node, alpha) != 1 or getattr(node, beta) != 1:
            return None
        a = getattr(node, mat1).detach()
    else:
        a = getattr(node, MM_SAVED).detach()
    return a, getattr(a, VERSION)


def expand_input_shape(node: Node) -> Optional[tuple[int, ...]]:
    """The shape of an `expand`'s input (None where torch does not show it: broadcasts take the exact path)."""
    if not features().saved_expand_sizes:
        return None
    return tuple(getattr(node, EXPAND_SAVED))


def product_factor(node: Node, side: int) -> Optional[Tensor]:
    """The operand of a `mul` node other than input `side` (the one `side`'s gradient is multiplied by); None
    where torch does not show it (the product's parameter then takes the exact path)."""
    if not features().saved_product_operands:
        return None
    return getattr(node, MUL_SAVED[1 - side])


def version(t: Tensor) -> int:
    """`t`'s in-place version counter (0 where torch does not show it: `recorded` then copies)."""
    return getattr(t, VERSION) if features().versions else 0


def recorded(x: Tensor) -> Tensor:
    """A layer's input as kept for later: detached, or, without version counters, a detached copy (which no
    in-place change of `x` can reach)."""
    return x.detach() if features().versions else x.detach().clone()


def own_parameter(module: nn.Module, name: str) -> Optional[Tensor]:
    """The parameter `name` that `module` holds itself (`module.weight`), or None (none of that name, or
    registered as None like a Linear's `bias=False`)."""
    if features().parameter_dicts:
        return vars(module)[PARAMETERS].get(name)
    return dict(module.named_parameters(recurse=False)).get(name)


def is_batch_norm(module: nn.Module) -> bool:
    """Whether `module` is a batch norm (which mixes the samples of a batch in training mode)."""
    base = features().batch_norm_base
    return isinstance(module, base if base is not None else _PUBLIC_BATCH_NORMS)


def hooked_step(step: Callable[..., Any]) -> Callable[..., Any]:
    """`step` with the optimizer step hooks (global and registered) run as torch's own wrapper of
    `Optimizer.step` runs them, and its profiler range opened only while a profiler records: that range costs
    ~40 µs per step otherwise, and the wrapped optimizer's step opens its own. Where torch's private hook machinery
    is not there, torch's public wrapper (`Optimizer.profile_hook_step`) runs instead. Marked `hooked`, so
    torch does not wrap it again."""
    public = Optimizer.profile_hook_step(step)

    @functools.wraps(step)
    def wrapper(self: Optimizer, *args: Any, **kwargs: Any) -> Any:
        hooks = features().step_hooks
        if hooks is None:
            return public(self, *args, **kwargs)
        global_pre, global_post, profiled = hooks
        args = (self, *args)
        name = f"Optimizer.step#{type(self).__name__}.step"
        with torch.autograd.profiler.record_function(name) if profiled() else contextlib.nullcontext():
            for pre_hook in (*global_pre.values(), *self._optimizer_step_pre_hooks.values()):
                result = pre_hook(self, args, kwargs)
                if result is not None:
                    if not (isinstance(result, tuple) and len(result) == 2):
                        raise RuntimeError(
                            f"{step} must return None or a tuple of (new_args, new_kwargs), but got {result}."
                        )
                    args, kwargs = result
            out = step(*args, **kwargs)
            self._optimizer_step_code()
            for post_hook in (*self._optimizer_step_post_hooks.values(), *global_post.values()):
                post_hook(self, args, kwargs)
        return out

    wrapper.hooked = True  # type: ignore[attr-defined]
    return wrapper
