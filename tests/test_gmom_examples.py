"""Smoke runs of the GMOM examples (they are what users copy)."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gmom_regression_beats_the_mean_under_heavy_tailed_noise(tmp_path):
    out = tmp_path / "regression.png"
    curves = load("gmom_regression").main(["--steps", "400", "--seeds", "2", "--out", str(out)])
    assert out.stat().st_size > 10_000
    assert curves["GMOM(SGD)"][-1] < 0.6 * curves["SGD"][-1]


def test_wrap_any_optimizer_checkpoints_and_learns(tmp_path):
    ckpt = tmp_path / "ckpt.pt"
    final = load("wrap_any_optimizer").main(["--steps", "120", "--checkpoint", str(ckpt)])
    saved = torch.load(ckpt, weights_only=True)
    assert set(saved) == {"model", "opt", "sched"} and len(saved["opt"]["inner"]) == 8
    assert final < 0.1


def test_transformer_tails_example_trains_both_models_on_the_fast_path(tmp_path):
    from robustgrad import GradientTailProbe

    example = load("transformer_tails")
    out = tmp_path / "tails.png"
    results = example.main(["--steps", "40", "--batch", "16", "--context", "16", "--probe-every", "20",
                            "--out", str(out)])
    assert out.stat().st_size > 10_000
    for probed, kurtosis, losses in results.values():
        assert probed == [0, 20, 40] and all(k is not None and k > 1.0 for k in kurtosis)
        assert sum(losses[-5:]) < sum(losses[:5])  # it learns
    stream = example.bigram_stream(32, 2000, 0)
    ids = torch.stack([stream[i:i + 17] for i in range(0, 16 * 17, 17)])
    for model in (example.TinyGPT(32, 16), example.WindowMLP(32)):
        probe = GradientTailProbe(model, full=False)
        probe.measure(example.per_sequence_loss(model, ids))
        assert "exact" not in probe._engine.last_routes.values()  # every layer on the one-backward path
        probe.close()


def test_aggregator_replay_reproduces_the_runs_first_iteration(tmp_path):
    """At iteration 1 the run's own aggregator is the run's own update: its KL, and its steps of the action mean
    and of the parameters against the next snapshot's actor; the sensitivity against a loop of backwards."""
    from robustgrad.ppo import preset, rundir, snapshots
    from robustgrad.ppo.train import train

    run = train(preset("ppo-noclip", env="Hopper-v5", total_steps=3 * 2048, snapshot_every=1, seed=3,
                       run_dir=str(tmp_path / "run")))
    recorded = rundir.read_jsonl(run / rundir.METRICS)[0]["approx_kl"]
    out = tmp_path / "replay.json"
    example = load("aggregator_from_snapshot")
    [row] = example.main([str(run), "--iterations", "1", "--out", str(out)])
    assert json.loads(out.read_text())["rows"] == [row]
    assert abs(row["kl/mean"] - recorded) <= 1e-6 * recorded and row["logged_kl"] == recorded
    assert row["kl/gmom"] > 0 and row["kl/gmom"] != row["kl/mean"] and abs(row["dlog_std/gmom"]) < 0.1
    first, second = snapshots.load(run, 1), snapshots.load(run, 2)
    before, after = example.load_actor(first), example.load_actor(second)
    obs = first["batch"]["obs"]
    with torch.no_grad():
        assert row["dlog_std/mean"] == pytest.approx(float((after.log_std - before.log_std).mean()), rel=1e-5)
        assert row["action_std"] == pytest.approx(float(after.log_std.exp().mean()), rel=1e-6)
        step = ((after(obs) - before(obs)) ** 2).sum(1).mean()
        params = sum(((a - b) ** 2).sum() for a, b in zip(after.mean.parameters(), before.mean.parameters()))
    assert row["mean_step/mean"] == pytest.approx(float(step), rel=1e-5)
    assert row["param_step/mean"] == pytest.approx(float(params), rel=1e-5)
    assert row["param_step/gmom"] != pytest.approx(row["param_step/mean"], rel=1e-3)
    squares = []
    for s in obs[:16]:  # ‖∂μ(s)/∂θ‖²_F: one backward per action dimension
        total = 0.0
        for d in range(3):
            grads = torch.autograd.grad(before(s[None])[0, d], list(before.mean.parameters()))
            total += sum(float((g ** 2).sum()) for g in grads)
        squares.append(total)
    assert example.mean_jacobian(before, obs[:16]) == pytest.approx(sum(squares) / 16, rel=1e-5)
    assert row["jacobian"] == pytest.approx(example.mean_jacobian(before, obs), rel=1e-6)


