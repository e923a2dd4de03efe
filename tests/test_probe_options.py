"""GradientTailProbe's options and inputs, each against a by-hand reference (the survivors of its mutation run):
the defaults it documents, the per-call overrides, the groups and parameters it accepts and refuses, and the graph it
leaves to the caller."""

import pytest
import torch
from torch import nn

from robustgrad import GradientTailProbe

N = 32


def _linear_and_loss(seed=0, out=1):
    torch.manual_seed(seed)
    layer = nn.Linear(3, out)
    x, y = torch.randn(N, 3), torch.randn(N, out)
    return layer, x, y, lambda: ((layer(x) - y) ** 2).sum(1)


def _per_sample_norms(params, per_sample_loss):
    """A loop of per-sample backwards: ‖∇θ ℓ_i‖ over `params` together."""
    losses = per_sample_loss()
    norms = []
    for i in range(N):
        grads = torch.autograd.grad(losses[i], params, retain_graph=True)
        norms.append(torch.sqrt(sum((g**2).sum() for g in grads)))
    return torch.stack(norms)


def test_a_layers_weight_and_bias_make_one_groups_norms():
    # the reference: a loop of per-sample backwards over both parameters of the one Linear layer
    layer, _, _, loss = _linear_and_loss()
    report = GradientTailProbe(layer).measure(loss())
    torch.testing.assert_close(report.grad_norms, _per_sample_norms(list(layer.parameters()), loss), rtol=1e-5, atol=0)


def test_a_single_parameter_and_a_parameter_listed_twice_are_one_parameter():
    torch.manual_seed(0)
    w = nn.Parameter(torch.randn(3))
    x = torch.randn(N, 3)
    loss = lambda: (x @ w) ** 2  # noqa: E731
    reference = _per_sample_norms([w], loss)
    for model in (w, [w, w]):
        torch.testing.assert_close(GradientTailProbe(model).measure(loss()).grad_norms, reference, rtol=1e-5, atol=0)


def test_the_default_seed_is_zero_and_seed_none_draws_from_torchs_rng():
    layer, _, _, loss = _linear_and_loss(out=2)
    default, zero, seven = GradientTailProbe(layer), GradientTailProbe(layer, seed=0), GradientTailProbe(layer, seed=7)
    assert (default.seed, seven.seed) == (0, 7)
    fractions = [p.measure(loss(), full=True).gaussian_fraction for p in (default, zero)]
    assert fractions[0] == fractions[1]
    unseeded = GradientTailProbe(layer, seed=None)
    torch.manual_seed(3)
    first = unseeded.measure(loss()).gaussian_fraction
    torch.manual_seed(3)
    assert unseeded.measure(loss()).gaussian_fraction == first


@pytest.mark.parametrize("n_directions", [0, True, 2.5])
def test_n_directions_must_be_a_positive_int(n_directions):
    layer, _, _, _ = _linear_and_loss()
    with pytest.raises(ValueError, match=r"^n_directions must be an int >= 1 \(App\. D uses 100\), got "):
        GradientTailProbe(layer, n_directions=n_directions)


def test_one_direction_is_enough():
    layer, _, _, loss = _linear_and_loss()
    assert GradientTailProbe(layer, n_directions=1).measure(loss()).gaussian_fraction in (0.0, 1.0)


@pytest.mark.parametrize("groups", [{"": None}, {1: None}, {"a/b": None}])
def test_a_group_name_is_a_non_empty_string_without_a_slash(groups):
    layer, _, _, _ = _linear_and_loss()
    with pytest.raises(ValueError):
        GradientTailProbe({name: layer for name in groups})


def test_the_full_report_is_chosen_per_call():
    layer, _, _, loss = _linear_and_loss(out=2)
    norms_only, full = GradientTailProbe(layer, full=False), GradientTailProbe(layer, full=True)
    assert norms_only.measure(loss(), full=True).gaussian_fraction is not None
    assert full.measure(loss(), full=False).gaussian_fraction is None
    assert norms_only.measure(loss()).gaussian_fraction is None and full.measure(loss()).gaussian_fraction is not None


@pytest.mark.parametrize("full", [True, False])
def test_max_grad_norm_clips_only_the_norms_above_it(full):
    # by hand: each sample's norm min(‖g_i‖, c) (clip_grad_norm_'s coefficient c / (‖g_i‖ + 1e-6), at most 1)
    layer, _, _, loss = _linear_and_loss()
    norms = GradientTailProbe(layer).measure(loss(), full=full).grad_norms
    bound = float(norms.median())
    clipped = GradientTailProbe(layer).measure(loss(), full=full, max_grad_norm=bound).grad_norms
    expected = norms * (bound / (norms + 1e-6)).clamp(max=1.0)
    torch.testing.assert_close(clipped, expected)
    assert torch.equal(clipped[norms < bound], norms[norms < bound])


