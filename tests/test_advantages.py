"""Tests for robustgrad.advantages: gae, clip_advantages, auto_threshold, AdvantageClipping."""

from __future__ import annotations

import doctest
import functools
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import robustgrad
import robustgrad.advantages as advantages_module
from robustgrad import AdvantageClipping, clip_advantages, gae
from robustgrad.advantages import AUTO_K, auto_threshold

MAD_TO_SIGMA = 1.4826022185056018  # 1 / Phi^{-1}(3/4), written out here independently of the module


def _random_rollout(T: int, E: int, *, seed: int, p_term: float = 0.05, p_trunc: float = 0.05):
    g = torch.Generator().manual_seed(seed)
    rewards = torch.randn(T, E, generator=g, dtype=torch.float64)
    values = torch.randn(T, E, generator=g, dtype=torch.float64)
    next_values = torch.randn(T, E, generator=g, dtype=torch.float64)
    u = torch.rand(T, E, generator=g, dtype=torch.float64)
    terminated = u < p_term
    truncated = (u >= p_term) & (u < p_term + p_trunc)
    # a few steps that are both terminated and truncated: termination wins (no bootstrap)
    both = torch.rand(T, E, generator=g) < 0.01
    terminated |= both
    truncated |= both
    return rewards, values, next_values, terminated, truncated


# --------------------------------------------------------------------------------------------------
# gae: references
# --------------------------------------------------------------------------------------------------


def test_gae_hand_computed_five_steps():
    # gamma = 0.5, lam = 0.5, so gamma * lam = 0.25. All numbers are exact binary fractions.
    # Episodes: steps 0-1 end with a TERMINATION at step 1; steps 2-3 end with a TRUNCATION at
    # step 3; step 4 starts a new episode that the rollout cuts off (bootstrap from next_values[4]).
    rewards = torch.tensor([1.0, 3.0, 0.0, 1.0, 3.0], dtype=torch.float64)
    values = torch.tensor([0.5, 1.0, 2.0, 1.0, 0.5], dtype=torch.float64)
    # next_values[0] = V(s_1) = 1; next_values[1] is ignored (termination), set to 100 to catch a
    # bootstrap; next_values[2] = V(s_3) = 1; next_values[3] = V(final obs of episode 2) = 2, which
    # is not values[4] = 0.5 (the reset observation); next_values[4] = 4 bootstraps the rollout end.
    next_values = torch.tensor([1.0, 100.0, 1.0, 2.0, 4.0], dtype=torch.float64)
    terminated = torch.tensor([False, True, False, False, False])
    truncated = torch.tensor([False, False, False, True, False])
    # delta_t = r_t + gamma * (1 - term_t) * next_values[t] - values[t]
    #   delta_0 = 1 + 0.5 * 1 - 0.5 = 1.0
    #   delta_1 = 3 + 0       - 1   = 2.0    (terminated: no bootstrap)
    #   delta_2 = 0 + 0.5 * 1 - 2   = -1.5
    #   delta_3 = 1 + 0.5 * 2 - 1   = 1.0    (truncated: bootstrap from V(final obs) = 2)
    #   delta_4 = 3 + 0.5 * 4 - 0.5 = 4.5    (rollout end: bootstrap)
    # A_t = delta_t + 0.25 * (1 - done_t) * A_{t+1}, A_5 = 0
    #   A_4 = 4.5
    #   A_3 = 1.0                       (done: nothing carried across the truncation)
    #   A_2 = -1.5 + 0.25 * 1.0 = -1.25
    #   A_1 = 2.0                       (done: terminated)
    #   A_0 = 1.0 + 0.25 * 2.0 = 1.5
    expected = torch.tensor([1.5, 2.0, -1.25, 1.0, 4.5], dtype=torch.float64)
    adv = gae(rewards, values, next_values, terminated, truncated, gamma=0.5, lam=0.5)
    assert torch.equal(adv, expected)


