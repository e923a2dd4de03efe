"""Where grouping meets the tables: a fixture store with one run per value of every config key that makes a row
(algo, aggregator, log_std_aggregator, clip_factor, trim, anneal_lr, gmom_inner_lr, adam_eps, learning_rate,
policy_epochs), each run with a return of its own, and every table row that names a group checked by hand against
exactly that group's run. A key the grouping forgets merges two rows (or pools a variant into its preset's) and
fails here."""

import gzip
import json

import pytest

from robustgrad.experiments import paper, records, results, tables, tamed
from synthetic import fake_run
from test_report import few_reps  # noqa: F401  (200 bootstrap replications)

ENV = "Walker2d-v5"  # a task of the lr screening (paper.SCREENED)
RANDOM = {ENV: 20.0}
ROBUST = "robust-ppo-noclip"
SPECS = [  # algo, overrides, the row label by hand
    ("ppo", {}, "ppo"),
    ("ppo-noclip", {}, "ppo-noclip"),
    (ROBUST, {}, ROBUST),
    ("a2c", {}, "a2c"),
    ("ppo-advclip", {}, "ppo-advclip"),
    (ROBUST, {"aggregator": "coordinate-median"}, f"{ROBUST} [coordinate-median]"),
    (ROBUST, {"log_std_aggregator": "mean"}, f"{ROBUST} [gmom, log-std mean]"),
    (ROBUST, {"aggregator": "clipped-mean", "clip_factor": 1.0}, f"{ROBUST} [clipped-mean c=1]"),
    (ROBUST, {"aggregator": "clipped-mean", "clip_factor": 2.0}, f"{ROBUST} [clipped-mean c=2]"),
    (ROBUST, {"aggregator": "trimmed-mean", "trim": 1}, f"{ROBUST} [trimmed-mean t=1]"),
    (ROBUST, {"aggregator": "trimmed-mean", "trim": 2}, f"{ROBUST} [trimmed-mean t=2]"),
    (ROBUST, {"aggregator": "huber"}, f"{ROBUST} [huber k=1.345]"),
    ("ppo", {"anneal_lr": True}, "ppo (annealed lr)"),
    ("ppo-noclip", {"anneal_lr": True}, "ppo-noclip (annealed lr)"),
    (ROBUST, {"anneal_lr": True}, f"{ROBUST} (annealed lr)"),
    (ROBUST, {"gmom_inner_lr": 8e-5}, f"{ROBUST} (inner lr 8e-05)"),
    (ROBUST, {"gmom_inner_lr": 8e-5, "anneal_lr": True}, f"{ROBUST} (inner lr 8e-05) (annealed lr)"),
    ("ppo-noclip", {"adam_eps": 0.125}, "ppo-noclip (Adam ε 0.125)"),
    ("ppo-noclip", {"learning_rate": 2.5e-5}, "ppo-noclip (lr 2.5e-05)"),
    (ROBUST, {"learning_rate": 5e-5}, f"{ROBUST} (lr 5e-05)"),
    (ROBUST, {"learning_rate": 5e-5, "gmom_inner_lr": 8e-5}, f"{ROBUST} (lr 5e-05, inner lr 8e-05)"),  # SETTINGS' order
    ("ppo-noclip", {"policy_epochs": 20}, "ppo-noclip (20 epochs)"),
]
LABELS = [label for _, _, label in SPECS]
RETURN = {label: 300.0 + 37.0 * k for k, label in enumerate(LABELS)}  # every run's own, constant return
RETURN["ppo"] = 1000.0
CUSTOM = {label for label in LABELS if "[" in label or "lr " in label or "ε" in label}
"""The rows that depart from a preset's aggregator or optimiser settings (the figures leave them out)."""


def score(label):
    return (RETURN[label] - RANDOM[ENV]) / (RETURN["ppo"] - RANDOM[ENV])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("grouping")
    paths = [fake_run(root / str(k), ENV, algo, 1, **over) for k, (algo, over, _) in enumerate(SPECS)]
    runs = records.load_records([records.export_run(path, root / "store" / f"{k}.json.gz")
                                 for k, path in enumerate(paths)])
    for run, label in zip(runs, LABELS):
        for m in run.metrics:
            m["episodic_return"] = RETURN[label]
    return runs


@pytest.fixture(scope="module")
def data(runs):
    return tables.Runs(runs, RANDOM)


def cells(table):
    """A Markdown table's body rows and header, each a list of stripped cells."""
    header, _, *body = ([c.strip() for c in line.split("|")[1:-1]] for line in table.splitlines())
    return body, header


def test_every_config_key_that_makes_a_row_gives_each_value_a_label_of_its_own(runs):
    assert [run.group for run in runs] == LABELS
    assert len(set(LABELS)) == len(LABELS)


