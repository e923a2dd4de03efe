"""The tables and the figure of RESULTS.md's "Which aggregator tames PPO-NoClip" against hand computations, on
synthetic runs of both families with every kind of row (constant and annealed lr, a task a group lacks, a run
without an action std)."""

import json
import warnings

import matplotlib
import numpy as np
import pytest
import scipy.stats

from robustgrad.experiments import records, tables, tamed
from synthetic import fake_run
from test_report import RANDOM, few_reps  # noqa: F401  (few_reps: 200 bootstrap replications here too)

TASKS = ("Hopper-v5", "Walker2d-v5", "dm_control/cheetah-run-v0")
RANDOMS = {**RANDOM, "Walker2d-v5": 10.0}
ITERATIONS = 100
MEDIAN = "robust-ppo-noclip [coordinate-median]"
ANNEALED = {"anneal_lr": True}
BASE = {"ppo": 700, "ppo-noclip": 300, "robust-ppo-noclip": 600, MEDIAN: 500, "robust-ppo-noclip (annealed lr)": 550,
        "ppo-noclip (annealed lr)": 400, "ppo (annealed lr)": 650}
SPECS = ([(env, algo, seed, {}) for env in TASKS
          for algo, seeds in (("ppo", (1, 2)), ("ppo-noclip", (1, 2, 3)), ("robust-ppo-noclip", (1, 2)))
          for seed in seeds]
         + [("Hopper-v5", "robust-ppo-noclip", seed, {"aggregator": "coordinate-median"}) for seed in (1, 2)]
         + [(env, "robust-ppo-noclip", seed, ANNEALED) for env in TASKS for seed in (1, 2)]
         + [(TASKS[1], "robust-ppo-noclip", 3, ANNEALED)]  # a task with a run more: every run counts
         + [(TASKS[2], algo, seed, ANNEALED) for algo, seeds in (("ppo", (1, 2)), ("ppo-noclip", (1, 2)),
                                                                  ("robust-ppo-noclip", (3,))) for seed in seeds])
FIRST = {"MuJoCo": ["ppo-noclip", "robust-ppo-noclip", MEDIAN, "ppo", "robust-ppo-noclip (annealed lr)"],
         "dm-control": ["ppo-noclip", "robust-ppo-noclip", "ppo", "ppo-noclip (annealed lr)",
                        "robust-ppo-noclip (annealed lr)", "ppo (annealed lr)"]}
FAMILY_TASKS = {"MuJoCo": TASKS[:2], "dm-control": TASKS[2:]}
WINDOWS = ["iterations 1–16", "iterations 17–64", "iterations 65–192", "iterations 193–488"]


def final_return(env, group, seed):
    return (1 + TASKS.index(env)) * (BASE[group] + 150 * seed)


def kl(env, group, seed, i):
    return 1e-3 * (1 + list(BASE).index(group)) * (1 + TASKS.index(env)) * seed * (1 + i / 20) ** 2


def std(env, group, seed, i):
    return 0.9 / (1 + 0.1 * seed) * np.exp(-i / (50 + 10 * list(BASE).index(group)))


def has_std(env, group, seed):
    return not (group == MEDIAN and seed == 2)


def seeds(env, group):
    return sorted(seed for e, algo, seed, over in SPECS if e == env and group_of(algo, over) == group)


def group_of(algo, overrides):
    if "aggregator" in overrides:
        return MEDIAN
    return f"{algo} (annealed lr)" if overrides else algo


def logged(value, env, group, seed, first=1, last=ITERATIONS):  # the logged values in a window: none at iteration 5
    return np.array([value(env, group, seed, i) for i in range(first, min(last, ITERATIONS) + 1) if i != 5])


def rows_of(table, key=2):
    return {tuple(c.strip() for c in line.split("|")[1:key + 1]): [c.strip() for c in line.split("|")[key + 1:-1]]
            for line in table.splitlines()[2:]}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("tamed")
    paths = [fake_run(root / str(k), env, algo, seed, iterations=ITERATIONS, **over)
             for k, (env, algo, seed, over) in enumerate(SPECS)]
    runs = records.load_records([records.export_run(path, root / "store" / f"{k}.json.gz")
                                 for k, path in enumerate(paths)])
    for run in runs:
        group, seed = run.group, run.config["seed"]
        for m in run.metrics:
            i = m["iteration"]
            m["episodic_return"] = float(final_return(run.env, group, seed))
            m["approx_kl"] = None if i == 5 else kl(run.env, group, seed, i)
            if has_std(run.env, group, seed) and i != 5:
                m["policy/action_std"] = std(run.env, group, seed, i)
    assert sorted({run.group for run in runs}) == sorted(BASE)
    return tables.Runs(runs, RANDOMS)


