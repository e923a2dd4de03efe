"""Tests of robustgrad.tails against scipy, hand computations and known tail indices."""

from __future__ import annotations

import doctest
import importlib.util
import math
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from robustgrad import tails
from robustgrad.tails import (
    alpha_index,
    anderson_darling,
    anderson_darling_critical,
    gaussian_fraction,
    gaussian_fraction_gram,
    hill,
    kurtosis,
)

REPO = Path(__file__).resolve().parents[1]
AD_LEVELS = (0.15, 0.10, 0.05, 0.025, 0.01)


def scipy_a2(column: np.ndarray) -> float:
    # scipy >= 1.17 warns unless a p-value method is chosen; the statistic is the same either way.
    return float(scipy.stats.anderson(column, dist="norm", method="interpolate").statistic)


def test_docstring_examples_run() -> None:
    from robustgrad.tails import gaussianity, moments, tail_index

    results = [doctest.testmod(module, optionflags=doctest.ELLIPSIS) for module in (moments, tail_index, gaussianity)]
    assert sum(r.attempted for r in results) >= 6
    assert sum(r.failed for r in results) == 0


# ---------------------------------------------------------------------------------------------------------------------
# kurtosis
# ---------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("shape", "dim"),
    [((500,), 0), ((64, 7), 0), ((7, 64), 1), ((5, 40, 3), 1), ((5, 40, 3), -1), ((3, 4, 50), 2)],
)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
@pytest.mark.parametrize("root", [True, False])
def test_kurtosis_matches_scipy(shape: tuple[int, ...], dim: int, dtype: torch.dtype, root: bool) -> None:
    x = torch.distributions.StudentT(5.0).sample(shape).to(dtype)
    reference = scipy.stats.kurtosis(x.double().numpy(), axis=dim, fisher=False, bias=True)
    if root:
        reference = reference**0.25
    got = kurtosis(x, dim=dim, root=root)
    assert got.dtype == torch.float64 and got.device == x.device
    assert got.shape == reference.shape
    np.testing.assert_allclose(got.numpy(), reference, rtol=1e-12)


def test_kurtosis_accepts_numpy_and_returns_tensor() -> None:
    x = np.random.default_rng(0).lognormal(size=(200, 4)).astype(np.float32)
    got = kurtosis(x)
    assert isinstance(got, torch.Tensor) and got.dtype == torch.float64
    reference = scipy.stats.kurtosis(x.astype(np.float64), fisher=False, bias=True) ** 0.25
    np.testing.assert_allclose(got.numpy(), reference, rtol=1e-12)


def test_kurtosis_reference_values() -> None:
    g = torch.Generator().manual_seed(1)
    gaussian = torch.randn(200_000, generator=g, dtype=torch.float64)
    assert kurtosis(gaussian).item() == pytest.approx(3**0.25, abs=0.01)  # 1.316
    norms = torch.randn(20_000, 100, generator=g, dtype=torch.float64).norm(dim=1)
    assert kurtosis(norms).item() == pytest.approx(3**0.25, abs=0.02)  # norms of 100-dim Gaussians too
    n = 64
    one_outlier = torch.zeros(n, dtype=torch.float64)
    one_outlier[0] = 1.0
    assert kurtosis(one_outlier).item() == pytest.approx((n - 2 + 1 / (n - 1)) ** 0.25, rel=1e-12)
    assert kurtosis(one_outlier).item() == pytest.approx(2.806, abs=5e-4)


@settings(max_examples=40, deadline=None)
@given(
    values=st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=2, max_size=40),
    shift=st.floats(-1e3, 1e3),
    scale=st.floats(1e-3, 1e3),
)
def test_kurtosis_bounds_and_affine_invariance(values: list[float], shift: float, scale: float) -> None:
    x = torch.tensor(values, dtype=torch.float64)
    assume(bool(x.max() - x.min() > 1e-3 * x.abs().max().clamp_min(1.0)))  # constant samples are tested below
    n = len(values)
    kappa = kurtosis(x, root=False).item()
    assert 1.0 - 1e-9 <= kappa <= n - 2 + 1 / (n - 1) + 1e-9
    assert kurtosis(x * scale + shift, root=False).item() == pytest.approx(kappa, rel=1e-6)