def test_estimators_on_snapshots_match_a_loop_of_per_sample_backwards(tmp_path):
    """Minibatch 0 of a snapshot, by hand, for the network's rows and the log-std's: per-sample gradients from one
    backward each, NumPy's median of the block means and a plain Weiszfeld loop's geometric median, the gap in units
    of the mean's standard error, the skewness by scipy, and Adam's settled steps over the 32 minibatches."""
    import numpy as np
    import scipy.stats

    from robustgrad.ppo import preset, snapshots
    from robustgrad.ppo.train import train
    from robustgrad.ppo.agent import Actor, gaussian_log_prob
    from reference import weiszfeld

    run = train(preset("ppo-noclip", env="Hopper-v5", total_steps=3 * 2048, snapshot_every=1, seed=3,
                       run_dir=str(tmp_path / "run")))
    out = tmp_path / "mechanism.json"
    example = load("estimators_on_snapshots")
    rows, snapshot_rows = example.main([str(run), "--iterations", "2", "--out", str(out)])
    assert len(rows) == 32 and json_rows(out) == rows
    assert len(snapshot_rows) == 1 and json.loads(out.read_text())["snapshots"] == snapshot_rows
    assert json.loads(out.read_text())["format"] == 1
    assert [row["minibatch"] for row in rows] == list(range(32))
    assert all(value == round(value, 4) for row in rows for value in row.values() if isinstance(value, float))
    nested = tmp_path / "a" / "b" / "mechanism.json"  # by default the first, middle and last snapshots: 1, 2 and 3
    every, _ = example.main([str(run), "--out", str(nested)])
    assert len(every) == 96 and every[32:64] == rows and [row["iteration"] for row in every[::32]] == [1, 2, 3]
    assert json_rows(nested) == every
    for part in ("net", "log_std"):  # each estimator with its own options (the clip factors differ)
        assert any(row[f"gap/clipped-mean c=1/{part}"] != row[f"gap/clipped-mean c=2/{part}"] for row in rows)
    state = snapshots.load(run, 2)
    batch = state["batch"]
    actor = Actor(batch["obs"].shape[1], batch["actions"].shape[1])
    actor.load_state_dict(state["actor"])

    def updates(index):  # one backward per sample: the update directions -g_n of the network and the log-std
        net, log_std = list(actor.mean.parameters()), actor.log_std
        samples = {"net": [], "log_std": []}
        for i in index.tolist():
            log_prob = gaussian_log_prob(batch["actions"][i:i + 1], actor(batch["obs"][i:i + 1]), actor.log_std)
            loss = -(log_prob - batch["old_log_prob"][i:i + 1]).exp() * batch["advantages"][i:i + 1]
            *g_net, g_log_std = torch.autograd.grad(loss[0], [*net, log_std])
            samples["net"].append(-torch.cat([g.flatten() for g in g_net]).double().numpy())
            samples["log_std"].append(-g_log_std.double().numpy())
        return {part: np.stack(values) for part, values in samples.items()}

    def block_means(samples):
        return np.stack([block.mean(0) for block in np.array_split(samples, 8)])

    def block_median(samples):
        return np.median(block_means(samples), axis=0)

    def gmom(both):  # one parameter group: the geometric median of the blocks' means of network and log-std together
        points = np.concatenate([block_means(both["net"]), block_means(both["log_std"])], axis=1)
        z = weiszfeld(torch.from_numpy(points)).numpy()
        return {"net": z[:-both["log_std"].shape[1]], "log_std": z[-both["log_std"].shape[1]:]}

    minibatches = [updates(index) for index in torch.randperm(2048, generator=torch.Generator().manual_seed(2)).split(64)]
    row = rows[0]
    for part, summary in (("log_std", np.mean), ("net", lambda gap: np.median(np.abs(gap)))):
        samples = minibatches[0][part]
        se = samples.std(0, ddof=1) / 8.0
        keep = se > 0
        for name, estimate in (("coordinate-median", block_median(samples)), ("gmom", gmom(minibatches[0])[part])):
            gap = (estimate - samples.mean(0))[keep] / se[keep]
            assert row[f"gap/{name}/{part}"] == pytest.approx(summary(gap), abs=2e-3), (name, part)
    assert row["skew/log_std"] == pytest.approx(scipy.stats.skew(minibatches[0]["log_std"], axis=0).mean(), abs=2e-4)
    assert row["skew/net"] == pytest.approx(np.nanmedian(np.abs(scipy.stats.skew(minibatches[0]["net"], axis=0))),
                                            abs=2e-4)
    # Adam's settled step |E g| / sqrt(E g^2) over the 32 minibatches, the coordinate median's over the mean's
    for part, summary in (("log_std", np.mean), ("net", np.median)):
        median, mean = (np.stack([f(s[part]) for s in minibatches]) for f in (block_median, lambda s: s.mean(0)))
        step = np.abs(median.mean(0)) / np.sqrt((median ** 2).mean(0))
        step_0 = np.abs(mean.mean(0)) / np.sqrt((mean ** 2).mean(0))
        keep = (step_0 > 0) & np.isfinite(step)
        assert snapshot_rows[0][f"adam/coordinate-median/{part}"] == pytest.approx(
            summary(step[keep] / step_0[keep]), abs=2e-4), part
        rms_ratio = summary(np.sqrt((median ** 2).mean(0) / (mean ** 2).mean(0))[keep])
        assert snapshot_rows[0][f"rms/coordinate-median/{part}"] == pytest.approx(rms_ratio, abs=2e-4), part
    # --out merges: another snapshot adds its rows, the same snapshot measured again replaces its own
    first_rows, first_snapshot = example.main([str(run), "--iterations", "1", "--out", str(out)])
    assert json_rows(out) == rows + first_rows
    again, again_snapshot = example.main([str(run), "--iterations", "2", "--out", str(out)])
    assert again == rows and json_rows(out) == first_rows + rows
    assert json.loads(out.read_text())["snapshots"] == first_snapshot + again_snapshot


