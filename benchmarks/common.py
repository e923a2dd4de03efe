"""What the benchmarks share: the PPO actor their targets are stated for, a warm-up runner, an interleaved
comparison, and the smoke mode.

Smoke mode (``--benchmark-disable``, as CI runs the benchmarks): every benchmark runs once at a tiny size
(:func:`size`), so that a broken benchmark fails CI; nothing is timed and no figure is reported."""

import statistics
import time
from typing import Callable, Optional

import torch
from torch import nn


SMOKE = False
"""Set by the conftest when pytest-benchmark is disabled."""


def size(full: int, smoke: int) -> int:
    """``full``, or ``smoke`` in smoke mode."""
    return smoke if SMOKE else full


def mean_seconds(benchmark) -> Optional[float]:
    """The benchmark's mean time, None when it was not timed (smoke mode)."""
    return None if benchmark.stats is None else benchmark.stats.stats.mean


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
    for _ in range(size(warmup, 1)):
        fn()
    return benchmark(fn)


def interleaved_ratios(candidate: Callable[[], object], baseline: Callable[[], object], *, blocks: int = 20,
                       calls: int = 50, skip: int = 5) -> dict[str, float]:
    """Candidate / baseline per-call thread CPU time, timed in alternating blocks of ``calls`` calls, the first
    ``skip`` of each block dropped (the switch leaves caches cold): a drift of the machine's speed hits both alike."""
    blocks, calls, skip = size(blocks, 1), size(calls, 2), size(skip, 1)
    times: dict[str, list[float]] = {"candidate": [], "baseline": []}
    for _ in range(blocks):
        for name, fn in (("baseline", baseline), ("candidate", candidate)):
            for k in range(calls):
                start = time.thread_time()
                fn()
                if k >= skip:
                    times[name].append(time.thread_time() - start)
    c, b = times["candidate"], times["baseline"]
    return {"ratio_median": statistics.median(c) / statistics.median(b), "ratio_min": min(c) / min(b),
            "candidate_median_ms": statistics.median(c) * 1e3, "baseline_median_ms": statistics.median(b) * 1e3}


def interleaved_benchmark(benchmark, candidate: Callable[[], object], baseline: Callable[[], object],
                          label: str, warmup: int = 30, **blocks: int) -> dict[str, float]:
    """:func:`interleaved_ratios` (``blocks``: its ``blocks``, ``calls``, ``skip``) as one pytest-benchmark round,
    after ``warmup`` calls of each; the ratios go to ``extra_info`` and are printed with ``label``."""
    for _ in range(size(warmup, 1)):
        candidate(), baseline()
    ratios = benchmark.pedantic(interleaved_ratios, args=(candidate, baseline), kwargs=blocks, rounds=1, iterations=1)
    benchmark.extra_info.update(ratios)
    print(f"\n{label}, interleaved: {ratios}")
    return ratios