def _naive_gae(rewards, values, next_values, terminated, truncated, gamma, lam):
    """O(T^2) reference: A_t = sum_l (gamma*lam)^l delta_{t+l}, summed to the end of t's episode."""
    T, E = rewards.shape
    r, v, nv = rewards.tolist(), values.tolist(), next_values.tolist()
    term, trunc = terminated.tolist(), truncated.tolist()
    out = [[0.0] * E for _ in range(T)]
    for e in range(E):
        delta = [r[t][e] + (0.0 if term[t][e] else gamma * nv[t][e]) - v[t][e] for t in range(T)]
        for t in range(T):
            total, weight = 0.0, 1.0
            for k in range(t, T):
                total += weight * delta[k]
                if term[k][e] or trunc[k][e]:
                    break
                weight *= gamma * lam
            out[t][e] = total
    return torch.tensor(out, dtype=torch.float64)


@pytest.mark.parametrize("gamma, lam", [(0.99, 0.95), (0.9, 0.5), (1.0, 1.0), (0.0, 0.7)])
def test_gae_matches_naive_sum_of_discounted_deltas(gamma, lam):
    rollout = _random_rollout(96, 5, seed=1)
    adv = gae(*rollout, gamma=gamma, lam=lam)
    ref = _naive_gae(*rollout, gamma, lam)
    assert adv.dtype == torch.float64
    torch.testing.assert_close(adv, ref, rtol=0.0, atol=1e-10)


def _discounted_returns_minus_values(rewards, values, next_values, terminated, truncated, gamma):
    """Monte Carlo: G_t = sum of discounted rewards to the episode's end + discounted bootstrap."""
    T, E = rewards.shape
    out = torch.zeros(T, E, dtype=torch.float64)
    for e in range(E):
        for t in range(T):
            g, discount, end = 0.0, 1.0, T - 1
            for k in range(t, T):
                g += discount * float(rewards[k, e])
                discount *= gamma
                if terminated[k, e] or truncated[k, e]:
                    end = k
                    break
            if not terminated[end, e]:  # truncation or rollout end: bootstrap from V(s_{end+1})
                g += discount * float(next_values[end, e])
            out[t, e] = g - float(values[t, e])
    return out


def test_gae_lambda_one_is_discounted_return_minus_value():
    rewards, values, next_values, terminated, truncated = _random_rollout(80, 3, seed=2)
    # A consistent rollout: inside an episode s_{t+1} is the next step's observation, so
    # next_values[t] = values[t + 1]; at truncations and at the rollout end it stays V(final obs).
    done = terminated | truncated
    next_values[:-1] = torch.where(done[:-1], next_values[:-1], values[1:])
    rollout = (rewards, values, next_values, terminated, truncated)
    adv = gae(*rollout, gamma=0.97, lam=1.0)
    ref = _discounted_returns_minus_values(*rollout, gamma=0.97)
    torch.testing.assert_close(adv, ref, rtol=0.0, atol=1e-10)


def test_gae_lambda_zero_is_td_error():
    rewards, values, next_values, terminated, truncated = _random_rollout(50, 4, seed=3)
    adv = gae(rewards, values, next_values, terminated, truncated, gamma=0.9, lam=0.0)
    delta = rewards + 0.9 * next_values * (~terminated) - values
    torch.testing.assert_close(adv, delta, rtol=0.0, atol=1e-12)


# --------------------------------------------------------------------------------------------------
# gae: shapes, dtypes, flags
# --------------------------------------------------------------------------------------------------


def test_gae_vectorised_over_envs_equals_per_env():
    rollout = _random_rollout(40, 6, seed=4)
    adv = gae(*rollout)
    for e in range(6):
        column = gae(*(x[:, e] for x in rollout))
        assert column.shape == (40,)
        torch.testing.assert_close(adv[:, e], column, rtol=0.0, atol=1e-12)


def test_gae_integer_and_float_flags_equal_bool_flags():
    r, v, nv, term, trunc = _random_rollout(30, 2, seed=5)
    expected = gae(r, v, nv, term, trunc)
    assert torch.equal(gae(r, v, nv, term.long(), trunc.to(torch.uint8)), expected)
    assert torch.equal(gae(r, v, nv, term.double(), trunc.float()), expected)


