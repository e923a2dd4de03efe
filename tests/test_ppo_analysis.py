"""The App. E analysis (robustgrad.ppo.analysis.TailProtocol) against direct probe measurements."""

import torch

from robustgrad import GradientTailProbe, tails
from robustgrad.ppo import preset
from robustgrad.ppo.agent import Actor, Critic
from robustgrad.ppo.analysis import TailProtocol
from robustgrad.ppo.losses import value_loss


def test_critic_scalar_is_the_raw_advantage():
    torch.manual_seed(0)
    args = preset("ppo-noclip", env="Hopper-v5")
    actor, critic = Actor(11, 3), Critic(11)
    obs, actions = torch.randn(64, 11), torch.randn(64, 3)
    old_values = critic(obs).detach()
    raw = 3.0 * torch.randn(64) + 2.0  # GAE advantages: neither zero-mean nor unit-variance
    returns = old_values + raw
    normalised = (raw - raw.mean()) / raw.std()
    records = TailProtocol(args, actor, critic).on_policy(1, obs, actions, torch.zeros(64) - 4, normalised, old_values, returns)
    critic_record = next(r for r in records if r["network"] == "critic")
    actor_record = next(r for r in records if r["network"] == "actor")
    # the critic divides by R̂ - V (its residual), the actor by the normalised advantages it is trained on
    assert critic_record["advantage/neg/count"] == int((raw < 0).sum())
    assert actor_record["advantage/neg/count"] == int((normalised < 0).sum())
    probe = GradientTailProbe(critic, full=False)
    norms = probe.measure(value_loss(args, critic(obs), old_values, returns)).grad_norms.double()
    expected = float(tails.kurtosis(norms / raw.abs().double()))
    assert abs(critic_record["advantage/grad_over_scalar_kurtosis"] - expected) < 1e-6
    # on-policy the critic's per-sample gradient is -2c Â ∇V: dividing by |Â| leaves |∇V|, far less heavy-tailed
    assert critic_record["advantage/grad_over_scalar_kurtosis"] < critic_record["kurtosis"]
