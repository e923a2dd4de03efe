"""Run statistics against hand-computed values, rliable's own metric and scipy's bootstrap."""

import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from robustgrad.experiments import stats
from robustgrad.experiments.records import Run
from robustgrad.ppo.config import PRESETS

pytest.importorskip("rliable")


def test_iqm_is_the_mean_of_the_middle_half_of_all_scores():
    # 2 runs x 4 tasks = 8 scores; the middle half of 1..8 is 3, 4, 5, 6
    scores = [[8.0, 1.0, 3.0, 6.0], [2.0, 7.0, 5.0, 4.0]]
    estimate = stats.iqm(scores, reps=200)
    assert estimate.value == pytest.approx(4.5)
    assert estimate.low <= estimate.value <= estimate.high


def test_probability_of_improvement_by_hand():
    # task 0: x (3, 4) vs y (1, 3.5): 3 of 4 pairs; task 1: x (7, 5) vs y (5, 6): 7>5, 7>6, 5=5 (½) → 2.5 of 4
    x = [[3.0, 7.0], [4.0, 5.0]]
    y = [[1.0, 5.0], [3.5, 6.0]]
    assert stats.improvement(np.array(x), np.array(y)) == pytest.approx((0.75 + 0.625) / 2)
    assert stats.probability_of_improvement(x, y, reps=200).value == pytest.approx(0.6875)
    # symmetric: P(X > Y) + P(Y > X) = 1
    assert stats.improvement(np.array(y), np.array(x)) == pytest.approx(1 - 0.6875)


def test_improvement_equals_rliables_mann_whitney_metric():
    from rliable import metrics

    rng = np.random.default_rng(0)
    for runs_x, runs_y in ((3, 3), (2, 5)):
        x = rng.integers(0, 4, size=(runs_x, 6)).astype(float)  # small integers: many ties
        y = rng.integers(0, 4, size=(runs_y, 6)).astype(float)
        assert stats.improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
    same = rng.normal(size=(3, 2))
    assert stats.improvement(same, same) == pytest.approx(0.5)


def test_family_mean_resamples_runs_within_each_task():
    # task 0's runs (0, 4) resample to means 0, 2, 4 with probabilities 1/4, 1/2, 1/4; task 1's (3, 3) always give 3:
    # the family mean (t0 + 3) / 2 is 1.5, 2.5 or 3.5, so its 2.5 % and 97.5 % quantiles are the two ends
    estimate = stats.family_mean([[0.0, 3.0], [4.0, 3.0]], reps=2000)
    assert (estimate.value, estimate.low, estimate.high) == (2.5, 1.5, 3.5)
    # runs that agree on every task: a zero-width interval
    narrow = stats.family_mean([[1.0, 3.0], [1.0, 3.0], [1.0, 3.0]], reps=200)
    assert (narrow.value, narrow.low, narrow.high) == (2.0, 2.0, 2.0)
    with pytest.raises(ValueError, match=r"values must be a \[runs, tasks\] matrix"):
        stats.family_mean([1.0, 2.0])


def test_task_mean_interval_matches_scipys_percentile_bootstrap():
    scores = np.random.default_rng(1).lognormal(size=12)
    ours = stats.task_mean(scores)
    theirs = scipy.stats.bootstrap((scores,), np.mean, confidence_level=0.95, method="percentile",
                                   n_resamples=10_000, random_state=0).confidence_interval
    assert ours.value == pytest.approx(scores.mean())
    spread = theirs.high - theirs.low
    assert abs(ours.low - theirs.low) < 0.05 * spread and abs(ours.high - theirs.high) < 0.05 * spread


