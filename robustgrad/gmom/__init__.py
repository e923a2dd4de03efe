"""Robust gradient estimation around any torch optimizer (Garg et al. 2021, Sec. 5).

- `names`: the estimators' names and defaults (no torch needed);
- [`estimators`][robustgrad.gmom.estimators]: the estimators as pure functions (coordinate median, trimmed mean, clip
  weights); the geometric median itself is `robustgrad.median`'s;
- `routes`: from pending block gradients to the block estimators' estimates, one pure
  function per route (compiled, gram, dense);
- `inner`: the per-block inner optimizers (Alg. 1, line 3);
- `optimizer`: [`RobustOptimizer`][robustgrad.gmom.optimizer.RobustOptimizer], one estimator per parameter group, and
  [`GMOMOptimizer`][robustgrad.gmom.optimizer.GMOMOptimizer], its Block-GMOM preset (Alg. 1): the torch API and state; it gathers tensors and writes
  `p.grad`.

The classes load lazily: importing `robustgrad.gmom.names` imports no torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "GMOMOptimizer": "robustgrad.gmom.optimizer",
    "GMOMStepInfo": "robustgrad.gmom.routes",
    "RobustOptimizer": "robustgrad.gmom.optimizer",
    "BLOCK_ESTIMATORS": "robustgrad.gmom.names",
    "DEFAULT_CLIP_FACTOR": "robustgrad.gmom.names",
    "ESTIMATORS": "robustgrad.gmom.names",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'robustgrad.gmom' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
