"""Snapshots and the off-policy protocol replayed from them: the replay equals the in-run probe exactly,
the stages are read from the returns as documented, and errors name what is missing."""

import json

import numpy as np
import pytest

from robustgrad.ppo import offpolicy, preset, rundir, snapshots
from robustgrad.ppo.train import train
from robustgrad.ppo.cli import offpolicy_main

ENV = "InvertedPendulum-v5"


def tiny(algo, run_dir, **overrides):
    """Five iterations of 128 steps in 4 minibatches, 2 epochs per phase, a snapshot every 2 iterations."""
    values = dict(env=ENV, total_steps=5 * 128, steps_per_iteration=128, num_minibatches=4, value_epochs=2,
                  policy_epochs=2, snapshot_every=2, run_dir=str(run_dir))
    return preset(algo, **{**values, **overrides})


def offpolicy_records(run_dir):
    return [r for r in rundir.read_jsonl(run_dir / rundir.TAILS) if r["phase"] == "off-policy"]


@pytest.mark.parametrize("algo,overrides", [("ppo-noclip", {"anneal_lr": True}), ("robust-ppo-noclip", {}),
                                            ("ppo", {"probe": True, "probe_every": 2})])
def test_replay_from_a_snapshot_equals_the_in_run_probe_of_that_iteration(algo, overrides, tmp_path):
    run_dir = train(tiny(algo, tmp_path / "run", probe_offpolicy_at=(3,), **overrides))
    assert snapshots.iterations(run_dir) == [1, 3, 5]
    in_run = offpolicy_records(run_dir)
    assert {r["iteration"] for r in in_run} == {3} and len(in_run) >= 2 * 2 * 4
    replayed = json.loads(json.dumps(offpolicy.replay(run_dir, 3)))  # through JSON, as tails.jsonl stores them
    assert replayed == in_run


def test_a_snapshot_holds_the_state_the_update_starts_from(tmp_path):
    run_dir = train(tiny("robust-ppo-noclip", tmp_path / "run"))
    state = snapshots.load(run_dir, 1)
    batch = state["batch"]
    assert batch["obs"].shape == (128, 4) and batch["actions"].shape == (128, 1)
    assert set(snapshots.BATCH_FIELDS) == set(batch)
    np.testing.assert_allclose(float(batch["advantages"].mean()), 0.0, atol=1e-6)  # normalised Â
    assert "inner" in state["actor_optimizer"] and state["config"]["algo"] == "robust-ppo-noclip"
    # iteration 1's snapshot is taken before any update: the actor is the initial one
    fresh = train(tiny("robust-ppo-noclip", tmp_path / "other", total_steps=128, snapshot_every=1))
    initial = snapshots.load(fresh, 1)["actor"]
    assert all((initial[key] == value).all() for key, value in state["actor"].items())


def test_stages_follow_the_smoothed_returns():
    # flat, a jump, a plateau, a decline: smoothing (9 iterations) must not pick the single spike at 11
    returns = [-100.0] * 10 + [500.0] + [-100.0] * 9 + [100.0] * 20 + [300.0] * 20 + [0.0] * 20
    chosen = offpolicy.stages(returns, available=range(1, 80))
    # smoothed start −100, max 300: half = first iteration whose smoothed return ≥ 100
    assert chosen == {"init": 1, "half": 25, "max": 45}
    # moved to the nearest snapshot, the earlier on a tie
    assert offpolicy.stages(returns, available=[1, 21, 29, 41, 49]) == {"init": 1, "half": 21, "max": 41}
    # no episode finished in the first iterations (None): carried back from the first return
    assert offpolicy.stages([None, None, 0.0, 10.0, 10.0], available=[1, 2, 3, 4, 5])["init"] == 1
    with pytest.raises(ValueError, match="^stages need the run's returns and at least one snapshot iteration$"):
        offpolicy.stages([1.0], available=[])


