"""The plain-mean minibatch step with its gradients written out, in NumPy on the torch tensors' memory.

With `--aggregator mean` (PPO, PPO-NoClip, A2C, PPO-AdvClip) one minibatch step on the 64-64 tanh networks is ~2 MFLOP,
while torch's eager step (forward, autograd's backward, `clip_grad_norm_`, Adam) spends ~1 ms in per-operator
overhead. This module does the same arithmetic in NumPy (~1 µs an operator):

- the forward pass of the `_mlp` (Linear, tanh, Linear, tanh, Linear), keeping the activations;
- the gradient of the minibatch's mean loss with respect to the network's outputs: Eq. 1, Eq. 2 or the A2C objective
  through the Gaussian log-density (and the entropy bonus, which reaches the log-std only), Eq. 3 or Eq. 4 for the
  critic, with torch's conventions at the kinks (`min`/`max` ties share the gradient, `clamp` passes it on its bounds);
- back-propagation through the tanh layers, `clip_grad_norm_`'s global-norm clip and torch's Adam.

It works on NumPy views of the parameters and of the optimizer's own state (`exp_avg`, `exp_avg_sq`, `step`, created as
`torch.optim.Adam` creates them), so the torch modules and the optimizer are current after every step: checkpoints,
snapshots, the probe's hooks and a later autograd step see exactly what the step wrote. The numbers equal autograd's
to float rounding (tests/test_ppo_explicit.py); `--no-explicit-update` runs the autograd step instead.
"""

from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np
import torch
from torch import nn

from robustgrad.gmom.estimators import REFERENCE
from robustgrad.ppo.agent import LOG_SQRT_2PI, Actor, Critic, linear_views
from robustgrad.ppo.config import Args

__all__ = [
    "Adam",
    "backward",
    "clip_grad_norm",
    "forward",
    "policy_step",
    "supports",
    "surrogate_grad",
    "value_grad",
    "value_step",
]

CLIP_NORM_EPS = 1e-6
"""Added to the total norm in `torch.nn.utils.clip_grad_norm_`'s clip coefficient."""

PolicyStep = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], tuple[float, Optional[float]]]
ValueStep = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], float]


def supports(args: Args, optimizer: torch.optim.Optimizer) -> bool:
    """Whether `args` and `optimizer` are a step this module writes out: the plain mean, and a torch Adam without
    weight decay, AMSGrad or maximisation, in one parameter group (make_optimizer's)."""
    if args.aggregator != REFERENCE or not args.explicit_update or type(optimizer) is not torch.optim.Adam:
        return False
    if len(optimizer.param_groups) != 1:
        return False
    group = optimizer.param_groups[0]
    return not (group["weight_decay"] or group["amsgrad"] or group["maximize"] or group["differentiable"])


# ------------------------------------------------------------------------------------------------
# The network: forward with activations, back-propagation
# ------------------------------------------------------------------------------------------------


