"""The broadcast path of the gradient engine: bare parameters that reach the batch through one expand.

Each case is checked against a loop of per-block (and per-sample) backwards, and for whether it took
the broadcast path or, as it must when the parameter also reaches the loss another way, the exact one.
"""

import gc

import pytest
import torch
from torch import nn

from robustgrad.grad_sample import GroupGradients, SampleGroups
from robustgrad.grad_sample import hooks as watching
from reference import block_loop

N, BLOCKS = 12, 4


class Model(nn.Module):
    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.mean = nn.Linear(5, 3).double()
        self.log_std = nn.Parameter(0.3 * torch.randn(3, dtype=torch.float64))
        self.row = nn.Parameter(0.3 * torch.randn(1, 3, dtype=torch.float64))  # CleanRL's [1, A] log-std
        g = torch.Generator().manual_seed(1)
        self.x = torch.randn(N, 5, generator=g, dtype=torch.float64)
        self.a = torch.randn(N, 3, generator=g, dtype=torch.float64)


def normal_of_exp(m):  # torch.distributions broadcasts its arguments: one expand of exp(log_std)
    return torch.distributions.Normal(m.mean(m.x), m.log_std.exp()).log_prob(m.a).sum(-1)


def cleanrl(m):  # expand first, then exp
    mean = m.mean(m.x)
    return torch.distributions.Normal(mean, m.row.expand_as(mean).exp()).log_prob(m.a).sum(-1)


def softplus_chain(m):  # several elementwise ops before the expand
    scale = nn.functional.softplus(2.0 * m.log_std) + 1e-3
    return torch.distributions.Normal(m.mean(m.x), scale).log_prob(m.a).sum(-1)


def sequence(m):  # the expand adds the batch dim and one more
    return (m.mean(m.x)[:, None, :] * m.log_std.expand(N, 4, 3)).tanh().square().sum((1, 2))


def implicit_broadcast(m):  # no expand: broadcasting inside a division
    return ((m.a - m.mean(m.x)) / m.log_std.exp()).square().sum(-1)


def also_used_directly(m):  # the expand, and a second path to the same parameter
    return normal_of_exp(m) + m.log_std.square().sum()


def expand_of_a_batch_tensor(m):  # the expand's input already holds the batch: per-sample rows differ
    return (m.mean(m.x)[:, :, None] * m.log_std).expand(N, 3, 3).sum((1, 2))


FAST = [normal_of_exp, cleanrl, softplus_chain, sequence]
EXACT = [implicit_broadcast, also_used_directly, expand_of_a_batch_tensor]


def _exact_calls(monkeypatch):
    calls = []
    original = GroupGradients._exact_gradients

    def spy(self, loss, params, groups, retain_graph):
        grads = original(self, loss, params, groups, retain_graph)
        calls.extend(p for p, g in grads.items() if g is not None)  # the parameters the loss reaches
        return grads

    monkeypatch.setattr(GroupGradients, "_exact_gradients", spy)
    return calls


@pytest.mark.parametrize("loss_fn", FAST + EXACT, ids=lambda f: f.__name__)
@pytest.mark.parametrize("groups", [SampleGroups(N, BLOCKS), SampleGroups(N, 5), SampleGroups(N, N)], ids=str)
def test_group_gradients_equal_loop_of_backwards(loss_fn, groups, monkeypatch):
    m = Model()
    params = list(m.parameters())
    calls = _exact_calls(monkeypatch)
    got = GroupGradients(params).group_gradients(loss_fn(m), groups)
    ref = block_loop(lambda: loss_fn(m), params, groups.num_samples, groups.num_groups)
    for p in got:
        torch.testing.assert_close(got[p], ref[p], rtol=1e-10, atol=1e-12)
    bare = {id(m.log_std), id(m.row)}
    assert (not any(id(p) in bare for p in calls)) == (loss_fn in FAST)


