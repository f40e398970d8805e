"""REPORT.md from synthetic results whose right verdicts are known (tests/synthetic.py)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from synthetic import (
    NUM_TESTS,
    build_bad,
    build_good,
    build_noisy,
    write_eval,
    write_run,
)

from dqnrobot.analysis import stats
from dqnrobot.analysis.claims import evaluate_claims
from dqnrobot.analysis.report import write_report
from dqnrobot.errors import DqnRobotError


def verdicts(report: str) -> dict[str, str]:
    """claim -> verdict from the summary table of REPORT.md."""
    found = dict(re.findall(r"^\| (C\d) \|.*\| \*\*([a-z ]+)\*\* \|$", report, re.M))
    assert sorted(found) == [f"C{i}" for i in range(1, 8)], found
    return found


def test_clear_wins_are_supported(tmp_path: Path) -> None:
    path = write_report(build_good(tmp_path))
    assert path == tmp_path / "REPORT.md"
    text = path.read_text()
    assert verdicts(text) == {f"C{i}": stats.SUPPORTED for i in range(1, 8)}
    claims = {c.key: c for c in evaluate_claims(tmp_path)}
    # C1: (b) - (a) over the whole run is 100 - 20 = 80 exactly (the +-3 wobble cancels per seed).
    assert claims["C1"].estimate == pytest.approx(80.0, abs=1.0)
    assert claims["C1"].p_improvement == 1.0
    assert claims["C1"].seeds == "5 vs 5"
    # C3 on tests 1-4: (d) 252.5 vs (c) 125 on average.
    assert claims["C3"].statistic.startswith("mean test reward over tests 1–4")
    assert claims["C3"].estimate == pytest.approx(127.5, abs=1.5)
    # C5: every (a)/(b) final test collides, no (c)/(d) one does.
    assert claims["C5"].estimate == pytest.approx(1.0)
    # C6: 23 of 24 starts are collision-free in every seed.
    assert claims["C6"].estimate == pytest.approx(23 / 24)
    # The protocol and wall time come from the files: 10 tests, 30-step cap, last wall_time.
    assert "| (a) DQN, body not visible | 0, 1, 2, 3, 4 | 5/5 |" in text
    assert "| 10–10 | 30 |" in text
    assert "0:02:09" in text  # longest run: 12.5 * 10 + seed 4 = 129 s
    assert "9.9.9-test" in text
    assert "| **camera** | nobody | body | body | body |" in text
    assert "| **best_target_reuse** | False | False | True | True |" in text


def test_c5_uses_the_evaluation_from_every_start_when_all_four_methods_have_it(
    tmp_path: Path,
) -> None:
    """With eval-figure8.csv of (a)-(d), C5 counts the final network's 24 episodes per seed (here
    (a)/(b) hit the wall from every start, (c)/(d) from none), not the few final tests."""
    build_bad(tmp_path)  # its training tests say the opposite: (c)/(d) crash at the end
    seeds = list(range(5))
    for method, hit in (("method-a", True), ("method-b", True), ("method-c", False)):
        write_eval(tmp_path, method, "figure8", seeds, lambda s, i, h=hit: h, lambda s, i: (3, 3))
    c5 = next(c for c in evaluate_claims(tmp_path) if c.key == "C5")
    assert c5.verdict == "not supported"  # method-d has no eval yet: the final tests decide
    assert "final tests" in c5.statistic
    write_eval(tmp_path, "method-d", "figure8", seeds, lambda s, i: False, lambda s, i: (3, 3))
    c5 = next(c for c in evaluate_claims(tmp_path) if c.key == "C5")
    assert "test starts of the figure8 course that need no reversing" in c5.statistic
    assert c5.estimate == pytest.approx(1.0)  # all of (a)+(b) collide, none of (c)+(d)
    assert c5.seeds == "10 vs 10"
    assert c5.verdict == "supported"


def test_clear_losses_are_not_supported(tmp_path: Path) -> None:
    text = write_report(build_bad(tmp_path)).read_text()
    assert verdicts(text) == {f"C{i}": stats.NOT_SUPPORTED for i in range(1, 8)}
    c4 = next(c for c in evaluate_claims(tmp_path) if c.key == "C4")
    assert c4.estimate == pytest.approx(190.0, abs=1.0)  # (d) 250 vs (c) 60 after the middle


def test_noisy_results_are_inconclusive(tmp_path: Path) -> None:
    text = write_report(build_noisy(tmp_path)).read_text()
    assert verdicts(text) == {f"C{i}": stats.INCONCLUSIVE for i in range(1, 8)}


def test_one_seed_is_inconclusive(tmp_path: Path) -> None:
    text = write_report(build_good(tmp_path, seeds=1)).read_text()
    assert set(verdicts(text).values()) == {stats.INCONCLUSIVE}
    assert "| C1 |" in text and "| 1 vs 1 |" in text


def test_missing_methods_and_figures_are_named(tmp_path: Path) -> None:
    for s in range(2):
        write_run(tmp_path, "method-c", s, [100.0 + s] * NUM_TESTS, trajectories=False)
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "fig8_rewards.png").write_bytes(b"png")
    text = write_report(tmp_path).read_text()
    assert "- no runs of method-a, method-b" in text
    assert "![Fig. 8: accumulated reward" in text and "(figures/fig8_rewards.png)" in text
    assert "Fig. 9: trajectories after learning: not drawn" in text
    assert "no method-d/eval-concave.csv" in text


def test_no_runs_is_a_clean_error(tmp_path: Path) -> None:
    with pytest.raises(DqnRobotError, match="no runs under"):
        write_report(tmp_path)
    with pytest.raises(DqnRobotError, match="not found"):
        write_report(tmp_path / "nowhere")


def test_malformed_evals_is_a_clean_error(tmp_path: Path) -> None:
    run = write_run(tmp_path, "method-a", 0, [1.0] * 3, trajectories=False)
    (run / "evals.csv").write_text("test,reward\n1,2\n")
    with pytest.raises(DqnRobotError, match="lacks columns: step"):
        write_report(tmp_path)