def test_gae_returns_rewards_dtype_and_ignores_next_values_at_terminations():
    r, v, nv, term, trunc = _random_rollout(30, 2, seed=6)
    term[3, 0] = True
    nv_nan = nv.clone()
    nv_nan[term] = float("nan")  # never read: termination does not bootstrap
    adv32 = gae(r.float(), v, nv_nan, term, trunc)
    assert adv32.dtype == torch.float32 and adv32.device == r.device
    assert torch.isfinite(adv32).all()
    torch.testing.assert_close(adv32, gae(r, v, nv, term, trunc).float())


def test_gae_is_differentiable_in_values():
    r, v, nv, term, trunc = _random_rollout(10, 1, seed=7)
    v = v.clone().requires_grad_(True)
    gae(r, v, nv, term, trunc).sum().backward()
    assert v.grad is not None and torch.isfinite(v.grad).all()


def test_gae_empty_rollout():
    z = torch.zeros(0, 3)
    f = torch.zeros(0, 3, dtype=torch.bool)
    assert gae(z, z, z, f, f).shape == (0, 3)


# --------------------------------------------------------------------------------------------------
# gae: bad input
# --------------------------------------------------------------------------------------------------


def _good_inputs():
    x = torch.zeros(4, 2)
    f = torch.zeros(4, 2, dtype=torch.bool)
    return [x, x.clone(), x.clone(), f, f.clone()]


@pytest.mark.parametrize("index, name", [(1, "values"), (2, "next_values"), (3, "terminated"), (4, "truncated")])
def test_gae_shape_mismatch_names_the_input(index, name):
    args = _good_inputs()
    args[index] = args[index][:, :1]
    with pytest.raises(ValueError, match=rf"^{name} must have the shape of rewards \(4, 2\), got \(4, 1\)"):
        gae(*args)


def test_gae_rejects_three_dimensional_inputs():
    args = [x.unsqueeze(-1) for x in _good_inputs()]
    with pytest.raises(ValueError, match=r"rewards must have shape \[T\] or \[T, E\], got shape \(4, 2, 1\)"):
        gae(*args)


@pytest.mark.parametrize("name", ["gamma", "lam"])
@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan")])
def test_gae_rejects_gamma_lam_outside_unit_interval(name, bad):
    with pytest.raises(ValueError, match=rf"{name} must be in \[0, 1\], got {bad}"):
        gae(*_good_inputs(), **{name: bad})


@pytest.mark.parametrize("bad", ["0.9", True, torch.tensor(0.9)])
def test_gae_rejects_non_real_gamma(bad):
    with pytest.raises(TypeError, match="gamma must be a real number in"):
        gae(*_good_inputs(), gamma=bad)


@pytest.mark.parametrize("index, name", [(0, "rewards"), (1, "values"), (2, "next_values")])
def test_gae_rejects_non_finite(index, name):
    args = _good_inputs()
    args[index][2, 1] = float("inf")
    with pytest.raises(ValueError, match=rf"{name} must be finite.*1 NaN/inf value\(s\) out of 8"):
        gae(*args)


def test_gae_rejects_nan_next_value_where_it_bootstraps():
    args = _good_inputs()
    args[2][1, 0] = float("nan")
    args[4][1, 0] = True  # truncated: next_values is read
    with pytest.raises(ValueError, match="next_values must be finite at non-terminated steps"):
        gae(*args)


@pytest.mark.parametrize("index, name", [(0, "rewards"), (1, "values"), (2, "next_values")])
def test_gae_rejects_integer_value_tensors(index, name):
    args = _good_inputs()
    args[index] = args[index].long()
    with pytest.raises(TypeError, match=rf"{name} must have a floating-point dtype, got torch.int64"):
        gae(*args)


def test_gae_rejects_non_tensor_inputs():
    args = _good_inputs()
    args[0] = [0.0] * 4
    with pytest.raises(TypeError, match="rewards must be a torch.Tensor, got list"):
        gae(*args)
    args = _good_inputs()
    args[3] = [[False, False]] * 4
    with pytest.raises(TypeError, match="terminated must be a torch.Tensor"):
        gae(*args)


def test_gae_rejects_non_binary_flags():
    args = _good_inputs()
    args[3] = torch.zeros(4, 2)
    args[3][0, 0] = 2.0
    with pytest.raises(ValueError, match=r"terminated must hold bool or 0/1 flags"):
        gae(*args)


