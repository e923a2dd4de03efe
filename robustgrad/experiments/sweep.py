"""`robustgrad-sweep`: a grid of reference-PPO runs, one run directory per grid point, resumable.

::

    robustgrad-sweep --envs Hopper-v5 dm_control/cheetah-run-v0 --algos ppo ppo-noclip \\
        --seeds 1 2 3 --total-steps 1000000 --learning-rate 8e-5 1e-4 --out runs/sweep

The grid is the product of `--envs`, `--algos`, `--seeds` and every extra `--<field> v1 v2 ...`
where `<field>` is an option of `Args` (`robustgrad-ppo --help`); a
field given one value (or a bare boolean flag such as `--probe`) is passed to every run. Each value
is parsed exactly as `robustgrad-ppo` parses it, and the algo's preset supplies everything not given.

Run directories are named from the grid point's values: `<env>__<algo>[__<field>=<value>...]__s<seed>`
with the swept fields (those given two or more values) in name order, `/` and other unsafe
characters replaced by `-`. The same command therefore always maps a point to the same directory:

- a run whose checkpoint holds all its planned iterations (`total_steps // steps_per_iteration`)
  is skipped;
- any other run is started, or continued from its checkpoint with the PPO's `--resume`;
- a run that fails is reported with its error; the other runs go on, and the exit status is 1.

With `--store DIR` (the results store, `robustgrad.experiments.records`), a point whose record is in DIR
is skipped without looking at its run directory, and a run that finishes is turned into a record there:
first, if it kept snapshots (`--snapshot-every`), the off-policy protocol at the stages chosen from
its returns (`robustgrad.ppo.offpolicy.measure_stages`), then `robustgrad.experiments.records.export_run`.
A store committed as runs finish lets another machine continue the sweep without repeating one.

Backends: `local` (a process pool of `--workers` processes, default the number of cores, one
torch thread per run) and `ray` (one Ray task per run, `num_cpus=1`; `--address` connects to a
running cluster, otherwise Ray starts a local one; needs the checkout's `ray` extra). On a
cluster, `--out` must be a directory that every node sees (a shared file system).

The sweep ends with a summary table: mean ± std over seeds of each run's final return
(`robustgrad.experiments.records.final_return`, the number docs/RESULTS.md prints) per env, algo and swept
field.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import itertools
import math
import os
import re
import sys
import time
import traceback
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

import numpy as np

from robustgrad.experiments import records
from robustgrad.ppo import rundir
from robustgrad.ppo.config import ALGOS, Args, ConfigError

__all__ = [
    "GridPoint",
    "RunResult",
    "SweepError",
    "expand_grid",
    "final_return",
    "is_finished",
    "main",
    "parse_sweep_args",
    "run_point",
    "run_sweep",
    "summary_table",
]


_GRID_AXES = ("env", "algo", "seed")
"""Fields that have their own sweep options (`--envs`, `--algos`, `--seeds`)."""
_RESERVED = ("run_dir", "resume")
"""Fields the sweep sets itself."""
_UNSAFE = re.compile(r"[^A-Za-z0-9._+=-]+")
_FIELDS = {f.name: f for f in dataclasses.fields(Args)}


class SweepError(ValueError):
    """A sweep command line that cannot be expanded into runs (the message names the option)."""


@dataclass(frozen=True)
class GridPoint:
    """One run of the sweep.

    Attributes:
        env: environment id.
        algo: preset name.
        seed: the run's seed.
        fields: the other options of this point as `(field, value tokens)` pairs, in name order;
            the tokens are what `robustgrad-ppo` would be given (`()` for a bare boolean flag).
        swept: the field names that vary across the grid (they appear in `name`).
    """

    env: str
    algo: str
    seed: int
    fields: tuple[tuple[str, tuple[str, ...]], ...] = ()
    swept: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        """The run directory's name: stable for the same values, filesystem-safe."""
        parts = [self.env, self.algo]
        parts += [f"{name}={'-'.join(tokens) or 'true'}" for name, tokens in self.fields if name in self.swept]
        parts.append(f"s{self.seed}")
        return "__".join(_UNSAFE.sub("-", part) for part in parts)

    def argv(self, run_dir: Path) -> list[str]:
        """The `robustgrad-ppo` command line of this point (always with `--resume`)."""
        argv = ["--env", self.env, "--algo", self.algo, "--seed", str(self.seed), "--run-dir", str(run_dir), "--resume"]
        for name, tokens in self.fields:
            argv += [_flag(name, tokens), *_values(name, tokens)]
        return argv

    def label(self) -> str:
        """`env algo field=value ...` without the seed (the summary table's row key)."""
        parts = [self.env, self.algo]
        parts += [f"{name}={' '.join(tokens)}" for name, tokens in self.fields if name in self.swept]
        return " ".join(parts)


