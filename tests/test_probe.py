"""GradientTailProbe: per-sample gradients of any model and their tail statistics (Sec. 3, App. B, D, F)."""

import json
import math
import pathlib
import runpy
import sys

import numpy as np
import pytest
import torch
from torch import nn

from robustgrad import GradientTailProbe, TailReport
from robustgrad import _compat, tails
from robustgrad.grad_sample import GroupGradients

EXAMPLE = pathlib.Path(__file__).resolve().parents[1] / "examples" / "probe_any_model.py"


# ------------------------------------------------------------------------------------------------
# Models: MLP, conv net, LayerNorm + embeddings, the PPO agent (critic, actor_mean, bare actor_logstd)
# ------------------------------------------------------------------------------------------------


def layer_init(layer, std=math.sqrt(2)):
    nn.init.orthogonal_(layer.weight, std)
    nn.init.zeros_(layer.bias)
    return layer


class Agent(nn.Module):
    """A typical single-file PPO agent (CleanRL's ppo_continuous_action)."""

    def __init__(self, obs=17, act=6, hidden=64):
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, act), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, act))

    def actor_params(self):
        return [*self.actor_mean.parameters(), self.actor_logstd]


def ppo_loss(agent, batch):
    """Per-sample PPO-NoClip loss: -ratio * advantage + 0.5 * value error^2 (both networks)."""
    obs, actions, old_logp, adv, returns = batch
    mean = agent.actor_mean(obs)
    dist = torch.distributions.Normal(mean, agent.actor_logstd.expand_as(mean).exp())
    ratio = (dist.log_prob(actions).sum(1) - old_logp).exp()
    value = agent.critic(obs).squeeze(1)
    return -ratio * adv + 0.5 * (value - returns) ** 2


def ppo_batch(n=64, dtype=torch.float64, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(n, 17, generator=g, dtype=dtype),
        torch.randn(n, 6, generator=g, dtype=dtype),
        torch.randn(n, generator=g, dtype=dtype) - 8.0,
        torch.randn(n, generator=g, dtype=dtype),
        torch.randn(n, generator=g, dtype=dtype),
    )


class ConvNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3, padding=1)
        self.head = nn.Linear(4 * 6 * 6, 2)

    def forward(self, x):
        return self.head(torch.relu(self.conv(x)).flatten(1))


class TokenModel(nn.Module):
    """Embeddings, LayerNorm over a sequence, a Linear applied per position (3-D input)."""

    def __init__(self):
        super().__init__()
        self.emb = nn.Embedding(11, 8)
        self.norm = nn.LayerNorm(8)
        self.proj = nn.Linear(8, 3)

    def forward(self, ids):
        return self.proj(torch.tanh(self.norm(self.emb(ids)))).pow(2).sum((1, 2))


