"""docs/RESULTS.md's tables: the store's runs indexed (`Runs`), the cells' formats, and the tables of the
runs as a whole (compute, returns, scores, stages); the claims' tables are `claims`',
the aggregators' `tamed`'s, and `results` builds them all.

Conventions (stated once, used by every table):

- the **final return** of a run is the mean episodic return of its last `FINAL` iterations (returns
  carried forward over iterations that finish no episode); `early` is the same at 150k steps;
- the **normalised score** is (R − R_random) / (R_PPO,max − R_random), R_PPO,max the largest seed-averaged
  per-iteration return of the `ppo` runs on that task (the paper's Fig. 5 reference);
- per task: mean over runs [min…max] (n runs) up to `SEED_RANGE` runs, mean [95 % bootstrap CI] beyond;
  across a family's tasks: the IQM and the probability
  of improvement with stratified-bootstrap 95 % CIs over every run of every task (`robustgrad.experiments.stats`;
  "(3×3)": 3 runs on each of 3 tasks, "(5+5+3)": counts that differ);
- on-policy statistics "a → b": mean over runs of the first `WINDOW` probed iterations → the last ones;
  off-policy "a → b": the first → the last epoch (32 steps) of the 320 steps at a stage.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from robustgrad.experiments import records, stats
from robustgrad.experiments.records import Run
from robustgrad.families import OTHER, TITLES, family_of

__all__ = [
    "ALGOS",
    "CLEANRL_V4",
    "SEED_RANGE",
    "TABLES",
    "WINDOW",
    "Runs",
    "cell",
    "cell_final",
    "final_std",
    "fmt",
    "kl_summary",
    "load_rows",
    "markdown_table",
    "median_kl",
    "metric",
    "shape",
    "signed",
    "spread",
    "window_median",
]

EARLY_STEP = 150_000
"""The step of the "early training" figures (the scale of this project's first reproduction)."""
WINDOW = 5
"""Probed iterations averaged at each end of training for the on-policy "a → b" figures."""
ALGOS = ("ppo", "ppo-noclip", "robust-ppo-noclip", "a2c")
CLEANRL_V4 = {"HalfCheetah-v4": (1442.64, 46.03), "Walker2d-v4": (2287.95, 571.78), "Hopper-v4": (2382.86, 271.74)}
"""CleanRL's `ppo_continuous_action.py` at 1M steps on the v4 tasks, mean ± std over 3 seeds: its docs'
benchmark table (docs.cleanrl.dev, rl-algorithms/ppo, "Experiment results", tag pr-424)."""


def fmt(estimate: Optional[stats.Estimate], digits: int = 2) -> str:
    if estimate is None:
        return "n/a"
    return f"{estimate.value:.{digits}f} [{estimate.low:.{digits}f}, {estimate.high:.{digits}f}]"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


class Runs:
    """The store's runs, indexed the ways the tables need them, and the store's other rows the tables read
    (`rows`: file in the store → its rows, `load_rows`; a file the store lacks has none)."""

    def __init__(
        self,
        runs: Sequence[Run],
        random: dict[str, float],
        rows: Optional[Mapping[str, Sequence[dict[str, Any]]]] = None,
    ) -> None:
        self.runs = list(runs)
        self.random = random
        self.rows = {name: list(values) for name, values in (rows or {}).items()}
        self.main = [run for run in runs if not run.config.get("anneal_lr")]
        normalised = stats.normalised_returns(self.runs, random)  # the reference: the constant-lr ppo runs
        self.normalised = {id(run): normalised[i] for i, run in enumerate(self.runs) if i in normalised}

    def of(self, env: str, group: str) -> list[Run]:
        return [run for run in self.runs if run.env == env and run.group == group]

    def present(self, groups: Sequence[str], envs: Sequence[str]) -> list[str]:
        """The ``groups`` (in their order) that have a run on one of ``envs``."""
        return [group for group in groups if any(run.group == group and run.env in envs for run in self.runs)]

    def envs(self, family: Optional[str] = None) -> list[str]:
        order = [*TITLES, OTHER]
        envs = sorted({run.env for run in self.main}, key=lambda env: (order.index(family_of(env)), env))
        return [env for env in envs if family is None or family_of(env) == family]

    def score(self, run: Run, step: Optional[int] = None) -> float:
        """The run's normalised final score (NaN without a PPO reference on its task)."""
        curve = self.normalised.get(id(run))
        if curve is None:
            return float("nan")
        if step is not None:
            curve = curve[: step // run.config["steps_per_iteration"]]
        return records.tail_mean(curve)

    def matrix(
        self, family: str, group: str, step: Optional[int] = None, envs: Optional[Sequence[str]] = None
    ) -> Optional[dict[str, np.ndarray]]:
        """Normalised scores, task → runs, of `group` on the family's tasks (see `values`)."""
        return self.values(family, group, lambda run: self.score(run, step), envs)

    def values(
        self, family: str, group: str, value: Callable[[Run], float], envs: Optional[Sequence[str]] = None
    ) -> Optional[dict[str, np.ndarray]]:
        """`value` of each run of `group` with a finite one, task → runs in seed order, on the family's tasks
        (or on `envs`): every run, however many each task has; None if a task has none."""
        scores = {}
        for env in self.envs(family) if envs is None else envs:
            runs = sorted(self.of(env, group), key=lambda run: run.config["seed"])
            scores[env] = np.array([v for v in (value(run) for run in runs) if np.isfinite(v)])
        if not scores or min(len(column) for column in scores.values()) == 0:
            return None
        return scores


def shape(scores: Optional[dict[str, np.ndarray]]) -> str:
    """The runs behind a family's statistic: `" (3×3)"` (runs × tasks), `" (5+5+3)"` when the counts differ."""
    if scores is None:
        return ""
    counts = [len(column) for column in scores.values()]
    if len(set(counts)) == 1:
        return f" ({counts[0]}×{len(counts)})"
    return f" ({'+'.join(map(str, counts))})"


SEED_RANGE = 3
"""Up to this many runs a task, a per-task interval is the runs' range `[min…max]`: a 95 % percentile bootstrap
of the mean of 2 or 3 runs returns exactly that range, which covers the true mean only about half (2 runs) or
three quarters (3 runs) of the time, so it is not printed as a CI."""


def spread(values: Sequence[float], digits: int = 2) -> str:
    """One task's runs: `mean [min…max]` up to `SEED_RANGE` runs (one run: its value alone), else
    `mean [95 % bootstrap CI]`."""
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    if len(values) <= SEED_RANGE:
        return f"{np.mean(values):.{digits}f} [{min(values):.{digits}f}…{max(values):.{digits}f}]"
    return fmt(stats.task_mean(values), digits)


def load_rows(store: str | Path, name: str) -> list[dict[str, Any]]:
    """The `rows` of the JSON file `name` in the store (none if the store has no such file): the outputs of the
    examples that measure snapshots (`tamed/mechanism.json`, `tamed/replay-states.json`,
    `paper/adam-eps.json`)."""
    path = Path(store) / name
    return json.loads(path.read_text())["rows"] if path.exists() else []


def cell(runs: Sequence[Run], value: Callable[[Run], float], digits: int) -> str:
    """`value` of each run with a finite one: `spread` (runs)."""
    values = [v for v in (value(run) for run in runs) if np.isfinite(v)]
    return f"{spread(values, digits)} ({len(values)})" if values else "n/a"


def cell_final(runs: Sequence[Run], step: Optional[int] = None, digits: int = 0) -> str:
    return cell(runs, lambda run: run.final_return(step), digits)


def _compute(data: Runs) -> dict[tuple[str, str, str], tuple[int, int, float]]:
    """Per (sweep, group, update step): runs, environment steps and core-hours (one core per run)."""
    keyed = defaultdict(list)
    for run in data.runs:
        keyed[(run.source.parent.name, run.group, run.update_step)].append(run)
    return {
        key: (
            len(members),
            sum(run.metrics[-1]["global_step"] for run in members if run.metrics),
            sum(sum(m.get("wall_s") or 0.0 for m in run.metrics) for run in members) / 3600,
        )
        for key, members in sorted(keyed.items())
    }


def table_compute(data: Runs) -> str:
    """Runs, environment steps and compute per sweep, algo and update step (`Run.update_step`), and the cost of 1M
    steps (one core per run)."""
    compute = _compute(data)
    rows = [
        [
            sweep,
            group,
            step,
            str(runs),
            f"{steps / 1e6:.1f}M",
            f"{60 * hours / (steps / 1e6):.0f}" if steps else "n/a",
            f"{hours:.1f}",
        ]
        for (sweep, group, step), (runs, steps, hours) in compute.items()
    ]
    rows.append(["all", "", "", str(len(data.runs)), "", "", f"**{sum(h for _, _, h in compute.values()):.1f}**"])
    return markdown_table(["sweep", "algo", "update step", "runs", "env steps", "core-min per 1M", "core-hours"], rows)


def table_status(data: Runs) -> str:
    """The report's status line: the store's runs and core-hours (table "compute"), per sweep."""
    compute = _compute(data)
    sweeps: dict[str, int] = defaultdict(int)
    for (sweep, _, _), (runs, _, _) in compute.items():
        sweeps[sweep] += runs
    steps = sum(steps for _, steps, _ in compute.values())
    hours = sum(hours for _, _, hours in compute.values())
    listed = ", ".join(f"{sweep} {runs}" for sweep, runs in sweeps.items())
    return (
        f"**The store holds {len(data.runs)} runs** ({steps / 1e6:.0f}M environment steps, {hours:.1f} core-hours, "
        f'table "compute"; by sweep: {listed}), and every table below is generated from them.'
    )


def table_final_returns(data: Runs) -> str:
    """Final return per task and algo: mean [range or CI] (runs)."""
    rows = [[env, *(cell_final(data.of(env, algo)) for algo in ALGOS)] for env in data.envs()]
    return markdown_table(["task", *ALGOS], rows)


def table_normalised(data: Runs) -> str:
    """Normalised final score: per task mean [CI], and each family's IQM [stratified-bootstrap CI]."""
    rows = []
    for env in data.envs():
        cells = []
        for algo in ALGOS:
            scores = [s for s in (data.score(run) for run in data.of(env, algo)) if np.isfinite(s)]
            cells.append(f"{spread(scores)} ({len(scores)})" if scores else "n/a")
        rows.append([env, *cells])
    for family, name in TITLES.items():
        cells = []
        for algo in ALGOS:
            matrix = data.matrix(family, algo)
            cells.append("n/a" if matrix is None else f"**{fmt(stats.iqm(matrix))}**{shape(matrix)}")
        rows.append([f"IQM, {name}", *cells])
    return markdown_table(["task", *ALGOS], rows)


def table_early(data: Runs) -> str:
    """IQM of the normalised score at 150k steps (early training) and at the end, per family."""
    rows = []
    for family, name in TITLES.items():
        for algo in ALGOS[:3]:
            early, final = data.matrix(family, algo, EARLY_STEP), data.matrix(family, algo)
            if final is not None:
                early_iqm = None if early is None else stats.iqm(early)
                rows.append([name, algo, fmt(early_iqm), fmt(stats.iqm(final))])
    return markdown_table(["family", "algo", "IQM at 150k steps", "IQM at 1M steps"], rows)


def table_improvement(data: Runs) -> str:
    """Probability of improvement [95 % CI] per family."""
    pairs = (("robust-ppo-noclip", "ppo-noclip"), ("robust-ppo-noclip", "ppo"), ("ppo", "ppo-noclip"))
    rows = []
    for family, name in TITLES.items():
        for x, y in pairs:
            mx, my = data.matrix(family, x), data.matrix(family, y)
            if mx is not None and my is not None:
                rows.append([name, f"P({x} > {y})", fmt(stats.probability_of_improvement(mx, my))])
    return markdown_table(["family", "comparison", "probability [95 % CI]"], rows)


def table_baseline(data: Runs) -> str:
    """The `ppo` preset's final return at 1M steps (v5) next to CleanRL's published 1M-step table (v4)."""
    rows = []
    for env_v4, (mean, std) in CLEANRL_V4.items():
        env = env_v4.replace("-v4", "-v5")
        rows.append([env, cell_final(data.of(env, "ppo")), f"{mean:.0f} ± {std:.0f} (3)"])
    header = ["task", "ours: ppo, v5, mean [min…max] (runs)", "CleanRL ppo_continuous_action, v4, mean ± std (runs)"]
    return markdown_table(header, rows)


def table_stages(data: Runs) -> str:
    """The off-policy stages chosen from each run's returns (offpolicy.py): iterations of ~50 % and max return."""
    keyed = defaultdict(list)
    for run in data.main:
        stages = sorted({(r.get("stage"), r["iteration"]) for r in run.tails if r.get("stage")})
        if stages:
            keyed[(run.env, run.group)].append((run.config["seed"], dict(stages)))
    rows = []
    for (env, group), members in sorted(keyed.items()):
        cells = [f"s{seed}: {stages.get('half', '–')} / {stages.get('max', '–')}" for seed, stages in sorted(members)]
        rows.append([env, group, ", ".join(cells)])
    return markdown_table(["task", "algo", "half / max iteration per seed"], rows)


def metric(run: Run, key: str, reduce: Callable[[np.ndarray], float]) -> float:
    values = np.array([m.get(key) if isinstance(m.get(key), (int, float)) else np.nan for m in run.metrics])
    return float(reduce(values)) if np.isfinite(values).any() else float("nan")


def final_std(runs: Sequence[Run]) -> str:
    """The policy's action std, mean of the FINAL iterations: mean over runs [range or CI] (runs)."""
    return cell(runs, lambda run: metric(run, "policy/action_std", lambda v: np.nanmean(v[-records.FINAL :])), 2)


def window_median(run: Run, key: str, first: int, last: int) -> float:
    """A run's median `key` over iterations `first`–`last` (NaN if it logged none there)."""
    values = [m[key] for m in run.metrics if first <= m["iteration"] <= last and isinstance(m.get(key), (int, float))]
    return float(np.median(values)) if values else float("nan")


def median_kl(first: int, last: int) -> Callable[[Run], float]:
    """A run's median KL per iteration over iterations `first`–`last` (NaN if it logged none there)."""
    return lambda run: window_median(run, "approx_kl", first, last)


def kl_summary(runs: Sequence[Run]) -> tuple[str, str, str, str]:
    """Mean KL over the run [CI over runs], the mean over runs of the median KL in the first and in the second
    half of training, max KL, and where the seed-averaged KL peaks (fraction of training)."""
    curves = [np.array([m.get("approx_kl") or np.nan for m in run.metrics]) for run in runs if run.metrics]
    if not curves:
        return "n/a", "n/a", "n/a", "n/a"
    halves = [np.mean([np.nanmedian(np.array_split(c, 2)[half]) for c in curves]) for half in (0, 1)]
    length = min(len(c) for c in curves)
    mean_curve = np.nanmean(np.stack([c[:length] for c in curves]), axis=0)
    smooth = np.convolve(mean_curve, np.ones(records.FINAL) / records.FINAL, "valid")
    return (
        spread([np.nanmean(c) for c in curves], 3),
        f"{halves[0]:.3f} / {halves[1]:.3f}",
        f"{max(np.nanmax(c) for c in curves):.2f}",
        f"{(np.argmax(smooth) + records.FINAL / 2) / length:.2f}",
    )


def signed(estimate: stats.Estimate) -> str:
    return f"{estimate.value:+.2f} [{estimate.low:+.2f}, {estimate.high:+.2f}]"


TABLES: dict[str, Callable[[Runs], str]] = {
    "status": table_status,
    "compute": table_compute,
    "final-returns": table_final_returns,
    "normalised": table_normalised,
    "early": table_early,
    "improvement": table_improvement,
    "baseline": table_baseline,
    "stages": table_stages,
}
"""The tables of the runs as a whole, by block name."""
