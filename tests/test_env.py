"""The gymnasium env: API conformance, rewards, starts, recovery, snapshots and rendering."""

from __future__ import annotations

import io
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import dqnrobot  # noqa: F401  (registers the ids)
from dqnrobot.actions import BACKWARD, FORWARD, TURN_LEFT
from dqnrobot.config import paper_defaults
from dqnrobot.env import FAR_DISTANCE, RECOVER_TOLERANCE, RobotEnv, make_env
from dqnrobot.env_state import restore, snapshot
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.envs import make_run_env


def test_check_env_raw_and_wrapped() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # check_env warns that a wrapped env is not unwrapped
        check_env(RobotEnv(render_mode="rgb_array"), skip_render_check=False)
        check_env(make_env(max_steps=50), skip_render_check=True)


def test_spaces_and_paper_state() -> None:
    env = RobotEnv()
    obs, info = env.reset(seed=0)
    assert obs.shape == (30, 50, 3) and obs.dtype == np.uint8
    assert set(info) == {"pose", "sensors", "collided", "far", "offset"}
    assert len(info["sensors"]) == 8 and all(0.01 <= s <= 0.70 for s in info["sensors"])
    wrapped = make_env(camera="nobody", max_steps=300)
    obs, _ = wrapped.reset(seed=0)
    assert obs.shape == (2, 30, 50) and obs.dtype == np.uint8
    assert np.array_equal(obs[0], obs[1])  # at reset both frames are the first one
    nxt, *_ = wrapped.step(FORWARD)
    assert np.array_equal(nxt[0], obs[1])  # obs[0] is phi_{t-1}, obs[-1] the newest frame
    assert not np.array_equal(nxt[1], nxt[0])


def test_registered_ids_are_the_world_a_run_trains_in() -> None:
    env = gym.make("dqnrobot/Figure8-v0", camera="nobody", max_episode_steps=300)
    ref = make_run_env({**paper_defaults(), "camera": "nobody"}, 300)
    robot = env.unwrapped
    assert robot.restart_heading == paper_defaults()["restart_heading"] == "four"
    assert robot.camera.geometry.hfov_deg == paper_defaults()["camera_hfov_deg"]
    # RobotEnv's own defaults are the same world (make_env's too); a keyword overrides them
    assert make_env(camera="nobody").unwrapped.restart_heading == "four"
    assert (
        gym.make("dqnrobot/Figure8-v0", restart_heading="road").unwrapped.restart_heading == "road"
    )
    a, _ = env.reset(seed=3)
    b, _ = ref.reset(seed=3)
    assert a.shape == (2, 30, 50) and np.array_equal(a, b)
    for act in (FORWARD, TURN_LEFT, FORWARD):
        a, ra, *_ = env.step(act)
        b, rb, *_ = ref.step(act)
        assert np.array_equal(a, b) and ra == rb
    concave = gym.make("dqnrobot/Concave-v0", max_episode_steps=5)
    obs, info = concave.reset(options={"start": "train", "index": 0})
    assert info["pose"] == pytest.approx((1.5, 0.35, 0.0))
    truncated = [concave.step(FORWARD)[3] for _ in range(5)]
    assert truncated == [False] * 4 + [True]


def test_robot_env_defaults_are_the_registered_world() -> None:
    for camera in ("body", "nobody"):
        own = RobotEnv(camera=camera)
        made = gym.make("dqnrobot/Figure8-v0", camera=camera).unwrapped
        paper = make_run_env({**paper_defaults(), "camera": camera}, 10).unwrapped
        for env in (made, paper):
            assert own.camera.geometry == env.camera.geometry
            for key in ("far_distance", "restart_heading", "camera_noise", "actuator_noise"):
                assert getattr(own, key) == getattr(env, key), key
        a, _ = own.reset(seed=4)
        b, _ = paper.reset(seed=4)
        assert np.array_equal(a, b)


