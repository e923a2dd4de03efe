"""The private torch names behind robustgrad._compat, each removed in turn: the public route gives the numbers of
the loop-of-backwards references, with one warning naming what is missing. And with this torch, nothing is
missing and the PPO's GMOM step and probe never leave the fast path (a silent slowdown is a red test)."""

import functools
import warnings

import pytest
import torch
from reference import block_loop, weiszfeld
from torch import nn

from robustgrad import GMOMOptimizer, GradientTailProbe, _compat
from robustgrad.grad_sample import GroupGradients
from robustgrad.ppo.agent import Actor, Critic, gaussian_log_prob
from robustgrad.ppo.config import preset
from robustgrad.ppo.losses import policy_loss, value_loss
from robustgrad.ppo.train import make_optimizer


class Model(nn.Module):
    """A PPO actor's layout (Linear layers, a bare log-std reaching the batch through an expand) with a LayerNorm
    (a hooked layer), a BatchNorm in eval mode (a batch norm that mixes nothing) and a bare gain reaching the batch
    through a product (as Stable-Baselines3's Gaussian scales a batch tensor by ``log_std.exp()``)."""

    def __init__(self):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(5, 12), nn.LayerNorm(12), nn.Tanh(), nn.BatchNorm1d(12), nn.Linear(12, 3))
        self.body[3].eval()
        self.log_std = nn.Parameter(torch.full((3,), -0.3))
        self.gain = nn.Parameter(torch.tensor([0.2, -0.1, 0.4]))

    def forward(self, obs, action):
        mean = self.body(obs)
        return gaussian_log_prob(action, mean, self.log_std) - 0.1 * (action * self.gain.exp() - mean).pow(2).sum(-1)


def make_loss(model, n=48):
    g = torch.Generator().manual_seed(4)
    obs, action = torch.randn(n, 5, generator=g, dtype=torch.float64), torch.randn(n, 3, generator=g, dtype=torch.float64)
    advantages = torch.randn(n, generator=g, dtype=torch.float64).pow(3)  # skewed blocks: median != mean
    return lambda: -model(obs, action).exp() * advantages


def _no_engine_backward(monkeypatch):
    monkeypatch.delattr(torch.autograd.graph, "_engine_run_backward")


def _no_saved_linear_inputs(monkeypatch):  # the node classes are immutable: play a torch that renamed the names
    monkeypatch.setattr(_compat, "ADDMM_SAVED", ("_saved_input1", "_saved_alpha", "_saved_beta"))


def _no_saved_expand_sizes(monkeypatch):
    monkeypatch.setattr(_compat, "EXPAND_SAVED", "_saved_sizes")


def _no_saved_product_operands(monkeypatch):
    monkeypatch.setattr(_compat, "MUL_SAVED", ("_saved_left", "_saved_right"))


def _no_versions(monkeypatch):
    monkeypatch.setattr(_compat, "VERSION", "_version_counter")


def _no_parameter_dicts(monkeypatch):
    monkeypatch.setattr(_compat, "PARAMETERS", "_parameter_table")


def _no_batch_norm_base(monkeypatch):
    monkeypatch.delattr(torch.nn.modules.batchnorm, "_BatchNorm")


def _no_step_hook_machinery(monkeypatch):
    monkeypatch.delattr(torch.autograd, "_profiler_enabled")


REMOVALS = {
    "_engine_run_backward": _no_engine_backward,
    "AddmmBackward0": _no_saved_linear_inputs,
    "_saved_self_sym_sizes": _no_saved_expand_sizes,
    "MulBackward0": _no_saved_product_operands,
    "Tensor._version": _no_versions,
    "nn.Module._parameters": _no_parameter_dicts,
    "_BatchNorm": _no_batch_norm_base,
    "step-hook machinery": _no_step_hook_machinery,
}


@pytest.fixture(autouse=True)
def fresh_features():
    _compat.features.cache_clear()
    yield
    _compat.features.cache_clear()


def test_this_torch_has_every_private_route_and_no_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _compat.features().missing == []


def test_the_checks_draw_no_random_numbers():
    """The checks run at the first measurement, mid-training: a draw from torch's generator would change the run."""
    torch.manual_seed(3)
    before = torch.random.get_rng_state()
    _compat.features()
    assert torch.equal(torch.random.get_rng_state(), before)


@pytest.mark.parametrize("missing", REMOVALS)
def test_each_missing_name_is_named_in_one_warning(missing, monkeypatch):
    REMOVALS[missing](monkeypatch)
    with pytest.warns(RuntimeWarning, match="public route") as caught:
        found = _compat.features()
    assert len(caught) == 1 and missing in str(caught[0].message)
    assert len(found.missing) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _compat.features()  # checked once: no second warning


def _without(missing, monkeypatch):
    """Remove the private name ``missing`` (None: none), expect its one warning; then the model, its per-sample
    loss and parameters."""
    if missing is not None:
        REMOVALS[missing](monkeypatch)
        with pytest.warns(RuntimeWarning, match="public route"):
            _compat.features()
    torch.manual_seed(0)
    model = Model().double()
    return model, make_loss(model), list(model.parameters())


