"""What a run's camera sees from the test starts: the share of its pixels that are wall, floor,
center line and body (issue 28: why one camera reading generalises to the concave course better
than another).

The paper's Fig. 6 text: "the walls are black, the floor is gray, the center line is white". The
renderer (:mod:`dqnrobot.world.camera`) paints exactly those colours and the robot's blue body,
then area-averages a 2x supersampled frame, so a pixel on an edge is a mix: each pixel of the
(30, 50) RGB frame is counted as the class whose colour is nearest to it (Euclidean in RGB; a
tie, such as a wall foot half over floor, goes to the first of wall, floor, line, body). Black is
the walls and the background above them alike (the renderer paints both the same).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from dqnrobot.world.camera import BODY_RGB, FLOOR_RGB, LINE_RGB, WALL_RGB

if TYPE_CHECKING:
    from dqnrobot.env import RobotEnv

#: The classes counted, in the order of :func:`pixel_classes`' indices, and their colours.
CLASSES: tuple[str, ...] = ("wall", "floor", "line", "body")
CLASS_RGB: tuple[tuple[int, int, int], ...] = (WALL_RGB, FLOOR_RGB, LINE_RGB, BODY_RGB)
#: The courses whose test starts are looked from: the training course and Experiment 2's.
VIEW_TRACKS: tuple[str, ...] = ("figure8", "concave")


def pixel_classes(frame: np.ndarray) -> np.ndarray:
    """(H, W) index into :data:`CLASSES` of each pixel of an (H, W, 3) RGB frame: the class
    whose colour is nearest."""
    rgb = np.asarray(frame, dtype=np.float64)[..., None, :]
    d = np.sum((rgb - np.asarray(CLASS_RGB, dtype=np.float64)) ** 2, axis=-1)
    return np.argmin(d, axis=-1)


def class_shares(frames: Sequence[np.ndarray]) -> dict[str, float]:
    """{class: share of all pixels of ``frames``} (the shares sum to 1)."""
    counts = np.zeros(len(CLASSES))
    for frame in frames:
        counts += np.bincount(pixel_classes(frame).ravel(), minlength=len(CLASSES))
    total = counts.sum()
    return {
        c: float(n / total) if total else float("nan") for c, n in zip(CLASSES, counts, strict=True)
    }


def start_frames(config: Mapping[str, Any], track: str | Path) -> list[np.ndarray]:
    """The RGB camera frame of a run's camera (its config's mount, camera keys and center
    line) at every test start of ``track``, before any step."""
    from dqnrobot.experiment.envs import make_run_env

    env = make_run_env(config, 1, track=track)
    try:
        base = cast("RobotEnv", env.unwrapped)
        return [base.camera.render(*pose) for pose in base.track.test_starts]
    finally:
        env.close()


def view_shares(
    config: Mapping[str, Any], tracks: Sequence[str | Path] = VIEW_TRACKS
) -> dict[str, float]:
    """{class: share of pixels} over the frames from every test start of every course of
    ``tracks``, seen by the camera of a run's ``config``."""
    return class_shares([f for t in tracks for f in start_frames(config, t)])


def nearest_floor(config: Mapping[str, Any]) -> float:
    """Distance (m) ahead of the body's centre of the nearest floor the run's camera sees at
    its centre column (:attr:`dqnrobot.world.camera.MountGeometry.nearest_floor`)."""
    from dqnrobot.env import world_options

    return float(world_options(config)["camera_geometry"].nearest_floor)


def above_horizon_share(config: Mapping[str, Any]) -> float:
    """The share of the frame's rows above the run's camera's horizon: always black (background
    or wall), whatever the pose."""
    from dqnrobot.env import world_options
    from dqnrobot.world.camera import IMAGE_HEIGHT

    return float(world_options(config)["camera_geometry"].horizon_row / IMAGE_HEIGHT)


def roadless_frames(frames: Sequence[np.ndarray]) -> int:
    """How many of ``frames`` show no pixel of road (floor or center line): all wall, background
    and body."""
    road = [CLASSES.index("floor"), CLASSES.index("line")]
    return sum(not np.isin(pixel_classes(f), road).any() for f in frames)
