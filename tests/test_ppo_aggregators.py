"""The reference PPO's --aggregator and --log-std-aggregator: optimizers, configs, runs and errors."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from robustgrad import RobustOptimizer
from robustgrad.gmom import ESTIMATORS
from robustgrad.ppo import ConfigError, preset, rundir, validate
from robustgrad.ppo.train import train
from robustgrad.ppo.agent import Actor, Critic, gaussian_log_prob
from robustgrad.ppo.train import make_optimizer, update

ROBUST = [name for name in ESTIMATORS if name != "mean"]


def tiny(run_dir, **overrides):
    values = dict(env="InvertedPendulum-v5", total_steps=256, steps_per_iteration=128, num_minibatches=4,
                  run_dir=str(run_dir))
    return preset("robust-ppo-noclip", **{**values, **overrides})


@pytest.mark.parametrize("aggregator", ROBUST)
@pytest.mark.parametrize("log_std", ["same", "mean"])
def test_each_aggregator_trains_and_its_config_records_it(aggregator, log_std, tmp_path):
    run_dir = train(tiny(tmp_path / "run", aggregator=aggregator, log_std_aggregator=log_std, gmom_blocks=4))
    records = rundir.read_jsonl(run_dir / rundir.METRICS)
    assert [r["iteration"] for r in records] == [1, 2]
    assert all(np.isfinite(r["approx_kl"]) for r in records)
    config = json.loads((run_dir / rundir.CONFIG).read_text())
    assert (config["aggregator"], config["log_std_aggregator"]) == (aggregator, log_std)


def test_the_log_std_takes_the_mean_in_a_group_of_its_own():
    args = preset("robust-ppo-noclip", aggregator="coordinate-median", log_std_aggregator="mean")
    actor = Actor(4, 2).double()
    opt = make_optimizer(args, actor)
    assert isinstance(opt, RobustOptimizer) and opt.estimator == "coordinate-median"
    assert [g.get("estimator") for g in opt.param_groups] == [None, "mean"]
    assert opt.param_groups[1]["params"] == [actor.log_std]
    critic = make_optimizer(args, Critic(4))
    assert len(critic.param_groups) == 1  # the critic has no log-std
    # the step: the log-std's gradient is the minibatch mean, whatever the network's estimator
    obs, action, adv = torch.randn(64, 4, dtype=torch.float64), torch.randn(64, 2, dtype=torch.float64), \
        torch.distributions.StudentT(1.5).sample((64,)).double()
    loss = -gaussian_log_prob(action, actor(obs), actor.log_std) * adv
    mean_grad = torch.autograd.grad(loss.mean(), actor.log_std, retain_graph=True)[0]
    before = actor.log_std.detach().clone()
    update(args, opt, list(actor.parameters()), loss)
    torch.testing.assert_close(actor.log_std.grad, mean_grad)
    assert not torch.equal(before, actor.log_std.detach())


def test_presets_are_unchanged():
    assert preset("robust-ppo-noclip").aggregator == "gmom"
    assert all(preset(algo).log_std_aggregator == "same" for algo in ("ppo", "ppo-noclip", "robust-ppo-noclip"))
    assert preset("ppo").aggregator == preset("ppo-noclip").aggregator == "mean"


@pytest.mark.parametrize("overrides,message", [
    (dict(aggregator="clipped-mean", max_grad_norm=0.5), "--aggregator clipped-mean replaces gradient clipping"),
    (dict(aggregator="trimmed-mean", trim=4), r"--trim 4 does not fit --aggregator trimmed-mean: trim must be an integer with 0 <= trim < num_blocks / 2 "
                                              r"\(num_blocks=8: at most 3\), got 4"),
    (dict(aggregator="clipped-mean", clip_factor=0.0), "--clip-factor 0.0 does not fit --aggregator clipped-mean: clip_factor must be a finite number > 0"),
    (dict(aggregator="mean", log_std_aggregator="mean"), "--log-std-aggregator mean sets the log-std apart"),
    (dict(aggregator="coordinate-median", gmom_blocks=128), r"--gmom-blocks \(128\) exceeds the minibatch size"),
])
def test_bad_combinations_are_refused_by_name(overrides, message):
    with pytest.raises(ConfigError, match=message):
        validate(preset("robust-ppo-noclip", **overrides))


def test_help_lists_the_estimators_and_the_log_std_aggregator():
    out = subprocess.run([str(Path(sys.executable).parent / "robustgrad-ppo"), "--help"], capture_output=True,
                         text=True, timeout=60, env={"COLUMNS": "200", "PATH": ""}).stdout
    assert f"--aggregator {{{','.join(ESTIMATORS)}}}" in out and list(ESTIMATORS)[:5] == [
        "mean", "gmom", "coordinate-median", "trimmed-mean", "clipped-mean"]
    assert "--log-std-aggregator {same,mean}" in out
    assert "--clip-factor" in out and "--trim" in out


def test_make_optimizer_hands_every_option_of_the_config_to_its_optimizers():
    actor = Actor(4, 2)
    plain = make_optimizer(preset("ppo", learning_rate=1e-3, adam_eps=1e-7), actor)
    assert type(plain) is torch.optim.Adam
    assert [(g["lr"], g["eps"]) for g in plain.param_groups] == [(1e-3, 1e-7)]
    assert plain.param_groups[0]["params"] == list(actor.parameters())
    args = preset("robust-ppo-noclip", aggregator="trimmed-mean", gmom_blocks=6, gmom_inner_lr=0.5,
                  gmom_max_iter=7, trim=2, clip_factor=3.0, learning_rate=2e-4, adam_eps=1e-6)
    robust = make_optimizer(args, actor)
    assert isinstance(robust, RobustOptimizer)
    assert (robust.estimator, robust.num_blocks, robust.max_iter, robust.trim, robust.clip_factor) == (
        "trimmed-mean", 6, 7, 2, 3.0)
    outer = robust.optimizer
    assert type(outer) is torch.optim.Adam and [(g["lr"], g["eps"]) for g in outer.param_groups] == [(2e-4, 1e-6)]
    assert outer.param_groups[0]["params"] == list(actor.parameters())
    inner = robust.inner([torch.nn.Parameter(torch.zeros(1))])  # the per-block optimizer: plain SGD (Alg. 1)
    assert type(inner) is torch.optim.SGD and inner.defaults["lr"] == 0.5 and inner.defaults["momentum"] == 0


def _actor_steps(args, steps=4):
    """The reference PPO's actor (HalfCheetah's 17-64-64-6) after ``steps`` updates of the PPO-NoClip surrogate on
    one heavy-tailed batch through :func:`make_optimizer` (the same init and batch for every ``args``)."""
    torch.manual_seed(0)
    actor = Actor(17, 6)
    obs, action = torch.randn(64, 17), torch.randn(64, 6)
    adv = torch.distributions.StudentT(1.5).sample((64,))
    with torch.no_grad():
        old_log_prob = gaussian_log_prob(action, actor(obs), actor.log_std)
    opt = make_optimizer(args, actor)
    for _ in range(steps):
        ratio = (gaussian_log_prob(action, actor(obs), actor.log_std) - old_log_prob).exp()
        update(args, opt, list(actor.parameters()), -ratio * adv)  # Eq. 1 (PPO-NoClip surrogate)
    return torch.cat([p.detach().flatten() for p in actor.parameters()])


@pytest.mark.parametrize("aggregator", ["gmom", "coordinate-median", "trimmed-mean"])
@pytest.mark.parametrize("inner_lr", [8e-5, 3.0])
def test_the_block_sgds_lr_is_adams_eps_divided_by_it(aggregator, inner_lr):
    # Adam(k·g, ε) = Adam(g, ε/k): the block SGD's lr k reaches the update only through Adam's ε
    start = _actor_steps(preset("robust-ppo-noclip", aggregator=aggregator), steps=0)
    scaled = _actor_steps(preset("robust-ppo-noclip", aggregator=aggregator, gmom_inner_lr=inner_lr))
    moved = _actor_steps(preset("robust-ppo-noclip", aggregator=aggregator, adam_eps=1e-5 / inner_lr))
    torch.testing.assert_close(scaled, moved, rtol=1e-5, atol=1e-7)
    # ... and it matters: at k = 8e-5 ε acts as 0.125 and damps the step, at k = 3 it is near Adam's own 1e-5
    plain = _actor_steps(preset("robust-ppo-noclip", aggregator=aggregator))
    step, plain_step = (scaled - start).norm(), (plain - start).norm()
    assert (step < 0.5 * plain_step) if inner_lr < 1 else torch.isclose(step, plain_step, rtol=0.05)
