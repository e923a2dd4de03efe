"""The compiled CPU aggregation of Linear layers (robustgrad/_kernels.py) and the engine's switch into it."""

import functools
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from torch.optim.optimizer import register_optimizer_step_post_hook, register_optimizer_step_pre_hook

import robustgrad
from robustgrad import GMOMOptimizer
from robustgrad._kernels import NOT_FINITE, block_median
from robustgrad.grad_sample import GroupGradients, SampleGroups
from robustgrad.grad_sample.grams import FactorPacker
from reference import block_loop, median_residual, weiszfeld
from test_gmom import Actor, make_batch, ratio_loss


def test_kernel_forms_blocks_gram_and_median_of_a_hand_built_layer_table():
    rng = np.random.default_rng(0)
    n, bounds = 13, np.array([0, 3, 6, 9, 11, 13])  # uneven blocks, like tensor_split(13, 5)
    a1, d1 = rng.standard_normal((n, 4)), rng.standard_normal((n, 3))  # Linear 4 -> 3 with bias
    d2 = rng.standard_normal((n, 2))  # a broadcast parameter of 2 entries: a bias alone
    acts, deltas = a1.ravel(), np.concatenate([d1.ravel(), d2.ravel()])
    layers = np.array([(0, 4, 0, 3, 1, 0), (4 * n, 0, 3 * n, 2, 1, 15)], dtype=np.int64)
    blocks, out = np.empty((5, 17)), np.empty(17)
    a = np.full(5, 0.2)
    result = block_median(acts, deltas, layers, bounds, a, 100, 1e-12, 1e-7, blocks, out)
    lam, iterations, converged, point, gram = result
    expected = np.stack([
        np.concatenate([(d1[lo:hi].T @ a1[lo:hi]).ravel(), d1[lo:hi].sum(0), d2[lo:hi].sum(0)])
        for lo, hi in zip(bounds[:-1], bounds[1:])
    ])
    np.testing.assert_allclose(blocks, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(gram, expected @ expected.T, rtol=1e-12, atol=1e-12)
    median = weiszfeld(torch.from_numpy(expected)).numpy()
    np.testing.assert_allclose(out, median, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(lam @ expected, out, rtol=1e-12, atol=1e-12)
    assert converged and point == -1 and iterations >= 1 and lam.min() >= 0 and abs(lam.sum() - 1) < 1e-12


def test_kernel_reports_a_nonfinite_block_and_writes_nothing():
    acts, deltas = np.ones(8), np.ones(8)
    deltas[5] = np.nan
    layers = np.array([(0, 1, 0, 1, 0, 0)], dtype=np.int64)
    out = np.full(1, 7.0)
    *_, point, _ = block_median(acts, deltas, layers, np.arange(0, 9, 2), np.full(4, 0.25), 100, 1e-7, 1e-7,
                                np.empty((4, 1)), out)
    assert point == NOT_FINITE and out[0] == 7.0


def _step(dtype, *, compiled, monkeypatch, inner_lr=1.0, diagnostics=False):
    torch.manual_seed(0)
    actor = Actor().to(dtype)
    batch = make_batch(61, dtype)
    opt = GMOMOptimizer(torch.optim.SGD(actor.parameters(), lr=0.0), num_blocks=8, diagnostics=diagnostics,
                        inner=functools.partial(torch.optim.SGD, lr=inner_lr), modules=actor)
    with monkeypatch.context() as patch:
        if not compiled:
            patch.setattr(FactorPacker, "pack", lambda self, *args: None)
        opt.zero_grad()
        opt.backward(ratio_loss(actor, batch))
        assert (opt._pending.blocks.packed is not None) == compiled
        opt.step()
    return actor, batch, opt


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_step_equals_the_general_path_and_the_median_of_block_backwards(dtype, monkeypatch):
    actor, batch, opt = _step(dtype, compiled=True, monkeypatch=monkeypatch, inner_lr=0.5, diagnostics=True)
    general_actor, _, general = _step(dtype, compiled=False, monkeypatch=monkeypatch, inner_lr=0.5, diagnostics=True)
    tol = dict(rtol=1e-5, atol=1e-7) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-12)
    for p, q in zip(actor.parameters(), general_actor.parameters()):
        assert p.grad.dtype == dtype and p.grad.shape == p.shape
        torch.testing.assert_close(p.grad, q.grad, **tol)
    params = list(actor.parameters())
    ref = block_loop(lambda: ratio_loss(actor, batch), params, 61, 8)
    expected = 0.5 * weiszfeld(torch.cat([ref[p].double().flatten(1) for p in params], 1))
    got = torch.cat([p.grad.double().flatten() for p in params])
    assert (got - expected).norm() <= 1e-6 * expected.norm()  # the median's tolerance: 1e-7 relative to its norm
    (info,), (general_info,) = opt.last_step, general.last_step
    torch.testing.assert_close(info.block_grad_norms, general_info.block_grad_norms, **tol)
    torch.testing.assert_close(info.weights, general_info.weights, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(info.mean_median_distance, general_info.mean_median_distance, **tol)


def test_the_general_path_takes_over_a_nonfinite_block(monkeypatch):
    actor = Actor()
    obs, action, old_logp, adv = make_batch(64)
    obs[9, 0] = float("inf")  # sample 9 (block 1): NaN gradients, finite loss
    opt = GMOMOptimizer(torch.optim.SGD(actor.parameters(), lr=0.1), num_blocks=8, modules=actor)
    before = [p.detach().clone() for p in actor.parameters()]
    loss = ratio_loss(actor, (obs, action, old_logp, adv)).nan_to_num(0.0)
    opt.backward(loss)
    assert opt._pending.blocks.packed is not None
    with pytest.raises(ValueError, match=r"blocks \[1\]"):
        opt.step()
    for b, p in zip(before, actor.parameters()):
        assert torch.equal(b, p)


def _packed(model, loss):
    engine = GroupGradients(list(model.parameters()))
    return engine.group_grams(loss(model), SampleGroups(16, 4)).packed


def test_only_linear_layers_and_broadcasts_are_packed():
    x = torch.randn(16, 5)
    mlp = nn.Sequential(nn.Linear(5, 4), nn.Tanh(), nn.Linear(4, 1, bias=False))
    assert _packed(mlp, lambda m: m(x).squeeze(1)) is not None
    shared = nn.Linear(5, 5)
    assert _packed(shared, lambda m: m(m(x)).sum(1)) is None  # called twice: the layer rules sum the calls
    assert _packed(nn.Sequential(nn.Linear(5, 4), nn.LayerNorm(4)), lambda m: m(x).sum(1)) is None
    assert _packed(nn.Linear(5, 2), lambda m: m(x.view(16, 1, 5).expand(16, 3, 5)).sum((1, 2))) is None  # 3-D input
    frozen = nn.Linear(5, 2)
    frozen.bias.requires_grad_(False)
    assert _packed(frozen, lambda m: m(x).sum(1)) is None
    assert _packed(nn.Linear(5, 2).double(), lambda m: m(x.double()).sum(1)) is not None
    assert _packed(nn.Linear(5, 2).half(), lambda m: m(x.half()).float().sum(1)) is None


def test_linear_calls_come_from_the_graph_and_other_layers_hooks_only_in_grad_mode(monkeypatch):
    exact = []
    monkeypatch.setattr(GroupGradients, "_exact_gradients",
                        lambda self, loss, params, groups, retain: exact.extend(params) or {})
    model = nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.LayerNorm(4), nn.Linear(4, 1))
    engine = GroupGradients(model.parameters(), modules=model)
    hooked = lambda: [len(m._forward_hooks) for m in model]  # noqa: E731
    assert hooked() == [0, 0, 1, 0] and len(model._forward_pre_hooks) == 1  # the LayerNorm, and the switch
    x = torch.randn(8, 3)
    with torch.no_grad():
        model(x)
    assert hooked() == [0, 0, 0, 0]
    with torch.inference_mode():
        model(x)
    assert hooked() == [0, 0, 0, 0]
    grads = engine.group_gradients(model(x).squeeze(1), SampleGroups(8, 2))  # a grad-mode call puts it back
    assert hooked() == [0, 0, 1, 0] and not exact
    ref = block_loop(lambda: model(x).squeeze(1), list(model.parameters()), 8, 2)
    for p in model.parameters():
        torch.testing.assert_close(grads[p], ref[p])
    engine.recording = False  # paused: not even the switch is left on the model
    assert hooked() == [0, 0, 0, 0] and not model._forward_pre_hooks
    engine.recording = True
    assert hooked() == [0, 0, 1, 0] and len(model._forward_pre_hooks) == 1
    engine.close()
    assert not model._forward_pre_hooks and hooked() == [0, 0, 0, 0]


def _spy_exact(monkeypatch):
    """The parameters sent to the exact path, which still runs."""
    exact = []
    original = GroupGradients._exact_gradients

    def spy(self, loss, params, groups, retain):
        exact.extend(params)
        return original(self, loss, params, groups, retain)

    monkeypatch.setattr(GroupGradients, "_exact_gradients", spy)
    return exact


def test_a_linear_weight_used_another_way_sends_its_layer_to_the_exact_path(monkeypatch):
    exact = _spy_exact(monkeypatch)
    layer = nn.Linear(3, 2)
    engine = GroupGradients(layer.parameters(), modules=layer)
    x = torch.randn(8, 3)

    def loss():
        return layer(x).square().sum(1) + nn.functional.linear(x, layer.weight).sum(1)  # the weight alone, no bias

    grads = engine.group_gradients(loss(), SampleGroups(8, 4))
    assert {id(p) for p in exact} == {id(layer.weight), id(layer.bias)}
    ref = block_loop(loss, list(layer.parameters()), 8, 4)
    for p in layer.parameters():
        torch.testing.assert_close(grads[p], ref[p])


class Tied(nn.Module):  # an embedding whose weight is also the output layer's (weight tying)
    def __init__(self):
        super().__init__()
        self.embed, self.hidden = nn.Embedding(7, 4), nn.Linear(4, 4)

    def forward(self, tokens):
        return nn.functional.linear(torch.tanh(self.hidden(self.embed(tokens))), self.embed.weight)


def _penalised(m, x):  # a weight decay term inside each sample's loss
    return m.hidden(x).square().sum(1) + m.hidden.weight.square().sum()


def _bias_broadcast(m, x):  # the bias also meets the batch through an expand of its own
    out = m.hidden(x)
    return (out * m.hidden.bias.expand_as(out)).sum(1)


def _tied(m, x):
    return m(torch.arange(8) % 7).log_softmax(1)[:, 0]


@pytest.mark.parametrize("watched", [False, True], ids=["global hook", "modules"])
@pytest.mark.parametrize("loss_fn", [_penalised, _bias_broadcast, _tied], ids=lambda f: f.__name__)
def test_a_layer_parameter_used_outside_its_calls_gets_its_whole_gradient(loss_fn, watched, monkeypatch):
    exact = _spy_exact(monkeypatch)
    torch.manual_seed(0)
    model, x = Tied(), torch.randn(8, 4)
    engine = GroupGradients(model.parameters(), modules=model if watched else None)
    params = list(model.parameters())
    grads = engine.group_gradients(loss_fn(model, x), SampleGroups(8, 4))
    reused = model.embed if loss_fn is _tied else model.hidden
    assert {id(p) for p in reused.parameters()} <= {id(p) for p in exact}
    ref = block_loop(lambda: loss_fn(model, x), params, 8, 4)
    for p in params:
        if p in grads.keys():
            torch.testing.assert_close(grads[p], ref[p])
    engine.close()


def test_gmom_with_a_weight_decay_term_in_the_loss_takes_the_general_path():
    torch.manual_seed(0)
    model, x = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 1)), torch.randn(16, 4)

    def loss():
        return model(x).squeeze(1).square() + 0.1 * model[0].weight.square().sum()

    opt = GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=1.0), num_blocks=4, modules=model)
    opt.zero_grad()
    opt.backward(loss())
    assert opt._pending.blocks.packed is None  # the first layer's weight is not only the layer's: no compiled path
    ref = block_loop(loss, list(model.parameters()), 16, 4)
    median = weiszfeld(torch.cat([ref[p].flatten(1) for p in model.parameters()], 1))
    opt.step()
    torch.testing.assert_close(torch.cat([p.grad.flatten() for p in model.parameters()]), median,
                               rtol=1e-4, atol=1e-6)


