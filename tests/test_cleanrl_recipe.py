"""docs/cleanrl.md's two changes, run on an agent of the shape of CleanRL's ppo_continuous_action.py (a tanh MLP mean,
a bare ``actor_logstd`` expanded to the batch, a separate critic), against loops of backwards."""

import functools
import json
import os
import subprocess
import sys
from pathlib import Path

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


SHAPE = Path(__file__).with_name("cleanrl_shape.py")


def run_patched(tmp_path, *flags, **args):
    """The same-shape script, patched by ``python -m integrations.cleanrl`` with ``flags``, run for 11 iterations;
    returns what its writer recorded."""
    from integrations.cleanrl import patch

    name = "_".join(f.strip("-") for f in flags) or "plain"
    script = tmp_path / f"{name}.py"
    script.write_text(patch(SHAPE.read_text(), **{f.strip("-").replace("-", "_"): True for f in flags}))
    out = tmp_path / f"{name}.json"
    argv = [sys.executable, str(script), "--out", str(out)]
    for key, value in args.items():
        argv += [f"--{key.replace('_', '-')}"] if value is True else [f"--{key.replace('_', '-')}", str(value)]
    result = subprocess.run(argv, capture_output=True, text=True, timeout=300,
                            env={**os.environ, "MUJOCO_GL": "disable", "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(out.read_text())


def test_cleanrls_file_needs_the_gymnasium_1_edits(tmp_path):
    result = subprocess.run([sys.executable, str(SHAPE), "--out", str(tmp_path / "x.json")], capture_output=True,
                            text=True, timeout=120, env={**os.environ, "MUJOCO_GL": "disable"})
    assert result.returncode != 0 and "TransformObservation" in result.stderr


def test_the_patched_probe_measures_once_per_probed_iteration(tmp_path):
    scalars = run_patched(tmp_path, "--probe", update_epochs=3)
    steps = [step for tag, _, step in scalars["rows"] if tag == "tails/actor/kurtosis"]
    assert steps == [64, 11 * 64]  # iterations 1 and 11, the first minibatch of the first epoch only
    assert any(tag == "tails/critic/advantage/neg/kurtosis" for tag, _, _ in scalars["rows"])
    assert any(tag == "charts/episodic_return" for tag, _, _ in scalars["rows"])  # the episode statistics, 1.x


def test_the_patched_gmom_anneals_every_group_and_robust_runs_without_any_clip(tmp_path):
    gmom = run_patched(tmp_path, "--gmom")
    assert gmom["lrs"] == pytest.approx([3e-4 / 11] * 2)  # iteration 11 of 11, actor and critic groups
    robust = run_patched(tmp_path, "--gmom", "--no-clip", "--probe", learning_rate=8e-5, no_clip_vloss=True)
    assert robust["lrs"] == pytest.approx([8e-5 / 11] * 2)
    assert any(tag == "tails/actor/kurtosis" for tag, _, _ in robust["rows"])


def test_the_patched_gmom_clips_the_median_before_adam_and_robust_does_not():
    from integrations.cleanrl import patch

    gmom, robust = patch(SHAPE.read_text(), gmom=True), patch(SHAPE.read_text(), gmom=True, no_clip=True)
    assert "register_step_pre_hook(clip_grad_norm)" in gmom and "register_step_pre_hook" not in robust
    assert "pg_per_sample = pg_loss1" in robust and "loss.backward()" not in gmom + robust


def test_a_file_that_drifted_from_cleanrls_is_refused_with_the_line():
    from integrations.cleanrl import PatchError, patch

    drifted = SHAPE.read_text().replace("optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)",
                                        "optimizer = optim.AdamW(agent.parameters())")
    with pytest.raises(PatchError, match=r"^the file has 0 copies of the line 'optimizer = optim.Adam\(agent.parameters\(\)"
                       r".* where the recipe expects one: it differs from CleanRL's ppo_continuous_action.py at "
                       r"fe8d8a0; apply docs/cleanrl.md's changes by hand$"):
        patch(drifted, gmom=True)
    with pytest.raises(PatchError, match=r"^--no-clip removes PPO's clips for Block-GMOM \(Robust-PPO-NoClip\): "
                       r"pass it with --gmom$"):
        patch(SHAPE.read_text(), no_clip=True)


def test_the_probe_is_patched_in_only_when_asked_for():
    from integrations.cleanrl import patch

    for flags in ({}, {"gmom": True}, {"gmom": True, "no_clip": True}):
        assert "GradientTailProbe" not in patch(SHAPE.read_text(), **flags)
        assert "GradientTailProbe" in patch(SHAPE.read_text(), probe=True, **flags)


def test_the_patched_scripts_options_say_what_they_do(tmp_path):
    from integrations.cleanrl import patch

    def help_of(**flags):
        script = tmp_path / f"{'_'.join(flags) or 'plain'}.py"
        script.write_text(patch(SHAPE.read_text(), **flags))
        result = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120,
                                env={**os.environ, "COLUMNS": "200"})
        assert result.returncode == 0, result.stderr
        return " ".join(result.stdout.split())

    robust = help_of(gmom=True, no_clip=True, probe=True)
    assert "the learning rate of the optimizer (Robust-PPO-NoClip: Table 1's 8e-5) (default: 8e-05)" in robust
    assert "--max-grad-norm" not in robust and "--gmom-blocks INT" in robust and "--probe-every INT" in robust
    assert "(Robust-PPO-NoClip clips no ratio)" in robust
    assert "--max-grad-norm FLOAT" in help_of(gmom=True) and "(default: 0.0003)" in help_of(gmom=True)
    # the options are read: 4 blocks, a probe every 5 iterations (1, 6, 11 of 11)
    scalars = run_patched(tmp_path, "--gmom", "--no-clip", "--probe", probe_every=5, gmom_blocks=4, no_clip_vloss=True)
    steps = [step for tag, _, step in scalars["rows"] if tag == "tails/actor/kurtosis"]
    assert steps == [64, 6 * 64, 11 * 64]
    assert scalars["lrs"] == pytest.approx([8e-5 / 11] * 2)  # Table 1's lr by default, annealed
    assert "num_blocks=args.gmom_blocks" in patch(SHAPE.read_text(), gmom=True)


def test_the_patcher_refuses_a_patched_file_and_a_file_that_is_not_utf8(tmp_path):
    from integrations.cleanrl import PatchError, patch

    with pytest.raises(PatchError, match=r"^the file is already patched \(it imports robustgrad\): patch a fresh copy "
                       r"of CleanRL's ppo_continuous_action.py$"):
        patch(patch(SHAPE.read_text(), probe=True), gmom=True)
    binary = tmp_path / "ppo_continuous_action.py"
    binary.write_bytes(SHAPE.read_bytes().replace(b"import json", b"import json  # \xff\xfe"))
    result = subprocess.run([sys.executable, "-m", "integrations.cleanrl", str(binary), "--gmom"], capture_output=True,
                            text=True, timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip() == (f"python -m integrations.cleanrl: error: {binary} is not UTF-8 text (byte 0xff at "
                                     f"offset {SHAPE.read_bytes().index(b'import json') + 15}): give a copy of CleanRL's "
                                     f"ppo_continuous_action.py")


@pytest.mark.parametrize("vloss", ["--clip-vloss", "--no-clip-vloss"])
def test_the_patched_per_sample_loss_averages_to_the_scripts_loss_in_its_own_loop(tmp_path, vloss):
    """The lines the patcher inserts, run inside the patched script's own update (both value-loss branches, a value
    coefficient other than 1 and an entropy bonus): every minibatch's per_sample_loss.mean() is its loss."""
    from integrations.cleanrl import patch

    anchor = "  # its mean is `loss`\n"
    source = patch(SHAPE.read_text(), probe=True)
    assert source.count(anchor) == 1
    check = ("                assert torch.allclose(per_sample_loss.mean(), loss, rtol=1e-6, atol=1e-7), "
             "(per_sample_loss.mean().item(), loss.item())\n                checked.append(1)\n")
    source = source.replace(anchor, anchor + check).replace("import json\n", "import json\nchecked = []\n", 1)
    source += "\nassert len(checked) == 11 * 2 * 4, len(checked)  # every minibatch of every epoch and iteration\n"
    script = tmp_path / "checked.py"
    script.write_text(source)
    result = subprocess.run([sys.executable, str(script), "--out", str(tmp_path / "x.json"), "--vf-coef", "0.7",
                             "--ent-coef", "0.01", vloss], capture_output=True, text=True, timeout=300,
                            env={**os.environ, "MUJOCO_GL": "disable", "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr[-2000:]
