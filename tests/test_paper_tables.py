"""The tables of RESULTS.md's "Which Robust-PPO-NoClip the paper ran" against hand computations, on synthetic runs
of every reading (the block SGD's lr, Adam's ε, the screened lrs, the annealed schedule), with tasks whose run
counts differ (every run must count) and Hopper (the rows without it must leave exactly its runs out)."""

import copy

import numpy as np
import pytest
import scipy.stats

from robustgrad.experiments import paper, records, tables
from synthetic import fake_run
from test_report import few_reps  # noqa: F401  (few_reps: 200 bootstrap replications here too)

MUJOCO = ("HalfCheetah-v5", "Hopper-v5", "Walker2d-v5")
TASKS = (*MUJOCO, "dm_control/cheetah-run-v0")
RANDOMS = {"HalfCheetah-v5": -300.0, "Hopper-v5": 10.0, "Walker2d-v5": 0.0, "dm_control/cheetah-run-v0": 5.0}
ITERATIONS = 40
INNER, EPS = "robust-ppo-noclip (inner lr 8e-05)", "ppo-noclip (Adam ε 0.125)"
ANNEALED = {"anneal_lr": True}
# (algo, overrides, group, seeds per task)
GROUPS = [
    ("ppo", {}, "ppo", {env: (1, 2) for env in TASKS}),
    ("ppo-noclip", {}, "ppo-noclip", {env: (1, 2, 3) for env in TASKS}),
    ("robust-ppo-noclip", {}, "robust-ppo-noclip", {env: (1, 2) for env in TASKS}),
    ("robust-ppo-noclip", {"gmom_inner_lr": 8e-5}, INNER, {**{env: (1, 2) for env in TASKS}, "Walker2d-v5": (1, 2, 3)}),
    ("ppo-noclip", {"adam_eps": 0.125}, EPS, {env: (1, 2) for env in TASKS}),
    *((algo, {"learning_rate": lr}, f"{algo} (lr {lr:g})", {env: (1, 2) for env in ("HalfCheetah-v5", "Walker2d-v5")})
      for algo in ("ppo-noclip", "robust-ppo-noclip") for lr in (2.5e-5, 5e-5)),
    *((algo, ANNEALED, f"{algo} (annealed lr)", {env: (1, 2) for env in MUJOCO})
      for algo in ("ppo", "ppo-noclip", "robust-ppo-noclip")),
    ("robust-ppo-noclip", {**ANNEALED, "gmom_inner_lr": 8e-5}, f"{INNER} (annealed lr)",
     {"Walker2d-v5": (1, 2, 3), "HalfCheetah-v5": (1,), "Hopper-v5": (4,)}),
    ("ppo-noclip", {**ANNEALED, "adam_eps": 0.125}, f"{EPS} (annealed lr)",
     {"Walker2d-v5": (1, 2), "Hopper-v5": (2,), "HalfCheetah-v5": (3,)}),
]
LEVEL = {group: 300 + 37 * k for k, (_, _, group, _) in enumerate(GROUPS)}
LEVEL["ppo"] = 900
LEVEL["robust-ppo-noclip (lr 5e-05)"] = 2000  # the robust best on HalfCheetah (Walker2d: see final_return)
LEVEL[INNER] = 450  # (a) beats PPO-NoClip by the rule on Walker2d (3 seeds) alone


def final_return(env, group, seed):
    value = (1 + TASKS.index(env)) * (LEVEL[group] + 90 * seed)
    if env == "Walker2d-v5" and group in [paper.lr_group("robust-ppo-noclip", lr) for lr in paper.LRS]:
        value /= 10  # on Walker2d no robust lr beats PPO-NoClip's best
    return float(value)


def kl(env, group, seed, i):
    return 1e-3 * (1 + list(LEVEL).index(group)) * (1 + TASKS.index(env)) * seed * (1 + i / 10)


def std(env, group, seed, i):
    return 0.9 * np.exp(-i / (30 + 3 * list(LEVEL).index(group))) / (1 + 0.1 * seed)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("paper")
    paths = [fake_run(root / group.replace(" ", "_"), env, algo, seed, iterations=ITERATIONS, **over)
             for algo, over, group, seeds in GROUPS for env, listed in seeds.items() for seed in listed]
    runs = records.load_records([records.export_run(path, root / "store" / f"{k}.json.gz")
                                 for k, path in enumerate(paths)])
    for run in runs:
        group, seed = run.group, run.config["seed"]
        for m in run.metrics:
            m["episodic_return"] = final_return(run.env, group, seed)
            m["approx_kl"] = kl(run.env, group, seed, m["iteration"])
            m["policy/action_std"] = std(run.env, group, seed, m["iteration"])
    return tables.Runs(runs, RANDOMS)