def make_case(name, dtype):
    """(probe spec, per-sample loss factory) for each model of the acceptance list."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(2)
    n = 24
    if name == "mlp":
        model = nn.Sequential(nn.Linear(5, 16), nn.Tanh(), nn.Linear(16, 3)).to(dtype)
        x, y = torch.randn(n, 5, generator=g, dtype=dtype), torch.randn(n, 3, generator=g, dtype=dtype)
        return model, lambda: (model(x) - y).pow(2).sum(1)
    if name == "conv":
        model = ConvNet().to(dtype)
        x, y = torch.randn(n, 3, 6, 6, generator=g, dtype=dtype), torch.randn(n, 2, generator=g, dtype=dtype)
        return model, lambda: (model(x) - y).pow(2).sum(1)
    if name == "layernorm_embedding":
        model = TokenModel().to(dtype)
        ids = torch.randint(0, 11, (n, 5), generator=g)
        return model, lambda: model(ids)
    agent = Agent().to(dtype)
    batch = ppo_batch(n, dtype)
    return {"actor": agent.actor_params(), "critic": agent.critic}, lambda: ppo_loss(agent, batch)


def group_params(spec):
    groups = spec if isinstance(spec, dict) else {None: spec}
    return {k: list(v.parameters()) if isinstance(v, nn.Module) else list(v) for k, v in groups.items()}


def loop_gradients(loss_fn, params):
    """Reference: one backward per sample; [N, D] per-sample gradients of ``params``, in order."""
    loss = loss_fn()
    rows = []
    for i in range(loss.shape[0]):
        grads = torch.autograd.grad(loss[i], params, retain_graph=True, allow_unused=True)
        rows.append(torch.cat([(torch.zeros_like(p) if g is None else g).flatten() for p, g in zip(params, grads)]))
    return torch.stack(rows)


def reports_of(result):
    return result if isinstance(result, dict) else {None: result}


CASES = ["mlp", "conv", "layernorm_embedding", "ppo_agent"]


# ------------------------------------------------------------------------------------------------
# Per-sample gradient norms against a loop of per-sample backwards; fast path == general path
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("full", [False, True], ids=["norms", "full"])
@pytest.mark.parametrize("exact", [False, True], ids=["fast", "general"])
@pytest.mark.parametrize("case", CASES)
def test_grad_norms_equal_loop_of_per_sample_backwards(case, exact, full, dtype):
    spec, loss_fn = make_case(case, dtype)
    reports = reports_of(GradientTailProbe(spec, exact=exact).measure(loss_fn(), full=full))
    for name, params in group_params(spec).items():
        ref = loop_gradients(loss_fn, params).norm(dim=1)
        got = reports[name].grad_norms
        assert got.shape == ref.shape
        assert float(((got - ref).abs() / ref).max()) <= 1e-5


@pytest.mark.parametrize("case", CASES)
def test_fast_and_general_paths_agree(case):
    spec, loss_fn = make_case(case, torch.float64)
    fast = reports_of(GradientTailProbe(spec).measure(loss_fn()))
    general = reports_of(GradientTailProbe(spec, exact=True).measure(loss_fn()))
    for name in fast:
        torch.testing.assert_close(fast[name].grad_norms, general[name].grad_norms, rtol=1e-10, atol=0)
        assert fast[name].kurtosis == pytest.approx(general[name].kurtosis, rel=1e-9)
        assert fast[name].alpha == pytest.approx(general[name].alpha, rel=1e-9)
        # same Gram matrices and the same seed: the same random projections
        assert fast[name].gaussian_fraction == general[name].gaussian_fraction


def test_mlp_takes_the_one_backward_path(monkeypatch):
    spec, loss_fn = make_case("mlp", torch.float64)
    probe = GradientTailProbe(spec)
    loss = loss_fn()
    plain, other = [], []
    real_plain, real_grad = _compat.grad_to, torch.autograd.grad

    def spy(target, calls):
        def call(*args, **kwargs):
            calls.append(kwargs.get("is_grads_batched", False))
            return target(*args, **kwargs)
        return call

    monkeypatch.setattr(_compat, "grad_to", spy(real_plain, plain))
    monkeypatch.setattr(torch.autograd, "grad", spy(real_grad, other))
    probe.measure(loss)
    probe.measure(loss, full=False)
    assert plain == [False, False] and other == []  # one plain backward per report, no batched autograd


@pytest.mark.parametrize("case", CASES)
def test_gram_matrices_equal_the_loop(case):
    spec, loss_fn = make_case(case, torch.float64)
    params = [p for ps in group_params(spec).values() for p in ps]
    grams = GroupGradients(params).per_sample_grams(loss_fn())
    ref = loop_gradients(loss_fn, params)
    start = 0
    for p in params:
        g = ref[:, start : start + p.numel()]
        start += p.numel()
        torch.testing.assert_close(grams[p], g @ g.T, rtol=1e-9, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# The statistics are robustgrad.tails on those norms
# ------------------------------------------------------------------------------------------------


def test_statistics_equal_tails_on_the_norms():
    agent = Agent().double()
    batch = ppo_batch(64)
    adv = batch[3]
    ratio = torch.rand(64, dtype=torch.float64, generator=torch.Generator().manual_seed(5)) + 0.5
    probe = GradientTailProbe({"actor": agent.actor_params(), "critic": agent.critic})
    reports = probe.measure(ppo_loss(agent, batch), scalars={"advantage": adv, "ratio": ratio})
    for name, params in group_params({"actor": agent.actor_params(), "critic": agent.critic}).items():
        report = reports[name]
        norms = loop_gradients(lambda: ppo_loss(agent, batch), params).norm(dim=1)
        assert report.kurtosis == pytest.approx(float(tails.kurtosis(norms)), rel=1e-9)
        assert report.alpha == pytest.approx(float(tails.alpha_index(norms)), rel=1e-9)
        for key, c in (("advantage", adv), ("ratio", ratio)):
            stats = report.scalars[key]
            assert stats["kurtosis"] == pytest.approx(float(tails.kurtosis(c)), rel=1e-9)
            assert stats["grad_over_scalar_kurtosis"] == pytest.approx(float(tails.kurtosis(norms / c.abs())), rel=1e-9)
            if key == "ratio":  # positive: no sign split
                assert "neg" not in stats and "pos" not in stats
                continue
            for sign, mask in (("neg", c < 0), ("pos", c > 0)):
                group = stats[sign]
                assert group["count"] == int(mask.sum())
                if group["count"] < 4:
                    assert group["kurtosis"] is group["grad_kurtosis"] is group["grad_over_scalar_kurtosis"] is None
                    continue
                assert group["kurtosis"] == pytest.approx(float(tails.kurtosis(c[mask])), rel=1e-9)
                assert group["grad_kurtosis"] == pytest.approx(float(tails.kurtosis(norms[mask])), rel=1e-9)
                assert group["grad_over_scalar_kurtosis"] == pytest.approx(
                    float(tails.kurtosis(norms[mask] / c[mask].abs())), rel=1e-9
                )


def test_gaussian_fraction_equals_tails_on_the_loop_gram_matrix():
    agent = Agent().double()
    batch = ppo_batch(64)
    spec = {"actor": agent.actor_params(), "critic": agent.critic}
    reports = GradientTailProbe(spec, seed=3).measure(ppo_loss(agent, batch))
    generator = torch.Generator().manual_seed(3)  # the probe draws the groups' directions in order
    for name, params in group_params(spec).items():
        g = loop_gradients(lambda: ppo_loss(agent, batch), params)
        expected = tails.gaussian_fraction_gram(g @ g.T, 100, 0.05, generator)
        assert reports[name].gaussian_fraction == expected


def test_gaussian_fraction_is_anderson_darling_on_projections_distributed_as_random_directions():
    """The projections drawn from the Gram matrix have the law of G u, u ~ N(0, I): the fraction
    matches tails.gaussian_fraction on the explicit per-sample gradients, in distribution."""
    g = torch.Generator().manual_seed(3)
    n, d = 64, 30
    x = torch.randn(n, d, generator=g, dtype=torch.float64)
    scale = torch.exp(0.4 * torch.randn(n, 1, generator=g, dtype=torch.float64))  # mildly heavy-tailed
    per_sample = scale * x
    w = torch.zeros(d, dtype=torch.float64, requires_grad=True)
    loss = (per_sample * w).sum(1)  # per-sample gradients: the rows of per_sample
    probe = GradientTailProbe([w], n_directions=100, seed=0)
    ours = np.mean([probe.measure(loss).gaussian_fraction for _ in range(150)])
    theirs = np.mean([tails.gaussian_fraction(per_sample, 100, generator=g) for _ in range(150)])
    assert 0.3 < theirs < 0.9  # a sensitive regime, away from 0 and 1
    assert abs(ours - theirs) < 0.03  # each mean has a standard error below 0.01
    # Gaussian gradient noise: about 1 - level accepted
    gaussian = torch.randn(n, d, generator=g, dtype=torch.float64)
    report = GradientTailProbe([w], n_directions=1000).measure((gaussian * w).sum(1))
    assert report.gaussian_fraction > 0.85


def test_gaussian_fraction_is_seeded():
    spec, loss_fn = make_case("mlp", torch.float64)
    first = [GradientTailProbe(spec, seed=7).measure(loss_fn()).gaussian_fraction for _ in range(2)]
    probe = GradientTailProbe(spec, seed=7)
    again = [probe.measure(loss_fn()).gaussian_fraction, probe.measure(loss_fn()).gaussian_fraction]
    assert first[0] == first[1] == again[0]
    assert GradientTailProbe(spec, full=False).measure(loss_fn()).gaussian_fraction is None


def test_pareto_scalars_raise_kurtosis_but_not_the_scaled_out_kurtosis():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(6, 32), nn.Tanh(), nn.Linear(32, 1)).double()
    x, y = torch.randn(256, 6, dtype=torch.float64), torch.randn(256, dtype=torch.float64)
    pareto = torch.from_numpy(np.random.default_rng(0).pareto(1.5, 256) + 1.0)  # Pareto(alpha = 1.5)
    probe = GradientTailProbe(model)
    base = probe.measure((model(x).squeeze(1) - y) ** 2)
    scaled = probe.measure(pareto * (model(x).squeeze(1) - y) ** 2, scalars={"pareto": pareto})
    assert scaled.kurtosis > base.kurtosis + 0.5
    assert scaled.scalars["pareto"]["kurtosis"] > 2.0
    assert scaled.scalars["pareto"]["grad_over_scalar_kurtosis"] == pytest.approx(base.kurtosis, rel=1e-9)
    assert "pos" not in scaled.scalars["pareto"]  # a positive scalar: its "pos" group would be every sample


def test_undefined_statistics_are_none_and_left_out_of_to_dict():
    spec, loss_fn = make_case("mlp", torch.float64)
    on_policy_ratio = torch.ones(24, dtype=torch.float64)  # all ratios 1: constant, kurtosis 0/0
    adv = torch.zeros(24, dtype=torch.float64)
    adv[:2] = -1.0  # two negatives (< 4), the rest exactly 0
    report = GradientTailProbe(spec).measure(loss_fn(), scalars={"ratio": on_policy_ratio, "advantage": adv})
    ratio = report.scalars["ratio"]
    assert ratio["kurtosis"] is None
    assert ratio["grad_over_scalar_kurtosis"] == pytest.approx(report.kurtosis, rel=1e-12)
    assert set(ratio) == {"kurtosis", "grad_over_scalar_kurtosis"}  # never negative: no sign split
    assert report.scalars["advantage"]["neg"]["count"] == 2
    assert report.scalars["advantage"]["pos"]["count"] == 0
    assert report.scalars["advantage"]["grad_over_scalar_kurtosis"] is None  # only 2 non-zero values
    flat = report.to_dict()
    assert "ratio/kurtosis" not in flat and "ratio/neg/kurtosis" not in flat
    assert not any(key.startswith(("ratio/neg/", "ratio/pos/")) for key in flat) and flat["n"] == 24
    json.dumps(flat, allow_nan=False)
    assert all(isinstance(v, (int, float)) for v in flat.values())


def test_prime_batch_alpha_leaves_out_the_last_sample():
    torch.manual_seed(0)
    model = nn.Linear(4, 1).double()
    x = torch.randn(67, 4, dtype=torch.float64)
    report = GradientTailProbe(model).measure(model(x).squeeze(1) ** 2)
    assert report.alpha == pytest.approx(float(tails.alpha_index(report.grad_norms[:-1])), rel=1e-12)
    assert report.kurtosis == pytest.approx(float(tails.kurtosis(report.grad_norms)), rel=1e-12)


def test_max_grad_norm_clips_each_sample_like_clip_grad_norm():
    spec, loss_fn = make_case("mlp", torch.float64)
    params = group_params(spec)[None]
    loss = loss_fn()
    ref = []
    for i in range(loss.shape[0]):
        for p in params:
            p.grad = None
        loss[i].backward(retain_graph=True)
        torch.nn.utils.clip_grad_norm_(params, 0.5)
        ref.append(torch.cat([p.grad.flatten() for p in params]).norm())
        for p in params:
            p.grad = None
    report = GradientTailProbe(spec).measure(loss, max_grad_norm=0.5)
    torch.testing.assert_close(report.grad_norms, torch.stack(ref), rtol=1e-9, atol=1e-12)
    assert float(report.grad_norms.max()) <= 0.5


def test_dict_of_groups_reports_per_group_and_leaves_out_unreached_groups():
    agent = Agent().double()
    batch = ppo_batch(32)
    probe = GradientTailProbe({"actor": agent.actor_params(), "critic": agent.critic})
    reports = probe.measure(ppo_loss(agent, batch))
    assert sorted(reports) == ["actor", "critic"] and all(isinstance(r, TailReport) for r in reports.values())
    alone = GradientTailProbe(agent.critic).measure(ppo_loss(agent, batch))
    torch.testing.assert_close(reports["critic"].grad_norms, alone.grad_norms)
    critic_only = probe.measure(agent.critic(batch[0]).squeeze(1) ** 2)
    assert list(critic_only) == ["critic"]


# ------------------------------------------------------------------------------------------------
# Measuring changes nothing
# ------------------------------------------------------------------------------------------------


def test_measure_leaves_grads_params_optimizer_state_and_mode_untouched():
    agent = Agent().double()
    batch = ppo_batch(32)
    opt = torch.optim.Adam(agent.parameters(), lr=1e-3)
    ppo_loss(agent, batch).mean().backward()
    opt.step()  # optimizer state exists, .grad holds values
    agent.critic.eval()  # mixed modes
    grads = {p: p.grad.clone() for p in agent.parameters()}
    values = {p: p.detach().clone() for p in agent.parameters()}
    state = [{k: v.clone() for k, v in opt.state[p].items()} for p in agent.parameters()]
    modes = [m.training for m in agent.modules()]
    probe = GradientTailProbe({"actor": agent.actor_params(), "critic": agent.critic})
    loss = ppo_loss(agent, batch)
    probe.measure(loss, full=True)
    probe.measure(loss, full=False)
    for p in agent.parameters():
        assert torch.equal(p.grad, grads[p]) and torch.equal(p.detach(), values[p])
    for p, before in zip(agent.parameters(), state):
        assert opt.state[p].keys() == before.keys()
        assert all(torch.equal(opt.state[p][k], v) for k, v in before.items())
    assert [m.training for m in agent.modules()] == modes
    # the caller's own backward on the same graph still works and gives the ordinary gradient
    opt.zero_grad()
    loss.mean().backward()
    expected = torch.autograd.grad(ppo_loss(agent, batch).mean(), list(agent.parameters()))
    for p, e in zip(agent.parameters(), expected):
        torch.testing.assert_close(p.grad, e)


def test_none_grads_stay_none_and_repeated_measurements_of_one_graph():
    spec, loss_fn = make_case("ppo_agent", torch.float64)
    probe = GradientTailProbe(spec)
    loss = loss_fn()
    first = probe.measure(loss)
    second = probe.measure(2 * loss)  # a second loss from the same forward (like PPO's clipped variant)
    for name in first:
        torch.testing.assert_close(second[name].grad_norms, 2 * first[name].grad_norms)
    assert all(p.grad is None for ps in group_params(spec).values() for p in ps)


def test_train_mode_batchnorm_takes_the_exact_path():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 5), nn.BatchNorm1d(5), nn.Linear(5, 1)).double()
    x = torch.randn(12, 3, dtype=torch.float64)
    report = GradientTailProbe(net).measure(net(x).squeeze(1) ** 2)
    ref = loop_gradients(lambda: net(x).squeeze(1) ** 2, list(net.parameters())).norm(dim=1)
    torch.testing.assert_close(report.grad_norms, ref)
    assert net.training and net[1].training


def test_records_do_not_accumulate_across_training_steps():
    import gc
    import weakref

    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 1))
    opt = torch.optim.SGD(model.parameters(), lr=0.01)
    probe = GradientTailProbe(model)
    inputs = []
    for _ in range(5):
        x = torch.randn(16, 4)
        h = model[1](model[0](x))
        inputs.append(weakref.ref(h))  # the second Linear's input, kept by its record while the graph lives
        loss = model[2](h).squeeze(1) ** 2
        opt.zero_grad()
        loss.mean().backward()
        opt.step()
        del h, loss
    gc.collect()
    assert all(r() is None for r in inputs)
    assert len(probe.history) == 0


# ------------------------------------------------------------------------------------------------
# Bad input: clear errors
# ------------------------------------------------------------------------------------------------


@pytest.fixture
def mlp():
    torch.manual_seed(0)
    model = nn.Linear(3, 1)
    return model, GradientTailProbe(model), torch.randn(8, 3)


def test_loss_not_1d(mlp):
    model, probe, x = mlp
    with pytest.raises(ValueError, match="1-D"):
        probe.measure(model(x))
    with pytest.raises(ValueError, match="1-D"):
        probe.measure(model(x).mean())
    with pytest.raises(TypeError, match="torch.Tensor"):
        probe.measure([1.0, 2.0])


def test_too_few_samples(mlp):
    model, probe, x = mlp
    with pytest.raises(ValueError, match="at least 4"):
        probe.measure(model(x[:3]).squeeze(1))


def test_loss_not_depending_on_the_model(mlp):
    model, probe, x = mlp
    with pytest.raises(ValueError, match="does not depend on the model"):
        probe.measure(model(x).squeeze(1).detach())
    with torch.no_grad():
        out = model(x).squeeze(1)
    with pytest.raises(ValueError, match="does not depend on the model"):
        probe.measure(out)
    other = nn.Linear(3, 1)
    with pytest.raises(ValueError, match="does not depend on any of the parameters"):
        probe.measure(other(x).squeeze(1))


def test_graph_freed_by_an_earlier_backward(mlp):
    model, probe, x = mlp
    loss = torch.tanh(model(x)).squeeze(1)
    loss.mean().backward()
    with pytest.raises(RuntimeError, match="before your own loss.backward"):
        probe.measure(loss)


def test_scalars_of_the_wrong_length_or_type(mlp):
    model, probe, x = mlp
    loss = model(x).squeeze(1)
    with pytest.raises(ValueError, match=r"scalars\['advantage'\] has shape \(7,\), expected \[8\]"):
        probe.measure(loss, scalars={"advantage": torch.randn(7)})
    with pytest.raises(ValueError, match="expected"):
        probe.measure(loss, scalars={"advantage": torch.randn(8, 1)})
    with pytest.raises(TypeError, match="real values"):
        probe.measure(loss, scalars={"done": torch.ones(8, dtype=torch.bool)})
    with pytest.raises(TypeError, match="mapping"):
        probe.measure(loss, scalars=[torch.randn(8)])
    with pytest.raises(ValueError, match="without '/'"):
        probe.measure(loss, scalars={"a/b": torch.randn(8)})
    report = probe.measure(loss, scalars={"advantage": np.linspace(-1, 1, 8), "ints": list(range(8))})
    assert report.scalars["advantage"]["neg"]["count"] == 4


def test_non_finite_values(mlp):
    model, probe, x = mlp
    loss = model(x).squeeze(1)
    bad = torch.ones(8)
    bad[3] = float("nan")
    with pytest.raises(ValueError, match=r"per_sample_loss holds NaN/Inf at samples \[3\]"):
        probe.measure(loss * bad)
    with pytest.raises(ValueError, match=r"scalars\['advantage'\] holds NaN/Inf at samples \[3\]"):
        probe.measure(loss, scalars={"advantage": bad})
    kink = (loss[:1] - loss[:1].detach()).abs().sqrt()  # value 0, gradient NaN
    with pytest.raises(ValueError, match=r"gradients of samples \[0\] hold NaN/Inf"):
        probe.measure(torch.cat([kink, loss[1:]]))


def test_bad_constructor_arguments():
    model = nn.Linear(3, 1)
    with pytest.raises(ValueError, match="n_directions"):
        GradientTailProbe(model, n_directions=0)
    with pytest.raises(ValueError, match="level=0.2"):
        GradientTailProbe(model, level=0.2)
    with pytest.raises(TypeError, match="seed"):
        GradientTailProbe(model, seed=1.5)
    with pytest.raises(TypeError, match="add_scalar"):
        GradientTailProbe(model, writer=object())
    with pytest.raises(TypeError, match="nn.Module, a tensor or an iterable"):
        GradientTailProbe(3)
    with pytest.raises(TypeError, match="holds a str"):
        GradientTailProbe(["w"])
    with pytest.raises(ValueError, match="no parameter with requires_grad"):
        GradientTailProbe(nn.Linear(3, 1).requires_grad_(False))
    with pytest.raises(ValueError, match="empty mapping"):
        GradientTailProbe({})
    with pytest.raises(ValueError, match="groups 'a' and 'b'"):
        GradientTailProbe({"a": model, "b": [model.weight]})
    with pytest.raises(ValueError, match="group names"):
        GradientTailProbe({"a/b": model})


def test_bad_measure_options(mlp):
    model, probe, x = mlp
    loss = model(x).squeeze(1)
    with pytest.raises(ValueError, match="max_grad_norm"):
        probe.measure(loss, max_grad_norm=-1.0)
    with pytest.raises(ValueError, match="tag names"):
        probe.measure(loss, tags={"step": 3})
    with pytest.raises(ValueError, match="JSON"):
        probe.measure(loss, tags={"phase": object()})
    with pytest.raises(ValueError, match="clash"):
        probe.measure(loss, tags={"kurtosis": "x"})


# ------------------------------------------------------------------------------------------------
# Hook style: attach / every / detach / history / to_jsonl / TensorBoard
# ------------------------------------------------------------------------------------------------


def train(probe, model, opt, steps, phase=None):
    torch.manual_seed(1)
    for _ in range(steps):
        x, y = torch.randn(16, 4), torch.randn(16)
        per_sample = (model(x).squeeze(1) - y) ** 2
        probe.observe(per_sample, scalars={"target": y}, tags=None if phase is None else {"phase": phase})
        opt.zero_grad()
        per_sample.mean().backward()
        opt.step()


@pytest.fixture
def regression():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 1))
    return model, torch.optim.SGD(model.parameters(), lr=0.01)


def test_attach_to_optimizer_measures_every_kth_step(regression):
    model, opt = regression
    probe = GradientTailProbe(model)
    handle = probe.attach(opt, every=3)
    train(probe, model, opt, 7, phase="on-policy")
    assert [r["step"] for r in probe.history] == [0, 3, 6]
    assert all(r["phase"] == "on-policy" and "kurtosis" in r and "target/neg/count" in r for r in probe.history)
    assert probe.step == 7 and not probe.due and not probe._engine.recording  # step 7 is not measured
    handle.remove()
    assert not probe.attached and probe.due
    train(probe, model, opt, 2)  # detached: every observe measures
    assert len(probe.history) == 5
    probe.attach(opt)
    with pytest.raises(RuntimeError, match="already attached"):
        probe.attach(opt)


def test_attach_is_a_context_manager_and_counts_module_forwards(regression):
    model, opt = regression
    probe = GradientTailProbe(model)
    with probe.attach(model, every=2):
        with torch.no_grad():
            model(torch.randn(3, 4))  # no-grad forwards (e.g. rollouts) are not steps
        train(probe, model, opt, 5)
    assert not probe.attached
    assert [r["step"] for r in probe.history] == [0, 2, 4]
    with pytest.raises(TypeError, match="Optimizer or an nn.Module"):
        probe.attach("optimizer")
    with pytest.raises(ValueError, match="every"):
        probe.attach(opt, every=0)


def test_attached_training_matches_plain_training(regression):
    model, opt = regression
    twin = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 1))
    twin.load_state_dict(model.state_dict())
    twin_opt = torch.optim.SGD(twin.parameters(), lr=0.01)
    probe = GradientTailProbe(model)
    probe.attach(opt, every=2)
    train(probe, model, opt, 5)
    train(GradientTailProbe(twin, full=False), twin, twin_opt, 5)  # measures every step
    for p, q in zip(model.parameters(), twin.parameters()):
        torch.testing.assert_close(p, q)


def test_groups_and_tags_in_history_and_jsonl_round_trip(tmp_path):
    agent = Agent()
    batch = ppo_batch(64, torch.float32)
    probe = GradientTailProbe({"actor": agent.actor_params(), "critic": agent.critic})
    probe.measure(ppo_loss(agent, batch), scalars={"advantage": batch[3]}, tags={"phase": "on-policy", "iteration": 10})
    probe.measure(ppo_loss(agent, batch), tags={"phase": "off-policy"}, step=42)
    assert [(r["group"], r["step"]) for r in probe.history] == [("actor", 0), ("critic", 0), ("actor", 42), ("critic", 42)]
    path = probe.to_jsonl(tmp_path / "tails.jsonl")
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert lines == probe.history
    assert lines[0]["iteration"] == 10 and lines[0]["phase"] == "on-policy"


def test_tensorboard_scalars_are_written(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torch.utils.tensorboard import SummaryWriter

    agent = Agent()
    batch = ppo_batch(64, torch.float32)
    writer = SummaryWriter(log_dir=str(tmp_path))
    probe = GradientTailProbe({"actor": agent.actor_params(), "critic": agent.critic}, writer=writer)
    reports = probe.measure(ppo_loss(agent, batch), scalars={"advantage": batch[3]}, tags={"phase": "on-policy"}, step=5)
    writer.close()
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"tails/on-policy/actor/kurtosis", "tails/on-policy/critic/advantage/neg/kurtosis"} <= tags
    (event,) = events.Scalars("tails/on-policy/actor/kurtosis")
    assert event.step == 5 and event.value == pytest.approx(reports["actor"].kurtosis, rel=1e-6)


# ------------------------------------------------------------------------------------------------
# The example
# ------------------------------------------------------------------------------------------------


def test_example_runs(capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", [str(EXAMPLE)])
    runpy.run_path(str(EXAMPLE), run_name="__main__")
    out = capsys.readouterr().out
    assert "actor" in out and "critic" in out and "kurtosis" in out


def test_degenerate_norms_give_none_statistics_and_a_json_record(tmp_path):
    # all but one sample with a zero gradient: the median-centred alpha-index is infinite
    model = nn.Linear(3, 1, bias=False)
    x = torch.zeros(64, 3)
    x[0] = 1.0
    probe = GradientTailProbe(model, full=False)
    report = probe.measure(model(x).squeeze(1) + 1.0)
    assert report.alpha is None and report.kurtosis is not None
    probe.to_jsonl(tmp_path / "tails.jsonl")
    assert "alpha" not in (tmp_path / "tails.jsonl").read_text()


def test_the_gaussian_fraction_under_max_grad_norm_is_the_clipped_gradients_one():
    """The "-gradclip" probes of the PPO use the Gram matrix of the *clipped* per-sample gradients: the same test as
    tails.gaussian_fraction_gram on explicitly clipped loop gradients (the same seed), and not the unclipped one."""
    spec, loss_fn = make_case("mlp", torch.float64)
    params = group_params(spec)[None]
    grads = loop_gradients(loss_fn, params)
    norms = grads.norm(dim=1, keepdim=True)
    clipped = grads * (0.5 / (norms + 1e-6)).clamp(max=1.0)  # clip_grad_norm_'s factor, sample by sample
    report = GradientTailProbe(spec, seed=3, n_directions=200).measure(loss_fn(), max_grad_norm=0.5)
    expected = tails.gaussian_fraction_gram(clipped @ clipped.T, 200, 0.05, torch.Generator().manual_seed(3))
    unclipped = tails.gaussian_fraction_gram(grads @ grads.T, 200, 0.05, torch.Generator().manual_seed(3))
    assert report.gaussian_fraction == pytest.approx(expected, abs=1e-12)
    assert unclipped != pytest.approx(expected, abs=1e-12)  # the clip changes the answer: the test can tell
