"""The gradient-distribution analysis of App. E, recorded inside the PPO loop.

- **On-policy** (`--probe`): every `probe_every`-th iteration, before any update, on the first
  minibatch (64 samples) with both networks frozen: a tail report of the actor's per-sample loss
  (scalars: advantage, ratio) and of the critic's (scalar: the raw advantage R̂ - V). The probe splits each
  scalar by sign, which gives the paper's negative vs positive advantages.
- **Off-policy** (`--probe-offpolicy-at I1,I2,...`): at those iterations, a report before every
  one of the `epochs × minibatches` (320) critic steps and actor steps, on that step's minibatch.
- **Progressive heuristics** (Sec. 4.3): in an unclipped configuration (PPO-NoClip, or
  Robust-PPO-NoClip), each off-policy step also records the gradients recomputed with PPO's
  heuristics added one at a time, using the `ppo` preset's values: ratio clipping (actor, Eq. 2,
  ε = 0.2) or value clipping (critic, Eq. 4, ε = 0.2), then gradient clipping on top (norm 0.5).
  Gradient clipping is applied to each sample's gradient: clipping the minibatch mean would scale
  every sample alike and leave the tail statistics unchanged. The update itself still uses the
  unclipped loss.

Each report is one line of tails.jsonl: `iteration`, `phase` (`"on-policy"` /
`"off-policy"`), `step` (index of the network's optimizer step in that iteration, 0 for
on-policy), `network` (`"actor"` / `"critic"`), `variant` (`"update"` for the loss the run
optimises; `"ratio-clip"`, `"value-clip"`, `"ratio-clip+grad-clip"`, `"value-clip+grad-clip"`
for the progressive analysis), then the probe's `TailReport.to_dict()` fields.
"""

from __future__ import annotations

from typing import Any, Callable, Optional, cast

import torch

from robustgrad.ppo.agent import Actor, Critic, gaussian_entropy, gaussian_log_prob
from robustgrad.ppo.config import PRESETS, Args
from robustgrad.ppo.losses import clipped_surrogate_loss, clipped_value_loss, policy_loss, value_loss
from robustgrad.probe import GradientTailProbe

__all__ = ["TailProtocol"]


