"""Probe the per-sample gradients of any model: a supervised MLP and a single-file PPO agent.

    python examples/probe_any_model.py [--logdir runs/probe] [--out reports/]

1. Supervised: a regression MLP with heavy-tailed (Student-t) label noise; the probe is attached to
   the optimizer and measures every 25th step with one extra line in the loop (``probe.observe``).
2. PPO: a CleanRL-style agent (critic and actor_mean MLPs, a bare ``actor_logstd`` Parameter,
   orthogonal init) on a synthetic batch with heavy-tailed negative advantages. One probe with two
   groups reports actor and critic separately, with the paper's decompositions (Garg et al. 2021,
   Sec. 3): advantages, "actor/Â" and "critic/Â", ratios, and advantages split by sign (App. F).
   Then a few PPO-NoClip steps on the fixed batch (off-policy, Sec. 3.2), probed before each step.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Optional

import torch
from torch import nn

from robustgrad import GradientTailProbe, TailReport

BATCH = 64


def show(title: str, report: TailReport, scalars: tuple[str, ...] = ()) -> None:
    """One line per report: the norm statistics, then per scalar its kurtosis and grad/|scalar|."""

    def fmt(value: Optional[float]) -> str:
        return "  -  " if value is None else f"{value:5.2f}"

    line = f"{title:<22} kurtosis {fmt(report.kurtosis)}  alpha {fmt(report.alpha)}  gauss {fmt(report.gaussian_fraction)}"
    for name in scalars:
        stats = report.scalars[name]
        split = (f" (neg {fmt(stats['neg']['kurtosis'])}, pos {fmt(stats['pos']['kurtosis'])})"
                 if "neg" in stats else "")  # a positive scalar (the ratio) has no sign split
        line += f" | {name} {fmt(stats['kurtosis'])}{split}  grad/|{name}| {fmt(stats['grad_over_scalar_kurtosis'])}"
    print(line)


# ---------------------------------------------------------------------------------------------------------------------
# 1. A supervised model, probe attached to its optimizer
# ---------------------------------------------------------------------------------------------------------------------


def supervised(writer: Optional[object], steps: int = 100) -> GradientTailProbe:
    model = nn.Sequential(nn.Linear(8, 32), nn.Tanh(), nn.Linear(32, 1))
    teacher = nn.Linear(8, 1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    probe = GradientTailProbe(model, writer=writer, tag_prefix="supervised")
    probe.attach(opt, every=25)
    noise = torch.distributions.StudentT(2.0)
    for _ in range(steps):
        x = torch.randn(BATCH, 8)
        y = teacher(x).detach() + 0.3 * noise.sample((BATCH, 1))
        per_sample = (model(x) - y).pow(2).squeeze(1)
        probe.observe(per_sample)  # the one extra line: measures on steps 0, 25, 50, 75
        opt.zero_grad()
        per_sample.mean().backward()
        opt.step()
    probe.detach()
    for record in probe.history:
        print(f"supervised step {record['step']:3d}     kurtosis {record['kurtosis']:5.2f}  alpha {record['alpha']:5.2f}"
              f"  gauss {record['gaussian_fraction']:5.2f}")
    return probe


# ---------------------------------------------------------------------------------------------------------------------
# 2. A typical single-file PPO agent
# ---------------------------------------------------------------------------------------------------------------------


def layer_init(layer: nn.Linear, std: float = math.sqrt(2.0)) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, std)
    nn.init.zeros_(layer.bias)
    return layer


class Agent(nn.Module):
    def __init__(self, obs_dim: int = 17, act_dim: int = 6, hidden: int = 64) -> None:
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, act_dim), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean = self.actor_mean(obs)
        return torch.distributions.Normal(mean, self.actor_logstd.expand_as(mean).exp())


def synthetic_batch(agent: Agent) -> dict[str, torch.Tensor]:
    """Rollout-like data: actions from the policy, old log-probs, values, and advantages whose negative
    side carries the outliers (the paper's finding, App. F); returns = values + advantages."""
    obs = torch.randn(BATCH, 17)
    with torch.no_grad():
        dist = agent.dist(obs)
        actions = dist.sample()
        old_log_prob = dist.log_prob(actions).sum(1)
        values = agent.critic(obs).squeeze(1)
    adv = torch.randn(BATCH)
    adv[adv < 0] *= torch.distributions.Pareto(1.0, 1.5).sample((int((adv < 0).sum()),))
    adv = (adv - adv.mean()) / adv.std()
    return {"obs": obs, "actions": actions, "old_log_prob": old_log_prob, "advantages": adv, "returns": values + adv}


def ppo_noclip_loss(agent: Agent, b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample PPO-NoClip loss (policy gradient with importance sampling, Sec. 2) and the ratios."""
    ratio = (agent.dist(b["obs"]).log_prob(b["actions"]).sum(1) - b["old_log_prob"]).exp()
    value = agent.critic(b["obs"]).squeeze(1)
    return -ratio * b["advantages"] + 0.5 * (value - b["returns"]) ** 2, ratio.detach()


def ppo(writer: Optional[object], off_policy_steps: int = 16) -> GradientTailProbe:
    agent = Agent()
    probe = GradientTailProbe(
        {"actor": [*agent.actor_mean.parameters(), agent.actor_logstd], "critic": agent.critic},
        writer=writer,
        tag_prefix="ppo",
    )
    batch = synthetic_batch(agent)
    loss, ratio = ppo_noclip_loss(agent, batch)
    reports = probe.measure(loss, scalars={"advantage": batch["advantages"], "ratio": ratio},
                            tags={"phase": "on-policy"})
    show("on-policy actor", reports["actor"], ("advantage",))
    show("on-policy critic", reports["critic"], ("advantage",))

    opt = torch.optim.Adam(agent.parameters(), lr=3e-3)
    for step in range(off_policy_steps):  # the same batch, the policy moving away from the sampler
        loss, ratio = ppo_noclip_loss(agent, batch)
        reports = probe.measure(loss, scalars={"advantage": batch["advantages"], "ratio": ratio},
                                tags={"phase": "off-policy"}, step=step)
        if step in (1, off_policy_steps // 2, off_policy_steps - 1):
            show(f"off-policy {step} actor", reports["actor"], ("ratio",))
        opt.zero_grad()
        loss.mean().backward()  # the graph the probe measured, used as usual
        opt.step()
    return probe


def main(argv: Optional[list[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logdir", type=Path, default=None, help="write TensorBoard scalars here")
    parser.add_argument("--out", type=Path, default=None, help="write supervised.jsonl and ppo.jsonl here")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    torch.set_num_threads(1)
    writer = None
    if args.logdir is not None:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(args.logdir))
    probes = {"supervised": supervised(writer), "ppo": ppo(writer)}
    if writer is not None:
        writer.close()
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        for name, probe in probes.items():
            print(f"{len(probe.history)} reports written to {probe.to_jsonl(args.out / f'{name}.jsonl')}")


if __name__ == "__main__":
    main()
