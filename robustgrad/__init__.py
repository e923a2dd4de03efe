"""robustgrad: heavy-tailed policy gradients, measured, and robust estimators of them put to the test (Garg et al.,
ICML 2021).

The public API is loaded lazily, so `import robustgrad` stays cheap and pulls in scipy or the
PPO only when their names are used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the public names, for IDEs and type checkers (at run time they load on first use)
    from robustgrad.advantages import AdvantageClipping, clip_advantages, gae
    from robustgrad.gmom import GMOMOptimizer, RobustOptimizer
    from robustgrad.median import geometric_median
    from robustgrad.probe import GradientTailProbe, TailReport

__version__ = "0.1.0"

_EXPORTS = {
    "geometric_median": "robustgrad.median",
    "GMOMOptimizer": "robustgrad.gmom",
    "RobustOptimizer": "robustgrad.gmom",
    "GradientTailProbe": "robustgrad.probe",
    "TailReport": "robustgrad.probe",
    "AdvantageClipping": "robustgrad.advantages",
    "clip_advantages": "robustgrad.advantages",
    "gae": "robustgrad.advantages",
}

__all__ = [
    "AdvantageClipping",
    "GMOMOptimizer",
    "GradientTailProbe",
    "RobustOptimizer",
    "TailReport",
    "clip_advantages",
    "gae",
    "geometric_median",
]


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'robustgrad' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