# --------------------------------------------------------------------------------------------------
# clip_advantages / auto_threshold
# --------------------------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    values=st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=50),
    a=st.floats(-1e3, 1e3),
    b=st.floats(-1e3, 1e3),
)
def test_clip_respects_fixed_bounds(values, a, b):
    lower, upper = min(a, b), max(a, b)
    adv = torch.tensor(values, dtype=torch.float64)
    out = clip_advantages(adv, lower=lower, upper=upper)
    assert out.shape == adv.shape and out.dtype == adv.dtype
    assert (out >= lower).all() and (out <= upper).all()
    inside = (adv >= lower) & (adv <= upper)
    assert torch.equal(out[inside], adv[inside])


def test_clip_one_sided_and_auto_bounds_respected():
    adv = torch.randn(500, 4, dtype=torch.float64) * 3.0
    assert torch.equal(clip_advantages(adv, lower=-1.0), adv.clamp(min=-1.0))
    assert torch.equal(clip_advantages(adv, upper=0.5), adv.clamp(max=0.5))
    both = clip_advantages(adv, lower="auto", upper="auto")
    assert both.min() >= auto_threshold(adv, "lower") and both.max() <= auto_threshold(adv, "upper")


def test_clip_without_bounds_returns_a_copy():
    adv = torch.randn(10)
    out = clip_advantages(adv)
    assert torch.equal(out, adv) and out.data_ptr() != adv.data_ptr()


def test_auto_threshold_formula_with_even_count():
    # median of [0, 1, 2, 7] = 1.5; |x - 1.5| = [1.5, 0.5, 0.5, 5.5] -> MAD = (0.5 + 1.5) / 2 = 1.0
    adv = torch.tensor([0.0, 1.0, 2.0, 7.0], dtype=torch.float64)
    assert auto_threshold(adv) == pytest.approx(1.5 - AUTO_K * MAD_TO_SIGMA * 1.0, abs=1e-12)
    assert auto_threshold(adv, side="upper") == pytest.approx(1.5 + AUTO_K * MAD_TO_SIGMA * 1.0, abs=1e-12)
    assert AUTO_K == 4.0


@pytest.mark.parametrize("seed", range(10))
def test_auto_leaves_gaussian_advantages_almost_untouched(seed):
    g = torch.Generator().manual_seed(seed)
    adv = torch.randn(2048, generator=g)
    out = clip_advantages(adv, lower="auto", upper="auto")
    changed = (out != adv).float().mean().item()
    assert changed < 0.01
    assert (out - adv).abs().max().item() < 1.0
    # robust scale estimates sigma = 1: threshold near -4 (sd of 4 * sigma_hat is about 0.11 here)
    assert auto_threshold(adv) == pytest.approx(-AUTO_K, abs=0.4)


def test_auto_clip_fraction_on_gaussians_is_tiny_on_average():
    g = torch.Generator().manual_seed(123)
    adv = torch.randn(200, 2048, generator=g)
    fractions = [(clip_advantages(row, lower="auto") != row).float().mean().item() for row in adv]
    # k = 4: expected one-sided fraction Phi(-4) = 3.2e-5 per sample
    assert sum(fractions) / len(fractions) < 2e-4


def test_auto_cuts_a_planted_outlier_to_the_threshold():
    g = torch.Generator().manual_seed(0)
    adv = torch.randn(2048, generator=g, dtype=torch.float64)
    adv[17] = -50.0
    threshold = auto_threshold(adv)
    assert threshold == pytest.approx(-AUTO_K, abs=0.4)  # the outlier does not move it
    out = clip_advantages(adv, lower="auto")
    assert out[17].item() == pytest.approx(threshold, abs=1e-12)
    assert (out >= threshold).all()
    others = torch.arange(2048) != 17
    assert (out[others] != adv[others]).sum() <= 2


def test_auto_threshold_robust_to_heavy_negative_tail():
    # 5% of the batch from a heavy negative tail (-3|Cauchy|): the mean/std rule breaks down, MAD does not
    g = torch.Generator().manual_seed(1)
    bulk = torch.randn(1946, generator=g, dtype=torch.float64)
    tail = -3.0 * torch.distributions.Cauchy(0.0, 1.0).sample((102,)).abs().double()
    adv = torch.cat([bulk, tail])
    threshold = auto_threshold(adv)
    assert -5.0 < threshold < -3.5
    assert adv.mean() - AUTO_K * adv.std() < -10.0  # what a non-robust rule would use
    out = clip_advantages(adv, lower="auto")
    assert out.min() >= threshold