def test_a_record_written_before_an_option_existed_groups_with_its_preset(tmp_path):
    path = records.export_run(fake_run(tmp_path, ENV, ROBUST, 1), tmp_path / "old.json.gz")
    record = json.loads(gzip.decompress(path.read_bytes()))
    for key in ("gmom_inner_lr", "adam_eps", "log_std_aggregator", "aggregator"):
        del record["config"][key]
    path.write_bytes(gzip.compress(json.dumps(record).encode()))
    (run,) = records.load_records([path])
    assert (run.group, run.custom, run.aggregator) == (ROBUST, False, "gmom")


def test_only_the_preset_settings_are_the_presets_runs(runs):
    assert [run.group for run in runs if run.custom] == [label for label in LABELS if label in CUSTOM]
    assert len(CUSTOM) == 13  # 7 aggregators, 2 inner lrs, 1 ε, 2 lrs, 1 lr with an inner lr


def test_the_final_returns_table_takes_each_algos_preset_run_alone(data):
    rows, header = cells(tables.table_final_returns(data))
    assert rows == [[ENV, *(f"{RETURN[algo]:.0f} (1)" for algo in header[1:])]]
    assert header[1:] == list(tables.ALGOS)


def test_the_normalisers_reference_is_the_constant_lr_preset_ppo_run_alone(data, runs):
    for run, label in zip(runs, LABELS):
        assert data.score(run) == pytest.approx(score(label))


def test_each_tamed_row_is_its_own_runs_iqm(data, few_reps):  # noqa: F811
    rows, _ = cells(tamed.table_tamed(data))
    assert [row[1] for row in rows] == [  # the table's order of estimators, then the options
        "ppo-noclip", ROBUST, f"{ROBUST} [gmom, log-std mean]", f"{ROBUST} [coordinate-median]",
        f"{ROBUST} [trimmed-mean t=1]", f"{ROBUST} [trimmed-mean t=2]", f"{ROBUST} [clipped-mean c=1]",
        f"{ROBUST} [clipped-mean c=2]", f"{ROBUST} [huber k=1.345]", "ppo", "ppo-noclip (annealed lr)", f"{ROBUST} (annealed lr)",
        "ppo (annealed lr)"]
    for row in rows:
        assert float(row[2].split()[0]) == pytest.approx(score(row[1]), abs=0.005)
        assert row[2].endswith("(1×1)")


def test_each_reading_of_the_paper_tables_is_its_own_run(data, few_reps):  # noqa: F811
    rows, header = cells(paper.table_paper_returns(data))
    assert header[2:-1] == list(paper.READINGS)
    verdicts = []
    for schedule in ("", " (annealed lr)"):  # (a) runs annealed here too: its annealed row has the rule's verdict
        verdict, difference, bar = paper.beats([RETURN[paper.READINGS[3] + schedule]], [RETURN["ppo-noclip" + schedule]])
        verdicts.append(f"{'yes' if verdict else 'no'} ({difference:+.0f} vs {bar:.0f})")
    assert rows == [
        [ENV, "constant", *(f"{RETURN[group]:.0f} (1)" for group in paper.READINGS), verdicts[0]],
        [ENV, "annealed", *(f"{RETURN[group]:.0f} (1)" if group in LABELS else "n/a" for group in paper.ANNEALED),
         verdicts[1]]]
    rows, _ = cells(paper.table_paper_family(data))
    iqms = {(row[1], row[2]): row[3] for row in rows if row[0] == "MuJoCo"}
    expected = {("constant", group) for group in paper.READINGS} | {
        ("annealed lr", group) for group in paper.ANNEALED if group in LABELS}
    assert set(iqms) == expected
    for (_, group), iqm in iqms.items():
        assert float(iqm.split()[0]) == pytest.approx(score(group), abs=0.005)


def test_each_lr_of_the_screening_is_its_own_run(data):
    rows, _ = cells(paper.table_paper_lr(data))
    by_algo = {row[1]: row[2:5] for row in rows if row[0] == ENV}
    for algo, values in by_algo.items():
        expected = [f"{RETURN[paper.lr_group(algo, lr)]:.0f} (1)" if paper.lr_group(algo, lr) in LABELS else "n/a"
                    for lr in paper.LRS]
        assert values == expected
    assert by_algo["ppo-noclip"][0] != "n/a" and by_algo[ROBUST][1] != "n/a"


def test_every_table_renders_the_whole_fixture_store(runs, few_reps):  # noqa: F811
    generated = results.tables(runs, RANDOM)
    assert set(generated) == set(results.TABLES)
    assert all(text.startswith("|") or text.startswith("**") for text in generated.values())
