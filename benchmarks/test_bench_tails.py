"""gaussian_fraction (vectorised A^2 over random projections) against a scipy.stats.anderson loop.

Workload: 64 per-sample gradients of 11k parameters (the PPO MLP's size), float32, 100 random directions.
Two comparisons, both measured in the same run:

* A^2 alone on the same [64, 100] projections: ``anderson_darling`` vs one ``scipy.stats.anderson`` per column.
* End to end: ``gaussian_fraction`` vs the same test (same directions and float64 projections) with the scipy loop.

    .venv/bin/python -m pytest benchmarks/test_bench_tails.py --benchmark-only -q
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
import torch

from robustgrad.tails import anderson_darling, anderson_darling_critical, gaussian_fraction

N, D, DIRECTIONS, SEED = 64, 11_000, 100, 0


@pytest.fixture(scope="module")
def samples() -> torch.Tensor:
    return torch.distributions.StudentT(4.0).sample((N, D))  # float32, mildly heavy-tailed


def draw_directions() -> torch.Tensor:
    g = torch.Generator().manual_seed(SEED)
    return torch.randn(D, DIRECTIONS, generator=g).double()  # the draws gaussian_fraction makes


def project(samples: torch.Tensor, directions: torch.Tensor) -> np.ndarray:
    # torch (one thread, like gaussian_fraction) rather than numpy, whose BLAS threads make timings erratic here.
    x = samples.double()
    return ((x - x.mean(0)) @ directions).numpy()


@pytest.fixture(scope="module")
def projections(samples: torch.Tensor) -> np.ndarray:
    return project(samples, draw_directions())


def scipy_a2_loop(projections: np.ndarray) -> np.ndarray:
    return np.array([scipy.stats.anderson(column, method="interpolate").statistic for column in projections.T])


def scipy_gaussian_fraction(samples: torch.Tensor) -> float:
    """The same test (same directions, float64 projections) with one scipy.stats.anderson call per direction."""
    projections = project(samples, draw_directions())
    return float(np.mean(scipy_a2_loop(projections) < anderson_darling_critical(N)))


@pytest.mark.benchmark(group="A^2 on 64 x 100 projections")
def test_anderson_darling_vectorised(benchmark, projections: np.ndarray) -> None:
    a2 = benchmark(anderson_darling, torch.from_numpy(projections))
    np.testing.assert_allclose(a2.numpy(), scipy_a2_loop(projections), atol=1e-8)


@pytest.mark.benchmark(group="A^2 on 64 x 100 projections")
def test_anderson_darling_scipy_loop(benchmark, projections: np.ndarray) -> None:
    benchmark(scipy_a2_loop, projections)


@pytest.mark.benchmark(group="gaussian_fraction 64 x 11k float32, 100 directions")
def test_gaussian_fraction(benchmark, samples: torch.Tensor) -> None:
    fraction = benchmark(lambda: gaussian_fraction(samples, DIRECTIONS, generator=torch.Generator().manual_seed(SEED)))
    assert fraction == scipy_gaussian_fraction(samples)


@pytest.mark.benchmark(group="gaussian_fraction 64 x 11k float32, 100 directions")
def test_gaussian_fraction_scipy_loop(benchmark, samples: torch.Tensor) -> None:
    benchmark(scipy_gaussian_fraction, samples)
