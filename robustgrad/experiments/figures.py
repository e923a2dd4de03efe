"""The paper's figures, and the numbers behind docs/RESULTS.md, from run directories or store records.

Every figure function takes loaded runs (`load_runs` for run directories, `load_records`
for the results store) and returns a matplotlib `Figure`; `paper_figures` writes them all as
`fig_*.png`. Runs are grouped by their config: the algo preset, plus `(N epochs)` when the policy
epochs differ from the preset's and `(annealed lr)` with `--anneal-lr`. Curves are the mean over
the runs of a group (all envs given, as the paper aggregates over its 8 tasks) with a ±1 std band.
Off-policy records are grouped by their stage (`init`, `half`, `max`: the off-policy protocol
run after training, offpolicy.py) or, for `--probe-offpolicy-at` records, by their iteration.

=====================  ===========================================================================
function               paper figure (records of tails.jsonl / metrics.jsonl it reads)
=====================  ===========================================================================
`fig1_onpolicy`  Fig. 1: on-policy κ^¼ vs iteration; (a) A2C vs PPO gradients, (b) PPO actor,
                       advantages, actor/Â, (c) PPO critic, advantages, critic/Â
`fig2_offpolicy` Fig. 2: off-policy κ^¼ vs step within an iteration, one panel per stage:
                       actor, critic, ratios, actor/ratio (PPO-NoClip)
`fig3_ablations` Fig. 3: (a) advantage κ^¼, PPO vs PPO-AdvClip; (b) ratio κ^¼ vs fraction of
                       off-policy steps for 10/20/30 epochs; (c) normalised final reward
`fig4_heuristics` Fig. 4: PPO-NoClip off-policy with PPO's heuristics added one at a time
`fig5_rewards`   Fig. 5: normalised reward (R − R_random)/(R_PPO,max − R_random) vs steps
`kl_curves`      App. E: mean KL(π₀ ‖ π) per iteration
`advantage_signs` App. F: κ^¼ of the advantages and of the gradient norms split by the sign of Â
`advantage_histograms` App. G: histograms of log|Â| by sign at iterations across training
                       (advantages.jsonl's batch advantages at each probed iteration, binned)
=====================  ===========================================================================

`fig1_onpolicy` and `fig2_offpolicy` also take `statistic="alpha"` or
`"gaussian_fraction"` (App. G): the probe computes those on the gradients only, so those variants
draw the gradient curves without the scalar decompositions. Reference lines: Gaussian κ^¼ = 3^¼ ≈
1.316, α = 2, Gaussian fraction 0.95 (the Anderson-Darling test's 5% level).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any, Callable, Iterable, Optional, Sequence

import numpy as np

from robustgrad.experiments import stats
from robustgrad.experiments.records import Run, load_runs, select, tail_mean
from robustgrad.ppo import rundir

__all__ = [
    "TAIL_STATISTICS",
    "GAUSSIAN_KURTOSIS",
    "advantage_histograms",
    "advantage_signs",
    "fig1_onpolicy",
    "fig2_offpolicy",
    "fig3_ablations",
    "fig4_heuristics",
    "fig5_rewards",
    "kl_curves",
    "paper_figures",
    "random_returns",
    "save",
    "summarise",
    "write_figures",
]

GAUSSIAN_KURTOSIS = 3.0**0.25
"""κ^¼ of a Gaussian (≈ 1.316), the dotted reference line of the paper's kurtosis figures."""
TAIL_STATISTICS: dict[str, tuple[str, float]] = {
    "kurtosis": ("kurtosis κ^¼", GAUSSIAN_KURTOSIS),
    "alpha": ("alpha-index α", 2.0),
    "gaussian_fraction": ("Gaussian fraction", 0.95),
}
"""Estimator key of a tail record → (axis label, its value for Gaussian data)."""

SMOOTH_STEPS = 32
"""Off-policy curves are a moving average over this many optimizer steps (one epoch of 32 minibatches)."""
KL_SMOOTH = 10
"""KL curves are a moving average over this many iterations."""