def score(env, group, seed):
    ppo = np.mean([final_return(env, "ppo", s) for s in (1, 2)])
    return (final_return(env, group, seed) - RANDOMS[env]) / (ppo - RANDOMS[env])


def matrix(family, group):  # per task, every run's score (the counts may differ)
    columns = [[score(env, group, seed) for seed in seeds(env, group)] for env in FAMILY_TASKS[family]]
    return columns if min(len(column) for column in columns) else None


def counts(columns):  # the table's "(runs×tasks)", or "(a+b)" when the counts differ
    sizes = [len(column) for column in columns]
    return f"({sizes[0]}×{len(sizes)})" if len(set(sizes)) == 1 else f"({'+'.join(map(str, sizes))})"


def better(x, y):  # P(X > Y) + P(X = Y) / 2 over the pairs of each task, averaged over the tasks
    return np.mean([np.mean([(a > b) + 0.5 * (a == b) for a in xs for b in ys]) for xs, ys in zip(x, y)])


def value(cell):
    return float(cell.split()[0])


def test_the_tamed_table_gives_each_aggregators_iqm_improvements_action_std_and_kl_by_hand(data):
    table = tamed.table_tamed(data)
    assert table.splitlines()[0] == ("| family | aggregator | IQM [CI] | P(> PPO-NoClip) | P(> PPO) | final action std "
                                     "| median KL per iteration |")
    rows = rows_of(table)
    assert list(rows) == [(name, group) for name, groups in FIRST.items() for group in groups]
    for (name, group), (iqm, over_noclip, over_ppo, final_std, median_kl) in rows.items():
        scores = matrix(name, group)
        if scores is None:
            assert iqm == over_noclip == over_ppo == "n/a"
        else:
            assert value(iqm) == pytest.approx(scipy.stats.trim_mean(np.concatenate(scores), 0.25), abs=5e-3)
            assert iqm.endswith(f"] {counts(scores)}")
            schedule = " (annealed lr)" if group.endswith("(annealed lr)") else ""
            for cell, reference in ((over_noclip, f"ppo-noclip{schedule}"), (over_ppo, f"ppo{schedule}")):
                other = matrix(name, reference)
                if other is None or reference == group:
                    assert cell == "n/a"
                else:
                    assert value(cell) == pytest.approx(better(scores, other), abs=5e-3) and cell.endswith("]")
        runs = [(env, seed) for env in FAMILY_TASKS[name] for seed in seeds(env, group)]
        stds = [logged(std, env, group, seed)[-10:].mean() for env, seed in runs if has_std(env, group, seed)]
        assert value(final_std) == pytest.approx(np.mean(stds), abs=5e-3) and final_std.endswith(f"({len(stds)})")
        kls = [np.median(logged(kl, env, group, seed)) for env, seed in runs]
        assert value(median_kl) == pytest.approx(np.mean(kls), abs=5e-4) and median_kl.endswith(f"({len(kls)})")
        assert len(median_kl.split()[0].split(".")[1]) == 3
    assert value(rows[("MuJoCo", "robust-ppo-noclip")][1]) == pytest.approx(5.5 / 6, abs=5e-3)  # 750 ties 750


def test_the_tamed_returns_table_gives_each_tasks_final_return_per_aggregator_in_the_section_order(data):
    table = tamed.table_tamed_returns(data)
    groups = ["ppo-noclip", "robust-ppo-noclip", MEDIAN, "ppo", "ppo-noclip (annealed lr)",
              "robust-ppo-noclip (annealed lr)", "ppo (annealed lr)"]
    assert table.splitlines()[0] == "| " + " | ".join(["task", *groups]) + " |"
    rows = rows_of(table, key=1)
    assert list(rows) == [(env,) for env in TASKS]
    for (env,), cells in rows.items():
        assert len(cells) == len(groups)
        for cell, group in zip(cells, groups):
            returns = [final_return(env, group, seed) for seed in seeds(env, group)]
            if not returns:
                assert cell == "n/a"
            else:
                assert cell.split()[0] == f"{np.mean(returns):.0f}" and cell.endswith(f"({len(returns)})")


