r"""The per-block inner optimizers $\mathcal{O}_B^{(i)}$ of Alg. 1, line 3.

Each of the `b` inner optimizers steps on zero-valued stand-ins of the parameters whose gradient is its block's,
so that its update (sign removed) is the block's direction and the model is never touched by it.
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Union, cast

import torch
from torch import Tensor
from torch.optim import Optimizer

__all__ = ["InnerFactory", "InnerOptimizers"]

InnerFactory = Callable[[list[dict[str, Any]]], Optimizer]


class InnerOptimizers:
    """The `b` inner optimizers of a wrapper, built on first use from `factory` (None: the identity).

    Args:
        factory: class or factory of the per-block optimizer, called with a list of parameter-group dicts.
        num_blocks: `b`.
    """

    def __init__(self, factory: Optional[Union[type[Optimizer], InnerFactory]], num_blocks: int) -> None:
        self.factory = factory
        self.num_blocks = num_blocks
        self.optimizers: list[Optimizer] = []
        self._stand_ins: dict[Tensor, list[Tensor]] = {}

    def stand_in(self, p: Tensor, block: int) -> Tensor:
        """Zero-valued stand-in of `p` for block `block`'s inner optimizer."""
        stand_ins = self._stand_ins.setdefault(p, [])
        while len(stand_ins) <= block:
            stand_ins.append(torch.zeros_like(p, memory_format=torch.preserve_format))
        return stand_ins[block]

    def build(self, param_groups: list[dict[str, Any]]) -> None:
        """Build the inner optimizers on the groups' stand-ins, once."""
        if self.factory is None or self.optimizers:
            return
        # a class (torch.optim.SGD) is called like a factory: its arguments after the groups have defaults
        factory = cast(InnerFactory, self.factory)
        for i in range(self.num_blocks):
            inner = factory([{"params": [self.stand_in(p, i) for p in g["params"]]} for g in param_groups])
            if not isinstance(inner, Optimizer):
                raise TypeError(f"inner must build a torch.optim.Optimizer, got {type(inner).__name__}")
            self.optimizers.append(inner)

    def add_group(self, params: list[Tensor]) -> None:
        """A new parameter group of the wrapper, in every inner optimizer built so far."""
        for i, inner in enumerate(self.optimizers):
            inner.add_param_group({"params": [self.stand_in(p, i) for p in params]})

    def rescales(self, num_groups: int) -> Optional[tuple[float, ...]]:
        """Per-group factor if each block's inner step is a pure rescale (identity, or momentum-free,
        decay-free SGD with the same lr in every block); `None` for stateful inner optimizers."""
        if self.factory is None:
            return (1.0,) * num_groups
        lrs = None
        for inner in self.optimizers:
            if type(inner) is not torch.optim.SGD:
                return None
            for g in inner.param_groups:
                if g["momentum"] != 0 or g["weight_decay"] != 0 or g["maximize"]:
                    return None
            current = tuple(float(g["lr"]) for g in inner.param_groups)
            if lrs is not None and current != lrs:
                return None
            lrs = current
        return lrs

    def directions(
        self, grads: dict[Tensor, Tensor], keep: Optional[Tensor], param_groups: list[dict[str, Any]]
    ) -> dict[Tensor, Tensor]:
        """Alg. 1 line 3: block `i`'s direction is `O_B^(i)`'s update of its gradient `grads[p][i]` (the blocks
        in `keep` only, None for all; the others' directions are zero and their inner optimizers do not step)."""
        lrs = self.rescales(len(param_groups))
        if lrs is not None:  # every block estimator commutes with this rescaling
            return {
                p: g if lr == 1.0 else g * lr
                for lr, group in zip(lrs, param_groups)
                for p in group["params"]
                if (g := grads.get(p)) is not None
            }
        blocks = range(self.num_blocks) if keep is None else keep.tolist()
        directions = {p: torch.zeros_like(g) for p, g in grads.items()}
        for i in blocks:
            for p, g in grads.items():
                s = self.stand_in(p, i)
                s.zero_()
                s.grad = g[i]
            for group in param_groups:
                for p in group["params"]:
                    if p not in grads.keys():
                        self.stand_in(p, i).grad = None
            self.optimizers[i].step()
            for p in grads:
                directions[p][i] = self.stand_in(p, i).neg()
        return directions

    def state_dicts(self) -> list[dict[str, Any]]:
        return [inner.state_dict() for inner in self.optimizers]

    def check_states(self, states: list[dict[str, Any]], param_groups: list[dict[str, Any]]) -> None:
        """Build the inner optimizers if `states` (`state_dicts`'s output) holds any, and check they fit.

        Raises:
            ValueError: states for an identity inner step, or a number of states other than `b`.
        """
        if not states:
            return
        if self.factory is None:
            raise ValueError("state_dict holds inner optimizer state but this optimizer has inner=None")
        self.build(param_groups)
        if len(states) != len(self.optimizers):
            raise ValueError(f"state_dict holds {len(states)} inner states, expected {self.num_blocks}")

    def load_states(self, states: list[dict[str, Any]]) -> None:
        """Restore every inner optimizer from states that `check_states` accepted."""
        for inner, state in zip(self.optimizers, states):
            inner.load_state_dict(state)