def test_constant_scores_have_a_zero_width_interval_and_seeds_repeat():
    estimate = stats.task_mean([2.0, 2.0, 2.0], reps=100)
    assert (estimate.value, estimate.low, estimate.high) == (2.0, 2.0, 2.0)
    scores = [[0.1, 0.9], [0.5, 0.2], [0.7, 0.4]]
    assert stats.iqm(scores, reps=300, seed=4) == stats.iqm(scores, reps=300, seed=4)
    np.random.seed(7)
    expected = np.random.rand()
    np.random.seed(7)
    stats.iqm(scores, reps=50)  # rliable resamples from the global RNG: seeded and restored around the call
    assert np.random.rand() == expected
    assert str(stats.Estimate(1.0, 0.5, 1.25)) == "1.00 [0.50, 1.25]"


SCATTERED = np.random.default_rng(0).lognormal(size=(15, 2))  # 15 runs: a bootstrap with many distinct values


def improvement_over_scattered(scores, **options):
    return stats.probability_of_improvement(scores, SCATTERED[::-1] * 1.2, **options)


@pytest.mark.parametrize("estimate, scores", [
    (stats.task_mean, SCATTERED[:, 0]), (stats.family_mean, SCATTERED), (stats.iqm, SCATTERED),
    (improvement_over_scattered, SCATTERED),
])
def test_an_interval_follows_its_seed_and_replications_and_defaults_to_seed_0(estimate, scores):
    first = estimate(scores, seed=1)
    assert estimate(scores, seed=1) == first != estimate(scores, seed=2)
    assert estimate(scores) == estimate(scores, seed=0)  # the seed of RESULTS.md's intervals
    assert estimate(scores, reps=20, seed=1) != first  # 20 replications, not the default 10,000


def test_the_bootstrap_passes_on_no_warning_of_the_libraries_under_it():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # arch >= 7 deprecates the random_state that rliable passes it
        stats.task_mean(SCATTERED[:, 0], reps=50)
        stats.iqm(SCATTERED, reps=50)