def test_the_kl_table_gives_every_familys_windows_in_the_section_order(data):
    table = tamed.table_tamed_kl(data)
    assert table.splitlines()[0] == "| " + " | ".join(["family", "aggregator", *WINDOWS]) + " |"
    rows = rows_of(table)
    assert list(rows) == [(name, group) for name, groups in FIRST.items() for group in groups]
    for (name, group), cells in rows.items():
        runs = [(env, seed) for env in FAMILY_TASKS[name] for seed in seeds(env, group)]
        for cell, (first, last) in zip(cells[:3], tamed.KL_WINDOWS):
            medians = [np.median(logged(kl, env, group, seed, first, last)) for env, seed in runs]
            assert value(cell) == pytest.approx(np.mean(medians), abs=5e-4) and cell.endswith(f"({len(runs)})")
            assert len(cell.split()[0].split(".")[1]) == 3
        assert cells[3] == "n/a"


def split_by_hand(pairs, first, last):
    ratios, sigmas = [], []
    for (env, group, seed), (twin_env, twin, twin_seed) in pairs:
        ratios.append(np.median(logged(kl, env, group, seed, first, last))
                      / np.median(logged(kl, twin_env, twin, twin_seed, first, last)))
        sigmas.append((np.median(logged(std, twin_env, twin, twin_seed, first, last))
                       / np.median(logged(std, env, group, seed, first, last))) ** 2)
    ratio, sigma = np.exp(np.mean(np.log(ratios))), np.exp(np.mean(np.log(sigmas)))
    return f"{ratio:.2f}× = {sigma:.2f} · {ratio / sigma:.2f} ({len(pairs)})"


def test_the_kl_split_table_pairs_each_run_with_the_noclip_run_of_its_task_seed_and_lr_schedule(data):
    table = tamed.table_tamed_kl_split(data)
    assert table.splitlines()[0] == "| " + " | ".join(["family", "aggregator", *WINDOWS]) + " |"
    rows = rows_of(table)
    assert list(rows) == [(name, group) for name, groups in FIRST.items() for group in groups
                          if group not in ("ppo-noclip", "ppo-noclip (annealed lr)")]
    for (name, group), cells in rows.items():
        twin = "ppo-noclip (annealed lr)" if group.endswith("(annealed lr)") else "ppo-noclip"
        pairs = [((env, group, seed), (env, twin, seed)) for env in FAMILY_TASKS[name] for seed in seeds(env, group)
                 if seed in seeds(env, twin) and has_std(env, group, seed)]
        assert cells == [split_by_hand(pairs, first, last) if pairs and first <= ITERATIONS else "n/a"
                         for first, last in tamed.KL_WINDOWS]
    assert rows[("MuJoCo", "robust-ppo-noclip (annealed lr)")] == ["n/a"] * 4  # no annealed PPO-NoClip there
    assert rows[("dm-control", "robust-ppo-noclip (annealed lr)")][0].endswith("(2)")  # seed 3 has no twin
    assert rows[("MuJoCo", MEDIAN)][0].endswith("(1)")  # seed 2 logged no action std


def test_the_kl_split_leaves_out_a_pair_with_a_zero_or_negative_kl_and_warns_of_nothing(tmp_path):
    paths = [fake_run(tmp_path / algo, "Hopper-v5", algo, seed, iterations=20)
             for algo in ("ppo-noclip", "robust-ppo-noclip") for seed in (1, 2, 3)]
    runs = records.load_records([records.export_run(path, tmp_path / "store" / f"{k}.json.gz")
                                 for k, path in enumerate(paths)])

    def kl_of(algo, seed, i):
        if algo == "robust-ppo-noclip" and (seed, i <= 16) in ((1, True), (2, False)):
            return 0.0 if seed == 1 else -1e-3  # seed 1: zero KL in iterations 1-16, seed 2: negative in 17-20
        return 1e-2 * seed * i if algo == "ppo-noclip" else 2e-2 * i

    for run in runs:
        for m in run.metrics:
            m["approx_kl"] = kl_of(run.config["algo"], run.config["seed"], m["iteration"])
            m["policy/action_std"] = 0.5 if run.config["algo"] == "ppo-noclip" else 0.25
    data = tables.Runs(runs, RANDOM)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cells = rows_of(tamed.table_tamed_kl_split(data))[("MuJoCo", "robust-ppo-noclip")]

    def cell(seeds, first, last):
        window = np.arange(first, last + 1)
        ratio = np.exp(np.mean([np.log(np.median(2e-2 * window) / np.median(1e-2 * s * window)) for s in seeds]))
        return f"{ratio:.2f}× = 4.00 · {ratio / 4:.2f} ({len(seeds)})"

    assert cells == [cell((2, 3), 1, 16), cell((1, 3), 17, 20), "n/a", "n/a"]