def seeds(env, group):
    return next((listed.get(env, ()) for _, _, g, listed in GROUPS if g == group), ())


def score(env, group, seed):
    ppo = np.mean([final_return(env, "ppo", s) for s in seeds(env, "ppo")])
    return (final_return(env, group, seed) - RANDOMS[env]) / (ppo - RANDOMS[env])


def columns(group, envs):
    return [[score(env, group, s) for s in seeds(env, group)] for env in envs]


def better(x, y):
    """rliable's probability of improvement by hand: per task, P(x > y) over every pair of runs (ties ½), then the
    mean over tasks."""
    return np.mean([np.mean([(a > b) + 0.5 * (a == b) for a in xs for b in ys]) for xs, ys in zip(x, y)])


def rows_of(table, key):
    return {tuple(c.strip() for c in line.split("|")[1:key + 1]): [c.strip() for c in line.split("|")[key + 1:-1]]
            for line in table.splitlines()[2:]}


def value(cell):
    return float(cell.split()[0])


def test_every_reading_is_a_group_of_its_own(data):
    assert sorted({run.group for run in data.runs}) == sorted(LEVEL)


def test_the_returns_table_gives_each_readings_mean_final_return_by_hand(data):
    table = paper.table_paper_returns(data)
    assert table.splitlines()[0] == (f"| task | lr | ppo | ppo-noclip | robust-ppo-noclip | {INNER} | {EPS} "
                                     "| (a) beats PPO-NoClip? (difference vs bar) |")
    rows = rows_of(table, 2)
    assert list(rows) == [(env, lr) for env in ("HalfCheetah-v5", "Hopper-v5", "Walker2d-v5")
                          for lr in ("constant", "annealed")] + [(TASKS[3], "constant")]
    for (env, lr), cells in rows.items():
        suffix = " (annealed lr)" if lr == "annealed" else ""
        for group, cell in zip(paper.READINGS, cells):
            returns = [final_return(env, group + suffix, s) for s in seeds(env, group + suffix)]
            if returns:
                assert value(cell) == pytest.approx(np.mean(returns), abs=0.5) and cell.endswith(f"({len(returns)})")
            else:
                assert cell == "n/a"
    assert rows[("Hopper-v5", "annealed")][3] == f"{final_return('Hopper-v5', INNER + ' (annealed lr)', 4):.0f} (1)"


def test_the_returns_table_applies_the_annealing_rule_by_hand(data):
    rows = rows_of(paper.table_paper_returns(data), 2)
    verdicts = {}
    for env, lr in rows:
        suffix = " (annealed lr)" if lr == "annealed" else ""
        inner = [final_return(env, INNER + suffix, s) for s in seeds(env, INNER + suffix)]
        noclip = [final_return(env, "ppo-noclip" + suffix, s) for s in seeds(env, "ppo-noclip" + suffix)]
        difference = sum(inner) / len(inner) - sum(noclip) / len(noclip)
        bar = max(max(inner) - min(inner), max(noclip) - min(noclip)) / 2
        verdicts[(env, lr)] = rows[(env, lr)][-1]
        assert verdicts[(env, lr)] == f"{'yes' if difference > bar else 'no'} ({difference:+.0f} vs {bar:.0f})"
    assert [verdicts[(env, "constant")].split()[0] for env in TASKS] == ["no", "no", "yes", "no"]
    # annealed: (a)'s one HalfCheetah and Hopper run against PPO-NoClip's two, its three Walker2d runs
    assert [verdicts[(env, "annealed")].split()[0] for env in MUJOCO] == ["no", "yes", "yes"]
    # a task where (a) did not run annealed has no annealed verdict
    runs = [run for run in data.runs if not (run.group == INNER + " (annealed lr)" and run.env == "Hopper-v5")]
    rows = rows_of(paper.table_paper_returns(tables.Runs(runs, RANDOMS)), 2)
    assert rows[("Hopper-v5", "annealed")][-1] == "" and rows[("Walker2d-v5", "annealed")][-1] != ""