@dataclass
class RunResult:
    """What became of one grid point.

    Attributes:
        name: the run directory's name.
        status: `"skipped"` (already finished), `"finished"` (ran to the end now) or `"failed"`.
        iterations: iterations in the checkpoint at the end (in the record, for a point the store holds).
        final_return: `final_return` of the run, or of its record (None without any finished episode).
        wall_s: seconds this sweep spent on the run.
        error: the failure's last traceback line (`"failed"` only).
    """

    name: str
    status: str
    iterations: int = 0
    final_return: Optional[float] = None
    wall_s: float = 0.0
    error: Optional[str] = None


@dataclass
class SweepSpec:
    """A parsed `robustgrad-sweep` command line."""

    points: list[GridPoint]
    out: Path
    backend: str = "local"
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)
    address: Optional[str] = None
    dry_run: bool = False
    store: Optional[Path] = None


def _flag(name: str, tokens: tuple[str, ...]) -> str:
    """`--name`; for a boolean field given `false`, `--no-name` (tyro's flag pair)."""
    flag = name.replace("_", "-")
    if _is_bool(name) and tokens and tokens[0].lower() in ("false", "0", "no"):
        return f"--no-{flag}"
    return f"--{flag}"


def _values(name: str, tokens: tuple[str, ...]) -> tuple[str, ...]:
    return () if _is_bool(name) else tokens


def _is_bool(name: str) -> bool:
    return _FIELDS[name].type in (bool, "bool")


def _field_name(flag: str) -> str:
    """The Args field of `--flag` (dashes or underscores); `SweepError` naming the closest one."""
    name = flag.lstrip("-").replace("-", "_")
    if name in _FIELDS and name not in _RESERVED and name not in _GRID_AXES:
        return name
    if name in _GRID_AXES:
        raise SweepError(f"--{name.replace('_', '-')} is a grid axis: use --{name}s")
    if name in _RESERVED:
        raise SweepError(f"--{name.replace('_', '-')} is set by the sweep (one directory per point under --out)")
    choices = [n.replace("_", "-") for n in _FIELDS if n not in _RESERVED and n not in _GRID_AXES]
    close = difflib.get_close_matches(name.replace("_", "-"), choices, n=1)
    hint = f"; did you mean --{close[0]}?" if close else "; robustgrad-ppo --help lists the options"
    raise SweepError(f"unknown option {flag}{hint}")


def _split_fields(tokens: Sequence[str]) -> dict[str, list[tuple[str, ...]]]:
    """`--field v1 v2 --flag --other v` → `{field: [(v1,), (v2,)], flag: [()], other: [(v,)]}`.

    Each value is a one-token value of the field, except for tuple fields (`--probe-offpolicy-at`),
    whose values are single comma lists too; a boolean flag without values is one point `()`.
    """
    fields: dict[str, list[tuple[str, ...]]] = {}
    current: Optional[str] = None
    for token in tokens:
        if token.startswith("--"):
            current = _field_name(token)
            if current in fields:
                raise SweepError(f"{token} is given twice")
            fields[current] = []
        elif current is None:
            raise SweepError(f"unexpected value {token!r} before any --option")
        else:
            fields[current].append((token,))
    for name, values in fields.items():
        if not values:
            if not _is_bool(name):
                raise SweepError(f"--{name.replace('_', '-')} needs at least one value")
            values.append(())
        if _is_bool(name):
            bad = [v[0] for v in values if v and v[0].lower() not in ("true", "false", "1", "0", "yes", "no")]
            if bad:
                raise SweepError(f"--{name.replace('_', '-')} is a flag: give no value, or true/false (got {bad[0]!r})")
    return fields


