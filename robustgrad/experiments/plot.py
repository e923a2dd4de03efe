"""Figures from run directories, in the paper's style: reward, KL and kurtosis curves (PNG).

Runs are grouped by (env, algo) from their config.json; each group is drawn as the mean over its
runs with a ±1 std band. Per env:

- `reward_<env>.png`: episodic return vs environment steps (an iteration where no episode
  finished carries the last value forward);
- `kl_<env>.png`: mean KL(π₀ ‖ π_new) per iteration (App. F);
- `kurtosis_<env>_<algo>.png` (runs with on-policy tail reports): κ^¼ vs iteration, one panel
  per network, a line per kurtosis field of the reports (gradient norms, advantage, ratio,
  gradient/scalar), with the Gaussian value 3^¼ ≈ 1.316 dotted (Fig. 1);
- `kurtosis_offpolicy_<env>_<algo>_it<I>.png` (off-policy reports): κ^¼ vs step within
  iteration I (Fig. 2).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from robustgrad.experiments import stats
from robustgrad.experiments.figures import GAUSSIAN_KURTOSIS
from robustgrad.experiments.records import Run, load_runs

__all__ = ["GAUSSIAN_KURTOSIS", "plot_runs"]


def _kl(run: Run) -> np.ndarray:
    return np.array([record.get("approx_kl", np.nan) for record in run.metrics], dtype=float)


def _band(ax: Any, x: np.ndarray, series: list[np.ndarray], label: str) -> None:
    """Mean ± std over runs, on the iterations that every run has."""
    length = min(len(s) for s in series)
    stacked = np.stack([s[:length] for s in series])
    mean, std = stats.nan_mean_std(stacked)
    (line,) = ax.plot(x[:length], mean, label=f"{label} (n={len(series)})")
    ax.fill_between(x[:length], mean - std, mean + std, color=line.get_color(), alpha=0.2)


def _safe(name: str) -> str:
    return name.replace("/", "-")


def _kurtosis_keys(records: Iterable[dict[str, Any]]) -> list[str]:
    keys = {
        key
        for record in records
        for key, value in record.items()
        if "kurtosis" in key and isinstance(value, (int, float))
    }
    return sorted(keys)


def _kurtosis_figure(plt: Any, records: list[dict[str, Any]], x_key: str, title: str, path: Path) -> None:
    networks = sorted({record["network"] for record in records})
    fig, axes = plt.subplots(1, len(networks), figsize=(5.5 * len(networks), 4), squeeze=False)
    for ax, network in zip(axes[0], networks):
        mine = [record for record in records if record["network"] == network]
        for key in _kurtosis_keys(mine):
            by_x: dict[int, list[float]] = defaultdict(list)
            for record in mine:
                value = record.get(key)
                if isinstance(value, (int, float)) and np.isfinite(value):
                    by_x[record[x_key]].append(float(value))
            if not by_x:
                continue
            xs = np.array(sorted(by_x))
            mean = np.array([np.mean(by_x[x]) for x in xs])
            std = np.array([np.std(by_x[x]) for x in xs])
            (line,) = ax.plot(xs, mean, label=key)
            ax.fill_between(xs, mean - std, mean + std, color=line.get_color(), alpha=0.15)
        ax.axhline(GAUSSIAN_KURTOSIS, linestyle=":", color="black", label="Gaussian (3^¼)")
        ax.set_title(f"{title}: {network}")
        ax.set_xlabel(x_key)
        ax.set_ylabel("kurtosis κ^¼")
        ax.legend(fontsize="x-small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_runs(run_dirs: Iterable[str | Path], out_dir: str | Path) -> list[Path]:
    """Write the figures of the module docstring for `run_dirs` into `out_dir`; return their paths.

    Runs without a finished iteration are left out of the figures.

    Raises:
        RunDirError: a directory holds no run.
        ValueError: no run directory was given, no run has a finished iteration, or `out_dir` is a file.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = load_runs(run_dirs)
    if not runs:
        raise ValueError("give at least one run directory")
    if not any(run.metrics for run in runs):
        listed = ", ".join(str(run.source) for run in runs)
        raise ValueError(
            f"no finished iteration to plot in {listed} (metrics.jsonl is empty: the run has not "
            f"finished its first iteration)"
        )
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {out_dir} is a file: give a directory for the PNG files")
    out_dir.mkdir(parents=True, exist_ok=True)
    groups: dict[str, dict[str, list[Run]]] = defaultdict(lambda: defaultdict(list))
    for run in runs:
        groups[run.env][run.group].append(run)
    paths: list[Path] = []
    for env, by_algo in sorted(groups.items()):
        for series_of, ylabel, filename in ((Run.returns, "episodic return", "reward"), (_kl, "mean KL(π₀ ‖ π)", "kl")):
            fig, ax = plt.subplots(figsize=(6, 4))
            for algo, members in sorted(by_algo.items()):
                usable = [run for run in members if run.metrics]
                if not usable:
                    continue
                longest = max(usable, key=lambda run: len(run.metrics))
                steps = np.array([record["global_step"] for record in longest.metrics], dtype=float)
                _band(ax, steps, [series_of(run) for run in usable], algo)
            ax.set_title(env)
            ax.set_xlabel("environment steps")
            ax.set_ylabel(ylabel)
            ax.legend(fontsize="small")
            fig.tight_layout()
            path = out_dir / f"{filename}_{_safe(env)}.png"
            fig.savefig(path, dpi=100)
            plt.close(fig)
            paths.append(path)
        for algo, members in sorted(by_algo.items()):
            tails = [record for run in members for record in run.tails if record.get("variant") == "update"]
            on_policy = [record for record in tails if record.get("phase") == "on-policy"]
            if on_policy:
                path = out_dir / f"kurtosis_{_safe(env)}_{algo}.png"
                _kurtosis_figure(plt, on_policy, "iteration", f"{env} {algo} on-policy", path)
                paths.append(path)
            off_policy = [record for record in tails if record.get("phase") == "off-policy"]
            for iteration in sorted({record["iteration"] for record in off_policy}):
                path = out_dir / f"kurtosis_offpolicy_{_safe(env)}_{algo}_it{iteration}.png"
                _kurtosis_figure(
                    plt,
                    [record for record in off_policy if record["iteration"] == iteration],
                    "step",
                    f"{env} {algo} iteration {iteration}",
                    path,
                )
                paths.append(path)
    return paths