# ---------------------------------------------------------------------------------------------------------------------
# Anderson-Darling
# ---------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [8, 64, 500])
def test_anderson_darling_matches_scipy(n: int) -> None:
    rng = np.random.default_rng(n)
    columns = np.stack(
        [rng.standard_normal(n), rng.exponential(size=n), rng.standard_t(3, size=n), rng.uniform(size=n) * 1e4 + 7],
        axis=1,
    )
    reference = np.array([scipy_a2(columns[:, j]) for j in range(columns.shape[1])])
    np.testing.assert_allclose(anderson_darling(columns).numpy(), reference, rtol=0, atol=1e-8)
    rows = torch.from_numpy(columns.T.copy())
    np.testing.assert_allclose(anderson_darling(rows, dim=1).numpy(), reference, rtol=0, atol=1e-8)
    single = columns.astype(np.float32)
    reference_single = [scipy_a2(column) for column in single.astype(np.float64).T]
    np.testing.assert_allclose(anderson_darling(torch.from_numpy(single)).numpy(), reference_single, rtol=0, atol=1e-8)


def test_anderson_darling_batched_shape() -> None:
    x = torch.randn(3, 64, 5)
    got = anderson_darling(x, dim=1)
    assert got.shape == (3, 5)
    assert got[2, 4].item() == pytest.approx(scipy_a2(x[2, :, 4].double().numpy()), abs=1e-8)


def test_anderson_darling_critical_values() -> None:
    assert anderson_darling_critical(64) == pytest.approx(0.752 / (1 + 0.75 / 64 + 2.25 / 64**2), rel=1e-15)
    assert round(anderson_darling_critical(64), 3) == 0.743
    with warnings.catch_warnings():
        # The legacy critical_values attribute (deprecated in scipy 1.17, removed in 1.19) is our reference.
        warnings.simplefilter("ignore", category=FutureWarning)
        warnings.simplefilter("ignore", category=DeprecationWarning)
        for n in (8, 20, 64, 1000):
            legacy = scipy.stats.anderson(np.arange(n, dtype=np.float64) ** 1.5, dist="norm")
            levels = [s / 100 for s in legacy.significance_level]
            assert levels == pytest.approx(list(AD_LEVELS))
            ours = [anderson_darling_critical(n, level) for level in AD_LEVELS]
            np.testing.assert_allclose(ours, legacy.critical_values, atol=5e-4 + 1e-12)  # scipy rounds to 3 decimals


def test_anderson_darling_rejects_heavy_tails_and_accepts_gaussians() -> None:
    g = torch.Generator().manual_seed(3)
    critical = anderson_darling_critical(64)
    gaussian = anderson_darling(torch.randn(64, 2000, generator=g))
    assert 0.92 <= (gaussian < critical).double().mean().item() <= 0.98  # nominal 95%
    cauchy = torch.distributions.Cauchy(0.0, 1.0).sample((64, 200))
    assert (anderson_darling(cauchy) < critical).double().mean().item() < 0.1


# ---------------------------------------------------------------------------------------------------------------------
# alpha-index
# ---------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("alpha", "seed"), [(2.0, 0), (1.5, 1), (1.0, 2), (0.7, 3)])
def test_alpha_index_recovers_stable_tail_index(alpha: float, seed: int) -> None:
    n = 64_000
    if alpha == 2.0:
        x = np.random.default_rng(seed).standard_normal(n)
    else:
        x = scipy.stats.levy_stable.rvs(alpha, 0.0, size=n, random_state=seed)
    x = x + 5.0  # not centred: alpha_index centres by the median
    assert alpha_index(x).item() == pytest.approx(alpha, abs=0.15)
    assert alpha_index(x, k1=250).item() == alpha_index(x).item()  # 64,000 = 250 * 256 is the default split


def test_alpha_index_median_vs_mean_centring() -> None:
    # For alpha < 1 the sample mean does not converge, so mean-centring (Simsekli et al.) breaks down.
    x = scipy.stats.levy_stable.rvs(0.5, 0.0, size=64_000, random_state=4)
    assert alpha_index(x).item() == pytest.approx(0.5, abs=0.1)
    assert alpha_index(x, center="mean").item() > 0.8


