"""RESULTS.md rebuilt from a synthetic results store: figures per family, tables in their blocks, prose kept."""

import json

import matplotlib.image
import numpy as np
import pytest

from robustgrad.experiments import claims, records, results, stats, tables
from robustgrad.experiments.cli import plot_main
from synthetic import ITERATIONS, fake_run

pytest.importorskip("rliable")

ENVS = ("Hopper-v5", "dm_control/cheetah-run-v0")
RANDOM = {"Hopper-v5": 20.0, "dm_control/cheetah-run-v0": 5.0}
RESULTS = """# Results

Some prose that stays.

<!-- begin final-returns -->
old table
<!-- end final-returns -->

More prose.

<!-- begin c7 -->
<!-- end c7 -->
"""


@pytest.fixture(scope="module", autouse=True)
def few_reps():
    """200 bootstrap replications: the tables' numbers, not their intervals' precision, are under test."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(stats, "REPS", 200)
        yield


@pytest.fixture(scope="module")
def results_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    for env in ENVS:
        for algo in ("ppo", "ppo-noclip", "robust-ppo-noclip", "a2c"):
            for seed in (1, 2):
                run = fake_run(root / "runs", env, algo, seed, stages=True)
                records.export_run(run, records.record_path(root / "store" / "main", f"{run.name}"))
    for algo in ("ppo-noclip", "robust-ppo-noclip"):
        run = fake_run(root / "runs", "Hopper-v5", algo, 1, stages=True, anneal_lr=True)
        records.export_run(run, records.record_path(root / "store" / "anneal", run.name))
    (root / "store" / "random_returns.json").write_text(json.dumps(RANDOM))
    return root / "store"


def test_the_results_command_rebuilds_figures_and_tables_from_the_store(results_store, tmp_path, capsys):
    results_md = tmp_path / "RESULTS.md"
    results_md.write_text(RESULTS)
    plot_main(["results", str(results_store), "--out", str(tmp_path / "docs"), "--results", str(results_md),
               "--dpi", "40"])
    pngs = sorted((tmp_path / "docs").glob("*.png"))
    names = {png.name for png in pngs}
    assert {"fig1_onpolicy_mujoco.png", "fig2_offpolicy_dm_control.png", "fig5_rewards_mujoco.png",
            "fig_advantage_hist_mujoco.png", "fig_kl_annealed_lr.png"} <= names
    for png in pngs:
        assert matplotlib.image.imread(png).std() > 0
    text = results_md.read_text()
    assert "Some prose that stays." in text and "More prose." in text and "old table" not in text
    assert "| Hopper-v5 |" in text and "robust-ppo-noclip (annealed lr)" in text
    assert str(results_md) in capsys.readouterr().out


def test_final_returns_and_compute_follow_the_records(results_store):
    runs = results.load_store(results_store)
    assert len(runs) == 2 * 4 * 2 + 2
    generated = results.tables(runs, RANDOM)
    # synthetic PPO returns are 200·i + N(0, 1): the last 10 of 12 iterations average 200 · 7.5 = 1500
    row = next(line for line in generated["final-returns"].splitlines() if line.startswith("| Hopper-v5 |"))
    ppo_cell = row.split("|")[2]
    assert float(ppo_cell.split()[0]) == pytest.approx(1500, abs=2) and ppo_cell.strip().endswith("(2)")
    # every synthetic iteration took 2 s: 18 runs × 12 iterations × 2 s
    assert f"**{18 * ITERATIONS * 2 / 3600:.1f}**" in generated["compute"]
    # the plain mean's runs (their configs hold explicit_update, as runs made since that path do) apart from the
    # robust ones; a 2048-step iteration of 2 s costs 2 / 60 / 0.002048 = 16 core-minutes per 1M steps
    compute_rows = {line.split("|")[2].strip(): line.split("|")[3:] for line in generated["compute"].splitlines()
                    if line.startswith("| main |")}
    assert compute_rows["ppo"][0].strip() == "written out" and compute_rows["robust-ppo-noclip"][0].strip() == "autograd"
    assert compute_rows["ppo"][3].strip() == f"{2 / 60 / 2048e-6:.0f}"
    assert "P(robust-ppo-noclip > ppo)" in generated["improvement"]
    stages = next(line for line in generated["stages"].splitlines() if "Hopper-v5 | ppo-noclip |" in line)
    assert "s1: 10 / 10" in stages  # half and max share iteration 10 in the synthetic records
    c4 = next(line for line in generated["c4"].splitlines() if "| Hopper-v5 | half |" in line)
    first, last = c4.split("|")[3].split("→")  # ratio κ rises with the step in the synthetic records
    assert float(last) > float(first)


def test_normalised_iqm_uses_each_tasks_ppo_reference(results_store):
    data = tables.Runs(results.load_store(results_store), RANDOM)
    scores = data.matrix("mujoco", "ppo")
    assert list(scores) == ["Hopper-v5"] and scores["Hopper-v5"].shape == (2,)
    # PPO's best seed-averaged iteration is its reference: final scores below 1, near (1500 - 20)/(2400 - 20)
    matrix = scores["Hopper-v5"]
    assert np.all(matrix < 1) and matrix.mean() == pytest.approx((1500 - 20) / (2400 - 20), abs=0.01)
    assert data.matrix("mujoco", "no-such-algo") is None


def test_an_unknown_block_is_refused(results_store, tmp_path):
    results_md = tmp_path / "RESULTS.md"
    results_md.write_text("<!-- begin nonsense -->\n<!-- end nonsense -->\n")
    with pytest.raises(ValueError, match="nonsense"):
        results.update_results(results_md, {"c1": "x"})
    with pytest.raises(ValueError, match="no results record"):
        results.build(tmp_path / "empty", tmp_path / "out")


def test_the_claims_table_gives_each_quantity_as_a_family_mean(results_store, monkeypatch):
    monkeypatch.setattr(claims, "WINDOW", 2)  # the synthetic runs probe iterations 1, 4, 7, 10
    rows = {(cells[1], cells[2]): cells[3:5] for cells in (
        [c.strip() for c in line.split("|")[1:-1]]
        for line in results.tables(results.load_store(results_store), RANDOM)["claims"].splitlines()[2:])}
    # Â's κ = 1.4 + 0.03 i: iterations 7, 10 minus 1, 4 is 0.18 in every run, on both families' single task
    assert rows[("Â κ^¼, late − early", "ppo")] == ["+0.18 [+0.18, +0.18] (2×1)"] * 2
    # negative advantages 1.6, positive 1.2: +0.40; off-policy ratio κ = 1.3 + 0.004 step over 64 steps: the last
    # 32 steps' mean minus the first 32's is 0.004 · 32 = 0.128 at each stage; actor/ρ is constant
    assert rows[("Â κ^¼, Â<0 − Â>0 (late)", "a2c")][0] == "+0.40 [+0.40, +0.40] (2×1)"
    assert rows[("ratios κ^¼, last − first epoch", "ppo-noclip")][0] == "+0.13 [+0.13, +0.13] (2×1)"
    assert rows[("actor/ρ κ^¼, last − first epoch", "ppo-noclip")][0] == "+0.00 [+0.00, +0.00] (2×1)"
    data = tables.Runs(results.load_store(results_store), RANDOM)
    change = claims._onpolicy_change("actor", "kurtosis")
    by_hand = [change(run) for run in sorted(data.of("Hopper-v5", "ppo"), key=lambda run: run.config["seed"])]
    assert data.values("mujoco", "ppo", change)["Hopper-v5"].tolist() == by_hand
    assert all(abs(v - 0.12) < 0.011 for v in by_hand)  # κ = 1.3 + 0.02 i + 0.01 · U(0, 1)


def test_the_c6_table_gives_each_runs_median_kl_and_final_std(results_store):
    data = tables.Runs(results.load_store(results_store), RANDOM)
    rows = {tuple(c.strip() for c in line.split("|")[1:3]): [c.strip() for c in line.split("|")[3:5]]
            for line in claims.table_c6(data).splitlines()[2:]}
    runs = data.of("Hopper-v5", "ppo-noclip")
    by_hand = np.mean([np.median([m["approx_kl"] for m in run.metrics]) for run in runs])
    std_cell, kl_cell = rows[("Hopper-v5", "ppo-noclip")]
    assert float(kl_cell.split()[0]) == pytest.approx(by_hand, abs=5e-4) and kl_cell.endswith("(2)")
    assert std_cell == "n/a"  # the synthetic records carry no action std


def test_the_c7_table_sets_annealed_runs_beside_constant_ones(results_store):
    data = tables.Runs(results.load_store(results_store), RANDOM)
    rows = {tuple(c.strip() for c in line.split("|")[1:3]): [c.strip() for c in line.split("|")[3:-1]]
            for line in claims.table_c7(data).splitlines()[2:]}
    assert {env for env, _ in rows} == {"Hopper-v5"}  # only the task with annealed runs
    assert [algo for _, algo in rows] == ["ppo", "ppo-noclip", "ppo-noclip (annealed lr)", "robust-ppo-noclip",
                                          "robust-ppo-noclip (annealed lr)"]
    mean, halves, peak, where, std, final = rows[("Hopper-v5", "ppo-noclip")]
    kls = [np.array([m["approx_kl"] for m in run.metrics]) for run in data.of("Hopper-v5", "ppo-noclip")]
    assert float(mean.split()[0]) == pytest.approx(np.mean([kl.mean() for kl in kls]), abs=5e-4)
    first, second = (float(v) for v in halves.split("/"))
    assert first == pytest.approx(np.mean([np.median(kl[:ITERATIONS // 2]) for kl in kls]), abs=5e-4)
    assert second == pytest.approx(np.mean([np.median(kl[ITERATIONS // 2:]) for kl in kls]), abs=5e-4)
    assert float(peak) == pytest.approx(max(kl.max() for kl in kls), abs=5e-3)
    assert std == "n/a" and final.endswith("(2)")
    assert rows[("Hopper-v5", "ppo-noclip (annealed lr)")][-1].endswith("(1)")


def test_the_aggregator_section_separates_each_estimator_and_leaves_the_paper_tables_alone(tmp_path, results_store):
    from robustgrad.experiments import tamed

    extra = []
    for env in ENVS:
        for seed in (1, 2):
            path = fake_run(tmp_path / "runs", env, "robust-ppo-noclip", seed, aggregator="coordinate-median")
            extra.append(records.export_run(path, tmp_path / "tamed" / f"{path.name}.json.gz"))
    base = results.load_store(results_store)
    runs = base + records.load_records(extra)
    data = tables.Runs(runs, RANDOM)
    assert {run.group for run in records.load_records(extra)} == {"robust-ppo-noclip [coordinate-median]"}
    rows = {tuple(c.strip() for c in line.split("|")[1:3]): [c.strip() for c in line.split("|")[3:-1]]
            for line in tamed.table_tamed(data).splitlines()[2:]}
    cells = rows[("MuJoCo", "robust-ppo-noclip [coordinate-median]")]
    assert cells[0].endswith("(2×1)") and cells[1] != "n/a" and cells[2] != "n/a"
    matrix = data.matrix("mujoco", "robust-ppo-noclip [coordinate-median]")
    assert float(cells[0].split()[0]) == pytest.approx(stats.iqm(matrix, reps=50).value, abs=0.006)
    # the paper's own tables ignore the new runs: the robust-ppo-noclip column is the preset's
    assert results.tables(runs, RANDOM)["final-returns"] == results.tables(base, RANDOM)["final-returns"]


def test_the_c5_table_gives_all_steps_and_the_last_epoch_by_hand(tmp_path):
    # 6 minibatches: each phase's last epoch is steps 54-63 of the synthetic 64
    path = fake_run(tmp_path / "runs", "Hopper-v5", "ppo-noclip", 1, stages=True, num_minibatches=6)
    [run] = records.load_records([records.export_run(path, tmp_path / "store" / "run.json.gz")])
    data = tables.Runs([run], RANDOM)
    [row] = [line for line in claims.table_c5(data).splitlines()[2:]]
    cells = [c.strip() for c in row.split("|")[2:-1]]
    off = [r for r in run.tails if r.get("phase") == "off-policy"]
    expected = []
    for first in (0, 54):
        for network, clip in (("actor", "ratio-clip"), ("critic", "value-clip")):
            means = [np.mean([r["kurtosis"] for r in off if r["network"] == network and r["variant"] == variant
                              and r["step"] >= first]) for variant in ("update", clip, f"{clip}+grad-clip")]
            expected.append(" / ".join(f"{m:.2f}" for m in means))
    assert cells == expected
    assert cells[0] != cells[2]  # κ^¼ grows with the step in the synthetic records: the last epoch differs
    gap = dict((quantity, value) for _, quantity, _, value in claims.CLAIMS if "last epoch" in quantity)
    by_hand = (np.mean([r["kurtosis"] for r in off if r["network"] == "actor" and r["step"] >= 54
                        and r["variant"] == "ratio-clip+grad-clip"])
               - np.mean([r["kurtosis"] for r in off if r["network"] == "actor" and r["step"] >= 54
                          and r["variant"] == "update"]))
    assert gap["actor κ^¼, ratio-clip + grad-clip − none, last epoch"](run) == pytest.approx(by_hand)


def test_a_task_of_three_runs_or_fewer_shows_their_range_not_a_ci():
    assert tables.spread([1.0, 4.0]) == "2.50 [1.00…4.00]"
    assert tables.spread([1.0, 2.0, 6.0], 0) == "3 [1…6]"
    assert tables.spread([7.25]) == "7.25"
    four = [1.0, 2.0, 3.0, 6.0]
    assert tables.spread(four) == tables.fmt(stats.task_mean(four)) == "3.00 [1.50, 5.00]"
    # why: a 95 % percentile bootstrap of the mean of 2 or 3 runs is exactly their range
    for few in ([1.0, 4.0], [1.0, 2.0, 6.0]):
        estimate = stats.task_mean(few)
        assert (estimate.low, estimate.high) == (min(few), max(few))