class TailProtocol:
    """Tail reports of the actor's and the critic's per-sample gradients for the loop (module docstring).

    Args:
        args: the run's configuration.
        actor: the policy network.
        critic: the value network.
    """

    def __init__(self, args: Args, actor: Actor, critic: Critic) -> None:
        self.args = args
        self.actor = actor
        self.critic = critic
        self.progressive = (
            args.policy_objective == "ratio"
            and args.ratio_clip is None
            and args.value_clip is None
            and args.max_grad_norm is None
        )
        self.heuristics = PRESETS["ppo"]
        self._actor_probe: Optional[GradientTailProbe] = None
        self._critic_probe: Optional[GradientTailProbe] = None
        self.iteration = 0
        self.on_policy_due = self.off_policy_due = False
        self._records: list[dict[str, Any]] = []

    # --- the loop's hooks: the training loop calls them at every iteration and step; they measure when due ---

    def begin(self, iteration: int, *, on_policy: Optional[bool] = None, off_policy: Optional[bool] = None) -> None:
        """Start `iteration`: on-policy reports are due every `probe_every`-th iteration with `--probe`,
        off-policy ones at `--probe-offpolicy-at` (or as given)."""
        self.iteration = iteration
        self.on_policy_due = (
            self.args.probe and (iteration - 1) % self.args.probe_every == 0 if on_policy is None else on_policy
        )
        self.off_policy_due = iteration in self.args.probe_offpolicy_at if off_policy is None else off_policy
        self._records = []

    def before_value_epoch(self, epoch: int, first: torch.Tensor, batch: Any) -> None:
        """The on-policy reports, before the first critic step (`first`: the indices of epoch 0's first
        minibatch; `batch`: the iteration's `Batch`)."""
        if epoch == 0 and self.on_policy_due:
            self._records += self.on_policy(
                self.iteration,
                batch.obs[first],
                batch.actions[first],
                batch.old_log_prob[first],
                batch.advantages[first],
                batch.values[first],
                batch.returns[first],
            )

    def before_critic_step(self, step: int, obs: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor) -> None:
        if self.off_policy_due:
            self._records += self.critic_step(self.iteration, step, obs, old_values, returns)

    def before_actor_step(
        self, step: int, obs: torch.Tensor, actions: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor
    ) -> None:
        if self.off_policy_due:
            self._records += self.actor_step(self.iteration, step, obs, actions, old_log_prob, advantages)

    def end(self) -> list[dict[str, Any]]:
        """The iteration's tail records (the probes closed after an off-policy iteration)."""
        if self.off_policy_due:
            self.release()
        records, self._records = self._records, []
        return records

    # --- the reports ---

    def _probes(self) -> tuple[GradientTailProbe, GradientTailProbe]:
        """The two probes, built on first use after `release` (their directions are seeded, so a
        rebuilt probe tests the same ones)."""
        if self._actor_probe is None or self._critic_probe is None:
            self._actor_probe = GradientTailProbe(self.actor)
            self._critic_probe = GradientTailProbe(self.critic)
        return self._actor_probe, self._critic_probe

    def release(self) -> None:
        """Close the probes: their engines record every training forward until the next measurement,
        so they are kept only while an iteration is being measured."""
        for probe in (self._actor_probe, self._critic_probe):
            if probe is not None:
                probe.close()
        self._actor_probe = self._critic_probe = None

    def _reports(
        self,
        probe: GradientTailProbe,
        network: str,
        where: tuple[int, str, int],
        update_loss: Callable[[], torch.Tensor],
        heuristic: Optional[tuple[str, Callable[[], torch.Tensor]]],
        scalars: dict[str, torch.Tensor],
    ) -> list[dict[str, Any]]:
        """Report of the update loss; with `heuristic = (name, loss)`, also of that clipped loss, then of it
        with each sample's gradient clipped to PPO's norm (the probe's `max_grad_norm`)."""
        iteration, phase, step = where

        def record(report: Any, variant: str) -> dict[str, Any]:
            return {
                "iteration": iteration,
                "phase": phase,
                "step": step,
                "network": network,
                "variant": variant,
                **report.to_dict(),
            }

        records = [record(probe.measure(update_loss(), scalars=scalars), "update")]
        if heuristic is not None:
            name, clipped_loss = heuristic
            loss = clipped_loss()
            records.append(record(probe.measure(loss, scalars=scalars), name))
            report = probe.measure(loss, scalars=scalars, max_grad_norm=self.heuristics.max_grad_norm)
            records.append(record(report, f"{name}+grad-clip"))
        return records

    def _actor_reports(
        self,
        where: tuple[int, str, int],
        obs: torch.Tensor,
        actions: torch.Tensor,
        old_log_prob: torch.Tensor,
        advantages: torch.Tensor,
    ) -> list[dict[str, Any]]:
        actor_probe, _ = self._probes()

        def log_prob() -> torch.Tensor:
            return gaussian_log_prob(actions, self.actor(obs), self.actor.log_std)

        def update_loss() -> torch.Tensor:
            means = self.actor(obs)
            entropy = gaussian_entropy(self.actor.log_std.expand_as(means))
            return policy_loss(
                self.args, gaussian_log_prob(actions, means, self.actor.log_std), old_log_prob, advantages, entropy
            )[0]

        def ratio_clipped_loss() -> torch.Tensor:  # Eq. 2
            ratio = torch.exp(log_prob() - old_log_prob)
            return clipped_surrogate_loss(ratio, advantages, cast(float, self.heuristics.ratio_clip))  # ppo's: 0.2

        heuristic = ("ratio-clip", ratio_clipped_loss) if self.progressive and where[1] == "off-policy" else None
        with torch.no_grad():
            scalars = {"advantage": advantages, "ratio": torch.exp(log_prob() - old_log_prob)}
        return self._reports(actor_probe, "actor", where, update_loss, heuristic, scalars)

    def _critic_reports(
        self, where: tuple[int, str, int], obs: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor
    ) -> list[dict[str, Any]]:
        """The critic's scalar is the raw advantage R̂ - V_old (GAE, not normalised): its per-sample gradient
        is 2c (V - R̂) ∇V, which on-policy is -2c Â ∇V, so critic/Â is the norm of ∇V (Sec. 3)."""
        _, critic_probe = self._probes()

        def update_loss() -> torch.Tensor:
            return value_loss(self.args, self.critic(obs), old_values, returns)

        def value_clipped_loss() -> torch.Tensor:  # Eq. 4, with the run's value-loss coefficient
            values = self.critic(obs)
            value_clip = cast(float, self.heuristics.value_clip)  # the ppo preset's: 0.2
            return self.args.value_coef * clipped_value_loss(values, old_values, returns, value_clip)

        heuristic = ("value-clip", value_clipped_loss) if self.progressive and where[1] == "off-policy" else None
        return self._reports(critic_probe, "critic", where, update_loss, heuristic, {"advantage": returns - old_values})

    def on_policy(
        self,
        iteration: int,
        obs: torch.Tensor,
        actions: torch.Tensor,
        old_log_prob: torch.Tensor,
        advantages: torch.Tensor,
        old_values: torch.Tensor,
        returns: torch.Tensor,
    ) -> list[dict[str, Any]]:
        """Actor and critic reports on one minibatch before the iteration's first update (then `release`)."""
        where = (iteration, "on-policy", 0)
        records = self._actor_reports(where, obs, actions, old_log_prob, advantages) + self._critic_reports(
            where, obs, old_values, returns
        )
        self.release()
        return records

    def actor_step(
        self,
        iteration: int,
        step: int,
        obs: torch.Tensor,
        actions: torch.Tensor,
        old_log_prob: torch.Tensor,
        advantages: torch.Tensor,
    ) -> list[dict[str, Any]]:
        """Actor reports before policy-phase step `step` (off-policy; `release` after the iteration)."""
        return self._actor_reports((iteration, "off-policy", step), obs, actions, old_log_prob, advantages)

    def critic_step(
        self, iteration: int, step: int, obs: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor
    ) -> list[dict[str, Any]]:
        """Critic reports before value-phase step `step` (off-policy; `release` after the iteration)."""
        return self._critic_reports((iteration, "off-policy", step), obs, old_values, returns)