def test_alpha_index_hand_computation() -> None:
    x = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)  # K1 = 2: Y = (3, 7)
    expected = math.log(2) / ((math.log(3) + math.log(7)) / 2 - sum(math.log(v) for v in (1, 2, 3, 4)) / 4)
    assert alpha_index(x, center=None).item() == pytest.approx(expected, rel=1e-12)

    # Odd N = 9 (K1 = 3): median centring makes the median exactly 0, which is left out of the X-average.
    x = np.array([0.3, -1.2, 2.5, 0.9, -0.4, 1.7, -3.1, 0.2, 1.1])
    centred = x - np.median(x)
    y = centred.reshape(3, 3).sum(axis=1)
    nonzero = centred[centred != 0]
    assert nonzero.size == 8
    expected = math.log(3) / (np.log(np.abs(y)).mean() - np.log(np.abs(nonzero)).mean())
    assert alpha_index(x).item() == pytest.approx(expected, rel=1e-12)

    # Even N: the median is the midpoint of the two middle values.
    x = np.array([4.0, 1.0, 2.0, 8.0, -3.0, 0.5])  # median 1.5, K1 = 2
    centred = x - 1.5
    expected = math.log(2) / (np.log(np.abs(centred.reshape(3, 2).sum(1))).mean() - np.log(np.abs(centred)).mean())
    assert alpha_index(x).item() == pytest.approx(expected, rel=1e-12)
    mean_centred = x - x.mean()
    expected = math.log(2) / (
        np.log(np.abs(mean_centred.reshape(3, 2).sum(1))).mean() - np.log(np.abs(mean_centred)).mean()
    )
    assert alpha_index(x, center="mean").item() == pytest.approx(expected, rel=1e-12)


def test_alpha_index_along_dim_matches_rows() -> None:
    x = torch.distributions.Cauchy(0.0, 1.0).sample((3, 400)).double()
    batched = alpha_index(x, dim=1)
    assert batched.shape == (3,)
    for i in range(3):
        assert batched[i].item() == pytest.approx(alpha_index(x[i]).item(), rel=1e-12)
    assert alpha_index(x.T.contiguous(), dim=0).tolist() == pytest.approx(batched.tolist(), rel=1e-12)


# ---------------------------------------------------------------------------------------------------------------------
# gaussian_fraction
# ---------------------------------------------------------------------------------------------------------------------


def test_gaussian_fraction_separates_gaussian_from_heavy_tailed_noise() -> None:
    g = torch.Generator().manual_seed(5)
    noise = torch.randn(64, 1000, generator=g)
    fraction = gaussian_fraction(noise, generator=g)
    assert isinstance(fraction, float)
    assert fraction >= 0.85
    heavy = torch.exp(1.5 * torch.randn(64, 1, generator=g)) * torch.randn(64, 1000, generator=g)
    assert gaussian_fraction(heavy, generator=g) <= 0.3


def test_gaussian_fraction_matches_scipy_loop_on_same_directions() -> None:
    samples = torch.distributions.StudentT(4.0).sample((64, 300))
    fraction = gaussian_fraction(samples, n_directions=200, generator=torch.Generator().manual_seed(7))
    # The directions are the Gaussian draws of the same seeded generator, shape [D, M] (float32).
    directions = torch.randn(300, 200, generator=torch.Generator().manual_seed(7)).double()
    directions = directions / directions.norm(dim=0)
    projections = ((samples.double() - samples.double().mean(0)) @ directions).numpy()
    critical = anderson_darling_critical(64)
    expected = np.mean([scipy_a2(projections[:, k]) < critical for k in range(200)])
    assert fraction == pytest.approx(expected, abs=1e-12)
    assert 0.0 < fraction < 1.0


def test_gaussian_fraction_is_seeded_and_affine_invariant() -> None:
    samples = torch.distributions.StudentT(3.0).sample((64, 200)).double()
    first = gaussian_fraction(samples, generator=torch.Generator().manual_seed(1))
    assert gaussian_fraction(samples, generator=torch.Generator().manual_seed(1)) == first
    shifted = samples * 3.0 + torch.randn(200, dtype=torch.float64)
    assert gaussian_fraction(shifted, generator=torch.Generator().manual_seed(1)) == first
    assert gaussian_fraction(samples.numpy(), generator=torch.Generator().manual_seed(1)) == first


