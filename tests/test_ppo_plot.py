"""robustgrad-plot on synthetic run directories: reward, KL and kurtosis PNGs."""

import json

import matplotlib.image
import numpy as np

from robustgrad.ppo import preset, rundir
from robustgrad.experiments.cli import plot_main
from robustgrad.experiments.plot import plot_runs


def fake_run(path, algo, seed, iterations=6, tails=True):
    path.mkdir(parents=True)
    config = rundir.config_to_dict(preset(algo, env="Hopper-v5", seed=seed, run_dir=str(path)))
    (path / rundir.CONFIG).write_text(json.dumps(config))
    rng = np.random.default_rng(seed)
    metrics = [{"iteration": i, "global_step": 2048 * i, "approx_kl": float(rng.uniform(0, 0.02)),
                "episodic_return": None if i == 2 else float(100 * i + rng.normal())} for i in range(1, iterations + 1)]
    rundir.append_jsonl(path / rundir.METRICS, metrics)
    if tails:
        records = [{"iteration": i, "phase": "on-policy", "step": 0, "network": network, "variant": "update",
                    "kurtosis": 1.3 + 0.05 * i, "scalars/advantage/kurtosis": 1.4 + 0.1 * i}
                   for i in (1, 3, 5) for network in ("actor", "critic")]
        records += [{"iteration": 3, "phase": "off-policy", "step": k, "network": "actor", "variant": "update",
                     "kurtosis": 1.3 + 0.01 * k} for k in range(10)]
        rundir.append_jsonl(path / rundir.TAILS, records)
    return path


def test_plot_runs_groups_by_env_and_algo(tmp_path):
    runs = [fake_run(tmp_path / f"{algo}{seed}", algo, seed) for algo in ("ppo", "ppo-noclip") for seed in (1, 2)]
    paths = plot_runs(runs, tmp_path / "figs")
    names = {path.name for path in paths}
    assert {"reward_Hopper-v5.png", "kl_Hopper-v5.png", "kurtosis_Hopper-v5_ppo.png",
            "kurtosis_offpolicy_Hopper-v5_ppo_it3.png"} <= names
    for path in paths:
        image = matplotlib.image.imread(path)
        assert image.shape[0] > 100 and image.std() > 0


def test_plot_cli_without_tails(tmp_path, capsys):
    run = fake_run(tmp_path / "run", "a2c", 1, tails=False)
    plot_main([str(run), "--out", str(tmp_path / "figs")])
    printed = capsys.readouterr().out.split()
    assert sorted(p.split("/")[-1] for p in printed) == ["kl_Hopper-v5.png", "reward_Hopper-v5.png"]
