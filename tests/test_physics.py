"""The robot's drive, the walls and the distance sensors, on the real courses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Point

from dqnrobot.world.physics import BACKWARD, FORWARD, TURN_LEFT, TURN_RIGHT, Physics, RobotSpec
from dqnrobot.world.sensors import SENSOR_MAX, read_sensors
from dqnrobot.world.track import load_track

# an open floor: one far-away wall so the space is not empty
OPEN = np.array([[10.0, -10.0, 10.0, 10.0]])


def _moved(action: int, heading: float = 0.3) -> tuple[float, float]:
    """(distance travelled, heading change in degrees) of one action on the open floor."""
    p = Physics(OPEN)
    p.reset(1.0, 1.0, heading)
    assert not p.step(action)
    x, y, h = p.pose
    dh = math.degrees((h - heading + math.pi) % (2 * math.pi) - math.pi)
    return math.hypot(x - 1.0, y - 1.0), dh


def test_action_magnitudes_match_the_paper() -> None:
    d, dh = _moved(FORWARD)
    assert d == pytest.approx(0.050, rel=0.05) and abs(dh) < 1e-9
    d, dh = _moved(BACKWARD)
    assert d == pytest.approx(0.050, rel=0.05) and abs(dh) < 1e-9
    d, dh = _moved(TURN_RIGHT)
    assert d == pytest.approx(0.070, rel=0.05) and dh == pytest.approx(-13.2, rel=0.05)
    d, dh = _moved(TURN_LEFT)
    assert d == pytest.approx(0.070, rel=0.05) and dh == pytest.approx(13.2, rel=0.05)


def test_directions_of_motion() -> None:
    p = Physics(OPEN)
    p.reset(1.0, 1.0, 0.5 * math.pi)  # facing +y
    p.step(FORWARD)
    assert p.pose[1] > 1.04 and abs(p.pose[0] - 1.0) < 1e-9
    p.step(BACKWARD)
    p.step(BACKWARD)
    assert p.pose[1] < 0.96
    p.reset(1.0, 1.0, 0.0)
    p.step(TURN_RIGHT)  # clockwise, drifting to the right (-y)
    assert p.pose[1] < 1.0 and p.pose[2] < 0


def test_wheel_speeds_left_faster_for_right_turn() -> None:
    s = RobotSpec()
    left, right = s.wheel_speeds(TURN_RIGHT)
    assert left > right > 0
    assert s.wheel_speeds(TURN_LEFT) == (right, left)
    with pytest.raises(ValueError, match="action"):
        s.wheel_speeds(4)


def test_walls_stop_the_robot_and_count_as_collision() -> None:
    t = load_track("figure8")
    p = Physics(t.walls)
    # on the vertical straight (x = 1.5) facing east: the wall is at x = 1.8
    p.reset(1.5, 1.95, 0.0)
    contacts = [p.step(FORWARD) for _ in range(40)]
    x, y, _ = p.pose
    assert contacts[:4] == [False] * 4  # 1.5 -> 1.70: still 2 cm from touching
    assert all(contacts[5:])  # pressed against the wall, touching on every action
    # it never passes through: the disc ends up touching, overlapping the wall by < 1 mm
    walls = [t.road.exterior, *t.road.interiors]
    gap = min(r.distance(Point(x, y)) for r in walls)
    assert gap == pytest.approx(0.08, abs=1e-3)
    assert t.road.contains(Point(x, y))


def test_slanted_approach_slides_along_wall_and_stays_on_road() -> None:
    t = load_track("figure8")
    p = Physics(t.walls)
    rng = np.random.default_rng(0)
    p.reset(1.5, 1.5, 0.3)
    walls = [t.road.exterior, *t.road.interiors]
    for a in rng.integers(0, 4, 400):
        p.step(int(a))
        x, y, _ = p.pose
        # the disc never crosses a wall (at most one substep's travel of overlap, ~1.4 cm)
        assert t.road.contains(Point(x, y))
        assert min(r.distance(Point(x, y)) for r in walls) > 0.08 - 0.015


def test_rebuilt_space_is_deterministic() -> None:
    t = load_track("figure8")
    actions = np.random.default_rng(1).integers(0, 4, 150)
    runs = []
    for _ in range(2):
        p = Physics(t.walls)
        p.reset(1.5, 1.5, 0.0)
        runs.append([(p.step(int(a)), p.pose) for a in actions])
    assert runs[0] == runs[1]


@pytest.mark.parametrize("slip, contact", [(0.0, "slide"), (0.1, "stop")])
def test_a_reset_leaves_no_history_in_the_space(slip: float, contact: str) -> None:
    """A reset refills the one space: after dozens of episodes and restores, the same actions
    from the same pose move the robot bit for bit as in a Physics made for that episode, double
    contacts included (the case where Chipmunk's remembered pairing order decides the result)."""
    t = load_track("figure8")
    used = Physics(t.walls, wheel_slip=slip, wall_contact=contact)
    rng = np.random.default_rng(4)
    doubles = 0
    for episode in range(60):
        pose = t.train_starts[int(rng.integers(len(t.train_starts)))]
        fresh = Physics(t.walls, wheel_slip=slip, wall_contact=contact)
        fresh.reset(*pose)
        used.reset(*pose)
        slip_used, slip_fresh = np.random.default_rng(episode), np.random.default_rng(episode)
        for k in range(40):
            a = int(rng.integers(4))
            assert used.step(a, rng=slip_used) == fresh.step(a, rng=slip_fresh)
            assert used.state() == fresh.state(), (episode, k)
            assert used.contact_normals == fresh.contact_normals
            doubles += len(used.contact_normals) >= 2
            if k == 20:  # a restore (in both: it drops contact caches, as a resume does)
                state, normals = used.state(), used.contact_normals
                for p in (used, fresh):
                    p.set_state(state)
                    p.contact_normals = normals
    assert doubles >= 10  # the sequence pressed the robot into two walls at once, often


def test_sensors_on_a_straight() -> None:
    t = load_track("concave")
    p = Physics(t.walls)
    up = 0.5 * math.pi
    s = read_sensors(p.space, 0.35, 1.5, up, 0.08)  # centred on the long left side, facing north
    assert s.shape == (8,)
    # left (k = 2) and right (k = 6): 0.30 - 0.08 from the surface to the wall
    # (the walls are the simplified buffer ring: within 1 mm of the exact offset)
    assert s[2] == pytest.approx(0.22, abs=1e-3) and s[6] == pytest.approx(0.22, abs=1e-3)
    # diagonals: (0.30 - 0.08 sin 45) / sin 45; ahead and behind: more than 0.70 of road
    diag = (0.3 - 0.08 * math.sqrt(0.5)) / math.sqrt(0.5)
    for k in (1, 3, 5, 7):
        assert s[k] == pytest.approx(diag, abs=2e-3)
    assert s[0] == SENSOR_MAX and s[4] == SENSOR_MAX
    # 0.1 m off-centre towards the east (inner) wall
    s = read_sensors(p.space, 0.45, 1.5, up, 0.08)
    assert s[6] == pytest.approx(0.12, abs=1e-3) and s[2] == pytest.approx(0.32, abs=1e-3)
    # the sensors turn with the robot: facing south, sensor 2 (left) now looks east
    s = read_sensors(p.space, 0.45, 1.5, -up, 0.08)
    assert s[2] == pytest.approx(0.12, abs=1e-3)


def test_sensors_clip_to_range() -> None:
    t = load_track("concave")
    p = Physics(t.walls)
    # facing north on the left side, the right side 5 mm from the inner wall at x = 0.65
    s = read_sensors(p.space, 0.565, 1.5, 0.5 * math.pi, 0.08)
    assert s[6] == 0.01 and s.max() <= SENSOR_MAX
