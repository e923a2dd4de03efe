"""Groups of samples (GMOM's blocks, or one group per sample for the probe) and the checks of a per-sample loss."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["SampleGroups", "check_per_sample_loss", "NOT_ATTACHED"]


@dataclass(frozen=True)
class SampleGroups:
    """`N` samples split into `G` contiguous near-equal groups.

    Like `torch.tensor_split`: the first `N % G` groups hold `ceil(N / G)` samples, the
    others `floor(N / G)`. `SampleGroups(N, N)` is one group per sample.
    """

    num_samples: int
    num_groups: int

    def __post_init__(self) -> None:
        if self.num_groups < 1:
            raise ValueError(f"num_groups must be >= 1, got {self.num_groups}")
        if self.num_samples < self.num_groups:
            raise ValueError(
                f"cannot split {self.num_samples} samples into {self.num_groups} groups: "
                f"use a batch of at least {self.num_groups} samples or fewer groups"
            )

    @cached_property
    def sizes(self) -> tuple[int, ...]:
        small, extra = divmod(self.num_samples, self.num_groups)
        return tuple(small + 1 if g < extra else small for g in range(self.num_groups))

    @property
    def max_size(self) -> int:
        return -(-self.num_samples // self.num_groups)

    @property
    def singletons(self) -> bool:
        """One sample per group."""
        return self.num_groups == self.num_samples

    def stack(self, x: Tensor) -> Tensor:
        """`[N, ...] -> [G, max_size, ...]`, the shorter groups padded with zero rows."""
        n, g, m = self.num_samples, self.num_groups, self.max_size
        if n == g * m:
            return x.reshape(g, m, *x.shape[1:])
        big = n % g
        head = x[: big * m].reshape(big, m, *x.shape[1:])
        tail = x[big * m :].reshape(g - big, m - 1, *x.shape[1:])
        tail = torch.cat([tail, x.new_zeros(g - big, 1, *x.shape[1:])], dim=1)
        return torch.cat([head, tail], dim=0)

    def bounds(self) -> np.ndarray:
        """`(G + 1,)` int64, read-only: group `g` is samples `bounds[g]:bounds[g + 1]`."""
        return _bounds(self.num_samples, self.num_groups)

    def sample_weights(self, like: Tensor) -> Tensor:
        """`[N]`: `1 / |B_g|` of each sample's group (the block-mean weights)."""
        return _sample_weights(self.num_samples, self.num_groups, like.dtype, like.device)

    def group_index(self, like: Tensor) -> Tensor:
        """`[N]`: the group of each sample."""
        return _group_index(self.num_samples, self.num_groups, like.device)

    def mean_matrix(self, like: Tensor) -> Tensor:
        """`[G, N]` with `M[g, n] = 1/|B_g|` for `n` in group `g`: block means as `M @ l`."""
        return _mean_matrix(self.num_samples, self.num_groups, like.dtype, like.device)


@functools.lru_cache(maxsize=64)
def _bounds(n: int, g: int) -> np.ndarray:
    bounds = np.cumsum((0, *SampleGroups(n, g).sizes), dtype=np.int64)
    bounds.flags.writeable = False
    return bounds


@functools.lru_cache(maxsize=64)
def _mean_matrix(n: int, g: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    sizes = torch.tensor(SampleGroups(n, g).sizes, device=device)
    group_of = torch.repeat_interleave(torch.arange(g, device=device), sizes)
    return F.one_hot(group_of, g).T.to(dtype) / sizes.to(dtype)[:, None]


@functools.lru_cache(maxsize=64)
def _group_index(n: int, g: int, device: torch.device) -> Tensor:
    return torch.repeat_interleave(
        torch.arange(g, device=device), torch.tensor(SampleGroups(n, g).sizes, device=device)
    )


@functools.lru_cache(maxsize=64)
def _sample_weights(n: int, g: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    return _mean_matrix(n, g, dtype, device).sum(0)


NOT_ATTACHED = (
    "the per-sample loss does not depend on any of the parameters: compute it from the model's "
    "output with grad enabled (not under torch.no_grad() or from detached tensors)"
)


def check_per_sample_loss(loss: object, *, min_samples: int, why: str) -> Tensor:
    """Validate a per-sample loss `[N]` on a graph (GMOMOptimizer and GradientTailProbe take one).

    Args:
        loss: the candidate.
        min_samples: the smallest N the caller can use.
        why: what needs `min_samples` samples and what to do, for the error message.

    Raises:
        TypeError: not a tensor. ValueError: not 1-D, fewer than `min_samples` samples, or not
        attached to a graph (`requires_grad=False`).
    """
    if not isinstance(loss, Tensor):
        raise TypeError(f"per_sample_loss must be a torch.Tensor of shape [N], got {type(loss).__name__}")
    if loss.dim() != 1:
        raise ValueError(
            f"per_sample_loss must be 1-D [N] (one loss per sample, not reduced), got shape "
            f"{tuple(loss.shape)}: drop the .mean()/.sum(), or flatten extra dims"
        )
    if loss.shape[0] < min_samples:
        raise ValueError(f"per_sample_loss has N={loss.shape[0]} samples, at least {min_samples} are needed: {why}")
    if not loss.requires_grad:
        raise ValueError(
            "per_sample_loss does not depend on the model (requires_grad=False): compute it from the "
            "model's output with grad enabled, not under torch.no_grad() or from detached tensors"
        )
    return loss
