"""docs/RESULTS.md's "Which aggregator tames PPO-NoClip": the robust estimators of
[`robustgrad.RobustOptimizer`][robustgrad.gmom.optimizer.RobustOptimizer] at 1M steps against the plain mean, and the
mechanism sample by sample (conventions: `tables`).

- `tamed`: per family and aggregator, the IQM of the normalised final score, P(> PPO-NoClip), P(> PPO) (each
  with its stratified-bootstrap CI), the final action std and the median KL per iteration;
- `tamed-returns`: the final return per task and aggregator;
- `tamed-kl`: per family and aggregator, the median KL per iteration in each window of `KL_WINDOWS` (when in
  training the steps grow);
- `tamed-kl-split`: in the same windows, each aggregator's KL against PPO-NoClip's run of the same task and seed,
  split into the part of its smaller action std and the rest (the action mean's larger steps);
- `tamed-replay`: from `tamed/replay-states.json`, the replays of "The step or the state?" as ratios, robust
  run's state against PPO-NoClip's;
- `tamed-mechanism`: from `tamed/mechanism.json` (`examples/estimators_on_snapshots.py` on PPO-NoClip
  snapshots): per estimator, its update minus the mean's in units of the mean's standard error, for the log-std
  (signed: below 0 lowers σ) and the network's weights (median |gap|), and the skewness of the per-sample updates.
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

import numpy as np

from robustgrad.experiments import stats
from robustgrad.experiments.records import Run
from robustgrad.experiments.tables import (
    Runs,
    cell,
    cell_final,
    final_std,
    fmt,
    markdown_table,
    median_kl,
    metric,
    shape,
    window_median,
)
from robustgrad.families import TITLES
from robustgrad.gmom.estimators import ESTIMATORS, GMOM

__all__ = ["KL_WINDOWS", "MECHANISM", "REPLAYS", "ROBUST", "SCHEDULES", "TABLES", "groups", "mechanism_figure"]

ROBUST = "robust-ppo-noclip"
SCHEDULES = ("ppo-noclip (annealed lr)", "robust-ppo-noclip (annealed lr)", "ppo (annealed lr)")
"""The annealed-lr rows, after the constant-lr ones."""


def groups(data: Runs) -> list[str]:
    """The rows of the section's tables, in order: PPO-NoClip, Robust-PPO-NoClip, each other aggregator of
    Robust-PPO-NoClip that has runs (at Table 1's settings; in the order of the estimators' table, then by
    options), PPO, then `SCHEDULES`."""
    names = list(ESTIMATORS)
    variants = {
        run.group: (names.index(run.config["aggregator"]), run.aggregator)
        for run in data.runs
        if run.config["algo"] == ROBUST
        and run.custom_aggregator
        and not run.custom_settings
        and run.group == f"{ROBUST} [{run.aggregator}]"
    }
    return ["ppo-noclip", ROBUST, *sorted(variants, key=variants.__getitem__), "ppo", *SCHEDULES]


MECHANISM = "tamed/mechanism.json"
"""Where in the store the sample-by-sample rows are."""
REPLAYS = "tamed/replay-states.json"
"""Where in the store the replays of "The step or the state?" are."""
SNAPSHOT_STAGES = ("first", "middle", "last")
STD = "policy/action_std"
"""The metric of the policy's action std (after each update)."""
KL_WINDOWS = ((1, 16), (17, 64), (65, 192), (193, 488))
"""The iteration windows (first, last; inclusive) of `tamed-kl`: each 4× the last one's end (of 488 at 1M steps)."""


def _present(data: Runs, family: Optional[str] = None) -> list[str]:
    return data.present(groups(data), data.envs(family))


def table_tamed(data: Runs) -> str:
    """Per family and aggregator: IQM [CI] (runs × tasks), P(> PPO-NoClip) and P(> PPO) on the same lr schedule,
    final action std and median KL per iteration (mean over the runs of every task [CI] (runs))."""
    rows = []
    for family, name in TITLES.items():
        for group in _present(data, family):
            matrix = data.matrix(family, group)
            runs = [run for env in data.envs(family) for run in data.of(env, group)]
            schedule = " (annealed lr)" if group.endswith(" (annealed lr)") else ""
            better = []
            for reference in (f"ppo-noclip{schedule}", f"ppo{schedule}"):  # on the same lr schedule
                other = data.matrix(family, reference)
                better.append(
                    fmt(
                        None
                        if matrix is None or other is None or group == reference
                        else stats.probability_of_improvement(matrix, other)
                    )
                )
            iqm = "n/a" if matrix is None else f"{fmt(stats.iqm(matrix))}{shape(matrix)}"
            rows.append(
                [
                    name,
                    group,
                    iqm,
                    *better,
                    final_std(runs),
                    cell(runs, lambda run: metric(run, "approx_kl", np.nanmedian), 3),
                ]
            )
    return markdown_table(
        [
            "family",
            "aggregator",
            "IQM [CI]",
            "P(> PPO-NoClip)",
            "P(> PPO)",
            "final action std",
            "median KL per iteration",
        ],
        rows,
    )


