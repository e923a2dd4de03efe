"""The PPO loop end to end: every preset, determinism, resume, checkpoints, evaluation, and one learning run."""

import dataclasses
import json
import random
import shutil
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from robustgrad.ppo import ALGOS, checkpoints, preset
from robustgrad.ppo.train import train
from robustgrad.ppo import rundir, snapshots
from robustgrad.ppo.cli import eval_main
from robustgrad.ppo.evaluate import evaluate
from robustgrad.ppo.train import TIMING_KEYS

ENV = "InvertedPendulum-v5"
REQUIRED = {"iteration", "global_step", "episodic_return", "episodic_length", "wall_s", "sps", "approx_kl",
            "clip_fraction", "losses/policy_loss", "losses/value_loss"}


def tiny(algo, run_dir, **overrides):
    """Two iterations of 128 steps in 4 minibatches of 32 (GMOM: 8 blocks of 4)."""
    values = dict(env=ENV, total_steps=256, steps_per_iteration=128, num_minibatches=4, run_dir=str(run_dir))
    return preset(algo, **{**values, **overrides})


def metrics(run_dir):
    return rundir.read_jsonl(run_dir / rundir.METRICS)


def without_timings(records):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in records]


@pytest.mark.parametrize("algo", ALGOS)
def test_two_iteration_smoke_run_of_every_preset(algo, tmp_path):
    start = time.perf_counter()
    run_dir = train(tiny(algo, tmp_path / algo, probe=True))
    elapsed = time.perf_counter() - start
    records = metrics(run_dir)
    tails = rundir.read_jsonl(run_dir / rundir.TAILS)
    assert [(r["iteration"], r["network"]) for r in tails] == [(1, "actor"), (1, "critic")]
    assert [r["iteration"] for r in records] == [1, 2]
    assert [r["global_step"] for r in records] == [128, 256]
    assert REQUIRED <= set(records[0])
    assert all(r["approx_kl"] >= 0 for r in records)
    assert (records[0]["clip_fraction"] is None) == (preset(algo).ratio_clip is None)
    for r in records:  # the iteration's time: a rollout, then an update, within its wall time
        assert 0 < r["time/rollout_s"] and 0 < r["time/update_s"]
        assert r["time/rollout_s"] + r["time/update_s"] <= r["wall_s"] and r["sps"] == pytest.approx(128 / r["wall_s"])
    assert sum(r["wall_s"] for r in records) <= elapsed
    checkpoint = torch.load(run_dir / rundir.CHECKPOINT, weights_only=True)
    log_std = checkpoint["actor"]["log_std"].double()  # the policy after the last update
    assert records[-1]["policy/action_std"] == pytest.approx(float(log_std.exp().mean()), rel=1e-6)
    entropy = float((0.5 + 0.5 * np.log(2 * np.pi) + log_std).sum())  # a Gaussian's, by hand
    assert records[-1]["losses/entropy"] == pytest.approx(entropy, rel=1e-6)
    assert checkpoints.CHECKPOINT_KEYS <= set(checkpoint)
    assert checkpoint["iteration"] == 2 and checkpoint["global_step"] == 256
    assert set(checkpoint["normalization"][0]) == {"obs_rms", "return_rms", "discounted_reward"}
    if preset(algo).aggregator == "gmom":
        assert "inner" in checkpoint["actor_optimizer"] and "inner" in checkpoint["critic_optimizer"]
    config = json.loads((run_dir / rundir.CONFIG).read_text())
    assert config["algo"] == algo and config["env"] == ENV
    assert any((run_dir / rundir.TENSORBOARD).iterdir())


def test_advclip_logs_its_threshold(tmp_path):
    record = metrics(train(tiny("ppo-advclip", tmp_path / "a")))[-1]
    assert isinstance(record["advantages/clip_lower"], float)
    assert 0.0 <= record["advantages/clip_fraction"] <= 1.0
    fixed = metrics(train(tiny("ppo-advclip", tmp_path / "b", adv_clip_lower=-0.5)))[-1]
    assert fixed["advantages/clip_lower"] == -0.5


def global_rngs():
    """Python's, NumPy's and torch's global RNG states (code a run calls may draw from any of them)."""
    return random.getstate(), np.random.get_state()[1].tolist(), torch.get_rng_state().tolist()


