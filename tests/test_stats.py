"""The statistics and verdict rules behind REPORT.md, on numbers whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from dqnrobot.analysis import stats
from dqnrobot.analysis.stats import INCONCLUSIVE, NOT_SUPPORTED, SUPPORTED, Comparison


def test_bootstrap_mean_ci_brackets_the_mean_and_is_reproducible() -> None:
    x = [1.0, 2.0, 3.0, 4.0, 5.0]
    lo, hi = stats.bootstrap_mean_ci(x)
    assert 1.0 <= lo < 3.0 < hi <= 5.0
    assert stats.bootstrap_mean_ci(x) == (lo, hi)  # fixed generator seed
    assert stats.bootstrap_mean_ci([7.0, 7.0, 7.0]) == (7.0, 7.0)
    assert all(np.isnan(stats.bootstrap_mean_ci([1.0])))
    assert all(np.isnan(stats.bootstrap_mean_ci([1.0, np.nan])))


def test_bootstrap_diff_ci_of_shifted_samples() -> None:
    y = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    lo, hi = stats.bootstrap_diff_ci(y + 10.0, y)
    assert lo < 10.0 < hi and lo > 7.0 and hi < 13.0
    assert stats.bootstrap_diff_ci([3.0, 3.0], [1.0, 1.0]) == (2.0, 2.0)


def test_prob_improvement_counts_seed_pairs() -> None:
    assert stats.prob_improvement([2, 3], [1, 1]) == 1.0
    assert stats.prob_improvement([1, 1], [2, 3]) == 0.0
    # pairs: (1>0)=1, (1=1)=0.5, (3>0)=1, (3>1)=1 -> 3.5 / 4
    assert stats.prob_improvement([1, 3], [0, 1]) == pytest.approx(0.875)


def _cmp(lo: float, hi: float, p: float = 1.0, n: int = 5) -> Comparison:
    return Comparison((lo + hi) / 2, (lo, hi), p, n, n, 0.0, 0.0)


@pytest.mark.parametrize(
    ("lo", "hi", "p", "n", "want"),
    [
        (5.0, 20.0, 1.0, 5, SUPPORTED),  # CI above 0
        (5.0, 20.0, 0.6, 5, INCONCLUSIVE),  # ... but seeds win only 60 % of pairs
        (-20.0, 9.0, 0.3, 5, NOT_SUPPORTED),  # CI below the 10 margin: no worthwhile gain
        (-20.0, -5.0, 0.0, 5, NOT_SUPPORTED),  # clearly worse
        (-5.0, 30.0, 0.6, 5, INCONCLUSIVE),  # straddles 0 and the margin
        (5.0, 20.0, 1.0, 1, INCONCLUSIVE),  # one seed
    ],
)
def test_superiority_rule(lo: float, hi: float, p: float, n: int, want: str) -> None:
    assert stats.superiority_verdict(_cmp(lo, hi, p, n), margin=10.0) == want


@pytest.mark.parametrize(
    ("lo", "hi", "want"),
    [
        (-5.0, 8.0, SUPPORTED),
        (12.0, 40.0, NOT_SUPPORTED),
        (-40.0, -11.0, NOT_SUPPORTED),
        (-5.0, 15.0, INCONCLUSIVE),
    ],
)
def test_equivalence_rule(lo: float, hi: float, want: str) -> None:
    assert stats.equivalence_verdict(_cmp(lo, hi), margin=10.0) == want


def test_threshold_rule_and_combination() -> None:
    assert stats.threshold_verdict([0.9, 0.95, 1.0], 0.5) == SUPPORTED
    assert stats.threshold_verdict([0.1, 0.0, 0.2], 0.5) == NOT_SUPPORTED
    assert stats.threshold_verdict([0.0, 1.0, 0.5], 0.5) == INCONCLUSIVE
    assert stats.threshold_verdict([1.0], 0.5) == INCONCLUSIVE
    assert stats.combine([SUPPORTED, SUPPORTED]) == SUPPORTED
    assert stats.combine([SUPPORTED, INCONCLUSIVE]) == INCONCLUSIVE
    assert stats.combine([INCONCLUSIVE, NOT_SUPPORTED]) == NOT_SUPPORTED
    assert stats.combine([]) == INCONCLUSIVE


def test_pointwise_band_handles_missing_and_constant_columns() -> None:
    v = np.array([[1.0, 2.0, np.nan, 5.0], [3.0, 2.0, np.nan, 7.0], [5.0, 2.0, 4.0, np.nan]])
    mean, lo, hi = stats.pointwise_mean_ci(v)
    assert np.allclose(mean, [3.0, 2.0, 4.0, 6.0])
    assert lo[0] < 3.0 < hi[0]
    assert lo[1] == hi[1] == 2.0  # every seed equal: a zero-width band, no warning
    assert np.isnan(lo[2]) and np.isnan(hi[2])  # one seed: no band
    assert 5.0 <= lo[3] < 6.0 < hi[3] <= 7.0  # two seeds (a run that is not there yet)


def test_spearman() -> None:
    assert stats.spearman([1, 2, 3, 4], [10, 20, 25, 99]) == pytest.approx(1.0)
    assert stats.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert np.isnan(stats.spearman([1, 2, 3], [5, 5, 5]))
