"""The results store: a record round-trips a run's files, compactly; the sweep skips recorded points."""

import gzip
import json
import platform
import shutil
import subprocess
import warnings
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from robustgrad.ppo import offpolicy, preset, rundir
from robustgrad.ppo.config import PRESETS
from robustgrad.experiments import records
from robustgrad.ppo.train import train
from robustgrad.experiments.sweep import expand_grid, run_sweep

ENV = "InvertedPendulum-v5"


@pytest.fixture(scope="module")
def probed_run(tmp_path_factory):
    """A noclip run with on-policy probes, snapshots and the off-policy stages probed."""
    root = tmp_path_factory.mktemp("store")
    args = preset("ppo-noclip", env=ENV, total_steps=6 * 128, steps_per_iteration=128, num_minibatches=4,
                  value_epochs=2, policy_epochs=2, probe=True, probe_every=2, snapshot_every=2,
                  run_dir=str(root / "run"))
    run_dir = train(args)
    offpolicy.measure_stages(run_dir)
    return run_dir


def close(a, b):
    """Equal up to the record's DIGITS significant digits."""
    if isinstance(a, float):
        return b == pytest.approx(a, rel=10.0 ** (1 - records.DIGITS), abs=1e-300)
    return a == b


def expected_code():
    """What a record says ran it: this checkout's commit (git asked here, from the repository root) and the
    versions of Python and of the packages that shape a run."""
    root = Path(__file__).resolve().parents[1]
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True)
    commit = head.stdout.strip() if head.returncode == 0 else None
    return {"commit": commit, "python": platform.python_version(), "torch": metadata.version("torch"),
            "gymnasium": metadata.version("gymnasium"), "mujoco": metadata.version("mujoco"),
            "dm_control": metadata.version("dm-control")}


def test_a_record_round_trips_the_run(probed_run, tmp_path):
    path = records.export_run(probed_run, records.record_path(tmp_path, "name"))
    assert path == tmp_path / "name.json.gz"
    record = records.read_record(path)
    assert record["name"] == "name" and record["config"] == rundir.read_config(probed_run)
    assert record["code"] == expected_code()
    metrics = rundir.read_jsonl(probed_run / rundir.METRICS)
    assert len(record["metrics"]) == len(metrics) == 6
    for mine, theirs in zip(record["metrics"], metrics):
        assert set(mine) == {k for k, v in theirs.items() if v is not None}
        assert all(close(theirs[key], value) for key, value in mine.items())
    onpolicy = [r for r in rundir.read_jsonl(probed_run / rundir.TAILS) if r["phase"] == "on-policy"]
    def where(records):
        return [(r["iteration"], r["network"]) for r in records]

    assert where(record["tails"]) == where(onpolicy)
    assert all(close(theirs[k], v) for mine, theirs in zip(record["tails"], onpolicy) for k, v in mine.items())
    full = rundir.read_jsonl(probed_run / rundir.OFFPOLICY)
    assert len(record["offpolicy"]) == len(full)
    assert set(record["offpolicy"][0]) <= set(records.OFFPOLICY_KEYS)
    assert record["offpolicy"][0]["kurtosis"] == pytest.approx(full[0]["kurtosis"], rel=1e-4)
    assert set(record["stages"]) == {"init", "half", "max"} and record["stages"]["init"] == 1


def test_advantage_histograms_count_each_sign():
    rows = [{"iteration": 1, "advantages": [-2.0, -0.5, 0.0, 0.5, 1e-9, 300.0]},
            {"iteration": 11, "advantages": [-1.0]}]
    histograms = records.advantage_histograms(rows)
    assert histograms["iterations"] == [1, 11]
    neg, pos = np.array(histograms["neg"]), np.array(histograms["pos"])
    assert neg.sum(axis=1).tolist() == [2, 1] and pos.sum(axis=1).tolist() == [3, 0]
    edges = np.array(histograms["edges"])
    # log 0.5 and log 2 fall in the bins around ∓0.69; 1e-9 and 300 in the end bins
    assert neg[0][np.searchsorted(edges, np.log(2.0)) - 1] == 1 and pos[0][0] == 1 and pos[0][-1] == 1


def test_floats_keep_their_significant_digits_and_records_are_small(probed_run, tmp_path):
    assert records._compact(1.23456789) == 1.2346 and records._compact(-1.23456789e-7) == -1.2346e-07
    assert records._compact(3) == 3 and records._compact(None) is None and records._compact(0.0) == 0.0
    path = records.export_run(probed_run, tmp_path / "r.json.gz")
    assert path.stat().st_size < 100_000
    assert json.loads(gzip.decompress(path.read_bytes()))["format"] == records.RECORD_FORMAT


def test_a_record_is_compact_json_the_same_bytes_each_time_with_shared_stages_split(probed_run, tmp_path):
    run = shutil.copytree(probed_run, tmp_path / "run")
    stages = rundir.read_jsonl(run / rundir.OFFPOLICY)
    iterations = sorted({r["iteration"] for r in stages})
    for record in stages:  # the last probed iteration serves as both "half" and "max"
        if record["stage"] in ("half", "max"):
            record["stage"], record["iteration"] = "half+max", iterations[-1]
    (run / rundir.OFFPOLICY).write_text("".join(json.dumps(r) + "\n" for r in stages))
    first = records.export_run(run, records.record_path(tmp_path / "new" / "store", "a"))  # parents made
    second = records.export_run(run, records.record_path(tmp_path, "b"))
    raw = first.read_bytes()
    assert raw[4:8] == b"\0\0\0\0"  # gzip's header time is 0: a record's bytes depend on the run alone
    text = gzip.decompress(raw).decode()
    assert json.loads(text)["name"] == "a" and json.loads(gzip.decompress(second.read_bytes()))["name"] == "b"
    assert text == json.dumps(json.loads(text), separators=(",", ":"))  # no spaces
    record = records.read_record(first)
    assert record["stages"] == {"init": 1, "half": iterations[-1], "max": iterations[-1]}
    assert record["advantage_histograms"] == records.advantage_histograms(rundir.read_jsonl(run / rundir.ADVANTAGES))
    assert record["advantage_histograms"]["iterations"]