def pyplot() -> Any:
    """matplotlib's pyplot on the file-only Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw(
    ax: Any, curve: Optional[tuple[np.ndarray, np.ndarray, np.ndarray]], label: str, xscale: float = 1.0, **style: Any
) -> None:
    if curve is None:
        return
    xs, mean, std = curve
    (line,) = ax.plot(xs * xscale, mean, label=label, **style)
    ax.fill_between(xs * xscale, mean - std, mean + std, color=line.get_color(), alpha=0.15)


def _finish(ax: Any, title: str, xlabel: str, statistic: str = "kurtosis") -> None:
    ylabel, reference = TAIL_STATISTICS[statistic]
    ax.axhline(reference, linestyle=":", color="black", label=f"Gaussian ({reference:.3g})")
    ax.set_title(title, fontsize="medium")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize="x-small")


def _envs(runs: Sequence[Run]) -> str:
    return ", ".join(sorted({run.env for run in runs}))


def fig1_onpolicy(runs: Sequence[Run], statistic: str = "kurtosis") -> Any:
    """Fig. 1: on-policy tail statistic vs iteration (module table)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for algo, style in (("a2c", "--"), ("ppo", "-")):
        for network in ("actor", "critic"):
            records = select(runs, algo, phase="on-policy", network=network, variant="update")
            _draw(
                axes[0], stats.mean_curve(records, "iteration", statistic), f"{algo.upper()} {network}", linestyle=style
            )
    _finish(axes[0], "(a) A2C vs PPO", "iteration", statistic)
    for ax, network, letter in ((axes[1], "actor", "b"), (axes[2], "critic", "c")):
        records = select(runs, "ppo", phase="on-policy", network=network, variant="update")
        _draw(ax, stats.mean_curve(records, "iteration", statistic), network)
        if statistic == "kurtosis":
            _draw(ax, stats.mean_curve(records, "iteration", "advantage/kurtosis"), "advantages Â")
            _draw(ax, stats.mean_curve(records, "iteration", "advantage/grad_over_scalar_kurtosis"), f"{network}/Â")
        _finish(ax, f"({letter}) PPO {network}", "iteration", statistic)
    fig.suptitle(f"On-policy heavy-tailedness ({_envs(runs)})", fontsize="medium")
    fig.tight_layout()
    return fig


_STAGE_ORDER: dict[Optional[str], int] = {"init": 0, "half": 1, "max": 2}


def _stage(record: dict[str, Any]) -> str:
    """An off-policy record's stage: its `stage` name, or `iteration K` for an in-run probe."""
    return record.get("stage") or f"iteration {record['iteration']}"


def _stages(records: Iterable[dict[str, Any]]) -> list[str]:
    """The stages present: init, half, max first, then probed iterations in order."""
    found = {
        (_STAGE_ORDER.get(r.get("stage"), 3), r["iteration"] if "stage" not in r else 0, _stage(r)) for r in records
    }
    return list(dict.fromkeys(name for *_, name in sorted(found)))


def fig2_offpolicy(runs: Sequence[Run], group: str = "ppo-noclip", statistic: str = "kurtosis") -> Any:
    """Fig. 2: off-policy statistic vs step within an iteration, a panel per stage (or probed iteration)."""
    plt = pyplot()
    records = select(runs, group, phase="off-policy", variant="update")
    stages = _stages(records) or ["none"]
    fig, axes = plt.subplots(1, len(stages), figsize=(4.4 * len(stages), 3.8), squeeze=False)
    for ax, stage in zip(axes[0], stages):
        actor = [r for r in records if _stage(r) == stage and r["network"] == "actor"]
        critic = [r for r in records if _stage(r) == stage and r["network"] == "critic"]
        _draw(ax, stats.mean_curve(actor, "step", statistic, SMOOTH_STEPS), "actor")
        _draw(ax, stats.mean_curve(critic, "step", statistic, SMOOTH_STEPS), "critic")
        if statistic == "kurtosis":
            _draw(ax, stats.mean_curve(actor, "step", "ratio/kurtosis", SMOOTH_STEPS), "ratios ρ")
            _draw(ax, stats.mean_curve(actor, "step", "ratio/grad_over_scalar_kurtosis", SMOOTH_STEPS), "actor/ratio")
        _finish(ax, f"{group}, {stage}", "off-policy step", statistic)
    fig.suptitle(f"Off-policy heavy-tailedness ({_envs(runs)}; {SMOOTH_STEPS}-step moving average)", fontsize="medium")
    fig.tight_layout()
    return fig