MECHANISM_ROWS = [
    {"env": env, "seed": seed, "iteration": it, "minibatch": k, "skew/log_std": skew + k, "skew/net": 2.0 + skew * k,
     "gap/trimmed-mean/log_std": it / 100 - k, "gap/trimmed-mean/net": 0.1 * k,
     "gap/gmom/log_std": gap + k, "gap/gmom/net": 0.5 + k * it / 1000,
     "gap/clipped-mean c=1/log_std": -gap * k, "gap/clipped-mean c=1/net": 1.0 + k,
     "gap/coordinate-median/log_std": skew - k, "gap/coordinate-median/net": 0.3 * k * k}
    for env, seed, snapshots in (("Hopper-v5", 1, (481, 1, 241)), ("Walker2d-v5", 2, (10, 20, 30, 40)))
    for it, gap, skew in zip(snapshots, (-3.0, 1.0, 2.0, 5.0), (0.5, -1.0, 1.5, 3.0)) for k in range(3)]
"""Two runs' snapshots (out of order; Walker2d's fourth is 'last' too), three minibatches each."""
ESTIMATORS = ["gmom", "clipped-mean c=1", "coordinate-median", "trimmed-mean"]


def quartiles(values):
    low, mid, high = np.percentile(values, [25, 50, 75])
    return f"{mid:+.2f} [{low:+.2f}, {high:+.2f}]"


def stage(row):
    snapshots = {("Hopper-v5", 1): [1, 241, 481], ("Walker2d-v5", 2): [10, 20, 30, 40]}[(row["env"], row["seed"])]
    return ("first", "middle", "last", "last")[snapshots.index(row["iteration"])]


def test_the_mechanism_table_gives_the_skewness_row_and_every_estimators_row_by_stage_by_hand():
    table = tamed.table_tamed_mechanism(tables.Runs([], {}, {tamed.MECHANISM: MECHANISM_ROWS}))
    assert table.splitlines()[0] == ("| estimator | log-std, first | log-std, middle | log-std, last | log-std, all "
                                     "| P(log-std gap < 0) | log-std, abs. gap | network, abs. gap |")
    rows = rows_of(table, key=1)
    assert list(rows) == [("skewness of the per-sample updates",), ("abs. skewness of the per-sample updates",),
                          *((name,) for name in ESTIMATORS)]
    rows_by_stage = [[r for r in MECHANISM_ROWS if stage(r) == s] for s in ("first", "middle", "last")]
    assert [len(rs) for rs in rows_by_stage] == [6, 6, 9]
    network_skew = quartiles([r["skew/net"] for r in MECHANISM_ROWS])
    assert rows[("skewness of the per-sample updates",)] == [
        *(quartiles([r["skew/log_std"] for r in rs]) for rs in rows_by_stage),
        quartiles([r["skew/log_std"] for r in MECHANISM_ROWS]), "", "", network_skew]
    assert rows[("abs. skewness of the per-sample updates",)] == [  # like the network's: the size, not the sign
        *(quartiles([abs(r["skew/log_std"]) for r in rs]) for rs in rows_by_stage),
        quartiles([abs(r["skew/log_std"]) for r in MECHANISM_ROWS]), "", "", network_skew]
    for name in ESTIMATORS:
        gaps = np.array([r[f"gap/{name}/log_std"] for r in MECHANISM_ROWS])
        assert rows[(name,)] == [*(quartiles([r[f"gap/{name}/log_std"] for r in rs]) for rs in rows_by_stage),
                                 quartiles(gaps), f"{np.sum(gaps < 0) / len(gaps):.2f}", quartiles(abs(gaps)),
                                 quartiles([r[f"gap/{name}/net"] for r in MECHANISM_ROWS])]


def test_the_mechanism_table_says_so_when_the_store_has_no_mechanism_file():
    assert tamed.table_tamed_mechanism(tables.Runs([], {})) == (
        "| estimator | log-std gap (SE) |\n|---|---|\n| n/a | no tamed/mechanism.json in the store |")


def test_the_mechanism_table_gives_n_a_for_a_stage_that_no_run_reached():
    rows = [{**row, "iteration": 7} for row in MECHANISM_ROWS if row["env"] == "Hopper-v5" and row["iteration"] == 1]
    table = rows_of(tamed.table_tamed_mechanism(tables.Runs([], {}, {tamed.MECHANISM: rows})), key=1)
    skew, gmom = table[("skewness of the per-sample updates",)], table[("gmom",)]
    assert skew[:4] == ["+0.00 [-0.50, +0.50]", "n/a", "n/a", "+0.00 [-0.50, +0.50]"]  # skewness -1, 0, 1
    assert gmom[:4] == ["+2.00 [+1.50, +2.50]", "n/a", "n/a", "+2.00 [+1.50, +2.50]"]  # gaps 1, 2, 3


