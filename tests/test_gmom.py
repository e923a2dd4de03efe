"""GMOMOptimizer: a genuine torch optimizer doing Block-GMOM (Sec. 5, Alg. 1)."""

import copy
import functools
import gc
import io
import pickle

import numpy as np
import pytest
import torch
from torch import nn

from robustgrad import GMOMOptimizer
from robustgrad.grad_sample import GroupGradients, SampleGroups
from robustgrad.grad_sample import hooks as watching
from reference import block_loop, median_residual, weiszfeld


class Actor(nn.Module):
    """The PPO actor: tanh MLP mean and a bare log-std Parameter, Normal log-prob."""

    def __init__(self, obs=17, act=6, hidden=64):
        super().__init__()
        self.mean = nn.Sequential(nn.Linear(obs, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, act))
        self.logstd = nn.Parameter(torch.zeros(act))

    def forward(self, obs, action):
        return torch.distributions.Normal(self.mean(obs), self.logstd.exp()).log_prob(action).sum(-1)


def ratio_loss(actor, batch):
    obs, action, old_logp, adv = batch
    return -(actor(obs, action) - old_logp).exp() * adv


def make_batch(n=64, dtype=torch.float32):
    g = torch.Generator().manual_seed(1)
    return (
        torch.randn(n, 17, generator=g, dtype=dtype),
        torch.randn(n, 6, generator=g, dtype=dtype),
        torch.randn(n, generator=g, dtype=dtype) - 5,
        torch.randn(n, generator=g, dtype=dtype),
    )


class ConvNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3, padding=1)
        self.norm = nn.LayerNorm(4 * 6 * 6)
        self.head = nn.Linear(4 * 6 * 6, 2)

    def forward(self, x):
        return self.head(self.norm(torch.relu(self.conv(x)).flatten(1)))


@pytest.mark.parametrize("n,b", [(64, 8), (61, 8), (8, 8), (33, 5)])
@pytest.mark.parametrize("exact", [False, True])
def test_block_gradients_equal_loop_of_block_backwards(n, b, exact):
    actor = Actor().double()
    batch = make_batch(n, torch.float64)
    params = list(actor.parameters())
    engine = GroupGradients(params, exact=exact)
    got = engine.group_gradients(ratio_loss(actor, batch), SampleGroups(n, b))
    ref = block_loop(lambda: ratio_loss(actor, batch), params, n, b)
    for p in params:
        torch.testing.assert_close(got[p], ref[p], rtol=1e-6, atol=1e-10)


def test_block_gradients_conv_layernorm_embedding():
    net = ConvNet().double()
    emb = nn.Embedding(10, 3).double()
    x = torch.randn(20, 3, 6, 6, dtype=torch.float64)
    ids = torch.randint(0, 10, (20, 4))
    y = torch.randn(20, 2, dtype=torch.float64)
    params = list(net.parameters()) + list(emb.parameters())

    def loss():
        return (net(x) - y).pow(2).sum(1) + emb(ids).pow(3).sum((1, 2))

    got = GroupGradients(params).group_gradients(loss(), SampleGroups(20, 6))
    ref = block_loop(loss, params, 20, 6)
    for p in params:
        torch.testing.assert_close(got[p], ref[p], rtol=1e-6, atol=1e-10)


def test_weight_shared_module_and_in_place_output():
    lin = nn.Linear(4, 4).double()
    x = torch.randn(16, 4, dtype=torch.float64)

    def loss():
        h = lin(x)
        h.tanh_()  # in place on the recorded output: that layer must take the exact path
        return lin(h).pow(2).sum(1)

    params = list(lin.parameters())
    got = GroupGradients(params).group_gradients(loss(), SampleGroups(16, 4))
    ref = block_loop(loss, params, 16, 4)
    for p in params:
        torch.testing.assert_close(got[p], ref[p])


def test_batchnorm_in_training_switches_to_exact_path():
    net = nn.Sequential(nn.Linear(3, 5), nn.BatchNorm1d(5), nn.Linear(5, 1)).double()
    x = torch.randn(12, 3, dtype=torch.float64)
    params = list(net.parameters())

    def loss():
        return net(x).squeeze(1).pow(2)

    got = GroupGradients(params).group_gradients(loss(), SampleGroups(12, 3))
    ref = block_loop(loss, params, 12, 3)
    for p in params:
        torch.testing.assert_close(got[p], ref[p])


def test_is_a_torch_optimizer_with_aliased_state():
    model = nn.Linear(3, 1)
    adam = torch.optim.Adam(model.parameters(), lr=1e-3)
    opt = GMOMOptimizer(adam, num_blocks=4)
    assert isinstance(opt, torch.optim.Optimizer)
    assert opt.param_groups is adam.param_groups
    assert opt.state is adam.state
    assert opt.defaults is adam.defaults
    assert "GMOMOptimizer(estimator='gmom', num_blocks=4" in repr(opt)


OPTIMIZERS = {
    "adam": functools.partial(torch.optim.Adam, lr=1e-2),
    "adamw": functools.partial(torch.optim.AdamW, lr=1e-2, weight_decay=0.1),
    "sgd-momentum": functools.partial(torch.optim.SGD, lr=1e-2, momentum=0.9),
    "sgd-nesterov": functools.partial(torch.optim.SGD, lr=1e-2, momentum=0.9, nesterov=True),
    "rmsprop": functools.partial(torch.optim.RMSprop, lr=1e-3),
    "adagrad": functools.partial(torch.optim.Adagrad, lr=1e-2),
}


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_one_block_identity_inner_is_the_wrapped_optimizer_on_the_mean_loss(name):
    torch.manual_seed(0)
    a, b = Actor(), Actor()
    b.load_state_dict(a.state_dict())
    opt_a = OPTIMIZERS[name](a.parameters())
    opt_b = GMOMOptimizer(OPTIMIZERS[name](b.parameters()), num_blocks=1)
    for step in range(3):
        batch = make_batch(32)
        opt_a.zero_grad()
        ratio_loss(a, batch).mean().backward()
        opt_a.step()
        opt_b.zero_grad()
        opt_b.backward(ratio_loss(b, batch))
        opt_b.step()
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6)


def test_identical_blocks_give_the_plain_step():
    a, b = nn.Linear(5, 1), nn.Linear(5, 1)
    b.load_state_dict(a.state_dict())
    x = torch.randn(4, 5).repeat(8, 1)  # 8 blocks of the same 4 samples
    y = torch.randn(4, 1).repeat(8, 1)
    opt_a = torch.optim.Adam(a.parameters(), lr=0.1)
    opt_b = GMOMOptimizer(torch.optim.Adam(b.parameters(), lr=0.1), num_blocks=8, inner=torch.optim.SGD)
    opt_a.zero_grad()
    (a(x) - y).pow(2).mean().backward()
    opt_a.step()
    opt_b.zero_grad()
    opt_b.backward((b(x) - y).pow(2).squeeze(1))
    opt_b.step()
    # SGD's default lr rescales Adam's input only: Adam is scale-invariant (up to eps)
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb, rtol=1e-4, atol=1e-5)


