"""docs/RESULTS.md's "Which Robust-PPO-NoClip the paper ran": C6 under each reading of the paper's Algorithm 1 and
Table 1 (conventions: `tables`).

The paper gives no lr for its block SGD (Sec. 5). Read as lr 1 (the preset), Adam sees the median itself; read as
the model's lr 8e-5, Adam sees 8e-5 × the median, and since Adam(k·g, ε) = Adam(g, ε/k) its ε = 1e-5 acts as 0.125.
The control puts that ε on the plain mean. The paper also tuned the lr per method (Table 1's caption): the
screening runs both unclipped variants at 2.5e-5 and 5e-5 besides Table 1's 8e-5.

- `paper-returns`: the final return per task, lr schedule and reading, beside PPO and PPO-NoClip, and on each task
  whether reading (a) beats PPO-NoClip at the constant lr (`beats`: the rule that sends (a) and its control to the
  annealed schedule there);
- `paper-kl`: per family and reading, the median KL per iteration in each window of
  `KL_WINDOWS` and the final action std;
- `paper-family`: per family (MuJoCo also without Hopper, the paper's stated exception) and reading, at each lr
  schedule, the IQM and P(> PPO-NoClip), P(> PPO) on the same schedule, over every run of every task;
- `paper-pairs`: the questions of `PAIRS` (which reading, the median or the ε, the ε alone) as probabilities of
  improvement per family scope and schedule;
- `paper-lr`: the lr screening, final return per task, algo and lr, each algo's best lr, and whether
  Robust-PPO-NoClip at its best beats PPO-NoClip at its best on every screened task (the rule that sends both
  algos to all five tasks, each at the one lr of `five_task_lr`);
- `paper-preset`: the rule that decides the preset's block SGD lr, its two conditions and the choice;
- `paper-adam-eps`: from `paper/adam-eps.json` (`examples/adam_eps_share.py` on the readings' snapshots): the
  share of Adam's coordinates with √v̂ < ε, per layer, in each window of training.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import numpy as np

from robustgrad.experiments import stats
from robustgrad.experiments.records import Run
from robustgrad.experiments.tables import Runs, cell, cell_final, final_std, fmt, markdown_table, median_kl, shape
from robustgrad.experiments.tamed import KL_WINDOWS

__all__ = [
    "ADAM_EPS",
    "LRS",
    "PAIRS",
    "READINGS",
    "SCOPES",
    "SCREENED",
    "SCREENED_ALGOS",
    "SCREEN_RUNS",
    "SCREEN_SEEDS",
    "TABLES",
    "beats",
    "five_task_lr",
    "lr_group",
]

READINGS = ("ppo", "ppo-noclip", "robust-ppo-noclip", "robust-ppo-noclip (inner lr 8e-05)", "ppo-noclip (Adam ε 0.125)")
"""The constant-lr groups of the section: PPO and PPO-NoClip, Robust-PPO-NoClip with the block SGD's lr 1 (the
preset) and 8e-5 (the model's lr), and the control (the same ε on the plain mean)."""
ANNEALED = tuple(f"{group} (annealed lr)" for group in READINGS)
PAIRS = (
    ("which reading of the block SGD's lr", READINGS[3], READINGS[2]),
    ("the median or the ε", READINGS[3], READINGS[4]),
    ("the ε alone", READINGS[4], READINGS[1]),
)
"""The questions the readings answer, as (question, first, second): P(first > second) on the same schedule. (a)
against the preset's reading; (a) against its control (b), the median with Adam's damping against the damping
alone; (b) against PPO-NoClip, the damping alone against none."""
LRS = (2.5e-5, 5e-5, 8e-5)
"""The screened learning rates (8e-5: Table 1's, the presets' own runs)."""
SCREENED = ("HalfCheetah-v5", "Walker2d-v5")
SCREENED_ALGOS = ("ppo-noclip", "robust-ppo-noclip")
SCREEN_SEEDS = 2
"""The lr screening (scripts/paper.sh, (c)): these tasks and algos, each screened lr with this many seeds; its verdict
waits for all of them."""
SCREEN_RUNS = len(SCREENED) * len(SCREENED_ALGOS) * (len(LRS) - 1) * SCREEN_SEEDS
SCOPES = (
    ("MuJoCo", "mujoco", ()),
    ("MuJoCo without Hopper", "mujoco", ("Hopper-v5",)),
    ("dm-control", "dm_control", ()),
)
"""The family rows: name, family, tasks left out (Hopper is the paper's own exception to C6, App. H)."""
ADAM_EPS = "paper/adam-eps.json"
"""Where in the store the Adam-ε rows are."""


def _runs(data: Runs, envs: Sequence[str], group: str) -> list[Run]:
    return [run for env in envs for run in data.of(env, group)]


def beats(reading: Sequence[float], noclip: Sequence[float]) -> tuple[bool, float, float]:
    """The rule that sends (a) to the annealed schedule on a task, fixed before (b) finished: (a)'s mean final
    return above PPO-NoClip's by more than half the larger of the two seed ranges. (verdict, difference, bar)."""
    difference = float(np.mean(reading) - np.mean(noclip))
    bar = max(np.ptp(reading), np.ptp(noclip)) / 2
    return difference > bar, difference, float(bar)


def _beats_cell(data: Runs, env: str, schedule: str = "") -> str:
    groups = (READINGS[3] + schedule, "ppo-noclip" + schedule)
    reading, noclip = ([run.final_return() for run in data.of(env, group)] for group in groups)
    if not reading or not noclip:
        return "n/a"
    verdict, difference, bar = beats(reading, noclip)
    return f"{'yes' if verdict else 'no'} ({difference:+.0f} vs {bar:.0f})"


def table_paper_returns(data: Runs) -> str:
    """Final return per task, lr schedule and reading: mean [range or CI] (runs); whether reading (a) beats
    PPO-NoClip by `beats` (difference of the means vs the bar) on the constant rows, and on the annealed rows of the
    tasks where (a) ran annealed (the rule's consequence: does the lead survive the paper's schedule?)."""
    groups = data.present(READINGS, data.envs())
    rows = []
    for env in data.envs():
        rows.append([env, "constant", *(cell_final(data.of(env, group)) for group in groups), _beats_cell(data, env)])
        if data.present(ANNEALED, [env]):
            annealed = [cell_final(data.of(env, f"{group} (annealed lr)")) for group in groups]
            ran = data.of(env, f"{READINGS[3]} (annealed lr)")
            rows.append([env, "annealed", *annealed, _beats_cell(data, env, " (annealed lr)") if ran else ""])
    return markdown_table(["task", "lr", *groups, "(a) beats PPO-NoClip? (difference vs bar)"], rows)


def table_paper_kl(data: Runs) -> str:
    """Per family and reading: the median KL per iteration in each window of KL_WINDOWS and the final action std
    (mean over the runs of every task [CI] (runs))."""
    rows = []
    for name, family, _ in SCOPES[::2]:
        envs = data.envs(family)
        for group in data.present(READINGS, envs):
            runs = _runs(data, envs, group)
            rows.append(
                [name, group, *(cell(runs, median_kl(first, last), 3) for first, last in KL_WINDOWS), final_std(runs)]
            )
    return markdown_table(
        ["family", "reading", *(f"KL, iterations {first}–{last}" for first, last in KL_WINDOWS), "final action std"],
        rows,
    )


def _scope(data: Runs, family: str, left_out: Sequence[str]) -> list[str]:
    """The tasks of a family scope of `SCOPES`."""
    return [env for env in data.envs(family) if env not in left_out]


def _improvement(data: Runs, family: str, envs: Sequence[str], group: str, reference: str) -> Optional[stats.Estimate]:
    """P(`group` > `reference`) with its CI over the runs of `envs`; None without runs of both, or against itself."""
    scores = data.matrix(family, group, envs=envs)
    other = None if reference == group else data.matrix(family, reference, envs=envs)
    return None if scores is None or other is None else stats.probability_of_improvement(scores, other)


def _over(data: Runs, family: str, envs: Sequence[str], group: str, reference: str) -> str:
    """`_improvement` as a cell: P [CI], or n/a."""
    return fmt(_improvement(data, family, envs, group, reference))


def table_paper_family(data: Runs) -> str:
    """Per family scope, lr schedule and reading: IQM [CI] (runs), P(> PPO-NoClip) and P(> PPO) on the same schedule
    [CI], over every run of every task of the scope."""
    rows = []
    for name, family, left_out in SCOPES:
        envs = _scope(data, family, left_out)
        for groups, schedule in ((READINGS, ""), (ANNEALED, " (annealed lr)")):
            for group in data.present(groups, envs):
                scores = data.matrix(family, group, envs=envs)
                iqm = "n/a" if scores is None else f"{fmt(stats.iqm(scores))}{shape(scores)}"
                better = [_over(data, family, envs, group, reference + schedule) for reference in ("ppo-noclip", "ppo")]
                rows.append([name, schedule.strip(" ()") or "constant", group, iqm, *better])
    return markdown_table(["family", "lr", "reading", "IQM [CI]", "P(> PPO-NoClip)", "P(> PPO)"], rows)


def table_paper_pairs(data: Runs) -> str:
    """Per question of `PAIRS`, family scope and lr schedule with runs of either group: P(first > second) [CI] over
    every run of every task of the scope (n/a until both have runs on every task)."""
    rows = []
    for question, first, second in PAIRS:
        for name, family, left_out in SCOPES:
            envs = _scope(data, family, left_out)
            for schedule in ("", " (annealed lr)"):
                if data.present([first + schedule, second + schedule], envs):
                    p = _over(data, family, envs, first + schedule, second + schedule)
                    rows.append([question, first, second, name, schedule.strip(" ()") or "constant", p])
    return markdown_table(["question", "first", "second", "family", "lr", "P(first > second)"], rows)


def lr_group(algo: str, lr: float) -> str:
    """The group of `algo`'s runs at `lr` (Table 1's lr is the preset's own group)."""
    return algo if lr == LRS[-1] else f"{algo} (lr {lr:g})"


def _screening_runs(data: Runs) -> int:
    """The screening's runs so far, each (task, algo, screened lr) counted up to `SCREEN_SEEDS`."""
    return sum(
        min(len(data.of(env, lr_group(algo, lr))), SCREEN_SEEDS)
        for env in SCREENED
        for algo in SCREENED_ALGOS
        for lr in LRS[:-1]
    )


def _best(data: Runs, env: str, algo: str) -> Optional[tuple[float, float]]:
    """(lr, mean final return) of `algo`'s best lr on `env` among those with runs (None: no run)."""
    means = {
        lr: np.nanmean([run.final_return() for run in data.of(env, lr_group(algo, lr))])
        for lr in LRS
        if data.of(env, lr_group(algo, lr))
    }
    if not means:
        return None
    lr = max(means, key=means.__getitem__)
    return lr, float(means[lr])


def _screened_scores(data: Runs, algo: str) -> dict[float, float]:
    """lr → `algo`'s mean normalised final score over the screened tasks (each task's mean over its runs, then the
    mean over the tasks), for the lrs with runs on every screened task."""
    means = {}
    for lr in LRS:
        per_task = [[data.score(run) for run in data.of(env, lr_group(algo, lr))] for env in SCREENED]
        if all(per_task):
            means[lr] = float(np.mean([np.nanmean(scores) for scores in per_task]))
    return means


def five_task_lr(data: Runs, algo: str) -> Optional[float]:
    """The one lr `algo` takes to all five tasks if the screening says so (fixed before it finished): the paper
    holds each method's lr fixed across tasks (Sec. 5), so the lr of the highest `_screened_scores`. None: no lr
    has runs on every screened task."""
    means = _screened_scores(data, algo)
    return max(means, key=means.__getitem__) if means else None


def table_paper_lr(data: Runs) -> str:
    """The lr screening: final return per task, algo and lr (mean [CI] (runs)), each algo's best lr per task; per
    algo over the screened tasks, the mean normalised final score per lr and the lr of `five_task_lr`; the last row:
    whether Robust-PPO-NoClip at its best lr beats PPO-NoClip at its best on every screened task, once every
    screening run is in (before: how many are)."""
    rows, wins = [], []
    for env in SCREENED:
        best = {algo: _best(data, env, algo) for algo in SCREENED_ALGOS}
        for algo, top in best.items():
            rows.append(
                [
                    env,
                    algo,
                    *(cell_final(data.of(env, lr_group(algo, lr))) for lr in LRS),
                    "n/a" if top is None else f"{top[0]:g} ({top[1]:.0f})",
                ]
            )
        robust, noclip = best["robust-ppo-noclip"], best["ppo-noclip"]
        wins.append(robust is not None and noclip is not None and robust[1] > noclip[1])
    chosen = {algo: five_task_lr(data, algo) for algo in SCREENED_ALGOS}
    for algo, five in chosen.items():
        means = _screened_scores(data, algo)
        cells = [f"{means[lr]:.2f}" if lr in means else "n/a" for lr in LRS]
        rows.append(["screened tasks (mean normalised score)", algo, *cells, "n/a" if five is None else f"{five:g}"])
    done = _screening_runs(data)
    if done < SCREEN_RUNS:
        verdict = f"pending: {done} of {SCREEN_RUNS} screening runs"
    elif all(wins):
        verdict = "yes: " + ", ".join(f"{algo} at lr {chosen[algo]:g}" for algo in SCREENED_ALGOS)
        verdict += f" go to all five tasks ({sum(wins)} of {len(wins)})"
    else:
        verdict = f"no: the screening stops here ({sum(wins)} of {len(wins)})"
    rows.append(["every screened task", "Robust at its best > PPO-NoClip at its best?", "", "", "", verdict])
    return markdown_table(
        [
            "task",
            "algo",
            *(f"lr {lr:g}" + (" (Table 1)" if lr == LRS[-1] else "") for lr in LRS),
            "best lr (mean final return)",
        ],
        rows,
    )


def table_paper_preset(data: Runs) -> str:
    """The preset's block SGD lr by the section's rule, fixed before (b) and (c) finished: the model's lr (reading
    (a)) if (a) beats the preset's reading on MuJoCo (P((a) > preset) with its 95 % CI above ½) and the screening
    does not put the preset's reading at its best lr above (a) on every screened task (mean final returns); else lr
    1. Pending until both sides have MuJoCo runs and every screening run is in."""
    reading, preset = READINGS[3], READINGS[2]
    p = _improvement(data, "mujoco", data.envs("mujoco"), reading, preset)
    beaten = None if p is None else p.low > 0.5
    pairs = {
        env: (_best(data, env, "robust-ppo-noclip"), [run.final_return() for run in data.of(env, reading)])
        for env in SCREENED
    }
    above = [top is not None and bool(ours) and top[1] > np.mean(ours) for top, ours in pairs.values()]
    compared = ", ".join(
        f"{env}: {top[0]:g} {top[1]:.0f} vs {np.mean(ours):.0f}"
        for env, (top, ours) in pairs.items()
        if top is not None and ours
    )
    done = _screening_runs(data)
    if beaten is None or done < SCREEN_RUNS:
        choice = "pending"
    else:
        choice = "the model's lr (reading (a))" if beaten and not all(above) else "lr 1 (the preset's reading stays)"
    yes = {True: "yes", False: "no"}
    rows = [
        [
            "(a) beats the preset's reading on MuJoCo: P((a) > preset), CI above ½",
            fmt(p),
            "n/a" if beaten is None else yes[beaten],
        ],
        [
            "the preset's reading at its best lr above (a) on every screened task (mean final return)",
            compared or "n/a",
            yes[all(above)] if done == SCREEN_RUNS else f"pending: {done} of {SCREEN_RUNS} screening runs",
        ],
        ["`robust-ppo-noclip`'s block SGD lr", "", choice],
    ]
    return markdown_table(["condition", "value", "holds"], rows)


def table_paper_adam_eps(data: Runs) -> str:
    """Per reading, network and layer: the share of Adam's coordinates with √v̂ < ε in each window of KL_WINDOWS
    (the mean over the snapshots of each run in the window, then over runs; (runs))."""
    rows_in = data.rows.get(ADAM_EPS, [])
    if not rows_in:
        return markdown_table(["reading", "share below ε"], [["n/a", f"no {ADAM_EPS} in the store"]])
    keys = sorted({(row["group"], row["network"], row["layer"]) for row in rows_in})
    rows = []
    for group, network, layer in keys:
        mine = [row for row in rows_in if (row["group"], row["network"], row["layer"]) == (group, network, layer)]
        cells = []
        for first, last in KL_WINDOWS:
            per_run: dict[tuple[str, int], list[float]] = {}
            for row in mine:
                if first <= row["iteration"] <= last:
                    per_run.setdefault((row["env"], row["seed"]), []).append(row["below"])
            cells.append(
                f"{np.mean([np.mean(v) for v in per_run.values()]):.2f} ({len(per_run)})" if per_run else "n/a"
            )
        rows.append([group, network, layer, *cells])
    return markdown_table(
        ["reading", "network", "layer", *(f"iterations {first}–{last}" for first, last in KL_WINDOWS)], rows
    )


TABLES: dict[str, Callable[[Runs], str]] = {
    "paper-returns": table_paper_returns,
    "paper-kl": table_paper_kl,
    "paper-family": table_paper_family,
    "paper-pairs": table_paper_pairs,
    "paper-lr": table_paper_lr,
    "paper-preset": table_paper_preset,
    "paper-adam-eps": table_paper_adam_eps,
}
"""The section's tables, by block name."""
