"""The two worlds side by side (dqnrobot/analysis/worlds.py, issue 35 item 5): the same poses
give nearly the same frames and the same sensor readings, the same script the same path until a
wall, and each action's spread on the open floor is measured."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from dqnrobot.actions import ACTION_NAMES, BACKWARD, FORWARD, TURN_LEFT, TURN_RIGHT  # noqa: E402
from dqnrobot.analysis.camera_view import CLASSES  # noqa: E402
from dqnrobot.analysis.worlds import (  # noqa: E402
    action_spread,
    calibrate,
    frames_side_by_side,
    sensors_side_by_side,
    trajectories,
    worlds_figure,
)
from dqnrobot.world.base import WorldOptions  # noqa: E402
from dqnrobot.world.bullet import CALIBRATION  # noqa: E402


@pytest.mark.parametrize(
    ("mount", "preset", "center_line"),
    [("body", "webots", True), ("nobody", "webots", True), ("body", "ours", False)],
)
def test_frames_from_the_test_starts_are_alike(mount: str, preset: str, center_line: bool) -> None:
    """From the 8's 24 test starts, >= 98 % of the pixels are of the same class in both worlds,
    and no class's share of a frame differs by more than 3 points."""
    got = frames_side_by_side(mount=mount, preset=preset, center_line=center_line)
    assert len(got["frames"]["pymunk"]) == len(got["frames"]["pybullet"]) == 24
    assert got["agreement"] >= 0.98
    assert got["pose_agreement"].min() >= 0.93
    for c in CLASSES:
        assert got["share_difference"][c] <= 0.03
    for world in ("pymunk", "pybullet"):
        shares = got["shares"][world]
        assert sum(shares.values()) == pytest.approx(1.0)
        assert shares["wall"] > 0.5 and shares["floor"] > 0.02
        assert (shares["body"] > 0.1) == (mount == "body")
        assert (shares["line"] > 0) == center_line


def test_sensors_from_the_test_starts_agree_within_a_millimetre() -> None:
    got = sensors_side_by_side()
    assert got["pymunk"].shape == got["pybullet"].shape == (24, 8)
    assert got["max_difference"] < 0.001  # issue 35 asks for ~1 cm
    assert (got["pymunk"] < 0.70).sum() > 100  # most rays do see a wall


def test_a_script_takes_both_worlds_the_same_way_until_the_wall() -> None:
    """Left, a straight, right from the centre: both worlds within 2 cm and 1.5 deg of each
    other while clear of the walls; driving on into the wall, both report the collision on the
    same action."""
    script = [FORWARD] * 3 + [TURN_LEFT] * 2 + [FORWARD] * 2 + [TURN_RIGHT] * 2 + [BACKWARD]
    got = trajectories(script, (1.5, 1.5, 0.0))
    assert got["pymunk"].shape == got["pybullet"].shape == (len(script) + 1, 3)
    assert not any(got["collided"]["pymunk"]) and not any(got["collided"]["pybullet"])
    assert got["distance"].max() < 0.02
    assert np.degrees(np.abs(got["heading_difference"])).max() < 1.5
    wall = trajectories([FORWARD] * 14, (1.5, 1.0, -math.pi / 2))
    first = [wall["collided"][w].index(True) for w in ("pymunk", "pybullet")]
    assert first[0] == first[1]


def test_action_spread_in_both_worlds() -> None:
    """Ours is exact (SD 0); the 3D world's calibrated means are the paper's, its spread small;
    slip 0.1 widens the turn's spread in both."""
    ours = action_spread(WorldOptions("pymunk"), 120, seed=4)
    assert ours["forward"]["travel_mean_cm"] == pytest.approx(5.0, abs=1e-6)
    assert ours["turn right"]["turn_mean_deg"] == pytest.approx(-13.2, abs=1e-6)
    assert ours["turn left"]["travel_mean_cm"] == pytest.approx(7.0, abs=0.01)
    assert all(ours[a]["travel_sd_cm"] < 1e-9 for a in ACTION_NAMES)
    slipped = action_spread(WorldOptions("pymunk", 0.1), 120, seed=4)
    assert all(slipped[a]["turn_sd_deg"] > 0.2 for a in ACTION_NAMES)
    exact3d = action_spread(WorldOptions("pybullet"), 120, seed=4)
    slip3d = action_spread(WorldOptions("pybullet", 0.1), 120, seed=4)
    for a in ACTION_NAMES:
        assert exact3d[a]["travel_mean_cm"] == pytest.approx(ours[a]["travel_mean_cm"], rel=0.02)
        assert slip3d[a]["turn_sd_deg"] > exact3d[a]["turn_sd_deg"]


def test_calibration_is_what_calibrate_measures() -> None:
    """One round of the calibration from factors 1, on a short sequence, lands within 1 % of
    the factors the world uses."""
    got = calibrate(n=200, rounds=1, seed=0)
    assert len(got) == len(CALIBRATION)
    for (kv, kw), (cv, cw) in zip(got, CALIBRATION, strict=True):
        assert kv == pytest.approx(cv, rel=0.01) and kw == pytest.approx(cw, rel=0.01)


def test_worlds_figure(tmp_path: Path) -> None:
    poses = [("figure8", 1.5, 1.5, 0.0, "centre"), ("concave", 1.5, 0.35, 0.0, "straight")]
    out = worlds_figure(tmp_path / "worlds.png", poses)
    assert out.is_file() and out.stat().st_size > 5_000