def test_the_annealing_rule_needs_more_than_half_the_larger_seed_range():
    assert paper.beats([214.3, 225.6], [214.3, 196.5]) == (True, pytest.approx(14.55), pytest.approx(8.9))
    assert paper.beats([3.0, 5.0], [1.0, 2.0]) == (True, 2.5, 1.0)
    assert paper.beats([2.0, 4.0], [1.0, 1.0]) == (True, 2.0, 1.0)  # the larger range is (a)'s
    assert paper.beats([1.0, 5.0], [0.0, 2.0]) == (False, 2.0, 2.0)  # at the bar: not above it
    assert paper.beats([1.0, 2.0], [3.0, 3.0]) == (False, -1.5, 0.5)
    assert paper.beats([1.0, 2.0, 10.0], [1.0]) == (False, pytest.approx(13 / 3 - 1), 4.5)


def test_a_task_without_both_groups_has_no_verdict(data):
    no_inner = [run for run in data.runs if not (run.env == "Hopper-v5" and run.group == INNER)]
    rows = rows_of(paper.table_paper_returns(tables.Runs(no_inner, RANDOMS)), 2)
    assert rows[("Hopper-v5", "constant")][3] == "n/a" and rows[("Hopper-v5", "constant")][-1] == "n/a"


def test_the_kl_table_gives_each_readings_window_medians_and_final_std_by_hand(data):
    rows = rows_of(paper.table_paper_kl(data), 2)
    assert list(rows) == [(family, group) for family in ("MuJoCo", "dm-control") for group in paper.READINGS]
    envs = MUJOCO
    cells = rows[("MuJoCo", INNER)]
    runs = [(env, s) for env in envs for s in seeds(env, INNER)]
    assert cells[-1].endswith("(7)")  # every run of every MuJoCo task
    for (first, last), cell in zip(((1, 16), (17, 64)), cells):
        medians = [np.median([kl(env, INNER, s, i) for i in range(first, min(last, ITERATIONS) + 1)])
                   for env, s in runs]
        assert value(cell) == pytest.approx(np.mean(medians), abs=5e-4)
    finals = [np.mean([std(env, INNER, s, i) for i in range(ITERATIONS - 9, ITERATIONS + 1)]) for env, s in runs]
    assert value(cells[-1]) == pytest.approx(np.mean(finals), abs=5e-3)
    assert cells[2] == cells[3] == "n/a"  # the synthetic runs end at iteration 40


def test_the_family_table_uses_every_run_with_and_without_hopper_on_each_schedule(data):
    table = paper.table_paper_family(data)
    assert table.splitlines()[0] == "| family | lr | reading | IQM [CI] | P(> PPO-NoClip) | P(> PPO) |"
    rows = rows_of(table, 3)
    annealed = [f"{group} (annealed lr)" for group in paper.READINGS]
    assert list(rows) == [
        *((scope, lr, group) for scope in ("MuJoCo", "MuJoCo without Hopper")
          for lr, groups in (("constant", paper.READINGS), ("annealed lr", annealed)) for group in groups),
        *(("dm-control", "constant", group) for group in paper.READINGS)]

    for (scope, lr, group), (iqm, over_noclip, over_ppo) in rows.items():
        envs = {"MuJoCo": MUJOCO, "MuJoCo without Hopper": ("HalfCheetah-v5", "Walker2d-v5"),
                "dm-control": TASKS[3:]}[scope]
        mine = columns(group, envs)
        assert value(iqm) == pytest.approx(scipy.stats.trim_mean(np.concatenate(mine), 0.25), abs=5e-3)
        counts = [len(c) for c in mine]
        assert iqm.endswith(f"({counts[0]}×{len(counts)})" if len(set(counts)) == 1 else
                            f"({'+'.join(map(str, counts))})")
        suffix = " (annealed lr)" if lr == "annealed lr" else ""
        for cell, reference in ((over_noclip, "ppo-noclip" + suffix), (over_ppo, "ppo" + suffix)):
            if reference == group:
                assert cell == "n/a"
            else:
                assert value(cell) == pytest.approx(better(mine, columns(reference, envs)), abs=5e-3)
    # the annealed inner-lr reading has Walker2d 3 runs, HalfCheetah 1 and Hopper 1: every one of them counts
    assert rows[("MuJoCo", "annealed lr", f"{INNER} (annealed lr)")][0].endswith("(1+1+3)")
    assert rows[("MuJoCo without Hopper", "annealed lr", f"{INNER} (annealed lr)")][0].endswith("(1+3)")


