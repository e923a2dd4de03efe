"""Wrap any torch optimizer in GMOMOptimizer: a supervised loop with an lr scheduler and a checkpoint.

    python examples/wrap_any_optimizer.py --checkpoint /tmp/gmom_ckpt.pt
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import torch
from torch import nn

from robustgrad import GMOMOptimizer


def build(lr: float) -> tuple[nn.Module, GMOMOptimizer, torch.optim.lr_scheduler.LRScheduler]:
    model = nn.Sequential(nn.Linear(8, 32), nn.Tanh(), nn.Linear(32, 1))
    opt = GMOMOptimizer(
        torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4),
        num_blocks=8,
        inner=functools.partial(torch.optim.SGD, lr=1.0, momentum=0.5),  # each block keeps its own momentum
    )
    return model, opt, torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=200)


def main(argv: list[str] | None = None) -> float:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--checkpoint", type=Path, default=Path("gmom_checkpoint.pt"))
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    torch.set_num_threads(1)
    teacher = nn.Linear(8, 1)
    model, opt, sched = build(lr=1e-2)
    half = args.steps // 2
    for step in range(args.steps):
        if step == half:  # save, rebuild from scratch, restore: training continues exactly
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict()}, args.checkpoint)
            model, opt, sched = build(lr=1e-2)
            saved = torch.load(args.checkpoint, weights_only=True)
            model.load_state_dict(saved["model"])
            opt.load_state_dict(saved["opt"])
            sched.load_state_dict(saved["sched"])
            print(f"step {step}: checkpoint written to {args.checkpoint} and restored")
        x = torch.randn(64, 8)
        y = teacher(x).detach() + 0.1 * torch.distributions.StudentT(1.5).sample((64, 1))
        per_sample = (model(x) - y).pow(2).squeeze(1)
        opt.zero_grad()
        opt.backward(per_sample)
        opt.step()
        sched.step()
        if step % 50 == 0 or step == args.steps - 1:
            print(f"step {step:4d}  lr {sched.get_last_lr()[0]:.2e}  median loss {per_sample.median().item():.4f}")
    return float(per_sample.detach().median())


if __name__ == "__main__":
    main()