def test_gradient_is_the_geometric_median_of_the_block_gradients():
    actor = Actor().double()
    batch = make_batch(64, torch.float64)
    opt = GMOMOptimizer(torch.optim.SGD(actor.parameters(), lr=0.0), num_blocks=8, scope="all")
    params = list(actor.parameters())
    ref = block_loop(lambda: ratio_loss(actor, batch), params, 64, 8)
    opt.zero_grad()
    opt.backward(ratio_loss(actor, batch))
    opt.step()
    expected = weiszfeld(torch.cat([ref[p].flatten(1) for p in params], 1))
    got = torch.cat([p.grad.flatten() for p in params])
    torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_under_autocast_the_compiled_step_is_the_median_of_the_loops_block_gradients(dtype):
    torch.manual_seed(0)
    actor = Actor(hidden=16)
    batch = make_batch(64)
    params = list(actor.parameters())

    def loss():
        with torch.autocast("cpu", dtype=dtype):
            return ratio_loss(actor, batch)

    opt = GMOMOptimizer(torch.optim.SGD(params, lr=0.0), num_blocks=8, scope="all", modules=actor, diagnostics=True)
    opt.backward(loss())
    opt.step()
    assert opt.last_step[0].path == "compiled"
    assert all(p.grad.dtype == torch.float32 for p in params)
    ref = block_loop(loss, params, 64, 8)
    expected = weiszfeld(torch.cat([ref[p].double().flatten(1) for p in params], 1))
    got = torch.cat([p.grad.double().flatten() for p in params])
    assert (got - expected).abs().max() <= 4 * torch.finfo(dtype).eps * expected.abs().max()


def test_huge_outlier_sample_barely_moves_the_step():
    torch.manual_seed(3)
    w_true = torch.tensor([1.0, -2.0, 0.5])
    x = torch.randn(64, 3)
    y = x @ w_true
    y_bad = y.clone()
    y_bad[5] = 1e4  # one corrupted label
    steps = {}
    for name, labels in [("clean", y), ("outlier", y_bad)]:
        for agg in ["mean", "gmom"]:
            model = nn.Linear(3, 1, bias=False)
            nn.init.zeros_(model.weight)
            sgd = torch.optim.SGD(model.parameters(), lr=0.1)
            loss = (model(x).squeeze(1) - labels).pow(2)
            if agg == "mean":
                loss.mean().backward()
                sgd.step()
            else:
                opt = GMOMOptimizer(sgd, num_blocks=8)
                opt.backward(loss)
                opt.step()
            steps[name, agg] = model.weight.detach().clone()
    mean_shift = (steps["outlier", "mean"] - steps["clean", "mean"]).norm()
    gmom_shift = (steps["outlier", "gmom"] - steps["clean", "gmom"]).norm()
    assert mean_shift > 50 * steps["clean", "mean"].norm()  # measured: 33 vs a clean step of 0.43
    assert gmom_shift < 0.2 * steps["clean", "gmom"].norm()  # measured: 0.055 vs 0.44
    assert gmom_shift < mean_shift / 100


SCHEDULERS = {
    "step": lambda o: torch.optim.lr_scheduler.StepLR(o, step_size=1, gamma=0.5),
    "onecycle": lambda o: torch.optim.lr_scheduler.OneCycleLR(o, max_lr=0.1, total_steps=10, cycle_momentum=True),
    "cosine": lambda o: torch.optim.lr_scheduler.CosineAnnealingLR(o, T_max=4),
    "plateau": lambda o: torch.optim.lr_scheduler.ReduceLROnPlateau(o, patience=0, factor=0.5),
    "lambda": lambda o: torch.optim.lr_scheduler.LambdaLR(o, lambda epoch: 0.5**epoch),
}


@pytest.mark.parametrize("name", SCHEDULERS)
def test_schedulers_change_the_lr_that_the_step_uses(name):
    model = nn.Linear(2, 1, bias=False)
    nn.init.ones_(model.weight)
    opt = GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9), num_blocks=2)
    sched = SCHEDULERS[name](opt)
    x = torch.ones(4, 2)
    lrs, moves = [], []
    for _ in range(3):
        before = model.weight.detach().clone()
        momentum_before = opt.optimizer.state.get(model.weight, {}).get("momentum_buffer")
        momentum_before = None if momentum_before is None else momentum_before.clone()
        lr = opt.param_groups[0]["lr"]
        opt.zero_grad()
        opt.backward(model(x).squeeze(1))  # gradient = ones(2) in every block
        opt.step()
        buf = opt.optimizer.state[model.weight]["momentum_buffer"]
        moves.append((before - model.weight.detach()) / buf)
        lrs.append(lr)
        if name == "plateau":
            sched.step(1.0)
        else:
            sched.step()
    assert len(set(lrs)) > 1, lrs
    for lr, move in zip(lrs, moves):
        torch.testing.assert_close(move, torch.full_like(move, lr))


def test_step_hooks_fire():
    model = nn.Linear(2, 1)
    opt = GMOMOptimizer(torch.optim.Adam(model.parameters()), num_blocks=2)
    calls = []
    opt.register_step_pre_hook(lambda o, a, k: calls.append("pre"))
    opt.register_step_post_hook(lambda o, a, k: calls.append("post"))
    opt.backward(model(torch.randn(4, 2)).squeeze(1))
    opt.step()
    assert calls == ["pre", "post"]


def test_step_with_closure_returns_its_loss():
    model = nn.Linear(2, 1)
    opt = GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), num_blocks=2)
    x = torch.randn(6, 2)
    before = model.weight.detach().clone()

    def closure():
        opt.zero_grad()
        return model(x).squeeze(1).pow(2)

    loss = opt.step(closure)
    assert loss.shape == (6,)
    assert not torch.equal(before, model.weight)


def test_zero_grad_set_to_none_and_add_param_group():
    a, b = nn.Linear(2, 1), nn.Linear(2, 1)
    opt = GMOMOptimizer(torch.optim.Adam(a.parameters()), num_blocks=2, inner=torch.optim.Adam)
    x = torch.randn(4, 2)
    opt.backward(a(x).squeeze(1))
    opt.step()
    opt.zero_grad(set_to_none=False)
    assert torch.count_nonzero(a.weight.grad) == 0
    opt.zero_grad()
    assert a.weight.grad is None
    opt.add_param_group({"params": b.parameters(), "lr": 0.5})
    assert len(opt.param_groups) == 2 and opt.param_groups is opt.optimizer.param_groups
    before = b.weight.detach().clone()
    opt.backward((a(x) + b(x)).squeeze(1))
    opt.step()
    assert not torch.equal(before, b.weight)
    assert len(opt._inner.optimizers[0].param_groups) == 2


