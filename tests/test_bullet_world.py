"""The 3D world (dqnrobot/world/bullet.py, issue 35): what it draws, senses and does, and that it
keeps the World contract: the same seed gives the same bits, a state restored in a fresh world
(or a fresh process) repeats the original, several worlds in one process keep to themselves,
and thousands of resets cost no memory."""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from shapely.geometry import Point

pytest.importorskip("pybullet")

from dqnrobot.actions import BACKWARD, FORWARD  # noqa: E402
from dqnrobot.analysis.camera_view import CLASS_RGB, CLASSES, pixel_classes  # noqa: E402
from dqnrobot.analysis.worlds import action_spread, camera_geometry, open_floor  # noqa: E402
from dqnrobot.errors import DqnRobotError  # noqa: E402
from dqnrobot.world.base import WorldOptions, build_world  # noqa: E402
from dqnrobot.world.bullet import (  # noqa: E402
    STEPS_PER_ACTION,
    STEPS_PER_SLIP,
    BulletWorld,
    bench_world,
)
from dqnrobot.world.camera import Camera  # noqa: E402
from dqnrobot.world.physics import RobotSpec  # noqa: E402
from dqnrobot.world.track import Track, load_track  # noqa: E402

FIGURE8 = load_track("figure8")
CENTRE = (1.5, 1.5, 0.0)  # on the center line, the road straight ahead


def bullet(
    track: Track = FIGURE8,
    mount: str = "body",
    center_line: bool = True,
    slip: float = 0.0,
    preset: str = "webots",
) -> BulletWorld:
    return BulletWorld(
        track,
        RobotSpec(),
        camera_geometry(mount, preset),
        center_line,
        WorldOptions("pybullet", slip),
    )


@pytest.fixture(scope="module")
def world() -> Any:
    w = bullet()
    yield w
    w.close()


def classes_of(frame: np.ndarray) -> dict[str, int]:
    counts = np.bincount(pixel_classes(frame).ravel(), minlength=len(CLASSES))
    return dict(zip(CLASSES, counts.tolist(), strict=True))


def test_build_world_names_it() -> None:
    w = build_world(WorldOptions("pybullet"), FIGURE8, RobotSpec(), camera_geometry("body"), True)
    try:
        assert isinstance(w, BulletWorld)
    finally:
        w.close()


def test_frame_has_the_four_flat_colours_and_the_center_line(world: BulletWorld) -> None:
    """Flat shading paints exactly the four class colours; the floor's texture shows the line
    (counted: an earlier textured box showed none of it), and no line without one."""
    world.reset(CENTRE)
    frame = world.frame()
    assert frame.shape == (30, 50, 3) and frame.dtype == np.uint8
    colours = {tuple(c) for c in frame.reshape(-1, 3).tolist()}
    assert colours <= set(CLASS_RGB)
    seen = classes_of(frame)
    assert seen["line"] >= 3 and seen["floor"] >= 50 and seen["wall"] >= 700
    plain = bullet(center_line=False)
    try:
        plain.reset(CENTRE)
        assert classes_of(plain.frame())["line"] == 0
    finally:
        plain.close()


@pytest.mark.parametrize("preset", ["webots", "ours"])
def test_body_strip_is_the_raycasters_body_mask(preset: str) -> None:
    """(b)'s mount sees its blue body where the raycaster's body mask says (pixels more than half
    covered), within a few rim pixels; (a)'s never does."""
    for mount in ("body", "nobody"):
        w = bullet(mount=mount, preset=preset)
        try:
            t = FIGURE8
            cam = Camera(
                mount,
                t.walls,
                t.floor,
                t.floor_resolution,
                t.wall_height,
                geometry=camera_geometry(mount, preset),
            )
            expected = cam.body_mask > 0.5
            for pose in t.test_starts[:8]:
                w.reset(pose)
                body = pixel_classes(w.frame()) == CLASSES.index("body")
                if mount == "nobody":
                    assert not body.any()
                else:
                    assert expected.sum() > 100
                    assert np.sum(body != expected) <= 10
        finally:
            w.close()


