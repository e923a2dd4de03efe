"""robustgrad-sweep: grid expansion and naming, resume, failure isolation, local and Ray backends."""

import json
from pathlib import Path

import pytest

from robustgrad.ppo import preset, rundir
from robustgrad.experiments.sweep import (GridPoint, SweepError, expand_grid, final_return, main, parse_sweep_args, run_point,
                              run_sweep, summary_table)


def tiny_point(env="InvertedPendulum-v5", algo="ppo", seed=1, total=512):
    fields = (("num_minibatches", ("4",)), ("steps_per_iteration", ("256",)), ("total_steps", (str(total),)))
    return GridPoint(env, algo, seed, fields)


def test_grid_expands_in_a_stable_order_and_names_swept_fields_only():
    spec = parse_sweep_args(["--envs", "Hopper-v5", "dm_control/cheetah-run-v0", "--algos", "ppo", "a2c",
                             "--seeds", "1", "2", "--learning-rate", "8e-5", "1e-4", "--total-steps", "4096",
                             "--probe", "--probe-offpolicy-at", "1,3", "--out", "runs/x"])
    assert len(spec.points) == 2 * 2 * 2 * 2
    names = [point.name for point in spec.points]
    assert len(set(names)) == len(names)
    assert names[0] == "Hopper-v5__ppo__learning_rate=8e-5__s1"
    assert names[-1] == "dm_control-cheetah-run-v0__a2c__learning_rate=1e-4__s2"
    assert all("/" not in name and " " not in name for name in names)
    # the same command gives the same directories
    again = parse_sweep_args(["--out", "runs/x", "--seeds", "1", "2", "--algos", "ppo", "a2c", "--envs", "Hopper-v5",
                              "dm_control/cheetah-run-v0", "--probe-offpolicy-at", "1,3", "--probe",
                              "--total-steps", "4096", "--learning-rate", "8e-5", "1e-4"])
    assert [point.name for point in again.points] == names
    argv = spec.points[0].argv(spec.out / names[0])
    assert argv[argv.index("--learning-rate") + 1] == "8e-5"
    assert "--probe" in argv and "--resume" in argv and argv[argv.index("--probe-offpolicy-at") + 1] == "1,3"


def test_boolean_fields_sweep_as_flag_pairs():
    points = expand_grid(["Hopper-v5"], ["ppo"], [1], {"norm_adv": [("true",), ("false",)]})
    assert [p.name for p in points] == ["Hopper-v5__ppo__norm_adv=true__s1", "Hopper-v5__ppo__norm_adv=false__s1"]
    assert "--no-norm-adv" in points[1].argv(Path("d")) and "--norm-adv" in points[0].argv(Path("d"))


@pytest.mark.parametrize("argv, message", [
    (["--lerning-rate", "1e-4"], "did you mean --learning-rate"),
    (["--seed", "3"], "use --seeds"),
    (["--run-dir", "x"], "set by the sweep"),
    (["--policy-epochs"], "needs at least one value"),
    (["--algos", "ppo", "nope"], "unknown algo"),
    (["--seeds", "1", "1"], "twice"),
    (["--probe", "maybe"], "is a flag"),
])
def test_bad_sweep_options_are_clear_errors(argv, message):
    with pytest.raises(SweepError, match=message):
        parse_sweep_args(["--envs", "Hopper-v5", "--out", "x", *argv])