def test_only_the_time_limit_truncates() -> None:
    # RobotEnv itself never truncates; gymnasium.make's cap is not held to any cap of its own
    env = RobotEnv()
    env.reset(options={"pose": (1.5, 1.5, 0.0)})
    assert not any(env.step(FORWARD if i % 2 == 0 else BACKWARD)[3] for i in range(1200))
    long = gym.make("dqnrobot/Figure8-v0", max_episode_steps=1500)
    long.reset(options={"pose": (1.5, 1.5, 0.0)})
    truncated = [long.step(FORWARD if i % 2 == 0 else BACKWARD)[3] for i in range(1500)]
    assert truncated == [False] * 1499 + [True]


def test_same_seed_same_observations() -> None:
    runs = []
    for _ in range(2):
        env = make_env(max_steps=1000)
        obs, _ = env.reset(seed=7)
        frames = [obs]
        rng = np.random.default_rng(7)
        for a in rng.integers(0, 3, 40):
            obs, _, term, _, _ = env.step(int(a))
            frames.append(obs)
            if term:
                obs, _ = env.reset(options={"start": "recover"})
                frames.append(obs)
        runs.append(np.stack(frames))
    assert np.array_equal(runs[0], runs[1])


def test_rewards() -> None:
    env = RobotEnv()
    # centred on the bottom-left end of the horizontal straight, facing east: far from walls
    env.reset(options={"pose": (1.2, 1.5, 0.0)})
    _, r, term, trunc, info = env.step(FORWARD)
    assert (r, term, trunc, info["far"], info["collided"]) == (10.0, False, False, True, False)
    assert min(info["sensors"]) >= FAR_DISTANCE and info["offset"] < 1e-9
    _, r, *_ = env.step(BACKWARD)
    assert r == -10.0  # backward beats "far"
    # 0.15 m off the line: the near side sensor reads 0.07 < 0.12 -> not far, reward 0
    concave = RobotEnv("concave")
    concave.reset(options={"pose": (0.5, 1.5, 0.5 * math.pi)})  # the long left side
    _, r, _, _, info = concave.step(FORWARD)
    assert r == 0.0 and not info["far"] and info["offset"] == pytest.approx(0.15)
    # drive into the wall: -20 and terminated
    env.reset(options={"pose": (1.5, 1.0, 0.0)})
    for _ in range(10):
        _, r, term, _, info = env.step(FORWARD)
        if term:
            break
    assert term and r == -20.0 and info["collided"]
    # backing into a wall is a collision, not a backward penalty
    env.reset(options={"pose": (1.5, 1.0, math.pi)})
    rewards = [env.step(BACKWARD)[1] for _ in range(6)]
    assert rewards[0] == -10.0 and rewards[-1] == -20.0


def test_start_options() -> None:
    env = RobotEnv()
    _, info = env.reset(options={"start": "test", "index": 9})
    assert info["pose"] == pytest.approx((2.438909, 2.438909, math.radians(45)))
    seen = {tuple(env.reset(seed=s)[1]["pose"]) for s in range(20)}
    assert len(seen) == 4 and all(p[:2] == (1.5, 1.5) for p in seen)
    tests = {env.reset(options={"start": "test"})[1]["pose"] for _ in range(60)}
    assert len(tests) > 12
    bad = [
        ({"start": "middle"}, "'start' must be one of"),
        ({"start": "train", "index": 4}, "'index' must be an int in 0..3"),
        ({"start": "test", "index": -1}, "0..23"),
        ({"where": 1}, "unknown reset option 'where'"),
        ({"pose": (1, 2)}, "'pose' must be"),
        ({"start": "recover", "index": 0}, "'index' does not apply"),
    ]
    for options, message in bad:
        with pytest.raises(DqnRobotError, match=message):
            env.reset(options=options)
    with pytest.raises(DqnRobotError, match="unknown course"):
        RobotEnv(track="nowhere")
    with pytest.raises(DqnRobotError, match="render_mode"):
        RobotEnv(render_mode="human")