def test_same_seed_same_metrics_and_global_rngs(tmp_path):
    first = metrics(train(tiny("ppo", tmp_path / "a", num_envs=2)))
    first_rngs = global_rngs()
    second = metrics(train(tiny("ppo", tmp_path / "b", num_envs=2)))
    assert without_timings(first) == without_timings(second) and global_rngs() == first_rngs
    other = metrics(train(tiny("ppo", tmp_path / "c", num_envs=2, seed=2)))
    assert without_timings(first) != without_timings(other)
    assert all(a != b for a, b in zip(global_rngs(), first_rngs))  # each of the three seeded from the run's seed


class Stop(Exception):
    pass


def test_resume_after_an_interruption_continues_without_gap(tmp_path):
    args = tiny("robust-ppo-noclip", tmp_path / "run", total_steps=4 * 128, probe=True, probe_every=1)

    def stop_after_two(record):
        if record["iteration"] == 2:
            raise Stop

    with pytest.raises(Stop):
        train(args, progress=stop_after_two)
    # Simulate a kill between the metrics line of iteration 3 and its checkpoint, with a torn 4th line.
    with open(tmp_path / "run" / rundir.METRICS, "a") as file:
        file.write(json.dumps({"iteration": 3}) + "\n" + '{"iteration": 4, "glob')
    with pytest.raises(rundir.RunDirError, match="--resume"):
        train(args)
    with open(tmp_path / "run" / rundir.TAILS, "a") as file:
        file.write(json.dumps({"iteration": 3, "network": "actor"}) + "\n")
    train(dataclasses.replace(args, resume=True))
    records = metrics(tmp_path / "run")
    assert [r["iteration"] for r in records] == [1, 2, 3, 4]
    tails = rundir.read_jsonl(tmp_path / "run" / rundir.TAILS)
    expected = [(i, network) for i in (1, 2, 3, 4) for network in ("actor", "critic")]
    assert [(r["iteration"], r["network"]) for r in tails] == expected
    reference = metrics(train(dataclasses.replace(args, run_dir=str(tmp_path / "ref"))))
    # Up to the checkpoint the resumed run is the uninterrupted one; afterwards it starts new episodes.
    assert without_timings(records[:2]) == without_timings(reference[:2])


def interrupted(args, after):
    """Train ``args`` until iteration ``after`` is checkpointed, then stop as a kill would."""

    def stop(record):
        if record["iteration"] == after:
            raise Stop

    with pytest.raises(Stop):
        train(args, progress=stop)


def test_a_resumed_run_resets_its_envs_from_a_seed_of_its_own(tmp_path, monkeypatch):
    """A fresh run resets from its seed; a resumed one from a seed derived from (seed, iteration), so that its new
    episodes are not the fresh run's first ones again."""
    import integrations

    seeds, make = [], integrations.make_vector_env

    def recording(*args, **kwargs):
        envs = make(*args, **kwargs)
        reset = envs.reset
        envs.reset = lambda **options: (seeds.append(options.get("seed")), reset(**options))[1]
        return envs

    monkeypatch.setattr(integrations, "make_vector_env", recording)
    args = tiny("ppo", tmp_path / "run", total_steps=3 * 128, seed=4)
    interrupted(args, after=1)
    train(dataclasses.replace(args, resume=True))
    expected = int(np.random.SeedSequence((4, 1)).generate_state(1)[0])
    assert seeds == [4, expected] and expected != 4