def test_cli_exit_statuses(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--envs", "Hopper-v5", "--out", str(tmp_path), "--polcy-epochs", "3"])
    assert exc.value.code == 2 and "did you mean --policy-epochs" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # a value robustgrad-ppo rejects fails before anything runs
        main(["--envs", "Hopper-v5", "--out", str(tmp_path), "--policy-epochs", "many"])
    assert exc.value.code == 2 and not any(tmp_path.iterdir())
    main(["--envs", "Hopper-v5", "--algos", "ppo", "a2c", "--out", str(tmp_path), "--dry-run"])
    assert "2 runs" in capsys.readouterr().out and not any(tmp_path.iterdir())


def test_resume_skips_finished_runs_and_continues_unfinished(tmp_path):
    point = tiny_point()
    first = run_point(point, str(tmp_path))
    assert first.status == "finished" and first.iterations == 2, first.error
    run_dir = tmp_path / point.name
    metrics = (run_dir / rundir.METRICS).read_text()
    again = run_point(point, str(tmp_path))
    assert again.status == "skipped" and again.iterations == 2
    assert (run_dir / rundir.METRICS).read_text() == metrics
    assert again.final_return == pytest.approx(final_return(run_dir))

    # an unfinished run (1 of 2 iterations done, as after a kill) is resumed from its checkpoint
    short = tiny_point(seed=2, total=256)
    assert run_point(short, str(tmp_path)).iterations == 1
    short_dir = tmp_path / short.name
    config = json.loads((short_dir / rundir.CONFIG).read_text())
    (short_dir / rundir.CONFIG).write_text(json.dumps({**config, "total_steps": 512}))
    first_line = (short_dir / rundir.METRICS).read_text().splitlines()[0]
    resumed = run_point(GridPoint(short.env, short.algo, short.seed, tiny_point(total=512).fields), str(tmp_path))
    assert resumed.status == "finished" and resumed.iterations == 2
    lines = (short_dir / rundir.METRICS).read_text().splitlines()
    assert [json.loads(line)["iteration"] for line in lines] == [1, 2] and lines[0] == first_line


def test_local_backend_isolates_a_failing_run(tmp_path):
    points = expand_grid(["InvertedPendulum-v5", "NoSuchEnv-v0"], ["ppo", "a2c"], [1],
                         {"steps_per_iteration": [("256",)], "num_minibatches": [("4",)], "total_steps": [("512",)]})
    seen = []
    results = run_sweep(points, tmp_path, backend="local", workers=2, on_result=lambda p, r: seen.append(p.name))
    assert sorted(seen) == sorted(p.name for p in points)
    by_name = {r.name: r for r in results}
    for point in points:
        result = by_name[point.name]
        if point.env == "NoSuchEnv-v0":
            assert result.status == "failed" and "NoSuchEnv-v0" in result.error
        else:
            assert result.status == "finished" and result.iterations == 2, result.error
            assert (tmp_path / point.name / rundir.CHECKPOINT).exists()
    table = summary_table(points, results)
    assert "InvertedPendulum-v5 a2c" in table and "NoSuchEnv-v0 ppo" in table and "n/a" in table


def test_ray_backend_runs_a_tiny_grid(tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        points = [tiny_point(algo="a2c"), tiny_point(env="NoSuchEnv-v0")]
        results = run_sweep(points, tmp_path, backend="ray")
    finally:
        ray.shutdown()
    assert [r.status for r in results] == ["finished", "failed"], [r.error for r in results]
    assert (tmp_path / points[0].name / rundir.CHECKPOINT).exists() and "NoSuchEnv-v0" in results[1].error


def test_the_sweeps_summary_and_results_md_give_the_same_final_return(tmp_path):
    """Iterations that finish no episode carry the last return forward in both (one definition): the sweep's
    summary and the final-returns table of docs/RESULTS.md print the same number for a run."""
    from robustgrad.experiments import records, tables

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    config = rundir.config_to_dict(preset("ppo", env="Hopper-v5", steps_per_iteration=2048, total_steps=2048 * 12))
    (run_dir / rundir.CONFIG).write_text(json.dumps(config))
    returns = [100.0, None, 300.0, None, None, None, None, None, None, None, None, 700.0]  # 12 iterations
    rundir.append_jsonl(run_dir / rundir.METRICS, [
        {"iteration": i + 1, "global_step": 2048 * (i + 1), "episodic_return": r, "approx_kl": 0.01, "wall_s": 1.0}
        for i, r in enumerate(returns)])
    by_hand = (300.0 * 9 + 700.0) / 10  # the last 10 iterations: 300 carried over 9 of them, then 700
    assert final_return(run_dir) == pytest.approx(by_hand)
    record = records.export_run(run_dir, tmp_path / "store" / "main" / "Hopper-v5__ppo__s1.json.gz")
    run = records.load_records([record])[0]
    assert run.final_return() == pytest.approx(by_hand)
    row = next(line for line in tables.table_final_returns(tables.Runs([run], {})).splitlines()
               if line.startswith("| Hopper-v5"))
    assert row.split("|")[2].split()[0] == f"{by_hand:.0f}"


@pytest.mark.parametrize("algo, field, value, group", [
    ("robust-ppo-noclip", "gmom_inner_lr", "8e-5", "robust-ppo-noclip (inner lr 8e-05)"),
    ("ppo-noclip", "adam_eps", "0.125", "ppo-noclip (Adam ε 0.125)"),
])
def test_a_stored_record_carries_the_block_sgds_lr_and_adams_eps(tmp_path, algo, field, value, group):
    """The two settings the readings of Alg. 1 differ by reach every record (both keys, the run's values) and
    the record's group."""
    from robustgrad.experiments import records

    fields = (*tiny_point(total=256).fields, (field, (value,)))
    result = run_point(GridPoint("InvertedPendulum-v5", algo, 1, fields), str(tmp_path / "runs"), str(tmp_path / "store"))
    assert result.status == "finished", result.error
    stored = records.read_record(records.record_path(tmp_path / "store", result.name))
    defaults = {"gmom_inner_lr": 1.0, "adam_eps": 1e-5}
    assert {key: stored["config"][key] for key in defaults} == {**defaults, field: float(value)}
    assert records.load_records([records.record_path(tmp_path / "store", result.name)])[0].group == group
