"""Separate actor and critic networks, and the diagonal-Gaussian formulas the loop needs.

Actor: obs → 64 → tanh → 64 → tanh → action mean, with a state-independent log-std parameter.
Critic: obs → 64 → tanh → 64 → tanh → V(s). Orthogonal initialisation with gain √2 for hidden
layers, 0.01 for the actor's head (near-zero initial means) and 1.0 for the critic's head.

The Gaussian log-density, entropy and KL are written out instead of going through
`torch.distributions.Normal`: it keeps the rollout's per-step work to one forward pass and
avoids building distribution objects in the hot path.

The rollout reads the frozen policy through `numpy_mean`: μ(s) in NumPy on a copy of the
weights taken once per iteration, a fifth of the cost of a torch forward for one observation.
"""

from __future__ import annotations

import math
from typing import Callable, Iterable, cast

import numpy as np
import torch
from torch import nn

__all__ = [
    "Actor",
    "Critic",
    "gaussian_entropy",
    "gaussian_kl",
    "gaussian_log_prob",
    "layer_init",
    "linear_views",
    "numpy_mean",
]

HIDDEN_GAIN = math.sqrt(2.0)
"""Orthogonal-init gain of the tanh hidden layers."""
ACTOR_HEAD_GAIN = 0.01
"""Orthogonal-init gain of the actor's output layer (initial means close to 0)."""
CRITIC_HEAD_GAIN = 1.0
"""Orthogonal-init gain of the critic's output layer."""

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
"""½ log 2π, the Gaussian log-density's constant (the written-out step, explicit.py, shares it)."""


def layer_init(layer: nn.Linear, gain: float = HIDDEN_GAIN) -> nn.Linear:
    """Orthogonal weights with `gain`, zero bias; returns the layer."""
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def _mlp(in_dim: int, out_dim: int, hidden: int, head_gain: float) -> nn.Sequential:
    return nn.Sequential(
        layer_init(nn.Linear(in_dim, hidden)),
        nn.Tanh(),
        layer_init(nn.Linear(hidden, hidden)),
        nn.Tanh(),
        layer_init(nn.Linear(hidden, out_dim), head_gain),
    )


def linear_views(mlp: nn.Sequential) -> list[tuple[np.ndarray, np.ndarray]]:
    """NumPy views `(W, b)` of the Linear layers of an `_mlp` (its other layers are its tanh), `W` as `[out, in]`:
    they share the parameters' memory, so writes through them are torch's parameters' values."""
    kinds = [type(layer) for layer in mlp]
    if kinds[1::2] != [nn.Tanh] * (len(mlp) // 2) or any(kind is not nn.Linear for kind in kinds[::2]):
        raise TypeError(f"expected Linear layers with Tanh between them, got {[kind.__name__ for kind in kinds]}")
    linears = cast(Iterable[nn.Linear], mlp[::2])  # a slice of a Sequential is a Sequential: the Linear layers
    return [(layer.weight.detach().numpy(), layer.bias.detach().numpy()) for layer in linears]


def numpy_mean(actor: "Actor") -> Callable[[np.ndarray], np.ndarray]:
    """μ(s) of the actor's current weights as a NumPy function `[E, obs_dim] → [E, act_dim]`.

    The weights are copied now: later updates of the actor do not reach the function (the rollout's
    sampling policy π₀ is frozen). float32 in, float32 out; equal to `actor(obs)` up to rounding.
    """
    *hidden, (w_out, b_out) = [(w.T.copy(), b.copy()) for w, b in linear_views(actor.mean)]

    def mean(obs: np.ndarray) -> np.ndarray:
        for w, b in hidden:
            obs = np.tanh(np.dot(obs, w) + b)  # np.dot: ~1 µs less than `@` per product on one observation
        return np.dot(obs, w_out) + b_out

    return mean


class Actor(nn.Module):
    """Gaussian policy π(a|s) = N(μ(s), diag(exp(log_std))²).

    Args:
        obs_dim: observation size.
        act_dim: action size.
        hidden: width of the two hidden layers.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.mean = _mlp(obs_dim, act_dim, hidden, ACTOR_HEAD_GAIN)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Action means μ(s): `[N, obs_dim] → [N, act_dim]`."""
        return self.mean(obs)


class Critic(nn.Module):
    """State-value function V(s).

    Args:
        obs_dim: observation size.
        hidden: width of the two hidden layers.
    """

    def __init__(self, obs_dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.value = _mlp(obs_dim, 1, hidden, CRITIC_HEAD_GAIN)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Values: `[N, obs_dim] → [N]`."""
        return self.value(obs).squeeze(-1)


def gaussian_log_prob(action: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    r"""Log-density of a diagonal Gaussian, summed over action dimensions: `[N, A] → [N]`.

    $$
    \log \pi(a|s) = -\sum_j \Big[ \tfrac12 \big(\tfrac{a_j - \mu_j}{\sigma_j}\big)^2
          + \log \sigma_j + \tfrac12 \log 2\pi \Big]
    $$
    """
    log_std = log_std.expand_as(mean)  # one expand: per-sample log-std gradients from one backward (grad_sample)
    z = (action - mean) * torch.exp(-log_std)
    return -(0.5 * z.square() + log_std + LOG_SQRT_2PI).sum(-1)


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    r"""Entropy of a diagonal Gaussian: log-std `[A]` → a scalar, or `[N, A]` → `[N]` (per state).

    $$
    H = \sum_j \big(\log \sigma_j + \tfrac12 + \tfrac12 \log 2\pi\big)
    $$
    """
    return (log_std + 0.5 + LOG_SQRT_2PI).sum(-1)


def gaussian_kl(
    mean_p: torch.Tensor, log_std_p: torch.Tensor, mean_q: torch.Tensor, log_std_q: torch.Tensor
) -> torch.Tensor:
    r"""KL(p ‖ q) of two diagonal Gaussians per state: means `[N, A]`, log-stds `[A]` → `[N]`.

    $$
    \mathrm{KL}(p\|q) = \sum_j \Big[ \log\tfrac{\sigma_{q,j}}{\sigma_{p,j}}
          + \frac{\sigma_{p,j}^2 + (\mu_{p,j} - \mu_{q,j})^2}{2\sigma_{q,j}^2} - \tfrac12 \Big]
    $$
    """
    var_p, var_q = torch.exp(2.0 * log_std_p), torch.exp(2.0 * log_std_q)
    return (log_std_q - log_std_p + (var_p + (mean_p - mean_q).square()) / (2.0 * var_q) - 0.5).sum(-1)