def test_sensors_read_the_walls_from_the_body_surface(world: BulletWorld) -> None:
    """On the 8's vertical straight the side walls are 0.30 m from the center line: the side
    sensors read 0.30 - 0.08; on an open floor every sensor reads its 0.70 m maximum (the rays
    never hit the robot itself or the floor)."""
    world.reset((1.5, 1.1, math.pi / 2))
    s = world.sensors()
    assert s.shape == (8,) and s.dtype == np.float64
    assert s[2] == pytest.approx(0.22, abs=5e-4) and s[6] == pytest.approx(0.22, abs=5e-4)
    assert np.all((s >= 0.01) & (s <= 0.70))
    w = bullet(track=open_floor(4.0))
    try:
        w.reset((2.0, 2.0, 0.3))
        assert np.all(w.sensors() == 0.70)
    finally:
        w.close()


def test_open_floor_actions_are_the_papers() -> None:
    """Calibrated, the actions of a random sequence move as the paper says on average: 5.0 cm
    forward/back, 7.0 cm and 13.2 deg for a turn (right clockwise), within 1.5 % and 0.3 deg,
    each with a spread (the motion carried over from the action before) under 3 mm and 1 deg;
    a straight move goes along the heading (backward: against it)."""
    got = action_spread(WorldOptions("pybullet"), 200, seed=3)
    for name, travel, turn in (
        ("forward", 5.0, 0.0),
        ("turn right", 7.0, -13.2),
        ("turn left", 7.0, 13.2),
        ("backward", 5.0, 0.0),
    ):
        m = got[name]
        assert m["count"] >= 30
        assert m["travel_mean_cm"] == pytest.approx(travel, rel=0.015)
        assert m["turn_mean_deg"] == pytest.approx(turn, abs=0.3)
        assert 0 < m["travel_sd_cm"] < 0.3 and 0 < m["turn_sd_deg"] < 1.0
    w = bullet(track=open_floor(4.0))
    rng = np.random.default_rng(0)
    try:
        for action, sign in ((FORWARD, 1.0), (BACKWARD, -1.0)):
            w.reset((2.0, 2.0, 0.7))
            w.drive(action, rng)
            x, y, _ = w.pose
            along = (x - 2.0) * math.cos(0.7) + (y - 2.0) * math.sin(0.7)
            assert sign * along == pytest.approx(0.05, abs=0.003)
    finally:
        w.close()


