"""Each preset's losses equal the paper's equations on fixed tensors (Eq. 1–4, A2C), clipping branches hit."""

import math

import pytest
import torch

from robustgrad.ppo import ALGOS, preset
from robustgrad.ppo.agent import Actor, Critic, gaussian_entropy, gaussian_kl, gaussian_log_prob
from robustgrad.ppo.losses import (
    a2c_policy_loss,
    clipped_surrogate_loss,
    clipped_value_loss,
    policy_loss,
    ratio_surrogate_loss,
    value_loss,
    value_regression_loss,
)

# ratio ρ and advantage Â; the comments name the branch of Eq. 2's min that each sample takes (ε = 0.2).
RATIO = torch.tensor([0.5, 1.0, 1.5, 1.5, 0.5])
ADV = torch.tensor([1.0, 2.0, 1.0, -1.0, -1.0])
EQ1 = torch.tensor([-0.5, -2.0, -1.5, 1.5, 0.5])  # -ρÂ
EQ2 = torch.tensor([
    -0.5,  # ρ < 1-ε, Â > 0: unclipped term is the min
    -2.0,  # inside the range
    -1.2,  # ρ > 1+ε, Â > 0: clipped (1.2 · 1)
    1.5,  # ρ > 1+ε, Â < 0: unclipped (-1.5) is the min, the pessimistic bound
    0.8,  # ρ < 1-ε, Â < 0: clipped (0.8 · -1)
])

# V_θ, V_θ(t-1) and V_trg for Eq. 3/4 (ε = 0.2).
VALUES = torch.tensor([1.5, 1.0, 2.1, 0.5])
OLD_VALUES = torch.tensor([1.0, 1.5, 2.0, 0.0])
TARGETS = torch.tensor([2.0, 1.0, 3.0, -1.0])
EQ3 = torch.tensor([0.25, 0.0, 0.81, 2.25])
EQ4 = torch.tensor([
    0.64,  # V moved +0.5, clipped to 1.2: (1.2-2)^2 > (1.5-2)^2
    0.09,  # clipped to 1.3: (1.3-1)^2 > 0
    0.81,  # inside the band: both terms equal
    2.25,  # clipped to 0.2: (0.2+1)^2 = 1.44 < (0.5+1)^2, the unclipped term wins
])


def test_eq1_ratio_surrogate():
    torch.testing.assert_close(ratio_surrogate_loss(RATIO, ADV), EQ1)


def test_eq2_clipped_surrogate_branches():
    torch.testing.assert_close(clipped_surrogate_loss(RATIO, ADV, 0.2), EQ2)


def test_eq3_value_regression():
    torch.testing.assert_close(value_regression_loss(VALUES, TARGETS), EQ3)


def test_eq4_clipped_value_branches():
    torch.testing.assert_close(clipped_value_loss(VALUES, OLD_VALUES, TARGETS, 0.2), EQ4)


def test_a2c_objective_and_its_gradient():
    log_prob = torch.tensor([-1.0, -2.0], requires_grad=True)
    adv = torch.tensor([1.0, -0.5])
    loss = a2c_policy_loss(log_prob, adv)
    torch.testing.assert_close(loss.detach(), torch.tensor([1.0, -1.0]))
    loss.sum().backward()
    torch.testing.assert_close(log_prob.grad, -adv)  # ∇ = -Â ∇log π: no importance ratio


EXPECTED_POLICY = {"ppo": EQ2, "ppo-advclip": EQ2, "ppo-noclip": EQ1, "robust-ppo-noclip": EQ1}
EXPECTED_VALUE = {"ppo": EQ4, "ppo-advclip": EQ4, "ppo-noclip": EQ3, "robust-ppo-noclip": EQ3, "a2c": EQ3}


