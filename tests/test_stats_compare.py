"""Paired comparisons (reports/stats.compare): known answers, and the error rates measured on
simulated methods (seeded, so the measured rates are the same on every machine)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from reports import stats, tables
from reports.reference import load_reference


def _episodes(rng, shift, seeds, env, sd_seed=0.0):
    """(R, N) 0/1 outcomes: logit = shift + a seed's effect + an environment seed's difficulty."""
    a = rng.normal(shift, sd_seed, len(seeds))
    p = 1 / (1 + np.exp(-(a[:, None] + env[None, :])))
    return (rng.random((len(seeds), len(env))) < p).astype(float)


def _runs(x, seeds=(0, 1, 2)):
    n = x.shape[1]
    return stats.Runs.from_runs(list(x), seeds, [list(range(n))] * len(x))


def test_identical_methods_differ_by_zero():
    x = _runs(np.array([[1, 0, 1, 1], [0, 0, 1, 1], [1, 1, 1, 0]], float))
    c = stats.compare(x, x, n_boot=500)
    assert c.diff == 0 and c.lo == 0 and c.hi == 0  # paired runs and items: every replicate 0
    assert c.paired_runs and c.paired_items and not c.marked
    assert c.p_improve == pytest.approx(0.5)  # each run ties itself, the others split evenly


def test_probability_of_improvement_known_cases():
    assert stats.probability_of_improvement([3, 4, 5], [0, 1, 2]) == 1.0
    assert stats.probability_of_improvement([0, 1], [2, 3]) == 0.0
    assert stats.probability_of_improvement([1, 1], [1, 1]) == 0.5
    assert stats.probability_of_improvement([1, 3], [2]) == 0.5


def test_lower_is_better_flips_the_probability_not_the_difference():
    x = _runs(np.full((3, 4), 2.0))
    y = _runs(np.full((3, 4), 5.0))
    c = stats.compare(x, y, higher_is_better=False, n_boot=200)
    assert c.diff == -3.0 and c.marked and c.p_improve == 1.0


def test_pairing_needs_the_same_seeds_and_items():
    x = stats.Runs.from_runs([[1, 0], [0, 1]], [0, 1], [["a", "b"], ["a", "b"]])
    y = stats.Runs.from_runs([[1, 1], [0, 0]], [0, 2], [["a", "b"], ["a", "b"]])
    c = stats.compare(x, y, n_boot=100)
    assert not c.paired_runs and c.paired_items
    z = stats.Runs.from_counts([1, 2], [2, 2], [0, 1])  # unnamed items: never paired by item
    assert not stats.compare(x, z, n_boot=100).paired_items


def test_items_align_on_their_keys():
    r = stats.Runs.from_runs([[1, 0], [0, 1, 1]], [0, 1], [["7", "3"], ["3", "7", "9"]])
    assert r.items == ("3", "7", "9")
    np.testing.assert_array_equal(r.values[0], [0, 1, np.nan])
    np.testing.assert_array_equal(r.values[1], [0, 1, 1])


def _marked_rate(shift, reps, sd_seed, sd_env, seed=0, n_boot=500):
    rng = np.random.default_rng(seed)
    marked = 0
    for i in range(reps):
        env = rng.normal(0, sd_env, 100)
        x = _episodes(rng, shift, (0, 1, 2), env, sd_seed)
        y = _episodes(rng, 0.0, (0, 1, 2), env, sd_seed)
        marked += stats.compare(_runs(x), _runs(y), n_boot=n_boot, seed=i).marked
    return marked / reps


@pytest.mark.parametrize(("sd_seed", "sd_env"), [(0.0, 0.0), (0.15, 1.5)])
def test_two_draws_of_one_method_are_rarely_marked(sd_seed, sd_env):
    """The false-positive rate, measured: 3 seeds × 100 episodes at 50 % success. The two-stage
    bootstrap counts episode noise twice (once in the seeds' spread, once in the redrawn
    episodes), so without seed-to-seed spread it is conservative; three seeds understate a large
    seed spread, so there it is liberal. Measured with 1000 bootstrap draws and 300 replications
    (the same generator as here): seed spread 0: 2.3 % (with or without
    environment difficulty sd 1.5 logit shared by both methods); 0.15 logit (~4 points): 4.7 %,
    6.0 % with shared difficulty; 0.3 logit (~7.5 points): 7.7 %, 9.3 %. This test (120
    replications, 300 draws) measures 3.3 % and 4.2 % for its two cases."""
    rate = _marked_rate(0.0, 120, sd_seed, sd_env, n_boot=300)
    assert 0.0 < rate <= 0.08, rate


def test_a_twenty_point_gap_is_marked():
    """50 % vs 70 % success, 3 seeds × 100 episodes, seed spread ~4 points: the power,
    measured at 94 % (100 replications, 300 draws; the detectable |Δ| at 80 % power is ~13)."""
    shift = np.log(0.7 / 0.3)  # logit(0.7) − logit(0.5)
    assert _marked_rate(shift, 100, 0.15, 0.0, seed=1, n_boot=300) >= 0.9


def test_detectable_difference_is_the_power_formula():
    c = stats.Comparison(0, -1, 1, 2.0, 0.5, 0, 1, 3, 3, True, True)
    assert c.detectable() == pytest.approx((1.959964 + 0.841621) * 2.0, rel=1e-5)


def test_comparison_table_renders_marks_and_the_detectable_row():
    rng = np.random.default_rng(0)
    runs, items = [], {}
    for m, shift in (("uniform", 0.0), ("ground_truth", 1.5), ("awe", 0.0)):
        x = _episodes(rng, shift, (0, 1, 2), np.zeros(100))
        for s in range(3):
            rid = f"{m}-{s}"
            runs.append({"run_id": rid, "method": m, "variant": "", "task": "PickCube", "seed": s})
            items[(rid, "seen")] = ([str(e) for e in range(100)], x[s])
    frame = pd.DataFrame(runs)
    cmp = tables.comparison_cells(frame, items, ["seen"], load_reference(), n_boot=300)
    got = {(r.method, r.reference): r for r in cmp.itertuples()}
    assert set(got) == {("ground_truth", "uniform"), ("awe", "uniform"), ("awe", "ground_truth")}
    assert got[("ground_truth", "uniform")].marked and got[("awe", "ground_truth")].marked
    assert got[("ground_truth", "uniform")].diff > 0.2  # fractions (scale=1)
    table = tables.comparison_table(cmp, "T", "what", "points")
    md = table.markdown()
    assert tables.COMPARE_MARK in md and "detectable |Δ|" in md and "PickCube · seen" in md
    # the two 1.5-logit gaps survive the false-discovery control of the table's 3 comparisons
    cells = table.frame["PickCube · seen"].tolist()
    assert sum(tables.FDR_MARK in c for c in cells) == 2
    assert "2 of 3 comparisons marked; 2 of them" in md


def test_benjamini_hochberg_known_answers():
    bh = stats.benjamini_hochberg
    # m = 5, q = 0.05: thresholds 0.01 0.02 0.03 0.04 0.05 on the sorted p; the largest k with
    # p_(k) <= k q / m is 4, so the four smallest are rejected, in their original places
    assert bh([0.01, 0.04, 0.03, 0.005, 0.2]).tolist() == [True, True, True, True, False]
    # step-up: 0.02 misses its own threshold (0.0125) but 0.035 <= 3 q / 4 rejects it too
    assert bh([0.02, 0.03, 0.035, 0.5]).tolist() == [True, True, True, False]
    assert bh([0.02, 0.03, 0.04, 0.5]).tolist() == [False] * 4  # no p_(k) <= k q / m
    # NaN (no comparison made) is not counted in m, and never rejected
    assert bh([np.nan, 0.04]).tolist() == [False, True] and not bh([np.nan]).any()


def test_benjamini_hochberg_agrees_with_scipy():
    from scipy.stats import false_discovery_control

    rng = np.random.default_rng(3)
    for _ in range(200):
        p = np.concatenate([rng.random(20), rng.random(rng.integers(0, 10)) * 0.01])
        want = false_discovery_control(p, method="bh") <= 0.05
        assert (stats.benjamini_hochberg(p, 0.05) == want).all()


def test_bootstrap_p_value_matches_the_interval():
    """Twice the far tail, floored at 1 / (B + 1); below 0.05 exactly when the 95 % percentile
    interval excludes 0, checked on simulated comparisons of equal and of shifted methods."""
    assert stats.bootstrap_p_value(np.ones(99)) == pytest.approx(0.01)
    assert stats.bootstrap_p_value(np.array([-1.0, 1.0] * 50)) == 1.0
    assert stats.bootstrap_p_value(np.r_[-np.ones(5), np.ones(95)]) == pytest.approx(0.1)
    rng = np.random.default_rng(4)
    env = rng.normal(0, 1, 100)
    agree = []
    for i, shift in enumerate([0.0, 0.3, 0.6] * 10):
        x = _runs(_episodes(rng, shift, (0, 1, 2), env, 0.1))
        y = _runs(_episodes(rng, 0.0, (0, 1, 2), env, 0.1))
        c = stats.compare(x, y, n_boot=400, seed=i)
        agree.append(c.marked == (c.p_value < 0.05))
    assert np.mean(agree) >= 0.9  # they part only where a tail sits on the interval's edge


def test_a_trend_of_exact_lines_has_their_slope_and_crossing():
    """Runs at levels 0, 1, 2 scoring exactly 3 − 2x on every item: slope −2 with a zero-width
    interval, intercept 3, and the line reaches −1 at x = 2 (every replicate too)."""
    x = [0, 0, 1, 1, 2, 2]
    vals = [[3.0 - 2 * xi] * 5 for xi in x]
    t = stats.bootstrap_trend(x, vals, n_boot=200)
    assert (t.slope, t.lo, t.hi, t.intercept) == pytest.approx((-2, -2, -2, 3))
    assert t.at(1.5) == pytest.approx(0.0)
    assert t.reach(-1.0) == pytest.approx((2.0, 2.0, 2.0))
    assert t.p_value < 0.01 and (t.n_runs, t.n_levels) == (6, 3)


def test_a_trend_is_the_least_squares_line_of_the_run_means_and_a_flat_one_reaches_nothing():
    rng = np.random.default_rng(3)
    x = np.repeat([3.8, 4.1, 4.4, 4.8], 3)  # log10 samples, three seeds a level
    vals = rng.normal(10.0, 4.0, size=(12, 100))  # no trend: every run the same distribution
    t = stats.bootstrap_trend(x, vals, n_boot=500)
    slope, intercept = np.polyfit(x, vals.mean(axis=1), 1)
    assert (t.slope, t.intercept) == pytest.approx((slope, intercept))
    assert t.lo < 0 < t.hi and t.reach(5.0) is None
    # a real trend through the same noise is found, and the crossing's interval holds its x
    tilted = vals - 6.0 * (x - 3.8)[:, None]
    tt = stats.bootstrap_trend(x, tilted, n_boot=500)
    assert tt.hi < 0
    at, lo, hi = tt.reach(0.0)
    assert lo < at < hi and at == pytest.approx((0.0 - tt.intercept) / tt.slope)


def test_a_trend_needs_two_levels_and_a_row_per_run():
    with pytest.raises(ValueError, match="two levels"):
        stats.bootstrap_trend([1, 1], [[1.0], [2.0]])
    with pytest.raises(ValueError, match="one row of values per run"):
        stats.bootstrap_trend([1, 2, 3], [[1.0], [2.0]])


def test_a_crossing_some_replicates_never_reach_has_an_open_interval():
    """Replicates sloping the other way never reach the goal: the crossing's upper end is inf
    (not nan), the lower the replicates' order statistic."""
    reps = np.r_[np.full(90, -1.0), np.full(10, 1.0)]  # 10 % of the replicates slope upwards
    t = stats.Trend(-1.0, -1.0, -0.5, 10.0, 0.2, reps, np.full(100, 10.0), 6, 3)
    assert t.reach(4.0) == (6.0, 6.0, float("inf"))