def json_rows(path):
    return json.loads(path.read_text())["rows"]


def test_adam_eps_share_counts_the_coordinates_whose_rms_gradient_is_below_eps(tmp_path, capsys):
    """Adam stepped t times on a constant gradient g has v̂ = g² exactly, so √v̂ < ε is |g| < ε, known per
    coordinate; then a real run's snapshots through the example's command line, merged into an existing file."""
    from robustgrad.ppo import preset, snapshots
    from robustgrad.ppo.agent import Actor
    from robustgrad.ppo.train import make_optimizer, train

    example = load("adam_eps_share")
    actor = Actor(3, 2)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3, eps=0.125)
    grads = {name: torch.linspace(-0.3, 0.3, p.numel()).reshape(p.shape) for name, p in actor.named_parameters()}
    for _ in range(3):
        for name, p in actor.named_parameters():
            p.grad = grads[name].clone()
        opt.step()
    names = [name for name, _ in actor.named_parameters()]
    share = example.eps_share(opt.state_dict(), names)
    layers = {"log_std": ["log_std"], "mean.0": ["mean.0.weight", "mean.0.bias"],
              "mean.2": ["mean.2.weight", "mean.2.bias"], "mean.4": ["mean.4.weight", "mean.4.bias"]}
    assert set(share) == set(layers)
    for layer, members in layers.items():
        g = torch.cat([grads[name].flatten() for name in members])
        assert share[layer] == (int((g.abs() < 0.125).sum()), g.numel())
    robust = make_optimizer(preset("robust-ppo-noclip", adam_eps=0.125), actor)  # the outer Adam inside
    assert example.eps_share({"outer": opt.state_dict(), "inner": [], "num_blocks": 8}, names) == share
    assert example.eps_share(robust.state_dict(), names) == {}  # nothing has stepped yet

    runs = [train(preset(algo, env="Hopper-v5", total_steps=3 * 256, steps_per_iteration=256, num_minibatches=4,
                         snapshot_every=1, run_dir=str(tmp_path / algo), **over))
            for algo, over in (("robust-ppo-noclip", {"gmom_inner_lr": 8e-5}), ("ppo-noclip", {"adam_eps": 0.125}))]
    out = tmp_path / "adam-eps.json"
    out.write_text(json.dumps({"rows": [{"env": "Walker2d-v5", "group": "ppo", "seed": 1, "iteration": 9,
                                         "network": "actor", "layer": "log_std", "coordinates": 6, "below": 0.5}]}))
    rows = example.main([str(run) for run in runs] + ["--out", str(out)])
    assert {row["group"] for row in rows} == {"robust-ppo-noclip (inner lr 8e-05)", "ppo-noclip (Adam ε 0.125)"}
    assert {row["iteration"] for row in rows} == {2, 3}  # the snapshot of iteration 1 precedes the first step
    assert {(row["network"], row["layer"]) for row in rows} == {
        *(("actor", layer) for layer in layers), ("critic", "value.0"), ("critic", "value.2"), ("critic", "value.4")}
    state = snapshots.load(runs[1], 3)
    critic_names = list(state["critic"])
    by_hand = example.eps_share(state["critic_optimizer"], critic_names)["value.0"]
    [row] = [r for r in rows if r["group"].startswith("ppo-noclip") and r["iteration"] == 3 and r["layer"] == "value.0"]
    assert (row["coordinates"], row["below"]) == (by_hand[1], pytest.approx(by_hand[0] / by_hand[1], abs=1e-5))
    assert len(json.loads(out.read_text())["rows"]) == len(rows) + 1  # the other run's row is kept
    written = [row for row in json_rows(out) if row["env"] == "Hopper-v5"]
    key = lambda row: (row["group"], row["iteration"], row["network"], row["layer"])  # noqa: E731
    assert sorted(written, key=key) == sorted(
        ({k: round(v, 5) if isinstance(v, float) else v for k, v in row.items()} for row in rows), key=key)
    nested = tmp_path / "a" / "b" / "adam-eps.json"  # a first run into a file and folders not there yet
    capsys.readouterr()
    assert example.main([str(run) for run in runs] + ["--out", str(nested)]) == rows
    assert capsys.readouterr().out == f"{len(rows)} rows in {nested} ({len(rows)} measured now)\n"
    assert sorted(json_rows(nested), key=key) == sorted(written, key=key)
    with pytest.raises(SystemExit):
        example.main([str(runs[0])])  # --out is required


