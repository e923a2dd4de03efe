"""The reference PPO's glue (ppo/train.py) against hand computations: the gradient-norm clip, the lr annealing, the
critic's targets under advantage clipping, the KL's direction, a constant-advantage batch, and the run's env
options in its wrapper stack."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from robustgrad.advantages import AdvantageClipping, gae
from robustgrad.ppo import preset, rundir, snapshots
from robustgrad.ppo.train import train
from robustgrad.ppo.agent import Actor, Critic, gaussian_log_prob
from robustgrad.ppo.config import ConfigError
from robustgrad.ppo.train import (Batch, Rollout, anneal_learning_rate, make_batch, make_envs, make_optimizer,
                                  minibatches, policy_phase, update)


def actor_loss(actor, n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs, action = torch.randn(n, 4, generator=g), torch.randn(n, 2, generator=g)
    adv = 10.0 * torch.randn(n, generator=g)
    return lambda: -gaussian_log_prob(action, actor(obs), actor.log_std) * adv


@pytest.mark.parametrize("max_grad_norm", [1e-3, 1e3])
def test_the_step_takes_the_mean_gradient_scaled_to_max_grad_norm(max_grad_norm):
    args = preset("ppo", max_grad_norm=max_grad_norm)
    actor = Actor(4, 2)
    loss = actor_loss(actor)
    params = list(actor.parameters())
    mean = torch.autograd.grad(loss().mean(), params)
    norm = float(np.sqrt(sum(float((g.double() ** 2).sum()) for g in mean)))  # by hand, not clip_grad_norm_
    scale = min(1.0, max_grad_norm / norm)
    assert (scale < 1.0) == (max_grad_norm < 1.0)  # the small bound clips, the large one does not
    update(args, make_optimizer(args, actor), params, loss())
    for p, g in zip(params, mean):
        torch.testing.assert_close(p.grad, g * scale, rtol=1e-5, atol=1e-9)


def test_annealing_sets_every_groups_lr_by_hand_at_iterations_1_2_and_n():
    args = preset("robust-ppo-noclip", anneal_lr=True, log_std_aggregator="mean", learning_rate=8e-5)
    optimizers = [make_optimizer(args, Actor(4, 2)), make_optimizer(args, Critic(4))]
    n = 50
    for iteration, lr in ((1, 8e-5), (2, 8e-5 * 49 / 50), (n, 8e-5 / 50)):
        anneal_learning_rate(args, optimizers, iteration, n)
        assert [g["lr"] for opt in optimizers for g in opt.param_groups] == pytest.approx([lr] * 3, rel=1e-12)


def test_the_loop_anneals_before_each_rollout(tmp_path):
    args = preset("ppo", env="InvertedPendulum-v5", total_steps=3 * 128, steps_per_iteration=128, num_minibatches=4,
                  anneal_lr=True, run_dir=str(tmp_path / "run"))
    checkpoint = torch.load(train(args) / rundir.CHECKPOINT, weights_only=True)
    for name in ("actor_optimizer", "critic_optimizer"):  # iteration 3 of 3 ran at lr (1 - 2/3)
        assert checkpoint[name]["param_groups"][0]["lr"] == pytest.approx(3e-4 / 3, rel=1e-12)


def rollout(num_steps=256, obs_dim=3, act_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    buf = Rollout(num_steps, 1, obs_dim, act_dim)
    buf.obs.copy_(torch.from_numpy(rng.normal(size=(num_steps, 1, obs_dim)).astype(np.float32)))
    buf.actions.copy_(torch.from_numpy(rng.normal(size=(num_steps, 1, act_dim)).astype(np.float32)))
    buf.rewards[:] = rng.standard_t(2, size=(num_steps, 1)) * 3.0  # heavy tails: some advantages far below
    buf.terminated[100] = True
    return buf, rng.normal(size=(1, obs_dim)).astype(np.float32)


def gae_by_hand(rewards, values, next_values, terminated, gamma, lam):
    advantages, running = np.zeros_like(rewards), 0.0
    for t in reversed(range(len(rewards))):
        alive = 0.0 if terminated[t] else 1.0
        delta = rewards[t] + gamma * alive * next_values[t] - values[t]
        running = delta + gamma * lam * alive * running
        advantages[t] = running
    return advantages


@pytest.mark.parametrize("gamma, gae_lambda", [(0.99, 0.95), (0.9, 0.5)])  # the defaults, and others
def test_critic_targets_use_the_unclipped_advantages_and_the_actor_the_clipped_ones(gamma, gae_lambda):
    args = preset("ppo-advclip", adv_clip_lower=-1.0, gamma=gamma, gae_lambda=gae_lambda)
    actor, critic = Actor(3, 2), Critic(3)
    buf, next_obs = rollout()
    batch, _ = make_batch(args, actor, critic, buf, next_obs, AdvantageClipping(gae, lower=-1.0))
    with torch.no_grad():
        values = critic(buf.obs[:, 0]).double().numpy()
        next_values = np.append(values[1:], critic(torch.from_numpy(next_obs)).double().numpy())
    advantages = gae_by_hand(buf.rewards[:, 0].astype(np.float64), values, next_values, buf.terminated[:, 0],
                             args.gamma, args.gae_lambda)
    clipped = np.maximum(advantages, -1.0)
    assert 0.05 < np.mean(advantages < -1.0) < 0.95  # the threshold clips some, not all
    np.testing.assert_allclose(batch.returns.numpy(), advantages + values, rtol=1e-4, atol=1e-4)
    normalised = (clipped - clipped.mean()) / (clipped.std(ddof=1) + 1e-8)
    np.testing.assert_allclose(batch.advantages.numpy(), normalised, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("reward", [0.5, 0.7])
def test_a_constant_advantage_batch_gives_finite_advantages(reward):
    """0.5: the float32 mean is exact, the std 0, and the epsilon turns 0 / 0 into 0; 0.7: the mean is off by a
    rounding (std ~1e-7), and the result is finite."""
    args = preset("ppo", gamma=0.0)
    actor, critic = Actor(3, 2), Critic(3)
    with torch.no_grad():
        for p in critic.parameters():
            p.zero_()  # V = 0 everywhere: with γ = 0 every advantage is the (constant) reward
    buf, next_obs = rollout()
    buf.rewards[:] = reward
    buf.terminated[:] = False
    batch, _ = make_batch(args, actor, critic, buf, next_obs, None)
    assert torch.isfinite(batch.advantages).all()
    assert batch.advantages.abs().max() < 1.0
    if reward == 0.5:
        assert torch.equal(batch.advantages, torch.zeros_like(batch.advantages))


def test_approx_kl_is_kl_of_the_sampling_policy_from_the_updated_one(tmp_path):
    run = train(preset("ppo-noclip", env="InvertedPendulum-v5", total_steps=128, steps_per_iteration=128,
                       num_minibatches=4, snapshot_every=1, run_dir=str(tmp_path / "run")))
    recorded = rundir.read_jsonl(run / rundir.METRICS)[0]["approx_kl"]
    state = snapshots.load(run, 1)
    checkpoint = torch.load(run / rundir.CHECKPOINT, weights_only=True)
    obs = state["batch"]["obs"]
    old, new = Actor(obs.shape[1], 1), Actor(obs.shape[1], 1)
    old.load_state_dict(state["actor"])
    new.load_state_dict(checkpoint["actor"])
    with torch.no_grad():
        p = torch.distributions.Normal(old(obs), old.log_std.exp())
        q = torch.distributions.Normal(new(obs), new.log_std.exp())
        forward = torch.distributions.kl_divergence(p, q).sum(-1).mean()
        backward = torch.distributions.kl_divergence(q, p).sum(-1).mean()
    assert recorded == pytest.approx(float(forward), rel=1e-4)
    assert abs(float(backward) - float(forward)) > 1e-3 * float(forward)  # the direction is visible here


def test_an_epochs_minibatches_are_contiguous_equal_slices_of_the_permuted_batch():
    n, k = 12, 3
    permutation = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    a, b = torch.arange(n) * 10, torch.arange(2 * n).reshape(n, 2)
    parts = list(minibatches(permutation, k, a, b))
    assert len(parts) == k
    for i, (mb_a, mb_b) in enumerate(parts):
        rows = permutation[i * (n // k):(i + 1) * (n // k)]
        torch.testing.assert_close(mb_a, a[rows])
        torch.testing.assert_close(mb_b, b[rows])


class RatioCounter:
    """A prober that counts, before each actor step, the minibatch's |ρ − 1| > ε at the actor's current weights."""

    def __init__(self, actor, eps):
        self.actor, self.eps, self.fractions = actor, eps, []

    def before_actor_step(self, step, obs, actions, old_log_prob, advantages):
        with torch.no_grad():
            ratio = torch.exp(gaussian_log_prob(actions, self.actor(obs), self.actor.log_std) - old_log_prob)
        self.fractions.append(((ratio - 1.0).abs() > self.eps).double().mean().item())


def test_the_policy_phase_reports_each_steps_fraction_of_ratios_outside_the_clip():
    args = preset("ppo", ratio_clip=0.05, policy_epochs=3, num_minibatches=4, learning_rate=3e-3)
    torch.manual_seed(0)
    actor, n = Actor(4, 2), 256
    with torch.no_grad():
        obs = torch.randn(n, 4)
        actions = actor(obs) + torch.randn(n, 2)
        old_log_prob = gaussian_log_prob(actions, actor(obs), actor.log_std)
    batch = Batch(obs, actions, old_log_prob, torch.randn(n), torch.zeros(n), torch.zeros(n))
    counter = RatioCounter(actor, args.ratio_clip)
    losses, fractions = policy_phase(args, actor, make_optimizer(args, actor), batch, counter)
    assert len(losses) == len(fractions) == len(counter.fractions) == 12
    assert counter.fractions[0] == 0.0 and max(counter.fractions) > 0.1  # ρ = 1 at first, then leaves the clip
    np.testing.assert_allclose([float(f) for f in fractions], counter.fractions, atol=1e-6)


def wrapper_settings(env):
    """The normalising and clipping wrappers of one env's stack, outermost first, with their constructor's options."""
    names = ("ClipReward", "NormalizeReward", "ClipObservation", "NormalizeObservation")
    found = []
    while isinstance(env, gym.Wrapper):
        if type(env).__name__ in names:
            found.append((type(env).__name__, dict(getattr(env, "_saved_kwargs", {}))))
        env = env.env
    return found


def test_the_runs_normalisation_options_reach_every_env_of_its_stack():
    args = preset("ppo", env="Hopper-v5", num_envs=2, obs_clip=0.5, gamma=0.9, reward_clip=0.3, seed=3)
    envs = make_envs(args, "Hopper-v5")
    for env in envs.envs:
        assert wrapper_settings(env) == [
            ("ClipReward", {"min_reward": -0.3, "max_reward": 0.3}),
            ("NormalizeReward", {"gamma": 0.9, "epsilon": 1e-8}),
            ("ClipObservation", {"bound": 0.5}), ("NormalizeObservation", {"epsilon": 1e-8})]
    envs.reset(seed=3)
    observations, rewards = [], []
    for _ in range(40):
        obs, reward, *_ = envs.step(envs.action_space.sample())
        observations.append(obs)
        rewards.append(reward)
    assert np.abs(observations).max() == np.float32(0.5) and np.abs(rewards).max() == 0.3  # both clip
    envs.close()
    raw = make_envs(preset("ppo", env="Hopper-v5", normalize_obs=False, normalize_reward=False), "Hopper-v5")
    assert wrapper_settings(raw.envs[0]) == []
    raw.close()


def test_a_discrete_task_is_refused_with_what_the_policy_needs():
    with pytest.raises(ConfigError) as info:
        make_envs(preset("ppo", env="CartPole-v1"), "CartPole-v1")
    assert str(info.value) == ("CartPole-v1 has a Discrete action space; the Gaussian policy needs a continuous (Box) "
                               "one")
