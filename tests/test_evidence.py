"""The statistics of the results pages (training/evidence.py) against slow, obvious references: Welch's
interval and p (scipy's t-test), Holm's correction (its definition and a known list), the verdict
rule on synthetic seeds with a known truth, the power search (a linear scan, and a Monte-Carlo
rejection rate), the interquartile mean, the probability of improvement and their stratified
bootstrap intervals (a loop over resamples drawing the same indices), and the curves' bands."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from training import evidence

seeds = st.lists(st.floats(0, 100), min_size=2, max_size=7)


@given(seeds, seeds)
@settings(deadline=None)
def test_welch_is_scipys_welch_test(a, b):
    """d, its 95% interval and p are scipy's ttest_ind(equal_var=False) wherever that is defined; a
    fixed level (one value) is scipy's one-sample test."""
    a, b = np.array(a), np.array(b)
    res = stats.ttest_ind(a, b, equal_var=False)
    d, lo, hi, p, _ = evidence.welch(a, b)
    assert d == pytest.approx(a.mean() - b.mean())
    if np.isfinite(res.pvalue):
        ci = res.confidence_interval(0.95)
        assert (lo, hi, p) == pytest.approx((ci.low, ci.high, res.pvalue), rel=1e-9, abs=1e-9)
    one = stats.ttest_1samp(a, b[0])
    if np.isfinite(one.pvalue):
        ci = one.confidence_interval(0.95)
        assert evidence.welch(a, b[:1])[1:4] == pytest.approx((ci.low - b[0], ci.high - b[0], one.pvalue), abs=1e-9)


def test_welch_of_seeds_without_spread_is_the_gap_itself():
    assert evidence.welch([3.0, 3.0], [1.0, 1.0])[:4] == (2.0, 2.0, 2.0, 0.0)
    assert evidence.welch([3.0, 3.0], [3.0])[3] == 1.0


