"""The claims C1–C7 of SPEC §3: the statistic that tests each, and its verdict.

Every number of a claim is computed here from the results files; the verdict rules live in
:mod:`dqnrobot.analysis.stats` and the windows and margins below. The unit of replication is the
seed: a statistic is first reduced to one value per run, then compared across seeds (bootstrap CI
of the difference of means, P(X > Y) over seed pairs). :mod:`dqnrobot.analysis.report` renders
them as REPORT.md, :mod:`dqnrobot.analysis.study_report` as STUDY.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from dqnrobot.analysis import stats
from dqnrobot.analysis.experiment2 import ANALYSED_METHOD, TEST_COURSE
from dqnrobot.analysis.results import (
    load_eval,
    load_eval_trajectories,
    load_evals,
    load_probe,
    load_trajectories,
    methods_of,
    probe_scores,
    repeated_tests,
    require_runs,
    reversal_starts,
)
from dqnrobot.env import REWARD_FAR
from dqnrobot.layout import Q_COLUMNS, Run

#: The reward of one step far from the wall (§4.3, from the env so there is one source);
#: ``FAR_REWARD * test_max_steps`` is the best accumulated reward a test run can reach, the scale
#: of the reward margins below.
FAR_REWARD = REWARD_FAR
#: Smallest difference in mean test reward worth a claim, and the equivalence margin of C4, as a
#: share of the best possible test reward.
REWARD_MARGIN_SHARE = 0.10
#: Smallest difference worth a claim in a share (of test runs ending in a collision), C5.
SHARE_MARGIN = 0.10
#: C3's early window: the paper's "before 20 tests" out of about 50, i.e. the first 40 %.
EARLY_TESTS = 20
EARLY_SHARE = 0.4
#: C5's "after learning": the last fifth of the tests.
FINAL_SHARE = 0.2
#: C6: the (d) network "avoids walls" on the unseen course when more than this share of its
#: episodes (one per start pose) end without a collision, and "turns both ways" when more than
#: this share of episodes use both turn actions.
C6_THRESHOLD = 0.5

A, B, C, D = "method-a", "method-b", "method-c", "method-d"


@dataclass
class Claim:
    """One row of the summary: what was tested and how it came out."""

    key: str
    text: str
    statistic: str
    estimate: float = float("nan")
    ci: tuple[float, float] = (float("nan"), float("nan"))
    p_improvement: float = float("nan")
    seeds: str = "0"
    verdict: str = stats.INCONCLUSIVE
    rule: str = ""
    details: list[str] = field(default_factory=list)
    #: Which episodes the statistic is computed from (MEASURES' keys).
    measure: str = "one start"
    #: The test numbers (first, last) the statistic averages over; None: the whole run.
    window: tuple[int, int] | None = None


#: The measures a claim can rest on, as the summary table names them, and what they are.
MEASURES = {
    "probe": "the probe: greedy runs of each test's target network from every test start that "
    "can be survived without reversing (probe.csv), averaged per test",
    "one start": "the paper's measure: one greedy test run per test from a random start "
    "(evals.csv)",
    "final net": "greedy runs of the final target network from every test start that can be "
    "survived without reversing (`dqnrobot evaluate --track figure8`)",
    "course": "greedy runs of the final network from every start of the course",
    "steps": "the states visited by the trained network (test runs and evaluations)",
}


def fmt(v: float, digits: int = 1) -> str:
    """A number as the reports print it.

    Args:
        v: the number (None or not finite prints "n/a").
        digits: digits after the decimal point.

    Returns:
        ``v`` with thousands separators and ``digits`` decimals, without the sign of a negative
        zero.
    """
    if v is None or not np.isfinite(v):
        return "n/a"
    text = f"{v:,.{digits}f}"
    # -0.0 rounds to "-0": a sign that says nothing
    return text[1:] if text.startswith("-") and float(text[1:].replace(",", "")) == 0 else text


def fmt_ci(ci: tuple[float, float], digits: int = 1) -> str:
    """A confidence interval as the reports print it.

    Args:
        ci: (low, high); "n/a" unless both are finite.
        digits: digits after the decimal point of each bound.

    Returns:
        ``"[low, high]"``, each bound printed by :func:`fmt`.
    """
    lo, hi = ci
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "n/a"
    return f"[{fmt(lo, digits)}, {fmt(hi, digits)}]"


# --- windows over tests ------------------------------------------------------------------------


def _num_tests(runs: list[Run], methods: tuple[str, ...]) -> int:
    """The planned number of tests of the compared runs (the smallest, if they differ)."""
    ns = [int(r.config.get("num_tests", 0)) for r in runs if r.method in methods]
    return min(n for n in ns if n > 0) if any(n > 0 for n in ns) else 0


def _test_max_steps(runs: list[Run], methods: tuple[str, ...]) -> int:
    ns = [int(r.config.get("test_max_steps", 0)) for r in runs if r.method in methods]
    return min(n for n in ns if n > 0) if any(n > 0 for n in ns) else 0


def early_window(num_tests: int) -> tuple[int, int]:
    """Test numbers (first, last) of C3's early stage: the first min(20, 40 %) tests."""
    return 1, max(1, min(EARLY_TESTS, round(EARLY_SHARE * num_tests)))