def test_recover_backs_up_to_the_line_and_faces_along_the_road() -> None:
    env = RobotEnv(restart_heading="road")
    flips = set()
    for seed in range(6):
        # inside the top-right loop, heading out at 60 deg to the road: hits the outer wall
        env.reset(seed=seed, options={"pose": (2.05, 1.5, -0.4)})
        term = False
        while not term:
            _, _, term, _, info = env.step(FORWARD)
        hit = info["pose"]
        _, info = env.reset(options={"start": "recover"})
        assert env.recover_steps > 0  # it drove backwards, physically
        x, y, h = info["pose"]
        assert info["offset"] < RECOVER_TOLERANCE and not info["collided"]
        assert math.hypot(x - hit[0], y - hit[1]) < 0.05 * env.recover_steps + 0.005
        _, _, tangent, _ = env.track.nearest(x, y)
        assert abs(math.sin(h - tangent)) < 1e-9  # along the road, one of its two directions
        flips.add(round(math.cos(h - tangent)))
        # the next episode starts from there without touching anything
        assert not env.step(FORWARD)[4]["collided"]
    assert flips == {-1, 1}


def test_recover_when_stuck_places_on_the_line() -> None:
    env = RobotEnv("concave")
    # on the bottom straight (y = 0.35), heading west, parallel to the south wall (y = 0.05)
    # and touching it: backing up never brings it closer to the line
    env.reset(options={"pose": (1.5, 0.1299, math.pi)})
    assert env.step(FORWARD)[4]["collided"]
    _, info = env.reset(options={"start": "recover"})
    assert env.recover_steps == 1 and info["offset"] < 1e-9
    assert info["pose"][:2] == pytest.approx((1.5, 0.35), abs=1e-3)  # forward, then back


@pytest.mark.parametrize(
    "restart_heading",
    [
        "road",
        pytest.param(
            "four",
            marks=pytest.mark.xfail(
                strict=True,
                reason="restore rebuilds the pymunk space; the original's, used since the "
                "episode began, resolves the next wall contact differently (3 mm here)",
            ),
        ),
    ],
)
def test_snapshot_restore_is_bit_identical_through_torch_save(restart_heading: str) -> None:
    env = make_env(max_steps=1000, restart_heading=restart_heading)
    env.reset(seed=11)
    rng = np.random.default_rng(11)
    for a in rng.integers(0, 3, 25):
        if env.step(int(a))[2]:
            env.reset(options={"start": "recover"})
    buf = io.BytesIO()
    torch.save(snapshot(env), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    fresh = make_env(max_steps=1000, restart_heading=restart_heading)
    restore(fresh, state)

    def play(e: gym.Env) -> list:
        out = []
        r = np.random.default_rng(5)
        for a in r.integers(0, 4, 200):
            obs, rew, term, trunc, info = e.step(int(a))
            out.append((obs.tobytes(), rew, term, trunc, info["pose"], info["sensors"]))
            if term or trunc:
                obs, info = e.reset(options={"start": "recover"})
                out.append((obs.tobytes(), info["pose"]))
        return out

    first, second = play(env), play(fresh)
    assert len(first) >= 200 and first == second
    assert any(step[2] for step in first if len(step) > 2)  # the run included a collision
    with pytest.raises(DqnRobotError, match="do not match"):
        restore(RobotEnv(), state)


def test_render_top_down() -> None:
    env = RobotEnv(render_mode="rgb_array")
    env.reset(options={"pose": (1.2, 1.5, 0.0)})
    for _ in range(6):
        env.step(FORWARD)
    img = env.render()
    assert img.shape == (400, 400, 3) and img.dtype == np.uint8
    s = 400 / 3.0
    x, y, _ = env.physics.pose
    # the blue disc just behind its centre (the white heading mark points ahead)
    col, row = round((x - 0.04) * s), round(400 - y * s)
    r, g, b = img[row, col]
    assert b > 150 and r < 80
    # the trail (reddish) at its start
    r, g, b = img[round(400 - 1.5 * s), round(1.21 * s)]
    assert r > 180 and b < 100
    # walls are black: the outer wall of the top-right loop at (2.05 + 0.85, 2.05)
    assert img[round(400 - 2.05 * s), round(2.9 * s) - 1 : round(2.9 * s) + 2].min() < 40
    assert RobotEnv().render() is None
