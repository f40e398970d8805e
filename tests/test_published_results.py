"""The committed results regenerate (issue 14): ``dqnrobot report`` on the committed files of
``results/paper`` and ``results/studies/<name>`` gives the committed REPORT.md / STUDY.md again,
byte for byte apart from wall times, and ``dqnrobot plot`` redraws every committed figure.

Only the files git tracks are copied (a fresh clone has nothing else), into a scratch folder at
the same relative path, since the reports name the folder they were written from.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from dqnrobot.analysis.figures import plot_all
from dqnrobot.analysis.report import render_report
from dqnrobot.analysis.study_report import plot_study, render_study
from dqnrobot.config import load_config
from dqnrobot.experiment.study import load_study

REPO = Path(__file__).resolve().parents[1]
PAPER = Path("results/paper")
STUDIES = Path("results/studies")


def _tracked(folder: Path) -> list[Path]:
    """The files of ``folder`` (relative to the repository) that git tracks; every file where
    the checkout is not a git repository (an unpacked source archive)."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z", "--", str(folder)],
            cwd=REPO,
            capture_output=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return [p.relative_to(REPO) for p in (REPO / folder).rglob("*") if p.is_file()]
    return [Path(p) for p in out.decode().split("\0") if p]


def _copy_tracked(folder: Path, root: Path) -> Path:
    """Copy what git tracks under ``folder`` to the same relative path under ``root``. A tracked
    symbolic link (a study cell's seed folder that is another cell's run) stays a link, and the
    run it points at comes along, as in a clone."""
    for rel in _tracked(folder):
        dest = root / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        if (REPO / rel).is_symlink():
            dest.symlink_to(os.readlink(REPO / rel))
            target = Path(os.path.normpath(rel.parent / os.readlink(REPO / rel)))
            if not (root / target).exists():
                _copy_tracked(target, root)
        else:
            shutil.copy2(REPO / rel, dest)
    return root / folder


def _without_wall_times(text: str) -> str:
    """The text with the wall-time section's numbers (the only thing a rerun changes) masked."""
    head, sep, rest = text.partition("\n## Wall time\n")
    if not sep:
        return text
    section, nxt, tail = rest.partition("\n## ")
    section = re.sub(r"\d[\d:.,%]*", "#", section)
    return head + sep + section + nxt + tail


def _published_studies() -> list[str]:
    return sorted(p.parent.name for p in (REPO / STUDIES).glob("*/STUDY.md"))


def test_the_mask_hides_only_the_wall_times() -> None:
    a = "x 1\n## Wall time\n| (a) | 2 | 0:01:02 | 12.5% |\n## Config\nkey 3\n"
    b = "x 1\n## Wall time\n| (a) | 2 | 0:09:59 | 14.0% |\n## Config\nkey 3\n"
    assert _without_wall_times(a) == _without_wall_times(b)
    assert _without_wall_times(a) != _without_wall_times(b.replace("key 3", "key 4"))
    assert _without_wall_times(a) != _without_wall_times(a.replace("x 1", "x 2"))