def late_window(num_tests: int) -> tuple[int, int]:
    """Test numbers of C4's "after the middle stage": those after num_tests / 2."""
    return num_tests // 2 + 1, num_tests


def final_window(num_tests: int) -> tuple[int, int]:
    """Test numbers of C5's "after learning": the last fifth (at least one test)."""
    return max(1, num_tests - max(1, round(FINAL_SHARE * num_tests)) + 1), num_tests


def per_seed(
    evals: pd.DataFrame,
    method: str,
    column: str = "reward",
    window: tuple[int, int] | None = None,
    how: str = "mean",
) -> np.ndarray:
    """One value per seed of ``method``: ``how`` of ``column`` over the tests in ``window``.

    A run that has no test inside the window (unfinished) gives no value.
    """
    d = evals[evals["method"] == method]
    if window is not None:
        d = d[(d["test_number"] >= window[0]) & (d["test_number"] <= window[1])]
    if d.empty:
        return np.array([])
    return d.groupby("seed")[column].agg(how).astype(float).to_numpy()


def same_runs(
    evals: pd.DataFrame,
    probe: pd.DataFrame | None,
    x: str,
    y: str,
    window: tuple[int, int] | None,
) -> bool:
    """Whether the runs of ``x`` and of ``y`` are the same runs over the tests of ``window``:
    the same seeds on both sides, and each run of ``x`` repeating the ``y`` run of its seed row
    for row (:func:`.results.repeated_tests`) through the window's last test (the whole run with
    None). Read from the files, not from the methods' names.

    Args:
        evals: :func:`.results.load_evals` of the runs.
        probe: :func:`.results.load_probe` of the runs, or None.
        x: one method.
        y: the other.
        window: test numbers (first, last), or None for every test.
    """
    sx = set(evals.loc[evals["method"] == x, "seed"])
    sy = set(evals.loc[evals["method"] == y, "seed"])
    if not sx or sx != sy or x == y:
        return False
    shared = repeated_tests(evals, probe, x, y)
    for seed in sx:
        nx, ny = (
            int(evals.loc[(evals["method"] == m) & (evals["seed"] == seed), "test_number"].max())
            for m in (x, y)
        )
        if window is None and nx != ny:
            return False
        last = max(nx, ny) if window is None else min(window[1], max(nx, ny))
        if shared.get(int(seed), 0) < last:
            return False
    return True


# --- the claims --------------------------------------------------------------------------------


def _superiority(
    claim: Claim, x: np.ndarray, y: np.ndarray, margin: float, unit: str = ""
) -> Claim:
    c = stats.compare(x, y)
    claim.estimate, claim.ci, claim.p_improvement = c.estimate, c.ci, c.p_improvement
    claim.seeds = f"{c.n_x} vs {c.n_y}"
    claim.verdict = stats.superiority_verdict(c, margin)
    claim.rule = (
        f"supported if the 95 % CI of the difference lies above 0 and P(X > Y) >= "
        f"{stats.MIN_PROB_IMPROVEMENT}; not supported if the CI lies below the smallest "
        f"difference worth a claim ({fmt(margin, 2)}{unit}); otherwise inconclusive"
    )
    claim.details.append(f"means: X = {fmt(c.mean_x, 2)}, Y = {fmt(c.mean_y, 2)}{unit}")
    return claim