def table_tamed_returns(data: Runs) -> str:
    """Final return per task and aggregator: mean [range or CI] (runs)."""
    groups = _present(data)
    rows = [[env, *(cell_final(data.of(env, group)) for group in groups)] for env in data.envs()]
    return markdown_table(["task", *groups], rows)


def table_tamed_kl(data: Runs) -> str:
    """Per family and aggregator: in each window of `KL_WINDOWS`, the median KL per iteration (mean over the
    runs of every task [CI] (runs))."""
    rows = [
        [
            name,
            group,
            *(
                cell([run for env in data.envs(family) for run in data.of(env, group)], median_kl(first, last), 3)
                for first, last in KL_WINDOWS
            ),
        ]
        for family, name in TITLES.items()
        for group in _present(data, family)
    ]
    return markdown_table(["family", "aggregator", *(f"iterations {first}–{last}" for first, last in KL_WINDOWS)], rows)


def _kl_split(pairs: Sequence[tuple[Run, Run]], first: int, last: int) -> str:
    """Over (run, twin) pairs, in iterations `first`–`last`: the geometric means of the median-KL ratio and of
    σ's part (σ_twin / σ)², and the rest (their quotient): `"ratio× = σ's part · rest (pairs)"`."""
    logs = []
    for run, twin in pairs:
        with np.errstate(divide="ignore", invalid="ignore"):
            kl = window_median(run, "approx_kl", first, last) / window_median(twin, "approx_kl", first, last)
            sigma = (window_median(twin, STD, first, last) / window_median(run, STD, first, last)) ** 2
            logs.append((np.log(kl), np.log(sigma)))
    finite = [pair for pair in logs if np.isfinite(pair).all()]
    if not finite:
        return "n/a"
    kl, sigma = np.exp(np.mean(finite, axis=0))
    return f"{kl:.2f}× = {sigma:.2f} · {kl / sigma:.2f} ({len(finite)})"


def table_tamed_kl_split(data: Runs) -> str:
    """Per family and aggregator, against PPO-NoClip's run of the same task, seed and lr schedule: in each window of
    `KL_WINDOWS`, the ratio of the median KL per iteration split into σ's part, (σ_NoClip / σ)² with σ the
    median action std after the update, and the rest (geometric means over the pairs (pairs)). With one σ in every
    action dimension KL(π₀ ‖ π) ≈ E‖Δμ‖² / 2σ²: the rest is then the ratio of the squared step of the action mean."""
    rows = []
    for family, name in TITLES.items():
        for group in _present(data, family):
            twin = "ppo-noclip (annealed lr)" if group.endswith(" (annealed lr)") else "ppo-noclip"
            if group == twin:
                continue
            envs = data.envs(family)
            twins = {(run.env, run.config["seed"]): run for env in envs for run in data.of(env, twin)}
            pairs = [
                (run, twins[(run.env, run.config["seed"])])
                for env in envs
                for run in data.of(env, group)
                if (run.env, run.config["seed"]) in twins
            ]
            rows.append([name, group, *(_kl_split(pairs, first, last) for first, last in KL_WINDOWS)])
    return markdown_table(["family", "aggregator", *(f"iterations {first}–{last}" for first, last in KL_WINDOWS)], rows)


def _estimators(rows: Sequence[dict[str, Any]]) -> list[str]:
    return sorted(
        {key.split("/")[1] for row in rows for key in row if key.startswith("gap/")},
        key=lambda name: (name.split()[0] != GMOM, name),
    )


def _stage_of(rows: Sequence[dict[str, Any]]) -> Callable[[dict[str, Any]], str]:
    """A row's stage: its snapshot's rank among its run's (first, middle, last)."""
    ranks: dict[tuple[str, int], list[int]] = {}
    for row in rows:
        ranks.setdefault((row["env"], row["seed"]), []).append(row["iteration"])
    order = {key: sorted(set(values)) for key, values in ranks.items()}
    return lambda row: SNAPSHOT_STAGES[min(order[(row["env"], row["seed"])].index(row["iteration"]), 2)]


def _median_iqr(values: Sequence[float] | np.ndarray) -> str:
    if not len(values):
        return "n/a"
    low, mid, high = np.percentile(values, [25, 50, 75])
    return f"{mid:+.2f} [{low:+.2f}, {high:+.2f}]"


