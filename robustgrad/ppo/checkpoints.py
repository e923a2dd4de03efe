"""Checkpoints of a run (`RUN_DIR/checkpoint.pt`) and the state they hold: networks, optimizers, the envs'
normalisation statistics, the RNG states. Written atomically (`atomic_write`), read
with `weights_only=True` (a foreign file runs no code)."""

from __future__ import annotations

import pickle
import random
import zipfile
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

import integrations
from robustgrad.ppo.config import Args
from robustgrad.ppo.rundir import atomic_write, config_to_dict

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_KEYS",
    "CheckpointError",
    "load_checkpoint",
    "restore_run_state",
    "rng_state",
    "run_state",
    "save_checkpoint",
    "set_rng_state",
    "to_arrays",
    "to_tensors",
]

CHECKPOINT_FORMAT = 1
"""Version of the checkpoint layout (`checkpoint["format"]`)."""
CHECKPOINT_KEYS = frozenset(
    {
        "format",
        "iteration",
        "global_step",
        "config",
        "actor",
        "critic",
        "actor_optimizer",
        "critic_optimizer",
        "normalization",
        "rng",
    }
)


class CheckpointError(ValueError):
    """The checkpoint cannot be read or does not have the expected layout."""


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """`torch.save` to a temporary file, fsync, `os.replace`: the old or the new file, never half of one."""
    atomic_write(path, lambda file: torch.save(state, file))


def load_checkpoint(path: Path) -> dict[str, Any] | None:
    """The checkpoint at `path` (`weights_only=True`: a foreign file runs no code), or None if absent.

    Raises:
        CheckpointError: the file is unreadable, not a checkpoint, or of another layout.
    """
    if not path.exists():
        return None
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; anything else is not ours
        raise CheckpointError(f"corrupt checkpoint {path} (not a torch.save archive); delete it to restart the run")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as exc:
        raise CheckpointError(
            f"corrupt checkpoint {path} ({type(exc).__name__}); delete it to restart the run"
        ) from None
    if not isinstance(state, dict) or not CHECKPOINT_KEYS <= set(state):
        raise CheckpointError(f"{path} is not a robustgrad-ppo checkpoint (missing keys)")
    if state["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} has checkpoint format {state['format']!r}, expected {CHECKPOINT_FORMAT}")
    return state


def rng_state() -> dict[str, Any]:
    """torch, numpy and Python RNG states, as tensors and primitives."""
    # the legacy tuple: numpy's global generator is an MT19937 (a dict only for other bit generators)
    state = cast(tuple[str, np.ndarray, int, int, float], np.random.get_state())
    kind, keys, pos, has_gauss, cached = state
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": random.getstate(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore `rng_state`'s output."""
    torch.set_rng_state(state["torch"])
    numpy_state = state["numpy"]
    np.random.set_state(
        (
            numpy_state["kind"],
            numpy_state["keys"].numpy().astype(np.uint32),
            numpy_state["pos"],
            numpy_state["has_gauss"],
            numpy_state["cached_gaussian"],
        )
    )
    random.setstate(state["python"])


def run_state(
    args: Args,
    iteration: int,
    global_step: int,
    networks: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    envs: Any,
) -> dict[str, Any]:
    """The checkpoint after `iteration`: networks, optimizers (GMOM's inner state included), the envs'
    normalisation statistics, the RNG states and the progress (`networks`: `actor`, `critic`;
    `optimizers`: `actor_optimizer`, `critic_optimizer`)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "iteration": iteration,
        "global_step": global_step,
        "config": config_to_dict(args),
        **{name: network.state_dict() for name, network in networks.items()},
        **{name: optimizer.state_dict() for name, optimizer in optimizers.items()},
        "normalization": [to_tensors(integrations.get_normalization(env)) for env in envs.envs],
        "rng": rng_state(),
    }


def restore_run_state(
    checkpoint: dict[str, Any],
    networks: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    envs: Any,
) -> tuple[int, int]:
    """Load `run_state`'s checkpoint into the run's objects; returns its `(iteration, global_step)`."""
    stateful: dict[str, torch.nn.Module | torch.optim.Optimizer] = {**networks, **optimizers}
    for name, module in stateful.items():
        module.load_state_dict(checkpoint[name])
    for env, state in zip(envs.envs, checkpoint["normalization"]):
        integrations.set_normalization(env, to_arrays(state))
    set_rng_state(checkpoint["rng"])
    return checkpoint["iteration"], checkpoint["global_step"]


def to_tensors(tree: Any) -> Any:
    """numpy arrays → tensors, recursively through dicts (checkpoints hold only tensors and primitives)."""
    if isinstance(tree, dict):
        return {key: to_tensors(value) for key, value in tree.items()}
    if isinstance(tree, np.ndarray):
        return torch.from_numpy(tree.copy())
    return tree


def to_arrays(tree: Any) -> Any:
    """tensors → numpy arrays, recursively through dicts (the inverse of `to_tensors`)."""
    if isinstance(tree, dict):
        return {key: to_arrays(value) for key, value in tree.items()}
    if isinstance(tree, torch.Tensor):
        return tree.numpy()
    return tree