def claim_c1(evals: pd.DataFrame, runs: list[Run]) -> Claim:
    """C1: (b) learns better than (a): mean test reward over the whole run, (b) − (a)."""
    claim = Claim(
        "C1",
        "(b) learns better than (a): seeing its own body helps",
        "mean test reward over the whole run, (b) − (a)",
    )
    margin = REWARD_MARGIN_SHARE * FAR_REWARD * _test_max_steps(runs, (A, B))
    return _superiority(claim, per_seed(evals, B), per_seed(evals, A), margin)


def claim_c2(evals: pd.DataFrame, runs: list[Run]) -> Claim:
    """C2: (c) learns much better than (b): mean test reward over the whole run, (c) − (b)."""
    claim = Claim(
        "C2",
        "original DQN is unstable; (c) learns much better than (b)",
        "mean test reward over the whole run, (c) − (b)",
    )
    margin = REWARD_MARGIN_SHARE * FAR_REWARD * _test_max_steps(runs, (B, C))
    out = _superiority(claim, per_seed(evals, C), per_seed(evals, B), margin)
    # "Unstable": how much a run's reward swings from test to test, reported beside the verdict.
    sd_b, sd_c = per_seed(evals, B, how="std"), per_seed(evals, C, how="std")
    mean_sd_b = np.mean(sd_b) if len(sd_b) else np.nan
    mean_sd_c = np.mean(sd_c) if len(sd_c) else np.nan
    out.details.append(
        "instability (SD of a run's test rewards, mean over seeds): "
        f"(b) {fmt(mean_sd_b)}, (c) {fmt(mean_sd_c)}"
    )
    return out


def claim_c3(evals: pd.DataFrame, runs: list[Run]) -> Claim:
    """C3: (d) rises faster than (c) early: mean test reward over the early tests, (d) − (c)."""
    w = early_window(_num_tests(runs, (C, D)))
    claim = Claim(
        "C3",
        "(d) rises faster and higher than (c) before ~20 test runs",
        f"mean test reward over tests {w[0]}–{w[1]}, (d) − (c)",
        window=w,
    )
    margin = REWARD_MARGIN_SHARE * FAR_REWARD * _test_max_steps(runs, (C, D))
    return _superiority(claim, per_seed(evals, D, window=w), per_seed(evals, C, window=w), margin)


def claim_c4(evals: pd.DataFrame, runs: list[Run]) -> Claim:
    """C4: (d) ≈ (c) after the middle: equivalence test on the late mean test reward."""
    n = _num_tests(runs, (C, D))
    w = late_window(n)
    claim = Claim(
        "C4",
        "after the middle stage (d) performs about like (c)",
        f"mean test reward over tests {w[0]}–{w[1]}, (d) − (c), equivalence",
        window=w,
    )
    margin = REWARD_MARGIN_SHARE * FAR_REWARD * _test_max_steps(runs, (C, D))
    c = stats.compare(per_seed(evals, D, window=w), per_seed(evals, C, window=w))
    claim.estimate, claim.ci, claim.p_improvement = c.estimate, c.ci, c.p_improvement
    claim.seeds = f"{c.n_x} vs {c.n_y}"
    claim.verdict = stats.equivalence_verdict(c, margin)
    claim.rule = (
        f"supported if the whole 95 % CI of the difference lies within ±{fmt(margin, 0)} "
        f"({REWARD_MARGIN_SHARE:.0%} of the best possible test reward); not supported if it lies "
        "wholly outside; otherwise inconclusive"
    )
    claim.details.append(f"means: (d) = {fmt(c.mean_x, 2)}, (c) = {fmt(c.mean_y, 2)}")
    return claim


#: C5 prefers `dqnrobot evaluate <method> --track figure8`: every test start, final network.
TRAINING_COURSE = "figure8"


def final_net_values(ev: pd.DataFrame, column: str) -> np.ndarray:
    """Per seed, the mean of ``column`` over the greedy episodes of one method's final network
    on the 8 (its ``eval-figure8.csv``) from the test starts that need no reversing: C5's values.

    The starts that only reversing survives are the same wall for every method: apart.
    """
    ev = ev[~ev["start_index"].isin(reversal_starts(TRAINING_COURSE))]
    return ev.groupby("seed")[column].mean().to_numpy(dtype=float)


