"""The results store: one compact record per finished run, kept in the repository (`docs/results/`).

Run directories are large (checkpoints, snapshots, TensorBoard) and live on one machine; a record holds
what the figures, tables and docs/RESULTS.md are made of, in ~0.1–0.3 MB of gzipped JSON::

    {"format": 1, "name": ..., "config": {Args},
     "code": {"commit", "torch", "gymnasium", "mujoco", "dm_control", "python"},
     "metrics": {key: [value per iteration]},                 every metrics.jsonl field, columnar
     "tails": {key: [value per record]},                      on-policy reports (every field)
     "offpolicy": {key: [value per record]},                  the stages' reports (OFFPOLICY_KEYS)
     "stages": {"init": 1, "half": K, "max": K'},
     "advantage_histograms": {"edges": [...], "iterations": [...], "neg": [[...]], "pos": [[...]]}}

Floats keep `DIGITS` significant digits. `export_run` writes a record from a run directory,
`read_record` reads one back as rows, as the run directory's files hold them.
"""

from __future__ import annotations

import gzip
import json
import math
import platform
import subprocess
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import numpy as np

from robustgrad.gmom.estimators import REFERENCE, label
from robustgrad.ppo import rundir
from robustgrad.ppo.config import PRESETS
from robustgrad.ppo.rundir import OFFPOLICY, STAGES, carried_returns

__all__ = [
    "DIGITS",
    "FINAL",
    "HISTOGRAM_EDGES",
    "OFFPOLICY_KEYS",
    "RECORD_FORMAT",
    "SETTINGS",
    "Run",
    "StoreError",
    "advantage_histograms",
    "carried_returns",
    "export_run",
    "final_return",
    "load_records",
    "load_runs",
    "read_record",
    "record_path",
    "select",
    "tail_mean",
]

RECORD_FORMAT = 1
DIGITS = 5
"""Significant digits kept of every float."""
OFFPOLICY_KEYS = (
    "stage",
    "iteration",
    "phase",
    "step",
    "network",
    "variant",
    "n",
    "kurtosis",
    "alpha",
    "gaussian_fraction",
    "ratio/kurtosis",
    "ratio/grad_over_scalar_kurtosis",
    "advantage/kurtosis",
    "advantage/grad_over_scalar_kurtosis",
)
"""The fields of the off-policy reports a record keeps (the figures' and tables'); on-policy ones keep all."""
HISTOGRAM_EDGES = np.linspace(-12.0, 4.0, 65)
"""Bin edges of log|Â| for the advantage histograms (App. G); values outside fall in the end bins."""
_PACKAGES = ("torch", "gymnasium", "mujoco", "dm-control")
SETTINGS = {"learning_rate": "lr", "gmom_inner_lr": "inner lr", "adam_eps": "Adam ε"}
"""The optimiser's settings that name a run's group when they differ from its preset's (config key: label)."""


class StoreError(ValueError):
    """A record that cannot be written or read (the message names the file)."""


def record_path(store: str | Path, name: str) -> Path:
    """The record of run `name` in `store`."""
    return Path(store) / f"{name}.json.gz"


def _compact(value: Any) -> Any:
    if isinstance(value, float) and math.isfinite(value) and value != 0.0:
        return float(f"{value:.{DIGITS}g}")
    return value


def _columns(records: list[dict[str, Any]], keys: Optional[Iterable[str]] = None) -> dict[str, list[Any]]:
    """Rows → `{key: [value per row]}` (None where a row lacks the key), floats compacted."""
    names = list(keys) if keys is not None else sorted({key for record in records for key in record})
    return {name: [_compact(record.get(name)) for record in records] for name in names}


def _rows(columns: dict[str, list[Any]]) -> list[dict[str, Any]]:
    """The inverse of `_columns`: rows without the keys that were None."""
    count = len(next(iter(columns.values()), []))
    return [{key: values[i] for key, values in columns.items() if values[i] is not None} for i in range(count)]