def test_step_hooks_run_like_torchs_own_and_the_profiler_sees_the_step():
    model = nn.Linear(2, 1)
    opt = GMOMOptimizer(torch.optim.SGD(model.parameters(), lr=0.1), num_blocks=2)
    seen = []
    handles = [
        register_optimizer_step_pre_hook(lambda o, a, k: seen.append(("global pre", type(o).__name__))),
        register_optimizer_step_post_hook(lambda o, a, k: seen.append(("global post", type(o).__name__))),
    ]
    x = torch.randn(4, 2)
    closures = []

    def closure():
        closures.append("replaced")
        opt.zero_grad()
        return model(x).squeeze(1)

    opt.register_step_pre_hook(lambda o, args, kwargs: ((o, closure), kwargs))  # hand step() another closure
    try:
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            loss = opt.step(lambda: pytest.fail("the pre-hook's closure runs instead"))
    finally:
        for handle in handles:
            handle.remove()
    assert closures == ["replaced"] and loss.shape == (4,)
    assert seen == [("global pre", "GMOMOptimizer"), ("global pre", "SGD"),  # the wrapper's, then the wrapped one's
                    ("global post", "SGD"), ("global post", "GMOMOptimizer")]
    assert any(e.name == "Optimizer.step#GMOMOptimizer.step" for e in prof.events())


