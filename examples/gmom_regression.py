"""Linear regression under heavy-tailed label noise: the mean gradient vs Block-GMOM (Sec. 5).

Labels carry Student-t noise with nu = 1.5 degrees of freedom (infinite variance), so the squared-loss
gradients of a minibatch are heavy-tailed. The same optimizer (SGD, Adam) runs on the mean loss and
wrapped in GMOMOptimizer (8 blocks, identity inner); the script prints the parameter error
||w - w*|| over training, averaged over seeds, and writes a PNG.

    python examples/gmom_regression.py --out docs/gmom_regression.png
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
from torch import nn

from robustgrad import GMOMOptimizer

OPTIMIZERS = {"SGD": functools.partial(torch.optim.SGD, lr=0.01), "Adam": functools.partial(torch.optim.Adam, lr=0.01)}


def train(make_opt, robust: bool, *, dim: int, steps: int, batch: int, seed: int) -> list[float]:
    """Parameter error after every step for one run."""
    g = torch.Generator().manual_seed(seed)
    w_star = torch.randn(dim, generator=g)
    noise = torch.distributions.StudentT(1.5)
    torch.manual_seed(seed)
    model = nn.Linear(dim, 1, bias=False)
    nn.init.zeros_(model.weight)
    opt = make_opt(model.parameters())
    if robust:
        opt = GMOMOptimizer(opt, num_blocks=8)
    errors = []
    for _ in range(steps):
        x = torch.randn(batch, dim, generator=g)
        y = x @ w_star + noise.sample((batch,))
        per_sample = 0.5 * (model(x).squeeze(1) - y).pow(2)
        opt.zero_grad()
        if robust:
            opt.backward(per_sample)
        else:
            per_sample.mean().backward()
        opt.step()
        errors.append(float((model.weight.detach().squeeze(0) - w_star).norm()))
    return errors


def main(argv: list[str] | None = None) -> dict[str, list[float]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dim", type=int, default=20)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("docs/gmom_regression.png"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    curves: dict[str, list[float]] = {}
    for name, make_opt in OPTIMIZERS.items():
        for robust in (False, True):
            label = f"GMOM({name})" if robust else name
            runs = torch.tensor(
                [train(make_opt, robust, dim=args.dim, steps=args.steps, batch=args.batch, seed=s) for s in range(args.seeds)]
            )
            curves[label] = runs.mean(0).tolist()

    marks = sorted({args.steps // 10, args.steps // 4, args.steps // 2, args.steps - 1})
    print(f"||w - w*|| (mean of {args.seeds} seeds), Student-t(1.5) label noise, dim {args.dim}, batch {args.batch}")
    print(f"{'step':>6} " + " ".join(f"{label:>10}" for label in curves))
    for step in marks:
        print(f"{step + 1:>6} " + " ".join(f"{curve[step]:>10.4f}" for curve in curves.values()))

    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, curve in curves.items():
        ax.plot(range(1, len(curve) + 1), curve, label=label, linestyle="-" if "GMOM" in label else "--")
    ax.set_xlabel("step")
    ax.set_ylabel(r"$\|w - w^*\|_2$")
    ax.set_yscale("log")
    ax.set_title("Linear regression, Student-t(1.5) label noise")
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out, dpi=100)
    plt.close(fig)
    print(f"wrote {args.out}")
    return curves


if __name__ == "__main__":
    main()