def fig3_ablations(runs: Sequence[Run], random: dict[str, float]) -> Any:
    """Fig. 3: (a) advantage κ^¼ with advantage clipping, (b) ratio κ^¼ vs off-policy epochs, (c) rewards."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for group in ("ppo", "ppo-advclip"):
        records = select(runs, group, phase="on-policy", network="actor", variant="update")
        _draw(axes[0], stats.mean_curve(records, "iteration", "advantage/kurtosis"), f"{group} advantages")
    _finish(axes[0], "(a) advantage clipping", "iteration")
    noclip = sorted({run.group for run in runs if run.config["algo"] == "ppo-noclip"}, key=lambda g: (len(g), g))
    for group in noclip:
        records = select(runs, group, phase="off-policy", network="actor", variant="update")
        minibatches = next(run.config["num_minibatches"] for run in runs if run.group == group)
        pooled = [{**r, "_run": (r["_run"], _stage(r))} for r in records]  # stages averaged like runs
        _draw(
            axes[1], stats.mean_curve(pooled, "step", "ratio/kurtosis", SMOOTH_STEPS), group, xscale=1.0 / minibatches
        )
    _finish(axes[1], "(b) PPO-NoClip ratios", "off-policy epochs (steps / minibatches per epoch)")
    normalised = stats.normalised_returns(runs, random)
    groups = [g for g in ("ppo-advclip", *noclip) if any(run.group == g for run in runs)]
    means, stds = [], []
    for group in groups:
        finals = [tail_mean(normalised[i]) for i, run in enumerate(runs) if run.group == group and i in normalised]
        means.append(np.nanmean(finals) if finals else np.nan)
        stds.append(np.nanstd(finals) if finals else 0.0)
    axes[2].bar(range(len(groups)), means, yerr=stds, color="tab:gray")
    axes[2].set_xticks(range(len(groups)), groups, rotation=20, fontsize="x-small")
    axes[2].set_ylabel("normalised final reward")
    axes[2].set_xlabel("variant")
    axes[2].set_title("(c) normalised reward (last 10 iterations)", fontsize="medium")
    fig.suptitle(f"Ablations ({_envs(runs)})", fontsize="medium")
    fig.tight_layout()
    return fig


def fig4_heuristics(runs: Sequence[Run], group: str = "ppo-noclip") -> Any:
    """Fig. 4: off-policy κ^¼ of PPO-NoClip's gradients with PPO's heuristics added progressively."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, network, clip in ((axes[0], "actor", "ratio-clip"), (axes[1], "critic", "value-clip")):
        for variant, label in (
            ("update", group),
            (clip, f"{network}-clip"),
            (f"{clip}+grad-clip", f"{network}-gradclip"),
        ):
            records = select(runs, group, phase="off-policy", network=network, variant=variant)
            pooled = [{**r, "_run": (r["_run"], _stage(r))} for r in records]
            _draw(ax, stats.mean_curve(pooled, "step", "kurtosis", SMOOTH_STEPS), label)
        _finish(ax, f"{network}: PPO heuristics added progressively", "off-policy step")
    fig.suptitle(f"Progressive heuristics ({_envs(runs)}; stages pooled)", fontsize="medium")
    fig.tight_layout()
    return fig


