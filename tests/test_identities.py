"""A comparison of runs with themselves gets no verdict (issue 37, item 1): the reports find,
from the files (the rows agree, the clock aside), where one method's runs repeat another's, and
mark the comparison "n/a: the same runs over these tests" with the reason."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
from synthetic import NUM_TESTS, TEST_MAX_STEPS, build_good, with_probe

from dqnrobot.analysis import stats
from dqnrobot.analysis.beyond import lowest_probe_ratios, methods_section
from dqnrobot.analysis.claims import evaluate_claims, same_runs
from dqnrobot.analysis.results import analysed_runs, load_evals, repeated_tests
from dqnrobot.config import load_config

SEEDS = 3


def _copy_as(root: Path, source: str, method: str, seed: int, change_from: int | None) -> Path:
    """The ``source`` run of ``seed`` again as a run of ``method``, its clock moved, and from test
    ``change_from`` on (None: never) a reward changed: the same run up to that test."""
    src, dst = root / source / f"seed-{seed}", root / method / f"seed-{seed}"
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    meta = json.loads((dst / "config.json").read_text())
    cfg = load_config(method).to_dict()
    cfg.update(num_tests=NUM_TESTS, test_max_steps=TEST_MAX_STEPS)
    meta.update(method=method, config=cfg)
    (dst / "config.json").write_text(json.dumps(meta))
    ev = pd.read_csv(dst / "evals.csv")
    ev["wall_time"] += 1000.0  # another run's clock: not a difference
    if change_from is not None:
        ev.loc[ev["test"] >= change_from, "reward"] += 7.0
    ev.to_csv(dst / "evals.csv", index=False)
    return dst


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """(a)–(d) whose claims hold; (g) = (b) for every test; (f) = (d) for tests 1–5 only."""
    build_good(tmp_path, seeds=SEEDS)
    for s in range(SEEDS):
        _copy_as(tmp_path, "method-b", "method-g", s, None)
        _copy_as(tmp_path, "method-d", "method-f", s, 6)
    return tmp_path


def test_repeated_tests_counts_the_rows_that_agree(tree: Path) -> None:
    evals = load_evals(analysed_runs(tree))
    assert repeated_tests(evals, None, "method-g", "method-b") == dict.fromkeys(range(SEEDS), 10)
    assert repeated_tests(evals, None, "method-f", "method-d") == dict.fromkeys(range(SEEDS), 5)
    assert repeated_tests(evals, None, "method-c", "method-b") == dict.fromkeys(range(SEEDS), 0)
    assert same_runs(evals, None, "method-g", "method-b", None)
    assert same_runs(evals, None, "method-f", "method-d", (1, 4))  # C3's window of 10 tests
    assert same_runs(evals, None, "method-f", "method-d", (1, 5))
    assert not same_runs(evals, None, "method-f", "method-d", (1, 6))
    assert not same_runs(evals, None, "method-f", "method-d", None)
    assert not same_runs(evals, None, "method-g", "method-g", None)  # a method is not a pair


def test_the_probe_counts_too(tree: Path) -> None:
    """Rows of evals.csv that agree while the probe's differ are not the same run."""
    for s in range(SEEDS):
        with_probe(tree / "method-b" / f"seed-{s}", lambda t, i: 100.0 + i, draw=5)
        with_probe(
            tree / "method-g" / f"seed-{s}", lambda t, i: 100.0 + i + (t >= 8 and i == 0), draw=5
        )
    runs = [r for r in analysed_runs(tree) if r.method in ("method-b", "method-g")]
    evals = load_evals(runs)
    # load_probe's rows without its needs_reversal column (which drives the world: slow)
    probe = pd.concat(
        pd.read_csv(r.path / "probe.csv").assign(method=r.method, seed=r.seed) for r in runs
    ).assign(test_number=lambda d: d["test"])
    assert repeated_tests(evals, None, "method-g", "method-b") == dict.fromkeys(range(SEEDS), 10)
    assert repeated_tests(evals, probe, "method-g", "method-b") == dict.fromkeys(range(SEEDS), 7)
    # the ratio the probe-judged rule looks at: 105 / 105 at every test, never below 1
    scores = evals.assign(reward=105.0)
    assert lowest_probe_ratios(scores, "method-g") == dict.fromkeys(range(SEEDS), (1.0, 2))


def _rows(lines: list[str]) -> dict[str, list[str]]:
    out = {}
    for line in lines:
        cells = [c.strip() for c in line.strip("|").split("|")]
        if line.startswith("| (") and len(cells) == 11:
            out[cells[0]] = cells
    return out


def test_the_beyond_section_marks_the_identities(tree: Path) -> None:
    lines = methods_section(analysed_runs(tree))
    rows = _rows(lines)
    same = f"**{stats.SAME_RUNS}**"
    # (f) = (d) over tests 1-5 covers C3's window 1-4: both early rows are identities
    assert rows["(f) keeps (d)'s early gain: (f) ≈ (d)"][9] == same
    assert rows["(f) rises faster than (c), as (d) does (C3)"][9] == (
        "**n/a: the same runs as (d) − (c) over these tests, C3**"
    )
    assert rows["(f) loses (d)'s late cost: (f) > (d)"][9].strip("*") in (
        stats.SUPPORTED,
        stats.NOT_SUPPORTED,
        stats.INCONCLUSIVE,
    )
    assert rows["(g) learns better than (b) (C2 for (g))"][9] == same
    assert rows["(g) learns better than (c)"][9] == (
        "**n/a: the same runs as (b) − (c) over these tests, C2 with its sign turned**"
    )
    text = "\n".join(lines)
    assert "only in `ps_until_test` (20 against 0)" in text
    assert "best-target reuse never fired in a (g) run" in text
    assert "(g)'s 0 reuses are (b)'s by construction" in text
    # without probe files the section rests on the one-start measure itself
    assert rows["(g) learns better than (b) (C2 for (g))"][10] == "(the measure itself)"


def test_a_claim_over_the_same_runs_has_no_verdict(tree: Path) -> None:
    for s in range(SEEDS):
        _copy_as(tree, "method-b", "method-c", s, None)
    claims = {c.key: c for c in evaluate_claims(tree)}
    assert claims["C2"].verdict == stats.SAME_RUNS
    assert claims["C2"].estimate == 0.0
    assert "every method-b run repeats the method-c run" in claims["C2"].details[0]
    assert claims["C1"].verdict == stats.SUPPORTED  # (a) and (b) are other runs