@pytest.mark.skipif(
    not (REPO / PAPER / "REPORT.md").is_file(), reason="results/paper/ is not published yet"
)
def test_the_paper_protocol_report_and_figures_regenerate(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = _copy_tracked(PAPER, tmp_path)
    committed = (folder / "REPORT.md").read_text()
    figures = sorted(p.name for p in (folder / "figures").glob("*.png"))
    shutil.rmtree(folder / "figures")
    monkeypatch.chdir(tmp_path)
    drawn = sorted(p.name for p in plot_all(PAPER))
    assert set(figures) <= set(drawn)
    assert _without_wall_times(render_report(PAPER)) == _without_wall_times(committed)


@pytest.mark.parametrize("name", _published_studies() or ["(none)"])
def test_a_published_study_report_and_figures_regenerate(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    if name == "(none)":
        pytest.skip("no study under results/studies/ is published yet")
    folder = _copy_tracked(STUDIES / name, tmp_path)
    committed = (folder / "STUDY.md").read_text()
    figures = sorted(p.name for p in (folder / "figures").glob("*.png"))
    shutil.rmtree(folder / "figures")
    monkeypatch.chdir(tmp_path)
    study = load_study(name)
    out = STUDIES / name
    drawn = sorted(p.name for p in plot_study(study, out))
    assert figures == drawn
    assert render_study(study, out) == committed


def test_all_published_results_fit_80_mb() -> None:
    # 60 MB until issue 28 item 6 allowed 80 MB for its runs and the studies' Experiment 2.
    tracked = _tracked(Path("results"))
    # lstat: a tracked link to another cell's run counts as the link, not as the run twice
    total = sum((REPO / p).lstat().st_size for p in tracked)
    assert total <= 80e6, f"results/ holds {total / 1e6:.1f} MB of committed files"
    # none of what a resume needs: the replay memory and the float32 networks stay local
    assert not [p for p in tracked if p.name in ("checkpoint.pt", "model.pt")]


REFERENCE = Path("results/reference")
#: The same quick runs on a CPU without AMX, where "auto" resolves to the fp32-fast engine.
REFERENCE_FP32 = REFERENCE / "fp32-fast"


def _evals_without_wall_time(path: Path, tests: int | None = None) -> list[list[str]]:
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    keep = [i for i, name in enumerate(header) if name != "wall_time"]
    rows = [
        [row.split(",")[i] for i in keep] for row in lines[1 : None if tests is None else tests + 1]
    ]
    return [[header[i] for i in keep], *rows]


def test_the_quick_reference_is_the_paper_protocols_first_tests() -> None:
    """experiments/quick.toml is the paper's protocol cut after its first tests, so each
    published quick run (results/reference) is the first rows of the published paper run of the
    same method and seed, on the engine both were trained with."""
    tests = load_config("method-d", "quick").num_tests
    runs = sorted((REPO / REFERENCE).glob("method-*/seed-*/evals.csv"))
    assert len(runs) == 20, [str(p) for p in runs]  # methods (a)-(d) x seeds 0-4
    for quick in runs:
        rel = quick.relative_to(REPO / REFERENCE)
        record = json.loads((quick.parent / "config.json").read_text())
        paper = json.loads((REPO / PAPER / rel.parent / "config.json").read_text())
        assert record["protocol"] == "quick", rel
        # The same engine (today's record adds precision, requested and why to the paper's keys)
        assert {k: record["engine"].get(k) for k in paper["engine"]} == paper["engine"], rel
        ours = _evals_without_wall_time(quick)
        assert len(ours) == 1 + tests, rel  # the header and one row per test
        assert ours == _evals_without_wall_time(REPO / PAPER / rel, tests=tests), rel


def _without_precision(config: dict) -> dict:
    return {k: v for k, v in config.items() if k != "precision"}


def test_the_fp32_fast_reference_is_the_same_runs_on_the_other_engine() -> None:
    """results/reference/fp32-fast holds the runs of results/reference (method, seed, protocol,
    every key of the config) trained where ``precision = "auto"`` resolved to fp32-fast, not
    bf16: the one difference between the two, which results/reference/README.md compares."""
    tests = load_config("method-d", "quick").num_tests
    runs = sorted((REPO / REFERENCE_FP32).glob("method-*/seed-*/config.json"))
    assert len(runs) == 20, [str(p) for p in runs]  # methods (a)-(d) x seeds 0-4
    for path in runs:
        rel = path.relative_to(REPO / REFERENCE_FP32)
        ours, bf16 = (json.loads(p.read_text()) for p in (path, REPO / REFERENCE / rel))
        assert ours["engine"]["precision"] == ours["config"]["precision"] == "fp32-fast", rel
        assert bf16["engine"]["precision"] == bf16["config"]["precision"] == "bf16", rel
        assert ours["engine"]["requested"] == bf16["engine"]["requested"] == "auto", rel
        assert _without_precision(ours["config"]) == _without_precision(bf16["config"]), rel
        keys = ("method", "seed", "protocol", "version")
        assert [ours[k] for k in keys] == [bf16[k] for k in keys], rel
        assert len(_evals_without_wall_time(path.parent / "evals.csv")) == 1 + tests, rel
        assert (path.parent / "probe.csv.xz").is_file(), rel