def test_two_backwards_before_a_step_add_up_their_block_gradients():
    actor = Actor().double()
    first, second = make_batch(64, torch.float64), make_batch(64, torch.float64)
    second = (second[0] + 1.0, *second[1:])
    opt = GMOMOptimizer(torch.optim.SGD(actor.parameters(), lr=0.0), num_blocks=8, scope="all", modules=actor)
    opt.zero_grad()
    opt.backward(ratio_loss(actor, first))  # the packed factors, formed when the second backward adds to them
    opt.backward(ratio_loss(actor, second))
    opt.step()
    params = list(actor.parameters())
    blocks = [block_loop(lambda: ratio_loss(actor, batch), params, 64, 8) for batch in (first, second)]
    summed = torch.cat([(blocks[0][p] + blocks[1][p]).flatten(1) for p in params], 1)
    got = torch.cat([p.grad.flatten() for p in params])
    expected = weiszfeld(summed)
    assert (got - expected).norm() <= 1e-6 * expected.norm()


_KERNEL_RESULTS = """
import sys
import numpy as np
from robustgrad import _kernels
rng = np.random.default_rng(0)
x = rng.standard_normal((7, 5)) * np.array([1.0, 1.0, 1.0, 1.0, 30.0, 1.0, 1.0])[:, None]
gram = x @ x.T
a = np.full(7, 1.0 / 7.0)
lam, iterations, converged, point = _kernels.gram_median(gram, a, 100, 1e-10, 1e-12)
acts, deltas = rng.standard_normal(21 * 4), rng.standard_normal(21 * 3 + 21 * 2)
layers = np.array([(0, 4, 0, 3, 1, 0), (0, 0, 63, 2, 1, 15)], dtype=np.int64)
bounds = np.array([0, 3, 6, 9, 12, 15, 18, 21], dtype=np.int64)
out, blocks = np.empty(17), np.empty((7, 17))
block = _kernels.block_median(acts, deltas, layers, bounds, a, 100, 1e-10, 1e-12, blocks, out)
np.savez(sys.argv[1], lam=lam, iterations=iterations, point=point, out=out, block_lam=block[0], gram=block[4],
         uncached=len(_kernels._uncached))
"""


