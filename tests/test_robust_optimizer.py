"""RobustOptimizer: each estimator's step against an oracle built from a loop of per-sample backwards and NumPy
(np.median, scipy.stats.trim_mean, a Weiszfeld loop), group overrides, the protocol and the errors."""

import copy
import functools

import numpy as np
import pytest
import scipy.stats
import torch
from torch import nn

from robustgrad import GMOMOptimizer, RobustOptimizer
from robustgrad.gmom import ESTIMATORS, estimators
from test_estimators import BLOCK_ORACLES, PER_SAMPLE_ORACLES, TOLERANCE


class Actor(nn.Module):
    """The PPO actor: tanh MLP mean and a bare log-std Parameter, Gaussian log-prob (through an expand)."""

    def __init__(self, obs=5, act=3, hidden=8):
        super().__init__()
        self.mean = nn.Sequential(nn.Linear(obs, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                  nn.Linear(hidden, act))
        self.log_std = nn.Parameter(0.1 * torch.randn(act))

    def loss(self, batch):
        """The PPO-NoClip surrogate per sample, −ρ·Â (heavy-tailed advantages)."""
        obs, action, old_logp, adv = batch
        mean = self.mean(obs)
        log_std = self.log_std.expand_as(mean)
        logp = -(0.5 * ((action - mean) * torch.exp(-log_std)).square() + log_std).sum(-1)
        return -(logp - old_logp).exp() * adv


def make_batch(n, seed=1):
    g = torch.Generator().manual_seed(seed)
    adv = torch.distributions.StudentT(1.5).sample((n,)).double()
    return (torch.randn(n, 5, generator=g, dtype=torch.float64), torch.randn(n, 3, generator=g, dtype=torch.float64),
            torch.randn(n, generator=g, dtype=torch.float64) - 3.0, adv)


def per_sample_grads(actor, batch, params):
    """Oracle: ``[N, D]`` float64 NumPy, one backward per sample."""
    rows = []
    for i in range(batch[0].shape[0]):
        loss = actor.loss(tuple(t[i:i + 1] for t in batch))[0]
        grads = torch.autograd.grad(loss, params)
        rows.append(torch.cat([g.flatten() for g in grads]).numpy())
    return np.stack(rows)


def numpy_estimate(name, samples, b=8, **options):
    """Oracle estimators on per-sample gradients ``[N, D]``: NumPy and scipy only (the table's oracles,
    test_estimators.py, on the block means or the per-sample norms)."""
    kind = ESTIMATORS[name].kind
    if kind == "mean":
        return samples.mean(0)
    if kind == "per-sample":
        weights = PER_SAMPLE_ORACLES[name](np.linalg.norm(samples, axis=1), **options)
        return (samples * weights[:, None]).mean(0)
    blocks = np.stack([block.mean(0) for block in np.array_split(samples, b)])
    return BLOCK_ORACLES[name](blocks, **options)


def stepped_grads(opt, actor, batch, params):
    opt.zero_grad()
    opt.backward(actor.loss(batch))
    opt.step()
    return np.concatenate([p.grad.flatten().numpy() for p in params])


def tolerance(name):
    # the geometric median stops at float32 resolution (DEFAULT_TOL), the Huber mean at 1e-7 scales; the others
    # are exact in float64
    return TOLERANCE.get(name, dict(rtol=1e-10, atol=1e-12))


@pytest.mark.parametrize("name", ESTIMATORS)
@pytest.mark.parametrize("n", [64, 61])
@pytest.mark.parametrize("inner", [None, functools.partial(torch.optim.SGD, lr=1.0)])
def test_each_estimator_equals_its_oracle(name, n, inner):
    actor = Actor().double()
    batch = make_batch(n)
    params = list(actor.parameters())
    opt = RobustOptimizer(torch.optim.SGD(params, lr=0.0), estimator=name, num_blocks=8, inner=inner, max_iter=500,
                          modules=actor)
    got = stepped_grads(opt, actor, batch, params)
    want = numpy_estimate(name, per_sample_grads(actor, batch, params))
    np.testing.assert_allclose(got, want, **tolerance(name))


def test_the_estimators_differ_on_heavy_tailed_gradients():
    """The oracle comparison above is not vacuous: on the same batch the five estimates are far apart."""
    actor = Actor().double()
    batch = make_batch(64)
    samples = per_sample_grads(actor, batch, list(actor.parameters()))
    estimates = {name: numpy_estimate(name, samples) for name in ESTIMATORS}
    for a in ESTIMATORS:
        for b in ESTIMATORS:
            if a < b:
                assert np.linalg.norm(estimates[a] - estimates[b]) > 1e-3 * np.linalg.norm(estimates["mean"])


def test_trimmed_mean_is_scipys_and_trim_zero_is_the_mean_of_block_means():
    blocks = torch.randn(8, 50, dtype=torch.float64) ** 3
    np.testing.assert_allclose(estimators.trimmed_mean(blocks, 1).numpy(), scipy.stats.trim_mean(blocks, 1 / 8, axis=0))
    np.testing.assert_allclose(estimators.trimmed_mean(blocks, 0).numpy(), blocks.mean(0).numpy())
    np.testing.assert_allclose(estimators.coordinate_median(blocks[:7]).numpy(), np.median(blocks[:7], axis=0))


def test_clip_weights_by_hand():
    norms = torch.tensor([1.0, 2.0, 3.0, 10.0, 0.0, 4.0], dtype=torch.float64)  # median (2 + 3) / 2 = 2.5
    weights = estimators.clip_weights(norms, 2.0)  # c = 5
    torch.testing.assert_close(weights, torch.tensor([1.0, 1.0, 1.0, 0.5, 1.0, 1.0], dtype=torch.float64))


@pytest.mark.parametrize("net_estimator,log_std_estimator", [
    ("gmom", "mean"), ("coordinate-median", "clipped-mean"), ("clipped-mean", "trimmed-mean"), ("mean", "gmom"),
])
def test_a_groups_estimator_key_overrides_the_default(net_estimator, log_std_estimator):
    actor = Actor().double()
    batch = make_batch(64)
    net, log_std = list(actor.mean.parameters()), [actor.log_std]
    sgd = torch.optim.SGD([{"params": net}, {"params": log_std, "estimator": log_std_estimator}], lr=0.0)
    opt = RobustOptimizer(sgd, estimator=net_estimator, num_blocks=8, max_iter=500, modules=actor)
    got = stepped_grads(opt, actor, batch, net + log_std)
    split = sum(p.numel() for p in net)
    np.testing.assert_allclose(got[:split], numpy_estimate(net_estimator, per_sample_grads(actor, batch, net)),
                               **tolerance(net_estimator))
    np.testing.assert_allclose(got[split:], numpy_estimate(log_std_estimator, per_sample_grads(actor, batch, log_std)),
                               **tolerance(log_std_estimator))


def test_gmom_with_a_mean_log_std_keeps_the_compiled_path():
    actor = Actor().float()
    batch = tuple(t.float() for t in make_batch(64))
    adam = torch.optim.Adam([{"params": actor.mean.parameters()}, {"params": [actor.log_std], "estimator": "mean"}])
    opt = RobustOptimizer(adam, estimator="gmom", num_blocks=8, diagnostics=True, modules=actor,
                          inner=functools.partial(torch.optim.SGD, lr=1.0))
    opt.zero_grad()
    opt.backward(actor.loss(batch))
    opt.step()
    assert [info.path for info in opt.last_step] == ["compiled"]


def test_gmom_optimizer_is_robust_optimizer_with_gmom_bit_for_bit():
    actors = [Actor(), Actor()]
    actors[1].load_state_dict(actors[0].state_dict())
    batch = tuple(t.float() for t in make_batch(64))
    inner = functools.partial(torch.optim.SGD, lr=1.0)
    opts = [GMOMOptimizer(torch.optim.Adam(actors[0].parameters(), lr=1e-2), num_blocks=8, inner=inner),
            RobustOptimizer(torch.optim.Adam(actors[1].parameters(), lr=1e-2), estimator="gmom", num_blocks=8,
                            inner=inner)]
    for _ in range(3):
        for actor, opt in zip(actors, opts):
            opt.zero_grad()
            opt.backward(actor.loss(batch))
            opt.step()
    for a, b in zip(actors[0].parameters(), actors[1].parameters()):
        assert torch.equal(a, b)


@pytest.mark.parametrize("name", ["mean", "clipped-mean", "coordinate-median"])
def test_backward_twice_accumulates_and_zero_grad_forgets(name):
    actor = Actor().double()
    params = list(actor.parameters())
    first, second = make_batch(32, seed=1), make_batch(32, seed=2)
    opt = RobustOptimizer(torch.optim.SGD(params, lr=0.0), estimator=name, num_blocks=4)
    opt.zero_grad()
    opt.backward(actor.loss(first))
    opt.backward(actor.loss(second))
    opt.step()
    got = np.concatenate([p.grad.flatten().numpy() for p in params])
    samples = [per_sample_grads(actor, batch, params) for batch in (first, second)]
    if name == "coordinate-median":  # the block gradients add up: the blocks of the summed loss are aggregated
        want = numpy_estimate(name, samples[0] + samples[1], b=4)
    else:  # each backward's estimate adds up (for clipped-mean, as Opacus accumulates clipped gradients)
        want = sum(numpy_estimate(name, s, b=4) for s in samples)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    opt.zero_grad()
    with pytest.raises(RuntimeError, match="call opt.backward"):
        opt.step()


def test_clipped_mean_step_state_dict_deepcopy_and_scheduler():
    actor = Actor().double()
    batch = make_batch(64)
    opt = RobustOptimizer(torch.optim.Adam(actor.parameters(), lr=1e-2), estimator="clipped-mean", clip_factor=1.0)
    scheduler = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.5)
    opt.zero_grad()
    opt.backward(actor.loss(batch))
    opt.step()
    scheduler.step()
    assert opt.param_groups[0]["lr"] == pytest.approx(5e-3)
    twin_actor = copy.deepcopy(actor)
    twin = RobustOptimizer(torch.optim.Adam(twin_actor.parameters(), lr=1.0), estimator="clipped-mean",
                           clip_factor=1.0)
    twin.load_state_dict(copy.deepcopy(opt.state_dict()))  # as torch.save + torch.load: no shared tensors
    copied = copy.deepcopy(opt)
    assert copied.estimator == "clipped-mean" and copied.clip_factor == 1.0
    for model, optimizer in ((actor, opt), (twin_actor, twin)):
        optimizer.zero_grad()
        optimizer.backward(model.loss(batch))
        optimizer.step()
    for a, b in zip(actor.parameters(), twin_actor.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_mean_and_clipped_mean_accept_fewer_samples_than_blocks():
    actor = Actor().double()
    opt = RobustOptimizer(torch.optim.SGD(actor.parameters(), lr=0.1), estimator="clipped-mean", num_blocks=8)
    opt.zero_grad()
    opt.backward(actor.loss(make_batch(3)))
    opt.step()
    blocked = RobustOptimizer(torch.optim.SGD(actor.parameters(), lr=0.1), estimator="trimmed-mean", num_blocks=8)
    with pytest.raises(ValueError, match="at least 8 are needed"):
        blocked.backward(actor.loss(make_batch(3)))


@pytest.mark.parametrize("kwargs,message", [
    (dict(estimator="median"), f"estimator must be one of {', '.join(map(repr, ESTIMATORS))}, got 'median'"),
    (dict(estimator="trimmed-mean", trim=4), r"trim must be an integer with 0 <= trim < num_blocks / 2 "
                                             r"\(num_blocks=8: at most 3\), got 4"),
    (dict(estimator="trimmed-mean", trim=-1), "trim must be an integer"),
    (dict(estimator="trimmed-mean", trim=1.5), r"trim must be an integer .*, got 1.5"),
    (dict(estimator="trimmed-mean", trim=True), r"trim must be an integer .*, got True"),
    (dict(estimator="clipped-mean", clip_factor=0.0), "clip_factor must be a finite number > 0"),
    (dict(clip_factor=float("inf")), "clip_factor must be a finite number > 0"),
    (dict(clip_factor=True), "clip_factor must be a finite number > 0 .*, got True"),
])
def test_bad_arguments_get_one_clear_error(kwargs, message):
    actor = Actor()
    with pytest.raises(ValueError, match=message):
        RobustOptimizer(torch.optim.SGD(actor.parameters(), lr=0.1), num_blocks=8, **kwargs)


def test_an_odd_number_of_blocks_names_the_largest_trim():
    actor = Actor()
    with pytest.raises(ValueError, match=r"\(num_blocks=7: at most 3\), got 4"):
        RobustOptimizer(torch.optim.SGD(actor.parameters(), lr=0.1), num_blocks=7, estimator="trimmed-mean", trim=4)


def test_a_bad_group_estimator_is_refused_when_built_and_when_changed():
    actor = Actor()
    groups = [{"params": actor.mean.parameters()}, {"params": [actor.log_std], "estimator": "meen"}]
    with pytest.raises(ValueError, match="param group 1's 'estimator' must be one of"):
        RobustOptimizer(torch.optim.SGD(groups, lr=0.1))
    opt = RobustOptimizer(torch.optim.SGD(actor.parameters(), lr=0.1), estimator="gmom", num_blocks=2)
    opt.param_groups[0]["estimator"] = "trimmed-mean"  # trim=1 needs more than 2 blocks
    with pytest.raises(ValueError, match="num_blocks=2: at most 0"):
        opt.backward(actor.loss(tuple(t.float() for t in make_batch(8))))


def test_a_group_changed_to_another_estimator_takes_effect():
    actor = Actor().double()
    batch = make_batch(64)
    params = list(actor.parameters())
    opt = RobustOptimizer(torch.optim.SGD(params, lr=0.0), estimator="gmom", num_blocks=8)
    opt.param_groups[0]["estimator"] = "coordinate-median"
    got = stepped_grads(opt, actor, batch, params)
    np.testing.assert_allclose(got, numpy_estimate("coordinate-median", per_sample_grads(actor, batch, params)),
                               rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("name, options", [("trimmed-mean", {"trim": 2}), ("clipped-mean", {"clip_factor": 0.7}),
                                           ("huber", {"huber_k": 0.8}), ("gmom", {"max_iter": 1})])
def test_a_groups_own_options_are_read_at_every_step_like_its_lr(name, options):
    """Per-group options: the group's key (set when built, or edited between steps as a scheduler would), else
    the wrapper's default; each step against the oracle at the options it had."""
    actor = Actor().double()
    batch = make_batch(64)
    net, log_std = list(actor.mean.parameters()), [actor.log_std]
    groups = [{"params": net, **options}, {"params": log_std}]
    opt = RobustOptimizer(torch.optim.SGD(groups, lr=0.0), estimator=name, num_blocks=8, max_iter=500)

    def expect(params, **given):
        if name == "gmom":  # a geometric median stopped after max_iter Weiszfeld steps: the library's own loop
            blocks = torch.stack([b.mean(0) for b in torch.from_numpy(per_sample_grads(actor, batch, params))
                                  .tensor_split(8)])
            return estimators.geometric_median_of_means(blocks, **given).numpy()
        return numpy_estimate(name, per_sample_grads(actor, batch, params), **given)

    got = stepped_grads(opt, actor, batch, net + log_std)
    split = sum(p.numel() for p in net)
    np.testing.assert_allclose(got[:split], expect(net, **options), **tolerance(name))
    np.testing.assert_allclose(got[split:], expect(log_std), **tolerance(name))
    if name == "gmom":
        full = expect(net, max_iter=500)
        assert np.linalg.norm(got[:split] - full) > 1e-6 * np.linalg.norm(full)  # 1 iteration is not 500
    else:
        assert np.linalg.norm(got[:split] - expect(net)) > 1e-6 * np.linalg.norm(expect(net))  # the key mattered
    edited = {key: value * 0.5 if isinstance(value, float) else 1 for key, value in options.items()}
    opt.param_groups[0].update(edited)  # as an lr scheduler edits "lr"
    got = stepped_grads(opt, actor, batch, net + log_std)
    np.testing.assert_allclose(got[:split], expect(net, **edited), **tolerance(name))


def test_group_options_round_trip_state_dict_and_old_copies_get_the_defaults():
    actor = Actor().double()
    groups = [{"params": list(actor.mean.parameters()), "trim": 2}, {"params": [actor.log_std]}]
    opt = RobustOptimizer(torch.optim.Adam(groups, lr=1e-3), estimator="trimmed-mean", num_blocks=8, huber_k=2.0)
    stepped_grads(opt, actor, make_batch(64), list(actor.parameters()))
    fresh = RobustOptimizer(torch.optim.Adam([{"params": list(actor.mean.parameters())}, {"params": [actor.log_std]}],
                                             lr=1e-3), estimator="trimmed-mean", num_blocks=8)
    fresh.load_state_dict(opt.state_dict())
    assert [g.get("trim") for g in fresh.param_groups] == [2, None]
    assert copy.deepcopy(opt).estimator_options["huber_k"] == 2.0
    old = opt.__getstate__()  # a copy pickled before estimator_options: its options as attributes
    del old["estimator_options"]
    old.update(max_iter=7, trim=3)
    revived = RobustOptimizer.__new__(RobustOptimizer)
    revived.__setstate__(old)
    assert (revived.max_iter, revived.trim, revived.clip_factor, revived.estimator_options["huber_k"]) == (
        7, 3, 2.0, estimators.HUBER_K)


def test_a_bad_group_option_is_refused_naming_the_group_and_an_unknown_option_the_choices():
    actor = Actor()
    groups = [{"params": list(actor.mean.parameters())}, {"params": [actor.log_std], "trim": 9}]
    with pytest.raises(ValueError, match=r"param group 1 \(trimmed-mean\): trim must be an integer"):
        RobustOptimizer(torch.optim.SGD(groups, lr=0.1), estimator="trimmed-mean", num_blocks=8)
    with pytest.raises(TypeError, match=r"unknown estimator options \['trimm'\]"):
        RobustOptimizer(torch.optim.SGD(actor.parameters(), lr=0.1), trimm=2)


def test_nonfinite_loss_raises_for_mean_even_with_skip_and_nothing_changes():
    actor = Actor().double()
    opt = RobustOptimizer(torch.optim.SGD(actor.parameters(), lr=0.1), estimator="mean", on_nonfinite="skip")
    before = [p.detach().clone() for p in actor.parameters()]
    loss = actor.loss(make_batch(16))
    loss = torch.cat([loss[:3], loss[3:4] * float("nan"), loss[4:]])
    with pytest.raises(ValueError, match="holds NaN/Inf"):
        opt.backward(loss)
    assert all(torch.equal(a, b) for a, b in zip(before, actor.parameters()))


def test_trimmed_mean_skips_bad_blocks_until_too_few_are_left():
    actor = Actor().double()
    opt = RobustOptimizer(torch.optim.SGD(actor.parameters(), lr=0.0), estimator="trimmed-mean", trim=1,
                          num_blocks=4, on_nonfinite="skip")
    batch = make_batch(16)
    loss = actor.loss(batch)
    bad = torch.ones(16, dtype=torch.float64)
    bad[0] = float("nan")  # block 0
    opt.zero_grad()
    opt.backward(loss * bad)
    opt.step()  # 3 blocks left, trim 1: the middle one
    samples = per_sample_grads(actor, batch, list(actor.parameters()))
    blocks = np.stack([block.mean(0) for block in np.array_split(samples, 4)])[1:]
    got = np.concatenate([p.grad.flatten().numpy() for p in actor.parameters()])
    np.testing.assert_allclose(got, np.median(blocks, axis=0), rtol=1e-10, atol=1e-12)
    bad[4] = float("nan")  # block 1 too: 2 blocks left
    opt.zero_grad()
    opt.backward(actor.loss(batch) * bad)
    with pytest.raises(ValueError, match="only 2 finite block gradients are left, too few for trim=1"):
        opt.step()
