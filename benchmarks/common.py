"""What the GMOM and probe benchmarks share: the PPO actor their targets are stated for, and a warm-up runner."""

import torch
from torch import nn


class Actor(nn.Module):
    """17 -> H -> H -> 6 tanh MLP mean, a bare log-std Parameter, Normal log-prob (written as CleanRL's
    single-file PPO writes it: the log-std expanded to the batch, then exponentiated)."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.mean = nn.Sequential(nn.Linear(17, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 6))
        self.logstd = nn.Parameter(torch.zeros(6))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        mean = self.mean(obs)
        return torch.distributions.Normal(mean, self.logstd.expand_as(mean).exp()).log_prob(action).sum(-1)


def warm_benchmark(benchmark, fn, warmup: int = 30):
    """Time ``fn`` after ``warmup`` calls (the first batched-autograd and vmap calls import and compile for
    about a second, which would otherwise shrink pytest-benchmark's number of rounds)."""
    for _ in range(warmup):
        fn()
    return benchmark(fn)