def test_bad_scores_are_refused_with_their_shape():
    with pytest.raises(ValueError, match=r"^scores must be a \[runs, tasks\].*shape \(3,\)"):
        stats.iqm([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="^scores holds NaN"):
        stats.task_mean([1.0, float("nan")])
    with pytest.raises(ValueError, match="^values must be a"):
        stats.family_mean([])
    with pytest.raises(ValueError, match="same tasks"):
        stats.probability_of_improvement([[1.0, 2.0]], [[1.0]])
    with pytest.raises(ValueError, match="^scores_x holds NaN"):
        stats.probability_of_improvement([[float("nan")]], [[1.0]])
    with pytest.raises(ValueError, match="^scores_y must be a"):
        stats.probability_of_improvement([[1.0]], [1.0])


def hand_stratified_bootstrap(columns, statistic, reps=20_000, seed=0):
    """Oracle: resample each task's runs with replacement (within the task), ``statistic`` of the resampled
    ``[runs, tasks]`` matrix, 2.5 % and 97.5 % percentiles. Written out here, independent of rliable."""
    rng = np.random.default_rng(seed)
    columns = [np.asarray(c, dtype=float) for c in columns]
    draws = [statistic(np.stack([c[rng.integers(0, len(c), len(c))] for c in columns], axis=1)) for _ in range(reps)]
    return np.percentile(draws, [2.5, 97.5])


def iqm_by_hand(matrix):
    """The mean of the middle half of all scores: sort, drop the lowest and highest quarter (scores 1..n)."""
    flat = np.sort(np.asarray(matrix, dtype=float).ravel())
    quarter = len(flat) // 4
    return flat[quarter:len(flat) - quarter].mean()


# one task with an outlier run: the IQM ignores it, the mean does not
SKEWED = np.array([[0.20, 0.50, 0.90], [0.25, 0.55, 0.80], [0.30, 0.45, 0.85], [0.22, 9.00, 0.95]])


def test_iqm_equals_scipys_trimmed_mean_on_skewed_scores_and_not_the_mean():
    estimate = stats.iqm(SKEWED, reps=500)
    assert estimate.value == pytest.approx(scipy.stats.trim_mean(SKEWED.ravel(), 0.25))
    assert estimate.value == pytest.approx(iqm_by_hand(SKEWED))
    assert abs(estimate.value - SKEWED.mean()) > 0.5


def test_iqm_interval_resamples_runs_within_each_task():
    # runs agree within each task, tasks differ: every stratified resample is the same matrix (zero width); a
    # bootstrap that pooled the runs across tasks would mix 0.1s, 0.5s and 0.9s and give a wide interval
    agree = np.array([[0.1, 0.5, 0.9]] * 4)
    estimate = stats.iqm(agree, reps=500)
    assert estimate.low == estimate.high == pytest.approx(iqm_by_hand(agree))
    low, high = hand_stratified_bootstrap(SKEWED.T, iqm_by_hand)
    ours = stats.iqm(SKEWED)
    spread = high - low
    assert spread > 0.1
    assert abs(ours.low - low) < 0.05 * spread and abs(ours.high - high) < 0.05 * spread


def test_family_mean_interval_equals_a_hand_written_stratified_bootstrap():
    low, high = hand_stratified_bootstrap(SKEWED.T, np.mean)
    ours = stats.family_mean(SKEWED)
    assert ours.value == pytest.approx(SKEWED.mean())
    spread = high - low
    assert abs(ours.low - low) < 0.05 * spread and abs(ours.high - high) < 0.05 * spread


def test_probability_of_improvement_interval_resamples_each_algorithm_within_each_task():
    x = np.array([[0.9, 0.4], [0.6, 0.4], [0.2, 0.7]])
    y = np.array([[0.5, 0.4], [0.3, 0.1], [0.6, 0.2]])

    def by_hand(a, b):  # pairs by hand: a > b counts 1, a tie counts ½, per task, then the mean over tasks
        per_task = [np.mean([1.0 if u > v else 0.5 if u == v else 0.0 for u in a[:, t] for v in b[:, t]])
                    for t in range(a.shape[1])]
        return float(np.mean(per_task))

    assert stats.probability_of_improvement(x, y, reps=200).value == pytest.approx(by_hand(x, y))
    rng = np.random.default_rng(0)
    draws = []
    for _ in range(4000):
        rx = np.stack([x[rng.integers(0, 3, 3), t] for t in range(2)], axis=1)
        ry = np.stack([y[rng.integers(0, 3, 3), t] for t in range(2)], axis=1)
        draws.append(by_hand(rx, ry))
    low, high = np.percentile(draws, [2.5, 97.5])
    ours = stats.probability_of_improvement(x, y)
    assert abs(ours.low - low) <= 0.06 and abs(ours.high - high) <= 0.06


def test_mean_curve_averages_each_runs_finite_values_per_x_by_hand():
    records = [{"_run": 0, "it": 1, "v": 1.0}, {"_run": 0, "it": 2, "v": 3.0}, {"_run": 1, "it": 1, "v": 5},
               {"_run": 1, "it": 2, "v": float("nan")}, {"_run": 1, "it": 3, "v": "n/a"}, {"_run": 0, "it": 3},
               {"_run": 0, "it": 4, "v": None}, {"_run": 1, "it": 5, "v": float("inf")}]
    for smooth in (1, None):  # smooth=1 is no smoothing: run 1's missing x=2 stays missing, not its row's mean
        xs, mean, std = stats.mean_curve(records, "it", "v", **({} if smooth is None else {"smooth": smooth}))
        np.testing.assert_array_equal(xs, [1, 2])  # x = 3, 4, 5 hold no finite number in any run
        np.testing.assert_allclose(mean, [3.0, 3.0])
        np.testing.assert_allclose(std, [2.0, 0.0])
    assert stats.mean_curve(records[5:7], "it", "v") is None


def test_mean_curve_smooths_each_run_with_a_moving_average_by_hand():
    records = ([{"_run": 0, "it": i, "v": float(i)} for i in range(1, 5)]
               + [{"_run": 1, "it": i, "v": 3.0} for i in range(1, 5)])
    xs, mean, std = stats.mean_curve(records, "it", "v", smooth=2)
    # run 0: (1.5, 2.5, 3.5), run 1: (3, 3, 3), placed at each window's last x
    np.testing.assert_array_equal(xs, [2, 3, 4])
    np.testing.assert_allclose(mean, [2.25, 2.75, 3.25])
    np.testing.assert_allclose(std, [0.75, 0.25, 0.25])


def test_a_long_window_fills_gaps_with_the_runs_mean_and_keeps_every_eighth_of_its_width():
    values = np.arange(1.0, 41.0) ** 2
    records = [{"_run": 0, "it": i + 1, "v": v} for i, v in enumerate(values) if i != 20]  # x = 21 missing
    records.append({"_run": 1, "it": 21, "v": 7.0})  # another run has it: x = 21 is a column
    xs, mean, _ = stats.mean_curve(records, "it", "v", smooth=16)
    filled = values.copy()
    filled[20] = np.delete(values, 20).mean()  # the run's own mean over its finite values
    window = np.array([filled[i - 15:i + 1].mean() for i in range(15, 40)])  # the last x of each window
    # run 1's only value, 7, fills its whole row: a flat curve
    np.testing.assert_array_equal(xs, np.arange(16, 41)[::2])  # stride 16 // 8 = 2
    np.testing.assert_allclose(mean, (window[::2] + 7.0) / 2)


def test_reading_results_without_rliable_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "rliable", None)  # an import of it fails
    with pytest.raises(ImportError) as info:
        stats.iqm(np.ones((2, 2)))
    assert str(info.value).startswith("the run statistics need rliable (")
    assert str(info.value).endswith("): install the checkout's analysis extra, pip install -e '.[analysis]' in it")


