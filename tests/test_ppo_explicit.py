"""The plain-mean step written out in NumPy (robustgrad.ppo.explicit) against torch autograd's step, the reference:
the same parameters, Adam state, losses and clip fractions to float rounding, on minibatches that reach every
branch (ratios inside and outside the clip, ties at ratio 1, clipped and unclipped values, a clipped gradient norm)."""

import dataclasses

import numpy as np
import pytest
import torch

from robustgrad.ppo import preset
from robustgrad.ppo.agent import Actor, Critic, gaussian_log_prob
from robustgrad.ppo.explicit import supports, value_grad
from robustgrad.ppo.losses import value_loss
from robustgrad.ppo.train import actor_step, critic_step, make_optimizer

OBS, ACT, N = 5, 3, 64

# (preset, overrides): every objective of the plain mean, with the coefficients away from their defaults
CASES = [
    ("ppo", {}),
    ("ppo", dict(ent_coef=0.01, value_coef=0.5, ratio_clip=0.05, value_clip=0.05)),
    ("ppo", dict(max_grad_norm=0.01)),  # the gradient norm is clipped at every step
    ("ppo-noclip", {}),
    ("ppo-noclip", dict(ent_coef=0.03, value_coef=1.5, learning_rate=1e-3)),
    ("a2c", {}),
    ("a2c", dict(ent_coef=0.01, max_grad_norm=None)),
    ("ppo-advclip", dict(anneal_lr=True)),
]


def _minibatches(actor, critic, steps, seed=0):
    """Minibatches whose old log-probs and values are near the networks' own: ratios straddle the clip (the first is
    exactly 1, a tie of Eq. 2's min), values both sides of Eq. 4's clip."""
    g = torch.Generator().manual_seed(seed)
    for k in range(steps):
        obs = torch.randn(N, OBS, generator=g)
        actions = torch.randn(N, ACT, generator=g)
        with torch.no_grad():
            old_log_prob = gaussian_log_prob(actions, actor(obs), actor.log_std)
            old_values = critic(obs)
        if k:
            old_log_prob = old_log_prob + 0.2 * torch.randn(N, generator=g)
            old_values = old_values + 0.2 * torch.randn(N, generator=g)
        targets = old_values + torch.randn(N, generator=g)
        yield obs, actions, old_log_prob, 3.0 * torch.randn(N, generator=g), old_values, targets


def _train(args, steps=25, lr_at=None):
    torch.manual_seed(0)
    actor, critic = Actor(OBS, ACT), Critic(OBS)
    actor_opt, critic_opt = make_optimizer(args, actor), make_optimizer(args, critic)
    policy, value = actor_step(args, actor, actor_opt), critic_step(args, critic, critic_opt)
    reference = Actor(OBS, ACT), Critic(OBS)  # the minibatches come from fixed networks, the same for both paths
    records = []
    for k, (obs, actions, old_log_prob, adv, old_values, targets) in enumerate(_minibatches(*reference, steps)):
        if lr_at is not None:
            for opt in (actor_opt, critic_opt):
                opt.param_groups[0]["lr"] = lr_at(k)
        records.append((*policy(obs, actions, old_log_prob, adv), value(obs, old_values, targets)))
    return actor, critic, actor_opt, critic_opt, records


def _state(optimizer):
    return [
        (float(s["step"]), s["exp_avg"].clone(), s["exp_avg_sq"].clone())
        for s in (optimizer.state[p] for p in optimizer.param_groups[0]["params"])
    ]