def test_bad_records_are_named(tmp_path):
    with pytest.raises(records.StoreError, match="no record"):
        records.read_record(tmp_path / "missing.json.gz")
    (tmp_path / "torn.json.gz").write_bytes(b"not gzip")
    with pytest.raises(records.StoreError, match="cannot read record .*torn.json.gz: BadGzipFile"):
        records.read_record(tmp_path / "torn.json.gz")
    (tmp_path / "old.json.gz").write_bytes(gzip.compress(b'{"format": 0}'))
    with pytest.raises(records.StoreError, match="format"):
        records.read_record(tmp_path / "old.json.gz")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / rundir.CONFIG).write_text("{}")
    with pytest.raises(records.StoreError, match="no finished iteration"):
        records.export_run(tmp_path / "empty", tmp_path / "x.json.gz")


def test_the_sweep_records_finished_runs_and_skips_recorded_ones(tmp_path):
    fields = {"total_steps": [("256",)], "steps_per_iteration": [("128",)], "num_minibatches": [("4",)],
              "snapshot_every": [("1",)], "probe": [()]}
    points = expand_grid([ENV], ["ppo"], [1], fields)
    results = run_sweep(points, tmp_path / "runs", store=tmp_path / "store")
    assert [r.status for r in results] == ["finished"]
    record = records.read_record(records.record_path(tmp_path / "store", points[0].name))
    assert len(record["metrics"]) == 2 and record["stages"]["init"] == 1
    assert {r["stage"] for r in record["offpolicy"]} <= {"init", "half", "max", "init+half", "half+max",
                                                         "init+max", "init+half+max"}
    run_dir = tmp_path / "runs" / points[0].name
    for file in run_dir.rglob("*"):
        if file.is_file():
            file.unlink()
    again = run_sweep(points, tmp_path / "runs", store=tmp_path / "store")
    assert [r.status for r in again] == ["skipped"] and not any(p.is_file() for p in run_dir.rglob("*"))
    assert again[0].iterations == 2 and again[0].final_return == pytest.approx(results[0].final_return, rel=1e-4)


def test_final_return_is_the_mean_of_the_last_carried_forward_returns_by_hand():
    metrics = [{"episodic_return": 1.0}, {}, {"episodic_return": 5.0}, {}, {"episodic_return": 9.0}]  # 1 1 5 5 9
    assert records.final_return(metrics, last=2) == 7.0
    assert records.final_return(metrics, 3) == pytest.approx(19.0 / 3.0)
    assert records.final_return(metrics) == 4.2  # FINAL = 10 > 5 iterations: all of them
    assert np.isnan(records.final_return([{}, {}]))
    config = {"env": ENV, "algo": "ppo", "policy_epochs": PRESETS["ppo"].policy_epochs, "steps_per_iteration": 100}
    run = records.Run(Path("x"), config, metrics, [], {"iterations": []})
    assert run.final_return() == 4.2 and run.final_return(step=300) == pytest.approx(7.0 / 3.0)  # 1 1 5


def test_both_loaders_repeat_a_record_shared_by_two_stages_once_per_stage(probed_run, tmp_path):
    run = shutil.copytree(probed_run, tmp_path / "run")
    rows = rundir.read_jsonl(run / rundir.OFFPOLICY)
    shared = [{**r, "stage": "half+max"} for r in rows if r["stage"] == "half"]
    (run / rundir.OFFPOLICY).write_text("".join(json.dumps(r) + "\n" for r in
                                                [r for r in rows if r["stage"] == "init"] + shared))
    path = records.export_run(run, records.record_path(tmp_path, "run"))
    from_dir, from_record = records.load_runs([run])[0], records.load_records([path])[0]
    assert (from_dir.source, from_record.source) == (run, path)
    for loaded in (from_dir, from_record):
        staged = [r for r in loaded.tails if "stage" in r]
        assert [r["stage"] for r in staged].count("init") == sum(r["stage"] == "init" for r in rows)
        for stage in ("half", "max"):
            mine = [r for r in staged if r["stage"] == stage]
            assert len(mine) == len(shared)
            assert [r["kurtosis"] for r in mine] == pytest.approx([r["kurtosis"] for r in shared], rel=1e-4)
        assert not any("+" in r["stage"] for r in staged)
    assert from_dir.group == "ppo-noclip (2 epochs)"
    assert [r["_run"] for r in records.select([from_dir], group=from_dir.group, stage="max")] == [0] * len(shared)
    assert records.select([from_dir], group="ppo-noclip") == []
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no episode: NaN, without numpy's "Mean of empty slice"
        assert np.isnan(records.tail_mean([float("nan")] * 3))
    assert records.tail_mean([1.0, 2.0, 3.0, 4.0], last=1) == 4.0