def test_normalised_returns_by_hand_per_task_with_tasks_left_out():
    def run(env, algo, returns):
        config = {"env": env, "algo": algo, "policy_epochs": PRESETS[algo].policy_epochs}
        return Run(Path("x"), config, [{"episodic_return": r} for r in returns], [], {"iterations": []})

    runs = [run("A-v0", "ppo", [0, 10, 20]), run("A-v0", "ppo", [0, 30, 10, 100]),  # seed mean (0, 20, 15): max 20
            run("A-v0", "ppo-noclip", [5, 10, 40]), run("B-v0", "ppo", [110, 210]),  # B: random 10, max 210
            run("C-v0", "ppo-noclip", [1, 2]),  # no PPO run on C
            run("D-v0", "ppo", [1, 2]),  # no random return for D
            run("A-v0", "ppo-noclip", [])]  # no metrics
    runs += [run("E-v0", "ppo", [None, 4.0]), run("E-v0", "ppo", [None, None])]  # no episode at iteration 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "Mean of empty slice" from the columns before any episode
        normalised = stats.normalised_returns(runs, {"A-v0": 0.0, "B-v0": 10.0, "C-v0": 0.0, "E-v0": 2.0})
    np.testing.assert_array_equal(normalised.pop(7), [np.nan, 1.0])
    np.testing.assert_array_equal(normalised.pop(8), [np.nan, np.nan])
    assert sorted(normalised) == [0, 1, 2, 3]
    for index, expected in {0: [0, 0.5, 1.0], 1: [0, 1.5, 0.5, 5.0], 2: [0.25, 0.5, 2.0], 3: [0.5, 1.0]}.items():
        np.testing.assert_allclose(normalised[index], expected)