def test_unused_parameters_keep_grad_none_and_do_not_move():
    used, unused = nn.Linear(2, 1), nn.Linear(2, 1)
    opt = GMOMOptimizer(torch.optim.Adam([*used.parameters(), *unused.parameters()], lr=0.1), num_blocks=2)
    before = unused.weight.detach().clone()
    opt.backward(used(torch.randn(4, 2)).squeeze(1))
    opt.step()
    assert unused.weight.grad is None
    assert torch.equal(before, unused.weight)


def run_training(steps, inner, checkpoint_at=None):
    torch.manual_seed(0)
    actor = Actor(hidden=16)
    opt = GMOMOptimizer(torch.optim.Adam(actor.parameters(), lr=1e-2), num_blocks=4, inner=inner)
    for step in range(steps):
        if step == checkpoint_at:
            buffer = io.BytesIO()
            torch.save({"model": actor.state_dict(), "opt": opt.state_dict()}, buffer)
            buffer.seek(0)
            saved = torch.load(buffer, weights_only=True)
            actor = Actor(hidden=16)
            actor.load_state_dict(saved["model"])
            opt = GMOMOptimizer(torch.optim.Adam(actor.parameters(), lr=1e-2), num_blocks=4, inner=inner)
            opt.load_state_dict(saved["opt"])
        g = torch.Generator().manual_seed(step)
        batch = (torch.randn(32, 17, generator=g), torch.randn(32, 6, generator=g), torch.zeros(32), torch.randn(32, generator=g))
        opt.zero_grad()
        opt.backward(ratio_loss(actor, batch))
        opt.step()
    return actor


@pytest.mark.parametrize(
    "inner",
    [functools.partial(torch.optim.Adam, lr=1.0), functools.partial(torch.optim.SGD, lr=1.0, momentum=0.9)],
    ids=["adam-inner", "momentum-inner"],
)
def test_state_dict_round_trip_continues_exactly(inner):
    uninterrupted = run_training(6, inner)
    restored = run_training(6, inner, checkpoint_at=3)
    for p, q in zip(uninterrupted.parameters(), restored.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_inner_state_is_kept_per_block_and_changes_the_step():
    actor = Actor(hidden=8)
    opt = GMOMOptimizer(torch.optim.SGD(actor.parameters(), lr=0.0), num_blocks=4, inner=functools.partial(torch.optim.SGD, lr=1.0, momentum=0.9))
    batch = make_batch(16)
    for _ in range(2):
        opt.zero_grad()
        opt.backward(ratio_loss(actor, batch))
        opt.step()
    first_layer = [p is actor.mean[0].weight for p in actor.parameters()].index(True)
    bufs = [inner.state[inner.param_groups[0]["params"][first_layer]]["momentum_buffer"] for inner in opt._inner.optimizers]
    assert len({float(b.norm()) for b in bufs}) == 4  # each block its own momentum
    # with a fixed batch and lr 0 the momentum buffers are 1.9 x the block gradient after two steps
    ref = block_loop(lambda: ratio_loss(actor, batch), list(actor.parameters()), 16, 4)
    w = actor.mean[0].weight
    for i, b in enumerate(bufs):
        torch.testing.assert_close(b, 1.9 * ref[w][i], rtol=1e-5, atol=1e-6)


def test_inner_optimizer_does_not_touch_model_parameters():
    model = nn.Linear(3, 1)
    opt = GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=0.0), num_blocks=2, inner=torch.optim.Adam)
    before = [p.detach().clone() for p in model.parameters()]
    opt.backward(model(torch.randn(4, 3)).squeeze(1))
    opt.step()
    for b, p in zip(before, model.parameters()):
        assert torch.equal(b, p)


class TwoNetworks(nn.Module):
    """An actor and a critic as two parameter groups, one per-sample loss over both."""

    def __init__(self):
        super().__init__()
        self.actor = nn.Sequential(nn.Linear(5, 8), nn.Tanh(), nn.Linear(8, 2))
        self.critic = nn.Sequential(nn.Linear(5, 8), nn.Tanh(), nn.Linear(8, 1))

    def groups(self):
        return [{"params": list(self.actor.parameters())}, {"params": list(self.critic.parameters())}]


def heavy_loss(model, n=63, dtype=torch.float64):
    """Per-sample losses weighted by Pareto(1.5) draws: heavy-tailed block means, whose median is far from their mean.
    Random per-sample output weights keep every tensor's block gradients in general position, and 63 samples in
    7 blocks give the critic's one-element bias an odd count: each median is unique."""
    g = torch.Generator().manual_seed(3)
    x = torch.randn(n, 5, generator=g, dtype=dtype)
    weight = (torch.rand(n, generator=g, dtype=dtype).pow(-1 / 1.5) - 1) * torch.randn(n, generator=g, dtype=dtype).sign()
    outputs = torch.randn(n, 2, generator=g, dtype=dtype)
    return lambda: weight * ((model.actor(x) * outputs).sum(1) + model.critic(x).squeeze(1).pow(2))


def scope_units(model, scope):
    params = list(model.parameters())
    if scope == "all":
        return [params]
    if scope == "group":
        return [list(model.actor.parameters()), list(model.critic.parameters())]
    return [[p] for p in params]


@pytest.mark.parametrize("dtype,rtol", [(torch.float64, 1e-6), (torch.float32, 2e-4)])
@pytest.mark.parametrize("scope", ["all", "group", "tensor"])
@pytest.mark.parametrize("inner_lr", [1.0, 0.5, 2.0])
def test_each_scope_takes_the_median_of_its_own_blocks_value_by_value(scope, inner_lr, dtype, rtol):
    torch.manual_seed(0)
    model = TwoNetworks().to(dtype)
    loss = heavy_loss(model, dtype=dtype)
    opt = GMOMOptimizer(torch.optim.SGD(model.groups(), lr=0.0), num_blocks=7, scope=scope, diagnostics=True,
                        inner=functools.partial(torch.optim.SGD, lr=inner_lr))
    ref = block_loop(loss, list(model.parameters()), 63, 7)
    opt.zero_grad()
    opt.backward(loss())
    opt.step()
    units = scope_units(model, scope)
    assert len(opt.last_step) == len(units)
    for unit, info in zip(units, opt.last_step):
        points = inner_lr * torch.cat([ref[p].double().flatten(1) for p in unit], 1)  # the inner SGD's directions
        expected = weiszfeld(points)
        assert all(p.grad.dtype == dtype for p in unit)
        got = torch.cat([p.grad.double().flatten() for p in unit])
        torch.testing.assert_close(got, expected, rtol=rtol, atol=rtol * expected.abs().max().item())
        objective = (points - got).norm(dim=1).sum()  # the definition: nothing has a smaller sum of distances
        assert objective <= (points - expected).norm(dim=1).sum() * (1 + rtol)
        # a mean in place of the median would fail the comparison above by far: the blocks are skewed
        assert (points.mean(0) - expected).abs().max() > 100 * rtol * expected.abs().max()
        # diagnostics, by hand
        torch.testing.assert_close(info.block_grad_norms.double(), points.norm(dim=1), rtol=rtol, atol=0.0)
        torch.testing.assert_close(info.weights.double() @ points, expected, rtol=10 * rtol,
                                   atol=10 * rtol * expected.abs().max().item())
        assert float(info.weights.sum()) == pytest.approx(1.0) and (info.weights >= 0).all()
        assert float(info.mean_median_distance) == pytest.approx(float((points.mean(0) - expected).norm()),
                                                                 rel=10 * rtol)
        assert info.converged and 0 <= info.iterations <= 100  # 0: the median is one of the points (1-D units)


