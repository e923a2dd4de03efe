"""The paper's figures (robustgrad.experiments.figures) on synthetic run directories."""

import json
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from robustgrad.ppo import preset, rundir
from robustgrad.experiments import figures, records, stats
from robustgrad.experiments.cli import plot_main
from robustgrad.ppo.config import PRESETS
from synthetic import fake_run

@pytest.fixture(scope="module")
def run_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    dirs = [fake_run(root, env, algo, seed) for env in ("Hopper-v5", "dm_control/cheetah-run-v0")
            for algo in ("ppo", "ppo-noclip", "robust-ppo-noclip", "a2c", "ppo-advclip") for seed in (1, 2)]
    dirs += [fake_run(root, "Hopper-v5", "ppo-noclip", 1, policy_epochs=epochs) for epochs in (20, 30)]
    return dirs


RANDOM = {"Hopper-v5": 20.0, "dm_control/cheetah-run-v0": 5.0}


def labelled(fig):
    axes = fig.get_axes()
    assert axes
    for ax in axes:
        assert ax.get_xlabel() and ax.get_ylabel() and ax.get_title()
        assert ax.lines or ax.patches
    return axes


@pytest.mark.parametrize("draw", [
    figures.fig1_onpolicy,
    lambda runs: figures.fig1_onpolicy(runs, "alpha"),
    lambda runs: figures.fig1_onpolicy(runs, "gaussian_fraction"),
    figures.fig2_offpolicy,
    lambda runs: figures.fig2_offpolicy(runs, statistic="gaussian_fraction"),
    lambda runs: figures.fig3_ablations(runs, RANDOM),
    figures.fig4_heuristics,
    lambda runs: figures.fig5_rewards(runs, RANDOM),
    figures.kl_curves,
    figures.advantage_signs,
    figures.advantage_histograms,
])
def test_every_figure_has_labelled_axes_with_data(run_dirs, draw):
    fig = draw(records.load_runs(run_dirs))
    labelled(fig)


def test_kurtosis_figures_draw_the_gaussian_reference_and_the_decompositions(run_dirs):
    runs = records.load_runs(run_dirs)
    axes = figures.fig1_onpolicy(runs).get_axes()
    labels = [line.get_label() for line in axes[1].lines]
    assert {"actor", "advantages Â", "actor/Â"} <= set(labels)
    reference = [line for line in axes[1].lines if line.get_linestyle() == ":"]
    assert reference and reference[0].get_ydata()[0] == pytest.approx(3 ** 0.25)
    stages = figures.fig2_offpolicy(runs).get_axes()
    assert [ax.get_title() for ax in stages] == ["ppo-noclip, iteration 1", "ppo-noclip, iteration 10"]
    assert {"ratios ρ", "actor/ratio"} <= {line.get_label() for line in stages[0].lines}


def test_kl_curves_are_geometric_means_per_task():
    def run(env, kl, anneal):
        config = {"env": env, "algo": "ppo-noclip", "policy_epochs": PRESETS["ppo-noclip"].policy_epochs,
                  "anneal_lr": anneal}
        metrics = [{"iteration": i, "approx_kl": kl * (1 + (i % 2))} for i in range(1, 41)]
        return records.Run(Path("x"), config, metrics, [], {"iterations": []})

    runs = [run("Hopper-v5", 0.01, False), run("Hopper-v5", 1.0, False), run("Walker2d-v5", 0.1, True)]
    hopper, walker = figures.kl_curves(runs).get_axes()
    assert [ax.get_title() for ax in (hopper, walker)] == ["KL between successive policies (Hopper-v5)",
                                                           "KL between successive policies (Walker2d-v5)"]
    line, = hopper.lines
    assert line.get_label() == "ppo-noclip" and walker.lines[0].get_label() == "ppo-noclip (annealed lr)"
    # each run's log KL averaged over 10 iterations (five of kl, five of 2 kl), then over the runs
    expected = 10 ** np.mean([np.log10(0.01) + np.log10(2) / 2, np.log10(1.0) + np.log10(2) / 2])
    np.testing.assert_allclose(line.get_ydata(), expected, rtol=1e-9)
    band = hopper.collections[0].get_paths()[0].vertices[:, 1]
    np.testing.assert_allclose([band.min(), band.max()], [expected / 10, expected * 10], rtol=1e-9)
    four = figures.kl_curves([run(env, 0.1, False) for env in ("A-v0", "B-v0", "C-v0", "D-v0")]).get_axes()
    assert [ax.get_subplotspec().get_geometry()[:2] for ax in four] == [(2, 2)] * 4  # more than 3 tasks: 2 columns


def test_normalised_returns_use_the_best_ppo_iteration_and_the_random_agent(run_dirs):
    runs = records.load_runs(run_dirs)
    normalised = stats.normalised_returns(runs, RANDOM)
    ppo = [normalised[i] for i, run in enumerate(runs) if run.group == "ppo" and run.env == "Hopper-v5"]
    assert np.nanmax(np.nanmean(np.stack(ppo), axis=0)) == pytest.approx(1.0)
    assert {run.group for run in runs} >= {"ppo-noclip (20 epochs)", "ppo-noclip (30 epochs)", "ppo-noclip"}


