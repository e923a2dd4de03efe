"""geometric_median (Gram path, default stopping) vs the plain 100-iteration Weiszfeld loop, same run.

    .venv/bin/python -m pytest benchmarks/test_bench_median.py --benchmark-only -q

Each group (one per D) holds both functions on the same 8 float32 points; pytest-benchmark prints their
ratio in parentheses. Target: geometric_median <= 0.1x the plain loop at D = 100k. Each test also checks
that its answer is within 1e-5 relative of a float64 reference (the timing itself is not asserted).
"""

from __future__ import annotations

import pytest
import torch

from robustgrad.median import geometric_median, weiszfeld

BLOCKS = 8
DIMS = [10_000, 100_000]
METHODS = {"geometric_median": geometric_median, "weiszfeld_100": weiszfeld}

_references: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}


def relative_error(got: torch.Tensor, exact: torch.Tensor) -> float:
    return (torch.linalg.vector_norm(got.double() - exact) / torch.linalg.vector_norm(exact)).item()


def block_gradients(dim: int) -> torch.Tensor:
    """8 float32 'block gradients': a shared direction plus noise, two blocks noisier, one 10x."""
    g = torch.Generator().manual_seed(dim)
    scales = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 2.0, 10.0])[:, None]
    return torch.randn(dim, generator=g) + scales * torch.randn(BLOCKS, dim, generator=g)


def points_and_reference(dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The points, and their median in float64, computed two ways that must agree."""
    if dim not in _references:
        points = block_gradients(dim)
        exact = geometric_median(points.double(), tol=1e-13)
        assert relative_error(weiszfeld(points.double(), max_iter=100), exact) <= 1e-10
        _references[dim] = points, exact
    return _references[dim]


@pytest.mark.parametrize("dim", DIMS, ids=lambda d: f"D={d}")
@pytest.mark.parametrize("method", list(METHODS))
def test_median_speed(benchmark, method, dim):
    points, exact = points_and_reference(dim)
    benchmark.group = f"geometric median of {BLOCKS} x {dim} float32"
    median = benchmark(METHODS[method], points)
    assert median.dtype == torch.float32 and median.shape == (dim,)
    error = relative_error(median, exact)
    assert error <= 1e-5, f"{method}: relative error {error:.2e} against the float64 reference"
