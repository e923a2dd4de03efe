"""The one configuration of the reference PPO, and its presets.

Every variant of the paper is a preset of `Args` (never a copy of the training loop):

=====================  ==========================================================================
preset                 what differs from `ppo` (paper Table 1)
=====================  ==========================================================================
`ppo`                ratio clip 0.2 (Eq. 2), value clip 0.2 (Eq. 4), grad-norm clip 0.5, lr 3e-4
`ppo-noclip`         none of the three clippings (Eq. 1 and Eq. 3), lr 8e-5
`robust-ppo-noclip`  `ppo-noclip` with Block-GMOM (Alg. 1) on the actor and on the critic,
                       SGD (lr 1) per block, Adam outside, 8 blocks, 100 Weiszfeld iterations
`a2c`                actor-critic loss −log π(a|s)·Â (App. A), no importance ratio, one pass:
                       one epoch of the batch in 32 minibatches per network, so that every sample
                       is used exactly once and the probe sees 64-sample minibatches like PPO's;
                       lr 3e-4 and grad-norm clip 0.5 (OpenAI Baselines' A2C; the paper gives none)
`ppo-advclip`        `ppo` with advantage clipping (Sec. 4.1), automatic lower threshold
=====================  ==========================================================================

All presets: 2048 steps per iteration, 32 minibatches (64 samples), 10 value epochs and 10 policy
epochs, GAE(γ = 0.99, λ = 0.95), normalised advantages, value-loss coefficient 2.0, entropy 0.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Optional, TypeAlias, Union

import tyro

from robustgrad.gmom.estimators import (
    BLOCK,
    DEFAULT_CLIP_FACTOR,
    ESTIMATORS,
    GMOM,
    MEAN,
    OPTIONS,
    REFERENCE,
    options_of,
)

__all__ = ["ALGOS", "PRESETS", "Args", "ConfigError", "estimator_options", "preset", "validate"]

Algo = Literal["ppo", "ppo-noclip", "robust-ppo-noclip", "a2c", "ppo-advclip"]
# the table's names, --aggregator's choices: tyro reads this Literal at run time; mypy cannot see its values
Aggregator: TypeAlias = Literal[tuple(ESTIMATORS)]  # type: ignore[valid-type]  # built from the table at run time

_ITERATION_LIST = tyro.constructors.PrimitiveConstructorSpec(
    nargs=1,
    metavar="I1,I2,...",
    instance_from_str=lambda args: tuple(int(item) for item in args[0].split(",") if item.strip()),
    is_instance=lambda value: isinstance(value, tuple) and all(isinstance(item, int) for item in value),
    str_from_instance=lambda value: [",".join(str(item) for item in value)],
)


# The fields' docstrings are --help's text, which tyro prints with their line breaks: each stays one line (noqa: E501).
@dataclass
class Args:
    """Train the reference PPO (Garg et al., ICML 2021) on a Gymnasium task. `robustgrad-ppo --list-envs` lists the
    MuJoCo and dm-control tasks."""

    # --- the run ---
    env: str = "HalfCheetah-v5"
    """Environment id: a Gymnasium MuJoCo task, a dm-control suite task dm_control/<domain>-<task>-v0, or any registered Gymnasium id (`--list-envs` lists the first two)."""  # noqa: E501
    algo: Algo = "ppo"
    """Preset: ppo, ppo-noclip, robust-ppo-noclip, a2c or ppo-advclip (sets the defaults below)."""
    total_steps: int = 1_000_000
    """Environment steps to train for (whole iterations: rounded down to a multiple of steps-per-iteration)."""
    seed: int = 1
    """Seed of torch, numpy, Python's random and the environments."""
    run_dir: Optional[str] = None
    """Run directory (config, metrics, checkpoint, TensorBoard); default runs/<env>__<algo>__<seed>."""
    resume: bool = False
    """Continue the run in run-dir from its checkpoint (a run-dir that holds no run is an error; a finished run says so and exits 0)."""  # noqa: E501
    torch_threads: int = 1
    """torch.set_num_threads: one thread is fastest for these small networks."""

    # --- analysis (App. E) ---
    probe: bool = False
    """Record on-policy gradient tail reports (actor and critic) to tails.jsonl every probe-every iterations."""
    probe_every: int = 10
    """On-policy probe period in iterations (App. E: every 10th iteration)."""
    probe_offpolicy_at: Annotated[tuple[int, ...], _ITERATION_LIST] = ()
    """Iterations at which every value and policy step records a tail report (App. E off-policy protocol)."""
    snapshot_every: int = 0
    """Keep the state at the start of the update of iterations 1, 1 + snapshot-every, ... (networks, optimizers, RNG, batch) in snapshots/, so that robustgrad-offpolicy can run the off-policy protocol on stages chosen after the run (0: none)."""  # noqa: E501

    # --- rollout ---
    num_envs: int = 1
    """Environment copies stepped in a SyncVectorEnv."""
    steps_per_iteration: int = 2048
    """Environment steps per iteration, summed over the copies (must be a multiple of num-envs)."""
    normalize_obs: bool = True
    """Running mean/std observation normalisation (Gymnasium NormalizeObservation)."""
    obs_clip: Optional[float] = 10.0
    """Clip normalised observations to ±obs-clip (None: no clipping)."""
    normalize_reward: bool = True
    """Scale rewards by the running std of the discounted return (Gymnasium NormalizeReward, gamma)."""
    reward_clip: Optional[float] = 10.0
    """Clip scaled rewards to ±reward-clip (None: no clipping)."""

    # --- advantages ---
    gamma: float = 0.99
    """Discount factor γ."""
    gae_lambda: float = 0.95
    """GAE parameter λ."""
    norm_adv: bool = True
    """Normalise advantages over the batch: Â = (A − mean) / (std + 1e-8) (App. A)."""
    adv_clip_lower: Optional[Union[float, Literal["auto"]]] = None
    """Clip the GAE advantages (before normalisation) below this value, or 'auto' (median − 4·1.4826·MAD)
    for the automatic threshold (Sec. 4.1; None: off). The critic's targets use the unclipped advantages."""

    # --- losses ---
    policy_objective: Literal["ratio", "log-prob"] = "ratio"
    """ratio: importance-weighted surrogate ρ·Â (Eq. 1/2); log-prob: A2C's log π(a|s)·Â (App. A)."""
    ratio_clip: Optional[float] = 0.2
    """PPO's ratio clipping ε (Eq. 2); None: unclipped surrogate (Eq. 1)."""
    value_clip: Optional[float] = 0.2
    """Value clipping ε around the sampling-time values (Eq. 4); None: plain regression (Eq. 3)."""
    value_coef: float = 2.0
    """Value-loss coefficient c."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient."""

    # --- optimisation ---
    learning_rate: float = 3e-4
    """Adam learning rate (the same for actor and critic)."""
    adam_eps: float = 1e-5
    """Adam epsilon."""
    num_minibatches: int = 32
    """Minibatches per epoch (2048 / 32 = 64 samples each)."""
    value_epochs: int = 10
    """Epochs of the value phase (critic steps) per iteration."""
    policy_epochs: int = 10
    """Epochs of the policy phase (actor steps) per iteration; 20 or 30 for the off-policy ablation (Sec. 4.2)."""
    anneal_lr: bool = False
    """Anneal the learning rate linearly to 0 over the run, lr·(1 − (iteration − 1)/iterations), as the code base whose configuration Table 1 matches does (MadryLab/implementation-matters, src/MuJoCo.json; Table 1 does not say: off)."""  # noqa: E501
    explicit_update: bool = True
    """With --aggregator mean, each minibatch step runs in NumPy with its gradients written out (robustgrad.ppo.explicit: the same numbers as autograd's to float rounding, ~5x faster on these networks); --no-explicit-update runs torch autograd's step (debugging)."""  # noqa: E501
    max_grad_norm: Optional[float] = 0.5
    """Clip each network's gradient to this global L2 norm (None: no clipping)."""
    aggregator: Aggregator = REFERENCE
    """The minibatch gradient, on actor and critic separately (robustgrad.gmom.estimators.ESTIMATORS): mean; gmom (Block-GMOM, Sec. 5, Alg. 1); coordinate-median, trimmed-mean or huber (Huber M-estimate) of the block means; clipped-mean (per-sample gradients clipped at clip-factor × their median norm)."""  # noqa: E501
    log_std_aggregator: Literal["same", "mean"] = "same"
    """The actor's state-independent log-std: the same aggregator as its network, or the plain mean (its own parameter group)."""  # noqa: E501
    gmom_blocks: int = 8
    """Number of blocks b of the block aggregators (gmom, coordinate-median, trimmed-mean)."""
    gmom_max_iter: int = 100
    """GMOM: Weiszfeld iterations."""
    gmom_inner_lr: float = 1.0
    """Learning rate of the per-block SGD optimizer of the block aggregators."""
    trim: int = 1
    """trimmed-mean: block means dropped at each end (2·trim < gmom-blocks)."""
    clip_factor: float = DEFAULT_CLIP_FACTOR
    """clipped-mean: the clip norm as a multiple of the minibatch's median per-sample gradient norm."""


