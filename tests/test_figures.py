"""plot_all on synthetic results, and the rules that pick what the figures show."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest
from synthetic import NUM_TESTS, build_good, write_run

from dqnrobot.analysis import figures
from dqnrobot.analysis.results import load_evals, load_trajectories
from dqnrobot.errors import DqnRobotError
from dqnrobot.layout import find_runs

HAVE_SHEET = importlib.util.find_spec("dqnrobot.analysis.world_figures") is not None


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = build_good(tmp_path_factory.mktemp("good"), seeds=3)
    figures.plot_all(root)
    return root


def test_plot_all_writes_png_and_pdf_of_every_figure(good: Path) -> None:
    names = figures.FIGURE_NAMES if HAVE_SHEET else figures.FIGURE_NAMES[1:]
    for name in names:
        png = mpimg.imread(good / "figures" / f"{name}.png")
        # A drawn figure, not a blank canvas: several hundred pixels each way, many colours.
        assert png.shape[0] > 300 and png.shape[1] > 300, name
        assert png[..., :3].std() > 0.05, name
        assert (good / "figures" / f"{name}.pdf").read_bytes().startswith(b"%PDF"), name


def test_fig8_curves_are_the_seed_means(good: Path) -> None:
    evals = load_evals(find_runs(good))
    x, values, seeds = figures.reward_matrix(evals, "method-c")
    assert list(x) == list(range(1, NUM_TESTS + 1)) and seeds == [0, 1, 2]
    # build_good's (c) curve with a +-3 wobble that cancels over the 3 seeds.
    assert np.allclose(values.mean(axis=0), [50, 100, 150, 200] + [280] * 6)


def test_fig9_prefers_the_fixed_start_rollout(good: Path) -> None:
    runs = find_runs(good)
    traj = load_trajectories(runs)
    d = figures._training_episode(good, runs, traj, "method-d")
    a = figures._training_episode(good, runs, traj, "method-a")
    assert d.source == f"seed 0, start {figures.FIXED_START}"  # eval-figure8 exists for (d)
    assert a.source.startswith("seed 0, last test (10)")  # (a) falls back to its last test
    assert len(a.rows) == 5 and a.rows["collided"].iloc[-1]


def test_missing_runs_are_named_and_skipped(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    write_run(tmp_path, "method-a", 0, [10.0] * NUM_TESTS, trajectories=False)
    written = figures.plot_all(tmp_path)
    out = capsys.readouterr().out
    assert {p.name for p in written} >= {"fig8_rewards.png", "fig8_rewards.pdf"}
    assert "skipped fig9_trajectories: needs trajectories.csv" in out
    assert "skipped fig11_generalisation: needs method-d/eval-concave-trajectories.csv" in out
    assert "skipped fig12_state_value" in out and "skipped fig13_q_values" in out
    assert not (tmp_path / "figures" / "fig9_trajectories.png").exists()


def test_no_runs_is_a_clean_error(tmp_path: Path) -> None:
    with pytest.raises(DqnRobotError, match="no runs under"):
        figures.plot_all(tmp_path)


def test_ray_distance_to_a_wall() -> None:
    walls = np.array([[1.0, -1.0, 1.0, 1.0], [0.0, 2.0, 5.0, 2.0]])
    assert figures.ray_distance(0.0, 0.0, 0.0, walls) == pytest.approx(1.0)
    assert figures.ray_distance(0.0, 0.0, np.pi / 2, walls) == pytest.approx(2.0)
    assert figures.ray_distance(0.0, 0.0, np.pi, walls) == np.inf


def test_bend_ahead_sign_follows_the_heading() -> None:
    # A counter-clockwise circle of radius 0.5: driving along it turns left, against it right.
    a = np.linspace(0, 2 * np.pi, 400)
    circle = np.column_stack([0.5 * np.cos(a), 0.5 * np.sin(a)])
    ccw = figures.bend_ahead(0.5, 0.0, np.pi / 2, circle, lookahead=0.5)
    cw = figures.bend_ahead(0.5, 0.0, -np.pi / 2, circle, lookahead=0.5)
    assert ccw == pytest.approx(1.0, abs=0.03)  # 0.5 m of arc at r = 0.5 m is 1 rad
    assert cw == pytest.approx(-1.0, abs=0.03)
    line = np.column_stack([np.linspace(0, 3, 100), np.zeros(100)])
    assert figures.bend_ahead(1.0, 0.0, 0.0, line, lookahead=0.5) == pytest.approx(0.0)


def test_situations_are_found_by_their_conditions() -> None:
    rows = pd.DataFrame(
        {
            "min_sensor": [0.30, 0.02, 0.20, 0.25, 0.26, 0.10],
            "front": [0.90, 0.80, 0.03, 0.60, 0.60, 0.40],
            "bend": np.radians([0, 0, 0, 60, -70, 10]),
        }
    )
    assert figures.find_situations(rows) == {
        "far from the wall": 0,
        "near a wall": 1,
        "facing a wall": 2,
        "before a left bend": 3,
        "before a right bend": 4,
    }
    straight = rows.assign(bend=0.0)
    assert "before a left bend" not in figures.find_situations(straight)