def _c5_source(
    results: Path, evals: pd.DataFrame, window: tuple[int, int]
) -> tuple[str, Callable[[str, str], np.ndarray], pd.DataFrame]:
    """(what the episodes are, per-seed values of a column, their per-step rows) for C5.

    The greedy evaluation of the final target network from all 24 test starts of the 8 (when
    every one of (a)–(d) has it) measures "after learning" with 24 episodes per seed; otherwise
    the training's last test runs (one random start each) stand in.
    """
    evs = {m: load_eval(results, m, TRAINING_COURSE) for m in (A, B, C, D)}
    if all(ev is not None and not ev.empty for ev in evs.values()):

        def from_eval(method: str, column: str) -> np.ndarray:
            return final_net_values(evs[method], column)

        steps = [
            t.assign(method=m)
            for m in (A, B, C, D)
            if (t := load_eval_trajectories(results, m, TRAINING_COURSE)) is not None
        ]
        rows = pd.concat(steps) if steps else pd.DataFrame()
        what = (
            "greedy episodes of the final network from the test starts "
            f"of the {TRAINING_COURSE} course that need no reversing"
        )
        return what, from_eval, rows

    def from_tests(method: str, column: str) -> np.ndarray:
        return per_seed(evals, method, column, window=window)

    if "reversal_reward" in evals.columns:
        return (
            f"the probe's episodes of the final tests ({window[0]}–{window[1]}), starts that "
            "need no reversing",
            from_tests,
            pd.DataFrame(),
        )
    return f"the final tests ({window[0]}–{window[1]})", from_tests, pd.DataFrame()


def _reversal_detail(
    claim: Claim, results: Path, scores: pd.DataFrame, window: tuple[int, int]
) -> None:
    """Add how the methods fare from the starts that only reversing survives (reported apart)."""
    rev = reversal_starts(TRAINING_COURSE)
    parts = []
    for m in (A, B, C, D):
        ev = load_eval(results, m, TRAINING_COURSE)
        if ev is not None and not ev.empty:
            e = ev[ev["start_index"].isin(rev)]
            if len(e):
                # per start: some of them are escaped often, others never (issue 28)
                share = e.groupby("start_index")["collided"].mean().reindex(rev)
                parts.append(f"{m} " + " | ".join(fmt(v, 2) for v in share.to_numpy()))
        elif "reversal_collided" in scores.columns:
            d = scores[(scores["method"] == m) & (scores["test_number"] >= window[0])]
            if len(d):
                parts.append(f"{m} {d['reversal_collided'].mean():.2f}")
    if parts:
        claim.details.append(
            f"collision share from the starts only reversing survives, reported apart, per start "
            f"({' | '.join(map(str, rev))}): {'; '.join(parts)}"
        )


def claim_c5(evals: pd.DataFrame, runs: list[Run], traj: pd.DataFrame, results: Path) -> Claim:
    """C5: after learning (a)/(b) collide soon, (c)/(d) keep away from the walls."""
    n = _num_tests(runs, (A, B, C, D))
    w = final_window(n)
    steps_cap = _test_max_steps(runs, (A, B, C, D))
    what, values, rows = _c5_source(results, evals, w)
    claim = Claim(
        "C5",
        "after learning (a)/(b) hit the wall soon; (c)/(d) keep away from the walls",
        f"share of {what} ending in a collision, (a)+(b) − (c)+(d)",
        measure=(
            "final net"
            if what.startswith("greedy")
            else "probe"
            if "reversal_reward" in evals.columns
            else "one start"
        ),
    )

    def pooled(methods: tuple[str, ...], column: str) -> np.ndarray:
        return np.concatenate([values(m, column) for m in methods])

    share = _superiority(
        claim, pooled((A, B), "collided"), pooled((C, D), "collided"), SHARE_MARGIN
    )
    steps_c = stats.compare(pooled((C, D), "steps"), pooled((A, B), "steps"))
    steps_v = stats.superiority_verdict(steps_c, SHARE_MARGIN * steps_cap)
    share.details.append(
        f"steps survived, (c)+(d) − (a)+(b): {fmt(steps_c.estimate)} "
        f"(95 % CI {fmt_ci(steps_c.ci)}, P = {fmt(steps_c.p_improvement, 2)}, margin "
        f"{fmt(SHARE_MARGIN * steps_cap, 0)} steps) -> {steps_v}"
    )
    if rows.empty and not traj.empty:
        tt = traj.merge(
            evals[["method", "seed", "test", "test_number"]], on=["method", "seed", "test"]
        )
        rows = tt[(tt["test_number"] >= w[0]) & (tt["test_number"] <= w[1])]
    if not rows.empty:
        # Keeping away from the walls, seen by the sensors: the mean minimum reading.
        for group in ((A, B), (C, D)):
            g = rows[rows["method"].isin(group)]
            share.details.append(
                f"mean minimum sensor reading, {' + '.join(group)}: "
                f"{fmt(g['min_sensor'].mean() if len(g) else np.nan, 3)} m"
            )
    _reversal_detail(share, results, evals, w)
    share.verdict = stats.combine([share.verdict, steps_v])
    share.rule += (
        "; and the same rule for steps survived ((c)+(d) − (a)+(b)); both must hold; "
        f"inconclusive if any of the four methods has fewer than {stats.MIN_SEEDS} seeds"
    )
    few = [m for m in (A, B, C, D) if len(values(m, "steps")) < stats.MIN_SEEDS]
    if few:
        # Pooling (a)+(b) must not hide that one of them was run with a single seed.
        share.verdict = stats.INCONCLUSIVE
        share.details.append(f"fewer than {stats.MIN_SEEDS} seeds in: {', '.join(few)}")
    return share