_NOCLIP: dict[str, Any] = dict(ratio_clip=None, value_clip=None, max_grad_norm=None, learning_rate=8e-5)

PRESETS: dict[str, Args] = {
    "ppo": Args(algo="ppo"),
    "ppo-noclip": Args(algo="ppo-noclip", **_NOCLIP),
    "robust-ppo-noclip": Args(algo="robust-ppo-noclip", aggregator=GMOM, **_NOCLIP),
    "a2c": Args(
        algo="a2c",
        policy_objective="log-prob",
        ratio_clip=None,
        value_clip=None,
        value_epochs=1,
        policy_epochs=1,
    ),
    "ppo-advclip": Args(algo="ppo-advclip", adv_clip_lower="auto"),
}
"""The paper's variants, keyed by `--algo`."""

ALGOS: tuple[str, ...] = tuple(PRESETS)


class ConfigError(ValueError):
    """A configuration that cannot run (the message names the option and its value)."""


def preset(algo: str, **overrides: Any) -> Args:
    """A fresh copy of preset `algo` with `overrides` applied.

    Examples:
        >>> preset("ppo-noclip", env="Hopper-v5").learning_rate
        8e-05
    """
    if algo not in PRESETS:
        raise ConfigError(f"unknown algo {algo!r}; choose one of {', '.join(ALGOS)}")
    return dataclasses.replace(PRESETS[algo], **overrides)