@pytest.mark.parametrize("bound", [0, 0.0, -1.0])
def test_max_grad_norm_must_be_positive(bound):
    layer, _, _, loss = _linear_and_loss()
    with pytest.raises(ValueError, match="max_grad_norm must be a finite number > 0 or None"):
        GradientTailProbe(layer).measure(loss(), max_grad_norm=bound)


@pytest.mark.parametrize("exact", [True, False])
def test_measuring_leaves_the_graph_to_the_callers_backward(exact):
    layer, _, _, loss = _linear_and_loss()
    per_sample = loss()
    GradientTailProbe(layer, exact=exact).measure(per_sample)
    per_sample.mean().backward()  # the probe's backward retained the graph
    reference = torch.autograd.grad(loss().mean(), list(layer.parameters()))
    for p, g in zip(layer.parameters(), reference):
        torch.testing.assert_close(p.grad, g)


def test_a_ratio_straight_from_the_graph_is_a_scalar():
    layer, x, _, loss = _linear_and_loss()
    ratio = torch.exp(layer(x)[:, 0] - layer(x)[:, 0].detach())  # requires grad, all ones
    report = GradientTailProbe(layer).measure(loss(), scalars={"ratio": ratio, "copy": ratio.detach().numpy()})
    assert report.scalars["ratio"] == report.scalars["copy"]


@pytest.mark.parametrize("name", ["", 1])
def test_a_scalars_name_is_a_non_empty_string(name):
    layer, _, _, loss = _linear_and_loss()
    with pytest.raises(ValueError):
        GradientTailProbe(layer).measure(loss(), scalars={name: torch.ones(N)})


def test_a_detached_probe_counts_its_measurements_and_an_attached_one_every_tenth_step():
    layer, _, _, loss = _linear_and_loss()
    probe = GradientTailProbe(layer)
    for _ in range(3):
        probe.measure(loss())
    assert [record["step"] for record in probe.history] == [0, 1, 2]
    attached = GradientTailProbe(layer)
    attached.attach(torch.optim.SGD(layer.parameters(), lr=0.0))
    assert attached.every == 10


def test_tensorboard_tags_start_with_the_prefix():
    class Writer:
        def __init__(self):
            self.tags = []

        def add_scalar(self, tag, value, step):
            self.tags.append(tag)

    layer, _, _, loss = _linear_and_loss()
    writer = Writer()
    GradientTailProbe(layer, writer=writer, tag_prefix="probe-x").measure(loss())
    assert writer.tags and all(tag.startswith("probe-x/") for tag in writer.tags)


def test_the_errors_name_what_was_passed_and_where():
    with pytest.raises(TypeError, match=r"^model must be .*got int"):
        GradientTailProbe(5)
    layer, _, _, loss = _linear_and_loss()
    with pytest.raises(TypeError, match=r"model\['actor'\]"):
        GradientTailProbe({"actor": 5})
    with pytest.raises(RuntimeError, match="already freed by a backward: .*retain_graph=True$"):
        per_sample = loss()
        per_sample.mean().backward()
        GradientTailProbe(layer).measure(per_sample)


def test_the_refusals_say_what_to_do_in_full():
    layer, x, _, loss = _linear_and_loss()
    with pytest.raises(ValueError, match=r"^model is an empty mapping: pass name -> module \(or parameters\), e\.g\. "
                                         r"\{'actor': actor\}$"):
        GradientTailProbe({})
    with pytest.raises(ValueError, match=r"^a parameter of shape \(1, 3\) is in groups 'a' and 'b': each parameter "
                                         r"may belong to one group only$"):
        GradientTailProbe({"a": layer, "b": [layer.weight]})
    with pytest.raises(ValueError, match=r"the alpha-index splits N = K1\*K2 with K1, K2 >= 2; the paper uses batches "
                                         r"of 64"):
        GradientTailProbe(layer).measure(loss()[:3])
    probe = GradientTailProbe({"actor": layer})
    with pytest.raises(TypeError, match=r"^scalars must be a mapping name -> \[N\] values, got list$"):
        probe.measure(loss(), scalars=[1.0] * N)
    with pytest.raises(ValueError, match=rf"^scalars\['adv'\] has shape \(3,\), expected \[{N}\]: one value per sample "
                                         r"of per_sample_loss, in the same order$"):
        probe.measure(loss(), scalars={"adv": torch.ones(3)})
    with torch.no_grad():
        layer.bias.zero_()
    zero = x.clone()
    zero[5] = 0.0  # sqrt(u²) at u = 0: a finite loss whose gradient is 0/0 (one sample's: the Linear layer's rule)
    with pytest.raises(ValueError, match=r"^the per-sample gradients of group 'actor' of samples \[5\] hold NaN/Inf "
                                         r"although the loss is finite \(e\.g\. sqrt or log at 0 inside the loss\): "
                                         r"fix the loss before measuring it$"):
        probe.measure(torch.sqrt(layer(zero)[:, 0] ** 2))