def fig5_rewards(
    runs: Sequence[Run], random: dict[str, float], groups: Sequence[str] = ("ppo", "ppo-noclip", "robust-ppo-noclip")
) -> Any:
    """Fig. 5: normalised reward vs environment steps, mean over runs (envs and seeds)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    normalised = stats.normalised_returns(runs, random)
    for group in groups:
        members = [i for i, run in enumerate(runs) if run.group == group and i in normalised]
        if not members:
            continue
        length = min(len(normalised[i]) for i in members)
        steps = np.array([r["global_step"] for r in runs[members[0]].metrics[:length]], dtype=float)
        stacked = np.stack([normalised[i][:length] for i in members])
        mean, std = stats.nan_mean_std(stacked)
        (line,) = ax.plot(steps, mean, label=f"{group} (n={len(members)})")
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.15)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("(R − R_random) / (R_PPO,max − R_random)")
    ax.set_title(f"Normalised rewards ({_envs(runs)})", fontsize="medium")
    ax.legend(fontsize="x-small")
    fig.tight_layout()
    return fig


def kl_curves(runs: Sequence[Run]) -> Any:
    """App. E: mean KL(π₀ ‖ π_new) per iteration, one panel per task and one line per group, on a log scale:
    each run's log KL averaged over `KL_SMOOTH` iterations, then the mean over runs with a ±1 std band
    (a geometric mean and its spread; a linear band would reach below 0)."""
    plt = pyplot()
    envs = sorted({run.env for run in runs})
    cols = len(envs) if len(envs) <= 3 else 2
    rows = -(-len(envs) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.8 * rows), squeeze=False)
    for ax in axes.flat[len(envs) :]:
        ax.remove()
    for ax, env in zip(axes.flat, envs):
        mine = [run for run in runs if run.env == env]
        for group in sorted({run.group for run in mine}):
            records = [
                {"_run": i, "iteration": m["iteration"], "log_kl": np.log10(m["approx_kl"])}
                for i, run in enumerate(mine)
                if run.group == group
                for m in run.metrics
                if isinstance(m.get("approx_kl"), (int, float)) and m["approx_kl"] > 0
            ]
            curve = stats.mean_curve(records, "iteration", "log_kl", smooth=KL_SMOOTH)
            if curve is not None:
                xs, mean, std = curve
                (line,) = ax.plot(xs, 10**mean, label=group)
                ax.fill_between(xs, 10 ** (mean - std), 10 ** (mean + std), color=line.get_color(), alpha=0.15)
        ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel("mean KL(π₀ ‖ π)")
        ax.set_title(f"KL between successive policies ({env})", fontsize="medium")
        ax.legend(fontsize="x-small")
    fig.tight_layout()
    return fig


def advantage_signs(runs: Sequence[Run], group: str = "ppo") -> Any:
    """App. F: κ^¼ of negative vs positive advantages, and of the gradient norms in each sign group."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, network in zip(axes, ("actor", "critic")):
        records = select(runs, group, phase="on-policy", network=network, variant="update")
        for sign, style in (("neg", "-"), ("pos", "--")):
            _draw(
                ax, stats.mean_curve(records, "iteration", f"advantage/{sign}/kurtosis"), f"Â {sign}", linestyle=style
            )
            _draw(
                ax,
                stats.mean_curve(records, "iteration", f"advantage/{sign}/grad_kurtosis"),
                f"{network} | Â {sign}",
                linestyle=style,
            )
        _finish(ax, f"{group} {network}: split by the sign of Â", "iteration")
    fig.suptitle(f"Advantages by sign ({_envs(runs)})", fontsize="medium")
    fig.tight_layout()
    return fig


def advantage_histograms(runs: Sequence[Run], group: str = "ppo", panels: int = 4) -> Any:
    """App. G: histograms of log|Â| for negative and positive advantages at iterations across training.

    Draws the binned advantages (`robustgrad.experiments.records.advantage_histograms`) of the first run of
    `group` that recorded them, at `panels` probed iterations spread over the run.

    Raises:
        ValueError: no run of `group` recorded advantages (train with `--probe`).
    """
    run = next((r for r in runs if r.group == group and r.advantages["iterations"]), None)
    if run is None:
        raise ValueError(f"no {group} run holds {rundir.ADVANTAGES}: train it with --probe")
    histograms = run.advantages
    count = len(histograms["iterations"])
    chosen = [round(i * (count - 1) / max(panels - 1, 1)) for i in range(min(panels, count))]
    edges = np.asarray(histograms["edges"])
    plt = pyplot()
    fig, axes = plt.subplots(1, len(chosen), figsize=(3.2 * len(chosen), 3.2), squeeze=False)
    for ax, index in zip(axes[0], chosen):
        for sign, label, color in (("neg", "Â < 0", "tab:red"), ("pos", "Â > 0", "tab:blue")):
            counts = np.asarray(histograms[sign][index])
            ax.stairs(counts, edges, fill=True, alpha=0.5, color=color, label=f"{label} ({counts.sum()})")
        occupied = np.flatnonzero(np.asarray(histograms["neg"][index]) + np.asarray(histograms["pos"][index]))
        if len(occupied):
            ax.set_xlim(edges[occupied[0]], edges[occupied[-1] + 1])
        ax.set_xlabel("log|Â|")
        ax.set_ylabel("count")
        ax.set_title(f"iteration {histograms['iterations'][index]}", fontsize="small")
        ax.legend(fontsize="x-small")
    fig.suptitle(f"Advantages by sign, {group} on {run.env}, seed {run.config['seed']}", fontsize="medium")
    fig.tight_layout()
    return fig