def test_gaussian_fraction_level() -> None:
    noise = torch.randn(64, 500)
    loose = gaussian_fraction(noise, n_directions=400, level=0.15, generator=torch.Generator().manual_seed(2))
    strict = gaussian_fraction(noise, n_directions=400, level=0.01, generator=torch.Generator().manual_seed(2))
    assert loose <= strict


# ---------------------------------------------------------------------------------------------------------------------
# Hill
# ---------------------------------------------------------------------------------------------------------------------


def test_hill_hand_computation_and_pareto() -> None:
    x = torch.tensor([-8.0, 1.0, 4.0, 2.0, 0.5], dtype=torch.float64)  # |x| sorted: 8, 4, 2, 1, 0.5
    expected = 1 / ((math.log(8) + math.log(4) + math.log(2)) / 3 - math.log(1))
    assert hill(x, k=3).item() == pytest.approx(expected, rel=1e-12)
    pareto = np.random.default_rng(0).pareto(2.0, size=(2, 100_000)) + 1.0  # classic Pareto, tail index 2
    estimates = hill(pareto, k=1000, dim=1)
    assert estimates.shape == (2,)
    np.testing.assert_allclose(estimates.numpy(), 2.0, atol=0.15)
    assert hill(pareto[0]).item() == pytest.approx(2.0, abs=0.3)  # default k = floor(sqrt(N)) = 316


# ---------------------------------------------------------------------------------------------------------------------
# Device
# ---------------------------------------------------------------------------------------------------------------------


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_results_stay_on_cuda() -> None:
    x = torch.randn(64, 50, device="cuda")
    for result in (kurtosis(x), anderson_darling(x), alpha_index(x), hill(x)):
        assert result.device == x.device and result.dtype == torch.float64
    np.testing.assert_allclose(anderson_darling(x).cpu().numpy(), anderson_darling(x.cpu()).numpy(), atol=1e-9)
    assert 0.0 <= gaussian_fraction(x, generator=torch.Generator(device="cuda").manual_seed(0)) <= 1.0
    assert 0.0 <= gaussian_fraction(x, generator=torch.Generator().manual_seed(0)) <= 1.0


# ---------------------------------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------------------------------

ESTIMATORS = {
    "kurtosis": kurtosis,
    "alpha_index": alpha_index,
    "anderson_darling": anderson_darling,
    "hill": hill,
    # gaussian_fraction takes [N, D]: 1-D inputs become one column.
    "gaussian_fraction": lambda x: gaussian_fraction(x[:, None] if getattr(x, "ndim", 0) == 1 else x),
}
NAMES = sorted(ESTIMATORS)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (torch.arange(64), "dtype torch.int64.*double"),
        (torch.ones(64, dtype=torch.bool), "dtype torch.bool"),
        (torch.ones(64, dtype=torch.complex64), "dtype torch.complex64"),
        (np.arange(64), "dtype int64.*astype"),
        ([1.0, 2.0, 3.0], "torch.Tensor or numpy.ndarray, got list"),
    ],
)
def test_wrong_types_raise_type_error(name: str, bad: object, match: str) -> None:
    with pytest.raises(TypeError, match=match):
        ESTIMATORS[name](bad)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (torch.tensor(1.0), "0-dimensional"),
        (torch.empty(0), r"empty \(shape \(0,"),
        (torch.tensor([1.0, float("nan")] * 32), "32 NaN/Inf"),
        (torch.tensor([1.0, float("inf"), 3.0] + [2.0] * 61), "1 NaN/Inf"),
        (np.full(64, -np.inf), "64 NaN/Inf"),
    ],
)
def test_degenerate_inputs_raise_value_error(name: str, bad: object, match: str) -> None:
    with pytest.raises(ValueError, match=f"{name}: .*{match}"):
        ESTIMATORS[name](bad)