def forward(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> list[np.ndarray]:
    """The activations `[x, h1, h2, out]` of Linear, tanh, Linear, tanh, Linear (torch's `W` is `[out, in]`)."""
    activations = [x]
    for k, (weight, bias) in enumerate(layers):
        z = activations[-1] @ weight.T + bias
        activations.append(np.tanh(z) if k < len(layers) - 1 else z)
    return activations


def backward(
    layers: list[tuple[np.ndarray, np.ndarray]], activations: list[np.ndarray], grad_out: np.ndarray
) -> list[np.ndarray]:
    """The gradients `[dW1, db1, dW2, db2, dW3, db3]` from the loss's gradient `[N, out]` at the network's output."""
    grads: list[np.ndarray] = []
    grad = grad_out
    for k in range(len(layers) - 1, -1, -1):
        inputs = activations[k]
        grads[:0] = [grad.T @ inputs, grad.sum(axis=0)]
        if k:
            grad = (grad @ layers[k][0]) * (1.0 - inputs * inputs)  # tanh' = 1 − tanh²
    return grads


# ------------------------------------------------------------------------------------------------
# The losses' gradients at the outputs (the mean over the minibatch)
# ------------------------------------------------------------------------------------------------


def _min_share(first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The shares of d min(first, second) that reach `first` and `second` (torch: ½ each on a tie)."""
    to_first = np.where(first < second, 1.0, np.where(first == second, 0.5, 0.0)).astype(np.float32)
    return to_first, 1.0 - to_first


def surrogate_grad(
    args: Args, log_prob: np.ndarray, old_log_prob: np.ndarray, advantages: np.ndarray
) -> tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]:
    """Per-sample losses `[N]`, dℓ/d log π `[N]` and the ratios (None for A2C) of Eq. 1, Eq. 2 or the A2C objective."""
    if args.policy_objective == "log-prob":  # App. A: ℓ = −log π · Â
        return -(log_prob * advantages), -advantages, None
    ratio = np.exp(log_prob - old_log_prob)
    if args.ratio_clip is None:  # Eq. 1: ℓ = −ρ Â, dℓ/d log π = −Â ρ
        return -(ratio * advantages), -advantages * ratio, ratio
    low, high = 1.0 - args.ratio_clip, 1.0 + args.ratio_clip  # Eq. 2: ℓ = −min(ρ Â, clip(ρ) Â)
    unclipped, clipped = ratio * advantages, np.clip(ratio, low, high) * advantages
    to_unclipped, to_clipped = _min_share(unclipped, clipped)
    inside = ((ratio >= low) & (ratio <= high)).astype(np.float32)
    return -np.minimum(unclipped, clipped), -advantages * (to_unclipped + to_clipped * inside) * ratio, ratio


def value_grad(
    args: Args, values: np.ndarray, old_values: np.ndarray, targets: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample losses `[N]` and dℓ/dV `[N]` of Eq. 3, or of Eq. 4 with `args.value_clip`, times c."""
    error = values - targets
    if args.value_clip is None:  # Eq. 3: ℓ = c (V − V_trg)²
        return args.value_coef * error * error, args.value_coef * 2.0 * error
    change = values - old_values  # Eq. 4: ℓ = c max((V − V_trg)², (clip(V, V_old ± ε) − V_trg)²)
    clipped_error = old_values + np.clip(change, -args.value_clip, args.value_clip) - targets
    plain, clipped = error * error, clipped_error * clipped_error
    to_clipped, to_plain = _min_share(-clipped, -plain)  # max(a, b) = −min(−a, −b)
    inside = ((change >= -args.value_clip) & (change <= args.value_clip)).astype(np.float32)
    grad = 2.0 * (to_plain * error + to_clipped * inside * clipped_error)
    return args.value_coef * np.maximum(plain, clipped), args.value_coef * grad


# ------------------------------------------------------------------------------------------------
# The update: clip_grad_norm_, Adam
# ------------------------------------------------------------------------------------------------


def clip_grad_norm(grad: np.ndarray, max_norm: Optional[float]) -> None:
    """`torch.nn.utils.clip_grad_norm_` in place on the flat gradient: scale by max_norm / (‖g‖ + 1e-6) where that is
    below 1."""
    if max_norm is None:
        return
    coefficient = max_norm / (math.sqrt(float(np.dot(grad, grad))) + CLIP_NORM_EPS)
    if coefficient < 1.0:
        grad *= np.float32(coefficient)


class Adam:
    """torch's Adam for an optimizer's parameters, its moments held in two flat arrays that the optimizer's state
    tensors view (created as `torch.optim.Adam` creates them where absent, copied in where present).

    Args:
        optimizer: a `torch.optim.Adam` with one parameter group (`supports`).
        params: its parameters, in the order of the flat gradient.
    """

    def __init__(self, optimizer: torch.optim.Optimizer, params: list[nn.Parameter]) -> None:
        (self.group,) = optimizer.param_groups
        sizes = [p.numel() for p in params]
        self.exp_avg, self.exp_avg_sq = np.zeros(sum(sizes), np.float32), np.zeros(sum(sizes), np.float32)
        self.params, self.steps = [], []
        offset = 0
        for p, size in zip(params, sizes):
            state, span = optimizer.state[p], slice(offset, offset + size)
            if not state:  # torch.optim.Adam's _init_group: a float32 0-d step and zeroed moments
                state["step"] = torch.zeros((), dtype=torch.float32)
                state["exp_avg"], state["exp_avg_sq"] = torch.zeros_like(p), torch.zeros_like(p)
            for key, flat in (("exp_avg", self.exp_avg), ("exp_avg_sq", self.exp_avg_sq)):
                flat[span] = state[key].reshape(-1).numpy()
                state[key] = torch.from_numpy(flat[span]).view_as(p)
            self.steps.append(state["step"].numpy())
            self.params.append((p.detach().numpy(), span))
            offset += size

    def step(self, grad: np.ndarray) -> None:
        """One Adam step with the flat gradient `grad`; lr, betas and eps read from the group at every step."""
        beta1, beta2 = self.group["betas"]
        for step in self.steps:
            step += 1.0
        t = float(self.steps[0])
        self.exp_avg += (1.0 - beta1) * (grad - self.exp_avg)  # torch: exp_avg.lerp_(grad, 1 − β1)
        self.exp_avg_sq *= beta2
        self.exp_avg_sq += (1.0 - beta2) * (grad * grad)
        denom = np.sqrt(self.exp_avg_sq) / math.sqrt(1.0 - beta2**t) + self.group["eps"]
        change = (self.group["lr"] / (1.0 - beta1**t)) * self.exp_avg / denom
        for param, span in self.params:
            param -= change[span].reshape(param.shape)


# ------------------------------------------------------------------------------------------------
# The two steps
# ------------------------------------------------------------------------------------------------


def policy_step(args: Args, actor: Actor, optimizer: torch.optim.Optimizer) -> PolicyStep:
    """The actor's step on a minibatch `(obs, actions, old_log_prob, advantages)` → (mean loss, ratio-clip fraction
    (None without a ratio clip))."""
    layers = linear_views(actor.mean)
    log_std = actor.log_std.detach().numpy()
    params = [*actor.mean.parameters(), actor.log_std]  # W1, b1, …, b3, then log σ: the gradients' order
    adam = Adam(optimizer, params)

    def step(
        obs: torch.Tensor, actions: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor
    ) -> tuple[float, Optional[float]]:
        activations = forward(layers, obs.numpy())
        inv_std = np.exp(-log_std)
        z = (actions.numpy() - activations[-1]) * inv_std
        log_prob = -(0.5 * z * z + log_std + np.float32(LOG_SQRT_2PI)).sum(-1)  # Gaussian log-density
        losses, d_log_prob, ratio = surrogate_grad(args, log_prob, old_log_prob.numpy(), advantages.numpy())
        entropy = (log_std + np.float32(0.5 + LOG_SQRT_2PI)).sum()
        weight = (d_log_prob / len(losses))[:, None]
        grads = backward(layers, activations, weight * z * inv_std)  # d log π/dμ = z/σ
        # d log π/d log σ = z² − 1; the bonus −κ H reaches the log-std only (dH/d log σ = 1)
        grads.append((weight * (z * z - 1.0)).sum(0) - np.float32(args.ent_coef))
        grad = np.concatenate([g.ravel() for g in grads])
        clip_grad_norm(grad, args.max_grad_norm)
        adam.step(grad)
        clip_fraction = None
        if ratio is not None and args.ratio_clip is not None:
            clip_fraction = float((np.abs(ratio - 1.0) > args.ratio_clip).mean())
        return float(losses.mean()) - args.ent_coef * float(entropy), clip_fraction

    return step


def value_step(args: Args, critic: Critic, optimizer: torch.optim.Optimizer) -> ValueStep:
    """The critic's step on a minibatch `(obs, old values, targets)` → its mean loss."""
    layers = linear_views(critic.value)
    params = list(critic.value.parameters())
    adam = Adam(optimizer, params)

    def step(obs: torch.Tensor, old_values: torch.Tensor, targets: torch.Tensor) -> float:
        activations = forward(layers, obs.numpy())
        losses, d_values = value_grad(args, activations[-1][:, 0], old_values.numpy(), targets.numpy())
        grad = np.concatenate([g.ravel() for g in backward(layers, activations, (d_values / len(losses))[:, None])])
        clip_grad_norm(grad, args.max_grad_norm)
        adam.step(grad)
        return float(losses.mean())

    return step