def table_tamed_mechanism(data: Runs) -> str:
    """Per estimator: its update minus the mean's, in units of the mean's standard error, median [interquartile
    range] over the minibatches of the snapshots: the log-std's (signed, per stage and overall, and the fraction
    below 0), the log-std's |gap| and the network's (median |gap| over its coordinates), like for like; first rows:
    the skewness of the per-sample updates, signed and as |skewness| (the network's is always |skewness|)."""
    rows_in = data.rows.get(MECHANISM, [])
    if not rows_in:
        return markdown_table(["estimator", "log-std gap (SE)"], [["n/a", "no tamed/mechanism.json in the store"]])
    stage = _stage_of(rows_in)
    header = [
        "estimator",
        *(f"log-std, {s}" for s in SNAPSHOT_STAGES),
        "log-std, all",
        "P(log-std gap < 0)",
        "log-std, abs. gap",
        "network, abs. gap",
    ]

    def by_stage(key: str, size: Callable[[float], float] = float) -> list[str]:
        return [
            *(_median_iqr([size(r[key]) for r in rows_in if stage(r) == s]) for s in SNAPSHOT_STAGES),
            _median_iqr([size(r[key]) for r in rows_in]),
        ]

    network_skew = _median_iqr([r["skew/net"] for r in rows_in])
    rows = [
        ["skewness of the per-sample updates", *by_stage("skew/log_std"), "", "", network_skew],
        ["abs. skewness of the per-sample updates", *by_stage("skew/log_std", abs), "", "", network_skew],
    ]
    for name in _estimators(rows_in):
        gaps = [r[f"gap/{name}/log_std"] for r in rows_in]
        rows.append(
            [
                name,
                *by_stage(f"gap/{name}/log_std"),
                f"{np.mean(np.array(gaps) < 0):.2f}",
                _median_iqr(np.abs(gaps)),
                _median_iqr([r[f"gap/{name}/net"] for r in rows_in]),
            ]
        )
    return markdown_table(header, rows)


def table_tamed_replay(data: Runs) -> str:
    """From `REPLAYS` (`examples/aggregator_from_snapshot.py` on a PPO-NoClip and a Robust-PPO-NoClip run of each
    task, same seed): per task and snapshot, the mean's replayed phase from the robust run's state against from
    PPO-NoClip's, as ratios: its KL, split into σ's part (σ_NoClip / σ)² (the runs' action std after that iteration)
    and the squared step of the action mean, that step split into the parameter step ‖Δθ‖² and the sensitivity
    E‖Δμ‖² / ‖Δθ‖², and the mean squared Jacobian E‖∂μ/∂θ‖²_F; Block-GMOM's replayed KL from the robust state
    against the mean's; and PPO-NoClip's replay against its run's logged KL (a fresh Adam in every replay)."""
    rows_in = data.rows.get(REPLAYS, [])
    header = [
        "task",
        "iteration",
        "KL",
        "σ's part",
        "action-mean step",
        "parameter step",
        "sensitivity",
        "Jacobian",
        "Block-GMOM ÷ mean (robust state)",
        "NoClip replay ÷ logged",
    ]
    runs = {(row["run"], row["iteration"]): row for row in rows_in}
    rows = []
    for run, iteration in sorted(runs, key=lambda key: (key[0].split("__")[0], key[1])):
        env, algo, seed = run.split("__")
        twin = runs.get((f"{env}__robust-ppo-noclip__{seed}", iteration))
        if algo != "ppo-noclip" or twin is None:
            continue
        noclip = runs[(run, iteration)]

        def ratio(key: str) -> float:
            return twin[key] / noclip[key]

        step = ratio("mean_step/mean")
        rows.append(
            [
                env,
                str(iteration),
                *(
                    f"{value:.2f}"
                    for value in (
                        ratio("kl/mean"),
                        (noclip["action_std"] / twin["action_std"]) ** 2,
                        step,
                        ratio("param_step/mean"),
                        step / ratio("param_step/mean"),
                        ratio("jacobian"),
                        twin["kl/gmom"] / twin["kl/mean"],
                        noclip["kl/mean"] / noclip["logged_kl"],
                    )
                ),
            ]
        )
    if not rows:
        return markdown_table(["task", "replays"], [["n/a", f"no {REPLAYS} in the store"]])
    return markdown_table(header, rows)


def mechanism_figure(rows: Sequence[dict[str, Any]]) -> Any:
    """Box plots, per estimator, of the log-std gap and of the network's |gap| over the minibatches (SE units)."""
    from robustgrad.experiments.figures import pyplot

    names = _estimators(rows)
    fig, axes = pyplot().subplots(1, 2, figsize=(11, 3.8))
    for ax, part, title in (
        (axes[0], "log_std", "log-std: estimator − mean (SE), < 0 lowers σ"),
        (axes[1], "net", "network weights: median |estimator − mean| (SE)"),
    ):
        ax.boxplot([[r[f"gap/{name}/{part}"] for r in rows] for name in names], showfliers=False)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=20, fontsize="small")
        ax.axhline(0.0, color="black", linewidth=0.8, linestyle=":")
        ax.set_title(title, fontsize="medium")
    fig.suptitle(f"{len(rows)} minibatches of 64 at PPO-NoClip's first, middle and last snapshots")
    fig.tight_layout()
    return fig


TABLES: dict[str, Callable[[Runs], str]] = {
    "tamed": table_tamed,
    "tamed-returns": table_tamed_returns,
    "tamed-kl": table_tamed_kl,
    "tamed-kl-split": table_tamed_kl_split,
    "tamed-mechanism": table_tamed_mechanism,
    "tamed-replay": table_tamed_replay,
}
"""The section's tables, by block name."""