def test_the_three_scopes_give_different_steps_on_these_blocks():
    """Guard for the test above: a scope that ignored its units would give another scope's numbers."""
    torch.manual_seed(0)
    model = TwoNetworks().double()
    loss = heavy_loss(model)
    params = list(model.parameters())
    ref = block_loop(loss, params, 63, 7)
    steps = {}
    for scope in ("all", "group", "tensor"):
        steps[scope] = torch.cat([weiszfeld(torch.cat([ref[p].flatten(1) for p in unit], 1))
                                  for unit in scope_units(model, scope)])
    for a, b in (("all", "group"), ("group", "tensor"), ("all", "tensor")):
        assert (steps[a] - steps[b]).norm() > 0.05 * steps[a].norm()


def test_diagnostics_of_the_compiled_path_equal_the_blocks_by_hand():
    actor = Actor(hidden=8)
    opt = GMOMOptimizer(torch.optim.Adam(actor.parameters()), num_blocks=8, diagnostics=True, scope="all",
                        modules=actor)
    batch = make_batch(64)
    params = list(actor.parameters())
    ref = block_loop(lambda: ratio_loss(actor, batch), params, 64, 8)
    opt.backward(ratio_loss(actor, batch))
    opt.step()
    (info,) = opt.last_step
    points = torch.cat([ref[p].double().flatten(1) for p in params], 1)
    median = weiszfeld(points)
    torch.testing.assert_close(info.block_grad_norms.double(), points.norm(dim=1), rtol=1e-4, atol=0.0)
    torch.testing.assert_close(info.weights.double() @ points, median, rtol=1e-3, atol=1e-3 * median.abs().max().item())
    assert float(info.mean_median_distance) == pytest.approx(float((points.mean(0) - median).norm()), rel=1e-3)


# ------------------------------------------------------------------------------------------------
# Bad input: a clear error, parameters never corrupted
# ------------------------------------------------------------------------------------------------


@pytest.fixture
def setup():
    model = nn.Linear(3, 1)
    opt = GMOMOptimizer(torch.optim.Adam(model.parameters(), lr=0.1), num_blocks=4)
    return model, opt, torch.randn(8, 3)


def test_loss_not_1d(setup):
    model, opt, x = setup
    with pytest.raises(ValueError, match="1-D"):
        opt.backward(model(x))
    with pytest.raises(ValueError, match="1-D"):
        opt.backward(model(x).mean())


def test_loss_not_attached(setup):
    model, opt, x = setup
    with pytest.raises(ValueError, match="does not depend on the model"):
        opt.backward(model(x).squeeze(1).detach())
    other = nn.Linear(3, 1)
    with pytest.raises(ValueError, match="does not depend"):
        opt.backward(other(x).squeeze(1))


def test_batch_smaller_than_blocks(setup):
    model, opt, x = setup
    with pytest.raises(ValueError, match="at least 4 are needed: one per block"):
        opt.backward(model(x[:3]).squeeze(1))


@pytest.mark.parametrize("kwargs,match", [
    ({"num_blocks": 0}, "num_blocks"),
    ({"num_blocks": 2.5}, "num_blocks"),
    ({"max_iter": 0}, "max_iter"),
    ({"tol": -1.0}, "tol"),
    ({"scope": "layer"}, "scope"),
    ({"on_nonfinite": "ignore"}, "on_nonfinite"),
    ({"inner": 3}, "inner"),
])
def test_bad_hyperparameters(kwargs, match):
    model = nn.Linear(3, 1)
    with pytest.raises((ValueError, TypeError), match=match):
        GMOMOptimizer(torch.optim.Adam(model.parameters()), **kwargs)


def test_not_an_optimizer():
    with pytest.raises(TypeError, match="torch.optim.Optimizer"):
        GMOMOptimizer(nn.Linear(2, 1).parameters())


def test_step_without_backward(setup):
    _, opt, _ = setup
    with pytest.raises(RuntimeError, match="backward"):
        opt.step()


def test_nonfinite_loss_raises_before_any_change(setup):
    model, opt, x = setup
    before = [p.detach().clone() for p in model.parameters()]
    loss = model(x).squeeze(1) * torch.tensor([1, 1, float("nan"), 1, 1, 1, 1, 1])
    with pytest.raises(ValueError, match="NaN/Inf"):
        opt.backward(loss)
    with pytest.raises(RuntimeError):
        opt.step()
    for b, p in zip(before, model.parameters()):
        assert torch.equal(b, p)


def test_nonfinite_block_gradient_raises():
    model = nn.Linear(3, 1)
    opt = GMOMOptimizer(torch.optim.Adam(model.parameters(), lr=0.1), num_blocks=4)
    out = model(torch.randn(8, 3)).squeeze(1)
    kink = (out[:1] - out[:1].detach()).abs().sqrt()  # value 0, gradient NaN
    loss = torch.cat([kink, out[1:]])
    assert torch.isfinite(loss).all()
    before = [q.detach().clone() for q in model.parameters()]
    opt.backward(loss)
    with pytest.raises(ValueError, match=r"blocks \[0\]"):
        opt.step()
    for b, q in zip(before, model.parameters()):
        assert torch.equal(b, q)


def test_nonfinite_block_gradient_raises_with_a_stateful_inner_optimizer():
    model = nn.Linear(3, 1)
    opt = GMOMOptimizer(torch.optim.Adam(model.parameters(), lr=0.1), num_blocks=4, inner=torch.optim.Adam)
    out = model(torch.randn(8, 3)).squeeze(1)
    loss = torch.cat([(out[:1] - out[:1].detach()).abs().sqrt(), out[1:]])
    with pytest.raises(ValueError, match=r"blocks \[0\]"):
        opt.backward(loss)


@pytest.mark.parametrize("inner", [None, functools.partial(torch.optim.SGD, lr=0.5),
                                   functools.partial(torch.optim.SGD, lr=0.5, momentum=0.9)])