def expand_grid(
    envs: Sequence[str],
    algos: Sequence[str],
    seeds: Sequence[int],
    fields: Optional[dict[str, list[tuple[str, ...]]]] = None,
) -> list[GridPoint]:
    """The product of the axes, env-major then algo, swept fields, seed (a stable order).

    Examples:
        >>> points = expand_grid(["Hopper-v5"], ["ppo", "a2c"], [1, 2], {"learning_rate": [("8e-5",), ("1e-4",)]})
        >>> len(points), points[0].name
        (8, 'Hopper-v5__ppo__learning_rate=8e-5__s1')

    Raises:
        SweepError: an empty axis, an unknown algo, or a value given twice on one axis.
    """
    fields = dict(sorted((fields or {}).items()))
    for axis, values in (("envs", envs), ("algos", algos), ("seeds", seeds), *fields.items()):
        if not values:
            raise SweepError(f"--{axis} needs at least one value")
        if len(set(values)) != len(values):
            raise SweepError(f"--{axis} lists a value twice")
    unknown = [algo for algo in algos if algo not in ALGOS]
    if unknown:
        raise SweepError(f"unknown algo {unknown[0]!r}; choose from {', '.join(ALGOS)}")
    swept = tuple(name for name, values in fields.items() if len(values) > 1)
    names = list(fields)
    combos = list(itertools.product(*(fields[name] for name in names)))
    return [
        GridPoint(env, algo, int(seed), tuple(zip(names, combo)), swept)
        for seed, env, algo, combo in itertools.product(seeds, envs, algos, combos)
    ]


def parse_sweep_args(argv: Sequence[str]) -> SweepSpec:
    """Parse a `robustgrad-sweep` command line (module docstring); `SweepError` on bad input."""
    parser = argparse.ArgumentParser(
        prog="robustgrad-sweep",
        allow_abbrev=False,
        description="Run a grid of robustgrad-ppo runs; any robustgrad-ppo option may be given as --<option> V1 V2 ...",
    )
    parser.add_argument("--envs", nargs="+", required=True, help="environment ids")
    parser.add_argument("--algos", nargs="+", default=["ppo"], help=f"presets ({', '.join(ALGOS)})")
    parser.add_argument("--seeds", nargs="+", type=int, default=[1], help="seeds (default 1)")
    parser.add_argument("--out", required=True, help="directory that holds one run directory per grid point")
    parser.add_argument("--backend", choices=("local", "ray"), default="local", help="local process pool or Ray")
    parser.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="local backend: parallel runs (default: the number of cores)",
    )
    parser.add_argument(
        "--address", default=None, help="ray backend: address of a running cluster (default: start one)"
    )
    parser.add_argument(
        "--dry-run", action="store_true", help="list the grid points and their directories, run nothing"
    )
    parser.add_argument(
        "--store", default=None, help="results store: skip points recorded there, record each run that finishes"
    )
    known, rest = parser.parse_known_args(list(argv))
    if known.workers < 1:
        raise SweepError(f"--workers must be positive, got {known.workers}")
    points = expand_grid(known.envs, known.algos, known.seeds, _split_fields(rest))
    store = None if known.store is None else Path(known.store)
    return SweepSpec(points, Path(known.out), known.backend, known.workers, known.address, known.dry_run, store)


# ------------------------------------------------------------------------------------------------
# One run (executed in a worker process or a Ray task)
# ------------------------------------------------------------------------------------------------


def _planned_iterations(args: Args) -> int:
    return args.total_steps // args.steps_per_iteration


def _checkpoint_iteration(run_dir: Path) -> int:
    from robustgrad.ppo.checkpoints import load_checkpoint  # torch: only where a run is checked or started

    state = load_checkpoint(run_dir / rundir.CHECKPOINT)
    return 0 if state is None else int(state["iteration"])