def test_slip_draws_two_numbers_per_period_and_none_at_zero() -> None:
    """s = 0 draws nothing from the env's generator; s > 0 draws one factor per wheel every
    32 ms of simulated time (16 pairs an action) and changes the path."""
    exact, slippy = bullet(), bullet(slip=0.1)
    try:
        rng = np.random.default_rng(5)
        before = copy.deepcopy(rng.bit_generator.state)
        exact.reset(CENTRE)
        exact.drive(FORWARD, rng)
        assert rng.bit_generator.state == before
        reference = np.random.default_rng(5)
        for _ in range(STEPS_PER_ACTION // STEPS_PER_SLIP):
            reference.uniform(-0.1, 0.1, 2)
        slippy.reset(CENTRE)
        slippy.drive(FORWARD, rng)
        assert rng.bit_generator.state == reference.bit_generator.state
        assert slippy.pose != exact.pose
    finally:
        exact.close()
        slippy.close()


def test_collision_is_a_wall_contact_and_walls_hold() -> None:
    """Driving straight at a wall: no collision while the road ahead is clear, a collision on
    the action that reaches the wall and the next ones, and the body stays on the road."""
    w = bullet()
    rng = np.random.default_rng(0)
    try:
        w.reset((1.5, 1.0, -math.pi / 2))  # down the 8's vertical straight, into its bend
        ahead = w.sensors()[0]
        hits = [w.drive(FORWARD, rng) for _ in range(20)]
        first = hits.index(True)
        reach = math.ceil(ahead / 0.05) - 1  # the action whose 5 cm reach the wall
        assert reach - 1 <= first <= reach + 1
        assert not any(hits[:first]) and all(hits[first : first + 3])
        x, y, _ = w.pose
        assert FIGURE8.road.contains(Point(x, y))
        assert min(w.sensors()) <= 0.011
    finally:
        w.close()


def run(w: BulletWorld, rng: np.random.Generator, n: int) -> list[Any]:
    """n random actions: collided, pose, sensors and frame bytes per action."""
    out = []
    for _ in range(n):
        hit = w.drive(int(rng.integers(4)), rng)
        out.append((hit, w.pose, w.sensors().tobytes(), w.frame().tobytes()))
    return out


def test_same_seed_same_bits() -> None:
    a, b = bullet(slip=0.1), bullet(slip=0.1)
    try:
        a.reset(CENTRE)
        b.reset(CENTRE)
        assert run(a, np.random.default_rng(2), 40) == run(b, np.random.default_rng(2), 40)
    finally:
        a.close()
        b.close()


def test_state_restores_in_a_fresh_world_and_worlds_do_not_interfere() -> None:
    """N random actions (pressed against walls in many of them), a snapshot, M more; a brand-new
    world given the snapshot (after a history of its own) takes the same M, bit for bit, with
    and without the original round-tripping its state, while the two step in turn."""
    a, b = bullet(slip=0.1), bullet(slip=0.1)
    try:
        rng = np.random.default_rng(3)
        a.reset(CENTRE)
        hits = sum(h for h, *_ in run(a, rng, 120))
        assert hits >= 20  # the snapshot follows plenty of wall contacts
        snap = json.loads(json.dumps(a.state()))  # plain Python values
        saved = copy.deepcopy(rng.bit_generator.state)
        run(b, np.random.default_rng(99), 30)  # b's own history
        b.set_state(snap)
        rb = np.random.default_rng()
        rb.bit_generator.state = copy.deepcopy(saved)
        interleaved_a, interleaved_b = [], []
        for _ in range(40):
            interleaved_a += run(a, rng, 1)
            interleaved_b += run(b, rb, 1)
        assert interleaved_a == interleaved_b
        assert sum(h for h, *_ in interleaved_a) >= 3
        a.set_state(snap)  # the round trip the training loop makes at a checkpoint
        ra = np.random.default_rng()
        ra.bit_generator.state = copy.deepcopy(saved)
        assert run(a, ra, 40) == interleaved_a
    finally:
        a.close()
        b.close()


_CHILD = """
import json, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from test_bullet_world import bullet, run
data = json.loads(sys.stdin.read())
w = bullet(slip=0.1)
w.set_state(data["state"])
rng = np.random.default_rng()
rng.bit_generator.state = data["rng"]
print(json.dumps([[h, list(p), s.hex(), f.hex()] for h, p, s, f in run(w, rng, 20)]))
"""


def test_fresh_process_repeats_the_original() -> None:
    """A fresh process that set_state()s the saved values takes the original's path bit for
    bit (the resume of a killed run)."""
    a = bullet(slip=0.1)
    try:
        rng = np.random.default_rng(8)
        a.reset(FIGURE8.test_starts[11])
        run(a, rng, 60)
        data = {"state": a.state(), "rng": copy.deepcopy(rng.bit_generator.state)}
        here = [[h, list(p), s.hex(), f.hex()] for h, p, s, f in run(a, rng, 20)]
    finally:
        a.close()
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(Path(__file__).parent)],
        input=json.dumps(data),
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    assert json.loads(out.stdout.strip().splitlines()[-1]) == here


def test_a_pymunk_snapshot_is_refused(world: BulletWorld) -> None:
    with pytest.raises(DqnRobotError, match="pybullet"):
        world.set_state({"body": {}, "normals": []})


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    return float("nan")


@pytest.mark.slow
def test_thousands_of_resets_cost_no_memory() -> None:
    """3,000 resets, each followed by an action (many against a wall) and a frame: the process
    does not grow (resetSimulation + reloading, which leaks ~10 MB a reset, is never used)."""
    w = bullet()
    rng = np.random.default_rng(0)
    starts = FIGURE8.test_starts
    try:
        for k in range(300):  # warm the allocator
            w.reset(starts[k % len(starts)])
            w.drive(int(rng.integers(4)), rng)
        before = _rss_mb()
        for k in range(3000):
            w.reset(starts[k % len(starts)])
            w.drive(int(rng.integers(4)), rng)
            if k % 10 == 0:
                w.frame()
        assert _rss_mb() - before < 2.0
    finally:
        w.close()


def test_bench_world_reports_its_rates(world: BulletWorld) -> None:
    got = bench_world(world, CENTRE, 20)
    assert set(got) == {"steps_per_s", "drive_ms", "sensors_ms", "frame_ms", "resets"}
    assert got["steps_per_s"] > 0 and got["frame_ms"] > 0


def test_close_twice_is_harmless() -> None:
    w = bullet()
    w.close()
    w.close()