def test_skip_mode_takes_the_median_of_the_finite_blocks_only(inner):
    torch.manual_seed(0)
    model = nn.Linear(3, 2).double()
    x, y = torch.randn(8, 3, dtype=torch.float64), torch.randn(8, dtype=torch.float64)
    scale = torch.ones(8, dtype=torch.float64)
    scale[0] = float("nan")  # block 0 of 4

    def loss(rows=slice(None)):
        return (model(x[rows]).sum(1) - y[rows]).pow(2) * scale[rows]

    opt = GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=0.0), num_blocks=4, on_nonfinite="skip",
                        inner=inner, diagnostics=True, scope="all")
    params = list(model.parameters())
    opt.backward(loss())
    opt.step()
    lr = 1.0 if inner is None else 0.5
    # blocks 1..3 by separate forwards and backwards (one backward of the whole loss would spread block 0's NaN)
    blocks = [torch.cat([g.flatten() for g in torch.autograd.grad(loss(slice(k, k + 2)).mean(), params)])
              for k in (2, 4, 6)]
    points = lr * torch.stack(blocks)
    expected = weiszfeld(points)
    torch.testing.assert_close(torch.cat([p.grad.flatten() for p in params]), expected, rtol=1e-6, atol=1e-9)
    (info,) = opt.last_step
    assert torch.isnan(info.block_grad_norms[0]) and info.weights[0] == 0.0
    torch.testing.assert_close(info.block_grad_norms[1:], points.norm(dim=1), rtol=1e-9, atol=0.0)
    torch.testing.assert_close(info.weights[1:] @ points, expected, rtol=1e-6, atol=1e-9)
    assert float(info.mean_median_distance) == pytest.approx(float((points.mean(0) - expected).norm()), rel=1e-6)
    if inner is not None and "momentum" in inner.keywords:  # the bad block's inner optimizer did not step
        assert not opt._inner.optimizers[0].state and opt._inner.optimizers[1].state


@pytest.mark.parametrize("scope", ["all", "group", "tensor"])
def test_a_stateful_inner_optimizer_carries_each_blocks_momentum(scope):
    """SGD with momentum per block (the general path): the second step's direction of block k is
    lr·(μ·g_k¹ + g_k²), and the step is the median of those, per scope unit."""
    torch.manual_seed(0)
    model = TwoNetworks().double()
    lr, momentum = 0.5, 0.9
    opt = GMOMOptimizer(torch.optim.SGD(model.groups(), lr=0.0), num_blocks=7, scope=scope, diagnostics=True,
                        inner=functools.partial(torch.optim.SGD, lr=lr, momentum=momentum))
    params = list(model.parameters())
    first, second = heavy_loss(model), heavy_loss(model, n=63 + 7)
    refs = [block_loop(first, params, 63, 7), block_loop(lambda: second()[7:], params, 63, 7)]
    for loss in (first, lambda: second()[7:]):
        opt.zero_grad()
        opt.backward(loss())
        opt.step()
    for unit, info in zip(scope_units(model, scope), opt.last_step):
        g1, g2 = (torch.cat([ref[p].flatten(1) for p in unit], 1) for ref in refs)
        points = lr * (momentum * g1 + g2)
        expected = weiszfeld(points)
        got = torch.cat([p.grad.flatten() for p in unit])
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-6 * expected.abs().max().item())
        torch.testing.assert_close(info.block_grad_norms, points.norm(dim=1), rtol=1e-9, atol=0.0)
        torch.testing.assert_close(info.weights @ points, expected, rtol=1e-5, atol=1e-5 * expected.abs().max().item())


def test_load_state_dict_errors(setup):
    _, opt, _ = setup
    with pytest.raises(ValueError, match="not a GMOMOptimizer state_dict"):
        opt.load_state_dict(opt.optimizer.state_dict())
    state = opt.state_dict()
    state["num_blocks"] = 3
    with pytest.raises(ValueError, match="num_blocks=3"):
        opt.load_state_dict(state)


def test_group_grams_match_the_formed_block_gradients():
    actor = Actor(hidden=16).double()
    net = ConvNet().double()
    batch = make_batch(37, torch.float64)
    x = torch.randn(37, 3, 6, 6, dtype=torch.float64)
    params = list(actor.parameters()) + list(net.parameters())
    engine = GroupGradients(params)
    groups = SampleGroups(37, 6)

    def loss():
        return ratio_loss(actor, batch) + net(x).pow(2).sum(1)

    grams = engine.group_grams(loss(), groups)
    ref = block_loop(loss, params, 37, 6)
    flat = torch.cat([ref[p].flatten(1) for p in params], 1)
    torch.testing.assert_close(grams.gram(params), flat @ flat.T)
    w = actor.mean[2].weight
    torch.testing.assert_close(grams.gram([w]), ref[w].flatten(1) @ ref[w].flatten(1).T)
    c = torch.rand(6, dtype=torch.float64)
    combined = grams.combine({p: c for p in params})
    for p in params:
        torch.testing.assert_close(combined[p], torch.tensordot(c, ref[p], dims=1))
    dense = grams.dense()
    for p in params:
        torch.testing.assert_close(dense[p], ref[p])


def test_geometric_median_weights_from_a_gram_matrix():
    from robustgrad.median import geometric_median_weights

    points = torch.randn(8, 300, dtype=torch.float64)
    points[3] *= 100
    info = geometric_median_weights(points @ points.T)
    torch.testing.assert_close(info.weights @ points, weiszfeld(points), rtol=1e-6, atol=1e-9)
    assert info.weights[3] < 0.05 and info.converged
    with pytest.raises(ValueError, match="square"):
        geometric_median_weights(torch.ones(3, 4))
    with pytest.raises(ValueError, match="NaN"):
        geometric_median_weights(torch.full((3, 3), float("nan")))


def test_modules_argument_hooks_no_layer_of_an_mlp_and_gives_the_same_step():
    gc.collect()  # engines of earlier tests left in reference cycles would keep the global hook installed
    batch = make_batch(16, torch.float64)
    steps = []
    for modules in (None, "model"):
        torch.manual_seed(0)
        actor = Actor(hidden=8).double()
        opt = GMOMOptimizer(torch.optim.SGD(actor.parameters(), lr=0.1), num_blocks=4,
                            modules=actor if modules else None)
        global_hook = any(h is watching._record_forward for h in nn.modules.module._global_forward_hooks.values())
        assert global_hook == (modules is None)
        assert not any(m._forward_hooks or m._forward_pre_hooks for m in actor.modules())  # Linear calls: in the graph
        opt.zero_grad()
        opt.backward(ratio_loss(actor, batch))
        opt.step()
        steps.append([p.detach().clone() for p in actor.parameters()])
    for a, b in zip(*steps):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_repr_names_the_inner_optimizer_and_the_settings():
    model = nn.Linear(2, 1)
    plain = GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), num_blocks=3, inner=torch.optim.SGD,
                          max_iter=7, scope="tensor")
    assert repr(plain).startswith("GMOMOptimizer(estimator='gmom', num_blocks=3, inner=SGD, max_iter=7, scope='tensor', optimizer=SGD (")
    partial = functools.partial(torch.optim.SGD, lr=1.0)
    assert f"inner={partial!r}," in repr(GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), inner=partial))
    assert "inner=None," in repr(GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=0.1)))


