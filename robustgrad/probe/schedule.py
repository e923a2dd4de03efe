"""When the probe measures: counting optimizer steps (or model forwards) so that `observe` measures every
`every`-th one (App. D: every 10th iteration), and keeping the engine from recording forwards in between."""

from __future__ import annotations

from typing import Callable, Optional, Union

import torch
from torch import nn
from torch.optim import Optimizer

__all__ = ["ProbeHandle", "Schedule"]


class Schedule:
    """The step counter of a probe ([`GradientTailProbe.attach`][robustgrad.probe.probe.GradientTailProbe.attach]).

    Args:
        set_recording: called with whether the forwards from now on may be measured (the engine records layer
            calls only then).
    """

    def __init__(self, set_recording: Callable[[bool], None]) -> None:
        self._set_recording = set_recording
        self._hook: Optional[torch.utils.hooks.RemovableHandle] = None
        self._forwards = 0
        self.every: Optional[int] = None
        self.step = 0

    @property
    def attached(self) -> bool:
        """Whether `attach` is in effect."""
        return self._hook is not None

    @property
    def due(self) -> bool:
        """Whether a measurement is due now: always when detached, else every `every`-th step."""
        return self.every is None or self.step % self.every == 0

    def attach(self, target: Union[Optimizer, nn.Module], every: int) -> None:
        """Count `target`'s steps (`optimizer.step()` calls, or forwards of a module in grad mode) from 0.

        Raises:
            RuntimeError: already attached. TypeError, ValueError: bad `target` or `every`.
        """
        if self.attached:
            raise RuntimeError("the probe is already attached: call probe.detach() (or handle.remove()) first")
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be an int >= 1, got {every!r}")
        if isinstance(target, Optimizer):
            self._hook = target.register_step_post_hook(self._after_step)
        elif isinstance(target, nn.Module):
            self._hook = target.register_forward_pre_hook(self._before_forward)
        else:
            raise TypeError(f"attach needs a torch.optim.Optimizer or an nn.Module, got {type(target).__name__}")
        self.every = every
        self.step = 0
        self._forwards = 0
        self._set_recording(True)

    def detach(self) -> None:
        """Stop counting: measurements are then due on every call. No-op if not attached."""
        if self._hook is not None:
            self._hook.remove()
            self._hook = None
        self.every = None
        self._set_recording(True)

    def _after_step(self, optimizer: Optimizer, args: tuple, kwargs: dict) -> None:
        self.step += 1
        self._set_recording(self.due)

    def _before_forward(self, module: nn.Module, args: tuple) -> None:
        if torch.is_grad_enabled():
            self.step = self._forwards
            self._forwards += 1
            self._set_recording(self.due)


class ProbeHandle:
    """What [`GradientTailProbe.attach`][robustgrad.probe.probe.GradientTailProbe.attach] returns: `remove()` detaches;
    also a context manager.

    Examples:
        >>> from robustgrad import GradientTailProbe
        >>> model = torch.nn.Linear(3, 1)
        >>> opt = torch.optim.SGD(model.parameters(), lr=0.1)
        >>> probe = GradientTailProbe(model)
        >>> with probe.attach(opt, every=5):
        ...     pass
        >>> probe.attached
        False
    """

    def __init__(self, schedule: Schedule) -> None:
        self._schedule = schedule

    def remove(self) -> None:
        """Detach the probe (same as [`GradientTailProbe.detach`][robustgrad.probe.probe.GradientTailProbe.detach])."""
        self._schedule.detach()

    def __enter__(self) -> ProbeHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()