def test_huge_finite_values_are_accepted_and_do_not_overflow() -> None:
    base = torch.tensor([1.0, 1.0, -1.0, 0.5, 0.25, -0.75, 2.0, 0.125] * 8, dtype=torch.float64)
    huge = base * 8e307  # finite, but their sum overflows: the fast NaN/Inf check must fall back to the exact one
    assert kurtosis(huge).item() == pytest.approx(kurtosis(base).item(), rel=1e-12)
    assert anderson_darling(huge).item() == pytest.approx(anderson_darling(base).item(), rel=1e-10)
    assert alpha_index(huge).item() == pytest.approx(alpha_index(base).item(), rel=1e-10)
    assert hill(huge).item() == pytest.approx(hill(base).item(), rel=1e-10)
    g = torch.Generator().manual_seed(0)
    samples = torch.randn(64, 20, generator=g, dtype=torch.float64)
    expected = gaussian_fraction(samples, generator=torch.Generator().manual_seed(1))
    assert gaussian_fraction(samples * 1e307, generator=torch.Generator().manual_seed(1)) == expected
    assert kurtosis(base * 1e-300).item() == pytest.approx(kurtosis(base).item(), rel=1e-12)  # 4th powers underflow


@pytest.mark.parametrize(
    ("call", "min_n"),
    [
        (lambda n: kurtosis(torch.randn(n)), 2),
        (lambda n: alpha_index(torch.randn(n)), 4),
        (lambda n: anderson_darling(torch.randn(n)), 8),
        (lambda n: gaussian_fraction(torch.randn(n, 5)), 8),
        (lambda n: hill(torch.randn(n)), 2),
    ],
)
def test_too_few_samples(call: Callable[[int], object], min_n: int) -> None:
    call(min_n)  # the minimum works
    with pytest.raises(ValueError, match=f"at least {min_n} samples along dim=0, got N={min_n - 1}"):
        call(min_n - 1)


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda x: kurtosis(x, dim=1), "kurtosis"),
        (lambda x: alpha_index(x, dim=1), "alpha_index"),
        (lambda x: anderson_darling(x, dim=1), "anderson_darling"),
    ],
)
def test_constant_samples_raise(call: Callable[[torch.Tensor], object], name: str) -> None:
    x = torch.randn(4, 64)
    x[2] = 0.1  # one constant slice
    one_slice = rf"{name}: the sample is constant along dim=1 \(1 of 4 slices, first at index \(2,\)\)"
    with pytest.raises(ValueError, match=one_slice):
        call(x)
    with pytest.raises(ValueError, match=rf"{name}: .* \(3 of 3 slices, first at index \(0,\)\)"):
        call(torch.full((3, 64), -7.25))


def test_constant_sample_1d_message() -> None:
    with pytest.raises(ValueError, match="constant along dim=0, so the statistic is 0/0 and undefined"):
        kurtosis(torch.full((10,), 2.5))


def test_gaussian_fraction_bad_arguments() -> None:
    good = torch.randn(64, 10)
    with pytest.raises(ValueError, match=r"shape \[N, D\], got shape \(64,\)"):
        gaussian_fraction(torch.randn(64))
    with pytest.raises(ValueError, match="all 64 samples are identical"):
        gaussian_fraction(torch.ones(64, 10) * torch.randn(10))
    with pytest.raises(ValueError, match="n_directions=0 must be >= 1"):
        gaussian_fraction(good, n_directions=0)
    with pytest.raises(TypeError, match="n_directions must be an int"):
        gaussian_fraction(good, n_directions=2.5)
    with pytest.raises(ValueError, match=r"level=0.2 is not tabulated; use one of \[0.01, 0.025, 0.05, 0.1, 0.15\]"):
        gaussian_fraction(good, level=0.2)
    with pytest.raises(TypeError, match="generator must be a torch.Generator or None, got int"):
        gaussian_fraction(good, generator=0)


def test_anderson_darling_critical_bad_arguments() -> None:
    with pytest.raises(ValueError, match="n=7 must be >= 8"):
        anderson_darling_critical(7)
    with pytest.raises(TypeError, match="n must be an int"):
        anderson_darling_critical(64.0)
    with pytest.raises(ValueError, match="level=0.5 is not tabulated"):
        anderson_darling_critical(64, 0.5)
    assert anderson_darling_critical(np.int64(64), 0.1) == pytest.approx(0.631 / (1 + 0.75 / 64 + 2.25 / 64**2))