def test_auto_threshold_without_scale_clips_nothing():
    adv = torch.zeros(9)
    adv[0] = -100.0  # more than half tie: MAD = 0, no scale to measure
    assert auto_threshold(adv) == -100.0 and auto_threshold(adv, "upper") == 0.0
    assert torch.equal(clip_advantages(adv, lower="auto", upper="auto"), adv)


@settings(max_examples=40, deadline=None)
@given(scale=st.floats(0.01, 100.0), shift=st.floats(-100.0, 100.0), seed=st.integers(0, 2**16))
def test_auto_threshold_is_affine_equivariant(scale, shift, seed):
    g = torch.Generator().manual_seed(seed)
    adv = torch.randn(257, generator=g, dtype=torch.float64)
    adv[:5] *= 30.0  # some outliers
    moved = scale * adv + shift
    for side in ("lower", "upper"):
        expected = scale * auto_threshold(adv, side) + shift
        assert auto_threshold(moved, side) == pytest.approx(expected, rel=1e-9, abs=1e-9)
    # mirroring swaps the sides
    assert auto_threshold(-adv, "upper") == pytest.approx(-auto_threshold(adv, "lower"), abs=1e-12)


# clip_advantages: bad input


def test_clip_rejects_lower_above_upper_giving_both_values():
    with pytest.raises(ValueError, match=r"lower must not exceed upper, got lower=2.0 and upper=1.0"):
        clip_advantages(torch.randn(10), lower=2.0, upper=1.0)


def test_clip_rejects_fixed_lower_above_auto_upper():
    adv = torch.randn(100)
    with pytest.raises(ValueError, match=r"lower must not exceed upper, got lower=50.0 and upper=.*'auto'"):
        clip_advantages(adv, lower=50.0, upper="auto")


@pytest.mark.parametrize("name", ["lower", "upper"])
def test_clip_rejects_unknown_string(name):
    with pytest.raises(ValueError, match=rf"{name} must be None, a real number, or 'auto'; got the string 'Auto'"):
        clip_advantages(torch.randn(10), **{name: "Auto"})


@pytest.mark.parametrize("bad", [True, [1.0], torch.tensor(1.0)])
def test_clip_rejects_non_number_bound(bad):
    with pytest.raises(TypeError, match="lower must be None, a real number, or 'auto'"):
        clip_advantages(torch.randn(10), lower=bad)


def test_clip_rejects_nan_bound():
    with pytest.raises(ValueError, match="upper must be .* got NaN"):
        clip_advantages(torch.randn(10), upper=float("nan"))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_clip_rejects_non_finite_advantages(bad):
    adv = torch.randn(10)
    adv[3] = bad
    with pytest.raises(ValueError, match=r"adv must be finite, got 1 NaN/inf value\(s\) out of 10"):
        clip_advantages(adv, lower=-1.0)
    with pytest.raises(ValueError, match="adv must be finite"):
        auto_threshold(adv)


def test_clip_rejects_empty_and_non_float_advantages():
    with pytest.raises(ValueError, match=r"adv must be non-empty, got shape \(0,\)"):
        clip_advantages(torch.zeros(0), lower="auto")
    with pytest.raises(ValueError, match="adv must be non-empty"):
        auto_threshold(torch.zeros(0, 3))
    with pytest.raises(TypeError, match="adv must have a floating-point dtype, got torch.int64"):
        clip_advantages(torch.arange(5), lower=1.0)
    with pytest.raises(TypeError, match="adv must be a torch.Tensor, got list"):
        clip_advantages([1.0, 2.0], lower=1.0)


def test_auto_threshold_rejects_unknown_side():
    with pytest.raises(ValueError, match=r"side must be one of 'lower', 'upper'; got 'negative'"):
        auto_threshold(torch.randn(10), side="negative")


