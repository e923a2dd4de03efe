"""Kurtosis of Gaussian vs Pareto vector norms: the synthetic study of Garg et al. (2021), App. B, Fig. E3.

Each sample is the L2 norm of a 100-dim vector with i.i.d. coordinates, either standard normal or Pareto.
Panel (a): kurtosis^(1/4) against the sample size n, Gaussian vs Pareto with tail index 2 (the 4th moment
is infinite, so the sample kurtosis keeps growing with n). Panel (b): kurtosis^(1/4) against the Pareto
shape at a fixed n (heavier tails, larger kurtosis). The dotted line is the Gaussian value 3^(1/4).

Pareto convention: the classic Pareto with scale 1, P(X > t) = t^(-shape) for t >= 1, i.e.
``scipy.stats.pareto(b=shape)``, drawn as exp(E / shape) with E ~ Exp(1). (``numpy.random.Generator.pareto``
samples the Lomax law, the classic Pareto minus 1.) Coordinates are float32 (twice as fast to draw); the
kurtosis itself is computed in float64.

Each point is the median over ``--repeats`` independent samples (the band spans the 25-75% quantiles):
with an infinite 4th moment, the mean over repeats is dominated by single draws.

    python examples/kurtosis_synthetic.py --out docs/kurtosis_synthetic.png
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after selecting the headless backend)
import numpy as np  # noqa: E402
import torch  # noqa: E402

from robustgrad.tails import kurtosis  # noqa: E402

GAUSSIAN_ROOT_KURTOSIS = 3.0**0.25


def vector_norms(rng: np.random.Generator, n: int, dim: int, pareto_shape: Optional[float]) -> np.ndarray:
    """Norms of n vectors of dim i.i.d. coordinates: standard normal, or classic Pareto(pareto_shape)."""
    if pareto_shape is None:
        coordinates = rng.standard_normal((n, dim), dtype=np.float32)
    else:
        coordinates = rng.standard_exponential((n, dim), dtype=np.float32)
        np.exp(coordinates / np.float32(pareto_shape), out=coordinates)  # P(exp(E/a) > t) = t^(-a), t >= 1
    return np.sqrt(np.einsum("ij,ij->i", coordinates, coordinates))  # row norms, faster than np.linalg.norm here


def root_kurtosis_quantiles(
    rng: np.random.Generator, n: int, dim: int, pareto_shape: Optional[float], repeats: int
) -> tuple[float, float, float]:
    """25%, 50% and 75% quantiles of kurtosis^(1/4) over independent samples of n norms."""
    norms = np.stack([vector_norms(rng, n, dim, pareto_shape) for _ in range(repeats)])  # [repeats, n]
    values = kurtosis(norms, dim=1)  # one kurtosis^(1/4) per repeat
    q25, q50, q75 = torch.quantile(values, torch.tensor([0.25, 0.5, 0.75], dtype=values.dtype)).tolist()
    return q25, q50, q75


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("docs/kurtosis_synthetic.png"), help="PNG to write")
    parser.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=[64, 128, 256, 512, 1000, 2000, 5000, 10_000, 20_000, 50_000, 100_000],
        help="sample sizes n for panel (a)",
    )
    parser.add_argument(
        "--shapes",
        type=float,
        nargs="+",
        default=[1.0 + 0.5 * i for i in range(19)],
        help="Pareto shapes (tail indices) for panel (b)",
    )
    parser.add_argument("--tail-index", type=float, default=2.0, help="Pareto shape in panel (a)")
    parser.add_argument("--fixed-n", type=int, default=1000, help="sample size in panel (b)")
    parser.add_argument("--dim", type=int, default=100, help="vector dimension")
    parser.add_argument("--repeats", type=int, default=30, help="independent samples per point")
    parser.add_argument("--seed", type=int, default=0, help="seed of the numpy Generator")
    return parser.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> dict[str, list[tuple[float, ...]]]:
    """Computes both panels, prints their tables, writes the figure; returns the table rows."""
    args = parse_args(argv)
    rng = np.random.default_rng(args.seed)

    by_size = []  # (n, gaussian q25, q50, q75, pareto q25, q50, q75)
    for n in args.sizes:
        gaussian = root_kurtosis_quantiles(rng, n, args.dim, None, args.repeats)
        pareto = root_kurtosis_quantiles(rng, n, args.dim, args.tail_index, args.repeats)
        by_size.append((n, *gaussian, *pareto))
    by_shape = [(s, *root_kurtosis_quantiles(rng, args.fixed_n, args.dim, s, args.repeats)) for s in args.shapes]

    print(f"(a) kurtosis^(1/4) of {args.dim}-dim vector norms, median [25%, 75%] over {args.repeats} repeats")
    print(f"{'n':>8}  {'Gaussian':>22}  {f'Pareto({args.tail_index:g})':>22}")
    for n, g25, g50, g75, p25, p50, p75 in by_size:
        print(f"{n:>8}  {g50:6.3f} [{g25:6.3f}, {g75:6.3f}]  {p50:6.3f} [{p25:6.3f}, {p75:6.3f}]")
    print(f"(b) kurtosis^(1/4) vs Pareto shape at n = {args.fixed_n}")
    print(f"{'shape':>8}  {'Pareto':>22}")
    for s, p25, p50, p75 in by_shape:
        print(f"{s:>8.2f}  {p50:6.3f} [{p25:6.3f}, {p75:6.3f}]")

    fig, (ax_n, ax_s) = plt.subplots(1, 2, figsize=(11, 4.2))
    sizes = [row[0] for row in by_size]
    curves = (("Gaussian", (1, 2, 3), "tab:blue"), (f"Pareto ($\\alpha$ = {args.tail_index:g})", (4, 5, 6), "tab:red"))
    for label, cols, color in curves:
        low, mid, high = ([row[c] for row in by_size] for c in cols)
        ax_n.plot(sizes, mid, "o-", color=color, label=label)
        ax_n.fill_between(sizes, low, high, color=color, alpha=0.2)
    ax_n.set_xscale("log")
    ax_n.set_xlabel("sample size n")
    ax_n.set_ylabel(r"kurtosis $\kappa^{1/4}$")
    ax_n.set_title(f"(a) norms of {args.dim}-dim vectors vs sample size")

    shapes = [row[0] for row in by_shape]
    ax_s.plot(shapes, [row[2] for row in by_shape], "o-", color="tab:red", label="Pareto")
    ax_s.fill_between(shapes, [row[1] for row in by_shape], [row[3] for row in by_shape], color="tab:red", alpha=0.2)
    ax_s.set_xlabel(r"Pareto shape (tail index $\alpha$)")
    ax_s.set_ylabel(r"kurtosis $\kappa^{1/4}$")
    ax_s.set_title(f"(b) vs Pareto shape at n = {args.fixed_n}")

    for ax in (ax_n, ax_s):
        ax.axhline(GAUSSIAN_ROOT_KURTOSIS, color="black", linestyle=":", label=r"Gaussian $3^{1/4}$")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    plt.close(fig)
    print(f"wrote {args.out}")
    return {"by_size": by_size, "by_shape": by_shape}


if __name__ == "__main__":
    main()