@pytest.mark.parametrize("loss_fn", FAST + EXACT, ids=lambda f: f.__name__)
def test_norms_and_grams_equal_per_sample_reference(loss_fn):
    m = Model()
    params = list(m.parameters())
    engine = GroupGradients(params)
    ref = block_loop(lambda: loss_fn(m), params, N, N)
    norms = engine.per_sample_sq_norms(loss_fn(m))
    grams = engine.per_sample_grams(loss_fn(m))
    for p in norms:
        flat = ref[p].flatten(1)
        torch.testing.assert_close(norms[p], flat.square().sum(1), rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(grams[p], flat @ flat.T, rtol=1e-10, atol=1e-12)
    groups = SampleGroups(N, BLOCKS)
    blocks = block_loop(lambda: loss_fn(m), params, groups.num_samples, groups.num_groups)
    flat = torch.cat([blocks[p].flatten(1) for p in params], 1)
    torch.testing.assert_close(engine.group_grams(loss_fn(m), groups).gram(params), flat @ flat.T, rtol=1e-10, atol=1e-12)


def test_a_measured_graph_can_be_measured_again_and_backpropagated():
    m = Model()
    params = list(m.parameters())
    engine = GroupGradients(params)
    loss = normal_of_exp(m)
    first = engine.group_gradients(loss, SampleGroups(N, BLOCKS), retain_graph=True)
    second = engine.group_gradients(loss, SampleGroups(N, BLOCKS), retain_graph=True)  # the expand's hook is gone: no double delivery
    for p in first:
        torch.testing.assert_close(first[p], second[p], rtol=0, atol=0)
    loss.mean().backward()
    torch.testing.assert_close(m.log_std.grad, first[m.log_std].mean(0), rtol=1e-10, atol=1e-12)


def test_engines_share_one_global_hook_removed_with_the_last(monkeypatch):
    calls = _exact_calls(monkeypatch)
    gc.collect()
    assert not any(True for _ in watching._OPEN_ENGINES)  # no engine of another test is still open
    hooks = torch.nn.modules.module._global_forward_hooks

    def ours():
        return sum(hook is watching._record_forward for hook in hooks.values())

    layer = nn.Linear(3, 2)
    first, second = GroupGradients(layer.parameters()), GroupGradients(layer.parameters())
    assert ours() == 1
    x = torch.randn(4, 3)
    for engine in (first, second):  # each engine sees the layer's calls: the fast path
        grads = engine.group_gradients(layer(x).square().sum(1), SampleGroups(4, 2))
        assert not calls and grads[layer.weight].shape == (2, 2, 3)
    del first
    gc.collect()
    assert ours() == 1
    second.close()
    assert ours() == 0


@pytest.mark.parametrize("width", [4, 256], ids=["narrow: formed", "wide: factored"])
def test_group_grams_and_combine_equal_loop_of_backwards(width):
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(32, width), nn.Tanh(), nn.Linear(width, 32)).double()
    x = torch.randn(16, 32, dtype=torch.float64)
    params = list(model.parameters())
    groups = SampleGroups(16, 4)
    grams = GroupGradients(params).group_grams(model(x).square().sum(1), groups)
    assert bool(grams._factored) == (width == 256)  # the cheaper route per layer: per-sample factors or group gradients
    ref = block_loop(lambda: model(x).square().sum(1), params, 16, 4)
    flat = torch.cat([ref[p].flatten(1) for p in params], 1)
    torch.testing.assert_close(grams.gram(params), flat @ flat.T, rtol=1e-10, atol=1e-12)
    c = torch.tensor([0.1, 0.0, 0.6, 0.3], dtype=torch.float64)
    combined = grams.combine({p: c for p in params})
    for p in params:
        torch.testing.assert_close(combined[p], torch.tensordot(c, ref[p], dims=1), rtol=1e-10, atol=1e-12)


def test_an_engine_given_its_modules_hooks_only_their_layers(monkeypatch):
    calls = _exact_calls(monkeypatch)
    hooks = torch.nn.modules.module._global_forward_hooks
    model = nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.LayerNorm(4), nn.Linear(4, 1))
    engine = GroupGradients(model.parameters(), modules=[model])
    assert not any(hook is watching._record_forward for hook in hooks.values())
    assert [len(m._forward_hooks) for m in model] == [0, 0, 1, 0]  # Linear calls are read off the graph
    x = torch.randn(8, 3)
    grads = engine.group_gradients(model(x).squeeze(1).square(), SampleGroups(8, 2))
    ref = block_loop(lambda: model(x).squeeze(1).square(), list(model.parameters()), 8, 2)
    for p in model.parameters():
        torch.testing.assert_close(grads[p], ref[p])
    assert not calls  # every layer recorded: the fast path
    engine.close()
    assert [len(m._forward_hooks) for m in model] == [0, 0, 0, 0] and not model._forward_pre_hooks
    collected = GroupGradients(model.parameters(), modules=[model])  # the hooks do not keep it alive
    del collected
    gc.collect()
    assert [len(m._forward_hooks) for m in model] == [0, 0, 0, 0] and not model._forward_pre_hooks

