"""The estimators' names and defaults, importable without torch (the PPO's config reads them for `--help`)."""

from __future__ import annotations

from typing import Literal, get_args

__all__ = ["BLOCK_ESTIMATORS", "DEFAULT_CLIP_FACTOR", "ESTIMATORS", "Estimator"]

Estimator = Literal["mean", "gmom", "coordinate-median", "trimmed-mean", "clipped-mean"]
ESTIMATORS: tuple[str, ...] = get_args(Estimator)
"""The names [`RobustOptimizer`][robustgrad.gmom.optimizer.RobustOptimizer] accepts."""
BLOCK_ESTIMATORS: tuple[str, ...] = ("gmom", "coordinate-median", "trimmed-mean")
"""The estimators that aggregate `b` block means (the others take the per-sample loss itself)."""
DEFAULT_CLIP_FACTOR = 2.0
"""`"clipped-mean"`: clip at this multiple of the median per-sample norm (docs/RESULTS.md, "Which aggregator")."""
