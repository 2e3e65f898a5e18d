"""The statistics behind every spread, interval and verdict of the results pages: pure functions of
per-seed numbers, so that tests can call them and readers can check them by hand.

- Spreads are **sample** standard deviations over seeds (ddof = 1), `sd`.
- A claim "A beats B" is judged from the per-seed values of A and B (`judge`, the claims table's RULE):
    difference of means d = mean(A) - mean(B) with Welch's 95% confidence interval (a one-sample t
    interval where B is one fixed number, the behaviour policy's level);
    **held** / **reversed**: Welch's two-sided test rejects after Holm's correction over the whole claims
    table (`holm`: family-wise error rate ALPHA), d > 0 / d < 0;
    **equivalent**: otherwise, where Welch's 90% interval of d lies inside +-delta (two one-sided tests
    at 5%; `margin` gives delta: 5 points of a % scale, 5% of the behaviour policy's return for a return);
    **inconclusive**: otherwise; `seeds_to_resolve` says how many seeds a side would give the test 80%
    power at the observed d and spreads (Bonferroni level ALPHA / m, enough for Holm in any order), or,
    where |d| < delta, the two one-sided tests 80% power of equivalence.
- Aggregates over (seed x task) scores as rliable reports them (Agarwal et al., NeurIPS 2021), through
  scipy.stats.bootstrap: the interquartile mean (`iqm`) and the probability of improvement
  (`probability_of_improvement`), with stratified percentile-bootstrap 95% intervals (tasks are the
  strata: the seeds of each task are resampled apart, `stratified_interval`).
- Learning-curve bands: the t interval (95%) of the mean over seeds at each evaluation (`mean_band`).
"""
from __future__ import annotations

import numpy as np
from scipy import stats

ALPHA = 0.05         # the claims table's family-wise error rate (Holm over every row with a test)
POWER = 0.8          # the power `seeds_to_resolve` asks for
LEVEL = 0.95         # confidence level of every interval shown
EQUIV_LEVEL = 0.90   # the interval two one-sided tests at 5% compare with +-delta
DELTA_POINTS = 5.0   # the equivalence margin on a % scale (win rate, dormant ratio, attention entropy), points
DELTA_RETURN = 0.05  # the equivalence margin of an episode return: this share of the behaviour policy's |return|
N_RESAMPLES = 10_000  # bootstrap resamples of every aggregate interval
BOOT_SEED = 0        # the bootstrap's seed: the pages are the same at every rebuild
MAX_SEEDS = 1000     # seeds_to_resolve searches up to this many seeds a side


def sd(x) -> float:
    """Sample standard deviation over seeds (ddof = 1); nan for fewer than two."""
    x = np.asarray(x, dtype=float)
    return float(np.std(x, ddof=1)) if len(x) > 1 else float("nan")


def spread(x, digits: int = 1) -> str:
    """'mean ± sd' over seeds (sample sd), the value alone for one seed."""
    x = np.asarray(x, dtype=float)
    return f"{x.mean():.{digits}f} ± {sd(x):.{digits}f}" if len(x) > 1 else f"{x.mean():.{digits}f}"


# ----------------------------------------------------------------------------------------------
# one comparison


def welch(a, b, level: float = LEVEL) -> tuple[float, float, float, float, float]:
    """(d, lo, hi, p, df): d = mean(a) - mean(b), its `level` Welch interval and two-sided p; `b` of
    one value is a fixed level (one-sample t). Seeds without spread on both sides: the interval is d
    itself and p is 0 where d != 0, else 1."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    d = float(a.mean() - b.mean())
    va = a.var(ddof=1) / len(a)
    vb = b.var(ddof=1) / len(b) if len(b) > 1 else 0.0
    se = np.sqrt(va + vb)
    if se == 0:
        return d, d, d, (0.0 if d != 0 else 1.0), float("inf")
    df = (len(a) - 1 if len(b) == 1 else
          (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1)))   # Welch-Satterthwaite
    half = stats.t.ppf(0.5 + level / 2, df) * se
    p = 2 * stats.t.sf(abs(d) / se, df)
    return d, d - half, d + half, float(p), float(df)


def holm(p) -> np.ndarray:
    """Holm's step-down adjusted p values, in the order given: the k-th smallest p times (m - k + 1),
    made non-decreasing in that order and capped at 1; a row is rejected at family-wise level alpha
    where its adjusted p < alpha."""
    p = np.asarray(p, dtype=float)
    m = len(p)
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate(p[order] * (m - np.arange(m))))
    out = np.empty(m)
    out[order] = adj
    return out


def margin(tasks: str, unit: str, b_level: float | None = None) -> float:
    """delta, the equivalence margin of a claim row: DELTA_POINTS on a % scale; for an episode return
    (unit "return"), DELTA_RETURN x |the behaviour policy's return| `b_level`."""
    if unit != "return":
        return DELTA_POINTS
    if b_level is None:
        raise ValueError(f"a return's equivalence margin needs the behaviour policy's return (tasks {tasks!r})")
    return DELTA_RETURN * abs(b_level)