# --------------------------------------------------------------------------------------------------
# AdvantageClipping
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "lower, upper", [("auto", None), (None, "auto"), ("auto", "auto"), (-0.3, None), (-0.5, 0.5), (-1.0, "auto")]
)
def test_wrapper_equals_clip_of_gae(lower, upper):
    rollout = _random_rollout(256, 2, seed=8)
    rollout[0][5, 1] = -40.0  # an outlier reward -> a negative advantage outlier
    estimator = functools.partial(gae, gamma=0.99, lam=0.95)
    wrapped = AdvantageClipping(estimator, lower=lower, upper=upper)
    out = wrapped(*rollout)
    raw = gae(*rollout, gamma=0.99, lam=0.95)
    assert torch.equal(out, clip_advantages(raw, lower=lower, upper=upper))
    expected_lower = auto_threshold(raw, "lower") if lower == "auto" else lower
    expected_upper = auto_threshold(raw, "upper") if upper == "auto" else upper
    assert wrapped.last_lower == expected_lower and wrapped.last_upper == expected_upper
    below = raw < expected_lower if expected_lower is not None else torch.zeros_like(raw, dtype=torch.bool)
    above = raw > expected_upper if expected_upper is not None else torch.zeros_like(raw, dtype=torch.bool)
    assert wrapped.last_clip_fraction == (below | above).sum().item() / raw.numel()
    assert wrapped.last_clip_fraction == (out != raw).sum().item() / raw.numel()


def test_wrapper_default_is_auto_lower_and_passes_kwargs():
    rollout = _random_rollout(64, 1, seed=9)
    wrapped = AdvantageClipping(gae)
    assert wrapped.lower == "auto" and wrapped.upper is None
    assert wrapped.last_lower is None and wrapped.last_upper is None and wrapped.last_clip_fraction is None
    out = wrapped(*rollout, gamma=0.9, lam=0.8)
    assert torch.equal(out, clip_advantages(gae(*rollout, gamma=0.9, lam=0.8), lower="auto"))
    assert isinstance(wrapped.last_lower, float) and wrapped.last_upper is None


def test_wrapper_repr():
    assert repr(AdvantageClipping(gae)) == "AdvantageClipping(gae, lower='auto', upper=None)"
    wrapped = AdvantageClipping(functools.partial(gae, gamma=0.99, lam=0.95), lower=-2.0, upper="auto")
    assert repr(wrapped) == "AdvantageClipping(partial(gae, gamma=0.99, lam=0.95), lower=-2.0, upper='auto')"


def test_wrapper_rejects_non_callable_estimator():
    with pytest.raises(TypeError, match=r"estimator must be callable \(e.g. robustgrad.gae\), got 3 of type int"):
        AdvantageClipping(3)


def test_wrapper_rejects_non_tensor_output():
    wrapped = AdvantageClipping(lambda: [1.0, 2.0], lower=0.0)
    with pytest.raises(TypeError, match=r"the estimator .*<lambda> returned list, expected a torch.Tensor"):
        wrapped()


def test_wrapper_rejects_non_finite_output():
    with pytest.raises(ValueError, match="adv must be finite"):
        AdvantageClipping(lambda: torch.tensor([1.0, math.nan]), lower=0.0)()


def test_wrapper_validates_bounds_in_init():
    with pytest.raises(ValueError, match=r"lower must not exceed upper, got lower=1.0 and upper=-1.0"):
        AdvantageClipping(gae, lower=1.0, upper=-1.0)
    with pytest.raises(ValueError, match=r"upper must be None, a real number, or 'auto'; got the string 'max'"):
        AdvantageClipping(gae, upper="max")
    with pytest.raises(ValueError, match=r"needs at least one bound, got lower=None and upper=None"):
        AdvantageClipping(gae, lower=None)
    with pytest.raises(TypeError, match="lower must be None, a real number, or 'auto'; got False"):
        AdvantageClipping(gae, lower=False)
    with pytest.raises(ValueError, match="lower must be .* got NaN"):
        AdvantageClipping(gae, lower=float("nan"))


def test_wrapper_detects_crossing_auto_bound_at_call_time():
    wrapped = AdvantageClipping(lambda: torch.randn(100), lower=10.0, upper="auto")
    with pytest.raises(ValueError, match="lower must not exceed upper"):
        wrapped()


# --------------------------------------------------------------------------------------------------
# module surface
# --------------------------------------------------------------------------------------------------