def is_finished(run_dir: Path, args: Args) -> bool:
    """Whether `run_dir` holds a checkpoint of all of `args`' planned iterations."""
    return _checkpoint_iteration(run_dir) >= _planned_iterations(args)


def final_return(run_dir: Path) -> Optional[float]:
    """The run's `robustgrad.experiments.records.final_return` (None if no episode finished)."""
    return _final_return(rundir.read_jsonl(run_dir / rundir.METRICS))


def _final_return(metrics: list[dict]) -> Optional[float]:
    value = records.final_return(metrics)
    return None if math.isnan(value) else value


def run_point(point: GridPoint, out: str, store: Optional[str] = None) -> RunResult:
    """Run (or resume, or skip) one grid point under `out`, and record it in `store` if given (module
    docstring); never raises: a failure is a `"failed"` result."""
    start = time.perf_counter()
    run_dir = Path(out) / point.name
    try:
        import torch

        from robustgrad.ppo import offpolicy
        from robustgrad.ppo.cli import parse_train_args
        from robustgrad.ppo.train import train

        record = None if store is None else records.record_path(store, point.name)
        if record is not None and record.exists():
            metrics = records.read_record(record)["metrics"]
            return RunResult(
                point.name, "skipped", metrics[-1]["iteration"], _final_return(metrics), time.perf_counter() - start
            )
        torch.set_num_threads(1)
        args = parse_train_args(point.argv(run_dir))
        status = "skipped"
        if not is_finished(run_dir, args):
            train(dataclasses.replace(args, torch_threads=1))
            status = "finished"
        if record is not None:
            if args.snapshot_every:
                offpolicy.measure_stages(run_dir)
            records.export_run(run_dir, record)
        return RunResult(
            point.name, status, _checkpoint_iteration(run_dir), final_return(run_dir), time.perf_counter() - start
        )
    except (Exception, SystemExit) as exc:  # isolate the run (SystemExit: tyro rejecting a value)
        last = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return RunResult(point.name, "failed", 0, None, time.perf_counter() - start, " ".join(last.split()))


def _check_points(points: Iterable[GridPoint], out: Path) -> None:
    """Parse every point's command line before anything runs, so that a bad value fails the sweep at once."""
    from robustgrad.ppo.cli import parse_train_args

    for point in points:
        argv = point.argv(out / point.name)
        try:
            parse_train_args(argv)
        except SystemExit:
            raise SweepError(f"robustgrad-ppo rejects the options of {point.name}: {' '.join(argv)}") from None
        except ConfigError as exc:
            raise SweepError(f"{point.name}: {exc}") from None


# ------------------------------------------------------------------------------------------------
# Backends
# ------------------------------------------------------------------------------------------------


def _local(
    points: list[GridPoint],
    out: Path,
    store: Optional[str],
    workers: int,
    on_result: Callable[[GridPoint, RunResult], None],
) -> list[RunResult]:
    results: dict[int, RunResult] = {}
    context = get_context("spawn")  # a fresh interpreter per worker: no inherited torch threads or env state
    with ProcessPoolExecutor(max_workers=min(workers, len(points)), mp_context=context) as pool:
        futures: dict[Future, int] = {
            pool.submit(run_point, point, str(out), store): i for i, point in enumerate(points)
        }
        for future in as_completed(futures):
            i = futures[future]
            try:
                results[i] = future.result()
            except Exception as exc:  # the worker process itself died (killed, out of memory)
                results[i] = RunResult(points[i].name, "failed", error=f"worker died: {type(exc).__name__}: {exc}")
            on_result(points[i], results[i])
    return [results[i] for i in range(len(points))]