def _nct_cdf(x: float, df: float, ncp: float) -> float:
    """The noncentral t's cdf; where scipy's gives no finite value (a far tail at a large ncp), the
    normal approximation Phi(x - ncp)."""
    v = stats.nct.cdf(x, df, ncp)
    return float(v) if np.isfinite(v) else float(stats.norm.cdf(x - ncp))


def _power_test(d: float, sa: float, sb: float, n: int, alpha: float, one_sample: bool) -> float:
    """Power of Welch's two-sided test at level alpha with n seeds a side (n of A against a fixed level
    where one_sample), if the true difference and spreads were the observed d, sa, sb."""
    va, vb = sa ** 2 / n, (0.0 if one_sample else sb ** 2 / n)
    df = n - 1 if one_sample else (va + vb) ** 2 / ((va ** 2 + vb ** 2) / (n - 1))
    ncp, crit = d / np.sqrt(va + vb), stats.t.ppf(1 - alpha / 2, df)
    return float(_nct_cdf(-crit, df, ncp) + 1 - _nct_cdf(crit, df, ncp))


def _power_equivalence(d: float, sa: float, sb: float, n: int, delta: float, one_sample: bool) -> float:
    """Power of the two one-sided tests at 5% (the 90% interval inside +-delta) with n seeds a side."""
    va, vb = sa ** 2 / n, (0.0 if one_sample else sb ** 2 / n)
    se = np.sqrt(va + vb)
    df = n - 1 if one_sample else (va + vb) ** 2 / ((va ** 2 + vb ** 2) / (n - 1))
    crit = stats.t.ppf(0.5 + EQUIV_LEVEL / 2, df)
    return float(max(0.0, _nct_cdf(-crit, df, (d - delta) / se) - _nct_cdf(crit, df, (d + delta) / se)))


def _fewest(power, lo: int = 2, hi: int = MAX_SEEDS) -> int | None:
    """The smallest n in lo ... hi with power(n) >= POWER (power grows with n), by doubling then bisection."""
    if power(hi) < POWER:
        return None
    n = lo
    while power(n) < POWER:
        lo, n = n, min(2 * n, hi)
    while lo < n:                                   # power(n) >= POWER; below lo it is not
        mid = (lo + n) // 2
        lo, n = (lo, mid) if power(mid) >= POWER else (mid + 1, n)
    return n


