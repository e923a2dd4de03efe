"""The run directory: its files, atomic writes, and recovery after a kill.

::

    RUN_DIR/
      config.json      the Args of the run (atomically; one option per line, sorted: two runs diff line by line)
      metrics.jsonl    one JSON object per finished iteration, iteration 1, 2, ...
      tails.jsonl      gradient tail reports of the probe (``--probe``, ``--probe-offpolicy-at``)
      checkpoint.pt    the state after the last finished iteration (``torch.load(weights_only=True)``)
      tb/              TensorBoard events

Order of writes at the end of iteration k: metrics line (flushed, fsynced), tail lines, then the
checkpoint (temporary file, fsync, ``os.replace``). A SIGKILL at any moment therefore leaves a
checkpoint of some iteration j ≤ k and logs with at least j iterations; ``--resume`` truncates the
logs back to iteration j (dropping any half-written line) and repeats iteration j + 1, so
metrics.jsonl never has a gap or a duplicate.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import random
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

import integrations
from robustgrad.ppo.config import Args

__all__ = [
    "CHECKPOINT",
    "CONFIG",
    "ADVANTAGES",
    "METRICS",
    "TAILS",
    "CheckpointError",
    "RunDirError",
    "append_jsonl",
    "atomic_write",
    "config_from_dict",
    "config_to_dict",
    "load_checkpoint",
    "prepare_run_dir",
    "read_jsonl",
    "resolve_run_dir",
    "read_config",
    "restore_run_state",
    "rng_state",
    "run_state",
    "save_checkpoint",
    "set_rng_state",
    "to_arrays",
    "to_tensors",
    "truncate_jsonl",
    "write_jsonl",
]

CONFIG = "config.json"
METRICS = "metrics.jsonl"
TAILS = "tails.jsonl"
ADVANTAGES = "advantages.jsonl"
CHECKPOINT = "checkpoint.pt"
TENSORBOARD = "tb"

CHECKPOINT_FORMAT = 1
"""Version of the checkpoint layout (``checkpoint["format"]``)."""
CHECKPOINT_KEYS = frozenset(
    {"format", "iteration", "global_step", "config", "actor", "critic", "actor_optimizer",
     "critic_optimizer", "normalization", "rng"}
)

_NOT_COMPARED = ("resume", "run_dir", "total_steps")  # a resumed run may be given a new total
"""Args fields that may differ between a run and its resumption."""


class RunDirError(ValueError):
    """The run directory cannot be used for this command (another run, or not a run)."""


class CheckpointError(ValueError):
    """The checkpoint cannot be read or does not have the expected layout."""


def resolve_run_dir(args: Args) -> Path:
    """``args.run_dir``, or ``runs/<env>__<algo>__<seed>`` (``/`` in the env id becomes ``-``)."""
    if args.run_dir is not None:
        return Path(args.run_dir)
    return Path("runs") / f"{args.env.replace('/', '-')}__{args.algo}__{args.seed}"


def config_to_dict(args: Args) -> dict[str, Any]:
    """The Args as a JSON-ready dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(args)))