@pytest.mark.parametrize("watch", [True, False], ids=["modules", "global-hook"])
@pytest.mark.parametrize("missing", [None, *REMOVALS])
def test_gmom_step_equals_the_reference_with_each_name_missing(missing, watch, monkeypatch):
    model, loss, params = _without(missing, monkeypatch)
    ref = block_loop(loss, params, 48, 6)  # before the step moves the parameters
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        opt = GMOMOptimizer(torch.optim.SGD(params, lr=0.1), num_blocks=6, scope="all",
                            inner=functools.partial(torch.optim.SGD, lr=1.0), modules=model if watch else None)
        steps = []
        opt.register_step_post_hook(lambda *_: steps.append("instance"))
        opt.zero_grad()
        opt.backward(loss())
        opt.step()
    assert steps == ["instance"]  # the step hooks ran on either route
    expected = weiszfeld(torch.cat([ref[p].flatten(1) for p in params], 1))
    got = torch.cat([p.grad.flatten() for p in params])
    torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("missing", [None, *REMOVALS])
def test_probe_norms_and_grams_equal_the_loop_with_each_name_missing(missing, monkeypatch):
    model, loss, params = _without(missing, monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        engine = GroupGradients(params, modules=model)
        norms = engine.per_sample_sq_norms(loss())
        grams = engine.per_sample_grams(loss())
    log_std_route = "exact" if missing == "_saved_self_sym_sizes" else "broadcast"
    assert engine.last_routes[model.log_std] == log_std_route  # the fallback taken is the one documented
    assert engine.last_routes[model.gain] == ("exact" if missing == "MulBackward0" else "broadcast")
    per_sample = block_loop(loss, params, 48, 48)
    for p in params:
        g = per_sample[p].flatten(1)
        torch.testing.assert_close(norms[p], g.pow(2).sum(1), rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(grams[p], g @ g.T, rtol=1e-9, atol=1e-12)


def test_the_fallback_without_versions_still_sees_an_input_changed_in_place(monkeypatch):
    """Without version counters a hook keeps a copy of the input: an in-place change after the forward cannot
    corrupt the per-sample gradients."""
    _no_versions(monkeypatch)
    torch.manual_seed(0)
    layer = nn.LayerNorm(4).double()
    x = torch.randn(10, 4, dtype=torch.float64)
    with pytest.warns(RuntimeWarning):
        engine = GroupGradients(layer.parameters(), modules=layer)
    x_used = x.clone()
    out = layer(x_used)
    loss = out.pow(3).sum(1)
    x_used.add_(5.0)  # the forward's input changes afterwards; autograd saved what it needs itself
    norms = engine.per_sample_sq_norms(loss)
    reference = block_loop(lambda: layer(x).pow(3).sum(1), list(layer.parameters()), 10, 10)
    for p in layer.parameters():
        torch.testing.assert_close(norms[p], reference[p].flatten(1).pow(2).sum(1))


def _ppo_networks():
    torch.manual_seed(1)
    actor, critic = Actor(17, 6), Critic(17)
    g = torch.Generator().manual_seed(3)
    obs, actions = torch.randn(64, 17, generator=g), torch.randn(64, 6, generator=g)
    old_log_prob = torch.randn(64, generator=g) - 8
    advantages, returns = torch.randn(64, generator=g), torch.randn(64, generator=g)
    return actor, critic, (obs, actions, old_log_prob, advantages, returns)


def _actor_loss(args, actor, batch):
    obs, actions, old_log_prob, advantages, _ = batch
    log_prob = gaussian_log_prob(actions, actor(obs), actor.log_std)
    return policy_loss(args, log_prob, old_log_prob, advantages, torch.zeros(()))[0]


def test_the_ppo_actors_gmom_step_takes_the_compiled_path():
    args = preset("robust-ppo-noclip")
    actor, critic, batch = _ppo_networks()
    for network, loss in ((actor, lambda: _actor_loss(args, actor, batch)),
                          (critic, lambda: value_loss(args, critic(batch[0]), critic(batch[0]), batch[4]))):
        opt = make_optimizer(args, network)
        opt.diagnostics = True
        for _ in range(2):
            opt.zero_grad()
            opt.backward(loss())
            opt.step()
            assert [info.path for info in opt.last_step] == ["compiled"]
            assert set(opt._engine.last_routes.values()) == {"factors"}
            assert len(opt._engine.last_routes) == len(list(network.parameters()))


def test_the_ppo_probe_takes_one_backward_and_no_exact_path():
    args = preset("ppo-noclip")
    actor, critic, batch = _ppo_networks()
    for network, loss in ((actor, lambda: _actor_loss(args, actor, batch)),
                          (critic, lambda: value_loss(args, critic(batch[0]), critic(batch[0]), batch[4]))):
        probe = GradientTailProbe(network)
        for full in (False, True):
            probe.measure(loss(), full=full)
            routes = probe._engine.last_routes
            assert len(routes) == len(list(network.parameters()))
            expected = {"rule", "broadcast"} if network is actor else {"rule"}
            assert set(routes.values()) == expected
        probe.close()


@pytest.mark.parametrize("mode", ["no_grad", "inference_mode"])
def test_the_feature_check_gives_the_same_answer_when_first_called_without_grad(mode, recwarn):
    from robustgrad import _compat

    _compat.features.cache_clear()
    reference = _compat.features()
    _compat.features.cache_clear()
    try:
        with getattr(torch, mode)():
            first = _compat.features()
        assert first == reference and not first.missing
        assert not [w for w in recwarn if "lacks" in str(w.message)]
    finally:
        _compat.features.cache_clear()