def test_holm_on_a_known_list():
    """p sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 = 0.02, 0.03, 0.06, 0.04, made non-decreasing."""
    np.testing.assert_allclose(evidence.holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(evidence.holm([0.5, 0.9]), [1.0, 1.0])


@given(st.lists(st.floats(0, 1), min_size=1, max_size=30))
@settings(deadline=None)
def test_holm_is_its_definition(p):
    """Adjusted p of the k-th smallest = max over j <= k of (m - j + 1) p_(j), capped at 1."""
    p = np.array(p)
    order, m = np.argsort(p, kind="stable"), len(p)
    want = np.empty(m)
    for k in range(m):
        want[order[k]] = min(1.0, max((m - j) * p[order[j]] for j in range(k + 1)))
    np.testing.assert_allclose(evidence.holm(p), want)


def verdict(a, b, family: int = 44) -> str:
    """The rule's verdict on one pair in a family of `family` rows whose other p are 1."""
    p = evidence.welch(a, b)[3]
    return evidence.judge(a, b, evidence.holm([p] + [1.0] * (family - 1))[0], evidence.DELTA_POINTS)


DRAWS = 400            # fixed draws of the two rate tests below: the rule's power, not any one draw, is tested


def shares(make_pair, draws: int = DRAWS) -> dict:
    """Each verdict's share over `draws` pairs make_pair(rng) of the generator seeded 0, 1, ..."""
    out = [verdict(*make_pair(np.random.default_rng(seed))) for seed in range(draws)]
    return {word: out.count(word) / draws for word in set(out)}


def test_a_large_true_gap_is_held_at_five_seeds_and_its_mirror_reversed():
    """N(60, 3) against N(40, 3) at five seeds a side: held in at least 97% of the draws (the rule's
    power there is above 99%), and the same samples swapped reversed as often."""
    assert shares(lambda rng: (rng.normal(60, 3, 5), rng.normal(40, 3, 5))).get("held", 0) >= 0.97
    assert shares(lambda rng: (rng.normal(40, 3, 5), rng.normal(60, 3, 5))).get("reversed", 0) >= 0.97


def test_one_distribution_is_equivalent_once_the_seeds_suffice_and_inconclusive_before():
    """Two samples of N(50, 2) at 12 seeds a side: equivalent in at least 97% of the draws (the 90%
    interval's half-width is then about 1.4 points, inside delta = 5), held or reversed in at most 1%;
    at 3 seeds of N(50, 10): inconclusive in at least 97%."""
    twelve = shares(lambda rng: (rng.normal(50, 2, 12), rng.normal(50, 2, 12)))
    assert twelve.get("equivalent", 0) >= 0.97 and twelve.get("held", 0) + twelve.get("reversed", 0) <= 0.01
    assert shares(lambda rng: (rng.normal(50, 10, 3), rng.normal(50, 10, 3))).get("inconclusive", 0) >= 0.97


@given(st.floats(1, 30), st.floats(1, 15), st.floats(1, 15), st.booleans())
@settings(deadline=None)
def test_seeds_to_resolve_is_the_first_n_of_a_linear_scan(d, sa, sb, one_sample):
    """The bisection's n is the first n whose power reaches POWER (a scan of n = 2, 3, ...)."""
    rng = np.random.default_rng(0)
    a = rng.normal(0, 1, 4)
    a = d + sa * (a - a.mean()) / a.std(ddof=1)                # exactly mean d and sample std sa
    b = np.array([0.0]) if one_sample else np.array([-sb, 0.0, sb])   # mean 0, sample std sb
    alpha, delta = 0.05 / 44, 0.0                              # no equivalence route
    n, word = evidence.seeds_to_resolve(a, b, alpha, delta)
    power = lambda k: evidence._power_test(d, sa, 0.0 if one_sample else sb, k, alpha, one_sample)
    scan = next((k for k in range(2, evidence.MAX_SEEDS + 1) if power(k) >= evidence.POWER), None)
    assert n == scan and word == ("held" if n else "")


def test_power_is_the_rejection_rate_of_simulated_trials():
    """At the n seeds_to_resolve names, Welch's test at its alpha rejects in about POWER of simulated
    trials with the observed difference and spreads (Monte Carlo, 4,000 trials, within 3 points)."""
    a, b = np.array([50.0, 58.0, 54.0]), np.array([44.0, 46.0, 45.0])
    n, word = evidence.seeds_to_resolve(a, b, 0.01, 0.0)
    rng = np.random.default_rng(1)
    x = rng.normal(a.mean(), a.std(ddof=1), (4000, n))
    y = rng.normal(b.mean(), b.std(ddof=1), (4000, n))
    rate = np.mean(stats.ttest_ind(x, y, axis=1, equal_var=False).pvalue < 0.01)
    assert word == "held" and abs(rate - evidence._power_test(a.mean() - b.mean(), a.std(ddof=1), b.std(ddof=1), n,
                                                              0.01, False)) < 0.03
    assert rate >= evidence.POWER - 0.03


@given(st.lists(st.floats(0, 100), min_size=1, max_size=40))
@settings(deadline=None)
def test_iqm_is_the_mean_of_the_middle_half(x):
    k = int(0.25 * len(x))
    assert evidence.iqm(x) == pytest.approx(np.mean(sorted(x)[k:len(x) - k]))


@given(st.integers(1, 5), st.integers(1, 5), st.integers(1, 4), st.integers(0, 1000))
@settings(deadline=None)
def test_probability_of_improvement_is_the_mean_over_tasks_of_pairwise_wins(nx, ny, tasks, seed):
    rng = np.random.default_rng(seed)
    x, y = rng.integers(0, 4, (nx, tasks)).astype(float), rng.integers(0, 4, (ny, tasks)).astype(float)
    want = np.mean([np.mean([1.0 if x[i, t] > y[j, t] else 0.5 if x[i, t] == y[j, t] else 0.0
                             for i in range(nx) for j in range(ny)]) for t in range(tasks)])
    assert evidence.probability_of_improvement(x, y) == pytest.approx(want)


def slow_interval(groups, statistic, n_resamples, seed):
    """A stratified percentile bootstrap as a loop: the same generator draws, for each (group, task)
    column in turn, n_resamples rows of indices; resample r takes row r of every column."""
    rng = np.random.default_rng(seed)
    idx = [[rng.integers(0, g.shape[0], (n_resamples, g.shape[0])) for _ in range(g.shape[1])] for g in groups]
    values = []
    for r in range(n_resamples):
        resampled = [np.stack([g[idx[k][t][r], t] for t in range(g.shape[1])], axis=1) for k, g in enumerate(groups)]
        values.append(statistic(*resampled))
    return tuple(np.quantile(values, [0.025, 0.975]))


def test_iqm_and_improvement_intervals_are_a_slow_bootstraps():
    rng = np.random.default_rng(3)
    x, y = rng.normal(50, 10, (5, 7)), rng.normal(45, 10, (3, 7))
    n = 500
    assert evidence.stratified_interval([x], evidence.iqm_batched, n_resamples=n, seed=7) == \
        pytest.approx(slow_interval([x], evidence.iqm, n, 7), abs=1e-10)
    assert evidence.stratified_interval([x, y], evidence.poi_batched, n_resamples=n, seed=7) == \
        pytest.approx(slow_interval([x, y], evidence.probability_of_improvement, n, 7), abs=1e-10)
    est, lo, hi = evidence.iqm_interval(x)
    assert lo <= est <= hi and est == evidence.iqm(x)


@given(st.integers(2, 6), st.integers(1, 5), st.integers(0, 1000))
@settings(deadline=None)
def test_curve_band_is_the_t_interval_of_the_mean(n_seeds, n_evals, seed):
    per = np.random.default_rng(seed).normal(50, 10, (n_seeds, n_evals))
    m, lo, hi = evidence.mean_band(per)
    for k in range(n_evals):
        want = stats.t.interval(0.95, n_seeds - 1, loc=per[:, k].mean(), scale=stats.sem(per[:, k]))
        assert (lo[k], hi[k]) == pytest.approx(want)
    np.testing.assert_array_equal(evidence.mean_band(per[:1])[1], per[0])


def test_spreads_are_sample_standard_deviations():
    assert evidence.sd([1.0, 3.0]) == pytest.approx(np.sqrt(2.0))
    assert evidence.spread([1.0, 3.0]) == "2.0 ± 1.4" and evidence.spread([2.0]) == "2.0"
    assert np.isnan(evidence.sd([1.0]))


def test_a_returns_margin_needs_the_behaviour_policys_return():
    assert evidence.margin("all", "return", -3000.0) == pytest.approx(150.0)
    assert evidence.margin("unseen", "win_rate") == evidence.DELTA_POINTS
    with pytest.raises(ValueError, match="behaviour policy"):
        evidence.margin("all", "return")
