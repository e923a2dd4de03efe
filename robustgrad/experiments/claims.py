"""docs/RESULTS.md's tables of the paper's claims C1–C7 (Sec. 3–5, App. E), and the claims table that gives each
claim's quantities as a family mean (conventions: `tables`)."""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import numpy as np

from robustgrad.experiments import records, stats
from robustgrad.experiments.records import Run
from robustgrad.experiments.tables import (
    ALGOS,
    WINDOW,
    Runs,
    cell,
    cell_final,
    final_std,
    kl_summary,
    markdown_table,
    metric,
    shape,
    signed,
)
from robustgrad.families import TITLES

__all__ = ["CLAIMS", "TABLES"]


def _onpolicy_curve(runs: Sequence[Run], network: str, key: str) -> Optional[np.ndarray]:
    """The on-policy statistic per probed iteration, averaged over the runs (None if no run has it)."""
    curve = stats.mean_curve(
        records.select(runs, phase="on-policy", network=network, variant="update"), "iteration", key
    )
    return None if curve is None else curve[1]


def _onpolicy(runs: Sequence[Run], network: str, key: str) -> str:
    """The on-policy statistic's mean over runs as "a → b": first WINDOW probes → last WINDOW probes."""
    curve = _onpolicy_curve(runs, network, key)
    if curve is None:
        return "n/a"
    return f"{np.nanmean(curve[:WINDOW]):.2f} → {np.nanmean(curve[-WINDOW:]):.2f}"


def table_c1(data: Runs) -> str:
    """C1: on-policy κ^¼ of the gradient norms, early → late, PPO and A2C."""
    rows = [
        [
            env,
            *(
                _onpolicy(data.of(env, algo), network, "kurtosis")
                for algo in ("ppo", "a2c")
                for network in ("actor", "critic")
            ),
        ]
        for env in data.envs()
    ]
    return markdown_table(["task", "PPO actor", "PPO critic", "A2C actor", "A2C critic"], rows)


def table_c2(data: Runs) -> str:
    """C2: PPO's advantages and the advantage-divided gradients, early → late."""
    rows = [
        [
            env,
            _onpolicy(data.of(env, "ppo"), "actor", "advantage/kurtosis"),
            _onpolicy(data.of(env, "ppo"), "actor", "advantage/grad_over_scalar_kurtosis"),
            _onpolicy(data.of(env, "ppo"), "critic", "advantage/grad_over_scalar_kurtosis"),
        ]
        for env in data.envs()
    ]
    return markdown_table(["task", "Â", "actor/Â", "critic/Â"], rows)


def _late(runs: Sequence[Run], network: str, key: str) -> float:
    curve = _onpolicy_curve(runs, network, key)
    return float("nan") if curve is None else float(np.nanmean(curve[-WINDOW:]))


def table_c3(data: Runs) -> str:
    """C3: late on-policy κ^¼ of Â and of the actor's gradient norms, negative vs positive Â."""
    rows = []
    for env in data.envs():
        cells = []
        for algo in ("ppo", "ppo-noclip", "robust-ppo-noclip", "a2c"):
            runs = data.of(env, algo)
            neg, pos, grad_neg, grad_pos = (
                _late(runs, "actor", f"advantage/{sign}/{key}")
                for key in ("kurtosis", "grad_kurtosis")
                for sign in ("neg", "pos")
            )
            cells.append("n/a" if not runs else f"{neg:.2f} vs {pos:.2f}; {grad_neg:.2f} vs {grad_pos:.2f}")
        rows.append([env, *cells])
    return markdown_table(["task (Â<0 vs Â>0; actor grads Â<0 vs Â>0)", "PPO", "PPO-NoClip", "Robust", "A2C"], rows)


def _offpolicy(runs: Sequence[Run], stage: str, network: str, key: str) -> str:
    tails = [
        r
        for r in records.select(runs, phase="off-policy", network=network, variant="update")
        if r.get("stage") == stage
    ]
    curve = stats.mean_curve(tails, "step", key)
    if curve is None:
        return "n/a"
    return f"{np.nanmean(curve[1][:32]):.2f} → {np.nanmean(curve[1][-32:]):.2f}"


def table_c4(data: Runs) -> str:
    """C4: PPO-NoClip off-policy κ^¼ at each stage, first → last epoch: ratios, actor, actor/ratio, critic."""
    rows = []
    for env in data.envs():
        runs = data.of(env, "ppo-noclip")
        for stage in ("init", "half", "max"):
            rows.append(
                [
                    env,
                    stage,
                    *(
                        _offpolicy(runs, stage, network, key)
                        for network, key in (
                            ("actor", "ratio/kurtosis"),
                            ("actor", "kurtosis"),
                            ("actor", "ratio/grad_over_scalar_kurtosis"),
                            ("critic", "kurtosis"),
                        )
                    ),
                ]
            )
    return markdown_table(["task", "stage", "ratios ρ", "actor", "actor/ρ", "critic"], rows)