def test_the_mechanism_rows_are_read_from_the_stores_tamed_folder_and_none_without_it(tmp_path):
    assert tables.load_rows(tmp_path, tamed.MECHANISM) == []
    (tmp_path / "tamed").mkdir()
    (tmp_path / "tamed" / "mechanism.json").write_text(json.dumps({"format": 1, "rows": MECHANISM_ROWS[:2]}))
    assert tables.load_rows(str(tmp_path), tamed.MECHANISM) == MECHANISM_ROWS[:2]


def test_the_mechanism_figure_draws_each_estimators_quartiles_of_both_gaps_beside_a_zero_line():
    fig = tamed.mechanism_figure(MECHANISM_ROWS)
    axes = fig.get_axes()
    assert len(axes) == 2 and tuple(fig.get_size_inches()) == pytest.approx((11, 3.8))
    assert fig.get_suptitle() == "21 minibatches of 64 at PPO-NoClip's first, middle and last snapshots"
    assert [ax.get_title() for ax in axes] == ["log-std: estimator − mean (SE), < 0 lowers σ",
                                               "network weights: median |estimator − mean| (SE)"]
    for ax, part in zip(axes, ("log_std", "net")):
        assert ax.title.get_fontsize() == matplotlib.rcParams["font.size"]  # "medium", not the default "large"
        labels = ax.get_xticklabels()
        assert [label.get_text() for label in labels] == ESTIMATORS and list(ax.get_xticks()) == [1, 2, 3, 4]
        assert {label.get_rotation() for label in labels} == {20}
        assert {label.get_fontsize() for label in labels} == {ax.title.get_fontsize() * 0.833}  # "small"
        *boxes, zero = ax.lines
        assert len(boxes) == 6 * len(ESTIMATORS)  # box, 2 whiskers, 2 caps, median: no fliers
        for k, name in enumerate(ESTIMATORS):
            low, mid, high = np.percentile([r[f"gap/{name}/{part}"] for r in MECHANISM_ROWS], [25, 50, 75])
            box, median = boxes[6 * k], boxes[6 * k + 5]
            assert sorted(set(box.get_ydata())) == pytest.approx([low, high]) and list(median.get_ydata()) == [mid] * 2
            assert np.mean(box.get_xdata()) == pytest.approx(k + 1, abs=0.1)
        assert list(zero.get_ydata()) == [0.0, 0.0] and zero.get_color() == "black"
        assert zero.get_linewidth() == 0.8 and zero.get_linestyle() == ":"
    assert axes[0].get_position().x1 < axes[1].get_position().x0  # side by side
    assert axes[0].get_position().x0 < matplotlib.rcParams["figure.subplot.left"]  # tight layout: narrower margins


def test_the_replay_table_gives_each_snapshots_ratios_robust_state_over_noclip_state_by_hand():
    def row(run, iteration, scale):
        return {"run": run, "iteration": iteration, "logged_kl": 0.01, "action_std": 0.8 / scale,
                "kl/mean": 0.02 * scale ** 2, "mean_step/mean": 0.5 * scale, "param_step/mean": 0.25,
                "kl/gmom": 0.01 * scale, "jacobian": 100.0 * scale}
    rows_in = [row(f"Hopper-v5__{algo}__s1", it, 2.0 if algo.startswith("robust") and it == 9 else 1.0)
               for algo in ("ppo-noclip", "robust-ppo-noclip") for it in (1, 9)]
    rows_in.append(row("Walker2d-v5__ppo-noclip__s1", 1, 1.0))  # no robust twin: no row
    table = tamed.table_tamed_replay(tables.Runs([], {}, {tamed.REPLAYS: rows_in}))
    rows = rows_of(table)
    assert list(rows) == [("Hopper-v5", "1"), ("Hopper-v5", "9")]
    assert rows[("Hopper-v5", "1")] == ["1.00"] * 6 + ["0.50", "2.00"]
    # at iteration 9 the robust state's σ is half PPO-NoClip's and its steps twice: KL 4×, σ's part 4, step 2
    assert rows[("Hopper-v5", "9")] == ["4.00", "4.00", "2.00", "1.00", "2.00", "2.00", "0.25", "2.00"]
    assert tamed.table_tamed_replay(tables.Runs([], {})).endswith(f"| n/a | no {tamed.REPLAYS} in the store |")