def test_public_names_and_lazy_exports():
    assert set(advantages_module.__all__) == {"AUTO_K", "AdvantageClipping", "auto_threshold", "clip_advantages", "gae"}
    assert robustgrad.gae is gae
    assert robustgrad.clip_advantages is clip_advantages
    assert robustgrad.AdvantageClipping is AdvantageClipping


def test_docstring_examples():
    result = doctest.testmod(advantages_module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def test_wrapper_repr_of_positional_partials_and_callables_without_a_qualname():
    class Estimator:
        def __call__(self, adv):
            return adv

        def __repr__(self):
            return "Estimator()"

    def identity(scale, adv):
        return scale * adv

    wrapped = AdvantageClipping(functools.partial(identity, 2.0), lower=-1.0)
    assert repr(wrapped) == ("AdvantageClipping(partial(test_wrapper_repr_of_positional_partials_and_callables_"
                             "without_a_qualname.<locals>.identity, 2.0), lower=-1.0, upper=None)")
    assert repr(AdvantageClipping(Estimator(), upper=1.0)) == "AdvantageClipping(Estimator(), lower='auto', upper=1.0)"


def test_a_value_exactly_at_a_bound_is_not_counted_as_clipped():
    raw = torch.tensor([-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 4.0])
    wrapped = AdvantageClipping(lambda: raw.clone(), lower=-2.0, upper=3.0)
    out = wrapped()
    assert torch.equal(out, raw.clamp(-2.0, 3.0))
    assert wrapped.last_clip_fraction == 2 / 8  # -3 and 4; -2 and 3 sit on the bounds


def test_equal_bounds_are_allowed_and_clip_to_that_value():
    wrapped = AdvantageClipping(lambda: torch.tensor([-1.0, 0.5, 2.0]), lower=0.5, upper=0.5)
    assert torch.equal(wrapped(), torch.full((3,), 0.5))


def test_bound_errors_name_the_type_and_what_to_pass():
    with pytest.raises(TypeError, match=r"lower must be .*; got \[1\.0\] of type list"):
        AdvantageClipping(gae, lower=[1.0])
    with pytest.raises(ValueError) as error:
        AdvantageClipping(gae, lower=None, upper=None)
    assert str(error.value) == ("AdvantageClipping needs at least one bound, got lower=None and upper=None; "
                                "pass lower='auto' (the paper clips negative advantages) or a number")


def test_gae_of_a_one_step_rollout_by_hand():
    rewards, values = torch.tensor([[1.0, 2.0]]), torch.tensor([[0.5, 0.1]])
    next_values = torch.tensor([[2.0, 3.0]])
    terminated, truncated = torch.tensor([[False, True]]), torch.zeros(1, 2, dtype=torch.bool)
    adv = gae(rewards, values, next_values, terminated, truncated, gamma=0.9, lam=0.8)
    torch.testing.assert_close(adv, torch.tensor([[1.0 + 0.9 * 2.0 - 0.5, 2.0 - 0.1]]))


def test_gae_error_messages_say_what_was_given_and_what_to_do():
    rewards = torch.zeros(3)
    good = dict(values=torch.zeros(3), next_values=torch.zeros(3), terminated=torch.zeros(3, dtype=torch.bool),
                truncated=torch.zeros(3, dtype=torch.bool))
    with pytest.raises(TypeError) as error:
        gae(rewards, **good, gamma="0.9")
    assert str(error.value) == "gamma must be a real number in [0, 1], got '0.9' of type str"
    with pytest.raises(ValueError) as error:
        gae(rewards, **{**good, "values": torch.zeros(3, 1)})
    assert str(error.value) == ("values must have the shape of rewards (3,), got (3, 1); all inputs are time-major "
                                "[T] or [T, E] (squeeze a trailing critic dimension)")
    with pytest.raises(ValueError) as error:
        gae(rewards, **{**good, "next_values": torch.zeros(3, device="meta")})
    assert str(error.value) == "next_values is on meta but rewards is on cpu; move them to one device"
    with pytest.raises(TypeError) as error:
        gae(rewards, **{**good, "terminated": [0, 1, 0]})
    assert str(error.value) == "terminated must be a torch.Tensor of bool or 0/1 flags, got list"
