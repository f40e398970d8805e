"""Experiment 2 in every study cell (issue 28 item 1): C6's statistic for every method's final
nets on the concave course and C5's on the 8 as STUDY.md columns, what each camera sees from the
test starts, and an evaluation shared by two cells through a link."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from helpers import run_study
from protocols import STUDY_SET

from dqnrobot.analysis.camera_view import (
    CLASSES,
    above_horizon_share,
    class_shares,
    nearest_floor,
    pixel_classes,
    roadless_frames,
    start_frames,
    view_shares,
)
from dqnrobot.analysis.claims import claim_c6, final_net_values
from dqnrobot.analysis.results import reversal_starts
from dqnrobot.analysis.study_report import render_study
from dqnrobot.config import CAMERA_PRESETS, paper_defaults
from dqnrobot.experiment.evaluate import evaluate_method
from dqnrobot.experiment.publish import publish
from dqnrobot.experiment.study import load_study
from dqnrobot.layout import EVAL_COLUMNS
from dqnrobot.world.camera import BODY_RGB, FLOOR_RGB, LINE_RGB, WALL_RGB

CAMERA_STUDY = (
    """\
description = "two cameras"
protocol = "quick"
seeds = 1
methods = ["method-b"]

"""
    + STUDY_SET
    + """
[factors.camera]
ours = { camera_preset = "ours" }
webots = { camera_preset = "webots" }
"""
)


def _config(preset: str, mount: str = "body", line: bool = True) -> dict:
    return {**paper_defaults(), **CAMERA_PRESETS[preset], "camera": mount, "center_line": line}


def test_each_pixel_is_the_class_of_the_nearest_colour() -> None:
    frame = np.array(
        [[WALL_RGB, FLOOR_RGB, LINE_RGB, BODY_RGB, (40, 40, 40), (200, 200, 200), (100, 90, 95)]],
        dtype=np.uint8,
    )
    got = [CLASSES[i] for i in pixel_classes(frame)[0]]
    assert got == ["wall", "floor", "line", "body", "wall", "line", "floor"]
    assert roadless_frames([frame, np.zeros_like(frame)]) == 1
    shares = class_shares([frame, frame])
    assert shares == pytest.approx({"wall": 2 / 7, "floor": 2 / 7, "line": 2 / 7, "body": 1 / 7})


def test_the_shares_follow_the_runs_camera() -> None:
    frames = start_frames(_config("ours"), "concave")
    assert len(frames) == 24 and frames[0].shape == (30, 50, 3)
    ours, webots = view_shares(_config("ours")), view_shares(_config("webots"))
    assert sum(ours.values()) == pytest.approx(1.0)
    assert ours["line"] > 0 and ours["body"] > 0
    # a level camera (horizon on the middle row) has at least the top half black
    assert webots["wall"] > 0.5
    assert view_shares(_config("ours", line=False))["line"] == 0.0
    assert view_shares(_config("ours", mount="nobody"))["body"] == 0.0
    assert nearest_floor(_config("webots")) > nearest_floor(_config("ours"))
    assert above_horizon_share(_config("webots")) == 0.5  # the horizon on the middle row
    assert above_horizon_share(_config("ours")) == pytest.approx(0.1)


def _eval(rows: list[tuple[int, int, bool]]) -> pd.DataFrame:
    df = pd.DataFrame(rows, columns=["seed", "start_index", "collided"])
    df = df.assign(reward=0.0, steps=1, far_share=0.0, left_turns=1, right_turns=1)
    return df[list(EVAL_COLUMNS)]


def test_c6_for_another_method_and_c5_from_the_starts_needing_no_reversing(
    tmp_path: Path,
) -> None:
    # seed 0 collides from 6 of 24 concave starts, seed 1 from none
    ev = _eval([(s, i, s == 0 and i < 6) for s in (0, 1) for i in range(24)])
    (tmp_path / "method-b").mkdir()
    ev.to_csv(tmp_path / "method-b" / "eval-concave.csv", index=False)
    c = claim_c6(tmp_path, [], method="method-b")
    assert c.estimate == pytest.approx((18 / 24 + 1) / 2) and c.seeds == "2"
    assert "method-b net" in c.text
    assert claim_c6(tmp_path, []).details[0].startswith("no method-d/eval-concave.csv")
    rev = reversal_starts("figure8")
    eight = _eval([(0, i, i in rev) for i in range(24)])
    assert final_net_values(eight, "collided").tolist() == [0.0]


@pytest.fixture(scope="module")
def camera_study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    file, out, _ = run_study(CAMERA_STUDY, tmp_path_factory.mktemp("camera-study") / "cams.toml")
    return file, out


def test_study_md_has_experiment_2_and_what_each_camera_sees(
    camera_study: tuple[Path, Path],
) -> None:
    file, out = camera_study
    study = load_study(file)
    assert "## Experiment 2 in every cell" not in render_study(study, out)
    evaluate_method("method-b", "concave", out / "camera-ours")
    text = render_study(study, out)
    rows = [line for line in text.splitlines() if line.startswith("| `camera-")]
    ours = next(r for r in rows if r.startswith("| `camera-ours` | method-b | ") and "/24" in r)
    assert "(1)" in ours
    webots = next(r for r in rows if r.startswith("| `camera-webots` | method-b | —"))
    assert webots.endswith("| — |")
    assert "## What each camera sees" in text
    seen = [r for r in rows if "| `body` | concave |" in r]
    assert len(seen) == 2
    cfg = json.loads((out / "camera-ours/method-b/seed-0/config.json").read_text())["config"]
    shares = view_shares(cfg, ("concave",))
    assert f"| {100 * shares['floor']:.1f} |" in seen[0]


def test_a_shared_evaluation_is_a_link_and_publish_lists_both(
    camera_study: tuple[Path, Path], tmp_path: Path
) -> None:
    _, out = camera_study
    ev = out / "camera-ours" / "method-b" / "eval-concave.csv"
    if not ev.exists():
        evaluate_method("method-b", "concave", out / "camera-ours")
    cell = out / "linked" / "method-b"
    cell.mkdir(parents=True)
    (cell / "seed-0").symlink_to(Path("..", "..", "camera-ours", "method-b", "seed-0"))
    (cell / "eval-concave.csv").symlink_to(Path("..", "..", "camera-ours", "method-b", ev.name))
    files = publish(out / "linked").files
    assert cell / "eval-concave.csv" in files and ev in files
    assert (cell / "eval-concave.csv").is_symlink()  # not replaced by a copy
    c = claim_c6(out / "linked", [], method="method-b")
    assert c.estimate == claim_c6(out / "camera-ours", [], method="method-b").estimate


def test_the_agreement_table_counts_each_claims_verdicts_over_the_cells_that_tested_it() -> None:
    from dqnrobot.analysis import stats
    from dqnrobot.analysis.claims import Claim
    from dqnrobot.analysis.study_report import _agreement_section, verdicts_across_cells
    from dqnrobot.experiment.study import Cell, Study

    cells = [Cell(f"world-{w}", {"world": w}, [], ["method-a"]) for w in ("ours", "era", "3d")]
    study = Study(Path("world.toml"), "world", "", "paper", [0, 1, 2], {}, {"world": {}}, cells)

    def claim(key: str, verdict: str) -> Claim:
        return Claim(key, "", "", verdict=verdict)

    table = {c.name: dict.fromkeys(("C1", "C2", "C3", "C4", "C5", "C6", "C7")) for c in cells}
    for name, v in zip(table, (stats.SUPPORTED, stats.SUPPORTED, stats.INCONCLUSIVE), strict=True):
        table[name]["C1"] = claim("C1", v)
        table[name]["C2"] = claim("C2", stats.NOT_SUPPORTED)
    table["world-era"]["C3"] = claim("C3", stats.SUPPORTED)
    assert verdicts_across_cells(study, table)["C1"] == {
        "world-ours": stats.SUPPORTED,
        "world-era": stats.SUPPORTED,
        "world-3d": stats.INCONCLUSIVE,
    }
    section = _agreement_section(study, table)
    rows = {line.split(" | ")[0]: line for line in section if line.startswith("| C")}
    assert rows["| C1"] == "| C1 | 3 | supported 2, inconclusive 1 | no |"
    assert rows["| C2"] == "| C2 | 3 | not supported 3 | yes |"
    assert rows["| C3"] == "| C3 | 1 | supported 1 | — |"
    assert rows["| C4"] == "| C4 | 0 | — | — |"


def test_a_claim_whose_files_are_missing_is_not_tested_in_that_cell(tmp_path: Path) -> None:
    from synthetic import build_good

    from dqnrobot.analysis.study_report import _cell_claims
    from dqnrobot.experiment.study import Cell

    cell = Cell("world-ours", {"world": "ours"}, [], [f"method-{m}" for m in "abcd"])
    build_good(tmp_path / cell.name, seeds=3)
    claims = _cell_claims(tmp_path, cell)
    assert claims["C6"] is not None and claims["C6"].seeds == "3"
    # before `dqnrobot evaluate`: no seed measured, so "—", not an "inconclusive" to count
    (tmp_path / cell.name / "method-d" / "eval-concave.csv").unlink()
    claims = _cell_claims(tmp_path, cell)
    assert claims["C6"] is None
    assert claims["C1"] is not None and claims["C1"].seeds == "3 vs 3"