@pytest.mark.parametrize("scope", ["all", "group"])  # the compiled path and the Gram path
def test_tol_and_diagnostics_reach_the_median(scope):
    torch.manual_seed(0)
    model = TwoNetworks().double()
    loss = heavy_loss(model)
    params = list(model.parameters())
    steps = {}
    for tol in (None, 0.3):
        opt = GMOMOptimizer(torch.optim.SGD(model.groups(), lr=0.0), num_blocks=7, scope=scope, tol=tol,
                            diagnostics=True, modules=model)
        opt.zero_grad()
        opt.backward(loss())
        opt.step()
        steps[tol] = (torch.cat([p.grad.flatten() for p in params]), opt.last_step[0].iterations)
        quiet = GMOMOptimizer(torch.optim.SGD(model.groups(), lr=0.0), num_blocks=7, scope=scope, tol=tol)
        quiet.backward(loss())
        quiet.step()
        assert quiet.last_step is None  # diagnostics off: nothing recorded
    assert steps[0.3][1] < steps[None][1]  # a loose tolerance stops the median iteration earlier
    assert not torch.allclose(steps[0.3][0], steps[None][0], rtol=1e-6, atol=0.0)


def test_the_compiled_path_follows_a_change_of_batch_size():
    actor = Actor(hidden=8)
    opt = GMOMOptimizer(torch.optim.SGD(actor.parameters(), lr=0.0), num_blocks=8, scope="all", modules=actor)
    params = list(actor.parameters())
    for n in (64, 32, 64):
        batch = make_batch(n)
        ref = block_loop(lambda: ratio_loss(actor, batch), params, n, 8)
        opt.zero_grad()
        opt.backward(ratio_loss(actor, batch))
        opt.step()
        expected = weiszfeld(torch.cat([ref[p].double().flatten(1) for p in params], 1))
        got = torch.cat([p.grad.double().flatten() for p in params])
        torch.testing.assert_close(got, expected, rtol=2e-4, atol=2e-4 * expected.abs().max().item())


def test_defaults_are_the_papers_and_boundary_settings_are_accepted():
    model = nn.Linear(3, 2)
    x = torch.randn(16, 3)
    opt = GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=0.0), diagnostics=True)
    opt.backward(model(x).pow(2).sum(1))
    opt.step()
    assert opt.last_step[0].block_grad_norms.shape == (8,)  # b = 8 blocks by default (Table 1)
    for kwargs in ({"max_iter": 1}, {"tol": 0.0}, {"tol": 0.5}):
        bounded = GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=0.0), num_blocks=4, diagnostics=True, **kwargs)
        bounded.backward(model(x).pow(2).sum(1))
        bounded.step()
        assert bounded.last_step[0].iterations <= kwargs.get("max_iter", 100)