def test_the_pairs_table_answers_each_question_by_hand_on_each_scope_and_schedule(data):
    table = paper.table_paper_pairs(data)
    assert table.splitlines()[0] == "| question | first | second | family | lr | P(first > second) |"
    rows = rows_of(table, 5)
    scopes = {"MuJoCo": MUJOCO, "MuJoCo without Hopper": ("HalfCheetah-v5", "Walker2d-v5"), "dm-control": TASKS[3:]}
    expected = [(question, first, second, scope, lr) for question, first, second in paper.PAIRS
                for scope in scopes for lr in (("constant",) if scope == "dm-control" else ("constant", "annealed lr"))]
    assert list(rows) == expected
    assert [q for q, *_ in paper.PAIRS] == ["which reading of the block SGD's lr", "the median or the ε", "the ε alone"]
    assert [pair[1:] for pair in paper.PAIRS] == [(INNER, "robust-ppo-noclip"), (INNER, EPS), (EPS, "ppo-noclip")]
    for (question, first, second, scope, lr), (cell,) in rows.items():
        suffix = " (annealed lr)" if lr == "annealed lr" else ""
        by_hand = better(columns(first + suffix, scopes[scope]), columns(second + suffix, scopes[scope]))
        assert value(cell) == pytest.approx(by_hand, abs=5e-3 + 1e-9), (question, scope, lr)  # 2 decimals
    assert 0 < value(rows[(*expected[5][:3], "dm-control", "constant")][0]) < 1  # (a) vs (b): a genuine mix


def test_a_pair_without_runs_of_both_on_every_task_is_na(data):
    no_eps_hopper = [run for run in data.runs if not (run.env == "Hopper-v5" and run.group.startswith(EPS))]
    rows = rows_of(paper.table_paper_pairs(tables.Runs(no_eps_hopper, RANDOMS)), 5)
    assert rows[("the median or the ε", INNER, EPS, "MuJoCo", "constant")] == ["n/a"]
    assert value(rows[("the median or the ε", INNER, EPS, "MuJoCo without Hopper", "constant")][0]) > 0
    # a question keeps its row while only one side has runs: "not yet", not left out
    no_annealed_inner = [run for run in data.runs if run.group != f"{INNER} (annealed lr)"]
    rows = rows_of(paper.table_paper_pairs(tables.Runs(no_annealed_inner, RANDOMS)), 5)
    assert rows[("which reading of the block SGD's lr", INNER, "robust-ppo-noclip", "MuJoCo", "annealed lr")] == ["n/a"]


def test_the_lr_table_picks_each_algos_best_lr_and_says_whether_robust_wins_everywhere(data):
    table = paper.table_paper_lr(data)
    assert table.splitlines()[0] == ("| task | algo | lr 2.5e-05 | lr 5e-05 | lr 8e-05 (Table 1) "
                                     "| best lr (mean final return) |")
    rows = rows_of(table, 2)
    assert list(rows)[:-1] == [*((env, algo) for env in ("HalfCheetah-v5", "Walker2d-v5")
                                 for algo in ("ppo-noclip", "robust-ppo-noclip")),
                               *(("screened tasks (mean normalised score)", algo)
                                 for algo in ("ppo-noclip", "robust-ppo-noclip"))]
    wins = []
    for env in ("HalfCheetah-v5", "Walker2d-v5"):
        best = {}
        for algo in ("ppo-noclip", "robust-ppo-noclip"):
            groups = {2.5e-5: f"{algo} (lr 2.5e-05)", 5e-5: f"{algo} (lr 5e-05)", 8e-5: algo}
            means = {lr: np.mean([final_return(env, g, s) for s in seeds(env, g)]) for lr, g in groups.items()}
            lr = max(means, key=means.get)
            best[algo] = means[lr]
            cells = rows[(env, algo)]
            assert [value(c) for c in cells[:3]] == pytest.approx(list(means.values()), abs=0.5)
            assert cells[3] == f"{lr:g} ({means[lr]:.0f})"
        wins.append(best["robust-ppo-noclip"] > best["ppo-noclip"])
    assert wins == [True, False]
    assert rows[("every screened task", "Robust at its best > PPO-NoClip at its best?")][-1] == (
        "no: the screening stops here (1 of 2)")


