"""Robust gradient estimation around any torch optimizer (Garg et al. 2021, Sec. 5).

- [`estimators`][robustgrad.gmom.estimators]: the table of estimators (name, kind, pure function, options, label),
  importable without torch; the geometric median itself is `robustgrad.median`'s;
- `routes`: from pending block gradients to the block estimators' estimates, one pure
  function per route (compiled, gram, dense);
- `inner`: the per-block inner optimizers (Alg. 1, line 3);
- `optimizer`: [`RobustOptimizer`][robustgrad.gmom.optimizer.RobustOptimizer], one estimator per parameter group, and
  [`GMOMOptimizer`][robustgrad.gmom.optimizer.GMOMOptimizer], its Block-GMOM preset (Alg. 1): the torch API and state;
  it gathers tensors and writes `p.grad`.

The classes load lazily: importing `robustgrad.gmom.estimators` imports no torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the public names, for IDEs and type checkers (at run time they load on first use)
    from robustgrad.gmom.estimators import DEFAULT_CLIP_FACTOR, ESTIMATORS
    from robustgrad.gmom.optimizer import GMOMOptimizer, RobustOptimizer
    from robustgrad.gmom.routes import GMOMStepInfo

_EXPORTS = {
    "GMOMOptimizer": "robustgrad.gmom.optimizer",
    "GMOMStepInfo": "robustgrad.gmom.routes",
    "RobustOptimizer": "robustgrad.gmom.optimizer",
    "DEFAULT_CLIP_FACTOR": "robustgrad.gmom.estimators",
    "ESTIMATORS": "robustgrad.gmom.estimators",
}

__all__ = ["DEFAULT_CLIP_FACTOR", "ESTIMATORS", "GMOMOptimizer", "GMOMStepInfo", "RobustOptimizer"]


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'robustgrad.gmom' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
