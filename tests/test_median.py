"""geometric_median and weiszfeld against independent references (scipy, exact answers, the plain loop)."""

from __future__ import annotations

import importlib.util
import inspect
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

import robustgrad
from robustgrad.median import GeometricMedianInfo, geometric_median, weiszfeld

FLOAT_DTYPES = [torch.float32, torch.float64]


# --- independent reference -------------------------------------------------------------------------


def objective(z: np.ndarray, x: np.ndarray, w: np.ndarray) -> float:
    """sum_i w_i ||z - x_i||, in float64."""
    return float(w @ np.linalg.norm(x - z, axis=1))


def reference_median(points: torch.Tensor, weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted geometric median by scipy BFGS in float64, polished by trying every data point.

    The median lies in the affine hull of the points, so BFGS runs in the (at most b - 1)-dimensional
    coordinates of an orthonormal basis of the centred points. BFGS on the analytic gradient (from the
    mean, gtol 1e-13) finds an interior minimum to ~1e-10. A minimum at a data point, where the objective
    has a kink, is then found by trying every data point.
    """
    full = points.detach().to(torch.float64).reshape(len(points), -1).numpy()
    w = np.ones(len(full)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    origin = full[0]
    basis, _ = np.linalg.qr((full - origin).T)  # (D, b), columns span the centred points
    x = (full - origin) @ basis

    def gradient(z: np.ndarray, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        diff = z - x
        norms = np.linalg.norm(diff, axis=1)
        return ((w / np.where(norms > 0, norms, np.inf))[:, None] * diff).sum(axis=0)

    options = {"gtol": 1e-13, "maxiter": 10_000}
    fit = minimize(objective, w @ x, args=(x, w), jac=gradient, method="BFGS", options=options)
    best = min([fit.x, *x], key=lambda z: objective(z, x, w))
    return origin + basis @ best


def relative_error(got: torch.Tensor, expected: np.ndarray) -> float:
    got = got.detach().to(torch.float64).reshape(-1).numpy()
    return float(np.linalg.norm(got - expected) / np.linalg.norm(expected))


def random_points(b: int, dim: int, *, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centre = 3.0 * torch.randn(dim, generator=g, dtype=torch.float64)  # keep ||median|| away from 0
    return (centre + torch.randn(b, dim, generator=g, dtype=torch.float64)).to(dtype)


# --- accuracy against scipy ------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("b, dim, seed", [(3, 2, 0), (5, 3, 1), (8, 10, 2), (8, 50, 3), (16, 7, 4), (8, 2000, 5)])
def test_matches_scipy_on_random_points(dtype, b, dim, seed):
    points = random_points(b, dim, seed=seed, dtype=dtype)
    median, info = geometric_median(points, return_info=True)
    assert info.converged
    assert relative_error(median, reference_median(points)) <= 1e-5


def _far_outlier() -> torch.Tensor:
    points = random_points(7, 5, seed=10)
    points[3] += 1e6
    return points


def _duplicates_at_median() -> torch.Tensor:
    p = random_points(1, 4, seed=11)[0]
    others = random_points(3, 4, seed=12)
    return torch.stack([p, p, p, *others])  # weight 3 of 6 at p: p is the median


def _duplicates_off_median() -> torch.Tensor:
    points = random_points(7, 4, seed=13)
    points[1] = points[0]  # two equal points that are not the median
    return points


def _colinear_odd() -> torch.Tensor:
    t = torch.tensor([-7.0, -1.0, 0.5, 2.0, 40.0], dtype=torch.float64)
    direction = torch.tensor([0.6, 0.0, 0.8], dtype=torch.float64)
    return torch.tensor([1.0, 2.0, -1.0], dtype=torch.float64) + t[:, None] * direction


def _surrounded_point() -> torch.Tensor:
    centre = torch.tensor([4.0, -2.0, 1.0], dtype=torch.float64)
    ring = torch.tensor(
        [[1.0, 0, 0], [-1, 0, 0], [0, 2, 0], [0, -2, 0], [0, 0, 0.5], [0, 0, -0.5]], dtype=torch.float64
    )
    return torch.cat([centre[None], centre + ring])  # the mean is the centre, a data point, and the median


def _vertex_median() -> torch.Tensor:
    # The median is the data point (5, 5): the pull of the others, |sum of unit vectors| = 0.77, is below 1.
    return torch.tensor([[5.0, 5.0], [9.0, 5.0], [2.0, 8.0], [5.0, 2.5]], dtype=torch.float64)


def _mean_on_a_non_median_point() -> torch.Tensor:
    # 1-D values -6, 0, 1, 2, 3 (mean 0, a data point; median 1), offset so that ||z|| >> the step near 0.
    t = torch.tensor([-6.0, 0.0, 1.0, 2.0, 3.0], dtype=torch.float64)
    return torch.stack([t, torch.full_like(t, 100.0)], dim=1)


def _start_on_a_non_median_point() -> torch.Tensor:
    # The mean is the data point (0, 100), which is not the median; the median (3 - 1/sqrt(3), 100) is
    # no data point. Plain Weiszfeld would divide by zero at the start; this needs the Vardi-Zhang step.
    offsets = torch.tensor([[0.0, 0.0], [3.0, 0.0], [3.0, 1.0], [3.0, -1.0], [-9.0, 0.0]], dtype=torch.float64)
    return torch.tensor([0.0, 100.0], dtype=torch.float64) + offsets


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize(
    "make",
    [
        _far_outlier,
        _duplicates_at_median,
        _duplicates_off_median,
        _colinear_odd,
        _surrounded_point,
        _vertex_median,
        _mean_on_a_non_median_point,
        _start_on_a_non_median_point,
    ],
)
def test_matches_scipy_on_adversarial_points(make, dtype):
    points = make().to(dtype)
    median, info = geometric_median(points, return_info=True)
    assert info.converged
    assert torch.isfinite(median).all()
    assert relative_error(median, reference_median(points)) <= 1e-5


def test_start_on_a_data_point_that_is_not_the_median():
    points = _start_on_a_non_median_point()
    median, info = geometric_median(points, tol=1e-12, return_info=True)
    assert info.converged and info.iterations >= 1
    expected = torch.tensor([3.0 - 1.0 / math.sqrt(3.0), 100.0], dtype=torch.float64)
    torch.testing.assert_close(median, expected, rtol=1e-10, atol=0)


def test_known_medians_are_exact():
    assert torch.equal(geometric_median(_surrounded_point()), _surrounded_point()[0])
    assert torch.equal(geometric_median(_vertex_median()), torch.tensor([5.0, 5.0], dtype=torch.float64))
    assert torch.equal(geometric_median(_colinear_odd()), _colinear_odd()[2])  # the middle one
    assert torch.equal(geometric_median(_duplicates_at_median()), _duplicates_at_median()[0])
    assert torch.equal(geometric_median(_mean_on_a_non_median_point()), torch.tensor([1.0, 100.0], dtype=torch.float64))


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_non_unique_medians_minimise_the_objective(dtype):
    # Colinear, even b: any point of the middle segment minimises; b = 2: any point of the segment.
    t = torch.tensor([-5.0, -1.0, 2.0, 30.0], dtype=torch.float64)
    direction = torch.tensor([0.8, -0.6], dtype=torch.float64)
    colinear_even = torch.tensor([1.0, 1.0], dtype=torch.float64) + t[:, None] * direction
    pair = random_points(2, 6, seed=20)
    for points in (colinear_even.to(dtype), pair.to(dtype)):
        x = points.to(torch.float64).numpy()
        w = np.full(len(x), 1.0 / len(x))
        median = geometric_median(points).to(torch.float64).numpy()
        best = objective(reference_median(points), x, w)
        assert objective(median, x, w) <= best * (1 + 1e-6)


def test_single_point_is_returned():
    point = torch.randn(1, 9)
    median, info = geometric_median(point, return_info=True)
    assert torch.equal(median, point[0])
    assert info.iterations == 0 and info.converged
    assert torch.equal(weiszfeld(point), point[0])


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_identical_and_zero_points_give_no_nan(dtype):
    for points in (torch.zeros(4, 3, dtype=dtype), torch.full((5, 2), 7.0, dtype=dtype)):
        assert torch.equal(geometric_median(points), points[0])
        torch.testing.assert_close(weiszfeld(points), points[0], rtol=1e-15, atol=0)


def test_extreme_float64_magnitudes_stay_finite():
    for magnitude in (1e-200, 1e200):
        points = magnitude * random_points(6, 3, seed=21)
        median = geometric_median(points, tol=1e-12)
        assert torch.isfinite(median).all()
        assert relative_error(median / magnitude, reference_median(points / magnitude)) <= 1e-9


# --- weights -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_weighted_matches_scipy(dtype, seed):
    points = random_points(6, 5, seed=30 + seed, dtype=dtype)
    weights = np.random.default_rng(seed).uniform(0.1, 3.0, size=6)
    median = geometric_median(points, weights=torch.from_numpy(weights))
    assert relative_error(median, reference_median(points, weights)) <= 1e-5


def test_weighted_vertex_and_zero_weights():
    points = random_points(5, 3, seed=40)
    # A point with more than half of the weight is the median.
    assert torch.equal(geometric_median(points, weights=[5.0, 1.0, 1.0, 1.0, 1.0]), points[0])
    # A zero weight removes a point, even one sitting on the start.
    assert torch.allclose(geometric_median(points, weights=[0.0, 1, 1, 1, 1]), geometric_median(points[1:]), rtol=1e-10)
    # Integer weights are duplicated points.
    duplicated = torch.cat([points, points[:2]])
    assert torch.allclose(geometric_median(points, weights=[2.0, 2, 1, 1, 1]), geometric_median(duplicated), rtol=1e-7)
    # Weights are scale-free, and accepted as tensor, list or array.
    a = geometric_median(points, weights=torch.tensor([1.0, 2, 3, 4, 5]))
    assert torch.allclose(a, geometric_median(points, weights=[10.0, 20, 30, 40, 50]), rtol=1e-12)
    assert torch.allclose(a, geometric_median(points, weights=np.arange(1.0, 6.0)), rtol=1e-12)


# --- the Gram path: Weiszfeld's descent with Newton steps ------------------------------------------


def _near_vertex_triangle(angle_degrees: float, dim: int = 30) -> torch.Tensor:
    """Three points whose triangle has one angle just under 120 degrees, embedded in ``dim`` dimensions:
    the Fermat point is close to, but not at, that vertex, where Weiszfeld converges slowly."""
    half = math.radians(angle_degrees) / 2
    plane = torch.tensor([[0.0, 0.0], [math.cos(half), math.sin(half)], [math.cos(half), -math.sin(half)]], dtype=torch.float64)
    basis, _ = torch.linalg.qr(torch.randn(dim, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64))
    return 5.0 + plane @ basis.T


@pytest.mark.parametrize("weighted", [False, True])
def test_objective_never_increases_with_more_iterations(weighted):
    points = random_points(8, 300, seed=50)
    weights = np.linspace(0.5, 2.0, 8) if weighted else np.ones(8)
    values = [
        objective(geometric_median(points, weights=weights, max_iter=k, tol=0.0).numpy(), points.numpy(), weights)
        for k in range(1, 7)
    ]
    assert all(later <= earlier * (1 + 1e-12) for earlier, later in zip(values, values[1:]))
    assert values[-1] <= objective(weiszfeld(points, weights=weights, max_iter=6).numpy(), points.numpy(), weights)


def test_newton_steps_converge_where_weiszfeld_crawls():
    points = _near_vertex_triangle(119.0)
    exact = reference_median(points)
    assert np.linalg.norm(exact - points[0].numpy()) > 1e-4  # not at the vertex
    median, info = geometric_median(points, tol=1e-12, return_info=True)
    assert info.converged and info.iterations <= 15
    assert relative_error(median, exact) <= 1e-9
    assert relative_error(weiszfeld(points, max_iter=100), exact) > 1e-6  # what the printed loop leaves


@pytest.mark.parametrize("iterations", [1, 2, 5])
def test_weights_are_convex_at_any_iteration(iterations):
    points = random_points(8, 300, seed=50)
    median, info = geometric_median(points, max_iter=iterations, tol=0.0, return_info=True)
    assert info.iterations <= iterations and bool((info.weights >= 0).all())
    torch.testing.assert_close(info.weights.sum(), torch.tensor(1.0, dtype=torch.float64))
    torch.testing.assert_close(info.weights @ points, median, rtol=1e-10, atol=0)


def test_plain_loop_converges_to_the_same_median():
    points = random_points(8, 40, seed=51)
    torch.testing.assert_close(weiszfeld(points, max_iter=200), geometric_median(points, tol=1e-12), rtol=1e-9, atol=0)


def test_default_tolerance_holds_for_heavy_tailed_blocks():
    # Block means of Student-t gradients (df = 1.5), as GMOM sees them: the stop (a small step, or a small
    # predicted next step after two Newton steps) leaves at most tol = 1e-7 relative error.
    rng = np.random.default_rng(53)
    for _ in range(50):
        points = torch.from_numpy(rng.standard_t(1.5, size=(64, 300)).reshape(8, 8, 300).mean(1) + 0.3)
        median, info = geometric_median(points, return_info=True)
        assert info.converged and info.iterations <= 8
        assert relative_error(median, geometric_median(points, tol=1e-14, max_iter=200).numpy()) <= 1e-7


def test_default_tolerance_stops_early_at_float32_precision():
    points = random_points(8, 10_000, seed=52, dtype=torch.float32)
    median, info = geometric_median(points, return_info=True)
    assert info.converged and info.iterations <= 20
    exact = geometric_median(points.double(), tol=1e-13)
    assert relative_error(median, exact.numpy()) <= 1e-6


# --- equivariances (hypothesis) --------------------------------------------------------------------

_seeds = st.integers(0, 2**31 - 1)
_sizes = st.integers(2, 9)
_dims = st.integers(1, 12)
_fast = settings(max_examples=25, deadline=None)


def _case(seed: int, b: int, dim: int) -> tuple[torch.Tensor, torch.Tensor, torch.Generator]:
    g = torch.Generator().manual_seed(seed)
    scale = 10 * torch.rand(1, generator=g, dtype=torch.float64)
    points = scale * torch.randn(b, dim, generator=g, dtype=torch.float64)
    weights = torch.rand(b, generator=g, dtype=torch.float64) + 0.1
    return points, weights, g


def _close(a: torch.Tensor, b: torch.Tensor, scale: torch.Tensor) -> bool:
    return bool(torch.linalg.vector_norm(a - b) <= 1e-8 * scale)


def _spread(points: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vector_norm(points - points.mean(0), dim=1).max() + torch.linalg.vector_norm(points.mean(0))


@_fast
@given(seed=_seeds, b=_sizes, dim=_dims)
def test_translation_equivariance(seed, b, dim):
    points, weights, g = _case(seed, b, dim)
    shift = 20 * torch.randn(dim, generator=g, dtype=torch.float64)
    moved = geometric_median(points + shift, weights=weights, tol=1e-12)
    assert _close(moved, geometric_median(points, weights=weights, tol=1e-12) + shift, _spread(points + shift))


@_fast
@given(seed=_seeds, b=_sizes, dim=_dims)
def test_rotation_equivariance(seed, b, dim):
    points, weights, g = _case(seed, b, dim)
    q, _ = torch.linalg.qr(torch.randn(dim, dim, generator=g, dtype=torch.float64))
    rotated = geometric_median(points @ q.T, weights=weights, tol=1e-12)
    assert _close(rotated, geometric_median(points, weights=weights, tol=1e-12) @ q.T, _spread(points))


@_fast
@given(seed=_seeds, b=_sizes, dim=_dims)
def test_permutation_invariance(seed, b, dim):
    points, weights, g = _case(seed, b, dim)
    perm = torch.randperm(b, generator=g)
    permuted = geometric_median(points[perm], weights=weights[perm], tol=1e-12)
    assert _close(permuted, geometric_median(points, weights=weights, tol=1e-12), _spread(points))


@_fast
@given(seed=_seeds, b=_sizes, dim=_dims, log_c=st.floats(-6.0, 6.0))
def test_scaling_equivariance(seed, b, dim, log_c):
    points, weights, _ = _case(seed, b, dim)
    c = 10.0**log_c
    scaled = geometric_median(c * points, weights=weights, tol=1e-12)
    assert _close(scaled / c, geometric_median(points, weights=weights, tol=1e-12), _spread(points))


# --- shapes, dtypes, symmetric sets, info ----------------------------------------------------------


def test_list_input_keeps_the_point_shape():
    blocks = [torch.randn(3, 4) for _ in range(5)]
    median = geometric_median(blocks)
    assert median.shape == (3, 4)
    torch.testing.assert_close(median, geometric_median(torch.stack(blocks).flatten(1)).reshape(3, 4))
    torch.testing.assert_close(geometric_median(torch.stack(blocks)), median)  # (b, *shape) tensors too
    torch.testing.assert_close(geometric_median(tuple(blocks)), median)
    assert weiszfeld(blocks).shape == (3, 4)
    assert geometric_median([torch.tensor(1.0), torch.tensor(2.0), torch.tensor(9.0)]).shape == ()


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("with_centre", [False, True])
def test_centrally_symmetric_sets_give_the_mean(dtype, with_centre):
    centre = torch.tensor([3.0, -1.0, 0.5, 2.0], dtype=torch.float64)
    v = random_points(4, 4, seed=60) - random_points(1, 4, seed=60)  # arbitrary offsets
    points = torch.cat([centre + v, centre - v] + ([centre[None]] if with_centre else [])).to(dtype)
    torch.testing.assert_close(geometric_median(points), points.mean(0), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(geometric_median(points), centre.to(dtype), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_output_dtype_and_device_follow_the_input(dtype):
    points = random_points(6, 5, seed=70, dtype=dtype)
    for fn in (geometric_median, weiszfeld):
        median = fn(points)
        assert median.dtype == dtype and median.device == points.device and median.shape == (5,)
    assert not geometric_median(points.requires_grad_()).requires_grad


def test_info_describes_the_median():
    points = _far_outlier()
    median, info = geometric_median(points, return_info=True)
    assert isinstance(info, GeometricMedianInfo)
    assert isinstance(info.iterations, int) and isinstance(info.converged, bool) and 1 <= info.iterations <= 100
    assert info.weights.shape == (7,) and info.weights.device == points.device
    assert (info.weights >= 0).all() and math.isclose(info.weights.sum().item(), 1.0, rel_tol=1e-12)
    assert info.weights.argmin().item() == 3  # the outlier counts least
    torch.testing.assert_close(info.weights @ points, median, rtol=1e-9, atol=0)
    _, capped = geometric_median(points, max_iter=1, tol=0.0, return_info=True)
    assert capped.iterations == 1 and not capped.converged


def test_public_reexport():
    assert robustgrad.geometric_median is geometric_median


# --- bad inputs ------------------------------------------------------------------------------------

_good = torch.randn(4, 3)


NAN_MESSAGE = r"^points contain NaN or Inf; drop or repair those points \(e\.g\. torch\.nan_to_num\) first$"


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"points": torch.randn(5)}, ValueError,
         r"1-D tensor of shape \(5,\).*unsqueeze.*points.unsqueeze\(1\), or pass a list of tensors$"),
        ({"points": torch.tensor(1.0)}, ValueError, r"0-D tensor.*unsqueeze"),
        ({"points": torch.empty(0, 3)}, ValueError, r"b=0"),
        ({"points": torch.empty(3, 0)}, ValueError, r"D=0"),
        ({"points": []}, ValueError, r"^points is an empty list; pass at least one tensor$"),
        ({"points": [torch.randn(3), torch.randn(4)]}, ValueError,
         r"points\[1\] has shape \(4,\).*\(3,\); all points must have the same shape \(flatten or pad them first\)$"),
        ({"points": [torch.randn(3), torch.randn(3).double()]}, TypeError,
         r"points\[1\] is torch.float64 on cpu but points\[0\] is torch.float32 on cpu"),
        ({"points": [torch.randn(3), [1.0, 2.0, 3.0]]}, TypeError, r"torch.Tensors, got \['Tensor', 'list'\]"),
        ({"points": np.ones((3, 2))}, TypeError, r"got ndarray"),
        ({"points": torch.ones(3, 2, dtype=torch.int64)}, TypeError, r"floating point, got torch.int64.*\.float\(\)"),
        ({"points": torch.tensor([[0.0, 1.0], [float("nan"), 0.0]])}, ValueError, NAN_MESSAGE),
        ({"points": torch.tensor([[0.0, 1.0], [float("inf"), 0.0]])}, ValueError, NAN_MESSAGE),
        ({"points": torch.tensor([[0.0, 1.0], [float("inf"), 0.0]], dtype=torch.float64)}, ValueError, NAN_MESSAGE),
        ({"weights": [1.0, 2.0]}, ValueError, r"weights must have shape \(4,\).*got shape \(2,\)"),
        ({"weights": torch.ones(4, 1)}, ValueError, r"weights must have shape \(4,\)"),
        ({"weights": [1.0, -1.0, 1.0, 1.0]}, ValueError, r"finite and >= 0, got \[1.0, -1.0, 1.0, 1.0\]"),
        ({"weights": [1.0, float("nan"), 1.0, 1.0]}, ValueError, r"finite and >= 0"),
        ({"weights": [0.0, 0.0, 0.0, 0.0]}, ValueError, r"^weights are all zero; give at least one point a positive weight$"),
        ({"weights": ["a", "b", "c", "d"]}, TypeError, r"weights must be a tensor or a sequence of numbers"),
        ({"max_iter": 0}, ValueError, r"max_iter must be an integer >= 1, got 0"),
        ({"max_iter": 2.5}, ValueError, r"max_iter must be an integer >= 1, got 2.5"),
        ({"tol": -1e-3}, ValueError, r"tol must be a finite number >= 0.*got -0.001"),
        ({"tol": float("nan")}, ValueError, r"tol must be a finite number >= 0"),
        ({"eps": 0.0}, ValueError, r"eps must be a number in \(0, 1\).*got 0.0"),
        ({"eps": 1.5}, ValueError, r"eps must be a number in \(0, 1\)"),
    ],
)
def test_bad_inputs_are_refused(kwargs, error, match):
    kwargs = {"points": _good, **kwargs}
    with pytest.raises(error, match=match):
        geometric_median(**kwargs)
    if "tol" not in kwargs:
        with pytest.raises(error, match=match):
            weiszfeld(**kwargs)


# --- the example -----------------------------------------------------------------------------------


def _load_example():
    path = Path(__file__).resolve().parents[1] / "examples" / "minsker_mean.py"
    spec = importlib.util.spec_from_file_location("minsker_mean", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_minsker_example_smoke(capsys):
    example = _load_example()
    for distribution in example.DISTRIBUTIONS:
        argv = ["--trials", "5", "--dim", "3", "--n", "16", "--blocks", "4", "--distribution", distribution]
        quantiles = example.main(argv)
        assert quantiles["mean"].shape == quantiles["gmom"].shape == (4,)
    assert "95%" in capsys.readouterr().out


def test_minsker_example_gmom_beats_the_mean_in_the_tail(capsys):
    example = _load_example()
    quantiles = example.main(["--trials", "400", "--dim", "50", "--n", "64", "--blocks", "8"])
    assert quantiles["gmom"][2] < 0.9 * quantiles["mean"][2]  # 95th percentile


# ------------------------------------------------------------------------------------------------
# Behaviours that mutation testing found untested (README, "Mutation testing")
# ------------------------------------------------------------------------------------------------

# the weighted mean of these points is the first one, so Weiszfeld's first iterate sits on a data point
ON_A_POINT = torch.tensor([[0.0, 0.0], [3.0, 0.0], [-1.0, 1.0], [-1.0, -1.0], [-1.0, 0.0]], dtype=torch.float64) + \
    torch.tensor([1.0, 2.0], dtype=torch.float64)


def test_weiszfeld_floors_the_distance_to_a_point_it_sits_on_at_eps_times_the_spread():
    eps = 1e-3
    spread = 3.0  # the largest distance from the mean, the first point
    distance = (ON_A_POINT - ON_A_POINT[0]).norm(dim=1).clamp_min(eps * spread)
    expected = (1 / distance) @ ON_A_POINT / (1 / distance).sum()
    torch.testing.assert_close(weiszfeld(ON_A_POINT, max_iter=1, eps=eps), expected, rtol=1e-14, atol=0.0)


def test_the_default_iteration_budget_is_the_papers_100():
    # the floor slows the loop down near the point it starts on: every iteration still moves the iterate
    assert torch.equal(weiszfeld(ON_A_POINT), weiszfeld(ON_A_POINT, max_iter=100))
    assert not torch.equal(weiszfeld(ON_A_POINT), weiszfeld(ON_A_POINT, max_iter=101))
    from robustgrad.median import geometric_median_weights

    for function in (weiszfeld, geometric_median, geometric_median_weights):
        assert inspect.signature(function).parameters["max_iter"].default == 100


def test_integer_weights_are_the_same_weights_as_floats():
    points = torch.randn(3, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    for function in (weiszfeld, geometric_median):
        assert torch.equal(function(points, weights=[1, 1, 1]), function(points, weights=[1.0, 1.0, 1.0]))


def test_gram_weights_accept_a_float32_array_and_a_gram_that_requires_grad():
    from robustgrad.median import geometric_median_weights

    points = torch.randn(6, 5, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    gram = (points @ points.T).float()  # float32 values, the same numbers in every form below
    reference = geometric_median_weights(gram.double().numpy()).weights
    assert torch.equal(geometric_median_weights(gram.numpy()).weights, reference)
    assert torch.equal(geometric_median_weights(gram.double().requires_grad_()).weights, reference)


def test_a_median_on_a_data_point_has_one_hot_weights_that_sum_to_one():
    points = torch.tensor([[0.0], [1.0], [10.0]], dtype=torch.float64)  # the 1-D median: the middle point
    median, info = geometric_median(points, return_info=True)
    assert median.item() == 1.0 and info.iterations == 0 and info.converged
    assert info.weights.tolist() == [0.0, 1.0, 0.0]


def test_gram_weights_with_point_weights_equal_the_weighted_median():
    from robustgrad.median import geometric_median_weights

    points = torch.randn(5, 7, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    weights = [3.0, 1.0, 0.5, 2.0, 1.0]
    info = geometric_median_weights(points @ points.T, weights=weights)
    expected = geometric_median(points, weights=weights, tol=1e-12)
    torch.testing.assert_close(info.weights @ points, expected, rtol=1e-6, atol=1e-9)
    assert not torch.allclose(info.weights @ points, geometric_median(points), rtol=1e-3)  # the weights matter
    assert float(info.weights.sum()) == pytest.approx(1.0)


@pytest.mark.parametrize("kwargs, match", [
    ({"gram": torch.ones(2, 3)}, r"^gram must be a non-empty square \(b, b\) matrix, got shape \(2, 3\)$"),
    ({"gram": torch.ones(3)}, r"^gram must be a non-empty square \(b, b\) matrix, got shape \(3,\)$"),
    ({"gram": torch.ones(0, 0)}, r"^gram must be a non-empty square \(b, b\) matrix, got shape \(0, 0\)$"),
    ({"gram": torch.full((2, 2), float("nan"))}, r"^gram contains NaN or Inf: some point \(block gradient\) is not finite$"),
    ({"tol": -1e-3}, r"^tol must be a finite number >= 0 \(relative step size\), got -0.001; e.g. tol=1e-7$"),
    ({"tol": float("inf")}, r"^tol must be a finite number >= 0"),
    ({"tol": "1e-7"}, r"^tol must be a finite number >= 0"),
    ({"eps": 1.0}, r"^eps must be a number in \(0, 1\)"),
])
def test_gram_weights_refuse_bad_arguments(kwargs, match):
    from robustgrad.median import geometric_median_weights

    kwargs = {"gram": torch.eye(3, dtype=torch.float64), **kwargs}
    with pytest.raises(ValueError, match=match):
        geometric_median_weights(**kwargs)


def test_gram_weights_accept_the_boundary_arguments():
    from robustgrad.median import geometric_median_weights

    assert geometric_median_weights(torch.ones(1, 1)).weights.tolist() == [1.0]  # one point: its own median
    points = torch.randn(4, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    exact = geometric_median_weights(points @ points.T, tol=0.0)  # tol 0: run until the step vanishes
    torch.testing.assert_close(exact.weights @ points, geometric_median(points, tol=1e-12), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("scale", [1e-3, 7.5, 1e4])
def test_the_plain_loop_ignores_the_scale_of_unnormalised_weights(scale):
    # the weights enter as w_j / d_j in both the numerator and the denominator: any common factor cancels
    points = random_points(7, 4, seed=50)
    weights = torch.tensor([0.5, 3.0, 1.0, 2.0, 0.25, 1.5, 4.0], dtype=torch.float64)
    plain = weiszfeld(points, weights=weights, max_iter=500)
    assert torch.allclose(weiszfeld(points, weights=scale * weights, max_iter=500), plain, rtol=1e-10, atol=1e-12)
    assert relative_error(plain, reference_median(points, weights.numpy())) <= 1e-5
    assert torch.allclose(geometric_median(points, weights=scale * weights), plain, rtol=1e-5)