def test_the_lr_verdict_is_yes_only_when_robust_wins_on_every_task(data):
    runs = [run for run in data.runs if not (run.env == "Walker2d-v5" and run.group.startswith("robust"))]
    rows = rows_of(paper.table_paper_lr(tables.Runs(runs, RANDOMS)), 2)
    assert rows[("Walker2d-v5", "robust-ppo-noclip")] == ["n/a"] * 4  # no run: no best, and no win
    assert rows[("every screened task", "Robust at its best > PPO-NoClip at its best?")][-1] == (
        "pending: 12 of 16 screening runs")
    # Walker2d's robust runs moved up to beat PPO-NoClip's best there too: a win on both tasks
    for run in data.runs:
        if run.env == "Walker2d-v5" and run.group.startswith("robust"):
            run = copy.deepcopy(run)
            for m in run.metrics:
                m["episodic_return"] *= 100
            runs.append(run)
    table = paper.table_paper_lr(tables.Runs(runs, RANDOMS))
    assert table.splitlines()[-1].endswith(
        "| yes: ppo-noclip at lr 5e-05, robust-ppo-noclip at lr 5e-05 go to all five tasks (2 of 2) |")


def screened_means(runs, algo):
    """lr → the mean over the screened tasks of each task's mean normalised final score of algo's runs, by hand
    (every synthetic run returns one value throughout, and PPO's, so its best seed-averaged return is its mean)."""
    def normalised(run):
        ppo = np.mean([final_return(run.env, "ppo", s) for s in seeds(run.env, "ppo")])
        return (run.metrics[-1]["episodic_return"] - RANDOMS[run.env]) / (ppo - RANDOMS[run.env])

    means = {}
    for lr in paper.LRS:
        group = paper.lr_group(algo, lr)
        per_task = [[r for r in runs if r.env == env and r.group == group] for env in ("HalfCheetah-v5", "Walker2d-v5")]
        if all(per_task):
            means[lr] = np.mean([np.mean([normalised(r) for r in task]) for task in per_task])
    return means


def test_each_algo_goes_to_five_tasks_at_its_best_mean_normalised_score_over_the_screened_tasks(data):
    rows = rows_of(paper.table_paper_lr(data), 2)
    for algo in ("ppo-noclip", "robust-ppo-noclip"):
        means = screened_means(data.runs, algo)
        assert list(means) == [2.5e-5, 5e-5, 8e-5]
        cells = rows[("screened tasks (mean normalised score)", algo)]
        assert [value(c) for c in cells[:3]] == pytest.approx(list(means.values()), abs=5e-3)
        assert cells[3] == f"{max(means, key=means.get):g}" == f"{paper.five_task_lr(data, algo):g}"


def test_the_five_task_lr_weighs_the_tasks_by_normalised_score_not_raw_return(data):
    # PPO-NoClip's lr 2.5e-5 raised on HalfCheetah (its best lr there), 5e-5 on Walker2d (its best there): the summed
    # raw returns favour 5e-5 (Walker2d's returns are larger), the normalised scores 2.5e-5
    lift = {("HalfCheetah-v5", "ppo-noclip (lr 2.5e-05)"): 1.6, ("Walker2d-v5", "ppo-noclip (lr 5e-05)"): 1.25}
    runs = []
    for run in data.runs:
        if (run.env, run.group) in lift:
            run = copy.deepcopy(run)
            for m in run.metrics:
                m["episodic_return"] *= lift[(run.env, run.group)]
        runs.append(run)
    lifted = tables.Runs(runs, RANDOMS)
    rows = rows_of(paper.table_paper_lr(lifted), 2)
    assert rows[("HalfCheetah-v5", "ppo-noclip")][3].startswith("2.5e-05 ")
    assert rows[("Walker2d-v5", "ppo-noclip")][3].startswith("5e-05 ")
    raw = {lr: sum(np.mean([r.metrics[-1]["episodic_return"] for r in runs if r.env == env
                            and r.group == paper.lr_group("ppo-noclip", lr)]) for env in paper.SCREENED)
           for lr in paper.LRS}
    assert max(raw, key=raw.get) == 5e-5
    means = screened_means(runs, "ppo-noclip")
    assert max(means, key=means.get) == 2.5e-5 == paper.five_task_lr(lifted, "ppo-noclip")
    assert rows[("screened tasks (mean normalised score)", "ppo-noclip")][3] == "2.5e-05"


