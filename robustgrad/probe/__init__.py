"""The gradient-tail probe (Garg et al. 2021, Sec. 3, App. B, D, F), in three rooms.

- `probe`: [`GradientTailProbe`][robustgrad.probe.probe.GradientTailProbe], which measures: per-sample gradients of a
  per-sample loss, from one backward where the layers allow (`robustgrad.grad_sample`), into a
  [`TailReport`][robustgrad.probe.report.TailReport];
- `report`: [`TailReport`][robustgrad.probe.report.TailReport] and the statistics of the norms it holds;
- `schedule`: when it measures (`attach`, `observe`: every `every`-th step);
- `log`: where the measurements go (`history`, JSON lines, TensorBoard).
"""

from robustgrad.probe.probe import GradientTailProbe
from robustgrad.probe.report import MIN_SAMPLES, TailReport
from robustgrad.probe.schedule import ProbeHandle

__all__ = ["GradientTailProbe", "TailReport", "ProbeHandle", "MIN_SAMPLES"]
