"""The world seam (issue 35): the env over the World interface, the era's wheels and walls, and
the one table of what a config key meant before it existed (issue 37 item 6)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dqnrobot.actions import BACKWARD, FORWARD, TURN_LEFT, TURN_RIGHT
from dqnrobot.config import BEFORE_THE_KEY, FIELDS, FIRST_KEYS, load_config, paper_defaults
from dqnrobot.env import RobotEnv, make_env, world_options
from dqnrobot.env_state import restore, snapshot
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.record import config_mismatch, config_record
from dqnrobot.layout import CONFIG_JSON
from dqnrobot.world.camera import Camera
from dqnrobot.world.physics import Physics
from dqnrobot.world.pymunk_world import PymunkWorld
from dqnrobot.world.sensors import read_sensors

OPEN_FLOOR = np.zeros((0, 4))


def test_default_world_is_the_recipe_before_the_seam() -> None:
    """At the default keys the env's frames, sensors, poses and contacts are, bit for bit,
    those of the physics, camera and sensors composed as env.py did before the World interface."""
    env = RobotEnv()
    assert isinstance(env.world, PymunkWorld)
    track = env.track
    physics = Physics(track.walls, env.spec_robot)
    camera = Camera(
        "body",
        track.walls,
        track.floor,
        track.floor_resolution,
        track.wall_height,
        geometry=env.world.camera.geometry,
    )
    rng = np.random.default_rng(7)
    collisions = 0
    for episode in range(6):
        pose = track.test_starts[(5 * episode) % len(track.test_starts)]
        env.reset(seed=episode, options={"pose": pose})
        physics.reset(*pose)
        for _ in range(60):
            a = int(rng.integers(4))
            obs, _, terminated, _, info = env.step(a)
            hit = physics.step(a)
            x, y, h = physics.pose
            assert info["pose"] == (x, y, h) and info["collided"] == hit
            assert np.array_equal(obs, camera.render(x, y, h))
            sensors = read_sensors(physics.space, x, y, h, env.spec_robot.radius)
            assert info["sensors"] == tuple(sensors.tolist())
            if terminated:
                collisions += 1
                break
    assert collisions >= 2  # the sequence reached walls, so contacts were compared too


def test_exact_wheels_draw_no_random_numbers() -> None:
    env = RobotEnv()
    env.reset(seed=3, options={"start": "test", "index": 0})
    before = json.dumps(env.np_random.bit_generator.state)
    for a in (FORWARD, TURN_LEFT, TURN_RIGHT, BACKWARD):
        env.step(a)
    assert json.dumps(env.np_random.bit_generator.state) == before


def _open_floor_moves(slip: float, action: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    physics = Physics(OPEN_FLOOR, wheel_slip=slip)
    rng = np.random.default_rng(0)
    travel, turn = [], []
    for _ in range(n):
        physics.reset(0.0, 0.0, 0.0)
        physics.step(action, rng=rng)
        x, y, h = physics.pose
        travel.append(math.hypot(x, y) * 100)
        turn.append(math.degrees(h))
    return np.array(travel), np.array(turn)


def test_slip_spreads_each_action_about_the_paper_motion() -> None:
    for action, distance, angle in ((FORWARD, 5.0, 0.0), (TURN_LEFT, 6.985, 13.2)):
        exact_d, exact_a = _open_floor_moves(0.0, action, 2)
        assert exact_d.std() == 0.0 and exact_d[0] == pytest.approx(distance, abs=1e-3)
        assert exact_a[0] == pytest.approx(angle, abs=1e-9)
        d, a = _open_floor_moves(0.1, action, 400)
        # 16 independent draws per wheel and action average out: the mean stays, a spread shows
        assert d.mean() == pytest.approx(distance, abs=0.02)
        assert a.mean() == pytest.approx(angle, abs=0.1)
        assert 0.02 < d.std() < 0.15 and 0.2 < a.std() < 1.0


def test_slip_is_drawn_per_32_ms_per_wheel() -> None:
    physics = Physics(OPEN_FLOOR, wheel_slip=0.1)
    physics.reset(0.0, 0.0, 0.0)
    rng = np.random.default_rng(11)
    physics.step(FORWARD, rng=rng)
    ref = np.random.default_rng(11)
    ref.uniform(-0.1, 0.1, (16, 2))  # 0.5 s in 16 pieces of 31.25 ms, two wheels each
    assert rng.bit_generator.state == ref.bit_generator.state
    with pytest.raises(ValueError, match="rng"):
        physics.step(FORWARD)


def test_a_stopping_wall_holds_the_robot_where_a_sliding_one_lets_it_go() -> None:
    """Driving at 30 degrees into a wall: sliding, the robot moves on along it; stopping
    (Webots' kinematics mode), it stays where it touched, while backing away still works."""
    wall = np.array([[1.0, -5.0, 1.0, 5.0]])
    along = {}
    for contact in ("slide", "stop"):
        physics = Physics(wall, wall_contact=contact)
        physics.reset(0.9, 0.0, math.radians(30))
        touched_at = None
        for _ in range(8):
            if physics.step(FORWARD) and touched_at is None:
                touched_at = physics.pose
        assert touched_at is not None
        x, y, _ = physics.pose
        assert x <= 1.0 - 0.08 + 1e-3  # never through the wall
        along[contact] = y - touched_at[1]
        physics.step(BACKWARD)
        assert physics.pose[0] < x - 0.02  # away from the wall
    assert along["slide"] > 0.1  # six more actions of 5 cm, half of each along the wall
    assert abs(along["stop"]) < 0.01


def test_era_wheels_snapshot_repeats_the_rest_of_the_episode() -> None:
    kw = {"wheel_slip": 0.1, "wall_contact": "stop"}
    env = make_env(max_steps=400, **kw)
    env.reset(seed=5)
    rng = np.random.default_rng(2)
    actions = [int(a) for a in rng.integers(4, size=120)]
    for a in actions[:60]:
        *_, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset(options={"start": "recover"})
    state = snapshot(env)
    other = make_env(max_steps=400, **kw)
    restore(other, state)
    for a in actions[60:]:
        o1, r1, t1, tr1, i1 = env.step(a)
        o2, r2, t2, tr2, i2 = other.step(a)
        assert np.array_equal(o1, o2) and (r1, t1, i1["pose"]) == (r2, t2, i2["pose"])
        if t1 or tr1:
            env.reset(options={"start": "recover"})
            other.reset(options={"start": "recover"})


def test_world_keys_are_checked_once_with_a_clear_line() -> None:
    c = load_config("method-d", overrides=["wheel_slip=0.1", "wall_contact=stop"])
    assert (c.world, c.wheel_slip, c.wall_contact) == ("pymunk", 0.1, "stop")
    for bad, words in (
        ("world=webots", "world = 'webots'; choose one of pymunk, pybullet"),
        ("wheel_slip=0.9", "wheel_slip = 0.9 is out of range"),
        ("wall_contact=bounce", "wall_contact = 'bounce'; choose one of slide, stop"),
    ):
        with pytest.raises(DqnRobotError, match=words):
            load_config("method-d", overrides=[bad])
    with pytest.raises(DqnRobotError, match="wheel_slip must be in"):
        RobotEnv(wheel_slip=-0.1)


def test_every_key_is_a_first_key_or_says_what_it_meant_before() -> None:
    assert set(FIELDS) == set(FIRST_KEYS) | set(BEFORE_THE_KEY)
    assert not set(FIRST_KEYS) & set(BEFORE_THE_KEY)


@pytest.mark.parametrize("key", sorted(BEFORE_THE_KEY))
def test_a_config_json_without_a_key_resumes_in_the_world_it_was_trained_in(
    key: str, tmp_path
) -> None:
    """A run folder whose config.json predates ``key``: the env builds its world with the
    key's value before it existed, and the run matches a config that asks for that value and
    no other (so it resumes, or counts as finished, only as what it was)."""
    before = BEFORE_THE_KEY[key]
    # a config as it ran: today's defaults with the key at its old meaning, then the key dropped
    ran = {**paper_defaults(), key: before}
    if key == "camera_preset":
        ran.update({k: BEFORE_THE_KEY[k] for k in BEFORE_THE_KEY if "camera" in k})
    old = {k: v for k, v in ran.items() if k != key}
    assert world_options(old) == world_options(ran)
    rdir = tmp_path / "seed-0"
    rdir.mkdir()
    (rdir / CONFIG_JSON).write_text(json.dumps(config_record(old, "method-d", 0, None)))
    assert config_mismatch(rdir, ran, 0) is None
    other = _another_value(key, before)
    mismatch = config_mismatch(rdir, {**ran, key: other}, 0)
    assert mismatch is not None and key in mismatch


def _another_value(key: str, value: object) -> object:
    if isinstance(value, bool):
        return not value
    if isinstance(value, float):
        return value + 0.01
    choices = {
        "camera_preset": "webots",
        "restart_heading": "four",
        "reuse_measure": "probe",
        "world": "pybullet",
        "wall_contact": "stop",
    }
    return choices[key]