def seeds_to_resolve(a, b, alpha: float, delta: float) -> tuple[int | None, str]:
    """(n, verdict): the fewest seeds a side (2 ... MAX_SEEDS) at which the observed difference and
    sample spreads would give Welch's test at `alpha` POWER to hold or reverse the claim, or, where
    |d| < delta, the two one-sided tests POWER to find equivalence (whichever needs fewer); (None, "")
    where neither does within MAX_SEEDS or the spreads are 0."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    one = len(b) == 1
    d, sa, sb = float(a.mean() - b.mean()), sd(a), (0.0 if one else sd(b))
    if sa == 0 and sb == 0:
        return None, ""
    found = []
    if d != 0:
        n = _fewest(lambda n: _power_test(d, sa, sb, n, alpha, one))
        found += [(n, "held" if d > 0 else "reversed")] if n else []
    if abs(d) < delta:
        n = _fewest(lambda n: _power_equivalence(d, sa, sb, n, delta, one))
        found += [(n, "equivalent")] if n else []
    return min(found) if found else (None, "")


def judge(a, b, p_holm: float, delta: float) -> str:
    """The verdict on "a beats b" (module docstring): held / reversed where Holm's adjusted p < ALPHA,
    equivalent where the 90% interval of the difference lies inside +-delta, inconclusive otherwise."""
    d, lo, hi, _, _ = welch(a, b, EQUIV_LEVEL)
    if p_holm < ALPHA:
        return "held" if d > 0 else "reversed"
    if -delta < lo and hi < delta:
        return "equivalent"
    return "inconclusive"


# ----------------------------------------------------------------------------------------------
# aggregates over (seed x task) scores


def iqm(scores) -> float:
    """Interquartile mean of every score (seeds x tasks, flattened): the mean of the middle 50%
    (scipy.stats.trim_mean, 25% cut at each end, as rliable)."""
    return float(stats.trim_mean(np.asarray(scores, dtype=float).ravel(), 0.25))


def probability_of_improvement(x, y) -> float:
    """P(X > Y) of rliable: per task the chance that a random seed of X scores above a random seed of
    Y (ties count one half: the Mann-Whitney U over n_x n_y), averaged over tasks. x [seeds_x, tasks],
    y [seeds_y, tasks]."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    gt = (x[:, None, :] > y[None, :, :]) + 0.5 * (x[:, None, :] == y[None, :, :])   # [seeds_x, seeds_y, tasks]
    return float(gt.mean(axis=(0, 1)).mean())


def stratified_interval(groups, statistic, level: float = LEVEL, n_resamples: int = N_RESAMPLES,
                        seed: int = BOOT_SEED) -> tuple[float, float]:
    """Percentile-bootstrap interval of `statistic(*groups)` where each group is a [seeds, tasks]
    array and the seeds of every (group, task) are resampled apart (strata), by scipy.stats.bootstrap
    (each task column of each group one independent sample)."""
    groups = [np.asarray(g, dtype=float) for g in groups]
    columns = [g[:, j] for g in groups for j in range(g.shape[1])]   # one sample per (group, task): [seeds]
    tasks = [g.shape[1] for g in groups]

    def stat(*cols, axis=-1):
        # cols: each [..., seeds] (the resamples along the leading axes); back to [..., seeds, tasks] per group
        out, k = [], 0
        for t in tasks:
            out.append(np.stack(cols[k:k + t], axis=-1))
            k += t
        return statistic(*out)

    res = stats.bootstrap(columns, stat, n_resamples=n_resamples, confidence_level=level, method="percentile",
                          vectorized=True, rng=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def iqm_batched(s: np.ndarray) -> np.ndarray:
    """iqm over the last two axes (seeds, tasks) of a [..., seeds, tasks] array -> [...]."""
    flat = s.reshape(*s.shape[:-2], -1)                                     # [..., seeds * tasks]
    return stats.trim_mean(flat, 0.25, axis=-1)


def poi_batched(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """probability_of_improvement over the last two axes of [..., seeds_x, tasks] and [..., seeds_y, tasks]."""
    gt = (x[..., :, None, :] > y[..., None, :, :]) + 0.5 * (x[..., :, None, :] == y[..., None, :, :])
    return gt.mean(axis=(-3, -2)).mean(-1)                                  # [..., seeds_x, seeds_y, tasks] -> [...]


def iqm_interval(scores) -> tuple[float, float, float]:
    """(IQM, lo, hi) of [seeds, tasks] scores, the stratified bootstrap's 95% interval."""
    return (iqm(scores), *stratified_interval([scores], iqm_batched))


def poi_interval(x, y) -> tuple[float, float, float]:
    """(P(X > Y), lo, hi) of [seeds_x, tasks] and [seeds_y, tasks] scores, stratified bootstrap 95%."""
    return (probability_of_improvement(x, y), *stratified_interval([x, y], poi_batched))


def mean_band(per: np.ndarray, level: float = LEVEL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, lo, hi) over seeds at each evaluation of per [seeds, evals]: the t interval of the mean
    (the band is the mean alone for one seed)."""
    per = np.asarray(per, dtype=float)
    m = per.mean(0)
    if len(per) < 2:
        return m, m, m
    half = stats.t.ppf(0.5 + level / 2, len(per) - 1) * per.std(0, ddof=1) / np.sqrt(len(per))
    return m, m - half, m + half
