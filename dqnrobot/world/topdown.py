"""The top-down picture of a course (y up): floor, center line and walls seen from above, and
the robot's disc, heading mark and trail drawn onto it. ``RobotEnv.render`` and the world
figures draw with it; it needs only the course, no env.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from dqnrobot.world.track import Pose, Track

#: Top-down render size (pixels) of the longer arena side.
RENDER_SIZE = 400
#: The trail and robot colours of the top-down picture (RGB).
_TRAIL_RGB = (230, 60, 40)
_ROBOT_RGB = (30, 60, 210)
_MARK_RGB = (255, 255, 255)


def picture_scale(track: Track, size: int = RENDER_SIZE) -> float:
    """Pixels per metre of the top-down picture whose longer side is ``size`` pixels.

    Args:
        track: the course.
        size: pixels of the longer arena side.
    """
    return size / max(track.arena)


def course_picture(track: Track, size: int = RENDER_SIZE) -> np.ndarray:
    """Top-down RGB picture of a course (y up): gray floor, white center line, black walls.

    Args:
        track: the course.
        size: pixels of the longer arena side.
    """
    s = picture_scale(track, size)
    w, h = round(track.arena[0] * s), round(track.arena[1] * s)
    img = cv2.resize(np.ascontiguousarray(track.floor[::-1]), (w, h), interpolation=cv2.INTER_AREA)
    pts = _to_px(track.walls.reshape(-1, 2), track, s).reshape(-1, 2, 2)
    cv2.polylines(img, list(pts), False, (0, 0, 0), max(1, round(0.01 * s)), cv2.LINE_AA, 4)
    return img


def _to_px(xy: np.ndarray, track: Track, s: float) -> np.ndarray:
    """World (x, y) -> cv2 fixed-point pixel coordinates (4 fractional bits) of the picture."""
    height = track.arena[1] * s
    px = np.empty_like(np.asarray(xy, dtype=np.float64))
    px[..., 0] = xy[..., 0] * s
    px[..., 1] = height - xy[..., 1] * s
    return np.round(px * 16).astype(np.int32)


def draw_robot(
    img: np.ndarray,
    track: Track,
    pose: Pose,
    trail: list[tuple[float, float]] | None = None,
    radius: float = 0.08,
) -> None:
    """Draw the trail, the robot's blue disc and a heading mark onto a course picture, in place.

    Args:
        img: a picture from :func:`course_picture` of the same course.
        track: the course.
        pose: (x, y, heading) of the robot.
        trail: the centre's earlier positions, oldest first.
        radius: body radius (m).
    """
    s = img.shape[0] / track.arena[1]
    if trail is not None and len(trail) > 1:
        pts = _to_px(np.asarray(trail), track, s)
        cv2.polylines(img, [pts], False, _TRAIL_RGB, max(1, round(0.008 * s)), cv2.LINE_AA, 4)
    x, y, h = pose
    c = _to_px(np.array([[x, y]]), track, s)[0]
    tip = _to_px(np.array([[x + radius * math.cos(h), y + radius * math.sin(h)]]), track, s)[0]
    cv2.circle(img, tuple(c), round(radius * s * 16), _ROBOT_RGB, -1, cv2.LINE_AA, 4)
    cv2.line(img, tuple(c), tuple(tip), _MARK_RGB, max(1, round(0.015 * s)), cv2.LINE_AA, 4)