def test_columns_without_a_finite_value_give_nan_without_numpys_warnings():
    table = np.array([[np.nan, 1.0, 2.0], [np.nan, np.nan, 4.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mean, std = stats.nan_mean_std(table)
    np.testing.assert_array_equal(mean, [np.nan, 1.0, 3.0])
    np.testing.assert_array_equal(std, [np.nan, 0.0, 1.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        stats.nan_mean_std(table)  # the quiet reduction leaves the caller's warning filters as they were
        with pytest.warns(RuntimeWarning):
            np.nanmean(table[:, :1])


# tasks with different run counts: HalfCheetah-like 5 runs with one outlier, two tasks of 2 and 3
RAGGED = {"a": [0.20, 0.25, 0.30, 0.22, 2.40], "b": [0.50, 0.61], "c": [0.90, 0.80, 0.85]}


def hand_ragged_bootstrap(groups, statistic, reps=20_000, seed=0):
    """Oracle: per replicate, each task's runs (of each group) resampled with replacement, as many as it has."""
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(reps):
        resampled = [[np.asarray(c)[rng.integers(0, len(c), len(c))] for c in columns] for columns in groups]
        draws.append(statistic(*resampled))
    return np.percentile(draws, [2.5, 97.5])


def test_every_run_of_every_task_enters_the_iqm_when_counts_differ():
    pooled = np.concatenate(list(RAGGED.values()))
    estimate = stats.iqm(RAGGED)
    assert estimate.value == pytest.approx(scipy.stats.trim_mean(pooled, 0.25))
    assert estimate.value == pytest.approx(iqm_by_hand(pooled))  # 10 scores: the middle 6 (drops 2 at each end)
    low, high = hand_ragged_bootstrap([list(RAGGED.values())], lambda cols: iqm_by_hand(np.concatenate(cols)))
    spread = high - low
    assert spread > 0.05
    assert abs(estimate.low - low) < 0.05 * spread and abs(estimate.high - high) < 0.05 * spread


def test_family_mean_with_different_counts_pools_every_run_and_resamples_within_tasks():
    estimate = stats.family_mean(RAGGED)
    assert estimate.value == pytest.approx(np.mean(np.concatenate(list(RAGGED.values()))))
    low, high = hand_ragged_bootstrap([list(RAGGED.values())], lambda cols: np.concatenate(cols).mean())
    spread = high - low
    assert abs(estimate.low - low) < 0.05 * spread and abs(estimate.high - high) < 0.05 * spread
    agree = {"a": [0.1, 0.1, 0.1], "b": [0.5, 0.5]}  # runs agree within each task: a zero-width interval
    narrow = stats.family_mean(agree)
    assert narrow.value == narrow.low == narrow.high == pytest.approx((3 * 0.1 + 2 * 0.5) / 5)


def test_probability_of_improvement_with_different_counts_by_hand():
    y = {"a": [0.21, 0.24], "b": [0.55, 0.50, 0.70], "c": [0.85]}

    def by_hand(xs, ys):
        return float(np.mean([np.mean([1.0 if u > v else 0.5 if u == v else 0.0 for u in a for v in b])
                              for a, b in zip(xs, ys)]))

    estimate = stats.probability_of_improvement(RAGGED, y)
    assert estimate.value == pytest.approx(by_hand(RAGGED.values(), y.values()))
    low, high = hand_ragged_bootstrap([list(RAGGED.values()), list(y.values())], by_hand, reps=5000)
    assert abs(estimate.low - low) <= 0.06 and abs(estimate.high - high) <= 0.06


def test_a_balanced_mapping_is_the_matrix_through_rliable():
    matrix = {"a": SKEWED[:, 0], "b": SKEWED[:, 1], "c": SKEWED[:, 2]}
    assert stats.iqm(matrix, reps=300) == stats.iqm(SKEWED, reps=300)
    assert stats.family_mean(matrix, reps=300) == stats.family_mean(SKEWED, reps=300)
    assert stats.probability_of_improvement(matrix, matrix, reps=300) == stats.probability_of_improvement(
        SKEWED, SKEWED, reps=300)


def test_mappings_of_scores_are_checked_by_task():
    with pytest.raises(ValueError, match="same tasks in the same order"):
        stats.probability_of_improvement({"a": [1.0], "b": [2.0]}, {"b": [1.0], "a": [2.0]})
    with pytest.raises(ValueError, match="must map each task to a 1-D sequence of at least one run score"):
        stats.iqm({"a": [1.0], "b": []})
    with pytest.raises(ValueError, match="holds NaN"):
        stats.family_mean({"a": [1.0, float("nan")], "b": [2.0]})
