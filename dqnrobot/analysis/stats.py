"""Statistics over seeds: bootstrap confidence intervals, probability of improvement, verdicts.

The unit of replication is the seed: every test below takes one number per seed (for example a
run's mean test reward) and compares methods across seeds. With 5 seeds per method the percentile
bootstrap is the honest minimum; its intervals are somewhat too narrow for so few samples, which
is why a verdict also needs the probability of improvement and at least ``MIN_SEEDS`` seeds.
docs/choices/analysis.md records every rule and threshold used here.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy import stats

SUPPORTED = "supported"
NOT_SUPPORTED = "not supported"
INCONCLUSIVE = "inconclusive"
#: Instead of a verdict, where the two sides of a comparison are the same runs over its tests
#: (one method's runs repeat the other's row for row: an identity, not a finding).
SAME_RUNS = "n/a: the same runs over these tests"

#: Fewer seeds than this on either side and no verdict is possible.
MIN_SEEDS = 3
#: Confidence level of every interval.
LEVEL = 0.95
#: Bootstrap resamples; 9,999 keeps the percentile ends stable to about 1 % at 5 seeds.
N_RESAMPLES = 9999
#: A superiority verdict also needs the probability of improvement across seed pairs to be at
#: least this (0.5 is a coin flip); it guards against a CI that excludes 0 by luck.
MIN_PROB_IMPROVEMENT = 0.75
#: A fixed generator seed: the report must come out the same each time it is written.
BOOTSTRAP_SEED = 0


def _clean(x: np.ndarray | list[float]) -> np.ndarray:
    a = np.asarray(x, dtype=float).ravel()
    return a[np.isfinite(a)]


def bootstrap_mean_ci(x: np.ndarray | list[float], level: float = LEVEL) -> tuple[float, float]:
    """Percentile-bootstrap CI of the mean of ``x`` (NaNs dropped); (nan, nan) below 2 values.

    Args:
        x: one value per seed.
        level: confidence level.
    """
    a = _clean(x)
    if len(a) < 2:
        return (float("nan"), float("nan"))
    if np.all(a == a[0]):
        # Every resample has the same mean; scipy would warn about a degenerate distribution.
        return (float(a[0]), float(a[0]))
    res = stats.bootstrap(
        (a,),
        np.mean,
        confidence_level=level,
        n_resamples=N_RESAMPLES,
        method="percentile",
        rng=np.random.default_rng(BOOTSTRAP_SEED),
    )
    return (float(res.confidence_interval.low), float(res.confidence_interval.high))


def _mean_diff(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def bootstrap_diff_ci(
    x: np.ndarray | list[float], y: np.ndarray | list[float], level: float = LEVEL
) -> tuple[float, float]:
    """Percentile-bootstrap CI of ``mean(x) - mean(y)`` for two independent samples of seeds.

    Args:
        x: one value per seed of the method claimed better.
        y: one value per seed of the method it is compared with.
        level: confidence level.
    """
    a, b = _clean(x), _clean(y)
    if len(a) < 2 or len(b) < 2:
        return (float("nan"), float("nan"))
    if np.all(a == a[0]) and np.all(b == b[0]):
        d = float(a[0] - b[0])
        return (d, d)
    res = stats.bootstrap(
        (a, b),
        _mean_diff,
        confidence_level=level,
        n_resamples=N_RESAMPLES,
        method="percentile",
        paired=False,
        vectorized=True,
        rng=np.random.default_rng(BOOTSTRAP_SEED),
    )
    return (float(res.confidence_interval.low), float(res.confidence_interval.high))


def prob_improvement(x: np.ndarray | list[float], y: np.ndarray | list[float]) -> float:
    """P(X > Y) over all seed pairs (ties count one half): the share of pairs where x wins.

    Args:
        x: one value per seed of the method claimed better.
        y: one value per seed of the other method.
    """
    a, b = _clean(x), _clean(y)
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    diff = a[:, None] - b[None, :]
    return float(np.mean((diff > 0) + 0.5 * (diff == 0)))


def pointwise_mean_ci(
    values: np.ndarray, level: float = LEVEL
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and bootstrap CI per column of a ``(seeds, points)`` array (NaN = no value there).

    Used for the band of Fig. 8: one column per test-run number. Columns with one value get
    that value as mean and NaN bounds (no band), columns with none get NaN throughout.
    """
    values = np.asarray(values, dtype=float)
    n_points = values.shape[1]
    mean = np.full(n_points, np.nan)
    lo = np.full(n_points, np.nan)
    hi = np.full(n_points, np.nan)
    full = np.all(np.isfinite(values), axis=0)
    varied = full & (np.ptp(np.where(np.isfinite(values), values, 0.0), axis=0) > 0)
    if values.shape[0] >= 2 and varied.any():
        # One vectorised bootstrap over every column that has all seeds and some spread.
        res = stats.bootstrap(
            (values[:, varied],),
            np.mean,
            axis=0,
            confidence_level=level,
            n_resamples=N_RESAMPLES,
            method="percentile",
            rng=np.random.default_rng(BOOTSTRAP_SEED),
        )
        lo[varied] = res.confidence_interval.low
        hi[varied] = res.confidence_interval.high
    for j in range(n_points):
        col = _clean(values[:, j])
        if len(col):
            mean[j] = col.mean()
        if not varied[j] and len(col) >= 2:
            lo[j], hi[j] = bootstrap_mean_ci(col, level)
    return mean, lo, hi