def test_step_adds_the_median_to_a_gradient_backpropagated_before_like_tensor_backward():
    """torch's gradient contract: an L2 term backpropagated first is kept, the median is added to it."""
    actor = Actor().double()
    batch = make_batch(64, torch.float64)
    params = list(actor.parameters())
    ref = block_loop(lambda: ratio_loss(actor, batch), params, 64, 8)
    median = weiszfeld(torch.cat([ref[p].flatten(1) for p in params], 1))
    opt = GMOMOptimizer(torch.optim.SGD(params, lr=0.0), num_blocks=8, scope="all")
    opt.zero_grad()
    (1e-2 * sum(p.pow(2).sum() for p in params)).backward()
    opt.backward(ratio_loss(actor, batch))
    opt.step()
    expected = torch.cat([2e-2 * p.detach().flatten() for p in params]) + median
    torch.testing.assert_close(torch.cat([p.grad.flatten() for p in params]), expected, rtol=1e-6, atol=1e-9)
    opt.zero_grad()  # zero_grad as before: the next step sees the median alone
    opt.backward(ratio_loss(actor, batch))
    opt.step()
    torch.testing.assert_close(torch.cat([p.grad.flatten() for p in params]), median, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("inner", [None, functools.partial(torch.optim.SGD, lr=1.0, momentum=0.9)],
                         ids=["gram", "momentum"])
@pytest.mark.parametrize("copy_of", ["deepcopy", "pickle"])
def test_a_copy_steps_exactly_like_the_original(copy_of, inner):
    torch.manual_seed(0)
    actor = Actor()
    batch = make_batch(64)
    opt = GMOMOptimizer(torch.optim.Adam(actor.parameters(), lr=1e-2), num_blocks=8, inner=inner, modules=actor)
    for _ in range(2):  # Adam's and the inner optimizers' state filled
        opt.zero_grad()
        opt.backward(ratio_loss(actor, batch))
        opt.step()
    twin, twin_opt = copy.deepcopy((actor, opt)) if copy_of == "deepcopy" else pickle.loads(pickle.dumps((actor, opt)))
    assert twin_opt.param_groups[0]["params"][0] is next(twin.parameters())  # the copy steps the copied model
    for model, optimizer in ((actor, opt), (twin, twin_opt)):
        for _ in range(3):
            optimizer.zero_grad()
            optimizer.backward(ratio_loss(model, batch))
            optimizer.step()
    for a, b in zip(actor.parameters(), twin.parameters()):
        assert torch.equal(a, b)
    assert len(twin_opt.state_dict()["inner"]) == (0 if inner is None else 8)


def test_copying_between_backward_and_step_raises_and_loses_nothing():
    actor = Actor()
    opt = GMOMOptimizer(torch.optim.SGD(actor.parameters(), lr=0.1), num_blocks=8)
    opt.zero_grad()
    opt.backward(ratio_loss(actor, make_batch(64)))
    with pytest.raises(RuntimeError) as error:
        copy.deepcopy(opt)
    assert str(error.value) == ("cannot copy or pickle a GMOMOptimizer between backward() and step(): its pending "
                                "gradients are not copied. Call step() (or zero_grad()) first")
    opt.step()  # the pending block gradients are still there
    assert all(p.grad is not None for p in actor.parameters())
    copy.deepcopy(opt)


# --- mutation survivors: each test below kills mutants that changed a result or a message ---


def _actor_opt(inner=None, **options):
    torch.manual_seed(0)
    actor = Actor().double()
    opt = GMOMOptimizer(torch.optim.SGD(actor.parameters(), lr=0.0), num_blocks=8, inner=inner, **options)
    return actor, opt


def test_messages_of_the_wrappers_errors_name_what_was_given():
    with pytest.raises(TypeError, match="not a GMOMOptimizer\\), got list: build it first"):
        GMOMOptimizer([torch.zeros(1)])
    for max_iter in (2.5, True, 0):
        with pytest.raises(ValueError, match=f"max_iter must be an integer >= 1, got {max_iter!r}"):
            GMOMOptimizer(torch.optim.SGD([torch.zeros(1, requires_grad=True)]), max_iter=max_iter)
    actor, opt = _actor_opt(inner=lambda groups: [groups])
    opt.zero_grad()
    with pytest.raises(TypeError, match="^inner must build a torch.optim.Optimizer, got list$"):
        opt.backward(ratio_loss(actor, make_batch(64, torch.float64)))


def test_messages_of_a_non_finite_loss_list_its_first_ten_indices():
    actor, opt = _actor_opt()
    loss = ratio_loss(actor, make_batch(64, torch.float64))
    bad = [3, 7, 11, 12, 20, 21, 30, 31, 40, 41, 50, 60]
    loss = loss + torch.zeros(64, dtype=torch.float64).index_fill(0, torch.tensor(bad), float("nan"))
    with pytest.raises(ValueError, match=r"holds NaN/Inf \(first indices \[3, 7, 11, 12, 20, 21, 30, 31, 40, 41\]\)"):
        opt.backward(loss)


@pytest.mark.parametrize("inner", [None, functools.partial(torch.optim.SGD, lr=1.0, momentum=0.9)],
                         ids=["gram", "dense"])
def test_every_block_non_finite_in_skip_mode_says_so_exactly(inner):
    actor, opt = _actor_opt(inner=inner, on_nonfinite="skip")
    opt.zero_grad()
    opt.backward(ratio_loss(actor, make_batch(64, torch.float64)) * float("inf"))
    with pytest.raises(ValueError) as error:
        opt.step()
    assert str(error.value) == "every block gradient holds NaN/Inf; nothing was changed"


def test_messages_of_load_state_dict():
    _, opt = _actor_opt()
    with pytest.raises(ValueError) as error:
        opt.load_state_dict(opt.optimizer.state_dict())
    assert str(error.value) == ("not a GMOMOptimizer state_dict (expected keys 'outer', 'inner', 'num_blocks'); to "
                                "load a plain optimizer's state use opt.optimizer.load_state_dict(...)")
    _, stateful = _actor_opt(inner=functools.partial(torch.optim.SGD, lr=1.0, momentum=0.9))
    stateful._inner.build(stateful.param_groups)
    state = stateful.state_dict()
    with pytest.raises(ValueError) as error:
        opt.load_state_dict(state)
    assert str(error.value) == "state_dict holds inner optimizer state but this optimizer has inner=None"
    with pytest.raises(ValueError) as error:
        stateful.load_state_dict({**state, "inner": state["inner"][:3]})
    assert str(error.value) == "state_dict holds 3 inner states, expected 8"


def test_last_step_is_none_before_a_step_and_without_diagnostics_on_every_path():
    for inner in (None, functools.partial(torch.optim.SGD, lr=1.0, momentum=0.9)):
        actor, opt = _actor_opt(inner=inner)
        assert opt.last_step is None
        opt.zero_grad()
        opt.backward(ratio_loss(actor, make_batch(64, torch.float64)))
        opt.step()
        assert opt.last_step is None


def test_exact_true_takes_batched_autograd_for_every_parameter():
    actor, opt = _actor_opt(exact=True)
    opt.zero_grad()
    opt.backward(ratio_loss(actor, make_batch(64, torch.float64)))
    assert set(opt._engine.last_routes.values()) == {"exact"}


def test_wrapping_an_optimizer_that_already_stepped_keeps_its_state_and_groups():
    torch.manual_seed(0)
    actor = Actor()
    adam = torch.optim.Adam(actor.parameters(), lr=1e-3)
    ratio_loss(actor, make_batch(64)).mean().backward()
    adam.step()
    state = {id(p): {k: v.clone() for k, v in s.items()} for p, s in adam.state.items()}
    groups = list(adam.param_groups)
    opt = GMOMOptimizer(adam, num_blocks=8)
    assert opt.state is adam.state and len(adam.state) == len(state)
    for p, s in adam.state.items():
        assert all(torch.equal(s[k], state[id(p)][k]) for k in s)
    assert adam.param_groups == groups and all(a is b for a, b in zip(adam.param_groups, groups))


def test_a_group_added_to_a_two_group_optimizer_is_tracked_and_stepped():
    torch.manual_seed(0)
    model = TwoNetworks().double()
    head = nn.Linear(5, 1).double()
    opt = GMOMOptimizer(torch.optim.SGD(model.groups(), lr=0.0), num_blocks=7, scope="group",
                        inner=functools.partial(torch.optim.SGD, lr=1.0))
    opt.add_param_group({"params": list(head.parameters())})
    g = torch.Generator().manual_seed(5)
    x = torch.randn(63, 5, generator=g, dtype=torch.float64)
    weight = torch.randn(63, generator=g, dtype=torch.float64).pow(3)

    def loss():
        return heavy_loss(model)() + weight * head(x).squeeze(1)

    ref = block_loop(loss, list(head.parameters()), 63, 7)
    opt.zero_grad()
    opt.backward(loss())
    opt.step()
    expected = weiszfeld(torch.cat([ref[p].flatten(1) for p in head.parameters()], 1))
    torch.testing.assert_close(torch.cat([p.grad.flatten() for p in head.parameters()]), expected,
                               rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("inner_lr", [1.0, 0.5, 2.0])
def test_two_backwards_accumulate_even_where_the_second_reaches_other_parameters(inner_lr):
    """The second backward turns the pending blocks into formed ones (the dense path); it reaches the critic,
    the first only the actor; the inner SGD's lr rescales every direction."""
    torch.manual_seed(0)
    model = TwoNetworks().double()
    g = torch.Generator().manual_seed(6)
    x = torch.randn(63, 5, generator=g, dtype=torch.float64)
    w = torch.randn(63, generator=g, dtype=torch.float64).pow(3)
    first, second = (lambda: w * model.actor(x).sum(1)), (lambda: w.flip(0) * model.critic(x).squeeze(1).pow(2))
    opt = GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=0.0), num_blocks=7, scope="all",
                        inner=functools.partial(torch.optim.SGD, lr=inner_lr), diagnostics=True)
    params = list(model.parameters())
    ref = block_loop(lambda: first() + second(), params, 63, 7)
    opt.zero_grad()
    opt.backward(first())
    opt.backward(second())
    opt.step()
    assert [info.path for info in opt.last_step] == ["dense"]
    expected = weiszfeld(inner_lr * torch.cat([ref[p].flatten(1) for p in params], 1))
    torch.testing.assert_close(torch.cat([p.grad.flatten() for p in params]), expected, rtol=1e-6, atol=1e-9)


def test_a_loss_whose_sum_overflows_but_whose_values_are_finite_is_accepted():
    torch.manual_seed(0)
    actor = Actor()
    batch = make_batch(64)
    opt = GMOMOptimizer(torch.optim.SGD(actor.parameters(), lr=0.0), num_blocks=8)
    loss = ratio_loss(actor, batch) * 0 + 3e38  # float32: each value finite, their sum +inf
    assert not torch.isfinite(loss.detach().sum()) and torch.isfinite(loss).all()
    opt.zero_grad()
    opt.backward(loss)  # accepted: no NaN/Inf in the loss itself
    opt.step()


