"""The probe beyond RL: gradient tails of a small transformer language model vs an MLP on the same data and budget.

Heavy-tailed gradient noise in attention models is a known finding (Zhang et al., NeurIPS 2020, "Why are Adaptive
Methods Good for Attention Models?"). This script makes its own token stream (a random bigram language with Zipf
transition probabilities), trains a two-layer GPT-style model (Embedding, causal self-attention with Linear q/k/v
and output projections, LayerNorm, a Linear MLP; every layer on the probe's one-backward path) and a context-window
MLP with Adam on the same batches, and every ``--probe-every`` steps records the kurtosis κ^¼ of the per-sample
gradient norms (one sample = one sequence, its mean next-token loss; Sec. 3) with GradientTailProbe. A Gaussian
gives 3^¼ ≈ 1.32.

    python examples/transformer_tails.py --out docs/transformer_tails.png
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
import torch.nn.functional as F
from torch import nn

from robustgrad import GradientTailProbe


def bigram_stream(vocab: int, length: int, seed: int) -> torch.Tensor:
    """``length`` tokens of a random bigram language: each token's successors drawn with Zipf(1.1) probabilities
    over a random permutation of the vocabulary (a few likely successors, a long tail)."""
    g = torch.Generator().manual_seed(seed)
    zipf = 1.0 / torch.arange(1, vocab + 1, dtype=torch.float64) ** 1.1
    transitions = torch.stack([zipf[torch.randperm(vocab, generator=g)] for _ in range(vocab)])
    tokens = torch.empty(length, dtype=torch.long)
    tokens[0] = 0
    draws = torch.rand(length, generator=g, dtype=torch.float64)
    cumulative = (transitions / transitions.sum(1, keepdim=True)).cumsum(1)
    for t in range(1, length):
        tokens[t] = min(int(torch.searchsorted(cumulative[tokens[t - 1]], draws[t])), vocab - 1)
    return tokens


class Block(nn.Module):
    """Pre-norm transformer block: causal self-attention (Linear q, k, v, output), then a Linear MLP."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.q, self.k, self.v, self.out = (nn.Linear(dim, dim) for _ in range(4))
        self.mlp_in, self.mlp_out = nn.Linear(dim, 4 * dim), nn.Linear(4 * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, t, d = x.shape
        h = self.norm1(x)
        q, k, v = (proj(h).view(n, t, self.heads, d // self.heads).transpose(1, 2) for proj in (self.q, self.k, self.v))
        attended = F.scaled_dot_product_attention(q, k, v, is_causal=True).transpose(1, 2).reshape(n, t, d)
        x = x + self.out(attended)
        return x + self.mlp_out(F.gelu(self.mlp_in(self.norm2(x))))


class TinyGPT(nn.Module):
    def __init__(self, vocab: int, context: int, dim: int = 64, heads: int = 4, layers: int = 2) -> None:
        super().__init__()
        self.tokens, self.positions = nn.Embedding(vocab, dim), nn.Embedding(context, dim)
        self.blocks = nn.Sequential(*(Block(dim, heads) for _ in range(layers)))
        self.norm, self.head = nn.LayerNorm(dim), nn.Linear(dim, vocab)

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        """Next-token logits ``[N, T, vocab]``."""
        positions = torch.arange(ids.shape[1]).expand_as(ids)
        return self.head(self.norm(self.blocks(self.tokens(ids) + self.positions(positions))))


class WindowMLP(nn.Module):
    """Next token from the embeddings of the last ``window`` tokens, concatenated (zeros before the start)."""

    def __init__(self, vocab: int, window: int = 4, dim: int = 64, hidden: int = 256) -> None:
        super().__init__()
        self.window = window
        self.tokens = nn.Embedding(vocab, dim)
        self.mlp = nn.Sequential(nn.Linear(window * dim, hidden), nn.Tanh(), nn.Linear(hidden, vocab))

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        e = F.pad(self.tokens(ids), (0, 0, self.window - 1, 0))  # [N, T + w - 1, dim]
        windows = torch.cat([e[:, i:i + ids.shape[1]] for i in range(self.window)], dim=-1)
        return self.mlp(windows)


def per_sequence_loss(model: nn.Module, ids: torch.Tensor) -> torch.Tensor:
    """``[N]``: each sequence's mean next-token cross-entropy."""
    logits = model(ids[:, :-1])
    return F.cross_entropy(logits.transpose(1, 2), ids[:, 1:], reduction="none").mean(1)


def train(model: nn.Module, stream: torch.Tensor, *, steps: int, batch: int, context: int, probe_every: int,
          seed: int) -> tuple[list[int], list[float], list[float]]:
    """Adam on random windows of the stream; returns the probed steps, their κ^¼ and the training losses."""
    g = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    probe = GradientTailProbe(model, full=False, seed=seed)
    probed, kurtosis, losses = [], [], []
    for step in range(steps + 1):
        starts = torch.randint(0, len(stream) - context - 1, (batch,), generator=g)
        ids = torch.stack([stream[s:s + context + 1] for s in starts.tolist()])
        loss = per_sequence_loss(model, ids)
        if step % probe_every == 0:
            report = probe.measure(loss)
            probed.append(step)
            kurtosis.append(report.kurtosis)
        optimizer.zero_grad()
        loss.mean().backward()
        optimizer.step()
        losses.append(loss.mean().item())
    probe.close()
    return probed, kurtosis, losses


def main(argv: Optional[list[str]] = None) -> dict[str, tuple[list[int], list[float], list[float]]]:
    """Train both models, print their final loss and tails, write the figure; returns ``{model: (probed steps,
    κ^¼, losses)}``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--context", type=int, default=32)
    parser.add_argument("--vocab", type=int, default=64)
    parser.add_argument("--probe-every", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("transformer_tails.png"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    stream = bigram_stream(args.vocab, 50_000, args.seed)
    results = {}
    for name, make in (("transformer (2 layers)", lambda: TinyGPT(args.vocab, args.context)),
                       ("MLP (4-token window)", lambda: WindowMLP(args.vocab))):
        torch.manual_seed(args.seed)
        results[name] = train(make(), stream, steps=args.steps, batch=args.batch, context=args.context,
                              probe_every=args.probe_every, seed=args.seed)
        probed, kurt, losses = results[name]
        tail = [k for k in kurt[len(kurt) // 2:] if k is not None]
        print(f"{name}: final loss {sum(losses[-20:]) / 20:.3f}, median κ^¼ over the second half "
              f"{sorted(tail)[len(tail) // 2]:.2f}")
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, (probed, kurt, losses) in results.items():
        left.plot(probed, kurt, label=name)
        right.plot(losses, label=name)
    left.axhline(3 ** 0.25, color="grey", ls=":", label="Gaussian (3^¼)")
    left.set(xlabel="step", ylabel="κ^¼ of per-sample gradient norms", title="gradient tails")
    right.set(xlabel="step", ylabel="next-token loss", title="training", ylim=(None, math.log(args.vocab) * 1.05))
    left.legend(fontsize=8)
    right.legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"figure: {args.out}")
    return results


if __name__ == "__main__":
    main()