def claim_c6(results: Path, runs: list[Run], method: str = ANALYSED_METHOD) -> Claim:
    """C6: the (d) net avoids walls and turns both ways on the unseen concave course.

    ``method`` applies the same statistic and rule to another method's final nets (the studies'
    Experiment 2 in every cell, issue 28); the claim itself is about (d).
    """
    label = "(d)" if method == ANALYSED_METHOD else method
    claim = Claim(
        "C6",
        f"the {label} net avoids walls and turns left and right on the unseen {TEST_COURSE} course",
        f"share of episodes on {TEST_COURSE} without a collision (one per start pose), "
        "mean over seeds",
        measure="course",
    )
    ev = load_eval(results, method, TEST_COURSE)
    claim.rule = (
        f"supported if the 95 % CI of the mean collision-free share lies above {C6_THRESHOLD} and "
        f"that of the share of episodes using both turn actions too; not supported if either lies "
        "below; otherwise inconclusive"
    )
    if ev is None or ev.empty:
        claim.details.append(
            f"no {method}/eval-{TEST_COURSE}.csv: run "
            f"`dqnrobot evaluate {method} --track {TEST_COURSE}`"
        )
        return claim
    ev = ev.assign(free=~ev["collided"], both=(ev["left_turns"] > 0) & (ev["right_turns"] > 0))
    free = ev.groupby("seed")["free"].mean().to_numpy(dtype=float)
    both = ev.groupby("seed")["both"].mean().to_numpy(dtype=float)
    claim.estimate = float(free.mean())
    claim.ci = stats.bootstrap_mean_ci(free)
    claim.p_improvement = float(np.mean(free > C6_THRESHOLD))
    claim.seeds = str(len(free))
    v_free = stats.threshold_verdict(free, C6_THRESHOLD)
    v_both = stats.threshold_verdict(both, C6_THRESHOLD)
    claim.verdict = stats.combine([v_free, v_both])
    claim.details += [
        f"collision-free share per seed: {', '.join(fmt(v, 2) for v in free)} -> {v_free}",
        f"share of episodes using both turn actions: mean {fmt(both.mean(), 2)} (95 % CI "
        f"{fmt_ci(stats.bootstrap_mean_ci(both), 2)}) -> {v_both}",
        f"left turns per episode {fmt(ev['left_turns'].mean())}, right turns "
        f"{fmt(ev['right_turns'].mean())}; share of steps far from the wall "
        f"{fmt(ev['far_share'].mean(), 2)}; {len(ev)} episodes",
        "the P column holds the share of seeds above the threshold",
    ]
    return claim