def test_an_inner_sgd_that_maximizes_flips_the_direction():
    actor = Actor().double()
    batch = make_batch(64, torch.float64)
    params = list(actor.parameters())
    ref = block_loop(lambda: ratio_loss(actor, batch), params, 64, 8)
    opt = GMOMOptimizer(torch.optim.SGD(params, lr=0.0), num_blocks=8, scope="all",
                        inner=functools.partial(torch.optim.SGD, lr=1.0, maximize=True))
    opt.zero_grad()
    opt.backward(ratio_loss(actor, batch))
    opt.step()
    expected = -weiszfeld(torch.cat([ref[p].flatten(1) for p in params], 1))
    torch.testing.assert_close(torch.cat([p.grad.flatten() for p in params]), expected, rtol=1e-6, atol=1e-9)


def test_a_stateful_inner_optimizer_with_a_parameter_the_loss_does_not_reach():
    torch.manual_seed(0)
    model = TwoNetworks().double()
    g = torch.Generator().manual_seed(7)
    x = torch.randn(63, 5, generator=g, dtype=torch.float64)
    w = torch.randn(63, generator=g, dtype=torch.float64).pow(3)
    opt = GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), num_blocks=7, scope="tensor",
                        inner=functools.partial(torch.optim.SGD, lr=1.0, momentum=0.9), diagnostics=True)
    critic = [p.detach().clone() for p in model.critic.parameters()]
    for _ in range(2):
        opt.zero_grad()
        opt.backward(w * model.actor(x).sum(1))
        opt.step()
    assert all(p.grad is None for p in model.critic.parameters())
    assert all(torch.equal(p, q) for p, q in zip(model.critic.parameters(), critic))
    assert len(opt.last_step) == len(list(model.actor.parameters()))


@pytest.mark.parametrize("inner", [None, functools.partial(torch.optim.SGD, lr=1.0, momentum=0.9)],
                         ids=["gram", "dense"])
def test_max_iter_and_tol_reach_the_median_on_every_path(inner):
    results = {}
    for options in ({"max_iter": 1}, {"max_iter": 100}, {"max_iter": 100, "tol": 0.5}):
        actor, opt = _actor_opt(inner=inner, diagnostics=True, scope="all", **options)
        if inner is None:  # keep the compiled path out: this test is about the Gram and dense paths
            opt.scope = "tensor"
        opt.zero_grad()
        opt.backward(ratio_loss(actor, make_batch(64, torch.float64)))
        opt.step()
        results[tuple(options.items())] = [info.iterations for info in opt.last_step]
    one, hundred, loose = results.values()
    assert max(one) <= 1 < max(hundred)
    assert sum(loose) < sum(hundred)


def test_dense_path_diagnostics_by_hand_in_float32():
    actor, opt = _actor_opt(inner=functools.partial(torch.optim.SGD, lr=1.0, momentum=0.9), diagnostics=True,
                            scope="all")
    actor.float()
    batch = make_batch(64)
    ref = block_loop(lambda: ratio_loss(actor, batch), list(actor.parameters()), 64, 8)
    opt.zero_grad()
    opt.backward(ratio_loss(actor, batch))
    opt.step()
    (info,) = opt.last_step
    points = torch.cat([ref[p].flatten(1) for p in actor.parameters()], 1)
    assert info.path == "dense" and info.weights.dtype == torch.float32
    assert isinstance(info.iterations, int) and info.iterations > 0 and info.converged is True
    torch.testing.assert_close(info.block_grad_norms, points.norm(dim=1), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("scope,groups,lrs,path", [
    ("all", 2, (1.0, 1.0), "compiled"),
    ("group", 1, (1.0,), "compiled"),
    ("group", 2, (1.0, 1.0), "gram"),
    ("tensor", 1, (1.0,), "gram"),
    ("all", 2, (1.0, 0.5), "gram"),
])
def test_the_path_is_decided_by_scope_groups_and_inner_scales(scope, groups, lrs, path):
    torch.manual_seed(0)
    model = TwoNetworks().double()
    param_groups = model.groups() if groups == 2 else [{"params": list(model.parameters())}]

    def inner(inner_groups):
        return torch.optim.SGD([{**g, "lr": lr} for g, lr in zip(inner_groups, lrs)], lr=1.0)

    opt = GMOMOptimizer(torch.optim.SGD(param_groups, lr=0.0), num_blocks=7, scope=scope, inner=inner,
                        diagnostics=True)
    loss = heavy_loss(model)
    ref = block_loop(loss, list(model.parameters()), 63, 7)
    opt.zero_grad()
    opt.backward(loss())
    opt.step()
    assert {info.path for info in opt.last_step} == {path}
    scale = {id(p): lr for g, lr in zip(param_groups, lrs) for p in g["params"]}
    units = scope_units(model, scope) if not (scope == "group" and groups == 1) else [list(model.parameters())]
    for unit in units:
        expected = weiszfeld(torch.cat([scale[id(p)] * ref[p].flatten(1) for p in unit], 1))
        torch.testing.assert_close(torch.cat([p.grad.flatten() for p in unit]), expected, rtol=1e-6, atol=1e-9)


def test_the_compiled_workspace_follows_a_change_of_dtype():
    torch.manual_seed(0)
    actor = Actor()
    opt = GMOMOptimizer(torch.optim.SGD(actor.parameters(), lr=0.0), num_blocks=8, diagnostics=True)
    for dtype in (torch.float32, torch.float64):
        actor.to(dtype)
        batch = make_batch(64, dtype)
        ref = block_loop(lambda: ratio_loss(actor, batch), list(actor.parameters()), 64, 8)
        opt.zero_grad()
        opt.backward(ratio_loss(actor, batch))
        opt.step()
        assert opt.last_step[0].path == "compiled" and opt._workspace.dtype == np.dtype(str(dtype).split(".")[1])
        expected = weiszfeld(torch.cat([ref[p].double().flatten(1) for p in actor.parameters()], 1))
        got = torch.cat([p.grad.double().flatten() for p in actor.parameters()])
        tol = 1e-4 if dtype == torch.float32 else 1e-9
        torch.testing.assert_close(got, expected, rtol=tol, atol=tol * expected.abs().max().item())


@pytest.mark.parametrize("copy_of", ["deepcopy", "pickle"])
def test_a_copy_keeps_the_exact_flag_and_the_watched_modules(copy_of):
    actor = Actor().double()
    for options in ({"exact": True}, {"modules": actor}):
        opt = GMOMOptimizer(torch.optim.SGD(actor.parameters(), lr=0.0), num_blocks=8, **options)
        twin_actor, twin = (copy.deepcopy((actor, opt)) if copy_of == "deepcopy"
                            else pickle.loads(pickle.dumps((actor, opt))))
        twin.zero_grad()
        twin.backward(ratio_loss(twin_actor, make_batch(64, torch.float64)))
        if "exact" in options:
            assert set(twin._engine.last_routes.values()) == {"exact"}
        else:
            assert twin._engine._watch is not None and twin._engine not in set(watching._OPEN_ENGINES)
            assert set(twin._engine.last_routes.values()) == {"factors"}
