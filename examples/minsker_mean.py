"""Mean estimation under heavy tails: the sample mean vs GMOM, Garg et al. (2021), Sec. 5, Theorem 1.

Minsker's Theorem 1 says the geometric median of ``b`` block means (GMOM) concentrates around the true mean
like a Gaussian average would: with probability ``1 - delta`` its error is
``O(sqrt(trace(Sigma) log(1/delta) / n))`` when ``b = 1 + floor(3.5 log(1/delta))``. For the sample mean,
only ``sqrt(trace(Sigma) / (n delta))`` can be guaranteed. The difference shows in the upper quantiles of
the error. This script draws ``--trials`` independent samples of ``n`` vectors in ``--dim`` dimensions, all
with mean zero and finite variance but infinite higher moments. For each it records ``||estimate||_2``
for both estimators and prints the 50/90/95/99% quantiles of the errors.

Distributions (``--distribution``), each with tail index ``--shape`` (above 2, so the variance is finite):

* ``lomax``: i.i.d. Lomax (Pareto II) coordinates minus their mean ``1 / (shape - 1)``. Skewed, and the
  third moment is infinite for shape <= 3.
* ``student-t``: i.i.d. Student-t coordinates with ``shape`` degrees of freedom. Symmetric.
* ``multivariate-t``: a Gaussian vector divided by one shared ``sqrt(chi2_shape / shape)``. The norm is
  heavy-tailed, like that of per-sample gradients.

The block means are those of consecutive ``floor(n / b)`` samples (App. C, Alg. 2). Eight blocks
(``b = 8``, the paper's choice) suit ``delta = exp(-2) = 0.14`` in Theorem 1.

    python examples/minsker_mean.py --trials 2000 --dim 100 --n 64 --blocks 8
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Optional

import numpy as np
import torch

from robustgrad import geometric_median

QUANTILES = (0.50, 0.90, 0.95, 0.99)
DISTRIBUTIONS = ("lomax", "student-t", "multivariate-t")


def sample(rng: np.random.Generator, distribution: str, n: int, dim: int, shape: float) -> np.ndarray:
    """Draw ``(n, dim)`` zero-mean samples with tail index ``shape``."""
    if distribution == "lomax":
        return rng.pareto(shape, (n, dim)) - 1.0 / (shape - 1.0)  # numpy's pareto is the Lomax law
    if distribution == "student-t":
        return rng.standard_t(shape, (n, dim))
    if distribution == "multivariate-t":
        return rng.standard_normal((n, dim)) / np.sqrt(rng.chisquare(shape, (n, 1)) / shape)
    raise ValueError(f"distribution must be one of {DISTRIBUTIONS}, got {distribution!r}")


def gmom(samples: torch.Tensor, blocks: int) -> torch.Tensor:
    """Geometric median of the means of ``blocks`` consecutive blocks of ``floor(n / blocks)`` samples."""
    m = len(samples) // blocks
    block_means = samples[: blocks * m].reshape(blocks, m, -1).mean(dim=1)  # (b, dim)
    return geometric_median(block_means)


def estimation_errors(
    rng: np.random.Generator, *, trials: int, n: int, dim: int, blocks: int, distribution: str, shape: float
) -> tuple[np.ndarray, np.ndarray]:
    """Return the errors ``||estimate - 0||`` of the sample mean and of GMOM, one per trial."""
    mean_errors, gmom_errors = np.empty(trials), np.empty(trials)
    for trial in range(trials):
        samples = torch.from_numpy(sample(rng, distribution, n, dim, shape))
        mean_errors[trial] = torch.linalg.vector_norm(samples.mean(dim=0)).item()
        gmom_errors[trial] = torch.linalg.vector_norm(gmom(samples, blocks)).item()
    return mean_errors, gmom_errors


def quantile_table(mean_errors: np.ndarray, gmom_errors: np.ndarray) -> str:
    """Format the error quantiles of both estimators as a plain-text table."""
    rows = [f"{'quantile':>8}  {'mean':>8}  {'GMOM':>8}  {'GMOM/mean':>9}"]
    for q, m, g in zip(QUANTILES, np.quantile(mean_errors, QUANTILES), np.quantile(gmom_errors, QUANTILES)):
        rows.append(f"{q:>8.0%}  {m:>8.3f}  {g:>8.3f}  {g / m:>9.2f}")
    return "\n".join(rows)


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=2000, help="independent samples (default 2000)")
    parser.add_argument("--dim", type=int, default=100, help="dimension D of each vector (default 100)")
    parser.add_argument("--n", type=int, default=64, help="vectors per sample (default 64, a minibatch)")
    parser.add_argument("--blocks", type=int, default=8, help="GMOM blocks b (default 8, as in the paper)")
    parser.add_argument("--distribution", choices=DISTRIBUTIONS, default="lomax", help="default lomax")
    parser.add_argument("--shape", type=float, default=2.5, help="tail index, > 2 (default 2.5)")
    parser.add_argument("--seed", type=int, default=0, help="NumPy seed (default 0)")
    args = parser.parse_args(argv)
    if args.shape <= 2:
        parser.error(f"--shape must be > 2 for a finite variance, got {args.shape}")
    if not 1 <= args.blocks <= args.n:
        parser.error(f"--blocks must be in [1, n={args.n}], got {args.blocks}")
    if args.trials < 1 or args.dim < 1:
        parser.error("--trials and --dim must be >= 1")
    return args


def main(argv: Optional[Sequence[str]] = None) -> dict[str, np.ndarray]:
    """Run the comparison, print the table, and return the quantiles as ``{"mean": ..., "gmom": ...}``."""
    args = parse_args(argv)
    rng = np.random.default_rng(args.seed)
    mean_errors, gmom_errors = estimation_errors(
        rng,
        trials=args.trials,
        n=args.n,
        dim=args.dim,
        blocks=args.blocks,
        distribution=args.distribution,
        shape=args.shape,
    )
    print(
        f"||estimate - mean||_2 over {args.trials} trials: {args.distribution}(shape={args.shape}), "
        f"D={args.dim}, n={args.n}, GMOM with b={args.blocks} blocks of {args.n // args.blocks}"
    )
    print(quantile_table(mean_errors, gmom_errors))
    return {"mean": np.quantile(mean_errors, QUANTILES), "gmom": np.quantile(gmom_errors, QUANTILES)}


if __name__ == "__main__":
    main()
