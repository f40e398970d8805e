"""Eight distance sensors on the robot's rim (paper §4.2: 8 directions, 1.0-70 cm).

Sensor k looks at ``heading + k * 45 deg`` (k = 0 straight ahead, 2 left, 4 behind, 6 right) and
reads the distance from the body's surface to the first wall along that ray, clipped to
[0.01, 0.70] m; no wall within range reads 0.70.
"""

from __future__ import annotations

import math

import numpy as np
import pymunk

from dqnrobot.world.physics import WALLS_ONLY

NUM_SENSORS = 8
SENSOR_MIN = 0.01
SENSOR_MAX = 0.70
#: Sensor directions relative to the heading (rad), counter-clockwise from straight ahead.
SENSOR_ANGLES = tuple(k * 2 * math.pi / NUM_SENSORS for k in range(NUM_SENSORS))


def read_sensors(
    space: pymunk.Space, x: float, y: float, heading: float, radius: float
) -> np.ndarray:
    """The 8 sensor readings (m) of a robot at a pose.

    Args:
        space: a pymunk space from :class:`~dqnrobot.world.physics.Physics` (rays ignore the
            robot's own disc).
        x: robot centre x (m).
        y: robot centre y (m).
        heading: robot heading (rad).
        radius: body radius (m); rays start on the body's surface.

    Returns:
        float64 array (8,), sensor k at ``heading + k * 45 deg``, in [0.01, 0.70].
    """
    out = np.full(NUM_SENSORS, SENSOR_MAX)
    query = space.segment_query_first
    for k, rel in enumerate(SENSOR_ANGLES):
        c, s = math.cos(heading + rel), math.sin(heading + rel)
        start = (x + radius * c, y + radius * s)
        end = (start[0] + SENSOR_MAX * c, start[1] + SENSOR_MAX * s)
        hit = query(start, end, 0.0, WALLS_ONLY)
        if hit is not None:
            out[k] = hit.alpha * SENSOR_MAX
    np.clip(out, SENSOR_MIN, SENSOR_MAX, out=out)
    return out