def test_alpha_index_bad_splits() -> None:
    with pytest.raises(ValueError, match=r"N=67 is prime.*drop one sample \(N=66 = 6\*11\) or pass k1=67"):
        alpha_index(torch.randn(67))
    assert torch.isfinite(alpha_index(torch.randn(67), k1=67))  # a single block is allowed when asked for
    assert torch.isfinite(alpha_index(torch.randn(67)[:-1]))
    with pytest.raises(ValueError, match=r"k1=7 does not divide N=64; pass a divisor of N \(default: 8\)"):
        alpha_index(torch.randn(64), k1=7)
    with pytest.raises(ValueError, match=r"k1=1 must be in \[2, 64\]"):
        alpha_index(torch.randn(64), k1=1)
    with pytest.raises(TypeError, match="k1 must be an int"):
        alpha_index(torch.randn(64), k1=8.0)
    with pytest.raises(ValueError, match=r"center='trimmed' is not one of \('median', 'mean', None\)"):
        alpha_index(torch.randn(64), center="trimmed")
    with pytest.raises(ValueError, match="every block sum of 2 consecutive samples is exactly zero"):
        alpha_index(torch.tensor([1.0, -1.0] * 8), k1=2, center=None)


def test_hill_bad_arguments() -> None:
    with pytest.raises(ValueError, match=r"k=10 must be in \[1, 9\]"):
        hill(torch.randn(10), k=10)
    with pytest.raises(ValueError, match=r"\|X\|_\(k\+1\) is 0 for k=3"):
        hill(torch.tensor([3.0, 2.0, 1.0, 0.0, 0.0]), k=3)
    with pytest.raises(ValueError, match=r"the 3 largest \|X\| are all equal"):
        hill(torch.tensor([-2.0, 2.0, 2.0, 1.0]), k=2)


EYE8 = torch.eye(8, dtype=torch.float64)


@pytest.mark.parametrize(("call", "error", "message"), [
    (lambda: kurtosis(torch.randn(1)), ValueError,
     "kurtosis: needs at least 2 samples along dim=0, got N=1 (one value has no spread)."),
    (lambda: alpha_index(torch.randn(3)), ValueError, "alpha_index: needs at least 4 samples along dim=0, got N=3 "
     "(the smallest split N = K1*K2 with K1, K2 >= 2 is 2*2)."),
    (lambda: alpha_index(torch.randn(8), dim=1), ValueError,
     "alpha_index: dim=1 is out of range for an input with 1 dimension(s) (shape (8,))."),
    (lambda: alpha_index(torch.randn(11)), ValueError, "alpha_index: N=11 is prime, so it has no split N = K1*K2 "
     "with 2 <= K1 <= sqrt(N); drop one sample (N=10 = 2*5) or pass k1=11 explicitly (a single block)."),
    (lambda: alpha_index(torch.randn(64), k1=65), ValueError, "alpha_index: k1=65 must be in [2, 64]."),
    (lambda: alpha_index(torch.randn(70), k1=8), ValueError, "alpha_index: k1=8 does not divide N=70; pass a "
     "divisor of N (default: 7) or trim the sample to 64 values."),
    (lambda: hill(torch.randn(1)), ValueError, "hill: needs at least 2 samples along dim=0, got N=1 "
     "(k largest values plus the threshold value need k + 1 >= 2)."),
    (lambda: hill(torch.randn(8), dim=2), ValueError,
     "hill: dim=2 is out of range for an input with 1 dimension(s) (shape (8,))."),
    (lambda: hill(torch.randn(10), k=0), ValueError, "hill: k=0 must be in [1, 9]."),
    (lambda: gaussian_fraction(torch.randn(7, 3)), ValueError, "gaussian_fraction: needs at least 8 samples along "
     "dim=0, got N=7 (the finite-n critical values are tabulated for n >= 8)."),
    (lambda: gaussian_fraction(torch.arange(64).reshape(8, 8)), TypeError, "gaussian_fraction: samples has dtype "
     "torch.int64, expected a floating dtype; cast it first, e.g. samples.double()."),
    (lambda: gaussian_fraction(torch.randn(64, 3), n_directions=0), ValueError,
     "gaussian_fraction: n_directions=0 must be >= 1."),
    (lambda: gaussian_fraction_gram(torch.eye(7)), ValueError, "gaussian_fraction_gram: needs at least 8 samples "
     "along dim=0, got N=7 (the finite-n critical values are tabulated for n >= 8)."),
    (lambda: gaussian_fraction_gram(np.eye(8, dtype=np.int64)), TypeError, "gaussian_fraction_gram: gram has dtype "
     "int64, expected a floating dtype; cast it first, e.g. gram.astype(np.float64)."),
    (lambda: gaussian_fraction_gram(EYE8, n_directions=0), ValueError,
     "gaussian_fraction_gram: n_directions=0 must be >= 1."),
    (lambda: gaussian_fraction_gram(EYE8, generator=3), TypeError,
     "gaussian_fraction_gram: generator must be a torch.Generator or None, got int."),
    (lambda: gaussian_fraction_gram(EYE8, level=0.3), ValueError, "anderson_darling_critical: level=0.3 is not "
     "tabulated; use one of [0.01, 0.025, 0.05, 0.1, 0.15]."),
    (lambda: anderson_darling(torch.randn(7)), ValueError, "anderson_darling: needs at least 8 samples along dim=0, "
     "got N=7 (the finite-n critical values are tabulated for n >= 8)."),
    (lambda: anderson_darling(torch.randn(9), dim=1), ValueError,
     "anderson_darling: dim=1 is out of range for an input with 1 dimension(s) (shape (9,))."),
    (lambda: anderson_darling_critical(7), ValueError, "anderson_darling_critical: n=7 must be >= 8."),
    (lambda: kurtosis(np.arange(64)), TypeError,
     "kurtosis: x has dtype int64, expected a floating dtype; cast it first, e.g. x.astype(np.float64)."),
    (lambda: kurtosis(torch.tensor([1.0, float("nan")] * 32)), ValueError,
     "kurtosis: x contains 32 NaN/Inf value(s) of 64; drop or replace them before estimating tails."),
    (lambda: kurtosis(torch.full((10,), 2.5)), ValueError, "kurtosis: the sample is constant along dim=0, so the "
     "statistic is 0/0 and undefined; drop constant slices before calling."),
    (lambda: alpha_index(torch.randn(64), k1=True), TypeError, "alpha_index: k1 must be an int, got True."),
])
def test_each_error_names_its_function_and_says_exactly_what_fits(call, error, message) -> None:
    with pytest.raises(error) as info:
        call()
    assert str(info.value) == message