def random_returns(env_id: str, episodes: int = 10, seed: int = 0) -> float:
    """Mean undiscounted return of uniformly random actions over `episodes` episodes (raw rewards)."""
    import integrations

    env = integrations.make_env(
        integrations.resolve_env_id(env_id), seed=seed, normalize_obs=False, normalize_reward=False
    )
    env.action_space.seed(seed)
    totals = []
    try:
        for episode in range(episodes):
            env.reset(seed=seed + episode)
            total, done = 0.0, False
            while not done:
                _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
                total += float(reward)
                done = terminated or truncated
            totals.append(total)
    finally:
        env.close()
    return float(np.mean(totals))


def _window(values: Sequence[float] | np.ndarray, first: bool, size: int) -> float:
    chosen = values[:size] if first else values[-size:]
    return float(np.mean(chosen)) if len(chosen) else float("nan")


def summarise(runs: Sequence[Run], random: dict[str, float]) -> dict[str, Any]:
    """The numbers of the first, reduced-scale reproduction (docs/early/README.md, `--summary`) per env and group:
    on-policy statistics at the first two and the last
    two probed iterations; off-policy ratio/actor/actor-ratio κ^¼ over the first and the last 32 steps of each
    probed iteration; heuristics' mean off-policy κ^¼; final and max return, normalised final return."""
    normalised = stats.normalised_returns(runs, random)
    out: dict[str, Any] = {}
    keyed: dict[tuple[str, str], list[int]] = defaultdict(list)
    for i, run in enumerate(runs):
        keyed[(run.env, run.group)].append(i)
    for (env, group), members in sorted(keyed.items()):
        subset = [runs[i] for i in members]
        entry: dict[str, Any] = {"runs": len(members)}
        finals = [run.final_return() for run in subset]
        entry["final_return"] = [float(np.nanmean(finals)), float(np.nanstd(finals))]
        entry["max_return"] = float(np.nanmax([np.nanmax(run.returns()) for run in subset if run.metrics]))
        norm = [tail_mean(normalised[i]) for i in members if i in normalised]
        if norm:
            entry["normalised_final"] = [float(np.nanmean(norm)), float(np.nanstd(norm))]
        for network in ("actor", "critic"):
            records = select(subset, phase="on-policy", network=network, variant="update")
            for key in (
                "kurtosis",
                "alpha",
                "gaussian_fraction",
                "advantage/kurtosis",
                "advantage/grad_over_scalar_kurtosis",
                "advantage/neg/kurtosis",
                "advantage/pos/kurtosis",
                "advantage/neg/grad_kurtosis",
                "advantage/pos/grad_kurtosis",
            ):
                curve = stats.mean_curve(records, "iteration", key)
                if curve is not None:
                    entry[f"on/{network}/{key}"] = [_window(curve[1], True, 2), _window(curve[1], False, 2)]
        off = select(subset, phase="off-policy")
        for stage in _stages(off):
            for network, key in (
                ("actor", "kurtosis"),
                ("actor", "ratio/kurtosis"),
                ("actor", "ratio/grad_over_scalar_kurtosis"),
                ("critic", "kurtosis"),
            ):
                records = [
                    r for r in off if _stage(r) == stage and r["network"] == network and r["variant"] == "update"
                ]
                curve = stats.mean_curve(records, "step", key)
                if curve is not None:
                    entry[f"off/{stage}/{network}/{key}"] = [_window(curve[1], True, 32), _window(curve[1], False, 32)]
        for variant in sorted({r["variant"] for r in off}):
            for network in ("actor", "critic"):
                values = [
                    r["kurtosis"]
                    for r in off
                    if r["variant"] == variant
                    and r["network"] == network
                    and isinstance(r.get("kurtosis"), (int, float))
                ]
                if values:
                    entry[f"heuristics/{network}/{variant}"] = float(np.mean(values))
        kl = [m["approx_kl"] for run in subset for m in run.metrics if m.get("approx_kl") is not None]
        entry["mean_kl"] = float(np.mean(kl)) if kl else None
        out[f"{env} {group}"] = entry
    return out


