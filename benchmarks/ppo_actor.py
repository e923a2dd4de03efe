"""The PPO actor the GMOM and probe benchmarks share (issue targets are stated for it)."""

import torch
from torch import nn


class Actor(nn.Module):
    """17 -> H -> H -> 6 tanh MLP mean, a bare log-std Parameter, Normal log-prob."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.mean = nn.Sequential(nn.Linear(17, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 6))
        self.logstd = nn.Parameter(torch.zeros(6))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.distributions.Normal(self.mean(obs), self.logstd.exp()).log_prob(action).sum(-1)
