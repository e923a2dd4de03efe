"""GradientTailProbe: per-sample gradients of any model and the heavy-tail statistics of the paper.

Garg et al. (2021) study the distribution of per-sample gradients of PPO's actor and critic
(Sec. 3; protocol in App. D, "Experimental setup for gradient distribution study"): the kurtosis of
the gradient norms (Sec. 2.1), the alpha-index of the norms and the Gaussian fraction of random
projections of the gradient noise (App. B), and decompositions by the scalars that multiply the
gradient: advantages and likelihood ratios (Sec. 3.1, 3.2: "actor/Â", "critic/Â", "actor/ratios")
and the advantages split by sign (App. F, "Trends with advantages").

Appendix letters follow the paper's source order (A background, B estimators, C GMOM, D setup,
E KL, F advantages, G other estimators).

[`GradientTailProbe`][robustgrad.probe.probe.GradientTailProbe] measures a per-sample loss `[N]` of any model with the
shared engine of `robustgrad.grad_sample` (one backward for the norms of Linear/Conv/LayerNorm/Embedding layers and of
a bare log-std `nn.Parameter` broadcast by an expand, batched autograd for everything else) and returns a
[`TailReport`][robustgrad.probe.report.TailReport]. It never writes `.grad`, parameters, optimizer state or the
train/eval mode ("both networks frozen", App. D), and leaves the graph intact for the caller's own backward.

Hook style: [`GradientTailProbe.attach`][robustgrad.probe.probe.GradientTailProbe.attach] counts optimizer steps (or
model forwards) and [`GradientTailProbe.observe`][robustgrad.probe.probe.GradientTailProbe.observe] measures every
`every`-th one (`schedule`), keeping [`history`][robustgrad.probe.probe.GradientTailProbe.history], JSON lines
([`to_jsonl`][robustgrad.probe.probe.GradientTailProbe.to_jsonl]) and TensorBoard scalars (`log`).
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Iterable, Mapping
from typing import Any, Optional, Union, cast

import numpy as np
import torch
from torch import Tensor, nn
from torch.optim import Optimizer

from robustgrad import tails
from robustgrad.grad_sample import GroupGradients, check_per_sample_loss
from robustgrad.probe.log import ProbeLog, TagValue, check_tags
from robustgrad.probe.report import (
    MIN_GAUSSIAN_FRACTION,
    MIN_SAMPLES,
    TailReport,
    fraction_from_gram,
    nonfinite,
    statistics,
)
from robustgrad.probe.schedule import ProbeHandle, Schedule

__all__ = ["GradientTailProbe"]

_CLIP_EPS = 1e-6  # torch.nn.utils.clip_grad_norm_ divides by (norm + 1e-6)

ParamSource = Union[nn.Module, Tensor, Iterable[Tensor]]
ModelSpec = Union[ParamSource, Mapping[str, ParamSource]]


class GradientTailProbe:
    r"""Per-sample gradients of a model and their heavy-tail statistics (Garg et al. 2021, Sec. 3, App. B, D, F).

    `measure(per_sample_loss)` takes the loss of each of N samples (not reduced) and computes the
    per-sample gradients $g_i = \nabla_\theta \ell_i$ of every parameter of the model,
    including bare `nn.Parameter`s such as a state-independent log-std, then a
    [`TailReport`][robustgrad.probe.report.TailReport] per parameter group. Norms come from ONE backward for Linear
    layers ($\|g_i\|^2 = \|a_i\|^2\|\delta_i\|^2$, no per-sample tensors); the full report also
    projects $g_i - \bar g$ on `n_directions` random Gaussian directions (App. D: 100) for
    the Gaussian fraction.

    Projections without directions: for $u \sim \mathcal N(0, I_D)$ the projections
    $(g_i \cdot u)_i$ are $\mathcal N(0, K)$ with $K = G G^\top$ the `[N, N]` Gram
    matrix of the per-sample gradients, so
    [`robustgrad.tails.gaussian_fraction_gram`][robustgrad.tails.gaussianity.gaussian_fraction_gram] draws M of them
    exactly in distribution from K alone. For a Linear layer $K = (\Delta\Delta^\top) \odot (A A^\top)$ comes from the
    same backward as the norms: the full report costs $O(N^2 (d_\mathrm{in} + d_\mathrm{out}))$ per layer and
    $O(N^3 + N^2 M)$ for the projections, not $O(N D M)$, and never holds a per-sample
    gradient of a Linear layer. Memory: $O(N^2)$ per parameter (plus the per-sample gradients
    of parameters without a layer rule, e.g. a log-std). Fresh directions are drawn at every report
    from the probe's generator (`seed`), so a probe's sequence of reports is reproducible.

    Measuring changes nothing: no `.grad`, parameter, optimizer state or train/eval mode is
    touched (the paper's frozen networks, App. D) and the graph stays usable for the caller's own
    backward. Models whose samples interact (train-mode BatchNorm is detected) take the exact path.
    Layer types with a one-backward rule are those registered in `robustgrad.grad_sample`
    (`GRAD_SAMPLERS`: Linear, LayerNorm, Embedding, Conv2d; add yours with
    `register_per_sample_grad`); a bare parameter broadcast to the batch by an `expand` (a log-std in
    CleanRL's `expand_as`, or in `torch.distributions.Normal`) takes the same backward; every other
    parameter takes batched autograd. A probe built on modules watches only their layers' calls; one
    built on parameters watches every module call through a global forward hook.

    Args:
        model: an `nn.Module`, parameters (a tensor or an iterable of tensors), or a mapping
            `name -> module / parameters` for one report per group (e.g. `{"actor": actor,
            "critic": critic}`); parameters with `requires_grad=False` are left out.
        n_directions: number of random directions M for the Gaussian fraction.
        level: significance level of each Anderson-Darling test: 0.15, 0.10, 0.05, 0.025 or 0.01.
        seed: seed of the probe's generator for the random directions; `None` uses torch's
            global RNG.
        full: default of [`measure`][robustgrad.probe.probe.GradientTailProbe.measure]'s `full`: also the projections
            and Gaussian fraction (`True`), or norm statistics only (`False`, cheaper).
        exact: batched autograd for every parameter (the general path; for models that mix samples
            in ways the engine cannot detect).
        writer: a `torch.utils.tensorboard.SummaryWriter` (anything with `add_scalar`); every
            measurement is written as scalars `"<tag_prefix>/<str tags>/<group>/<statistic>"`.
        tag_prefix: first component of the TensorBoard tags.

    Raises:
        TypeError: `model` holds something that is not a module or tensor, or `writer` has no
            `add_scalar`.
        ValueError: a group has no trainable parameter, a parameter is in two groups, or
            `n_directions` / `level` is out of range.

    Examples:
        >>> import torch
        >>> from robustgrad import GradientTailProbe
        >>> _ = torch.manual_seed(0)
        >>> actor = torch.nn.Linear(4, 2)
        >>> critic = torch.nn.Linear(4, 1)
        >>> probe = GradientTailProbe({"actor": actor, "critic": critic})
        >>> obs, adv = torch.randn(64, 4), torch.randn(64)
        >>> loss = -actor(obs).sum(1) * adv + (critic(obs).squeeze(1) - adv) ** 2
        >>> reports = probe.measure(loss, scalars={"advantage": adv}, tags={"phase": "on-policy"})
        >>> sorted(reports)
        ['actor', 'critic']
        >>> 1.0 < reports["actor"].kurtosis < 2.9
        True
        >>> probe.history[0]["group"], probe.history[0]["phase"]
        ('actor', 'on-policy')

    References:
        Garg, Zhanson, Parisotto, Prasad, Kolter, Lipton, Balakrishnan, Salakhutdinov and Ravikumar,
        2021, On Proximal Policy Optimization's Heavy-tailed Gradients, ICML
        (https://arxiv.org/abs/2102.10264).

        Panigrahi, Somani, Goyal and Netrapalli, 2019, Non-Gaussianity of Stochastic Gradient Noise
        (https://arxiv.org/abs/1910.09626).
    """

    def __init__(
        self,
        model: ModelSpec,
        *,
        n_directions: int = 100,
        level: float = 0.05,
        seed: Optional[int] = 0,
        full: bool = True,
        exact: bool = False,
        writer: Optional[Any] = None,
        tag_prefix: str = "tails",
    ) -> None:
        self.groups: dict[Optional[str], list[Tensor]] = self._parse_groups(model)
        if isinstance(n_directions, bool) or not isinstance(n_directions, int) or n_directions < 1:
            raise ValueError(f"n_directions must be an int >= 1 (App. D uses 100), got {n_directions!r}")
        try:
            tails.anderson_darling_critical(MIN_GAUSSIAN_FRACTION, level)
        except ValueError as err:
            raise ValueError(f"level={level!r} is not a tabulated Anderson-Darling level ({err})") from None
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise TypeError(f"seed must be an int or None, got {seed!r}")
        self.n_directions = n_directions
        self.level = level
        self.seed = seed
        self.full = full
        self.log = ProbeLog(writer, tag_prefix)
        sources = list(model.values()) if isinstance(model, Mapping) else [model]
        # all modules, else a global hook (mypy does not narrow through all())
        modules = cast(list[nn.Module], sources) if all(isinstance(m, nn.Module) for m in sources) else None
        self._engine = GroupGradients(
            [p for params in self.groups.values() for p in params], exact=exact, modules=modules
        )
        self._generator = None if seed is None else torch.Generator().manual_seed(seed)
        self.schedule = Schedule(self._set_recording)

    # -- construction --------------------------------------------------------------------------------------------------

    @staticmethod
    def _params_of(source: ParamSource, where: str) -> list[Tensor]:
        if isinstance(source, nn.Module):
            items: list[Any] = list(source.parameters())
        elif isinstance(source, Tensor):
            items = [source]
        elif isinstance(source, Iterable) and not isinstance(source, (str, bytes, Mapping)):
            items = list(source)
        else:
            raise TypeError(
                f"{where} must be an nn.Module, a tensor or an iterable of tensors, got {type(source).__name__}"
            )
        params: list[Tensor] = []
        seen: set[int] = set()
        for item in items:
            if not isinstance(item, Tensor):
                raise TypeError(f"{where} holds a {type(item).__name__}, expected parameters (tensors)")
            if item.requires_grad and id(item) not in seen:
                seen.add(id(item))
                params.append(item)
        if not params:
            raise ValueError(f"{where} has no parameter with requires_grad=True: nothing to measure")
        return params

    @classmethod
    def _parse_groups(cls, model: ModelSpec) -> dict[Optional[str], list[Tensor]]:
        if not isinstance(model, Mapping):
            return {None: cls._params_of(model, "model")}
        if not model:
            raise ValueError("model is an empty mapping: pass name -> module (or parameters), e.g. {'actor': actor}")
        groups: dict[Optional[str], list[Tensor]] = {}
        owner: dict[int, str] = {}
        for name, source in model.items():
            if not isinstance(name, str) or not name or "/" in name:
                raise ValueError(f"group names must be non-empty strings without '/', got {name!r}")
            params = cls._params_of(source, f"model[{name!r}]")
            for p in params:
                if id(p) in owner:
                    raise ValueError(
                        f"a parameter of shape {tuple(p.shape)} is in groups {owner[id(p)]!r} and {name!r}: "
                        "each parameter may belong to one group only"
                    )
                owner[id(p)] = name
            groups[name] = params
        return groups

    # -- measuring -----------------------------------------------------------------------------------------------------

    def measure(
        self,
        per_sample_loss: Tensor,
        scalars: Optional[Mapping[str, Any]] = None,
        *,
        tags: Optional[Mapping[str, TagValue]] = None,
        full: Optional[bool] = None,
        max_grad_norm: Optional[float] = None,
        step: Optional[int] = None,
    ) -> Union[TailReport, dict[str, TailReport]]:
        r"""Tail report of the per-sample gradients of `per_sample_loss`, appended to
        [`history`][robustgrad.probe.probe.GradientTailProbe.history].

        Args:
            per_sample_loss: `[N]`, one loss per sample (the mean of it is what training minimises),
                N >= `MIN_SAMPLES`, computed from the model with grad enabled.
            scalars: `name -> [N]` values that multiply each sample's gradient, e.g.
                `{"advantage": adv, "ratio": ratio}` (tensors, arrays or sequences of reals).
            tags: JSON-able labels stored with the record, e.g. `{"phase": "off-policy"}`; string
                values also name the TensorBoard series.
            full: override the probe's `full` for this call.
            max_grad_norm: clip each sample's gradient to this L2 norm per group first (what a
                per-sample loop with `torch.nn.utils.clip_grad_norm_` gives; Sec. 4.3's "-gradclip").
            step: the record's step; default: optimizer steps (or forwards) counted by
                [`attach`][robustgrad.probe.probe.GradientTailProbe.attach], else the number of measurements so far.

        Returns:
            A [`TailReport`][robustgrad.probe.report.TailReport], or `{group: TailReport}` for a probe built on a
            mapping (groups the loss does not reach are left out).

        Raises:
            RuntimeError: the loss's graph was already freed by a backward.
            TypeError: `per_sample_loss` is not a tensor, or a scalar is not real-valued.
            ValueError: the loss is not 1-D, has N < 4, does not depend on the model, or holds NaN/Inf;
                a scalar has the wrong length or NaN/Inf; a per-sample gradient is not finite; a tag
                is not JSON-able or clashes with a statistic.
        """
        loss = self._check_loss(per_sample_loss)
        n = loss.shape[0]
        values = {k: v.to(loss.device) for k, v in self._check_scalars(scalars, n).items()}
        record_tags = check_tags(tags)
        if max_grad_norm is not None and not (
            isinstance(max_grad_norm, (int, float))
            and not isinstance(max_grad_norm, bool)
            and math.isfinite(max_grad_norm)
            and max_grad_norm > 0
        ):
            raise ValueError(f"max_grad_norm must be a finite number > 0 or None, got {max_grad_norm!r}")
        full = self.full if full is None else full
        reduce = self._engine.per_sample_grams if full else self._engine.per_sample_sq_norms
        try:
            per_param = reduce(loss, retain_graph=True)
        except RuntimeError as err:
            if "second time" not in str(err):
                raise
            raise RuntimeError(
                "the graph of per_sample_loss was already freed by a backward: measure (or observe) before your "
                "own loss.backward(), or call that backward with retain_graph=True"
            ) from err

        reports: dict[Optional[str], TailReport] = {}
        for name, params in self.groups.items():
            reached = [per_param[p] for p in params if p in per_param.keys()]
            if not reached:
                continue
            total = torch.stack(reached).sum(0) if len(reached) > 1 else reached[0]
            gram = total if full else None
            norms = (total.diagonal() if full else total).clamp(min=0).sqrt()
            self._check_finite_gradients(norms, name)
            if max_grad_norm is not None:
                coef = (max_grad_norm / (norms + _CLIP_EPS)).clamp(max=1.0)
                norms = norms * coef
                gram = None if gram is None else gram * coef[:, None] * coef[None, :]
            fraction = fraction_from_gram(gram, self.n_directions, self.level, self._generator)
            reports[name] = statistics(norms.detach(), values, fraction)
        if step is None:
            step = self.schedule.step if self.schedule.attached else self.log.measurements
        self.log.record(reports, record_tags, step)
        if None in reports:
            return reports[None]
        return {name: report for name, report in reports.items() if name is not None}

    def _check_loss(self, loss: Any) -> Tensor:
        why = "the alpha-index splits N = K1*K2 with K1, K2 >= 2; the paper uses batches of 64"
        loss = check_per_sample_loss(loss, min_samples=MIN_SAMPLES, why=why)
        where = nonfinite(loss.detach())
        if where:
            raise ValueError(f"per_sample_loss holds NaN/Inf at samples {where}: fix the loss before measuring it")
        return loss

    @staticmethod
    def _check_scalars(scalars: Optional[Mapping[str, Any]], n: int) -> dict[str, Tensor]:
        if scalars is None:
            return {}
        if not isinstance(scalars, Mapping):
            raise TypeError(f"scalars must be a mapping name -> [N] values, got {type(scalars).__name__}")
        out: dict[str, Tensor] = {}
        for name, value in scalars.items():
            if not isinstance(name, str) or not name or "/" in name:
                raise ValueError(f"scalar names must be non-empty strings without '/', got {name!r}")
            c = value.detach() if isinstance(value, Tensor) else torch.as_tensor(np.asarray(value))
            if c.dtype == torch.bool or c.is_complex():
                raise TypeError(f"scalars[{name!r}] has dtype {c.dtype}; pass real values (e.g. a float tensor)")
            if c.dim() != 1 or c.shape[0] != n:
                raise ValueError(
                    f"scalars[{name!r}] has shape {tuple(c.shape)}, expected [{n}]: one value per sample of "
                    "per_sample_loss, in the same order"
                )
            c = c.double()
            where = nonfinite(c)
            if where:
                raise ValueError(f"scalars[{name!r}] holds NaN/Inf at samples {where}")
            out[name] = c
        return out

    @staticmethod
    def _check_finite_gradients(norms: Tensor, group: Optional[str]) -> None:
        where = nonfinite(norms)
        if where:
            which = "" if group is None else f" of group {group!r}"
            raise ValueError(
                f"the per-sample gradients{which} of samples {where} hold NaN/Inf although the loss is finite "
                "(e.g. sqrt or log at 0 inside the loss): fix the loss before measuring it"
            )

    # -- the log (history, JSON lines, TensorBoard) and the schedule (attach, observe) ---------------------------------

    @property
    def history(self) -> list[dict[str, Any]]:
        """One record per group and measurement: `step`, the tags, `group` and the statistics (`ProbeLog`)."""
        return self.log.history

    @property
    def writer(self) -> Optional[Any]:
        return self.log.writer

    def to_jsonl(self, path: Union[str, pathlib.Path]) -> pathlib.Path:
        """Write [`history`][robustgrad.probe.probe.GradientTailProbe.history], one JSON object per line (overwrites
        `path`); returns the path."""
        return self.log.to_jsonl(path)

    @property
    def attached(self) -> bool:
        """Whether [`attach`][robustgrad.probe.probe.GradientTailProbe.attach] is in effect."""
        return self.schedule.attached

    @property
    def due(self) -> bool:
        """Whether [`observe`][robustgrad.probe.probe.GradientTailProbe.observe] measures now: always when detached,
        else every `every`-th step."""
        return self.schedule.due

    @property
    def every(self) -> Optional[int]:
        return self.schedule.every

    @property
    def step(self) -> int:
        """The steps counted since [`attach`][robustgrad.probe.probe.GradientTailProbe.attach]."""
        return self.schedule.step

    def attach(self, target: Union[Optimizer, nn.Module], every: int = 10) -> ProbeHandle:
        """Count steps and let [`observe`][robustgrad.probe.probe.GradientTailProbe.observe] measure every `every`-th
        one (App. D: every 10th iteration).

        With an optimizer, a step is one `optimizer.step()`; with a module, one forward of it in
        grad mode. Steps count from 0 at `attach` and step 0 is measured. Between measured steps
        the forwards are not recorded (no per-layer hook), so probing costs nothing there (a direct
        [`measure`][robustgrad.probe.probe.GradientTailProbe.measure] on such a step still works, through batched
        autograd).

        Typical loop (one extra line, `observe`)::

            probe.attach(optimizer, every=10)
            for obs, target in loader:
                per_sample = loss_fn(model(obs), target)       # [N]
                probe.observe(per_sample)                      # measures on steps 0, 10, 20, ...
                optimizer.zero_grad()
                per_sample.mean().backward()
                optimizer.step()

        Args:
            target: a `torch.optim.Optimizer` or an `nn.Module`.
            every: measure every `every`-th step (>= 1).

        Returns:
            A `ProbeHandle`; `handle.remove()` or [`detach`][robustgrad.probe.probe.GradientTailProbe.detach] stops
            counting.

        Raises:
            RuntimeError: already attached.
            TypeError, ValueError: bad `target` or `every`.
        """
        self.schedule.attach(target, every)
        return ProbeHandle(self.schedule)

    def detach(self) -> None:
        """Stop counting steps; [`observe`][robustgrad.probe.probe.GradientTailProbe.observe] then measures on every
        call. No-op if not attached."""
        self.schedule.detach()

    def _set_recording(self, on: bool) -> None:
        self._engine.recording = on

    def observe(
        self, per_sample_loss: Tensor, scalars: Optional[Mapping[str, Any]] = None, **options: Any
    ) -> Optional[Union[TailReport, dict[str, TailReport]]]:
        """[`measure`][robustgrad.probe.probe.GradientTailProbe.measure] if
        [`due`][robustgrad.probe.probe.GradientTailProbe.due], else nothing; the one line a training loop adds.

        Args:
            per_sample_loss: as in [`measure`][robustgrad.probe.probe.GradientTailProbe.measure].
            scalars: as in [`measure`][robustgrad.probe.probe.GradientTailProbe.measure].
            **options: `tags`, `full`, `max_grad_norm`, `step` of
                [`measure`][robustgrad.probe.probe.GradientTailProbe.measure].

        Returns:
            The report(s) when measured, else `None`.
        """
        if not self.due:
            return None
        return self.measure(per_sample_loss, scalars, **options)

    def close(self) -> None:
        """Detach and remove the engine's forward hook; the probe cannot measure afterwards."""
        self.detach()
        self._engine.close()