def _kernel_results(tmp_path, name, env=None, prelude=""):
    script = tmp_path / f"{name}.py"
    script.write_text(prelude + _KERNEL_RESULTS)
    result = tmp_path / f"{name}.npz"
    run = subprocess.run([sys.executable, str(script), str(result)], env={**os.environ, **(env or {})},
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    return dict(np.load(result)), run.stderr


def test_the_kernels_as_plain_python_give_the_compiled_numbers(tmp_path):
    compiled, _ = _kernel_results(tmp_path, "compiled")
    plain, _ = _kernel_results(tmp_path, "plain", env={"NUMBA_DISABLE_JIT": "1"})
    for key in ("lam", "out", "block_lam", "gram"):
        np.testing.assert_allclose(plain[key], compiled[key], rtol=1e-12, atol=1e-14)
    assert plain["iterations"] == compiled["iterations"] and plain["point"] == compiled["point"]
    assert compiled["iterations"] > 0  # the outlying point: a real iteration, not a vertex at once


@pytest.mark.slow  # compiles every kernel from scratch (~25-75 s)
def test_no_writable_cache_gives_one_warning_not_a_failed_import(tmp_path):
    """A read-only install, an unwritable HOME or NUMBA_CACHE_DIR: numba finds no cache locator. Played by removing
    every locator (as root, file permissions cannot)."""
    prelude = "import numba.core.caching as caching\ncaching.CacheImpl._locator_classes = []\n"
    uncached, stderr = _kernel_results(tmp_path, "uncached", prelude=prelude)
    compiled, _ = _kernel_results(tmp_path, "cached")
    assert stderr.count("numba cannot cache its compiled kernels") == 1
    assert uncached["uncached"] > 0 and compiled["uncached"] == 0
    for key in ("lam", "out", "gram"):
        np.testing.assert_array_equal(uncached[key], compiled[key])


def test_numba_is_used_in_one_file_only_so_an_edit_recompiles_every_kernel():
    """numba's cache is keyed by each function's file: a cached kernel calling one in another file would keep its
    old compiled callee after an edit of that file. Every kernel lives in robustgrad/_kernels.py."""
    package = Path(robustgrad.__file__).parent
    imports = re.compile(r"^\s*(import numba|from numba[.\w]* import)", re.MULTILINE)
    users = sorted(str(p.relative_to(package)) for p in package.rglob("*.py") if imports.search(p.read_text()))
    assert users == ["_kernels.py"]