def _c7_rows(results: Path, runs: list[Run], evals: pd.DataFrame) -> pd.DataFrame:
    """The analysed method's trained-network steps: final-window test runs + Experiment 2."""
    d_runs = [r for r in runs if r.method == ANALYSED_METHOD]
    parts = []
    traj = load_trajectories(d_runs)
    if not traj.empty:
        w = final_window(_num_tests(runs, (ANALYSED_METHOD,)))
        tt = traj.merge(
            evals[["method", "seed", "test", "test_number"]], on=["method", "seed", "test"]
        )
        parts.append(tt[(tt["test_number"] >= w[0]) & (tt["test_number"] <= w[1])])
    tracks = {r.config.get("track", "figure8") for r in d_runs} | {TEST_COURSE}
    for track in sorted(tracks):
        df = load_eval_trajectories(results, ANALYSED_METHOD, track)
        if df is not None:
            parts.append(df)
    cols = ["seed", "collided", "min_sensor", "action", *Q_COLUMNS]
    parts = [p[cols] for p in parts if not p.empty]
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=cols)


def claim_c7(results: Path, runs: list[Run], evals: pd.DataFrame) -> Claim:
    """C7: Q is low near/facing a wall and high far from it; the action into the wall is low."""
    claim = Claim(
        "C7",
        "Q(s, a) is low near a wall and high far from it; the action into the wall is very low",
        "Spearman correlation of V(s) = max_a Q(s, a) with the minimum sensor reading, per seed",
        measure="steps",
    )
    claim.rule = (
        "supported if the 95 % CI of the mean per-seed correlation lies above 0 and that of "
        "Q(taken action just before a collision) − Q(taken action elsewhere) lies below 0; not "
        "supported if either lies on the wrong side of 0; the second part is left out when fewer "
        f"than {stats.MIN_SEEDS} seeds collide at all"
    )
    rows = _c7_rows(results, runs, evals)
    if rows.empty:
        claim.details.append(f"no trajectories of {ANALYSED_METHOD}")
        return claim
    q = rows[list(Q_COLUMNS)].to_numpy(dtype=float)
    rows = rows.assign(v=q.max(axis=1), q_taken=q[np.arange(len(q)), rows["action"].astype(int)])
    rho = np.array([stats.spearman(g["v"], g["min_sensor"]) for _, g in rows.groupby("seed")])
    rho = rho[np.isfinite(rho)]
    claim.estimate = float(rho.mean()) if len(rho) else float("nan")
    claim.ci = stats.bootstrap_mean_ci(rho)
    claim.p_improvement = float(np.mean(rho > 0)) if len(rho) else float("nan")
    claim.seeds = str(len(rho))
    verdicts = [stats.threshold_verdict(rho, 0.0)]
    claim.details.append(
        f"Spearman rho per seed: {', '.join(fmt(r, 2) for r in rho)} -> {verdicts[0]} "
        "(the P column holds the share of seeds with rho > 0)"
    )
    gaps = []
    for _, g in rows.groupby("seed"):
        hit = g["collided"].to_numpy(dtype=bool)
        if hit.any() and (~hit).any():
            gaps.append(g["q_taken"][hit].mean() - g["q_taken"][~hit].mean())
    gaps_a = np.asarray(gaps, dtype=float)
    if len(gaps_a) >= stats.MIN_SEEDS:
        # Below 0 is the claim: flip the sign so that threshold_verdict's "above" reads "lower".
        v_gap = stats.threshold_verdict(-gaps_a, 0.0)
        verdicts.append(v_gap)
        claim.details.append(
            f"Q of the action taken just before a collision minus Q of the actions taken "
            f"elsewhere: mean {fmt(gaps_a.mean(), 2)} (95 % CI "
            f"{fmt_ci(stats.bootstrap_mean_ci(gaps_a), 2)}, {len(gaps_a)} seeds) -> {v_gap}"
        )
    else:
        claim.details.append(
            f"only {len(gaps_a)} seed(s) collide in these steps: the Q-before-collision part is "
            "left out"
        )
    claim.verdict = stats.combine(verdicts)
    claim.details.append(f"{len(rows)} steps of the trained {ANALYSED_METHOD} network")
    return claim


def paper_probe(runs: list[Run]) -> pd.DataFrame | None:
    """The probe rows of the runs of (a)–(d) when every one of them has a probe.csv, else None."""
    paper_runs = [r for r in runs if r.method in (A, B, C, D)]
    if paper_runs and all(r.file("probe.csv").is_file() for r in paper_runs):
        return load_probe(paper_runs)
    return None