def save(fig: Any, path: Path, dpi: int) -> Path:
    """Write `fig` as PNG at `dpi` and close it; returns `path`."""
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path


def write_figures(
    runs: Sequence[Run],
    out_dir: str | Path,
    random: Optional[dict[str, float]] = None,
    dpi: int = 80,
    family: Optional[str] = None,
) -> list[Path]:
    """Write every figure as `fig_<name>_<env>.png` for `runs` into `out_dir`; return the paths.

    With `family`, one set of figures over all the runs instead (the paper's mean over a family's tasks; each
    run's reward normalised with its own task's PPO and random returns), named `fig_<name>_<family>.png`.

    Fig. 3 and Fig. 5 need `random` (env id → random-agent return, `random_returns`) and are left
    out without it; Fig. 3 also without an ablation run (`ppo-advclip`, or PPO-NoClip at other policy epochs),
    whose panels would be empty. Figures whose runs are missing (e.g. no A2C run for Fig. 1) draw the curves that
    exist.

    Raises:
        ValueError: no run given.
    """
    if not runs:
        raise ValueError("give at least one run")
    random = random or {}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures: list[tuple[str, Callable[[Sequence[Run]], Any]]] = [
        ("fig1_onpolicy", fig1_onpolicy),
        ("fig1_onpolicy_alpha", lambda r: fig1_onpolicy(r, "alpha")),
        ("fig1_onpolicy_gaussian_fraction", lambda r: fig1_onpolicy(r, "gaussian_fraction")),
        ("fig2_offpolicy", fig2_offpolicy),
        ("fig2_offpolicy_alpha", lambda r: fig2_offpolicy(r, statistic="alpha")),
        ("fig4_heuristics", fig4_heuristics),
        ("fig_kl", kl_curves),
        ("fig_advantage_signs", advantage_signs),
    ]
    if random:
        figures.append(("fig5_rewards", lambda r: fig5_rewards(r, random)))
        if any(run.group == "ppo-advclip" or run.group.endswith(" epochs)") for run in runs):
            figures.append(("fig3_ablations", lambda r: fig3_ablations(r, random)))
    sets = (
        {family: list(runs)}
        if family
        else {env: [run for run in runs if run.env == env] for env in sorted({run.env for run in runs})}
    )
    paths = []
    for label, mine in sets.items():
        histograms = (
            [("fig_advantage_hist", advantage_histograms)]
            if any(run.advantages["iterations"] for run in mine if run.group == "ppo")
            else []
        )
        for name, draw in figures + histograms:
            paths.append(save(draw(mine), out_dir / f"{name}_{label.replace('/', '-')}.png", dpi))
    return paths


def paper_figures(
    run_dirs: Iterable[str | Path],
    out_dir: str | Path,
    random: Optional[dict[str, float]] = None,
    dpi: int = 80,
    family: Optional[str] = None,
) -> list[Path]:
    """`write_figures` of the runs in `run_dirs`.

    Raises:
        ValueError: no run directory given.
    """
    runs = load_runs(run_dirs)
    if not runs:
        raise ValueError("give at least one run directory")
    return write_figures(runs, out_dir, random, dpi=dpi, family=family)