@pytest.mark.parametrize("order", ["ones_first", "param_first", "no_chain"])
def test_a_parameter_broadcast_by_a_product_with_a_batch_tensor_takes_the_fast_path(order):
    """Stable-Baselines3's Gaussian: ``std = ones_like(mean) * log_std.exp()``, then Normal(mean, std)."""
    torch.manual_seed(0)
    layer = nn.Linear(4, 3).double()
    log_std = nn.Parameter(torch.randn(3, dtype=torch.float64))
    x, a = torch.randn(20, 4, dtype=torch.float64), torch.randn(20, 3, dtype=torch.float64)
    scale = torch.rand(20, 3, dtype=torch.float64) + 0.5

    def loss():
        mean = layer(x)
        if order == "ones_first":
            std = torch.ones_like(mean) * log_std.exp()
        elif order == "param_first":
            std = log_std.exp() * scale
        else:
            std = scale * log_std  # the bare parameter, no elementwise function before the product
        dist = torch.distributions.Normal(mean, std.abs())
        return -dist.log_prob(a).sum(-1) - 0.1 * dist.entropy().sum(-1)

    params = [*layer.parameters(), log_std]
    engine = GroupGradients(params)
    grads = engine.group_gradients(loss(), SampleGroups(20, 6))
    assert engine.last_routes[log_std] == "broadcast"
    reference = block_loop(loss, params, 20, 6)
    for p in params:
        torch.testing.assert_close(grads[p], reference[p], rtol=1e-10, atol=1e-12)
    norms = engine.per_sample_sq_norms(loss())
    assert engine.last_routes[log_std] == "broadcast"
    per_sample = block_loop(loss, params, 20, 20)
    torch.testing.assert_close(norms[log_std], per_sample[log_std].pow(2).sum(1), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("case,route", [("factor_needs_grad", "exact"), ("inside_another_product", "broadcast")])
def test_products_of_a_parameter_take_the_right_route_with_the_loops_numbers(case, route):
    """``mean * h(p)`` with ``mean`` needing a gradient is no broadcast (exact path); ``big * exp(p * big)`` is one,
    found at the inner product (the outer one's operand is no function of p alone)."""
    torch.manual_seed(0)
    layer = nn.Linear(4, 3).double()
    log_std = nn.Parameter(torch.randn(3, dtype=torch.float64))
    x = torch.randn(12, 4, dtype=torch.float64)
    big = torch.rand(12, 3, dtype=torch.float64)

    def loss():
        mean = layer(x)
        if case == "factor_needs_grad":
            return (mean * log_std.exp()).pow(2).sum(1)
        return (big * ((log_std * big).exp())).sum(1) + mean.sum(1)

    params = [*layer.parameters(), log_std]
    engine = GroupGradients(params)
    grads = engine.group_gradients(loss(), SampleGroups(12, 4))
    assert engine.last_routes[log_std] == route
    reference = block_loop(loss, params, 12, 4)
    for p in params:
        if p in reference:
            torch.testing.assert_close(grads[p], reference[p], rtol=1e-10, atol=1e-12)


class SequenceModel(nn.Module):
    """Linear layers on ``[N, T, d]`` (with and without bias), a LayerNorm between, a 2-D head viewed afterwards."""

    def __init__(self):
        super().__init__()
        self.first, self.norm = nn.Linear(5, 6), nn.LayerNorm(6)
        self.second = nn.Linear(6, 4, bias=False)
        self.head = nn.Linear(4, 6)

    def forward(self, x):
        h = self.second(torch.tanh(self.norm(self.first(x))))  # [N, T, 4]
        pooled = h.mean(1)  # [N, 4]
        return (h.pow(2).sum((1, 2)) + self.head(pooled).view(-1, 2, 3).pow(2).sum((1, 2)))


@pytest.mark.parametrize("watch", [True, False], ids=["modules", "global-hook"])
def test_linear_layers_on_sequences_take_the_fast_path_and_match_the_loop(watch):
    torch.manual_seed(0)
    model = SequenceModel().double()
    x = torch.randn(12, 7, 5, dtype=torch.float64)
    params = list(model.parameters())
    engine = GroupGradients(params, modules=model if watch else None)
    grads = engine.group_gradients(model(x), SampleGroups(12, 4))
    assert set(engine.last_routes.values()) == {"layer"}
    reference = block_loop(lambda: model(x), params, 12, 4)
    for p in params:
        torch.testing.assert_close(grads[p], reference[p], rtol=1e-10, atol=1e-12)
    norms = engine.per_sample_sq_norms(model(x))
    assert set(engine.last_routes.values()) <= {"rule", "layer"}
    per_sample = block_loop(lambda: model(x), params, 12, 12)
    for p in params:
        torch.testing.assert_close(norms[p], per_sample[p].flatten(1).pow(2).sum(1), rtol=1e-10, atol=1e-12)


def test_a_sequence_matmul_also_used_outside_its_view_takes_the_exact_path():
    torch.manual_seed(0)
    layer = nn.Linear(5, 3).double()
    x = torch.randn(8, 4, 5, dtype=torch.float64)

    def loss():
        flat = torch.addmm(layer.bias, x.reshape(-1, 5), layer.weight.t())  # F.linear's own graph, written out
        return flat.view(8, 4, 3).pow(2).sum((1, 2)) + flat.view(8, -1).sum(1).pow(2)  # ... and used again

    engine = GroupGradients(list(layer.parameters()), modules=layer)
    grads = engine.group_gradients(loss(), SampleGroups(8, 4))
    reference = block_loop(loss, list(layer.parameters()), 8, 4)
    for p in layer.parameters():
        torch.testing.assert_close(grads[p], reference[p], rtol=1e-10, atol=1e-12)


class MixedLayers(nn.Module):
    """Every layer rule and a broadcast log-std, for autocast: Conv2d and Linear run in the low precision,
    LayerNorm in float32 on a low-precision input, Embedding on integer indices."""

    def __init__(self):
        super().__init__()
        self.conv, self.norm = nn.Conv2d(2, 3, 3), nn.LayerNorm(12)
        self.embed, self.head = nn.Embedding(6, 12), nn.Linear(12, 2)
        self.log_std = nn.Parameter(torch.full((2,), -0.5))

    def forward(self, x, ids):
        h = self.norm(self.conv(x).flatten(1)) + self.embed(ids)
        return (self.head(h) * self.log_std.exp().expand(x.shape[0], 2)).pow(2).sum(1)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("watch", [True, False], ids=["modules", "global-hook"])
def test_under_autocast_every_layer_takes_its_rule_and_matches_the_loop_in_the_parameters_dtype(watch, dtype):
    torch.manual_seed(0)
    model = MixedLayers()
    x, ids = torch.randn(16, 2, 4, 4), torch.randint(0, 6, (16,))
    params = list(model.parameters())

    def loss():
        with torch.autocast("cpu", dtype=dtype):
            return model(x, ids)

    tol = 4 * torch.finfo(dtype).eps  # autograd computes in the low precision, the rules in float32
    engine = GroupGradients(params, modules=model if watch else None)
    grads = engine.group_gradients(loss(), SampleGroups(16, 4))
    assert set(engine.last_routes.values()) == {"layer", "broadcast"}
    reference = block_loop(loss, params, 16, 4)
    norms = engine.per_sample_sq_norms(loss())
    per_sample = block_loop(loss, params, 16, 16)
    for p in params:
        assert grads[p].dtype == norms[p].dtype == torch.float32
        assert (grads[p] - reference[p]).abs().max() <= tol * reference[p].abs().max()
        expected = per_sample[p].flatten(1).pow(2).sum(1)
        assert (norms[p] - expected).abs().max() <= tol * expected.max()


@pytest.mark.parametrize("watch", [True, False], ids=["modules", "global-hook"])
def test_torchs_transformer_layer_mixes_routes_as_documented_and_matches_the_loop(watch):
    torch.manual_seed(0)
    layer = nn.TransformerEncoderLayer(8, 2, dim_feedforward=16, dropout=0.0, batch_first=True)
    x = torch.randn(6, 5, 8)
    params = list(layer.parameters())
    engine = GroupGradients(params, modules=layer if watch else None)
    grads = engine.group_gradients(layer(x).pow(2).sum((1, 2)), SampleGroups(6, 3))
    routes = {name: engine.last_routes[p] for name, p in layer.named_parameters()}
    # README: nn.MultiheadAttention calls F.linear on its own weights, inside F.multi_head_attention_forward
    assert {name for name, route in routes.items() if route == "exact"} == {
        "self_attn.in_proj_weight", "self_attn.in_proj_bias", "self_attn.out_proj.weight", "self_attn.out_proj.bias"}
    assert set(routes.values()) == {"exact", "layer"}
    reference = block_loop(lambda: layer(x).pow(2).sum((1, 2)), params, 6, 3)
    for p in params:
        torch.testing.assert_close(grads[p], reference[p], rtol=1e-4, atol=1e-5)


def test_per_sample_sums_give_norms_and_weighted_sums_of_a_loop_of_per_sample_backwards():
    from robustgrad.grad_sample import GroupGradients

    torch.manual_seed(3)
    net = nn.Sequential(nn.Linear(4, 6), nn.Tanh(), nn.Linear(6, 2)).double()
    log_std = nn.Parameter(torch.randn(2, dtype=torch.float64))
    x, a = torch.randn(12, 4, dtype=torch.float64), torch.randn(12, 2, dtype=torch.float64)

    def loss():
        mean = net(x)
        return ((a - mean) * torch.exp(-log_std.expand_as(mean))).pow(2).sum(1) + log_std.expand_as(mean).sum(1)

    params = [*net.parameters(), log_std]
    sums = GroupGradients(params, modules=net).per_sample_sums(loss())
    rows = [torch.autograd.grad(loss()[i], params) for i in range(12)]
    w = torch.rand(12, dtype=torch.float64)
    weighted = sums.weighted(w, params)
    for k, p in enumerate(params):
        torch.testing.assert_close(sums.sq_norms[p], torch.stack([r[k].pow(2).sum() for r in rows]))
        torch.testing.assert_close(weighted[p], sum(w[i] * rows[i][k] for i in range(12)))