def tensorboard(run_dir):
    """The run's TensorBoard scalars, read back as TensorBoard reads them (steps purged on resume left out)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / rundir.TENSORBOARD))
    events.Reload()
    return events


def tensorboard_scalars(run_dir, tag):
    return [(event.step, event.value) for event in tensorboard(run_dir).Scalars(tag)]


def test_tensorboard_holds_one_value_per_step_after_a_kill_between_the_log_and_the_checkpoint(tmp_path):
    args = tiny("ppo", tmp_path / "run", total_steps=3 * 128)
    interrupted(args, after=1)
    first_checkpoint = (tmp_path / "run" / rundir.CHECKPOINT).read_bytes()
    interrupted(dataclasses.replace(args, resume=True), after=2)
    (tmp_path / "run" / rundir.CHECKPOINT).write_bytes(first_checkpoint)  # killed before iteration 2's checkpoint
    train(dataclasses.replace(args, resume=True))
    records = metrics(tmp_path / "run")
    assert [r["iteration"] for r in records] == [1, 2, 3]
    expected = [(r["global_step"], pytest.approx(r["approx_kl"], rel=1e-6)) for r in records]
    assert tensorboard_scalars(tmp_path / "run", "charts/approx_kl") == expected  # the orphaned step 256 purged


def test_the_logs_hold_the_batch_advantages_at_probed_iterations_and_every_metric_in_tensorboard(tmp_path):
    run_dir = train(tiny("ppo-noclip", tmp_path / "run", total_steps=3 * 128, probe=True, probe_every=2,
                         snapshot_every=1))
    saved = rundir.read_jsonl(run_dir / rundir.ADVANTAGES)
    assert [r["iteration"] for r in saved] == [1, 3]  # App. G's histograms: the probed iterations only
    for record in saved:  # the normalised advantages of that iteration's batch, to 4 decimals
        advantages = snapshots.load(run_dir, record["iteration"])["batch"]["advantages"].double().numpy()
        np.testing.assert_allclose(record["advantages"], np.round(advantages, 4), rtol=0, atol=1e-9)
    records = metrics(run_dir)
    events = tensorboard(run_dir)

    def tag(key):  # grouped keys keep their group, the others go under charts/
        return key if "/" in key else f"charts/{key}"

    expected = {tag(key) for r in records for key, value in r.items() if value is not None and key != "iteration"}
    assert set(events.Tags()["scalars"]) == expected and "charts/approx_kl" in expected
    for key in ("approx_kl", "episodic_return", "losses/value_loss", "time/rollout_s"):
        assert [(e.step, e.value) for e in events.Scalars(tag(key))] == [
            (r["global_step"], pytest.approx(r[key], rel=1e-6)) for r in records if r[key] is not None]


def test_resuming_the_same_checkpoint_twice_gives_the_same_run(tmp_path):
    args = tiny("robust-ppo-noclip", tmp_path / "a", total_steps=4 * 128, probe=True, probe_every=1)
    interrupted(args, after=2)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    for name in ("a", "b"):
        train(dataclasses.replace(args, run_dir=str(tmp_path / name), resume=True))
    first, second = metrics(tmp_path / "a"), metrics(tmp_path / "b")
    assert [r["iteration"] for r in first] == [1, 2, 3, 4]
    assert without_timings(first) == without_timings(second)
    assert rundir.read_jsonl(tmp_path / "a" / rundir.TAILS) == rundir.read_jsonl(tmp_path / "b" / rundir.TAILS)


def equal_states(a, b):
    """Nested state dicts (tensors, lists, numbers) equal to the bit."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(equal_states(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(equal_states(x, y) for x, y in zip(a, b))
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    return a == b