def config_from_dict(config: dict[str, Any]) -> Args:
    """Rebuild Args from :func:`config_to_dict`'s output; unknown keys raise :class:`RunDirError`."""
    fields = {field.name for field in dataclasses.fields(Args)}
    unknown = sorted(set(config) - fields)
    if unknown:
        raise RunDirError(f"config.json has unknown options {', '.join(unknown)}")
    values = dict(config)
    values["probe_offpolicy_at"] = tuple(values.get("probe_offpolicy_at", ()))
    return Args(**values)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Any) -> None:
    """Call ``write(file)`` on a temporary file beside ``path``, fsync it, then ``os.replace`` it."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def read_config(run_dir: Path) -> dict[str, Any]:
    """The stored config.json of a run directory; :class:`RunDirError` if there is none or it is unreadable."""
    path = run_dir / CONFIG
    try:
        config = json.loads(path.read_text())
    except FileNotFoundError:
        raise RunDirError(f"{run_dir} holds no run (no {CONFIG})") from None
    except (OSError, ValueError) as exc:
        raise RunDirError(f"cannot read {path}: {exc}") from None
    if not isinstance(config, dict):
        raise RunDirError(f"{path} is not a JSON object")
    return config


def prepare_run_dir(args: Args) -> Path:
    """Create or reopen the run directory of ``args`` and write its config.json.

    With ``args.resume``, ``total_steps`` may differ from the stored run's: the run continues to the new total
    (as SB3's ``learn(..., reset_num_timesteps=False)``), and config.json records it.

    Raises:
        RunDirError: the directory holds a run and ``args.resume`` is false; it holds a run with
            another configuration; or it is a non-empty directory that holds no run.
    """
    run_dir = resolve_run_dir(args)
    config = config_to_dict(args)
    if (run_dir / CONFIG).exists():
        if not args.resume:
            raise RunDirError(
                f"{run_dir} already holds a run; pass --resume to continue it or choose another --run-dir"
            )
        stored = read_config(run_dir)
        differences = [
            f"{key}={stored.get(key)!r} (given {config.get(key)!r})"
            for key in sorted(set(stored) | set(config))
            if key not in _NOT_COMPARED and stored.get(key) != config.get(key)
        ]
        if differences:
            raise RunDirError(f"{run_dir} holds a different run: {'; '.join(differences)}")
        if stored.get("total_steps") != config["total_steps"]:  # continued to a new total (--total-steps)
            _write_config(run_dir, config)
        return run_dir
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise RunDirError(f"{run_dir} exists and holds no run (no {CONFIG}); choose another --run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_config(run_dir, config)
    return run_dir


def _write_config(run_dir: Path, config: dict[str, Any]) -> None:
    text = json.dumps(config, indent=2, sort_keys=True) + "\n"
    atomic_write(run_dir / CONFIG, lambda file: file.write(text.encode()))


def append_jsonl(path: Path, records: list[dict[str, Any]]) -> None:
    """Append one JSON line per record, flushed and fsynced before returning."""
    if not records:
        return
    with open(path, "a", encoding="utf-8") as file:
        file.write("".join(json.dumps(record) + "\n" for record in records))
        file.flush()
        os.fsync(file.fileno())


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """All complete JSON lines of ``path`` (a torn last line is skipped); ``[]`` if it does not exist."""
    if not path.exists():
        return []
    records = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict):
            records.append(record)
    return records


def write_jsonl(path: Path, records: list[dict[str, Any]]) -> None:
    """Replace ``path`` with one JSON line per record (atomically: the old file or the new one, never half)."""
    text = "".join(json.dumps(record) + "\n" for record in records)
    atomic_write(path, lambda file: file.write(text.encode()))


def truncate_jsonl(path: Path, last_iteration: int) -> None:
    """Keep only the records with ``iteration ≤ last_iteration``, a record without one counting as iteration 0
    (atomic rewrite; no-op if absent)."""
    if path.exists():
        write_jsonl(path, [record for record in read_jsonl(path) if record.get("iteration", 0) <= last_iteration])


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """``torch.save`` to a temporary file, fsync, ``os.replace``: the old or the new file, never half of one."""
    atomic_write(path, lambda file: torch.save(state, file))


def load_checkpoint(path: Path) -> dict[str, Any] | None:
    """The checkpoint at ``path`` (``weights_only=True``: a foreign file runs no code), or None if absent.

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
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": random.getstate(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore :func:`rng_state`'s output."""
    torch.set_rng_state(state["torch"])
    numpy_state = state["numpy"]
    np.random.set_state((numpy_state["kind"], numpy_state["keys"].numpy().astype(np.uint32), numpy_state["pos"],
                         numpy_state["has_gauss"], numpy_state["cached_gaussian"]))
    random.setstate(state["python"])


def run_state(args: Args, iteration: int, global_step: int, networks: dict[str, torch.nn.Module],
              optimizers: dict[str, torch.optim.Optimizer], envs: Any) -> dict[str, Any]:
    """The checkpoint after ``iteration``: networks, optimizers (GMOM's inner state included), the envs'
    normalisation statistics, the RNG states and the progress (``networks``: ``actor``, ``critic``;
    ``optimizers``: ``actor_optimizer``, ``critic_optimizer``)."""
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


def restore_run_state(checkpoint: dict[str, Any], networks: dict[str, torch.nn.Module],
                      optimizers: dict[str, torch.optim.Optimizer], envs: Any) -> tuple[int, int]:
    """Load :func:`run_state`'s checkpoint into the run's objects; returns its ``(iteration, global_step)``."""
    for name, module in {**networks, **optimizers}.items():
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
    """tensors → numpy arrays, recursively through dicts (the inverse of :func:`to_tensors`)."""
    if isinstance(tree, dict):
        return {key: to_arrays(value) for key, value in tree.items()}
    if isinstance(tree, torch.Tensor):
        return tree.numpy()
    return tree