def hand_stages(returns):
    """The module docstring's stages, by hand: carry forward (the first return back), a centred window of 9."""
    first = next(value for value in returns if value is not None)
    carried, last = [], first
    for value in returns:
        last = last if value is None else value
        carried.append(last)
    smooth = [np.mean(carried[max(0, i - 4): i + 5]) for i in range(len(carried))]
    best = max(range(len(smooth)), key=lambda i: (smooth[i], -i))
    half = next(i for i, value in enumerate(smooth) if value >= smooth[0] + (smooth[best] - smooth[0]) / 2)
    return {"init": 1, "half": half + 1, "max": best + 1}


def test_stages_equal_a_hand_computation_on_random_curves_with_missing_returns():
    rng = np.random.default_rng(0)
    for _ in range(50):
        returns = np.cumsum(rng.normal(0.0, 10.0, 40)).round(1).tolist()
        returns = [None if missing else value for value, missing in zip(returns, rng.random(40) < 0.3)]
        returns[0] = None  # the first iterations finish no episode: the first return is carried back
        assert offpolicy.stages(returns, available=range(1, 41)) == hand_stages(returns)
    # no episode at all: a flat curve, every stage at the start
    assert offpolicy.stages([None] * 12, available=range(1, 13)) == {"init": 1, "half": 1, "max": 1}


def test_measure_stages_writes_each_iteration_once_with_its_stage_names(tmp_path):
    run_dir = train(tiny("ppo-noclip", tmp_path / "run"))
    chosen = offpolicy.measure_stages(run_dir, {"init": 1, "half": 5, "max": 5})
    records = rundir.read_jsonl(run_dir / rundir.OFFPOLICY)
    assert chosen == {"init": 1, "half": 5, "max": 5}
    assert {(r["stage"], r["iteration"]) for r in records} == {("init", 1), ("half+max", 5)}
    # a second call replaces the file (no duplicates)
    offpolicy.measure_stages(run_dir, {"init": 1})
    assert {r["stage"] for r in rundir.read_jsonl(run_dir / rundir.OFFPOLICY)} == {"init"}


def test_measure_stages_reads_the_stages_from_the_runs_returns(tmp_path):
    run_dir = train(tiny("ppo-noclip", tmp_path / "run"))
    returns = [0.0] * 10 + [10.0] * 10  # smoothed: half at iteration 11, max at 15; snapshots 1, 3, 5
    rundir.write_jsonl(run_dir / rundir.METRICS, [{"iteration": i + 1, "episodic_return": value}
                                                  for i, value in enumerate(returns)])
    assert offpolicy.measure_stages(run_dir) == {"init": 1, "half": 5, "max": 5}
    assert {(r["stage"], r["iteration"]) for r in rundir.read_jsonl(run_dir / rundir.OFFPOLICY)} == {
        ("init", 1), ("half+max", 5)}


def test_missing_snapshots_are_named(tmp_path, capsys):
    run_dir = train(tiny("ppo", tmp_path / "run", snapshot_every=0, total_steps=128))
    with pytest.raises(snapshots.SnapshotError, match="--snapshot-every"):
        offpolicy.measure_stages(run_dir)
    with pytest.raises(SystemExit) as exit_info:
        offpolicy_main([str(run_dir)])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.startswith("robustgrad-offpolicy: error:")
    with_snapshots = train(tiny("ppo", tmp_path / "snap", total_steps=3 * 128))
    with pytest.raises(snapshots.SnapshotError, match="snapshots: 1, 3"):
        offpolicy.replay(with_snapshots, 2)


def test_probe_cli_reports_the_stages(tmp_path, capsys):
    run_dir = train(tiny("a2c", tmp_path / "run"))
    offpolicy_main([str(run_dir)])
    out = capsys.readouterr().out
    assert "init: iteration 1" in out and "max: iteration" in out
    offpolicy_main([str(run_dir), "--iteration", "3"])
    assert "iteration-3: iteration 3" in capsys.readouterr().out
    assert {r["stage"] for r in rundir.read_jsonl(run_dir / rundir.OFFPOLICY)} == {"iteration-3"}