def scores_per_test(runs: list[Run], evals: pd.DataFrame) -> tuple[pd.DataFrame, str]:
    """(per-test scores, measure): the probe's where every run of (a)–(d) has one (low noise),
    else the paper's one test run per test."""
    probe = paper_probe(runs)
    if probe is not None:
        return probe_scores(probe), "probe"
    return evals, "one start"


def reversal_reward_detail(probe: pd.DataFrame, window: tuple[int, int] | None) -> str | None:
    """The probe's mean reward from each start only reversing survives, per method, over a
    claim's tests: apart, and each start apart, since some are escaped often and others never."""
    d = probe[probe["needs_reversal"]]
    if window is not None:
        d = d[(d["test_number"] >= window[0]) & (d["test_number"] <= window[1])]
    if d.empty:
        return None
    table = d.groupby(["method", "start_index"])["reward"].mean().unstack()
    tests = "every test" if window is None else f"tests {window[0]}–{window[1]}"
    return (
        f"mean reward from the starts only reversing survives, reported apart, {tests}, per "
        f"start ({' | '.join(map(str, table.columns))}): "
        + "; ".join(
            f"{m} " + " | ".join(fmt(v) for v in row.to_numpy()) for m, row in table.iterrows()
        )
    )


def evaluate_claims(results: Path, finished: bool = False) -> list[Claim]:
    """Every claim of SPEC §3 tested on the runs under ``results`` (only the finished ones with
    ``finished``).

    C1–C5 rest on the probe where every run has one, and C1–C4 then also report the paper's own
    one-start measure beside it; C6 and C7 have their own episodes (``MEASURES``).
    """
    results = Path(results)
    runs = require_runs(results, finished)
    evals = load_evals(runs)
    traj = load_trajectories(runs)
    probe = paper_probe(runs)
    scores, measure = (probe_scores(probe), "probe") if probe is not None else (evals, "one start")

    def on_tests(make: Callable[[pd.DataFrame, list[Run]], Claim]) -> Callable[[], Claim]:
        def claim() -> Claim:
            c = make(scores, runs)
            c.measure = measure
            x, y = methods_needed(c.key)
            same = same_runs(evals, probe, x, y, c.window)
            if probe is not None:
                rev = reversal_reward_detail(probe, c.window)
                if rev is not None:
                    c.details.append(rev)
                paper = make(evals, runs)
                c.details.append(
                    f"the paper's measure (one test run per test from a random start): "
                    f"{fmt(paper.estimate)} (95 % CI {fmt_ci(paper.ci)}, P = "
                    f"{fmt(paper.p_improvement, 2)}) -> "
                    + (stats.SAME_RUNS if same else paper.verdict)
                )
            if same:
                c.verdict = stats.SAME_RUNS
                c.details.insert(
                    0,
                    f"every {x} run repeats the {y} run of its seed row for row over these tests "
                    "(evals.csv and the probe, the clock aside): the comparison is of runs with "
                    "themselves, an identity, so it has no verdict",
                )
            return c

        return claim

    makers: list[Callable[[], Claim]] = [
        on_tests(claim_c1),
        on_tests(claim_c2),
        on_tests(claim_c3),
        on_tests(claim_c4),
        lambda: claim_c5(scores, runs, traj, results),
        lambda: claim_c6(results, runs),
        lambda: claim_c7(results, runs, evals),
    ]
    present = set(methods_of(runs))
    claims = [make() for make in makers]
    for claim in claims[2:5]:
        if claim.seeds.startswith("0 ") or claim.seeds.endswith(" 0"):
            # A window of planned test numbers that some method's runs have not reached yet.
            claim.details.insert(
                0,
                "a compared method has no run with tests in this window "
                "(unfinished runs, or fewer tests than planned)",
            )
    for claim in claims:
        needed = [m for m in (A, B, C, D) if m in methods_needed(claim.key) and m not in present]
        if needed:
            claim.details.insert(0, f"no runs of {', '.join(needed)}")
    return claims


def methods_needed(key: str) -> tuple[str, ...]:
    """The methods a claim compares (or, for C6 and C7, tests).

    Args:
        key: the claim's key, "C1" to "C7".

    Returns:
        The methods whose runs the claim needs.
    """
    return {
        "C1": (A, B),
        "C2": (B, C),
        "C3": (C, D),
        "C4": (C, D),
        "C5": (A, B, C, D),
        "C6": (D,),
        "C7": (D,),
    }[key]