def _heuristic_kurtosis(runs: Sequence[Run], network: str, variant: str, last_epoch: bool = False) -> float:
    """Mean off-policy κ^¼ of `network` under `variant` over every step of the stages, or over each phase's last
    epoch (its last `num_minibatches` steps) only; NaN without such records."""
    ks = []
    for run in runs:
        epochs = run.config["policy_epochs" if network == "actor" else "value_epochs"]
        first = (epochs - 1) * run.config["num_minibatches"] if last_epoch else 0
        ks += [
            r["kurtosis"]
            for r in records.select([run], phase="off-policy", network=network, variant=variant)
            if isinstance(r.get("kurtosis"), (int, float)) and r["step"] >= first
        ]
    return float(np.mean(ks)) if ks else float("nan")


def table_c5(data: Runs) -> str:
    """C5: PPO-NoClip off-policy κ^¼ with PPO's heuristics added one at a time: the mean over all the stages' steps,
    and over each phase's last epoch (where the ratios have moved furthest from 1)."""
    rows = []
    for env in data.envs():
        runs = data.of(env, "ppo-noclip")
        cells = []
        for last_epoch in (False, True):
            for network, clip in (("actor", "ratio-clip"), ("critic", "value-clip")):
                values = [
                    _heuristic_kurtosis(runs, network, variant, last_epoch)
                    for variant in ("update", clip, f"{clip}+grad-clip")
                ]
                cells.append(" / ".join("n/a" if np.isnan(v) else f"{v:.2f}" for v in values))
        rows.append([env, *cells])
    return markdown_table(
        [
            "task",
            "actor, all steps: none / ratio-clip / + grad-clip",
            "critic, all steps: none / value-clip / + grad-clip",
            "actor, last epoch",
            "critic, last epoch",
        ],
        rows,
    )


def table_c7(data: Runs) -> str:
    """C7: KL(π₀ ‖ π) per iteration, the final action std and the final return, constant vs annealed learning
    rate, on the tasks that have annealed runs."""
    rows = []
    for env in _annealed_envs(data):
        for group in (
            "ppo",
            "ppo (annealed lr)",
            "ppo-noclip",
            "ppo-noclip (annealed lr)",
            "robust-ppo-noclip",
            "robust-ppo-noclip (annealed lr)",
        ):
            runs = data.of(env, group)
            if runs:
                rows.append([env, group, *kl_summary(runs), final_std(runs), cell_final(runs)])
    return markdown_table(
        [
            "task",
            "algo",
            "mean KL",
            "median KL, 1st / 2nd half",
            "max KL",
            "KL peak (fraction of training)",
            "final action std",
            "final return",
        ],
        rows,
    )


def _annealed_envs(data: Runs) -> list[str]:
    return sorted({run.env for run in data.runs if run.config.get("anneal_lr")})


def _mean_kl(runs: Sequence[Run]) -> float:
    """The mean over runs of each run's mean KL per iteration (NaN without runs)."""
    means = [metric(run, "approx_kl", np.nanmean) for run in runs]
    return float(np.nanmean(means)) if means and np.isfinite(means).any() else float("nan")


def _times(ratio: float) -> str:
    return f"{ratio:.2f}×" if np.isfinite(ratio) else "n/a"


def table_c7_ratios(data: Runs) -> str:
    """C7 like for like: PPO-NoClip's mean KL per iteration as a multiple of PPO's, each at the constant lr, each
    annealed, and annealed against PPO's constant lr."""
    pairs = (
        ("ppo-noclip", "ppo"),
        ("ppo-noclip (annealed lr)", "ppo (annealed lr)"),
        ("ppo-noclip (annealed lr)", "ppo"),
    )
    rows = [
        [env, *(_times(_mean_kl(data.of(env, x)) / _mean_kl(data.of(env, y))) for x, y in pairs)]
        for env in _annealed_envs(data)
    ]
    return markdown_table(
        [
            "task",
            "constant lr: PPO-NoClip ÷ PPO",
            "annealed: PPO-NoClip ÷ PPO",
            "annealed PPO-NoClip ÷ constant-lr PPO",
        ],
        rows,
    )


def table_c6(data: Runs) -> str:
    """C6's mechanism: the policy's action std at the end (mean of the FINAL iterations) and the median
    per-iteration KL(π₀ ‖ π), per task and algo: mean over runs [range or CI] (runs)."""
    rows = []
    for env in data.envs():
        for algo in ALGOS[:3]:
            runs = data.of(env, algo)
            if runs:
                rows.append(
                    [env, algo, final_std(runs), cell(runs, lambda run: metric(run, "approx_kl", np.nanmedian), 3)]
                )
    return markdown_table(["task", "algo", "final action std", "median KL per iteration"], rows)


def _onpolicy_change(network: str, key: str) -> Callable[[Run], float]:
    """A run's on-policy statistic, last WINDOW probes minus first WINDOW probes."""

    def change(run: Run) -> float:
        curve = _onpolicy_curve([run], network, key)
        return float("nan") if curve is None else float(np.nanmean(curve[-WINDOW:]) - np.nanmean(curve[:WINDOW]))

    return change


def _sign_gap(key: str) -> Callable[[Run], float]:
    """A run's late on-policy statistic of its negative advantages minus that of its positive ones."""
    return lambda run: _late([run], "actor", f"advantage/neg/{key}") - _late([run], "actor", f"advantage/pos/{key}")


