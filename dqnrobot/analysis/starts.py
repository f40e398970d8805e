"""Beyond the paper: how much of the paper's one-start test reward is the start, not the network.

The paper scores each test by one greedy run from a random test start (evals.csv). The probe
(probe.csv) drives the same network greedily from every one of the 24 starts, so per run it gives
a tests x starts reward matrix, and the one-start reward of a test is exactly that matrix's entry
at the drawn start. Two questions follow, answered per seed here and across seeds in
:mod:`dqnrobot.analysis.beyond`:

- the start dependency: a two-way decomposition of the matrix into a start effect, a test (the
  network) effect and the rest; under a uniform start draw the share of the start effect is the
  share of the one-start reward's variance the start explains;
- the drops: a test whose one-start reward falls below 30 % of the run's best so far (the rule of
  best-target reuse) and how many of those the start draws alone predict.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from dqnrobot.world.reversal import SURVIVAL_HORIZON

#: A drop: a test reward below this share of the run's best test reward so far (the threshold of
#: best-target reuse, ``reuse_threshold`` of the paper's methods).
DROP_SHARE = 0.3
#: The paper's §7: "the decrease in the accumulated reward after 30 and 45 tests in method (d)",
#: of its 50 tests; windows scale with a run's number of tests.
PAPER_DROP_AFTER = (30, 45)
PAPER_NUM_TESTS = 50
#: How many tests after each of those count as "after" it.
DROP_SPAN = 5
#: The figure of the start dependency (``figures/<name>.png``, drawn by ``dqnrobot plot``).
STARTS_FIGURE = "beyond_start_rewards"


def start_matrix(probe: pd.DataFrame, method: str, seed: int) -> pd.DataFrame:
    """One run's probe rewards as a tests x starts table (rows ``test_number``, columns
    ``start_index``); tests that lack a start are dropped, so every row is complete.

    Args:
        probe: :func:`dqnrobot.analysis.results.load_probe` of the runs.
        method: the method folder name.
        seed: the run's seed.
    """
    d = probe[(probe["method"] == method) & (probe["seed"] == seed)]
    table = d.pivot_table(
        index="test_number", columns="start_index", values="reward", aggfunc="first"
    )
    return table.dropna(axis=0, how="any")


@dataclass(frozen=True)
class VarianceShares:
    """Shares of a tests x starts matrix's total sum of squares (they add up to 1).

    Attributes:
        start: the start effect (the start means' spread), the share of the one-start reward's
            variance the start draw explains.
        test: the test effect (the test means' spread): the network.
        rest: what neither explains alone (this network from that start).
    """

    start: float
    test: float
    rest: float


def variance_shares(matrix: np.ndarray) -> VarianceShares:
    """Two-way decomposition without replication of ``matrix`` (tests x starts).

    With T tests and S starts, SS_total = sum (r - mean)^2, SS_start = T * sum_s (mean_s -
    mean)^2, SS_test = S * sum_t (mean_t - mean)^2. A random test and a uniformly drawn start give
    a reward whose variance is SS_total / (T S), so SS_start / SS_total is exactly the share of
    that variance the start explains. NaN shares when the matrix is constant or empty.
    """
    m = np.asarray(matrix, dtype=float)
    if m.ndim != 2 or m.size == 0 or not np.all(np.isfinite(m)):
        return VarianceShares(float("nan"), float("nan"), float("nan"))
    grand = m.mean()
    total = float(((m - grand) ** 2).sum())
    if total == 0:
        return VarianceShares(float("nan"), float("nan"), float("nan"))
    start = m.shape[0] * float(((m.mean(axis=0) - grand) ** 2).sum()) / total
    test = m.shape[1] * float(((m.mean(axis=1) - grand) ** 2).sum()) / total
    return VarianceShares(start, test, 1.0 - start - test)


def escaped(probe: pd.DataFrame) -> pd.Series:
    """Per probe row: the robot got away from its start, i.e. drove more than the
    ``SURVIVAL_HORIZON`` actions that :mod:`dqnrobot.world.reversal` asks of a survivable start."""
    return probe["steps"].astype(int) > SURVIVAL_HORIZON


def drop_windows(num_tests: int) -> list[tuple[int, int]]:
    """Test numbers (first, last) "after 30 and 45 tests", scaled to ``num_tests``: the
    ``DROP_SPAN`` tests (scaled, at least one) after each."""
    span = max(1, round(DROP_SPAN * num_tests / PAPER_NUM_TESTS))
    out = []
    for after in PAPER_DROP_AFTER:
        first = round(after * num_tests / PAPER_NUM_TESTS) + 1
        out.append((first, min(num_tests, first + span - 1)))
    return out


def drops(rewards: np.ndarray) -> np.ndarray:
    """Per test: its reward fell below ``DROP_SHARE`` of the best of the tests before it (the
    first test has no best, so never drops)."""
    r = np.asarray(rewards, dtype=float)
    out = np.zeros(len(r), dtype=bool)
    if len(r) > 1:
        best = np.maximum.accumulate(r)[:-1]
        out[1:] = r[1:] < DROP_SHARE * best
    return out


def drop_chance(one_start: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Per test: the chance that a uniformly drawn start gives a drop, given the one-start
    rewards so far (their best) and this test's network (its row of probe rewards).

    Given the history the start draw is uniform and independent, so the sum over tests is the
    number of drops the start draws alone predict, and observed minus predicted has mean 0 when
    nothing but the draws makes the drops.

    Args:
        one_start: the run's one-start rewards, one per test.
        matrix: the run's probe rewards, tests x starts, the same tests in the same order.
    """
    r = np.asarray(one_start, dtype=float)
    m = np.asarray(matrix, dtype=float)
    out = np.zeros(len(r))
    if len(r) > 1:
        best = np.maximum.accumulate(r)[:-1]
        out[1:] = (m[1:] < DROP_SHARE * best[:, None]).mean(axis=1)
    return out


@dataclass(frozen=True)
class RunDrops:
    """One run's drops (tests numbered from 1).

    Attributes:
        tests: the test numbers.
        observed: the one-start measure dropped at that test.
        chance: the chance of a one-start drop from the start draw alone (:func:`drop_chance`).
        probe: the probe's score (mean over the starts needing no reversing) dropped.
        reuse_fired: best-target reuse fired at that test (evals.csv).
    """

    tests: np.ndarray
    observed: np.ndarray
    chance: np.ndarray
    probe: np.ndarray
    reuse_fired: np.ndarray

    def in_windows(self, windows: list[tuple[int, int]]) -> np.ndarray:
        """Which of ``tests`` lie in any of ``windows``."""
        return np.any([(self.tests >= a) & (self.tests <= b) for a, b in windows], axis=0)


def run_drops(evals: pd.DataFrame, probe: pd.DataFrame, scores: pd.DataFrame) -> RunDrops | None:
    """The drops of one run from its evals.csv rows, probe rows and probe scores
    (:func:`dqnrobot.analysis.results.probe_scores`); None when the probe lacks a test."""
    ev = evals.sort_values("test_number")
    method, seed = ev["method"].iloc[0], ev["seed"].iloc[0]
    matrix = start_matrix(probe, method, seed)
    tests = ev["test_number"].to_numpy(dtype=int)
    if len(tests) == 0 or not set(tests) <= set(matrix.index):
        return None
    sc = scores.set_index("test_number").loc[tests, "reward"].to_numpy(dtype=float)
    rewards = ev["reward"].to_numpy(dtype=float)
    return RunDrops(
        tests=tests,
        observed=drops(rewards),
        chance=drop_chance(rewards, matrix.loc[tests].to_numpy(dtype=float)),
        probe=drops(sc),
        reuse_fired=ev["reuse_fired"].to_numpy(dtype=bool),
    )