def test_the_gaussian_fractions_use_100_directions_by_default() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.from_numpy(np.random.default_rng(0).standard_t(3.0, (64, 30)))  # some directions pass, some fail
    for fraction in (gaussian_fraction(x, generator=g), gaussian_fraction_gram(x @ x.T, generator=g)):
        assert 0 < fraction < 1 and fraction * 100 == pytest.approx(round(fraction * 100), abs=1e-9)


def test_batched_statistics_equal_each_slice_alone_at_any_scale() -> None:
    rng = np.random.default_rng(5)
    rows = torch.from_numpy(rng.standard_t(2.0, (3, 100)))
    rows[0] *= 1e200  # slices far apart in scale: each is scaled by its own largest value
    rows[2] *= 1e-200
    def centred_alpha(x, dim=0):
        return alpha_index(x, dim=dim, center="mean")

    for statistic in (alpha_index, centred_alpha, hill, anderson_darling, kurtosis):
        batched = statistic(rows, dim=1)
        alone = torch.stack([statistic(row) for row in rows])
        torch.testing.assert_close(batched, alone, rtol=1e-12, atol=0.0)
        torch.testing.assert_close(statistic(rows.T, dim=0), alone, rtol=1e-12, atol=0.0)


def test_anderson_darling_equals_scipy_past_the_direct_cdf_range_and_on_batches() -> None:
    """Past N = 1000 the statistic takes log Φ in its tail-safe form; a [2, 3, N] batch reduces its last axis."""
    rng = np.random.default_rng(11)
    x = np.stack([rng.standard_normal((3, 1200)), rng.standard_t(3.0, (3, 1200))])
    got = anderson_darling(x, dim=2)
    assert got.shape == (2, 3)
    for index in np.ndindex(2, 3):
        expected = scipy_a2(x[index])
        assert got[index].item() == pytest.approx(expected, rel=1e-9)


def test_one_distinct_extreme_value_is_not_a_constant_sample() -> None:
    for sample in ([0.0] + [1.0] * 15, [0.0] * 15 + [1.0]):
        assert torch.isfinite(anderson_darling(torch.tensor(sample)))


