"""Snapshots of the state an iteration's update starts from (`--snapshot-every P`).

At iterations 1, 1 + P, 1 + 2P, ... the loop keeps everything that iteration's value and policy
phases depend on, right after its batch is made::

    RUN_DIR/snapshots/iteration_000123.pt   actor, critic, both optimizers (GMOM's inner state
                                            included), torch's RNG state (the minibatch
                                            permutations), and the batch (obs, actions, log π₀,
                                            Â, V_old, V_trg)

so that the update can be replayed later, exactly, with the probe on (`robustgrad.ppo.offpolicy`).
A snapshot of PPO's 17-64-64-6 networks with a 2048-step batch is ~0.4 MB.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from robustgrad.ppo import checkpoints, rundir
from robustgrad.ppo.config import Args

__all__ = ["DIRECTORY", "SNAPSHOT_FORMAT", "SnapshotError", "iterations", "load", "path", "save"]

DIRECTORY = "snapshots"
SNAPSHOT_FORMAT = 1
"""Version of the snapshot layout (`snapshot["format"]`)."""
BATCH_FIELDS = ("obs", "actions", "old_log_prob", "advantages", "values", "returns")
_KEYS = frozenset(
    {"format", "iteration", "config", "actor", "critic", "actor_optimizer", "critic_optimizer", "torch_rng", "batch"}
)


class SnapshotError(ValueError):
    """A snapshot that is missing, unreadable or of another layout (the message says which)."""


def path(run_dir: Path, iteration: int) -> Path:
    """Where the snapshot of `iteration` lives."""
    return Path(run_dir) / DIRECTORY / f"iteration_{iteration:06d}.pt"


def iterations(run_dir: Path) -> list[int]:
    """The iterations that have a snapshot, ascending."""
    directory = Path(run_dir) / DIRECTORY
    if not directory.is_dir():
        return []
    return sorted(int(file.stem.split("_")[1]) for file in directory.glob("iteration_*.pt"))


def save(
    run_dir: Path,
    iteration: int,
    args: Args,
    actor: torch.nn.Module,
    critic: torch.nn.Module,
    actor_opt: torch.optim.Optimizer,
    critic_opt: torch.optim.Optimizer,
    batch: Any,
) -> Path:
    """Write the snapshot of `iteration` (atomically) with torch's RNG state as it is now; returns its path."""
    target = path(run_dir, iteration)
    target.parent.mkdir(exist_ok=True)
    checkpoints.save_checkpoint(
        target,
        {
            "format": SNAPSHOT_FORMAT,
            "iteration": iteration,
            "config": rundir.config_to_dict(args),
            "actor": actor.state_dict(),
            "critic": critic.state_dict(),
            "actor_optimizer": actor_opt.state_dict(),
            "critic_optimizer": critic_opt.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "batch": {name: getattr(batch, name) for name in BATCH_FIELDS},
        },
    )
    return target


def load(run_dir: Path, iteration: int) -> dict[str, Any]:
    """The snapshot of `iteration` (`torch.load(weights_only=True)`).

    Raises:
        SnapshotError: there is none (the message lists the iterations that have one), or it is unreadable.
    """
    source = path(run_dir, iteration)
    if not source.exists():
        have = iterations(run_dir)
        listed = ", ".join(map(str, have)) if have else "none (train with --snapshot-every P)"
        raise SnapshotError(f"{run_dir} has no snapshot of iteration {iteration}; snapshots: {listed}")
    try:
        state = torch.load(source, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch.load raises many kinds for a torn or foreign file
        raise SnapshotError(f"corrupt snapshot {source} ({type(exc).__name__})") from None
    if not isinstance(state, dict) or not _KEYS <= set(state) or state["format"] != SNAPSHOT_FORMAT:
        raise SnapshotError(f"{source} is not a robustgrad-ppo snapshot of format {SNAPSHOT_FORMAT}")
    return state
