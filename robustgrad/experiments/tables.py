"""docs/RESULTS.md's figures and tables, rebuilt from the results store alone.

::

    robustgrad-plot results docs/results --out docs --results docs/RESULTS.md

reads every record under the store (:mod:`robustgrad.experiments.records`; ``main/``, ``anneal/``) and its
``random_returns.json``, draws the paper's figures for each family of tasks (MuJoCo, dm-control: the mean over
the family's tasks, as the paper aggregates) into ``--out``, and rewrites each generated table of the results
file in place: a table sits between ``<!-- begin NAME -->`` and ``<!-- end NAME -->`` lines, and the prose
around it is left as it is. :data:`TABLES` lists the names.

Conventions (stated once, used by every table):

- the **final return** of a run is the mean episodic return of its last :data:`~robustgrad.experiments.records.FINAL` iterations (returns
  carried forward over iterations that finish no episode); ``early`` is the same at 150k steps;
- the **normalised score** is (R − R_random) / (R_PPO,max − R_random), R_PPO,max the largest seed-averaged
  per-iteration return of the ``ppo`` runs on that task (the paper's Fig. 5 reference);
- per task: mean over runs [95 % bootstrap CI] (n runs); across a family's tasks: the IQM and the probability
  of improvement with stratified-bootstrap 95 % CIs (:mod:`robustgrad.experiments.stats`);
- on-policy statistics "a → b": mean over runs of the first :data:`WINDOW` probed iterations → the last ones;
  off-policy "a → b": the first → the last epoch (32 steps) of the 320 steps at a stage.
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from robustgrad.experiments import figures, records, stats
from robustgrad.experiments.records import Run

__all__ = ["CLEANRL_V4", "TABLES", "WINDOW", "build", "load_store", "tables", "update_results"]

EARLY_STEP = 150_000
"""The step of the "early training" figures (the scale of this project's first reproduction)."""
WINDOW = 5
"""Probed iterations averaged at each end of training for the on-policy "a → b" figures."""
ALGOS = ("ppo", "ppo-noclip", "robust-ppo-noclip", "a2c")
FAMILIES = {"mujoco": "MuJoCo", "dm_control": "dm-control"}
CLEANRL_V4 = {"HalfCheetah-v4": (1442.64, 46.03), "Walker2d-v4": (2287.95, 571.78), "Hopper-v4": (2382.86, 271.74)}
"""CleanRL's ``ppo_continuous_action.py`` at 1M steps on the v4 tasks, mean ± std over 3 seeds: its docs'
benchmark table (docs.cleanrl.dev, rl-algorithms/ppo, "Experiment results", tag pr-424)."""
_BLOCK = re.compile(r"(<!-- begin (?P<name>[a-z0-9-]+) -->\n).*?(<!-- end (?P=name) -->)", re.S)


def load_store(store: str | Path) -> list[Run]:
    """Every record under ``store`` (recursively), in name order."""
    return records.load_records(sorted(Path(store).rglob("*.json.gz")))


def _family(env: str) -> str:
    return "dm_control" if env.startswith("dm_control/") else "mujoco"


def _fmt(estimate: Optional[stats.Estimate], digits: int = 2) -> str:
    if estimate is None:
        return "n/a"
    return f"{estimate.value:.{digits}f} [{estimate.low:.{digits}f}, {estimate.high:.{digits}f}]"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


class _Runs:
    """The store's runs, indexed the ways the tables need them."""

    def __init__(self, runs: Sequence[Run], random: dict[str, float]) -> None:
        self.runs = list(runs)
        self.random = random
        self.main = [run for run in runs if not run.config.get("anneal_lr")]
        normalised = stats.normalised_returns(self.runs, random)  # the reference: the constant-lr ppo runs
        self.normalised = {id(run): normalised[i] for i, run in enumerate(self.runs) if i in normalised}

    def of(self, env: str, group: str) -> list[Run]:
        return [run for run in self.runs if run.env == env and run.group == group]

    def envs(self, family: Optional[str] = None) -> list[str]:
        envs = sorted({run.env for run in self.main}, key=lambda env: (_family(env) != "mujoco", env))
        return [env for env in envs if family is None or _family(env) == family]

    def score(self, run: Run, step: Optional[int] = None) -> float:
        """The run's normalised final score (NaN without a PPO reference on its task)."""
        curve = self.normalised.get(id(run))
        if curve is None:
            return float("nan")
        if step is not None:
            curve = curve[: step // run.config["steps_per_iteration"]]
        return records.tail_mean(curve)

    def matrix(self, family: str, group: str, step: Optional[int] = None) -> Optional[np.ndarray]:
        """Normalised scores ``[runs, tasks]`` of ``group`` on the family's tasks (see :meth:`values`)."""
        return self.values(family, group, lambda run: self.score(run, step))

    def values(self, family: str, group: str, value: Callable[[Run], float]) -> Optional[np.ndarray]:
        """``value`` of each run ``[runs, tasks]`` of ``group`` on the family's tasks (the first n seeds of each
        with a finite value, n the smallest such count among them); None if a task has none."""
        columns = []
        for env in self.envs(family):
            runs = sorted(self.of(env, group), key=lambda run: run.config["seed"])
            columns.append([v for v in (value(run) for run in runs) if np.isfinite(v)])
        if not columns or min(len(c) for c in columns) == 0:
            return None
        n = min(len(c) for c in columns)
        return np.array([c[:n] for c in columns]).T


def _cell(runs: Sequence[Run], value: Callable[[Run], float], digits: int) -> str:
    """``value`` of each run with a finite one: mean [95 % CI] (runs)."""
    values = [v for v in (value(run) for run in runs) if np.isfinite(v)]
    return f"{_fmt(stats.task_mean(values), digits)} ({len(values)})" if values else "n/a"


def _cell_final(runs: Sequence[Run], step: Optional[int] = None, digits: int = 0) -> str:
    return _cell(runs, lambda run: run.final_return(step), digits)


def table_compute(data: _Runs) -> str:
    """Runs, environment steps and compute per sweep and algo (one core per run)."""
    rows, keyed = [], defaultdict(list)
    for run in data.runs:
        keyed[(run.source.parent.name, run.group)].append(run)
    total_hours = 0.0
    for (sweep, group), members in sorted(keyed.items()):
        hours = sum(sum(m.get("wall_s") or 0.0 for m in run.metrics) for run in members) / 3600
        steps = sum(run.metrics[-1]["global_step"] for run in members if run.metrics)
        total_hours += hours
        rows.append([sweep, group, str(len(members)), f"{steps / 1e6:.1f}M", f"{hours:.1f}"])
    rows.append(["all", "", str(len(data.runs)), "", f"**{total_hours:.1f}**"])
    return _table(["sweep", "algo", "runs", "env steps", "core-hours"], rows)


def table_final_returns(data: _Runs) -> str:
    """Final return per task and algo: mean [95 % CI] (runs)."""
    rows = [[env, *(_cell_final(data.of(env, algo)) for algo in ALGOS)] for env in data.envs()]
    return _table(["task", *ALGOS], rows)


def table_normalised(data: _Runs) -> str:
    """Normalised final score: per task mean [CI], and each family's IQM [stratified-bootstrap CI]."""
    rows = []
    for env in data.envs():
        cells = []
        for algo in ALGOS:
            scores = [s for s in (data.score(run) for run in data.of(env, algo)) if np.isfinite(s)]
            cells.append(f"{_fmt(stats.task_mean(scores))} ({len(scores)})" if scores else "n/a")
        rows.append([env, *cells])
    for family, name in FAMILIES.items():
        cells = []
        for algo in ALGOS:
            matrix = data.matrix(family, algo)
            shape = "" if matrix is None else f" ({matrix.shape[0]}×{matrix.shape[1]})"
            cells.append("n/a" if matrix is None else f"**{_fmt(stats.iqm(matrix))}**{shape}")
        rows.append([f"IQM, {name}", *cells])
    return _table(["task", *ALGOS], rows)


def table_early(data: _Runs) -> str:
    """IQM of the normalised score at 150k steps (early training) and at the end, per family."""
    rows = []
    for family, name in FAMILIES.items():
        for algo in ALGOS[:3]:
            early, final = data.matrix(family, algo, EARLY_STEP), data.matrix(family, algo)
            if final is not None:
                early_iqm = None if early is None else stats.iqm(early)
                rows.append([name, algo, _fmt(early_iqm), _fmt(stats.iqm(final))])
    return _table(["family", "algo", "IQM at 150k steps", "IQM at 1M steps"], rows)


def table_improvement(data: _Runs) -> str:
    """Probability of improvement [95 % CI] per family."""
    pairs = (("robust-ppo-noclip", "ppo-noclip"), ("robust-ppo-noclip", "ppo"), ("ppo", "ppo-noclip"))
    rows = []
    for family, name in FAMILIES.items():
        for x, y in pairs:
            mx, my = data.matrix(family, x), data.matrix(family, y)
            if mx is not None and my is not None:
                rows.append([name, f"P({x} > {y})", _fmt(stats.probability_of_improvement(mx, my))])
    return _table(["family", "comparison", "probability [95 % CI]"], rows)


def table_baseline(data: _Runs) -> str:
    """The ``ppo`` preset's final return at 1M steps (v5) next to CleanRL's published 1M-step table (v4)."""
    rows = []
    for env_v4, (mean, std) in CLEANRL_V4.items():
        env = env_v4.replace("-v4", "-v5")
        rows.append([env, _cell_final(data.of(env, "ppo")), f"{mean:.0f} ± {std:.0f} (3)"])
    header = ["task", "ours: ppo, v5, mean [95 % CI] (runs)", "CleanRL ppo_continuous_action, v4, mean ± std (runs)"]
    return _table(header, rows)


def table_stages(data: _Runs) -> str:
    """The off-policy stages chosen from each run's returns (offpolicy.py): iterations of ~50 % and max return."""
    keyed = defaultdict(list)
    for run in data.main:
        stages = sorted({(r.get("stage"), r["iteration"]) for r in run.tails if r.get("stage")})
        if stages:
            keyed[(run.env, run.group)].append((run.config["seed"], dict(stages)))
    rows = []
    for (env, group), members in sorted(keyed.items()):
        cells = [f"s{seed}: {stages.get('half', '–')} / {stages.get('max', '–')}"
                 for seed, stages in sorted(members)]
        rows.append([env, group, ", ".join(cells)])
    return _table(["task", "algo", "half / max iteration per seed"], rows)


def _onpolicy_curve(runs: Sequence[Run], network: str, key: str) -> Optional[np.ndarray]:
    """The on-policy statistic per probed iteration, averaged over the runs (None if no run has it)."""
    curve = stats.mean_curve(records.select(runs, phase="on-policy", network=network, variant="update"),
                               "iteration", key)
    return None if curve is None else curve[1]


def _onpolicy(runs: Sequence[Run], network: str, key: str) -> str:
    """"a → b": the on-policy statistic's mean over runs, first WINDOW probes → last WINDOW probes."""
    curve = _onpolicy_curve(runs, network, key)
    if curve is None:
        return "n/a"
    return f"{np.nanmean(curve[:WINDOW]):.2f} → {np.nanmean(curve[-WINDOW:]):.2f}"


def table_c1(data: _Runs) -> str:
    """C1: on-policy κ^¼ of the gradient norms, early → late, PPO and A2C."""
    rows = [[env, *(_onpolicy(data.of(env, algo), network, "kurtosis") for algo in ("ppo", "a2c")
                    for network in ("actor", "critic"))] for env in data.envs()]
    return _table(["task", "PPO actor", "PPO critic", "A2C actor", "A2C critic"], rows)


def table_c2(data: _Runs) -> str:
    """C2: PPO's advantages and the advantage-divided gradients, early → late."""
    rows = [[env, _onpolicy(data.of(env, "ppo"), "actor", "advantage/kurtosis"),
             _onpolicy(data.of(env, "ppo"), "actor", "advantage/grad_over_scalar_kurtosis"),
             _onpolicy(data.of(env, "ppo"), "critic", "advantage/grad_over_scalar_kurtosis")] for env in data.envs()]
    return _table(["task", "Â", "actor/Â", "critic/Â"], rows)


def _late(runs: Sequence[Run], network: str, key: str) -> float:
    curve = _onpolicy_curve(runs, network, key)
    return float("nan") if curve is None else float(np.nanmean(curve[-WINDOW:]))


def table_c3(data: _Runs) -> str:
    """C3: late on-policy κ^¼ of Â and of the actor's gradient norms, negative vs positive Â."""
    rows = []
    for env in data.envs():
        cells = []
        for algo in ("ppo", "ppo-noclip", "robust-ppo-noclip", "a2c"):
            runs = data.of(env, algo)
            neg, pos, grad_neg, grad_pos = (_late(runs, "actor", f"advantage/{sign}/{key}")
                                            for key in ("kurtosis", "grad_kurtosis") for sign in ("neg", "pos"))
            cells.append("n/a" if not runs else f"{neg:.2f} vs {pos:.2f}; {grad_neg:.2f} vs {grad_pos:.2f}")
        rows.append([env, *cells])
    return _table(["task (Â<0 vs Â>0; actor grads Â<0 vs Â>0)", "PPO", "PPO-NoClip", "Robust", "A2C"], rows)


def _offpolicy(runs: Sequence[Run], stage: str, network: str, key: str) -> str:
    tails = [r for r in records.select(runs, phase="off-policy", network=network, variant="update")
             if r.get("stage") == stage]
    curve = stats.mean_curve(tails, "step", key)
    if curve is None:
        return "n/a"
    return f"{np.nanmean(curve[1][:32]):.2f} → {np.nanmean(curve[1][-32:]):.2f}"


def table_c4(data: _Runs) -> str:
    """C4: PPO-NoClip off-policy κ^¼ at each stage, first → last epoch: ratios, actor, actor/ratio, critic."""
    rows = []
    for env in data.envs():
        runs = data.of(env, "ppo-noclip")
        for stage in ("init", "half", "max"):
            rows.append([env, stage, *(_offpolicy(runs, stage, network, key) for network, key in (
                ("actor", "ratio/kurtosis"), ("actor", "kurtosis"), ("actor", "ratio/grad_over_scalar_kurtosis"),
                ("critic", "kurtosis")))])
    return _table(["task", "stage", "ratios ρ", "actor", "actor/ρ", "critic"], rows)


def table_c5(data: _Runs) -> str:
    """C5: PPO-NoClip off-policy κ^¼ with PPO's heuristics added one at a time (mean over all stages' steps)."""
    rows = []
    for env in data.envs():
        off = records.select(data.of(env, "ppo-noclip"), phase="off-policy")
        cells = []
        for network, clip in (("actor", "ratio-clip"), ("critic", "value-clip")):
            values = []
            for variant in ("update", clip, f"{clip}+grad-clip"):
                ks = [r["kurtosis"] for r in off if r["network"] == network and r["variant"] == variant
                      and isinstance(r.get("kurtosis"), (int, float))]
                values.append(f"{np.mean(ks):.2f}" if ks else "n/a")
            cells.append(" / ".join(values))
        rows.append([env, *cells])
    return _table(["task", "actor: none / ratio-clip / + grad-clip", "critic: none / value-clip / + grad-clip"], rows)


def _kl(runs: Sequence[Run]) -> tuple[str, str, str, str]:
    """Mean KL over the run [CI over runs], the mean over runs of the median KL in the first and in the second
    half of training, max KL, and where the seed-averaged KL peaks (fraction of training)."""
    curves = [np.array([m.get("approx_kl") or np.nan for m in run.metrics]) for run in runs if run.metrics]
    if not curves:
        return "n/a", "n/a", "n/a", "n/a"
    halves = [np.mean([np.nanmedian(np.array_split(c, 2)[half]) for c in curves]) for half in (0, 1)]
    length = min(len(c) for c in curves)
    mean_curve = np.nanmean(np.stack([c[:length] for c in curves]), axis=0)
    smooth = np.convolve(mean_curve, np.ones(records.FINAL) / records.FINAL, "valid")
    return (_fmt(stats.task_mean([np.nanmean(c) for c in curves]), 3), f"{halves[0]:.3f} / {halves[1]:.3f}",
            f"{max(np.nanmax(c) for c in curves):.2f}", f"{(np.argmax(smooth) + records.FINAL / 2) / length:.2f}")


def table_c7(data: _Runs) -> str:
    """C7: KL(π₀ ‖ π) per iteration, the final action std and the final return, constant vs annealed learning
    rate, on the tasks that have annealed runs."""
    rows = []
    annealed_envs = sorted({run.env for run in data.runs if run.config.get("anneal_lr")})
    for env in annealed_envs:
        for group in ("ppo", "ppo-noclip", "ppo-noclip (annealed lr)", "robust-ppo-noclip",
                      "robust-ppo-noclip (annealed lr)"):
            runs = data.of(env, group)
            if runs:
                rows.append([env, group, *_kl(runs), _final_std(runs), _cell_final(runs)])
    return _table(["task", "algo", "mean KL [CI]", "median KL, 1st / 2nd half", "max KL",
                   "KL peak (fraction of training)", "final action std", "final return"], rows)


def _metric(run: Run, key: str, reduce: Callable[[np.ndarray], float]) -> float:
    values = np.array([m.get(key) if isinstance(m.get(key), (int, float)) else np.nan for m in run.metrics])
    return float(reduce(values)) if np.isfinite(values).any() else float("nan")


def _final_std(runs: Sequence[Run]) -> str:
    """The policy's action std, mean of the FINAL iterations: mean over runs [95 % CI] (runs)."""
    return _cell(runs, lambda run: _metric(run, "policy/action_std", lambda v: np.nanmean(v[-records.FINAL:])), 2)


def table_c6(data: _Runs) -> str:
    """C6's mechanism: the policy's action std at the end (mean of the FINAL iterations) and the median
    per-iteration KL(π₀ ‖ π), per task and algo: mean over runs [95 % CI] (runs)."""
    rows = []
    for env in data.envs():
        for algo in ALGOS[:3]:
            runs = data.of(env, algo)
            if runs:
                rows.append([env, algo, _final_std(runs),
                             _cell(runs, lambda run: _metric(run, "approx_kl", np.nanmedian), 3)])
    return _table(["task", "algo", "final action std", "median KL per iteration"], rows)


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
            tails = [r for r in records.select([run], phase="off-policy", network=network, variant="update")
                     if r.get("stage") == stage]
            curve = stats.mean_curve(tails, "step", key)
            if curve is not None:
                changes.append(np.nanmean(curve[1][-32:]) - np.nanmean(curve[1][:32]))
        return float(np.mean(changes)) if changes else float("nan")
    return change


def _heuristic_gap(network: str, variant: str) -> Callable[[Run], float]:
    """A run's mean off-policy κ^¼ (all stages' steps) with ``variant``'s heuristics minus that without."""
    def mean(run: Run, name: str) -> float:
        ks = [r["kurtosis"] for r in records.select([run], phase="off-policy", network=network, variant=name)
              if isinstance(r.get("kurtosis"), (int, float))]
        return float(np.mean(ks)) if ks else float("nan")
    return lambda run: mean(run, variant) - mean(run, "update")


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
    ("C4", "actor/ρ κ^¼, last − first epoch", "ppo-noclip",
     _offpolicy_change("actor", "ratio/grad_over_scalar_kurtosis")),
    ("C5", "actor κ^¼, ratio-clip − none", "ppo-noclip", _heuristic_gap("actor", "ratio-clip")),
    ("C5", "actor κ^¼, ratio-clip + grad-clip − none", "ppo-noclip", _heuristic_gap("actor", "ratio-clip+grad-clip")),
    ("C5", "critic κ^¼, value-clip − none", "ppo-noclip", _heuristic_gap("critic", "value-clip")),
    ("C5", "critic κ^¼, value-clip + grad-clip − none", "ppo-noclip", _heuristic_gap("critic", "value-clip+grad-clip")),
)
"""The claims table's rows: claim, quantity, algo, and the per-run value whose family mean the row gives."""


def table_claims(data: _Runs) -> str:
    """Each claim's quantities as the family mean over tasks and runs [stratified-bootstrap 95 % CI] (runs×tasks):
    a change over training or off-policy steps, or a difference between two groups; 0 means no effect."""
    rows = []
    for claim, quantity, group, value in CLAIMS:
        cells = []
        for family in FAMILIES:
            values = data.values(family, group, value)
            shape = "" if values is None else f" ({values.shape[0]}×{values.shape[1]})"
            cells.append("n/a" if values is None else f"{_signed(stats.family_mean(values))}{shape}")
        rows.append([claim, quantity, group, *cells])
    return _table(["claim", "quantity", "algo", *FAMILIES.values()], rows)


def _signed(estimate: stats.Estimate) -> str:
    return f"{estimate.value:+.2f} [{estimate.low:+.2f}, {estimate.high:+.2f}]"


TABLES: dict[str, Callable[[_Runs], str]] = {
    "compute": table_compute, "final-returns": table_final_returns, "normalised": table_normalised,
    "early": table_early, "improvement": table_improvement, "baseline": table_baseline, "stages": table_stages,
    "c1": table_c1, "c2": table_c2, "c3": table_c3, "c4": table_c4, "c5": table_c5, "c6": table_c6,
    "c7": table_c7, "claims": table_claims,
}
"""The generated tables of RESULTS.md, by block name."""


def tables(runs: Sequence[Run], random: dict[str, float]) -> dict[str, str]:
    """Every table of :data:`TABLES` as Markdown."""
    data = _Runs(runs, random)
    return {name: make(data) for name, make in TABLES.items()}


def update_results(path: str | Path, generated: dict[str, str]) -> list[str]:
    """Rewrite the generated blocks of the Markdown file at ``path``; return the names of the blocks replaced.

    Raises:
        ValueError: a block names a table that does not exist.
    """
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    replaced = []

    def fill(match: re.Match) -> str:
        name = match["name"]
        if name not in generated:
            raise ValueError(f"{path} has a block {name!r}; the tables are {', '.join(generated)}")
        replaced.append(name)
        return f"{match.group(1)}{generated[name]}\n{match.group(3)}"

    path.write_text(_BLOCK.sub(fill, text), encoding="utf-8")
    return replaced


def build(store: str | Path, out_dir: str | Path, results: Optional[str | Path] = None, dpi: int = 110) -> list[Path]:
    """Figures per family into ``out_dir`` and, with ``results``, its tables rewritten; returns the files written.

    Raises:
        ValueError: the store holds no record.
    """
    store, out_dir = Path(store), Path(out_dir)
    runs = load_store(store)
    if not runs:
        raise ValueError(f"{store} holds no results record (*.json.gz)")
    random_file = store / "random_returns.json"
    random = json.loads(random_file.read_text()) if random_file.exists() else {}
    paper = [run for run in runs if not run.custom_aggregator]  # the paper's variants, as their presets run them
    main = [run for run in paper if not run.config.get("anneal_lr")]
    written = []
    for family in FAMILIES:
        members = [run for run in main if _family(run.env) == family]
        if members:
            written += figures.write_figures(members, out_dir, random, dpi=dpi, family=family)
    annealed_envs = {run.env for run in runs if run.config.get("anneal_lr")}
    if annealed_envs:
        members = [run for run in paper if run.env in annealed_envs and run.config["algo"] != "a2c"]
        written.append(figures.save(figures.kl_curves(members), out_dir / "fig_kl_annealed_lr.png", dpi))
    if results is not None:
        update_results(results, tables(runs, random))
        written.append(Path(results))
    return written
