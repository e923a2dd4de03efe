"""The run directory: its files, atomic writes, and recovery after a kill.

::

    RUN_DIR/
      config.json      the Args of the run (atomically; one option per line, sorted: two runs diff line by line)
      metrics.jsonl    one JSON object per finished iteration, iteration 1, 2, ...
      tails.jsonl      gradient tail reports of the probe (`--probe`, `--probe-offpolicy-at`)
      checkpoint.pt    the state after the last finished iteration (`checkpoints`)
      tb/              TensorBoard events
      offpolicy.jsonl  off-policy tail reports at the stages chosen after the run (robustgrad-offpolicy)

Order of writes at the end of iteration k: metrics line (flushed, fsynced), tail lines, then the
checkpoint (temporary file, fsync, `os.replace`). A SIGKILL at any moment therefore leaves a
checkpoint of some iteration j ≤ k and logs with at least j iterations; `--resume` truncates the
logs back to iteration j (dropping any half-written line) and repeats iteration j + 1, so
metrics.jsonl never has a gap or a duplicate.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from robustgrad.ppo.config import Args

__all__ = [
    "CHECKPOINT",
    "CONFIG",
    "ADVANTAGES",
    "METRICS",
    "OFFPOLICY",
    "STAGES",
    "TAILS",
    "RunDirError",
    "append_jsonl",
    "carried_returns",
    "atomic_write",
    "config_from_dict",
    "config_to_dict",
    "prepare_run_dir",
    "read_jsonl",
    "resolve_run_dir",
    "read_config",
    "record_total",
    "truncate_jsonl",
    "write_jsonl",
]

CONFIG = "config.json"
METRICS = "metrics.jsonl"
TAILS = "tails.jsonl"
ADVANTAGES = "advantages.jsonl"
CHECKPOINT = "checkpoint.pt"
TENSORBOARD = "tb"
OFFPOLICY = "offpolicy.jsonl"
"""The file of off-policy records at the stages chosen after the run (`offpolicy`; each
record has a `stage` key, one of `STAGES` or several joined by `+`)."""
STAGES = ("init", "half", "max")
"""The off-policy stages (App. E): initialisation, ~50 % of the maximum return, the maximum return."""

_NOT_COMPARED = ("resume", "run_dir", "total_steps")  # a resumed run may be given a new total
"""Args fields that may differ between a run and its resumption."""


class RunDirError(ValueError):
    """The run directory cannot be used for this command (another run, or not a run)."""


def resolve_run_dir(args: Args) -> Path:
    """`args.run_dir`, or `runs/<env>__<algo>__<seed>` (`/` in the env id becomes `-`)."""
    if args.run_dir is not None:
        return Path(args.run_dir)
    return Path("runs") / f"{args.env.replace('/', '-')}__{args.algo}__{args.seed}"


def config_to_dict(args: Args) -> dict[str, Any]:
    """The Args as a JSON-ready dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(args)))


def config_from_dict(config: dict[str, Any]) -> Args:
    """Rebuild Args from `config_to_dict`'s output; unknown keys raise `RunDirError`."""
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
    """Call `write(file)` on a temporary file beside `path`, fsync it, then `os.replace` it."""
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
    """The stored config.json of a run directory; `RunDirError` if there is none or it is unreadable."""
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
    """Create or reopen the run directory of `args`; a new run's config.json is written here.

    With `args.resume`, `total_steps` may differ from the stored run's: the run continues to the new total
    (as SB3's `learn(..., reset_num_timesteps=False)`); config.json records it through `record_total`,
    once the caller has checked the new total against the steps the run holds.

    Raises:
        RunDirError: the directory holds a run and `args.resume` is false; it holds a run with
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
        return run_dir
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise RunDirError(f"{run_dir} exists and holds no run (no {CONFIG}); choose another --run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_config(run_dir, config)
    return run_dir


def record_total(run_dir: Path, args: Args) -> None:
    """A resumed run's config.json takes `args.total_steps` (`--total-steps`: continued to a new total); left
    as it is when the total is unchanged."""
    if read_config(run_dir).get("total_steps") != args.total_steps:
        _write_config(run_dir, config_to_dict(args))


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
    """All complete JSON lines of `path` (a torn last line is skipped); `[]` if it does not exist."""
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
    """Replace `path` with one JSON line per record (atomically: the old file or the new one, never half)."""
    text = "".join(json.dumps(record) + "\n" for record in records)
    atomic_write(path, lambda file: file.write(text.encode()))


def truncate_jsonl(path: Path, last_iteration: int) -> None:
    """Keep only the records with `iteration ≤ last_iteration`, a record without one counting as iteration 0
    (atomic rewrite; no-op if absent)."""
    if path.exists():
        write_jsonl(path, [record for record in read_jsonl(path) if record.get("iteration", 0) <= last_iteration])


def carried_returns(metrics: Sequence[dict[str, Any]]) -> np.ndarray:
    """The `episodic_return` of each metrics row, the last one carried forward over iterations that finished no
    episode (NaN before the first): the one definition of a run's per-iteration return."""
    out, last = np.full(len(metrics), np.nan), np.nan
    for i, record in enumerate(metrics):
        value = record.get("episodic_return")
        last = last if value is None else float(value)
        out[i] = last
    return out