def test_an_lr_without_runs_on_every_screened_task_is_no_five_task_lr(data):
    runs = [run for run in data.runs if not (run.env == "Walker2d-v5" and run.group == "robust-ppo-noclip (lr 5e-05)")]
    rows = rows_of(paper.table_paper_lr(tables.Runs(runs, RANDOMS)), 2)
    cells = rows[("screened tasks (mean normalised score)", "robust-ppo-noclip")]
    assert cells[1] == "n/a" and cells[3] == "2.5e-05"  # 5e-5, HalfCheetah's best by far, has no Walker2d run
    assert paper.five_task_lr(tables.Runs([], RANDOMS), "ppo-noclip") is None


def test_the_lr_verdict_waits_for_every_screening_run(data):
    table = paper.table_paper_lr(tables.Runs([], RANDOMS))
    rows = rows_of(table, 2)
    assert list(rows)[:-1] == [*((env, algo) for env in paper.SCREENED for algo in paper.SCREENED_ALGOS),
                               *(("screened tasks (mean normalised score)", algo) for algo in paper.SCREENED_ALGOS)]
    assert rows[("screened tasks (mean normalised score)", "ppo-noclip")] == ["n/a"] * 4
    assert rows[("every screened task", "Robust at its best > PPO-NoClip at its best?")][-1] == (
        "pending: 0 of 16 screening runs")
    # a third seed of one cell does not stand in for a missing seed of another
    extra = copy.deepcopy(next(run for run in data.runs if run.group == "ppo-noclip (lr 5e-05)"))
    extra.config["seed"] = 3
    missing = next(run for run in data.runs if run.group == "ppo-noclip (lr 2.5e-05)" and run.env == "Walker2d-v5")
    runs = [run for run in data.runs if run is not missing] + [extra]
    rows = rows_of(paper.table_paper_lr(tables.Runs(runs, RANDOMS)), 2)
    assert rows[("every screened task", "Robust at its best > PPO-NoClip at its best?")][-1] == (
        "pending: 15 of 16 screening runs")


PRESET_ROWS = (("(a) beats the preset's reading on MuJoCo: P((a) > preset), CI above ½",),
               ("the preset's reading at its best lr above (a) on every screened task (mean final return)",),
               ("`robust-ppo-noclip`'s block SGD lr",))


def scaled(data, factor, where):
    """data's runs, those `where(run)` picks with every return times `factor`."""
    runs = []
    for run in data.runs:
        if where(run):
            run = copy.deepcopy(run)
            for m in run.metrics:
                m["episodic_return"] *= factor
        runs.append(run)
    return tables.Runs(runs, RANDOMS)


def test_the_preset_takes_the_model_lr_when_a_beats_it_and_the_screening_does_not_say_otherwise(data):
    table = paper.table_paper_preset(data)
    assert table.splitlines()[0] == "| condition | value | holds |"
    rows = rows_of(table, 1)
    assert tuple(rows) == PRESET_ROWS
    p, holds = rows[PRESET_ROWS[0]]
    assert value(p) == pytest.approx(better(columns(INNER, MUJOCO), columns("robust-ppo-noclip", MUJOCO)), abs=5e-3)
    assert p == rows_of(paper.table_paper_pairs(data), 5)[
        ("which reading of the block SGD's lr", INNER, "robust-ppo-noclip", "MuJoCo", "constant")][0]
    low = float(p.split("[")[1].split(",")[0])
    assert low > 0.5 and holds == "yes"
    # the preset's reading at its best lr against (a)'s mean, by hand: above on HalfCheetah (lr 5e-5), below on Walker2d
    compared, holds = rows[PRESET_ROWS[1]]
    parts = []
    for env in ("HalfCheetah-v5", "Walker2d-v5"):
        means = {lr: np.mean([final_return(env, paper.lr_group("robust-ppo-noclip", lr), s) for s in (1, 2)])
                 for lr in paper.LRS}
        lr = max(means, key=means.get)
        parts.append(f"{env}: {lr:g} {means[lr]:.0f} vs {np.mean([final_return(env, INNER, s) for s in seeds(env, INNER)]):.0f}")
    assert compared == ", ".join(parts) and holds == "no"
    assert rows[PRESET_ROWS[2]] == ["", "the model's lr (reading (a))"]
    # against (a)'s mean, not its best or worst seed: Walker2d's preset best lifted to 1697, above (a)'s lowest seed
    # there (1620), below its mean (1890)
    between = scaled(data, 2.65, lambda run: run.env == "Walker2d-v5" and run.group.startswith("robust-ppo-noclip (lr"))
    rows = rows_of(paper.table_paper_preset(between), 1)
    assert "Walker2d-v5: 5e-05 1697 vs 1890" in rows[PRESET_ROWS[1]][0] and rows[PRESET_ROWS[1]][1] == "no"