def test_adam_eps_share_counts_a_parameter_stepped_once_and_skips_only_those_not_stepped():
    from robustgrad.ppo.agent import Actor

    example = load("adam_eps_share")
    actor = Actor(3, 2)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3, eps=0.125)
    for name, p in actor.named_parameters():  # one step, the log-std (the first parameter) without a gradient
        p.grad = None if name == "log_std" else torch.linspace(-0.3, 0.3, p.numel()).reshape(p.shape)
    opt.step()
    share = example.eps_share(opt.state_dict(), [name for name, _ in actor.named_parameters()])
    assert set(share) == {"mean.0", "mean.2", "mean.4"}
    for layer in share:
        g = torch.cat([torch.linspace(-0.3, 0.3, p.numel()) for name, p in actor.named_parameters()
                       if name.startswith(layer + ".")])
        assert share[layer] == (int((g.abs() < 0.125).sum()), g.numel())


@pytest.mark.parametrize("name", ["adam_eps_share", "estimators_on_snapshots"])
def test_the_examples_help_says_what_each_argument_is(name, capsys):
    example = load(name)
    with pytest.raises(SystemExit):
        example.main(["--help"])
    text = f' {" ".join(capsys.readouterr().out.split())} '  # each help a whole run of words, not a part of one
    assert f' {" ".join(example.__doc__.splitlines()[0].split())} ' in text
    helps = {"adam_eps_share": ["runs trained with --snapshot-every", "JSON file of the rows (merged into if it exists)"],
             "estimators_on_snapshots": ["PPO-NoClip run directories with snapshots",
                                         "snapshots to measure (default: the first, middle and last)",
                                         "write the rows here (JSON; merged into an existing file)"]}
    for help_text in helps[name]:
        assert f" {help_text} " in text


@pytest.mark.filterwarnings("ignore:invalid value encountered in divide")  # the mean's 0/0 at coordinate 0, left out
def test_adam_steps_leave_out_the_coordinates_where_the_means_step_is_zero_or_undefined():
    # coordinate 0: the mean's estimates always 0 (rms 0: 0/0); coordinate 1: +1, -1 (rms 1, mean 0: step 0);
    # coordinate 2: the one kept, the estimator's step and rms by hand
    import numpy as np

    example = load("estimators_on_snapshots")
    mean = [np.array([0.0, 1.0, 2.0]), np.array([0.0, -1.0, 4.0])]
    other = [np.array([5.0, 3.0, 1.0]), np.array([5.0, 3.0, 3.0])]
    estimates = {name: {"net": other, "log_std": other} for name in example.ESTIMATES}
    estimates["mean"] = {"net": mean, "log_std": mean}
    out = example.adam_steps(estimates)
    step_0, rms_0 = 3.0 / np.sqrt(10.0), np.sqrt(10.0)  # coordinate 2 of the mean: |E g| / √E g², √E g²
    step, rms = 2.0 / np.sqrt(5.0), np.sqrt(5.0)
    for name in example.ESTIMATES:
        for part in ("net", "log_std"):
            assert out[f"adam/{name}/{part}"] == pytest.approx(step / step_0)
            assert out[f"rms/{name}/{part}"] == pytest.approx(rms / rms_0)