def advantage_histograms(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts of log|Â| by sign over `HISTOGRAM_EDGES`, per record of advantages.jsonl (App. G)."""
    neg: list[list[int]] = []
    pos: list[list[int]] = []
    for record in records:
        adv = np.asarray(record["advantages"], dtype=np.float64)
        for sign, out in ((adv < 0, neg), (adv > 0, pos)):
            logs = np.clip(np.log(np.abs(adv[sign])), HISTOGRAM_EDGES[0], HISTOGRAM_EDGES[-1])
            out.append(np.histogram(logs, HISTOGRAM_EDGES)[0].tolist())
    return {
        "edges": HISTOGRAM_EDGES.tolist(),
        "iterations": [record["iteration"] for record in records],
        "neg": neg,
        "pos": pos,
    }


def _code() -> dict[str, Any]:
    """The commit of this checkout (None outside git) and the versions that ran."""
    try:
        commit = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=10
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        commit = None
    versions: dict[str, Optional[str]] = {}
    for package in _PACKAGES:
        try:
            versions[package.replace("-", "_")] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package.replace("-", "_")] = None
    return {"commit": commit, "python": platform.python_version(), **versions}


def export_run(run_dir: str | Path, target: str | Path) -> Path:
    """Write the record of the run in `run_dir` to `target` (atomically); returns `target`.

    Raises:
        RunDirError: no run in `run_dir`. StoreError: the run has no finished iteration.
    """
    run_dir, target = Path(run_dir), Path(target)
    metrics = rundir.read_jsonl(run_dir / rundir.METRICS)
    if not metrics:
        raise StoreError(f"{run_dir} has no finished iteration to store")
    offpolicy = rundir.read_jsonl(run_dir / OFFPOLICY)
    chosen = {name: record["iteration"] for record in offpolicy for name in record["stage"].split("+")}
    record = {
        "format": RECORD_FORMAT,
        "name": target.name.removesuffix(".json.gz"),
        "config": rundir.read_config(run_dir),
        "code": _code(),
        "metrics": _columns(metrics),
        "tails": _columns([r for r in rundir.read_jsonl(run_dir / rundir.TAILS) if r["phase"] == "on-policy"]),
        "offpolicy": _columns(offpolicy, OFFPOLICY_KEYS),
        "stages": {name: chosen[name] for name in STAGES if name in chosen},
        "advantage_histograms": advantage_histograms(rundir.read_jsonl(run_dir / rundir.ADVANTAGES)),
    }
    data = gzip.compress(json.dumps(record, separators=(",", ":")).encode(), mtime=0)
    target.parent.mkdir(parents=True, exist_ok=True)
    rundir.atomic_write(target, lambda file: file.write(data))
    return target


def read_record(path: str | Path) -> dict[str, Any]:
    """A record with its columns turned back into rows: `metrics`, `tails` and `offpolicy` are lists of dicts.

    Raises:
        StoreError: the file is missing, not a gzipped JSON record, or of another format.
    """
    path = Path(path)
    try:
        record = json.loads(gzip.decompress(path.read_bytes()))
    except FileNotFoundError:
        raise StoreError(f"no record {path}") from None
    except (OSError, EOFError, ValueError) as exc:
        raise StoreError(f"cannot read record {path}: {type(exc).__name__}") from None
    if not isinstance(record, dict) or record.get("format") != RECORD_FORMAT:
        raise StoreError(f"{path} is not a results record of format {RECORD_FORMAT}")
    for key in ("metrics", "tails", "offpolicy"):
        record[key] = _rows(record[key])
    return record


FINAL = 10
"""The final return of a run is the mean of its carried-forward episodic returns over its last this-many
iterations (`final_return`); a final score likewise of its normalised curve."""


def tail_mean(values: Sequence[float] | np.ndarray, last: int = FINAL) -> float:
    """The mean of the finite values among the last `last` (NaN if none is finite)."""
    tail = np.asarray(values, dtype=np.float64)[-last:]
    return float(np.nanmean(tail)) if np.isfinite(tail).any() else float("nan")


def final_return(metrics: Sequence[dict[str, Any]], last: int = FINAL) -> float:
    """A run's final return from its metrics rows: `tail_mean` of `carried_returns` (NaN when no
    episode finished). The one definition: the sweep's summary and docs/RESULTS.md print this number."""
    return tail_mean(carried_returns(metrics), last)