def test_the_preset_keeps_lr_1_when_the_screening_puts_it_above_a_everywhere_or_a_does_not_beat_it(data):
    lifted = scaled(data, 100, lambda run: run.env == "Walker2d-v5" and run.group.startswith("robust-ppo-noclip (lr"))
    rows = rows_of(paper.table_paper_preset(lifted), 1)
    assert rows[PRESET_ROWS[0]][1] == "yes" and rows[PRESET_ROWS[1]][1] == "yes"
    assert rows[PRESET_ROWS[2]] == ["", "lr 1 (the preset's reading stays)"]
    # (a) brought down to the preset's level on HalfCheetah and Hopper: its CI no longer clears ½
    level = scaled(data, 0.86, lambda run: run.group == INNER and run.env != "Walker2d-v5")
    rows = rows_of(paper.table_paper_preset(level), 1)
    assert float(rows[PRESET_ROWS[0]][0].split("[")[1].split(",")[0]) <= 0.5
    assert rows[PRESET_ROWS[0]][1] == "no" and rows[PRESET_ROWS[1]][1] == "no"
    assert rows[PRESET_ROWS[2]] == ["", "lr 1 (the preset's reading stays)"]


def test_the_preset_rule_waits_for_the_screening_and_for_both_readings(data):
    missing = next(run for run in data.runs if run.group == "robust-ppo-noclip (lr 5e-05)")
    rows = rows_of(paper.table_paper_preset(tables.Runs([r for r in data.runs if r is not missing], RANDOMS)), 1)
    assert rows[PRESET_ROWS[1]][1] == "pending: 15 of 16 screening runs" and rows[PRESET_ROWS[2]] == ["", "pending"]
    rows = rows_of(paper.table_paper_preset(tables.Runs([r for r in data.runs if r.group != INNER], RANDOMS)), 1)
    assert rows[PRESET_ROWS[0]] == ["n/a", "n/a"] and rows[PRESET_ROWS[2]] == ["", "pending"]
    assert rows[PRESET_ROWS[1]][0] == "n/a"  # no (a) runs to compare with


def test_the_adam_eps_table_averages_each_runs_snapshots_per_window_by_hand():
    rows_in = [{"env": env, "group": EPS, "seed": seed, "iteration": it, "network": "actor", "layer": "log_std",
                "coordinates": 6, "below": below}
               for env, seed, it, below in (("Hopper-v5", 1, 9, 0.5), ("Hopper-v5", 1, 17, 0.25),
                                            ("Hopper-v5", 1, 25, 0.75), ("Walker2d-v5", 1, 33, 0.0),
                                            ("Walker2d-v5", 2, 481, 1.0))]
    rows_in.append({**rows_in[0], "layer": "mean.0", "below": 0.1})
    rows = rows_of(paper.table_paper_adam_eps(tables.Runs([], {}, {paper.ADAM_EPS: rows_in})), 3)
    assert rows[(EPS, "actor", "log_std")] == ["0.50 (1)", f"{np.mean([0.5, 0.0]):.2f} (2)", "n/a", "1.00 (1)"]
    assert rows[(EPS, "actor", "mean.0")] == ["0.10 (1)", "n/a", "n/a", "n/a"]
    assert paper.table_paper_adam_eps(tables.Runs([], {})).endswith(f"| n/a | no {paper.ADAM_EPS} in the store |")