_FLAGS = {"max_iter": "gmom_max_iter"}
"""The fields of `Args` of the estimators' options whose names differ from the option's."""


def estimator_options(args: Args) -> dict[str, Any]:
    """The estimators' options that `args` sets (an option without a field of its name keeps its default)."""
    fields = {field.name for field in dataclasses.fields(Args)}
    return {name: getattr(args, _FLAGS.get(name, name)) for name in OPTIONS if _FLAGS.get(name, name) in fields}


def validate(args: Args) -> None:
    """Raise `ConfigError` (one line, naming the option and its value) for a configuration that cannot run."""
    if args.algo not in PRESETS:
        raise ConfigError(f"unknown algo {args.algo!r}; choose one of {', '.join(ALGOS)}")
    positive = (
        "total_steps",
        "steps_per_iteration",
        "num_envs",
        "num_minibatches",
        "torch_threads",
        "probe_every",
        "value_epochs",
        "policy_epochs",
        "learning_rate",
        "adam_eps",
        "gmom_blocks",
        "gmom_max_iter",
        "gmom_inner_lr",
    )
    for name in positive:
        value = getattr(args, name)
        if value <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be positive, got {value}")
    if args.steps_per_iteration % args.num_envs:
        raise ConfigError(
            f"--steps-per-iteration ({args.steps_per_iteration}) must be a multiple of --num-envs ({args.num_envs})"
        )
    if args.steps_per_iteration % args.num_minibatches:
        raise ConfigError(
            f"--steps-per-iteration ({args.steps_per_iteration}) must be a multiple of "
            f"--num-minibatches ({args.num_minibatches})"
        )
    if args.total_steps < args.steps_per_iteration:
        raise ConfigError(
            f"--total-steps ({args.total_steps}) is less than one iteration "
            f"(--steps-per-iteration {args.steps_per_iteration})"
        )
    if not 0.0 <= args.gamma <= 1.0 or not 0.0 <= args.gae_lambda <= 1.0:
        raise ConfigError(f"--gamma ({args.gamma}) and --gae-lambda ({args.gae_lambda}) must lie in [0, 1]")
    for name in ("ratio_clip", "value_clip", "max_grad_norm", "obs_clip", "reward_clip"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be positive or None, got {value}")
    if args.policy_objective == "log-prob" and args.ratio_clip is not None:
        raise ConfigError("--ratio-clip needs --policy-objective ratio (the log-prob objective has no ratio)")
    kind = ESTIMATORS[args.aggregator].kind
    if kind != MEAN and args.max_grad_norm is not None:
        raise ConfigError(f"--aggregator {args.aggregator} replaces gradient clipping: pass --max-grad-norm None")
    if kind == BLOCK:
        minibatch = args.steps_per_iteration // args.num_minibatches
        if minibatch < args.gmom_blocks:
            raise ConfigError(f"--gmom-blocks ({args.gmom_blocks}) exceeds the minibatch size ({minibatch})")
    given = estimator_options(args)
    for name in ESTIMATORS[args.aggregator].options:
        try:
            options_of(args.aggregator, {name: given.get(name, OPTIONS[name].default)}, args.gmom_blocks)
        except ValueError as exc:
            flag = _FLAGS.get(name, name).replace("_", "-")
            raise ConfigError(
                f"--{flag} {given.get(name)} does not fit --aggregator {args.aggregator}: {exc}"
            ) from None
    if args.log_std_aggregator == "mean" and kind == MEAN:
        raise ConfigError(
            "--log-std-aggregator mean sets the log-std apart from a robust --aggregator; with "
            "--aggregator mean every parameter already takes the mean"
        )
    if args.snapshot_every < 0:
        raise ConfigError(f"--snapshot-every must be 0 (no snapshots) or positive, got {args.snapshot_every}")
    if any(iteration < 1 for iteration in args.probe_offpolicy_at):
        raise ConfigError(f"--probe-offpolicy-at iterations count from 1, got {list(args.probe_offpolicy_at)}")
