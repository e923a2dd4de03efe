"""What sees the watched layers' calls: one global module forward hook shared by the engines given no model, or,
given models, their Linear layers read off the graph and forward hooks on their other watched layers, attached only
while the models run with grad enabled."""

from __future__ import annotations

import weakref
from typing import Optional, Protocol

import torch
from torch import nn

from robustgrad import _compat
from robustgrad.grad_sample.graph import record_call, watched


class Recorder(Protocol):
    """What the hooks need of an engine (`GroupGradients`): whether it records."""

    recording: bool


__all__ = ["open_engine", "close_engine", "release", "global_hook_installed", "Watch"]

# One global module forward hook serves every open engine without modules: it is installed while any
# such engine is open, and a forward in no-grad mode (a rollout, an evaluation) costs one check per module call.
_OPEN_ENGINES: "weakref.WeakSet[Recorder]" = weakref.WeakSet()
_forward_hook: Optional[torch.utils.hooks.RemovableHandle] = None


def _record_forward(module: nn.Module, inputs: tuple, output: object) -> None:
    if watched(module) and any(engine.recording for engine in _OPEN_ENGINES):
        record_call(module, inputs, output)


def open_engine(engine: Recorder) -> None:
    global _forward_hook
    _OPEN_ENGINES.add(engine)
    if _forward_hook is None:
        _forward_hook = nn.modules.module.register_module_forward_hook(_record_forward)


def close_engine(engine: Recorder) -> None:
    """The engine sees no more calls; the global hook goes once no engine is open."""
    _OPEN_ENGINES.discard(engine)
    release()


def global_hook_installed() -> bool:
    """Whether the global forward hook is installed (some engine without models is open)."""
    return _forward_hook is not None


def release() -> None:
    """Remove the global hook once no engine is open (iteration skips engines being collected)."""
    global _forward_hook
    if _forward_hook is not None and not any(True for _ in _OPEN_ENGINES):
        _forward_hook.remove()
        _forward_hook = None


class _LayerHook:
    """Forward hook on one layer of a given model, which does not keep its engine alive."""

    def __init__(self, engine: Recorder) -> None:
        self._engine = weakref.ref(engine)

    def __call__(self, module: nn.Module, inputs: tuple, output: object) -> None:
        engine = self._engine()
        if engine is not None and engine.recording:
            record_call(module, inputs, output)


def _remove_all(handles: list[torch.utils.hooks.RemovableHandle]) -> None:
    for handle in handles:
        handle.remove()
    handles.clear()


class Watch:
    """What watches given models: their `nn.Linear` layers by weight (their calls are read off the graph, no
    hook), and forward hooks on the other watched layers, attached only while the models run with grad enabled
    and the engine records: a forward pre-hook on each model (if it has such layers) switches them. A no-grad
    forward (a rollout, an evaluation) then costs one check per model call; paused, nothing. Holds its engine
    weakly."""

    def __init__(self, engine: Recorder, roots: list[nn.Module]) -> None:
        self._engine = weakref.ref(engine)
        self._hook = _LayerHook(engine)
        layers = {id(m): m for root in roots for m in root.modules() if watched(m)}.values()
        # their calls are read off the graph; a weight or bias replaced later is not found there: the exact path
        read_off = _compat.reads_linear_inputs()
        self.linears: dict[int, tuple[nn.Linear, Optional[torch.Tensor]]] = {
            id(m.weight): (m, m.bias) for m in layers if read_off and type(m) is nn.Linear
        }
        self._layers = [m for m in layers if not (read_off and type(m) is nn.Linear)]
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
