"""docs/cleanrl.md's two changes, run on an agent of the shape of CleanRL's ppo_continuous_action.py (a tanh MLP mean,
a bare ``actor_logstd`` expanded to the batch, a separate critic), against loops of backwards."""

import functools

import numpy as np
import pytest
import torch
from reference import block_loop, weiszfeld
from torch import nn, optim
from torch.distributions.normal import Normal

from robustgrad import GMOMOptimizer, GradientTailProbe


def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, obs_dim=11, act_dim=3):
        super().__init__()
        self.critic = nn.Sequential(layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(), layer_init(nn.Linear(64, 64)),
                                    nn.Tanh(), layer_init(nn.Linear(64, 1), std=1.0))
        self.actor_mean = nn.Sequential(layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(), layer_init(nn.Linear(64, 64)),
                                        nn.Tanh(), layer_init(nn.Linear(64, act_dim), std=0.01))
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_action_and_value(self, x, action):
        action_mean = self.actor_mean(x)
        action_logstd = self.actor_logstd.expand_as(action_mean)
        probs = Normal(action_mean, torch.exp(action_logstd))
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


def minibatch(n=64):
    g = torch.Generator().manual_seed(0)
    return dict(obs=torch.randn(n, 11, generator=g), actions=torch.randn(n, 3, generator=g),
                logprobs=torch.randn(n, generator=g) - 4.0, advantages=torch.randn(n, generator=g).pow(3),
                returns=torch.randn(n, generator=g), values=torch.randn(n, generator=g))


def per_sample_loss(agent, mb, clip=0.2, ent_coef=0.0, vf_coef=0.5):
    """CleanRL's update up to its ``.mean()`` calls, as docs/cleanrl.md keeps it per sample."""
    _, newlogprob, entropy, newvalue = agent.get_action_and_value(mb["obs"], mb["actions"])
    ratio = (newlogprob - mb["logprobs"]).exp()
    mb_advantages = (mb["advantages"] - mb["advantages"].mean()) / (mb["advantages"].std() + 1e-8)
    pg_loss1 = -mb_advantages * ratio
    pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - clip, 1 + clip)
    newvalue = newvalue.view(-1)
    v_loss_unclipped = (newvalue - mb["returns"]) ** 2
    v_clipped = mb["values"] + torch.clamp(newvalue - mb["values"], -clip, clip)
    v_loss_max = torch.max(v_loss_unclipped, (v_clipped - mb["returns"]) ** 2)
    loss = torch.max(pg_loss1, pg_loss2) - ent_coef * entropy + vf_coef * 0.5 * v_loss_max
    return loss, mb_advantages, ratio.detach()


def test_the_per_sample_loss_averages_to_cleanrls_loss():
    torch.manual_seed(1)
    agent, mb = Agent(), minibatch()
    loss, adv, ratio = per_sample_loss(agent, mb, ent_coef=0.01)
    _, newlogprob, entropy, newvalue = agent.get_action_and_value(mb["obs"], mb["actions"])
    pg_loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 0.8, 1.2)).mean()
    newvalue = newvalue.view(-1)
    v_clipped = mb["values"] + torch.clamp(newvalue - mb["values"], -0.2, 0.2)
    v_loss = 0.5 * torch.max((newvalue - mb["returns"]) ** 2, (v_clipped - mb["returns"]) ** 2).mean()
    cleanrl = pg_loss - 0.01 * entropy.mean() + v_loss * 0.5
    torch.testing.assert_close(loss.mean(), cleanrl)


def test_the_probe_recipe_gives_the_loops_per_sample_gradients():
    torch.manual_seed(1)
    agent, mb = Agent().double(), {k: v.double() for k, v in minibatch().items()}
    groups = {"actor": [*agent.actor_mean.parameters(), agent.actor_logstd], "critic": list(agent.critic.parameters())}
    probe = GradientTailProbe(groups, n_directions=20)
    loss, adv, ratio = per_sample_loss(agent, mb)
    reports = probe.measure(loss, scalars={"advantage": adv, "ratio": ratio})
    assert set(probe._engine.last_routes.values()) <= {"rule", "broadcast"}  # no exact path in the recipe
    per_sample = block_loop(lambda: per_sample_loss(agent, mb)[0], [p for ps in groups.values() for p in ps], 64, 64)
    for network, params in groups.items():
        norms = torch.cat([per_sample[p].flatten(1) for p in params], 1).norm(dim=1)
        centred = norms - norms.mean()
        kurtosis = (centred.pow(4).mean() / centred.pow(2).mean() ** 2) ** 0.25
        assert reports[network].kurtosis == pytest.approx(kurtosis.item(), rel=1e-9)  # κ^¼ of the norms (Sec. 3)
    assert all(p.grad is None for p in agent.parameters())  # CleanRL's own backward that follows is unchanged


def test_the_gmom_recipe_steps_with_the_median_of_each_networks_block_gradients():
    torch.manual_seed(1)
    agent, mb = Agent().double(), {k: v.double() for k, v in minibatch().items()}
    actor_params = [*agent.actor_mean.parameters(), agent.actor_logstd]
    optimizer = GMOMOptimizer(
        optim.Adam([{"params": actor_params}, {"params": agent.critic.parameters()}], lr=0.0, eps=1e-5),
        num_blocks=8, inner=functools.partial(optim.SGD, lr=1.0), modules=agent, diagnostics=True,
    )
    reference = block_loop(lambda: per_sample_loss(agent, mb)[0], list(agent.parameters()), 64, 8)
    optimizer.zero_grad()
    optimizer.backward(per_sample_loss(agent, mb)[0])
    optimizer.step()
    assert [info.path for info in optimizer.last_step] == ["gram", "gram"]
    for params in (actor_params, list(agent.critic.parameters())):
        expected = weiszfeld(torch.cat([reference[p].flatten(1) for p in params], 1))
        got = torch.cat([p.grad.flatten() for p in params])
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)