@pytest.mark.parametrize("algo", ALGOS)
def test_preset_losses_are_the_papers_equations(algo):
    args = preset(algo)
    old_log_prob = torch.tensor([-3.0, -1.0, -2.0, -0.5, -4.0])
    log_prob = old_log_prob + torch.log(RATIO)
    loss, ratio = policy_loss(args, log_prob, old_log_prob, ADV, torch.tensor(0.0))
    torch.testing.assert_close(ratio, RATIO)
    expected = a2c_policy_loss(log_prob, ADV) if algo == "a2c" else EXPECTED_POLICY[algo]
    torch.testing.assert_close(loss, expected)
    assert args.value_coef == 2.0
    torch.testing.assert_close(value_loss(args, VALUES, OLD_VALUES, TARGETS), 2.0 * EXPECTED_VALUE[algo])


def test_entropy_bonus_is_subtracted():
    args = preset("ppo-noclip", ent_coef=0.5)
    entropy = torch.tensor(2.0)
    loss, _ = policy_loss(args, torch.log(RATIO), torch.zeros(5), ADV, entropy)
    torch.testing.assert_close(loss, EQ1 - 1.0)


def test_presets_match_table_1():
    ppo, noclip, robust, a2c, advclip = (preset(a) for a in ALGOS)
    assert (ppo.ratio_clip, ppo.value_clip, ppo.max_grad_norm, ppo.learning_rate) == (0.2, 0.2, 0.5, 3e-4)
    assert (noclip.ratio_clip, noclip.value_clip, noclip.max_grad_norm) == (None, None, None)
    assert noclip.learning_rate == 8e-5
    assert robust.aggregator == "gmom"
    assert (robust.gmom_blocks, robust.gmom_max_iter, robust.gmom_inner_lr) == (8, 100, 1.0)
    assert robust.max_grad_norm is None and robust.learning_rate == 8e-5
    assert a2c.policy_objective == "log-prob" and (a2c.policy_epochs, a2c.value_epochs) == (1, 1)
    assert advclip.adv_clip_lower == "auto" and advclip.ratio_clip == 0.2
    for args in (ppo, noclip, robust, a2c, advclip):
        assert (args.steps_per_iteration, args.num_minibatches, args.gamma, args.gae_lambda) == (2048, 32, 0.99, 0.95)
        assert (args.ent_coef, args.value_coef, args.torch_threads) == (0.0, 2.0, 1)
    assert (ppo.policy_epochs, ppo.value_epochs) == (10, 10)


def test_gaussian_formulas_match_torch_distributions():
    mean, log_std = torch.randn(7, 3), torch.randn(3) * 0.3
    mean_q, log_std_q = torch.randn(7, 3), torch.randn(3) * 0.3
    action = torch.randn(7, 3)
    p = torch.distributions.Normal(mean, log_std.exp())
    q = torch.distributions.Normal(mean_q, log_std_q.exp())
    torch.testing.assert_close(gaussian_log_prob(action, mean, log_std), p.log_prob(action).sum(-1))
    torch.testing.assert_close(gaussian_entropy(log_std).expand(7), p.entropy().sum(-1))
    torch.testing.assert_close(gaussian_entropy(log_std.expand(7, 3)), p.entropy().sum(-1))  # per state: [N]
    torch.testing.assert_close(gaussian_kl(mean, log_std, mean_q, log_std_q),
                               torch.distributions.kl_divergence(p, q).sum(-1))


def test_networks_shapes_and_init():
    actor, critic = Actor(11, 3), Critic(11)
    obs = torch.randn(5, 11)
    assert actor(obs).shape == (5, 3) and critic(obs).shape == (5,)
    assert torch.equal(actor.log_std, torch.zeros(3))
    head = actor.mean[-1].weight
    assert head.abs().max() < 0.05  # orthogonal gain 0.01
    hidden = actor.mean[0].weight.detach()  # [64, 11]: orthonormal columns scaled by √2
    torch.testing.assert_close(hidden.T @ hidden, 2.0 * torch.eye(11), atol=1e-5, rtol=0)
    critic_head = critic.value[-1].weight.detach()
    assert math.isclose(float(torch.linalg.matrix_norm(critic_head, 2)), 1.0, rel_tol=1e-5)