def test_dim_out_of_range() -> None:
    assert kurtosis(torch.randn(5, 6), dim=-2).shape == (6,)  # the most negative dim is in range
    with pytest.raises(ValueError, match=r"kurtosis: dim=2 is out of range for an input with 2 dimension\(s\)"):
        kurtosis(torch.randn(5, 5), dim=2)
    with pytest.raises(TypeError, match="dim must be an int"):
        anderson_darling(torch.randn(10), dim=True)


# ---------------------------------------------------------------------------------------------------------------------
# Example smoke run
# ---------------------------------------------------------------------------------------------------------------------


def test_kurtosis_synthetic_example_writes_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = importlib.util.spec_from_file_location("kurtosis_synthetic", REPO / "examples" / "kurtosis_synthetic.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "figure.png"
    tables = module.main(
        ["--out", str(out), "--sizes", "64", "256", "--shapes", "2", "8", "--fixed-n", "64", "--repeats", "3"]
    )
    assert out.stat().st_size > 1000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [row[0] for row in tables["by_size"]] == [64, 256]
    assert "Pareto(2)" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------------
# gaussian_fraction_gram: the same test from the N x N Gram matrix
# ------------------------------------------------------------------------------------------------


def test_gaussian_fraction_gram_has_the_law_of_the_projection_test():
    from robustgrad.tails import gaussian_fraction_gram

    g = torch.Generator().manual_seed(5)
    gauss = torch.randn(64, 3000, generator=g, dtype=torch.float64)
    heavy = torch.exp(1.5 * torch.randn(64, 1, generator=g, dtype=torch.float64)) * gauss
    for x in (gauss, heavy):
        direct = gaussian_fraction(x, n_directions=3000, generator=torch.Generator().manual_seed(1))
        from_gram = gaussian_fraction_gram(x @ x.T, n_directions=3000, generator=torch.Generator().manual_seed(2))
        assert abs(direct - from_gram) < 0.03
    assert gaussian_fraction_gram(gauss @ gauss.T, generator=torch.Generator().manual_seed(0)) >= 0.85
    assert gaussian_fraction_gram(heavy @ heavy.T, generator=torch.Generator().manual_seed(0)) <= 0.3


def test_a_singular_gram_matrix_takes_the_centred_eigendecomposition_with_the_same_law():
    rng = np.random.default_rng(1)
    for x in (rng.standard_normal((64, 5)), rng.standard_t(2.0, (64, 5)), rng.standard_t(1.5, (64, 3)) + 3.0):
        x = torch.from_numpy(x)  # N = 64 samples in D <= 5 dimensions: K = x x^T has rank D, no Cholesky factor
        assert int(torch.linalg.cholesky_ex(x @ x.T)[1]) > 0
        direct = gaussian_fraction(x, n_directions=3000, generator=torch.Generator().manual_seed(1))
        from_gram = gaussian_fraction_gram(x @ x.T, n_directions=3000, generator=torch.Generator().manual_seed(2))
        assert abs(direct - from_gram) < 0.03


def test_gaussian_fraction_gram_is_seedable_and_shift_invariant():
    from robustgrad.tails import gaussian_fraction_gram

    x = torch.randn(32, 50, dtype=torch.float64)
    shifted = x + torch.randn(1, 50, dtype=torch.float64) * 10
    a = gaussian_fraction_gram(x @ x.T, generator=torch.Generator().manual_seed(3))
    b = gaussian_fraction_gram(shifted @ shifted.T, generator=torch.Generator().manual_seed(3))
    assert a == pytest.approx(b, abs=0.02)
    assert a == gaussian_fraction_gram(x @ x.T, generator=torch.Generator().manual_seed(3))


@pytest.mark.parametrize(
    "gram,error,match",
    [
        (torch.ones(4, 5), ValueError, "square"),
        (torch.eye(5), ValueError, "n >= 8"),
        (torch.ones(10, 10), ValueError, "identical"),
        (torch.full((10, 10), float("nan")), ValueError, "NaN"),
        (torch.eye(10, dtype=torch.int64), TypeError, "cast"),
    ],
)
def test_gaussian_fraction_gram_bad_input(gram, error, match):
    from robustgrad.tails import gaussian_fraction_gram

    with pytest.raises(error, match=match):
        gaussian_fraction_gram(gram)