@dataclass
class Run:
    """One run's config, metrics, tail records (on- and off-policy) and advantage histograms.

    Attributes:
        source: the run directory or the store record it was read from.
        advantages: `advantage_histograms` of its probed iterations (empty
            `iterations` when it recorded none).
    """

    source: Path
    config: dict[str, Any]
    metrics: list[dict[str, Any]]
    tails: list[dict[str, Any]]
    advantages: dict[str, Any]

    @property
    def env(self) -> str:
        """The environment id."""
        return self.config["env"]

    @property
    def group(self) -> str:
        """`algo`, with `(N epochs)` when the policy epochs differ from the preset's, `[aggregator]` when the
        aggregator differs from the preset's or the log-std takes the mean (`[gmom, log-std mean]`), the
        optimiser's settings that differ from the preset's (`(lr 5e-05)`, `(inner lr 8e-05)`,
        `(Adam ε 0.125)`), and `(annealed lr)`."""
        algo = self.config["algo"]
        epochs = self.config["policy_epochs"]
        group = algo if epochs == PRESETS[algo].policy_epochs else f"{algo} ({epochs} epochs)"
        if self.custom_aggregator:
            group = f"{group} [{self.aggregator}]"
        if self.custom_settings:
            group = f"{group} ({', '.join(self.custom_settings)})"
        return f"{group} (annealed lr)" if self.config.get("anneal_lr") else group

    @property
    def custom_aggregator(self) -> bool:
        """Whether the run's aggregator is not its preset's (another estimator, or the log-std on the mean)."""
        preset = PRESETS[self.config["algo"]].aggregator
        return (
            self.config.get("aggregator", preset) != preset or self.config.get("log_std_aggregator", "same") != "same"
        )

    @property
    def custom_settings(self) -> list[str]:
        """The optimiser's settings of `SETTINGS` that differ from the run's preset, as `"label value"`."""
        preset = PRESETS[self.config["algo"]]
        return [
            f"{label} {self.config[key]:g}"
            for key, label in SETTINGS.items()
            if self.config.get(key, getattr(preset, key)) != getattr(preset, key)
        ]

    @property
    def custom(self) -> bool:
        """Whether the run departs from its preset's aggregator or optimiser settings (Table 1 as the preset sets
        it)."""
        return self.custom_aggregator or bool(self.custom_settings)

    @property
    def aggregator(self) -> str:
        """The aggregator with its options (`clipped-mean c=2`, `trimmed-mean t=1`: `estimators.label`) and
        `, log-std mean` when the log-std takes the mean (records written before these options existed: the
        defaults)."""
        name = label(self.config.get("aggregator", PRESETS[self.config["algo"]].aggregator), self.config)
        return f"{name}, log-std mean" if self.config.get("log_std_aggregator", "same") == "mean" else name

    @property
    def update_step(self) -> str:
        """How the run's minibatch steps were computed: `"written out"` (`robustgrad.ppo.explicit`: the plain mean,
        in runs recorded since that path) or `"autograd"` (every robust estimator, and every earlier run)."""
        plain = self.config.get("aggregator", PRESETS[self.config["algo"]].aggregator) == REFERENCE
        return "written out" if plain and self.config.get("explicit_update", False) else "autograd"

    def returns(self) -> np.ndarray:
        """Episodic return per iteration, carried forward over iterations that finished no episode."""
        return carried_returns(self.metrics)

    def final_return(self, step: Optional[int] = None) -> float:
        """`final_return` of the run (up to `step` environment steps if given)."""
        metrics = self.metrics if step is None else self.metrics[: step // self.config["steps_per_iteration"]]
        return final_return(metrics)


def _by_stage(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One record per stage: a record that serves several (`"half+max"`) is repeated for each."""
    return [
        {**record, "stage": stage} if "stage" in record else record
        for record in records
        for stage in record.get("stage", "").split("+")
    ]


def load_runs(run_dirs: Iterable[str | Path]) -> list[Run]:
    """Read the run directories (`RunDirError` for one that holds no run)."""
    runs = []
    for run_dir in map(Path, run_dirs):
        tails = rundir.read_jsonl(run_dir / rundir.TAILS) + _by_stage(rundir.read_jsonl(run_dir / OFFPOLICY))
        runs.append(
            Run(
                run_dir,
                rundir.read_config(run_dir),
                rundir.read_jsonl(run_dir / rundir.METRICS),
                tails,
                advantage_histograms(rundir.read_jsonl(run_dir / rundir.ADVANTAGES)),
            )
        )
    return runs


def load_records(paths: Iterable[str | Path]) -> list[Run]:
    """Read results-store records (`StoreError` for one that is not a record)."""
    runs = []
    for path in map(Path, paths):
        record = read_record(path)
        runs.append(
            Run(
                path,
                record["config"],
                record["metrics"],
                record["tails"] + _by_stage(record["offpolicy"]),
                record["advantage_histograms"],
            )
        )
    return runs


def select(runs: Iterable[Run], group: Optional[str] = None, **where: Any) -> list[dict[str, Any]]:
    """Tail records of the runs (of `group`) whose fields equal `where`, each tagged with its run index."""
    records = []
    for index, run in enumerate(runs):
        if group is not None and run.group != group:
            continue
        for record in run.tails:
            if all(record.get(key) == value for key, value in where.items()):
                records.append({**record, "_run": index})
    return records