def test_snapshots_at_iterations_1_1_plus_p_and_the_explained_variance_of_their_batches_by_hand(tmp_path):
    run_dir = train(tiny("ppo", tmp_path / "run", total_steps=4 * 128, snapshot_every=3))
    assert snapshots.iterations(run_dir) == [1, 4]
    records = metrics(run_dir)
    for iteration in (1, 4):
        batch = snapshots.load(run_dir, iteration)["batch"]
        returns, values = batch["returns"].double().numpy(), batch["values"].double().numpy()
        expected = 1.0 - np.var(returns - values) / np.var(returns)  # the critic's fit before the update
        assert records[iteration - 1]["losses/explained_variance"] == pytest.approx(expected, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("algo", ["ppo", "robust-ppo-noclip"])
def test_a_resumed_run_starts_from_the_checkpoints_state(algo, tmp_path):
    args = tiny(algo, tmp_path / "run", total_steps=3 * 128, snapshot_every=1)
    interrupted(args, after=2)
    checkpoint = torch.load(tmp_path / "run" / rundir.CHECKPOINT, weights_only=True)
    train(dataclasses.replace(args, resume=True))
    # the snapshot of iteration 3 is the state its update starts from: the restored one, after the rollout
    start = snapshots.load(tmp_path / "run", 3)
    for key in ("actor", "critic", "actor_optimizer", "critic_optimizer"):
        assert equal_states(start[key], checkpoint[key]), key
    if algo == "robust-ppo-noclip":
        assert "inner" in start["actor_optimizer"] and len(start["actor_optimizer"]["inner"]) == args.gmom_blocks
    # torch's RNG: the checkpoint's state, then the rollout's one noise draw of [T, E, A]
    torch.set_rng_state(checkpoint["rng"]["torch"])
    torch.randn(128, 1, 1)
    assert torch.equal(torch.get_rng_state(), start["torch_rng"])
    # normalisation statistics: the checkpoint's, plus iteration 3's 128 steps and its resets (and the resume's)
    after = torch.load(tmp_path / "run" / rundir.CHECKPOINT, weights_only=True)["normalization"][0]
    before = checkpoint["normalization"][0]
    resets = metrics(tmp_path / "run")[2]["episodes"] + 1
    for stats in ("obs_rms", "return_rms"):
        added = float(after[stats]["count"]) - float(before[stats]["count"])
        assert 128 <= added <= 128 + resets, (stats, added)


def test_probe_records_the_app_e_protocol(tmp_path):
    args = tiny("ppo-noclip", tmp_path / "noclip", probe=True, probe_every=1, probe_offpolicy_at=(2,),
                value_epochs=2, policy_epochs=2)
    tails = rundir.read_jsonl(train(args) / rundir.TAILS)
    on_policy = [r for r in tails if r["phase"] == "on-policy"]
    assert [(r["iteration"], r["network"], r["variant"]) for r in on_policy] == [
        (1, "actor", "update"), (1, "critic", "update"), (2, "actor", "update"), (2, "critic", "update")]
    actor = on_policy[0]
    assert actor["n"] == 32 and actor["kurtosis"] > 0 and "advantage/neg/kurtosis" in actor
    assert "ratio/kurtosis" not in actor  # the first step's ratios are exactly 1: no tail to measure
    assert not any(key.startswith("ratio/pos/") for key in actor)  # ratios are positive: no sign split
    off_policy = [r for r in tails if r["phase"] == "off-policy"]
    for network, heuristic in (("actor", "ratio-clip"), ("critic", "value-clip")):
        for variant in ("update", heuristic, f"{heuristic}+grad-clip"):
            steps = [r["step"] for r in off_policy if r["network"] == network and r["variant"] == variant]
            assert steps == list(range(8)), (network, variant)  # 2 epochs x 4 minibatches, every step
    assert all(r["iteration"] == 2 for r in off_policy)
    assert any("ratio/kurtosis" in r for r in off_policy if r["network"] == "actor" and r["step"] > 0)
    # The analysis does not touch training: the same run without the probe logs the same metrics.
    unprobed = dataclasses.replace(args, probe=False, probe_offpolicy_at=(), run_dir=str(tmp_path / "plain"))
    assert without_timings(metrics(train(unprobed))) == without_timings(metrics(tmp_path / "noclip"))
    # PPO's own runs have no progressive analysis (their losses are already clipped).
    clipped = tiny("ppo", tmp_path / "ppo", probe_offpolicy_at=(1,), value_epochs=1, policy_epochs=1)
    assert {r["variant"] for r in rundir.read_jsonl(train(clipped) / rundir.TAILS)} == {"update"}


@pytest.mark.parametrize("algo", ["ppo", "robust-ppo-noclip"])
def test_a_resumed_annealed_run_keeps_the_uninterrupted_runs_lr_at_every_iteration(algo, tmp_path):
    n = 4
    args = tiny(algo, tmp_path / "run", total_steps=n * 128, anneal_lr=True, snapshot_every=1)
    interrupted(args, after=2)
    checkpoint = torch.load(tmp_path / "run" / rundir.CHECKPOINT, weights_only=True)
    train(dataclasses.replace(args, resume=True))
    resumed = metrics(tmp_path / "run")
    reference = metrics(train(dataclasses.replace(args, run_dir=str(tmp_path / "ref"))))
    by_hand = [args.learning_rate * (1 - (i - 1) / n) for i in range(1, n + 1)]
    assert [r["learning_rate"] for r in resumed] == [r["learning_rate"] for r in reference] == pytest.approx(by_hand)
    assert without_timings(resumed[:2]) == without_timings(reference[:2])
    for iteration in (3, 4):  # every group of both optimizers at the iteration's lr, in the resumed run and the other
        for name in ("actor_optimizer", "critic_optimizer"):
            for run_dir in (tmp_path / "run", tmp_path / "ref"):
                groups = outer(snapshots.load(run_dir, iteration)[name])["param_groups"]
                assert [g["lr"] for g in groups] == pytest.approx([by_hand[iteration - 1]] * len(groups))
    start = snapshots.load(tmp_path / "run", 3)  # the restored optimizer state itself, the lr aside
    for name in ("actor_optimizer", "critic_optimizer"):
        for state in (start[name], checkpoint[name]):
            for group in outer(state)["param_groups"]:
                del group["lr"]
        assert equal_states(start[name], checkpoint[name]), name


def outer(state):
    """The torch optimizer's state dict within a RobustOptimizer's (or the plain one's itself)."""
    return state.get("outer", state)


def test_resume_refuses_a_different_config(tmp_path):
    train(tiny("ppo", tmp_path / "run"))
    with pytest.raises(rundir.RunDirError, match="seed=1"):
        train(tiny("ppo", tmp_path / "run", seed=5, resume=True))


def test_evaluate_a_saved_run(tmp_path, capsys):
    run_dir = train(tiny("ppo", tmp_path / "run"))
    result = evaluate(run_dir, episodes=2)
    assert result["episodes"] == 2 and len(result["returns"]) == 2
    assert evaluate(run_dir, episodes=2) == result  # mean actions, frozen statistics: deterministic
    eval_main([str(run_dir), "--episodes", "2"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(last)["mean_return"] == pytest.approx(result["mean_return"])


LEARNED = 900
"""Final performance (mean return of the last 3 iterations) that a learned InvertedPendulum-v5 policy reaches within
30k steps. Measured (40k steps, this machine): ppo seeds 1 and 2, robust-ppo-noclip seeds 1 and 2, ppo-advclip
seed 1 all reach the maximum 1000 by iteration 9–11 and hold it to iteration 19; the margin allows one short
episode among the last iterations' dozens. A policy that collapses after a peak, or never learns, is far below."""


def final_performance(run_dir, last=3):
    returns = [r["episodic_return"] for r in metrics(run_dir)]
    assert all(value is not None for value in returns[-last:])
    return sum(returns[-last:]) / last


@pytest.mark.slow
@pytest.mark.parametrize("algo,seed", [("ppo", 2), ("robust-ppo-noclip", 1), ("robust-ppo-noclip", 2),
                                       ("ppo-advclip", 1)])
def test_final_performance_on_inverted_pendulum(algo, seed, tmp_path):
    run_dir = train(preset(algo, env=ENV, total_steps=30_000, seed=seed, run_dir=str(tmp_path / "ip")))
    assert metrics(run_dir)[-1]["global_step"] <= 30_000
    assert final_performance(run_dir) >= LEARNED, [r["episodic_return"] for r in metrics(run_dir)]


def test_ppo_resumed_after_it_learned_goes_on_where_it_stopped(tmp_path):
    """ppo, seed 1, killed after iteration 12 (a learned policy by then) and resumed: the first iteration after the
    resume performs like the last one before it (a fresh policy returns ~10), and the run ends learned. In the
    default suite (~30 s): a PPO that learns and then collapses fails it."""
    args = preset("ppo", env=ENV, total_steps=30_000, seed=1, run_dir=str(tmp_path / "ip"))
    interrupted(args, after=12)
    before = metrics(tmp_path / "ip")[-1]["episodic_return"]
    assert before >= LEARNED
    train(dataclasses.replace(args, resume=True))
    records = metrics(tmp_path / "ip")
    assert records[12]["iteration"] == 13 and records[12]["episodic_return"] >= 0.5 * before
    assert final_performance(tmp_path / "ip") >= LEARNED


def test_a_config_round_trips_through_json_and_unknown_options_are_named():
    args = preset("robust-ppo-noclip", env="Hopper-v5", probe_offpolicy_at=(1, 37, 70), seed=4)
    stored = json.loads(json.dumps(rundir.config_to_dict(args)))  # as config.json holds it: a list
    assert stored["probe_offpolicy_at"] == [1, 37, 70]
    assert rundir.config_from_dict(stored) == args
    older = {k: v for k, v in stored.items() if k != "probe_offpolicy_at"}  # a config from before the option
    assert rundir.config_from_dict(older).probe_offpolicy_at == ()
    with pytest.raises(rundir.RunDirError) as error:
        rundir.config_from_dict({**stored, "zeta": 1, "alpha": 2})
    assert str(error.value) == "config.json has unknown options alpha, zeta"


def test_the_default_run_dir_names_env_algo_and_seed():
    args = preset("ppo", env="dm_control/cheetah-run-v0", seed=3)
    assert rundir.resolve_run_dir(args) == Path("runs") / "dm_control-cheetah-run-v0__ppo__3"


def test_read_config_says_what_is_wrong(tmp_path):
    with pytest.raises(rundir.RunDirError) as error:
        rundir.read_config(tmp_path)
    assert str(error.value) == f"{tmp_path} holds no run (no config.json)"
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(rundir.RunDirError, match=f"^cannot read {tmp_path / 'config.json'}: Expecting property name"):
        rundir.read_config(tmp_path)
    (tmp_path / "config.json").write_text("[1, 2]")
    with pytest.raises(rundir.RunDirError) as error:
        rundir.read_config(tmp_path)
    assert str(error.value) == f"{tmp_path / 'config.json'} is not a JSON object"


def test_read_jsonl_skips_unreadable_lines_and_keeps_the_rest(tmp_path):
    path = tmp_path / "log.jsonl"
    path.write_text('{"iteration": 1}\n{"iteration": 2, "torn\n[3]\n{"iteration": 4}\n{"iteration": 5, "x')
    assert rundir.read_jsonl(path) == [{"iteration": 1}, {"iteration": 4}]


def test_atomic_write_writes_a_hidden_temporary_beside_the_target_and_replaces_it(tmp_path):
    target, seen = tmp_path / "config.json", []

    def write(file):
        seen.extend(p.name for p in tmp_path.iterdir())  # the temporary file, while it is written
        file.write(b"{}")

    rundir.atomic_write(target, write)
    (name,) = seen
    assert name.startswith(".config.json.") and name.endswith(".tmp")  # a kill leaves a file named after its target
    assert [p.name for p in tmp_path.iterdir()] == ["config.json"] and target.read_bytes() == b"{}"


def test_atomic_write_that_fails_reraises_and_leaves_the_target_and_no_temporary(tmp_path):
    target = tmp_path / "checkpoint.pt"
    target.write_bytes(b"old")

    def write(file):
        file.write(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        rundir.atomic_write(target, write)
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"] and target.read_bytes() == b"old"


def test_prepare_run_dir_names_every_difference_and_records_a_new_total(tmp_path):
    args = tiny("ppo", tmp_path / "run")
    run_dir = rundir.prepare_run_dir(args)
    with pytest.raises(rundir.RunDirError) as error:
        rundir.prepare_run_dir(dataclasses.replace(args, seed=5, env="Hopper-v5", resume=True))
    assert str(error.value) == (f"{run_dir} holds a different run: env='{ENV}' (given 'Hopper-v5'); "
                                "seed=1 (given 5)")
    stored = json.loads((run_dir / rundir.CONFIG).read_text())
    (run_dir / rundir.CONFIG).write_text(json.dumps({**stored, "zeta": 1}))  # an option only the stored run has
    with pytest.raises(rundir.RunDirError, match=r"holds a different run: zeta=1 \(given None\)$"):
        rundir.prepare_run_dir(dataclasses.replace(args, resume=True))
    (run_dir / rundir.CONFIG).write_text(json.dumps(stored))
    rundir.prepare_run_dir(dataclasses.replace(args, resume=True))
    assert (run_dir / rundir.CONFIG).read_text() == json.dumps(stored)  # the same total: config.json left alone
    resumed = dataclasses.replace(args, resume=True, total_steps=512)
    assert rundir.prepare_run_dir(resumed) == run_dir
    assert (run_dir / rundir.CONFIG).read_text() == json.dumps(stored)  # not before train() checked the total
    rundir.record_total(run_dir, resumed)
    assert rundir.read_config(run_dir) == {**stored, "total_steps": 512, "resume": True}


def test_a_finished_run_resumed_at_its_total_stays_as_it_is_and_a_smaller_total_changes_nothing(tmp_path):
    run_dir = train(tiny("ppo", tmp_path / "run"))
    files = {name: (run_dir / name).read_bytes() for name in (rundir.CONFIG, rundir.METRICS, rundir.CHECKPOINT)}
    assert train(tiny("ppo", run_dir, resume=True)) == run_dir  # 2 of 2 iterations done: nothing to run
    with pytest.raises(rundir.RunDirError) as error:
        train(tiny("ppo", run_dir, resume=True, total_steps=128))
    assert str(error.value) == (f"{run_dir} already holds 256 steps; --total-steps 128 is fewer: pass a larger "
                                f"total to continue it")
    assert {name: (run_dir / name).read_bytes() for name in files} == files  # config.json still says 256


def test_prepare_run_dir_takes_a_new_or_empty_directory_and_refuses_anything_else(tmp_path):
    nested = tmp_path / "a" / "b" / "run"
    assert rundir.prepare_run_dir(tiny("ppo", nested)) == nested and (nested / rundir.CONFIG).exists()
    (tmp_path / "empty").mkdir()
    assert rundir.prepare_run_dir(tiny("ppo", tmp_path / "empty")) == tmp_path / "empty"
    for name, make in (("full", lambda p: (p.mkdir(), (p / "notes.txt").write_text("mine"))),
                       ("file", lambda p: p.write_text("mine"))):
        make(tmp_path / name)
        with pytest.raises(rundir.RunDirError) as error:
            rundir.prepare_run_dir(tiny("ppo", tmp_path / name))
        expected = f"{tmp_path / name} exists and holds no run (no config.json); choose another --run-dir"
        assert str(error.value) == expected
    assert (tmp_path / "full" / "notes.txt").read_text() == "mine" and not (tmp_path / "full" / rundir.CONFIG).exists()


def test_config_json_has_one_option_per_line_sorted_so_two_runs_diff_line_by_line(tmp_path):
    lines = (rundir.prepare_run_dir(tiny("ppo", tmp_path / "run")) / rundir.CONFIG).read_text().splitlines()
    assert lines[0] == "{" and lines[-1] == "}"
    keys = [line.split('"')[1] for line in lines[1:-1]]
    assert all(line.startswith('  "') for line in lines[1:-1]) and keys == sorted(keys)
    assert set(keys) == {field.name for field in dataclasses.fields(rundir.Args)}


def test_truncate_jsonl_keeps_records_up_to_the_iteration_and_those_without_one(tmp_path):
    path = tmp_path / "log.jsonl"
    rundir.write_jsonl(path, [{"note": "header"}, {"iteration": 1}, {"iteration": 2}])
    rundir.truncate_jsonl(path, 1)
    assert rundir.read_jsonl(path) == [{"note": "header"}, {"iteration": 1}]
    rundir.truncate_jsonl(path, 0)  # a resume that finds no checkpoint
    assert rundir.read_jsonl(path) == [{"note": "header"}]
    rundir.truncate_jsonl(tmp_path / "absent.jsonl", 0)
    assert not (tmp_path / "absent.jsonl").exists()


class Foreign:
    """A class that a weights-only load refuses to build (unpickling it could run code)."""


def _write_zip(path):
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("x", "a zip archive, but not torch.save's")


def test_load_checkpoint_says_what_is_wrong_and_runs_no_foreign_code(tmp_path):
    path = tmp_path / "checkpoint.pt"
    assert checkpoints.load_checkpoint(path) is None
    state = {key: 0 for key in checkpoints.CHECKPOINT_KEYS} | {"format": checkpoints.CHECKPOINT_FORMAT}
    torch.save(state, path)
    assert checkpoints.load_checkpoint(path) == state
    fix = "delete it to restart the run"
    cases = [
        (lambda: path.write_bytes(b"\x80\x04not a checkpoint"),
         f"corrupt checkpoint {path} (not a torch.save archive); {fix}"),
        (lambda: torch.save(state | {"extra": Foreign()}, path), f"corrupt checkpoint {path} (UnpicklingError); {fix}"),
        (lambda: _write_zip(path), f"corrupt checkpoint {path} (RuntimeError); {fix}"),
        (lambda: torch.save({"actor": 0}, path), f"{path} is not a robustgrad-ppo checkpoint (missing keys)"),
        (lambda: torch.save(state | {"format": 99}, path),
         f"{path} has checkpoint format 99, expected {checkpoints.CHECKPOINT_FORMAT}"),
    ]
    for damage, message in cases:
        damage()
        with pytest.raises(checkpoints.CheckpointError) as error:
            checkpoints.load_checkpoint(path)
        assert str(error.value) == message