def _offpolicy_change(network: str, key: str) -> Callable[[Run], float]:
    """A run's off-policy statistic, last epoch minus first epoch of a stage, averaged over its three stages."""

    def change(run: Run) -> float:
        changes = []
        for stage in ("init", "half", "max"):
            tails = [
                r
                for r in records.select([run], phase="off-policy", network=network, variant="update")
                if r.get("stage") == stage
            ]
            curve = stats.mean_curve(tails, "step", key)
            if curve is not None:
                changes.append(np.nanmean(curve[1][-32:]) - np.nanmean(curve[1][:32]))
        return float(np.mean(changes)) if changes else float("nan")

    return change


def _heuristic_gap(network: str, variant: str, last_epoch: bool = False) -> Callable[[Run], float]:
    """A run's mean off-policy κ^¼ (all stages' steps, or their last epochs) with `variant`'s heuristics minus that
    without."""
    return lambda run: (
        _heuristic_kurtosis([run], network, variant, last_epoch)
        - _heuristic_kurtosis([run], network, "update", last_epoch)
    )


CLAIMS: tuple[tuple[str, str, str, Callable[[Run], float]], ...] = (
    ("C1", "actor κ^¼, late − early", "ppo", _onpolicy_change("actor", "kurtosis")),
    ("C1", "critic κ^¼, late − early", "ppo", _onpolicy_change("critic", "kurtosis")),
    ("C1", "actor κ^¼, late − early", "a2c", _onpolicy_change("actor", "kurtosis")),
    ("C1", "critic κ^¼, late − early", "a2c", _onpolicy_change("critic", "kurtosis")),
    ("C2", "Â κ^¼, late − early", "ppo", _onpolicy_change("actor", "advantage/kurtosis")),
    ("C2", "actor/Â κ^¼, late − early", "ppo", _onpolicy_change("actor", "advantage/grad_over_scalar_kurtosis")),
    ("C2", "critic/Â κ^¼, late − early", "ppo", _onpolicy_change("critic", "advantage/grad_over_scalar_kurtosis")),
    ("C3", "Â κ^¼, Â<0 − Â>0 (late)", "ppo", _sign_gap("kurtosis")),
    ("C3", "actor grads κ^¼, Â<0 − Â>0 (late)", "ppo", _sign_gap("grad_kurtosis")),
    ("C3", "Â κ^¼, Â<0 − Â>0 (late)", "a2c", _sign_gap("kurtosis")),
    ("C4", "ratios κ^¼, last − first epoch", "ppo-noclip", _offpolicy_change("actor", "ratio/kurtosis")),
    ("C4", "actor κ^¼, last − first epoch", "ppo-noclip", _offpolicy_change("actor", "kurtosis")),
    (
        "C4",
        "actor/ρ κ^¼, last − first epoch",
        "ppo-noclip",
        _offpolicy_change("actor", "ratio/grad_over_scalar_kurtosis"),
    ),
    ("C5", "actor κ^¼, ratio-clip − none", "ppo-noclip", _heuristic_gap("actor", "ratio-clip")),
    ("C5", "actor κ^¼, ratio-clip + grad-clip − none", "ppo-noclip", _heuristic_gap("actor", "ratio-clip+grad-clip")),
    ("C5", "critic κ^¼, value-clip − none", "ppo-noclip", _heuristic_gap("critic", "value-clip")),
    ("C5", "critic κ^¼, value-clip + grad-clip − none", "ppo-noclip", _heuristic_gap("critic", "value-clip+grad-clip")),
    (
        "C5",
        "actor κ^¼, ratio-clip + grad-clip − none, last epoch",
        "ppo-noclip",
        _heuristic_gap("actor", "ratio-clip+grad-clip", last_epoch=True),
    ),
    (
        "C5",
        "critic κ^¼, value-clip + grad-clip − none, last epoch",
        "ppo-noclip",
        _heuristic_gap("critic", "value-clip+grad-clip", last_epoch=True),
    ),
)
"""The claims table's rows: claim, quantity, algo, and the per-run value whose family mean the row gives."""


def table_claims(data: Runs) -> str:
    """Each claim's quantities as the family mean over tasks and runs [stratified-bootstrap 95 % CI] (runs×tasks):
    a change over training or off-policy steps, or a difference between two groups; 0 means no effect."""
    rows = []
    for claim, quantity, group, value in CLAIMS:
        cells = []
        for family in TITLES:
            values = data.values(family, group, value)
            cells.append("n/a" if values is None else f"{signed(stats.family_mean(values))}{shape(values)}")
        rows.append([claim, quantity, group, *cells])
    return markdown_table(["claim", "quantity", "algo", *TITLES.values()], rows)


TABLES: dict[str, Callable[[Runs], str]] = {
    "c1": table_c1,
    "c2": table_c2,
    "c3": table_c3,
    "c4": table_c4,
    "c5": table_c5,
    "c6": table_c6,
    "c7": table_c7,
    "c7-ratios": table_c7_ratios,
    "claims": table_claims,
}
"""The claims' tables, by block name."""