def _ray(
    points: list[GridPoint],
    out: Path,
    store: Optional[str],
    address: Optional[str],
    on_result: Callable[[GridPoint, RunResult], None],
) -> list[RunResult]:
    try:
        import ray
    except ImportError:
        raise SweepError(
            "--backend ray needs Ray: install the checkout's ray extra, pip install -e '.[ray]' in it"
        ) from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_point)
        # ray's stubs count only run_point's first parameter (the others have defaults)
        refs = {task.remote(point, str(out.resolve()), store): i for i, point in enumerate(points)}  # type: ignore[call-arg]
        results: dict[int, RunResult] = {}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            i = refs[done[0]]
            try:
                results[i] = ray.get(done[0])
            except Exception as exc:  # the task's worker died
                results[i] = RunResult(points[i].name, "failed", error=f"ray task failed: {type(exc).__name__}")
            on_result(points[i], results[i])
    finally:
        if started:
            ray.shutdown()
    return [results[i] for i in range(len(points))]


def run_sweep(
    points: list[GridPoint],
    out: str | Path,
    *,
    backend: str = "local",
    workers: int = 1,
    address: Optional[str] = None,
    store: Optional[str | Path] = None,
    on_result: Optional[Callable[[GridPoint, RunResult], None]] = None,
) -> list[RunResult]:
    """Run every point (module docstring) and return their results in grid order.

    Raises:
        SweepError: a point whose options `robustgrad-ppo` rejects (checked before anything runs),
            or `backend="ray"` without Ray installed.
    """
    out = Path(out)
    _check_points(points, out)
    out.mkdir(parents=True, exist_ok=True)
    callback = on_result or (lambda point, result: None)
    store = None if store is None else str(Path(store).resolve())
    if backend == "local":
        return _local(points, out, store, workers, callback)
    if backend == "ray":
        return _ray(points, out, store, address, callback)
    raise SweepError(f"unknown backend {backend!r}; choose local or ray")


def summary_table(points: Sequence[GridPoint], results: Sequence[RunResult]) -> str:
    """Mean ± std of the final return over seeds, one row per env, algo and swept-field values."""
    rows: dict[str, list[RunResult]] = {}
    for point, result in zip(points, results):
        rows.setdefault(point.label(), []).append(result)
    width = max([len("run")] + [len(key) for key in rows])
    lines = [f"{'run':<{width}}  {'final return':>20}  {'runs':>4}  {'failed':>6}"]
    for key, members in rows.items():
        values = [r.final_return for r in members if r.status != "failed" and r.final_return is not None]
        failed = sum(r.status == "failed" for r in members)
        shown = f"{np.mean(values):9.1f} ± {np.std(values):8.1f}" if values else f"{'n/a':>20}"
        lines.append(f"{key:<{width}}  {shown:>20}  {len(members):>4}  {failed:>6}")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> None:
    """`robustgrad-sweep` (module docstring): exit 0 when every run finished, 1 if any failed, 2 on bad input."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        spec = parse_sweep_args(argv)
        if spec.dry_run:
            for point in spec.points:
                print(f"{spec.out / point.name}: robustgrad-ppo {' '.join(point.argv(spec.out / point.name))}")
            print(f"{len(spec.points)} runs", flush=True)
            return
        total = len(spec.points)
        done = [0]
        print(f"robustgrad-sweep: {total} runs under {spec.out} ({spec.backend})", flush=True)

        def report(point: GridPoint, result: RunResult) -> None:
            done[0] += 1
            detail = (
                f"error: {result.error}"
                if result.status == "failed"
                else (
                    f"{result.iterations} iterations, final return "
                    + ("n/a" if result.final_return is None else f"{result.final_return:.1f}")
                )
            )
            print(
                f"[{done[0]:>{len(str(total))}}/{total}] {result.status:<8} {point.name} "
                f"({result.wall_s:.0f} s) {detail}",
                flush=True,
            )

        results = run_sweep(
            spec.points,
            spec.out,
            backend=spec.backend,
            workers=spec.workers,
            address=spec.address,
            store=spec.store,
            on_result=report,
        )
    except SweepError as exc:
        print(f"robustgrad-sweep: error: {exc}", file=sys.stderr)
        sys.exit(2)
    print(summary_table(spec.points, results), flush=True)
    failed = [r for r in results if r.status == "failed"]
    if failed:
        print(f"{len(failed)} of {len(results)} runs failed", file=sys.stderr)
        sys.exit(1)
