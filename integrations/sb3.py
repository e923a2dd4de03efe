"""Stable-Baselines3: the gradient-tail probe as a callback of its on-policy algorithms (PPO, A2C), and RobustPPO.

Needs the checkout's `sb3` extra (`pip install -e ".[sb3]"` in it: `stable-baselines3>=2.4`, which runs on
Gymnasium 1.x).

[`GradientTailCallback`][integrations.sb3.GradientTailCallback] measures, every `every` rollouts, the per-sample
gradients of SB3's own loss terms on a minibatch of the rollout just collected (the policy-gradient term
`-min(Â ρ, Â clip(ρ))` and the entropy term for the actor, the value term for the critic), twice: with the policy that
collected it (on-policy, ρ = 1; the advantage `Â`, normalised as SB3 does, as scalar) and, after SB3's `train()`, with
the trained policy (off-policy; `Â` and the ratio `ρ` as scalars), each split by sign. The statistics go to SB3's logger
for its next dump (`tails/on-policy/actor/kurtosis`, ...: its CSV and TensorBoard show them) and optionally to a JSONL
file.
Training does not change: the probe reads no global RNG and writes no `.grad`.

[`RobustPPO`][integrations.sb3.RobustPPO] is SB3's PPO with each minibatch step aggregated by Block-GMOM (Sec. 5,
Alg. 1) through [`GMOMOptimizer`][robustgrad.gmom.optimizer.GMOMOptimizer], on the per-sample loss whose mean is SB3's
loss; SB3's clips are off by default (Robust-PPO-NoClip) and come back with its own arguments. Everything else is SB3's.
"""

from __future__ import annotations

import functools
import inspect
import json
import math
from pathlib import Path
from typing import Any, Callable, Literal, NamedTuple, Optional, Union, cast

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import BaseBuffer, RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import RolloutBufferSamples
from stable_baselines3.common.utils import explained_variance

from robustgrad.gmom import RobustOptimizer
from robustgrad.gmom.estimators import BLOCK, DEFAULT_CLIP_FACTOR, GMOM, OPTIONS, check_estimator
from robustgrad.gmom.inner import InnerFactory
from robustgrad.probe import GradientTailProbe, TailReport

__all__ = [
    "GradientTailCallback",
    "LossTerms",
    "RobustPPO",
    "actor_critic_parameters",
    "loss_terms",
    "rollout_minibatch",
]


class LossTerms(NamedTuple):
    """SB3's PPO loss on a minibatch, per sample (their means are SB3's `policy_loss`, `entropy_loss` and
    `value_loss`), and the scalars that multiply the per-sample policy gradients."""

    policy: torch.Tensor  # [N] -min(Â ρ, Â clip(ρ, 1 ± ε)), or -Â ρ without a clip range
    entropy: torch.Tensor  # [N] -H(π(·|s)) (or log π(a|s) where the entropy has no closed form)
    value: torch.Tensor  # [N] (R̂ - V)², V clipped around the old value with a value clip range
    advantages: torch.Tensor  # [N] Â as the loss uses it (normalised over the minibatch if SB3 does)
    ratio: torch.Tensor  # [N] ρ = π(a|s) / π_old(a|s)
    log_ratio: torch.Tensor  # [N] log ρ (for SB3's approximate KL)

    def total(self, ent_coef: float, vf_coef: float) -> torch.Tensor:
        """The per-sample loss whose mean is SB3's `loss`."""
        return self.policy + ent_coef * self.entropy + vf_coef * self.value


def actor_critic_parameters(policy: ActorCriticPolicy) -> dict[str, list[torch.nn.Parameter]]:
    """The policy's parameters as `actor` (its features extractor when not shared, `mlp_extractor.policy_net`,
    `action_net`, `log_std`), `critic` (likewise for the value function) and, when the features extractor is
    shared and has parameters, `shared`."""

    def params(*modules: Optional[torch.nn.Module]) -> list[torch.nn.Parameter]:
        return [p for module in modules if module is not None for p in module.parameters()]

    extractor = policy.mlp_extractor
    separate = not policy.share_features_extractor
    groups = {
        "actor": params(policy.pi_features_extractor if separate else None, extractor.policy_net, policy.action_net)
        + ([policy.log_std] if isinstance(getattr(policy, "log_std", None), torch.nn.Parameter) else []),
        "critic": params(policy.vf_features_extractor if separate else None, extractor.value_net, policy.value_net),
    }
    shared = [] if separate else params(policy.features_extractor)
    return {**groups, "shared": shared} if shared else groups


