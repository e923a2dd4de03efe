"""Per-sample losses of the paper (Sec. 2, App. A): each returns a `[N]` vector, not reduced.

Both aggregators share them: the plain presets average the vector and backpropagate, Block-GMOM
(`GMOMOptimizer.backward`) takes the vector itself. Objectives that the paper maximises are
negated here so that every function is a loss to minimise.
"""

from __future__ import annotations

import torch

from robustgrad.ppo.config import Args

__all__ = [
    "a2c_policy_loss",
    "clipped_surrogate_loss",
    "clipped_value_loss",
    "policy_loss",
    "ratio_surrogate_loss",
    "value_loss",
    "value_regression_loss",
]


def ratio_surrogate_loss(ratio: torch.Tensor, advantages: torch.Tensor) -> torch.Tensor:
    r"""Importance-weighted surrogate of PPO-NoClip, negated.

    Eq. 1:  $\ell_i = -\rho_i \hat A_i$, with $\rho_i = \pi_\theta(a_i|s_i) / \pi_0(a_i|s_i)$.
    """
    return -(ratio * advantages)


def clipped_surrogate_loss(ratio: torch.Tensor, advantages: torch.Tensor, epsilon: float) -> torch.Tensor:
    r"""PPO's clipped surrogate, negated.

    Eq. 2:  $\ell_i = -\min\big(\rho_i \hat A_i,\ \mathrm{clip}(\rho_i, 1-\epsilon, 1+\epsilon)\, \hat A_i\big)$.
    """
    return -torch.min(ratio * advantages, torch.clamp(ratio, 1.0 - epsilon, 1.0 + epsilon) * advantages)


def a2c_policy_loss(log_prob: torch.Tensor, advantages: torch.Tensor) -> torch.Tensor:
    r"""The naive actor-critic (A2C) objective, negated: no importance ratio.

    App. A, Eq. (aA2C):  $\ell_i = -\log \pi_\theta(a_i|s_i)\, \hat A_i$.
    """
    return -(log_prob * advantages)


def value_regression_loss(values: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    r"""Regression of the critic to its targets.

    Eq. 3:  $\ell_i = \big(V_\theta(s_i) - V_{trg}(s_i)\big)^2$.
    """
    return (values - targets).square()


def clipped_value_loss(
    values: torch.Tensor, old_values: torch.Tensor, targets: torch.Tensor, epsilon: float
) -> torch.Tensor:
    r"""PPO's clipped value objective around the sampling-time values $V_{\theta_{t-1}}$.

    Eq. 4:  $\ell_i = \max\Big\{\big(V_\theta(s_i) - V_{trg}\big)^2,\
    \big(\mathrm{clip}(V_\theta(s_i), V_{\theta_{t-1}}(s_i) - \epsilon, V_{\theta_{t-1}}(s_i) + \epsilon)
    - V_{trg}\big)^2\Big\}$.
    """
    clipped = old_values + torch.clamp(values - old_values, -epsilon, epsilon)
    return torch.max((values - targets).square(), (clipped - targets).square())


def policy_loss(
    args: Args,
    log_prob: torch.Tensor,
    old_log_prob: torch.Tensor,
    advantages: torch.Tensor,
    entropy: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The configured actor loss per sample, and the likelihood ratios ρ.

    `args.policy_objective` picks Eq. 1/2 (`"ratio"`; Eq. 2 when `args.ratio_clip` is set) or
    the A2C objective (`"log-prob"`); the entropy bonus `args.ent_coef · H` is subtracted
    (`entropy`: a scalar, or `[N]` per state).
    """
    ratio = torch.exp(log_prob - old_log_prob)
    if args.policy_objective == "log-prob":
        loss = a2c_policy_loss(log_prob, advantages)
    elif args.ratio_clip is None:
        loss = ratio_surrogate_loss(ratio, advantages)
    else:
        loss = clipped_surrogate_loss(ratio, advantages, args.ratio_clip)
    return loss - args.ent_coef * entropy, ratio


def value_loss(args: Args, values: torch.Tensor, old_values: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """The configured critic loss per sample, times the value-loss coefficient c (Eq. 3, or Eq. 4 when
    `args.value_clip` is set)."""
    if args.value_clip is None:
        loss = value_regression_loss(values, targets)
    else:
        loss = clipped_value_loss(values, old_values, targets, args.value_clip)
    return args.value_coef * loss
