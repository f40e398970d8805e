"""Beyond the paper (issue 28, item 2): REPORT.md's section on method-f (Profit Sharing only
early) and method-g (reuse judged on the probe), on synthetic runs whose answers are known."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from synthetic import NUM_TESTS, with_probe, write_run

from dqnrobot import layout
from dqnrobot.analysis import stats
from dqnrobot.analysis.beyond import methods_section
from dqnrobot.analysis.claims import fmt, fmt_ci
from dqnrobot.analysis.report import render_report
from dqnrobot.analysis.results import analysed_runs

HEADING = (
    "## Beyond the paper: Profit Sharing only early (method-f) and reuse judged on the probe "
    "(method-g)"
)
#: The probe's score per test of each method (mean over the starts that need no reversing):
#: early = tests 1–4, late = tests 6–10 with NUM_TESTS = 10; the reward margin is 30.
LEVELS = {
    "method-b": lambda t: 150.0,
    "method-c": lambda t: 100.0 if t <= 4 else 200.0,
    "method-d": lambda t: 250.0 if t <= 4 else 150.0,
    "method-f": lambda t: 255.0 if t <= 4 else 200.0,
    "method-g": lambda t: 210.0,
}
#: Added at the starts only reversing survives, which every test draws (start 9): the one-start
#: measure sees it, the probe's score leaves it out.
ONE_START_BONUS = {"method-f": 200.0}
DRAW = 9
REVERSAL = (9, 13, 17, 21)
#: Best-target reuses per seed: (c) locks on, (g) hardly fires.
REUSES = {"method-c": lambda s: 5 + s, "method-g": lambda s: 1 if s < 2 else 0}


def jitter(method: str, seed: int) -> float:
    """A per-run offset with mean 0 over seeds 0–4, different for each method."""
    k = sorted(LEVELS).index(method)
    return 3.0 * ((seed + k) % 5 - 2)


def add_run(root: Path, method: str, seed: int, done: bool = True) -> Path:
    level, bonus, j = LEVELS[method], ONE_START_BONUS.get(method, 0.0), jitter(method, seed)
    run = write_run(root, method, seed, [0.0] * NUM_TESTS, trajectories=False, done=done)
    with_probe(run, lambda t, i: level(t) + j + (bonus if i in REVERSAL else 0.0), draw=DRAW)
    if method in REUSES:
        ev = pd.read_csv(run / layout.EVALS_CSV)
        ev["reuse_fired"] = [int(t <= REUSES[method](seed)) for t in ev["test"]]
        ev.to_csv(run / layout.EVALS_CSV, index=False)
    return run


def build(root: Path, seeds: dict[str, range]) -> Path:
    for method, ss in seeds.items():
        for s in ss:
            add_run(root, method, s)
    return root


def per_seed(method: str, tests: range, seeds: range, one_start: bool = False) -> np.ndarray:
    """The known per-seed mean over ``tests``, on the probe or the one-start measure."""
    bonus = ONE_START_BONUS.get(method, 0.0) if one_start else 0.0
    return np.array(
        [np.mean([LEVELS[method](t) for t in tests]) + jitter(method, s) + bonus for s in seeds]
    )


def rows(lines: list[str]) -> dict[str, list[str]]:
    """The hypothesis rows of the section: {hypothesis: its cells}."""
    out = {}
    for ln in lines:
        if ln.startswith("| (") and " − " in ln:
            cells = [c.strip() for c in ln.strip("|").split("|")]
            out[cells[0]] = cells
    return out


EARLY, LATE, ALL = range(1, 5), range(6, 11), range(1, 11)
FIVE = range(5)


def _expect(
    cells: list[str], x: np.ndarray, y: np.ndarray, verdict: str, paper: tuple[np.ndarray, ...]
) -> None:
    """The row's estimate, CI, P, means and verdict are those of X − Y; the paper's column those
    of ``paper`` (its X and Y, and its verdict)."""
    assert cells[4] == fmt(x.mean() - y.mean())
    assert cells[5] == fmt_ci(stats.bootstrap_diff_ci(x, y))
    assert cells[6] == fmt(stats.prob_improvement(x, y), 2)
    assert cells[7] == f"{fmt(x.mean())}; {fmt(y.mean())}"
    assert cells[9] == f"**{verdict}**"
    px, py, pv = paper
    ci = fmt_ci(stats.bootstrap_diff_ci(px, py))
    assert cells[10] == (
        f"{fmt(px.mean() - py.mean())}, CI {ci}, P = {fmt(stats.prob_improvement(px, py), 2)} "
        f"-> {pv}"
    )


def test_method_f_against_d_and_c_early_and_late(tmp_path: Path) -> None:
    root = build(tmp_path, {m: FIVE for m in ("method-c", "method-d", "method-f")})
    lines = methods_section(analysed_runs(root))
    assert lines[0] == HEADING
    text = "\n".join(lines)
    assert "Profit Sharing is on up to test 20 of 10" in text
    assert "early (C3's tests 1–4)" in text and "late (C4's tests 6–10)" in text
    assert "Margin 30." in text and "No run of method-g is analysed." in text
    r = rows(lines)
    assert list(r) == [
        "(f) keeps (d)'s early gain: (f) ≈ (d)",
        "(f) rises faster than (c), as (d) does (C3)",
        "(f) loses (d)'s late cost: (f) > (d)",
        "(f) performs about like (c) late (C4)",
        "(f) does better than (c) late",
    ]
    f, d, c = "method-f", "method-d", "method-c"

    def both(method: str, tests: range) -> tuple[np.ndarray, np.ndarray]:
        return per_seed(method, tests, FIVE), per_seed(method, tests, FIVE, one_start=True)

    (fe, fe1), (de, de1), (ce, ce1) = both(f, EARLY), both(d, EARLY), both(c, EARLY)
    (fl, fl1), (dl, dl1), (cl, cl1) = both(f, LATE), both(d, LATE), both(c, LATE)
    # Early: 5 apart from (d) on the probe (within ±30), 205 on the one-start measure
    row = r["(f) keeps (d)'s early gain: (f) ≈ (d)"]
    assert row[1:4] == ["1–4", "(f) − (d)", "equivalence (C4's)"]
    assert row[4] == "5.0"
    assert row[8] == "5 (0, 1, 2, 3, 4) vs 5 (0, 1, 2, 3, 4)"
    _expect(row, fe, de, stats.SUPPORTED, (fe1, de1, stats.NOT_SUPPORTED))
    row = r["(f) rises faster than (c), as (d) does (C3)"]
    assert row[3] == "superiority (C1–C3's)" and row[4] == "155.0"
    _expect(row, fe, ce, stats.SUPPORTED, (fe1, ce1, stats.SUPPORTED))
    # Late: 50 above (d); equal to (c) on the probe, 200 above it on the one-start measure
    row = r["(f) loses (d)'s late cost: (f) > (d)"]
    assert row[1] == "6–10" and row[4] == "50.0"
    _expect(row, fl, dl, stats.SUPPORTED, (fl1, dl1, stats.SUPPORTED))
    row = r["(f) performs about like (c) late (C4)"]
    assert row[4] == "0.0"
    _expect(row, fl, cl, stats.SUPPORTED, (fl1, cl1, stats.NOT_SUPPORTED))
    row = r["(f) does better than (c) late"]
    _expect(row, fl, cl, stats.NOT_SUPPORTED, (fl1, cl1, stats.SUPPORTED))


def test_method_g_against_c_and_b_and_the_reuses(tmp_path: Path) -> None:
    root = build(tmp_path, {m: FIVE for m in ("method-b", "method-c", "method-g")})
    lines = methods_section(analysed_runs(root))
    text = "\n".join(lines)
    assert "No run of method-f is analysed." in text
    assert "### (g) (c), reuse judged on the probe" in text
    r = rows(lines)
    assert list(r) == ["(g) learns better than (c)", "(g) learns better than (b) (C2 for (g))"]
    g, c, b = (per_seed(m, ALL, FIVE) for m in ("method-g", "method-c", "method-b"))
    g1, c1, b1 = (per_seed(m, ALL, FIVE, True) for m in ("method-g", "method-c", "method-b"))
    row = r["(g) learns better than (c)"]
    assert row[1:3] == ["1–10 (all)", "(g) − (c)"] and row[4] == "50.0"  # 210 − 160
    _expect(row, g, c, stats.SUPPORTED, (g1, c1, stats.SUPPORTED))
    row = r["(g) learns better than (b) (C2 for (g))"]
    assert row[4] == "60.0"
    _expect(row, g, b, stats.SUPPORTED, (g1, b1, stats.SUPPORTED))
    # Reuses per run: (c) 5, 6, 7, 8, 9; (g) 1, 1, 0, 0, 0
    rc, rg = np.array([5.0, 6, 7, 8, 9]), np.array([1.0, 1, 0, 0, 0])
    assert (
        f"| (c) best-target reuse | 7.0 {fmt_ci(stats.bootstrap_mean_ci(rc))} | "
        "0: 5, 1: 6, 2: 7, 3: 8, 4: 9 | 5 (0, 1, 2, 3, 4) |"
    ) in lines
    assert (
        f"| (g) (c), reuse judged on the probe | 0.4 {fmt_ci(stats.bootstrap_mean_ci(rg))} | "
        "0: 1, 1: 1, 2: 0, 3: 0, 4: 0 | 5 (0, 1, 2, 3, 4) |"
    ) in lines
    reuse = next(ln for ln in lines if ln.startswith("(g) reuses less often than (c)"))
    assert reuse.startswith(
        f"(g) reuses less often than (c), (c) − (g) reuses per run: 6.6 (95 % CI "
        f"{fmt_ci(stats.bootstrap_diff_ci(rc, rg))}, P = 1.00, seeds 5 (0, 1, 2, 3, 4) vs 5 "
        "(0, 1, 2, 3, 4); superiority, margin 1 reuses = 10% of the 10 tests"
    )
    assert reuse.endswith("-> **supported**. Tests per run: 10.")


def test_too_few_seeds_of_f_and_g_are_inconclusive(tmp_path: Path) -> None:
    # Two seeds of (f) and (g): every verdict falls to the minimum-seeds rule
    seeds = {m: FIVE for m in ("method-b", "method-c", "method-d")}
    root = build(tmp_path, {**seeds, "method-f": range(2), "method-g": range(2)})
    lines = methods_section(analysed_runs(root))
    r = rows(lines)
    assert len(r) == 7
    for cells in r.values():
        assert cells[9] == f"**{stats.INCONCLUSIVE}**"
        assert cells[10].endswith(f"-> {stats.INCONCLUSIVE}")
        assert cells[8] == "2 (0, 1) vs 5 (0, 1, 2, 3, 4)"
    # the estimate is still the difference of the seeds there are
    fe = per_seed("method-f", EARLY, range(2))
    de = per_seed("method-d", EARLY, FIVE)
    assert r["(f) keeps (d)'s early gain: (f) ≈ (d)"][4] == fmt(fe.mean() - de.mean())
    reuse = next(ln for ln in lines if ln.startswith("(g) reuses less often than (c)"))
    assert reuse.endswith(f"-> **{stats.INCONCLUSIVE}**. Tests per run: 10.")


def test_without_finished_f_and_g_runs_the_section_is_one_line_and_placed(
    tmp_path: Path,
) -> None:
    root = build(tmp_path, {m: range(3) for m in ("method-b", "method-c", "method-d")})
    # Runs of (f) and (g) still training beside finished ones do not count
    add_run(root, "method-f", 0, done=False)
    add_run(root, "method-g", 0, done=False)
    text = render_report(root)
    assert text == render_report(root)
    head, _, rest = text.partition(f"\n{HEADING}\n")
    assert "## Beyond the paper: (d)'s late drops" in head
    section, _, tail = rest.partition("\n## ")
    assert section.strip() == (
        "No run of method-f or method-g is analysed (the report counts the finished runs): "
        "nothing to compare yet."
    )
    assert tail.startswith("Figures\n")


def test_the_section_sits_before_the_figures_when_f_and_g_are_there(tmp_path: Path) -> None:
    root = build(tmp_path, {m: range(3) for m in ("method-c", "method-d", "method-f")})
    text = render_report(root)
    drops = text.index("## Beyond the paper: (d)'s late drops")
    assert drops < text.index(HEADING) < text.index("### (f) (d), Profit Sharing only early")
    assert text.index("### (f) (d), Profit Sharing only early") < text.index("## Figures")


def test_without_a_probe_everywhere_the_one_start_measure_is_used(tmp_path: Path) -> None:
    root = build(tmp_path, {m: FIVE for m in ("method-c", "method-d", "method-f")})
    (root / "method-c" / "seed-0" / layout.PROBE_CSV).unlink()
    lines = methods_section(analysed_runs(root))
    assert "not every run has a probe.csv" in "\n".join(lines)
    row = rows(lines)["(f) keeps (d)'s early gain: (f) ≈ (d)"]
    x = per_seed("method-f", EARLY, FIVE, one_start=True)
    y = per_seed("method-d", EARLY, FIVE, one_start=True)
    assert row[4] == fmt(x.mean() - y.mean()) == "205.0"
    assert row[9] == f"**{stats.NOT_SUPPORTED}**"
    assert row[10] == "(the measure itself)"


def test_the_published_f_runs_repeat_d_until_profit_sharing_switches_off() -> None:
    # (f) is (d) with Profit Sharing off after test 20: the same seed gives the same first 20
    # tests, so the report must say its early (f) - (d) rows are one measurement, not two
    from dqnrobot.analysis.results import load_evals, repeated_tests

    runs = analysed_runs(Path(__file__).parents[1] / "results/paper")
    f_seeds = sorted(r.seed for r in runs if r.method == "method-f")
    evals = load_evals(runs)
    assert f_seeds and repeated_tests(evals, None, "method-f", "method-d") == dict.fromkeys(
        f_seeds, 20
    )
    assert repeated_tests(evals, None, "method-f", "method-e") == {}  # no (e) runs published


def test_the_published_g_runs_repeat_b_while_their_reuse_never_fires() -> None:
    # (g) is (c) judging reuse on the probe, and (c) is (b) until a reuse fires: a (g) run whose
    # reuse never fired is its seed's (b) run, row for row, and the report must say so
    from dqnrobot.analysis.results import load_evals, repeated_tests

    runs = analysed_runs(Path(__file__).parents[1] / "results/paper")
    never_fired = sorted(
        r.seed
        for r in runs
        if r.method == "method-g" and pd.read_csv(r.path / "evals.csv")["reuse_fired"].sum() == 0
    )
    shared = repeated_tests(load_evals(runs), None, "method-g", "method-b")
    assert never_fired and all(shared[k] == 50 for k in never_fired), shared