def rollout_minibatch(buffer: RolloutBuffer, size: int, rng: np.random.Generator) -> RolloutBufferSamples:
    """`size` samples of a filled rollout buffer drawn with `rng` (not the global RNG), as SB3's
    `RolloutBufferSamples`; the buffer itself is left as it is."""
    total = buffer.buffer_size * buffer.n_envs
    indices = rng.choice(total, size=min(size, total), replace=False)

    def flat(name: str) -> torch.Tensor:  # the buffer flattens its arrays in place once training reads them
        array = getattr(buffer, name)
        return buffer.to_torch((array if buffer.generator_ready else BaseBuffer.swap_and_flatten(array))[indices])

    return RolloutBufferSamples(
        flat("observations"),
        flat("actions"),
        flat("values").flatten(),
        flat("log_probs").flatten(),
        flat("advantages").flatten(),
        flat("returns").flatten(),
    )


def loss_terms(
    model: OnPolicyAlgorithm, data: RolloutBufferSamples, clip_range: Optional[float], clip_range_vf: Optional[float]
) -> LossTerms:
    """SB3's PPO loss terms per sample on `data` (a `RolloutBufferSamples`), with the policy as it is."""
    actions = data.actions
    if isinstance(model.action_space, gym.spaces.Discrete):
        actions = actions.long().flatten()
    values, log_prob, entropy = model.policy.evaluate_actions(data.observations, actions)
    values = values.flatten()
    advantages = data.advantages
    if getattr(model, "normalize_advantage", False) and len(advantages) > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    log_ratio = log_prob - data.old_log_prob
    ratio = torch.exp(log_ratio)
    if clip_range is None:
        policy = -advantages * ratio
    else:
        policy = -torch.min(advantages * ratio, advantages * torch.clamp(ratio, 1 - clip_range, 1 + clip_range))
    if clip_range_vf is not None:
        values = data.old_values + torch.clamp(values - data.old_values, -clip_range_vf, clip_range_vf)
    value = F.mse_loss(data.returns, values, reduction="none")
    entropy_term = log_prob if entropy is None else -entropy
    return LossTerms(policy, entropy_term, value, advantages.detach(), ratio.detach(), log_ratio.detach())


