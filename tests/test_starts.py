"""Beyond the paper (issue 28, items 3–5): the start against the network, (d)'s late drops, and
their sections in REPORT.md, on synthetic probes whose answers are known."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from synthetic import build_good, with_probe, write_run

from dqnrobot import layout
from dqnrobot.analysis.figures import plot_starts
from dqnrobot.analysis.report import render_report
from dqnrobot.analysis.results import analysed_runs, load_evals, load_probe, probe_scores
from dqnrobot.analysis.starts import (
    STARTS_FIGURE,
    drop_chance,
    drop_windows,
    drops,
    run_drops,
    variance_shares,
)
from dqnrobot.layout import find_runs

REVERSAL = (9, 13, 17, 21)


def _rows(text: str, header: str) -> list[str]:
    """The rows of the Markdown table whose header line starts with ``header``."""
    lines = text.splitlines()
    first = next(k for k, ln in enumerate(lines) if ln.startswith(header)) + 2
    rows = []
    for ln in lines[first:]:
        if not ln.startswith("|"):
            break
        rows.append(ln)
    return rows


def test_the_shares_of_an_additive_matrix_are_its_two_effects() -> None:
    test_effect = np.array([0.0, 100.0, 200.0, 300.0])[:, None]
    start_effect = np.array([-50.0, 50.0, 0.0])[None, :]
    only_start = variance_shares(np.repeat(start_effect, 4, axis=0))
    assert (only_start.start, only_start.test) == pytest.approx((1.0, 0.0))
    only_test = variance_shares(np.repeat(test_effect, 3, axis=1))
    assert (only_test.start, only_test.test) == pytest.approx((0.0, 1.0))
    both = variance_shares(test_effect + start_effect)
    var_t, var_s = np.var(test_effect), np.var(start_effect)
    assert both.start == pytest.approx(var_s / (var_t + var_s))
    assert both.rest == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(variance_shares(np.ones((3, 3))).start)


def test_the_start_share_is_that_of_the_one_start_rewards_variance() -> None:
    # A random test and a uniform start: the variance explained by knowing the start.
    m = np.random.default_rng(0).normal(size=(50, 24)) * np.arange(1, 25)
    explained = np.var(m.mean(axis=0)) / np.var(m)
    assert variance_shares(m).start == pytest.approx(explained)


def test_drops_and_the_chance_of_one_from_the_start_draw() -> None:
    r = np.array([100.0, 20.0, 40.0, 10.0])
    assert drops(r).tolist() == [False, True, False, True]
    # the network of test 2 scores below 30 of 100 from 1 start of 4, of test 4 from 3 of 4
    m = np.array([[100, 100, 100, 100], [20, 90, 90, 90], [40, 40, 40, 40], [10, 0, 0, 90]])
    assert drop_chance(r, m).tolist() == [0.0, 0.25, 0.0, 0.75]
    assert drop_windows(50) == [(31, 35), (46, 50)]
    assert drop_windows(10) == [(7, 7), (10, 10)]


def _build(root: Path) -> Path:
    """build_good's runs with probes: (d)'s network fails from every start at test 7 (a window
    test), the other methods' networks depend on the start only."""
    build_good(root)
    for run in find_runs(root):
        if run.method == "method-d":
            with_probe(run.path, lambda t, i: -10.0 if i in (9, 21) or t == 7 else 280.0, draw=0)
        else:
            with_probe(run.path, lambda t, i: -10.0 if i in (9, 21) else 100.0 + 5 * i)
    return root


def test_a_drop_every_start_gives_is_observed_expected_and_on_the_probe(tmp_path: Path) -> None:
    runs = find_runs(_build(tmp_path))
    d_runs = [r for r in runs if r.method == "method-d"]
    evals, probe = load_evals(d_runs), load_probe(d_runs)
    scores = probe_scores(probe)
    d = run_drops(evals[evals["seed"] == 0], probe, scores[scores["seed"] == 0])
    assert d is not None
    assert d.tests[d.observed].tolist() == [7] and d.tests[d.probe].tolist() == [7]
    assert d.chance[6] == 1.0 and d.chance[7] == pytest.approx(2 / 24)


def test_the_report_has_the_sections_beyond_the_paper_apart_from_the_claims(
    tmp_path: Path,
) -> None:
    root = _build(tmp_path)
    assert [p.name for p in plot_starts(root, analysed_runs(root))] == [
        f"{STARTS_FIGURE}.png",
        f"{STARTS_FIGURE}.pdf",
    ]
    text = render_report(root)
    starts = text.index("## Beyond the paper: the start against the network")
    drops_at = text.index("## Beyond the paper: (d)'s late drops (§7)")
    assert text.index("### C7") < starts < drops_at < text.index("## Figures")
    assert f"](figures/{STARTS_FIGURE}.png)" in text
    # (a)-(c): the start is everything; with all 24 starts and with the 20 forward ones
    row = next(ln for ln in text.splitlines() if ln.startswith("| (a) DQN, body not visible | 20"))
    assert "| 1.00 [1.00, 1.00] | 0.00 [0.00, 0.00] |" in row and row.endswith("| supported |")
    # starts 9 and 21 never escaped, 13 and 17 always, each start apart
    esc = _rows(text, "| method | start 9 |")[-1]
    assert esc.startswith("| (d) best-target") and esc.split(" | ")[1:5] == [
        "0.00 [0.00, 0.00]",
        "1.00 [1.00, 1.00]",
        "1.00 [1.00, 1.00]",
        "0.00 [0.00, 0.00]",
    ]
    # (d): one drop per seed in the windows (test 7, from every start), 1 + 2/24 expected (test
    # 10 from starts 9 and 21, never drawn), the probe dropped too
    late = next(ln for ln in text.splitlines() if ln.startswith("| 7–7 and 10–10"))
    assert late.split(" | ")[1:5] == [
        "1.00 [1.00, 1.00]",
        "1.08 [1.08, 1.08]",
        "-0.08 [-0.08, -0.08]",
        "1.00 [1.00, 1.00]",
    ]
    assert late.endswith("| not supported |")
    # the reversal starts, per start and over the claim's own tests
    assert "tests 1–4, per start (9 | 13 | 17 | 21): method-a -10.0 | 165.0 | 185.0 | -10.0" in text


def test_runs_still_training_are_left_out_and_the_protocol_is_the_recorded_one(
    tmp_path: Path,
) -> None:
    root = _build(tmp_path)
    before = render_report(root)
    assert "| none (the defaults) |" in before
    write_run(root, "method-f", 0, [10.0] * 3, done=False)
    assert render_report(root) == before
    cfg = root / "method-a" / "seed-0" / layout.CONFIG_JSON
    meta = json.loads(cfg.read_text())
    meta["protocol"] = "quick"
    meta["engine"] = {"name": "cuda", "precision": "fp32", "why": "no bf16 on this card"}
    cfg.write_text(json.dumps(meta))
    row = _rows(render_report(root), "| method | seeds | finished | protocol |")[0]
    assert "none (the defaults), quick" in row
    assert "cuda (fp32: no bf16 on this card), not recorded" in row