def test_summary_holds_the_results_numbers(run_dirs):
    summary = figures.summarise(records.load_runs(run_dirs), RANDOM)
    entry = summary["Hopper-v5 ppo"]
    assert entry["runs"] == 2 and entry["normalised_final"][0] > 0
    first, last = entry["on/actor/advantage/kurtosis"]
    assert last > first
    noclip = summary["Hopper-v5 ppo-noclip"]
    assert noclip["off/iteration 1/actor/ratio/kurtosis"][1] > noclip["off/iteration 1/actor/ratio/kurtosis"][0]
    assert "heuristics/actor/ratio-clip+grad-clip" in noclip


def test_paper_command_writes_non_empty_pngs(run_dirs, tmp_path, capsys):
    (tmp_path / "random.json").write_text(json.dumps(RANDOM))
    out = tmp_path / "figs"
    plot_main(["paper", *map(str, run_dirs), "--out", str(out), "--random-returns", str(tmp_path / "random.json"),
               "--summary", str(tmp_path / "summary.json"), "--dpi", "40"])
    pngs = sorted(out.glob("fig*.png"))
    assert len(pngs) == 2 * 10 + 1  # + the advantage histograms, from the Hopper PPO runs only
    for png in pngs:
        image = matplotlib.image.imread(png)
        assert image.ndim == 3 and image.std() > 0
    assert json.loads((tmp_path / "summary.json").read_text())["Hopper-v5 a2c"]["runs"] == 2
    assert str(pngs[0]) in capsys.readouterr().out
    plot_main(["paper", *map(str, run_dirs), "--out", str(tmp_path / "all"), "--family", "mujoco", "--dpi", "30"])
    assert len(list((tmp_path / "all").glob("fig*_mujoco.png"))) == 9  # without random returns: no Fig. 3, Fig. 5


def test_random_returns_command(tmp_path):
    out = tmp_path / "random.json"
    plot_main(["random-returns", "--envs", "InvertedPendulum-v5", "--episodes", "2", "--out", str(out)])
    value = json.loads(out.read_text())["InvertedPendulum-v5"]
    assert 1 <= value < 100  # a random pendulum falls within a few steps


def test_paper_command_reports_a_directory_without_a_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        plot_main(["paper", str(tmp_path), "--out", str(tmp_path / "figs")])
    assert exc.value.code == 2 and "holds no run" in capsys.readouterr().err


def test_advantage_histograms_need_recorded_advantages(run_dirs):
    runs = records.load_runs(run_dirs)
    with pytest.raises(ValueError, match="--probe"):
        figures.advantage_histograms([run for run in runs if run.env != "Hopper-v5"])
    fig = figures.advantage_histograms(runs)
    assert len(fig.get_axes()) == 4 and fig.get_axes()[0].get_xlabel() == "log|Â|"


def test_training_with_probe_records_the_batch_advantages(tmp_path):
    from robustgrad.ppo.train import train

    args = preset("ppo", env="InvertedPendulum-v5", total_steps=512, steps_per_iteration=256, num_minibatches=4,
                  probe=True, probe_every=1, run_dir=str(tmp_path / "run"))
    records = rundir.read_jsonl(train(args) / rundir.ADVANTAGES)
    assert [r["iteration"] for r in records] == [1, 2]
    adv = np.asarray(records[0]["advantages"])
    assert adv.shape == (256,) and abs(adv.mean()) < 1e-3 and abs(adv.std() - 1) < 1e-2


def test_fig3_is_drawn_only_with_an_ablation_run(run_dirs, tmp_path):
    runs = records.load_runs(run_dirs)
    plain = [run for run in runs if run.group in ("ppo", "ppo-noclip", "robust-ppo-noclip")]
    names = {path.name for path in figures.write_figures(plain, tmp_path / "plain", RANDOM, dpi=30, family="mujoco")}
    assert "fig5_rewards_mujoco.png" in names and "fig3_ablations_mujoco.png" not in names  # its panels: empty
    for ablation in ("ppo-advclip", "ppo-noclip (20 epochs)"):
        mine = plain + [run for run in runs if run.group == ablation]
        out = tmp_path / ablation.replace(" ", "_")
        names = {path.name for path in figures.write_figures(mine, out, RANDOM, dpi=30, family="mujoco")}
        assert "fig3_ablations_mujoco.png" in names


def test_paper_figures_of_a_run_shorter_than_the_kl_window(tmp_path):
    short = fake_run(tmp_path / "runs", "Hopper-v5", "ppo-noclip", 1, iterations=figures.KL_SMOOTH - 4)
    plot_main(["paper", str(short), "--out", str(tmp_path / "figs"), "--dpi", "30"])
    assert (tmp_path / "figs" / "fig_kl_Hopper-v5.png").exists()
    records = [{"_run": 0, "it": i, "v": float(i)} for i in range(1, 4)] + [{"_run": 1, "it": 1, "v": 9.0}]
    xs, mean, _ = stats.mean_curve(records, "it", "v", smooth=10)  # 3 x's under a window of 10: their mean
    assert xs.tolist() == [3] and mean.tolist() == [pytest.approx((2.0 + 9.0) / 2)]