class GradientTailCallback(BaseCallback):
    """Tail reports of an SB3 PPO or A2C agent's per-sample gradients (Sec. 3, App. E), every `every` rollouts.

    Each measurement draws `batch_size` samples of the rollout just collected and takes two reports of them:

    - `"on-policy"`, before `train()`: the policy that collected them (ρ = 1 exactly), with the advantage as
      scalar (App. E's on-policy protocol);
    - `"off-policy"`, after that `train()`: the same samples, the policy trained on the rollout, with the
      advantage and the likelihood ratio ρ ≠ 1 as scalars (the paper's off-policy question: how far the trained
      policy's ratios spread on the data it was trained on).

    Every report goes to SB3's logger (`tails/<phase>/<network>/<statistic>`) for SB3's next dump, so each row of
    its CSV and TensorBoard holds SB3's own values and the latest report (with `log_interval` > 1 a dump holds the
    last of the reports since the one before; SB3 does not dump after `learn` returns, so the last off-policy
    report reaches only `history` and the JSONL file). The tail keys skip SB3's `stdout` and `log`
    formats, whose writer truncates long keys. Every report also goes to `history` and optionally a JSONL
    file.
    Training does not change: the callback reads no global RNG and writes no `.grad`.

    Args:
        every: measure after rollouts 1, 1 + every, ... (App. E: every 10th iteration).
        batch_size: samples of the rollout per measurement (drawn with the callback's own seeded RNG). A rollout
            of fewer samples is refused when training starts (A2C's default `n_steps=5` holds 5 per env: pass
            `n_steps` so that `n_steps × n_envs >= batch_size`).
        jsonl: also append one JSON line per report to this file (`timesteps`, `rollout`, `phase`,
            `network`, then the report's statistics).
        n_directions: random directions of the Gaussian-fraction test (App. D: 100).
        seed: of the minibatch draws and of the probe's directions.
        verbose: SB3's verbosity.

    Attributes:
        history: every record written (also without `jsonl`).

    Examples:
        >>> model = PPO("MlpPolicy", "InvertedPendulum-v5")  # doctest: +SKIP
        >>> model.learn(50_000, callback=GradientTailCallback(every=5, jsonl="tails.jsonl"))  # doctest: +SKIP
    """

    def __init__(
        self,
        every: int = 10,
        batch_size: int = 64,
        jsonl: Optional[Union[str, Path]] = None,
        n_directions: int = 100,
        seed: int = 0,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be an integer >= 1 (rollouts between measurements), got {every!r}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 8:
            raise ValueError(f"batch_size must be an integer >= 8 (the probe needs 8 samples), got {batch_size!r}")
        self.every = every
        self.batch_size = batch_size
        self.jsonl = None if jsonl is None else Path(jsonl)
        self.n_directions = n_directions
        self.seed = seed
        self.history: list[dict[str, Any]] = []
        self._rng = np.random.default_rng(seed)
        self._rollouts = 0
        self._pending: Optional[RolloutBufferSamples] = None  # the last on-policy samples, for the off-policy report

    def _init_callback(self) -> None:
        model = self.model
        if not isinstance(model, OnPolicyAlgorithm) or not isinstance(model.policy, ActorCriticPolicy):
            raise TypeError(
                f"GradientTailCallback probes SB3's on-policy actor-critic algorithms (PPO, A2C), got "
                f"{type(model).__name__}"
            )
        rollout = model.n_steps * model.n_envs
        if rollout < self.batch_size:
            raise ValueError(
                f"{type(model).__name__}'s rollout holds n_steps × n_envs = {model.n_steps} × {model.n_envs} = "
                f"{rollout} samples, fewer than batch_size={self.batch_size}: pass n_steps >= "
                f"{-(-self.batch_size // model.n_envs)} (e.g. {type(model).__name__}(..., n_steps=64)), more envs, "
                f"or a smaller batch_size (>= 8)"
            )

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self._rollouts += 1
        if (self._rollouts - 1) % self.every == 0:
            model = cast(OnPolicyAlgorithm, self.model)  # _init_callback checked it
            self._pending = rollout_minibatch(model.rollout_buffer, self.batch_size, self._rng)
            self._measure(self._pending, "on-policy")

    def _on_rollout_start(self) -> None:  # after the previous rollout's train()
        self._measure_trained()

    def _on_training_end(self) -> None:
        self._measure_trained()

    def _measure_trained(self) -> None:
        if self._pending is not None:
            data, self._pending = self._pending, None
            self._measure(data, "off-policy")

    def _measure(self, data: RolloutBufferSamples, phase: str) -> None:
        model = cast(OnPolicyAlgorithm, self.model)  # _init_callback checked it
        progress = model._current_progress_remaining
        clip_range = getattr(model, "clip_range", None)
        clip = None if clip_range is None else float(clip_range(progress))
        clip_vf_schedule = getattr(model, "clip_range_vf", None)
        clip_vf = None if clip_vf_schedule is None else float(clip_vf_schedule(progress))
        probe = GradientTailProbe(
            actor_critic_parameters(model.policy), n_directions=self.n_directions, seed=self.seed + self._rollouts
        )
        try:
            terms = loss_terms(model, data, clip, clip_vf)
            scalars = {"advantage": terms.advantages}
            if phase == "off-policy":
                scalars["ratio"] = terms.ratio
            reports = probe.measure(terms.total(float(model.ent_coef), float(model.vf_coef)), scalars=scalars)
        finally:
            probe.close()
        values = {}
        for network, report in cast(dict[str, TailReport], reports).items():  # a probe of a mapping: a dict
            record = {
                "timesteps": self.num_timesteps,
                "rollout": self._rollouts,
                "phase": phase,
                "network": network,
                **report.to_dict(),
            }
            self.history.append(record)
            values.update({f"tails/{phase}/{network}/{key}": value for key, value in report.to_dict().items()})
            if self.jsonl is not None:
                with self.jsonl.open("a") as file:
                    file.write(json.dumps(record) + "\n")
        self._write(values)

    def _write(self, values: dict[str, float]) -> None:
        """`values` to SB3's logger for its next dump (as SB3's own `train/` values go), kept out of its
        `stdout` and `log` formats: their writer truncates keys to 36 characters, where these long keys
        collide, and SB3 itself records its long keys the same way."""
        for key, value in values.items():
            self.logger.record(key, value, exclude=("stdout", "log"))


_PPO_ARGUMENTS = inspect.signature(PPO.__init__).replace(
    parameters=list(inspect.signature(PPO.__init__).parameters.values())[1:]
)
"""SB3's PPO's constructor arguments in its order (`self` left out), to bind RobustPPO's as SB3 binds them."""


class RobustPPO(PPO):
    """SB3's PPO with a robust estimator in place of the minibatch mean (Garg et al. 2021, Sec. 5: Robust-PPO-NoClip).

    Each minibatch step hands the per-sample loss `policy + ent_coef * entropy + vf_coef * value` (whose mean is
    SB3's loss) to a [`RobustOptimizer`][robustgrad.gmom.optimizer.RobustOptimizer] around the policy's own optimizer:
    by default Block-GMOM (`num_blocks` block means, plain SGD per block, the geometric median, then SB3's Adam). The
    paper drops PPO's three clips for it, so `clip_range`, `clip_range_vf` and `max_grad_norm` default to None (off),
    and the learning rate defaults to Table 1's 8e-5 (SB3's 3e-4 is PPO's, with its clips); pass SB3's values to turn
    them back on (the gradient-norm clip then clips the estimate). `gmom=False` is SB3's PPO with those clips optional.
    Other arguments are SB3's PPO's, in its order (`RobustPPO("MlpPolicy", env, 1e-4, 2048)` binds as SB3's PPO
    does), and keep SB3's defaults, `vf_coef=0.5` among them: Table 1's 2.0 is for separate actor and critic
    optimizers, and with SB3's separate actor and critic networks under one Adam the coefficient only scales the
    critic's gradient, which Adam undoes up to its ε (pass `vf_coef=2.0` for Table 1's value);
    `VecNormalize`, callbacks and several envs work unchanged.

    `RobustPPO.load("ppo.zip")` also reads a stock PPO model, to fine-tune it with a robust estimator: its Adam
    moments carry over, the per-block inner optimizers start fresh, and the model keeps the clips it was saved with
    (pass `clip_range=float("inf"), max_grad_norm=float("inf")` to `load` for none).

    `save` writes the optimizer's state as SB3's own PPO does (one Adam state over the policy's parameters), so a
    stock `PPO.load("robust.zip")` reads a RobustPPO model (for evaluation, rl-zoo, the hub tools) and continues
    training it as SB3's PPO (the minibatch mean; the clips the RobustPPO had off stay off: they are saved as
    infinite clips, which SB3 applies as no-ops); the robust
    optimizer's own state (its per-block inner optimizers) sits beside it, under the key `"robustgrad"` of that
    state, where `RobustPPO.load` finds it and SB3's Adam ignores it.

    Args:
        policy: SB3's policy (`"MlpPolicy"`, a class).
        env: SB3's environment (an id, a `gym.Env` or a `VecEnv`).
        learning_rate: 8e-5 (Table 1's for Robust-PPO-NoClip; SB3's default 3e-4 is PPO's, with its clips), or
            SB3's schedule.
        *args: SB3's PPO's further positional arguments, in its order (`n_steps`, `batch_size`, `n_epochs`, ...).
        clip_range: keyword (or SB3's position): `None` (default: no ratio clip, the paper's) or SB3's value.
        clip_range_vf: keyword: `None` (default, as in SB3: no value clip) or SB3's value.
        max_grad_norm: keyword: `None` (default: no gradient-norm clip) or SB3's value (it then clips the
            estimate before the outer optimizer's step).
        gmom: aggregate with a robust estimator (default) or take SB3's mean (its own `loss.backward()`).
        estimator: one of `ESTIMATORS` (default `"gmom"`, Block-GMOM).
        num_blocks: blocks per minibatch of the block estimators (paper: 8; every minibatch, the last one of a
            rollout included, needs at least that many samples).
        inner: class or factory of the per-block optimizer (`RobustOptimizer`'s `inner`); default plain SGD
            with `inner_lr`.
        inner_lr: the default per-block SGD's learning rate (paper: 1.0), a finite number > 0.
        max_iter: geometric-median iterations at most (paper: 100).
        scope: `"group"` (default): separate estimates of the actor's and the critic's parameters (and of a shared
            features extractor's), the paper's choice, where actor and critic have their own optimizers and the
            critic's large value gradients cannot outvote the actor's; `"all"`: one over all parameters.
        trim: `"trimmed-mean"`: block means dropped at each end.
        clip_factor: `"clipped-mean"`: the clip norm as a multiple of the median per-sample norm.
        **kwargs: the other estimators' options by name (`huber_k`; `robustgrad.gmom.estimators.OPTIONS`), and
            SB3's PPO's other keyword arguments, with SB3's defaults (`vf_coef=0.5`: see above).
    """

    def __init__(
        self,
        policy: Any,
        env: Any,
        learning_rate: Any = 8e-5,
        *args: Any,
        gmom: bool = True,
        estimator: str = GMOM,
        num_blocks: int = 8,
        inner: Optional[Union[type[torch.optim.Optimizer], InnerFactory]] = None,
        inner_lr: float = 1.0,
        max_iter: int = 100,
        scope: Literal["group", "all"] = "group",
        trim: int = 1,
        clip_factor: float = DEFAULT_CLIP_FACTOR,
        **kwargs: Any,
    ) -> None:
        if scope not in ("group", "all"):
            raise ValueError(f"scope must be 'group' (separate actor and critic medians) or 'all', got {scope!r}")
        check_estimator(estimator)
        if (
            isinstance(inner_lr, bool)
            or not isinstance(inner_lr, (int, float))
            or not (math.isfinite(inner_lr) and inner_lr > 0)
        ):
            raise ValueError(
                f"inner_lr must be a finite number > 0 (the per-block SGD's learning rate), got {inner_lr!r}"
            )
        if inner is not None and inner_lr != 1.0:
            raise ValueError("inner_lr sets the default per-block SGD; with inner=..., give the lr in the factory")
        self.gmom = gmom
        self.estimator = estimator
        self.num_blocks = num_blocks
        self.inner = inner
        self.inner_lr = inner_lr
        self.max_iter = max_iter
        self.scope = scope
        self.trim = trim
        self.clip_factor = clip_factor
        self.estimator_options = {name: kwargs.pop(name) for name in OPTIONS if name in kwargs}
        # SB3's PPO's arguments, positional as in SB3, with the clips off by default; no ratio or gradient-norm clip
        # is an infinite one, so that a stock PPO.load of the saved model, which clips with these values, continues
        # training without them (a clip at infinity changes nothing)
        options = _PPO_ARGUMENTS.bind_partial(policy, env, learning_rate, *args, **kwargs).arguments
        for name in ("clip_range", "max_grad_norm"):
            options[name] = float("inf") if options.get(name) is None else options[name]
        options.setdefault("clip_range_vf", None)
        options.update(options.pop("kwargs", {}))
        super().__init__(**options)

    def _setup_model(self) -> None:
        super()._setup_model()
        if not self.gmom:
            return
        if check_estimator(self.estimator).kind == BLOCK:
            rollout = self.n_steps * self.n_envs
            if self.batch_size < self.num_blocks:
                raise ValueError(
                    f"batch_size={self.batch_size} is smaller than num_blocks={self.num_blocks}: each block needs a "
                    f"sample; pass batch_size >= {self.num_blocks} or num_blocks <= {self.batch_size}"
                )
            last = rollout % self.batch_size
            if 0 < last < self.num_blocks:
                raise ValueError(
                    f"a minibatch of {last} samples (n_steps × n_envs = {rollout} in minibatches of "
                    f"batch_size={self.batch_size}: the last one holds the rest) is smaller than "
                    f"num_blocks={self.num_blocks}: each block needs a sample; make n_steps × n_envs a multiple of "
                    f"batch_size, or use fewer blocks"
                )
        policy = self.policy
        groups = actor_critic_parameters(policy) if self.scope == "group" else {"all": list(policy.parameters())}
        # SB3 types optimizer_class as type[Optimizer], whose base __init__ has no lr; its subclasses take one
        outer = policy.optimizer_class(  # type: ignore[call-arg]
            [{"params": params} for params in groups.values()], lr=self.lr_schedule(1), **policy.optimizer_kwargs
        )
        if math.isfinite(self.max_grad_norm):  # SB3's clip, on the estimate the outer optimizer is about to apply
            outer.register_step_pre_hook(
                functools.partial(_clip_grad_norm, list(policy.parameters()), self.max_grad_norm)
            )
        inner = self.inner or functools.partial(torch.optim.SGD, lr=self.inner_lr)
        policy.optimizer = RobustOptimizer(
            outer,
            estimator=self.estimator,
            num_blocks=self.num_blocks,
            inner=inner,
            max_iter=self.max_iter,
            scope=self.scope,
            trim=self.trim,
            clip_factor=self.clip_factor,
            modules=policy,
            **getattr(self, "estimator_options", {}),
        )  # none in older zips

    def get_parameters(self) -> dict[str, dict]:
        """SB3's state dicts, the optimizer's as SB3's PPO writes it (class docstring)."""
        params = super().get_parameters()
        if self.gmom:
            optimizer = cast(RobustOptimizer, self.policy.optimizer)  # _setup_model's, with gmom
            params["policy.optimizer"] = _as_sb3_state(
                optimizer, list(self.policy.parameters()), params["policy.optimizer"]
            )
        return params

    def set_parameters(
        self, load_path_or_dict: Union[str, dict], exact_match: bool = True, device: Union[torch.device, str] = "auto"
    ) -> None:
        """SB3's `set_parameters`, reading the optimizer's state as
        [`get_parameters`][integrations.sb3.RobustPPO.get_parameters] writes it (or as a robust optimizer's own
        `state_dict`)."""
        params = load_path_or_dict
        if not isinstance(params, dict):
            _, params, _ = load_from_zip_file(params, device=device, load_data=False)
        state = params.get("policy.optimizer")
        if self.gmom and state is not None and "outer" not in state:
            optimizer = cast(RobustOptimizer, self.policy.optimizer)  # _setup_model's, with gmom
            params = {
                **params,
                # SB3 types the loaded state dicts as tensors; the optimizer's is a dict
                "policy.optimizer": _from_sb3_state(
                    optimizer, cast(dict[str, Any], state), list(self.policy.parameters())
                ),
            }
        super().set_parameters(params, exact_match=exact_match, device=device)

    def train(self) -> None:
        """One pass of SB3's PPO update over the rollout buffer, each minibatch step Block-GMOM's (or the mean)."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        progress = self._current_progress_remaining
        # SB3 types the clip ranges as floats or schedules: _setup_model made them schedules
        clip_range = cast(Callable[[float], float], self.clip_range)
        clip_range_vf = cast(Optional[Callable[[float], float]], self.clip_range_vf)
        clip: Optional[float] = float(clip_range(progress))
        clip = None if clip == float("inf") else clip
        clip_vf = None if clip_range_vf is None else float(clip_range_vf(progress))
        logs: dict[str, list[float]] = {
            "entropy_loss": [],
            "policy_gradient_loss": [],
            "value_loss": [],
            "clip_fraction": [],
        }
        for _ in range(self.n_epochs):
            kls: list[np.ndarray] = []  # 0-d arrays, as SB3's PPO keeps them
            stop = False
            for data in self.rollout_buffer.get(self.batch_size):
                terms = loss_terms(self, data, clip, clip_vf)
                policy_loss, entropy_loss, value_loss = terms.policy.mean(), terms.entropy.mean(), terms.value.mean()
                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss
                for key, value in (
                    ("policy_gradient_loss", policy_loss),
                    ("entropy_loss", entropy_loss),
                    ("value_loss", value_loss),
                ):
                    logs[key].append(value.item())
                if clip is not None:
                    logs["clip_fraction"].append(torch.mean((torch.abs(terms.ratio - 1) > clip).float()).item())
                with torch.no_grad():  # SB3's approximate KL, for its early stop at 1.5 target_kl
                    kls.append(torch.mean((torch.exp(terms.log_ratio) - 1) - terms.log_ratio).cpu().numpy())
                if self.target_kl is not None and kls[-1] > 1.5 * self.target_kl:
                    stop = True
                    break
                self._step(loss, terms)
            self._n_updates += 1
            if stop:
                break
        self._log(logs, kls, loss, clip, clip_vf)

    def _step(self, loss: torch.Tensor, terms: LossTerms) -> None:
        optimizer = self.policy.optimizer
        optimizer.zero_grad()
        if self.gmom:
            cast(RobustOptimizer, optimizer).backward(terms.total(self.ent_coef, self.vf_coef))
        else:
            loss.backward()
            if math.isfinite(self.max_grad_norm):
                torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
        optimizer.step()

    def _log(
        self,
        logs: dict[str, list[float]],
        kls: list[np.ndarray],
        loss: torch.Tensor,
        clip: Optional[float],
        clip_vf: Optional[float],
    ) -> None:
        """SB3's PPO training logs."""
        buffer = self.rollout_buffer
        for key, values in logs.items():
            if values:
                self.logger.record(f"train/{key}", np.mean(values))
        self.logger.record("train/approx_kl", np.mean(kls))
        self.logger.record("train/loss", loss.item())
        self.logger.record(
            "train/explained_variance", explained_variance(buffer.values.flatten(), buffer.returns.flatten())
        )
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", torch.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if clip is not None:
            self.logger.record("train/clip_range", clip)
        if clip_vf is not None:
            self.logger.record("train/clip_range_vf", clip_vf)


def _clip_grad_norm(params: list[torch.nn.Parameter], max_norm: float, *_: Any) -> None:
    torch.nn.utils.clip_grad_norm_(params, max_norm)


def _as_sb3_state(optimizer: RobustOptimizer, params: list[torch.nn.Parameter], state: dict[str, Any]) -> dict:
    """A robust optimizer's `state_dict` as SB3's PPO saves its Adam: the outer optimizer's state in one parameter
    group over `params` (the policy's parameters, in order), its own state beside it under `"robustgrad"`."""
    outer = state["outer"]
    order = [p for group in optimizer.param_groups for p in group["params"]]
    position = {id(p): i for i, p in enumerate(params)}
    groups = outer["param_groups"]
    settings = {key: value for key, value in groups[0].items() if key not in ("params", "estimator", *OPTIONS)}
    return {
        "state": {position[id(order[i])]: value for i, value in outer["state"].items()},
        "param_groups": [{**settings, "params": list(range(len(params)))}],
        "robustgrad": {
            "inner": state["inner"],
            "num_blocks": state["num_blocks"],
            "groups": [[position[id(p)] for p in group["params"]] for group in optimizer.param_groups],
        },
    }


def _from_sb3_state(optimizer: RobustOptimizer, state: dict[str, Any], params: list[torch.nn.Parameter]) -> dict:
    """The inverse of `_as_sb3_state`: the robust optimizer's `state_dict`, each group's estimator the
    optimizer's own. A stock PPO's Adam state (no `"robustgrad"` key: fine-tuning a PPO model with a robust
    estimator) keeps its moments, split into the robust optimizer's groups by the positions of their parameters
    among `params`, and the inner optimizers start fresh."""
    extra = state.get("robustgrad")
    if extra is None:
        position = {id(p): i for i, p in enumerate(params)}
        extra = {
            "inner": optimizer.state_dict()["inner"],
            "num_blocks": optimizer.num_blocks,
            "groups": [[position[id(p)] for p in group["params"]] for group in optimizer.param_groups],
        }
    settings = {key: value for key, value in state["param_groups"][0].items() if key != "params"}
    index, groups = 0, []
    saved: dict[int, Any] = {}
    for group, positions in zip(optimizer.param_groups, extra["groups"]):
        groups.append(
            {
                **settings,
                **{k: group[k] for k in ("estimator", *OPTIONS) if k in group},
                "params": list(range(index, index + len(positions))),
            }
        )
        saved.update({index + k: state["state"][pos] for k, pos in enumerate(positions) if pos in state["state"]})
        index += len(positions)
    return {
        "outer": {"state": saved, "param_groups": groups},
        "inner": extra["inner"],
        "num_blocks": extra["num_blocks"],
    }
