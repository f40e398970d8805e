"""`dqnrobot study` and `dqnrobot report --study` end to end on a tiny grid, and a malformed study
file refused with one line and nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import files_digest, run_study, study_in_process
from protocols import STUDY_SET
from typer.testing import CliRunner

from dqnrobot.agent.engine.cpuinfo import cpu_identity
from dqnrobot.cli import app
from dqnrobot.experiment.study import load_study

TINY_STUDY = (
    """\
description = "two discounts, (c) only in one of them"
protocol = "quick"
seeds = 1
methods = ["method-b"]

"""
    + STUDY_SET
    + """
[factors.gamma]
"0.9" = { gamma = 0.9 }
"0.5" = { gamma = 0.5, far_distance = 0.15 }

[[extra]]
methods = ["method-c"]
where = { gamma = "0.9" }
"""
)


@pytest.fixture(scope="module")
def study_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, object]:
    return run_study(TINY_STUDY, tmp_path_factory.mktemp("study") / "tiny.toml")


def test_the_grid_is_every_level_with_the_extra_methods() -> None:
    study = load_study("sensitivity")
    assert len(study.cells) == 8 and study.seeds == [0, 1, 2]
    assert study.cells[0].name == "gamma-0.9_terminal-yes_rmsprop-ours"
    sizes = sorted(len(c.methods) for c in study.cells)
    assert sizes == [2] * 6 + [4] * 2  # (a) and (d) in two cells: 60 runs
    era = study.config(study.cells[-1], "method-d")
    assert (era.gamma, era.collision_terminal, era.learning_rate, era.num_tests) == (
        0.99,
        False,
        0.01,
        20,
    )
    assert era.total_steps == 110_000 and era.test_interval == 5000  # the paper's spacing
    cam = load_study("camera")
    webots = cam.config(cam.cells[2], "method-b")
    assert (webots.camera_hfov_deg, webots.body_camera_forward) == (45.0, -0.06)
    assert cam.config(cam.cells[3], "method-a").center_line is False


def test_a_study_trains_every_cell_into_the_usual_layout(study_run) -> None:
    file, out, r = study_run
    assert (out / "study.toml").read_text() == TINY_STUDY
    for cell, methods in (("gamma-0.9", ("method-b", "method-c")), ("gamma-0.5", ("method-b",))):
        for m in methods:
            run = out / cell / m / "seed-0"
            assert (run / "DONE").is_file() and (run / "probe.csv").is_file()
        assert not (out / cell / "method-a").exists()
    import json

    cfg = json.loads((out / "gamma-0.5" / "method-b" / "seed-0" / "config.json").read_text())
    assert cfg["config"]["gamma"] == 0.5 and cfg["config"]["far_distance"] == 0.15
    assert cfg["config"]["num_tests"] == 2 and cfg["protocol"] == "quick"
    # a rerun skips every finished run and changes no file
    before = files_digest(out)
    again = study_in_process(file, out)
    assert again.exit_code == 0 and again.output.count("skipped") == 3
    assert files_digest(out) == before


def test_report_study_writes_claims_by_cell_and_the_figures(study_run) -> None:
    file, out, _ = study_run
    r = CliRunner().invoke(app, ["report", "--study", str(file), "--results", str(out)])
    assert r.exit_code == 0, r.output
    text = (out / "STUDY.md").read_text()
    assert "| claim | `gamma-0.9` | `gamma-0.5` |" in text
    c2 = next(line for line in text.splitlines() if line.startswith("| C2 |"))
    assert "(1 vs 1)" in c2.split("|")[2]  # tested where (b) and (c) both ran, one seed each
    assert c2.split("|")[3].strip() == "—"  # not where (c) did not run
    assert "| `gamma-0.5` | method-b | probe | 1 |" in text
    # each cell's finished runs, counted by the CPU that trained them (this one)
    assert f"| method-b, method-c | 2/2 | {cpu_identity()} x 2 |" in text
    assert (out / "figures" / "study_claims.png").stat().st_size > 5000
    assert (out / "figures" / "study_rewards.png").stat().st_size > 5000
    # the same files give the same text (the figures are redrawn, the text byte for byte)
    CliRunner().invoke(app, ["report", "--study", str(file), "--results", str(out)])
    assert (out / "STUDY.md").read_text() == text


@pytest.mark.parametrize(
    ("change", "says"),
    [
        (lambda s: s.replace('"0.9" = { gamma = 0.9 }', '"0.9" = { gama = 0.9 }'), "'gama'"),
        (lambda s: s.replace("[factors.gamma]", "[factors.gamma]\n[x]"), "unknown study key"),
        (lambda s: s.split("[factors.gamma]")[0], "empty grid"),
        (lambda s: s.replace("gamma = 0.5,", "gamma = 1.5,"), "gamma = 1.5 is out of range"),
        (lambda s: s.replace('where = { gamma = "0.9" }', 'where = { gamma = "0.8" }'), "0.8"),
        (lambda s: s.replace("seeds = 1", "seeds = [1"), "malformed TOML"),
    ],
)
def test_a_bad_study_file_is_one_line_and_writes_nothing(tmp_path: Path, change, says: str) -> None:
    file = tmp_path / "bad.toml"
    file.write_text(change(TINY_STUDY))
    out = tmp_path / "out"
    r = study_in_process(file, out)
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and says in lines[0], r.output
    assert not out.exists()


def test_an_unknown_cell_is_refused(tmp_path: Path) -> None:
    file = tmp_path / "s.toml"
    file.write_text(TINY_STUDY)
    r = CliRunner().invoke(app, ["study", str(file), "--out", str(tmp_path / "o"), "--cell", "x"])
    assert r.exit_code == 2 and "has no cell 'x'" in r.output
    assert not (tmp_path / "o").exists()
