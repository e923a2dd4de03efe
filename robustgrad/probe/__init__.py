"""The gradient-tail probe (Garg et al. 2021, Sec. 3, App. B, D, F), in three rooms.

- :mod:`~robustgrad.probe.probe`: :class:`GradientTailProbe`, which measures: per-sample gradients of a per-sample
  loss, from one backward where the layers allow (:mod:`robustgrad.grad_sample`), into a :class:`TailReport`;
- :mod:`~robustgrad.probe.report`: :class:`TailReport` and the statistics of the norms it holds;
- :mod:`~robustgrad.probe.schedule`: when it measures (``attach``, ``observe``: every ``every``-th step);
- :mod:`~robustgrad.probe.log`: where the measurements go (``history``, JSON lines, TensorBoard).
"""

from robustgrad.probe.probe import GradientTailProbe
from robustgrad.probe.report import MIN_SAMPLES, TailReport
from robustgrad.probe.schedule import ProbeHandle

__all__ = ["GradientTailProbe", "TailReport", "ProbeHandle", "MIN_SAMPLES"]