def spearman(x: np.ndarray | list[float], y: np.ndarray | list[float]) -> float:
    """Spearman rank correlation of two equally long series; NaN when either is constant."""
    a = np.asarray(x, dtype=float)
    b = np.asarray(y, dtype=float)
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if len(a) < 3 or np.all(a == a[0]) or np.all(b == b[0]):
        return float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(stats.spearmanr(a, b).statistic)


@dataclass(frozen=True)
class Comparison:
    """Method X against method Y over seeds.

    Attributes:
        estimate: mean(X) - mean(Y) of the per-seed statistic.
        ci: its bootstrap CI ``(low, high)``.
        p_improvement: P(X > Y) over seed pairs.
        n_x: seeds of X.
        n_y: seeds of Y.
        mean_x: mean of X.
        mean_y: mean of Y.
    """

    estimate: float
    ci: tuple[float, float]
    p_improvement: float
    n_x: int
    n_y: int
    mean_x: float
    mean_y: float


def compare(x: np.ndarray | list[float], y: np.ndarray | list[float]) -> Comparison:
    """Compare per-seed values ``x`` (claimed better) with ``y`` (NaNs dropped)."""
    a, b = _clean(x), _clean(y)
    mx = float(a.mean()) if len(a) else float("nan")
    my = float(b.mean()) if len(b) else float("nan")
    return Comparison(
        estimate=mx - my,
        ci=bootstrap_diff_ci(a, b),
        p_improvement=prob_improvement(a, b),
        n_x=len(a),
        n_y=len(b),
        mean_x=mx,
        mean_y=my,
    )


def superiority_verdict(c: Comparison, margin: float) -> str:
    """Verdict on "X is better than Y".

    supported: the CI lies above 0 and P(X > Y) >= MIN_PROB_IMPROVEMENT.
    not supported: the CI lies below ``margin``, i.e. the data rule out an improvement as large
    as the smallest one worth claiming (this includes X being worse).
    inconclusive: anything else, or fewer than MIN_SEEDS seeds on a side.

    Args:
        c: the comparison of X with Y.
        margin: the smallest difference of interest, > 0, in the statistic's units.
    """
    lo, hi = c.ci
    if min(c.n_x, c.n_y) < MIN_SEEDS or not (np.isfinite(lo) and np.isfinite(hi)):
        return INCONCLUSIVE
    if lo > 0 and c.p_improvement >= MIN_PROB_IMPROVEMENT:
        return SUPPORTED
    if hi < margin:
        return NOT_SUPPORTED
    return INCONCLUSIVE


def equivalence_verdict(c: Comparison, margin: float) -> str:
    """Verdict on "X performs about like Y" (an equivalence test with margin ``margin``).

    supported: the whole CI of the difference lies inside ``(-margin, margin)``.
    not supported: the whole CI lies outside it (above ``margin`` or below ``-margin``).
    inconclusive: the CI straddles a margin, or fewer than MIN_SEEDS seeds on a side.

    Args:
        c: the comparison of X with Y.
        margin: the largest difference still called "about the same", > 0.
    """
    lo, hi = c.ci
    if min(c.n_x, c.n_y) < MIN_SEEDS or not (np.isfinite(lo) and np.isfinite(hi)):
        return INCONCLUSIVE
    if -margin < lo and hi < margin:
        return SUPPORTED
    if lo > margin or hi < -margin:
        return NOT_SUPPORTED
    return INCONCLUSIVE


def threshold_verdict(values: np.ndarray | list[float], threshold: float) -> str:
    """Verdict on "the mean per-seed value exceeds ``threshold``" (one sample of seeds).

    supported: CI low > threshold; not supported: CI high < threshold; else inconclusive.
    """
    a = _clean(values)
    if len(a) < MIN_SEEDS:
        return INCONCLUSIVE
    lo, hi = bootstrap_mean_ci(a)
    if lo > threshold:
        return SUPPORTED
    if hi < threshold:
        return NOT_SUPPORTED
    return INCONCLUSIVE


def combine(verdicts: list[str]) -> str:
    """All parts of a claim: supported if every part is, not supported if any part is not."""
    if not verdicts:
        return INCONCLUSIVE
    if NOT_SUPPORTED in verdicts:
        return NOT_SUPPORTED
    if all(v == SUPPORTED for v in verdicts):
        return SUPPORTED
    return INCONCLUSIVE


def iqm(x: np.ndarray | list[float]) -> float:
    """Interquartile mean (the mean of the middle 50 %; rliable's ``aggregate_iqm`` is this
    scipy call), NaNs dropped."""
    a = _clean(x)
    return float(stats.trim_mean(a, 0.25)) if len(a) else float("nan")


def iqm_ci(matrix: np.ndarray, level: float = LEVEL) -> tuple[float, float]:
    """Percentile-bootstrap CI of the IQM of a runs x tests score matrix, resampling runs (seeds)
    with replacement, as rliable's stratified bootstrap does for one task.

    Args:
        matrix: one row per seed, one column per test (NaN where a run has not got there).
        level: confidence level.
    """
    m = np.asarray(matrix, dtype=float)
    if m.ndim != 2:
        return (float("nan"), float("nan"))
    m = m[:, np.all(np.isfinite(m), axis=0)]  # the tests every run has reached
    if m.shape[0] < 2 or m.shape[1] == 0:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    picks = rng.integers(m.shape[0], size=(N_RESAMPLES, m.shape[0]))
    values = stats.trim_mean(m[picks].reshape(N_RESAMPLES, -1), 0.25, axis=1)
    tail = (1 - level) / 2 * 100
    lo, hi = np.percentile(values, [tail, 100 - tail])
    return (float(lo), float(hi))