@pytest.mark.parametrize("algo, overrides", CASES)
def test_the_written_out_step_equals_autograds(algo, overrides):
    explicit = preset(algo, **overrides)
    autograd = dataclasses.replace(explicit, explicit_update=False)
    lr = lambda k: explicit.learning_rate * (1.0 - k / 30)  # noqa: E731  (a schedule read at every step)
    runs = [_train(args, lr_at=lr if explicit.anneal_lr else None) for args in (explicit, autograd)]
    (actor, critic, actor_opt, critic_opt, records), (ref_actor, ref_critic, ref_aopt, ref_copt, ref_records) = runs
    for ours, ref in ((actor, ref_actor), (critic, ref_critic)):
        for p, q in zip(ours.parameters(), ref.parameters()):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    for ours, ref in ((actor_opt, ref_aopt), (critic_opt, ref_copt)):
        for (step, m, v), (ref_step, ref_m, ref_v) in zip(_state(ours), _state(ref)):
            assert step == ref_step == 25
            torch.testing.assert_close(m, ref_m, rtol=1e-4, atol=1e-7)
            torch.testing.assert_close(v, ref_v, rtol=1e-4, atol=1e-9)
    for (loss, fraction, value), (ref_loss, ref_fraction, ref_value) in zip(records, ref_records):
        np.testing.assert_allclose([loss, value], [ref_loss, ref_value], rtol=1e-5, atol=1e-6)
        assert fraction == ref_fraction and (fraction is None) == (explicit.ratio_clip is None)
    if explicit.ratio_clip is not None:  # the minibatches did reach both sides of the clip
        fractions = [r[1] for r in records]
        assert fractions[0] == 0.0 and max(fractions) > 0.1


def test_the_written_out_step_changes_the_networks_in_place_and_leaves_torchs_adam_able_to_go_on():
    # 10 written-out steps then 10 of torch's own: the same as 20 of torch's (the state is torch's own layout)
    args = preset("ppo", max_grad_norm=None)
    torch.manual_seed(0)
    mixed, ref = Actor(OBS, ACT), Actor(OBS, ACT)
    ref.load_state_dict(mixed.state_dict())
    mixed_opt, ref_opt = make_optimizer(args, mixed), make_optimizer(args, ref)
    weight = mixed.mean[0].weight
    steps = [actor_step(args, mixed, mixed_opt), actor_step(dataclasses.replace(args, explicit_update=False), mixed,
                                                             mixed_opt)]
    ref_step = actor_step(dataclasses.replace(args, explicit_update=False), ref, ref_opt)
    for k, (obs, actions, old_log_prob, adv, _, _) in enumerate(_minibatches(Actor(OBS, ACT), Critic(OBS), 20)):
        before = weight.detach().clone()
        steps[k >= 10](obs, actions, old_log_prob, adv)
        ref_step(obs, actions, old_log_prob, adv)
        assert not torch.equal(weight, before)  # the Parameter itself moved
    assert mixed.mean[0].weight is weight
    for p, q in zip(mixed.parameters(), ref.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    reloaded = torch.optim.Adam(Actor(OBS, ACT).parameters())
    reloaded.load_state_dict(mixed_opt.state_dict())
    assert float(reloaded.state_dict()["state"][0]["step"]) == 20


def test_only_the_plain_mean_with_a_plain_adam_is_written_out():
    actor = Actor(OBS, ACT)
    assert supports(preset("ppo"), make_optimizer(preset("ppo"), actor))
    assert not supports(preset("ppo", explicit_update=False), make_optimizer(preset("ppo"), actor))
    robust = preset("robust-ppo-noclip")
    assert not supports(robust, make_optimizer(robust, actor))
    for options in (dict(weight_decay=0.1), dict(amsgrad=True), dict(maximize=True)):
        assert not supports(preset("ppo"), torch.optim.Adam(actor.parameters(), **options))
    assert not supports(preset("ppo"), torch.optim.SGD(actor.parameters(), lr=0.1))
    two_groups = torch.optim.Adam([{"params": list(actor.mean.parameters())}, {"params": [actor.log_std]}])
    assert not supports(preset("ppo"), two_groups)


@pytest.mark.parametrize("value, old, target", [(1.0, 0.5, 0.875), (0.75, 0.5, 0.0), (0.25, 0.5, 1.0)])
def test_eq4s_kinks_take_torchs_gradient(value, old, target):
    # dyadic values, exact in float32: a tie of the max outside the clip (1.0 - 0.875 = -(0.75 - 0.875)), and a change
    # of exactly +-epsilon (clamp passes the gradient on its bounds, so both branches are the same line there)
    args = preset("ppo", value_clip=0.25, value_coef=1.0)
    values = torch.tensor([value], requires_grad=True)
    old_values, targets = torch.tensor([old]), torch.tensor([target])
    value_loss(args, values, old_values, targets).sum().backward()
    losses, grad = value_grad(args, values.detach().numpy(), old_values.numpy(), targets.numpy())
    np.testing.assert_array_equal(losses, value_loss(args, values, old_values, targets).detach().numpy())
    np.testing.assert_array_equal(grad, values.grad.numpy())
