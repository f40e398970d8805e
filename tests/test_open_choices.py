"""The config keys of the choices the paper leaves open (issue: the replication study): each one
changes what it names, and its default is today's behaviour."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from engines import FAST_PRECISIONS
from gymnasium.utils.env_checker import check_env

from dqnrobot.config import CAMERA_PRESETS, load_config
from dqnrobot.env import RobotEnv, world_options
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.envs import make_run_env
from dqnrobot.world.camera import BODY_RGB, mount_geometry
from dqnrobot.world.physics import FORWARD, TURN_LEFT


def test_defaults_are_the_decided_values() -> None:
    # issue 14: where the paper is silent, its likely software (docs/paper.md)
    c = load_config("method-b")
    assert (c.far_distance, c.collision_terminal, c.restart_heading) == (0.12, True, "four")
    assert (c.center_line, c.camera_noise, c.actuator_noise) == (True, 0.0, 0.0)
    assert (c.gamma, c.learning_rate, c.rmsprop_alpha, c.rmsprop_eps) == (0.99, 2.5e-4, 0.95, 0.01)
    assert (c.rmsprop_momentum, c.rmsprop_centered) == (0.0, False)  # [15]'s plain RMSProp
    assert (c.probe_starts, c.reuse_measure, c.loss) == (True, "test", "mse")
    # the "webots" preset is exactly the camera the defaults describe
    assert c.camera_preset == "webots"
    assert {k: getattr(c, k) for k in CAMERA_PRESETS["webots"]} == CAMERA_PRESETS["webots"]
    geo = world_options(c)["camera_geometry"]
    assert (geo.hfov_deg, geo.horizon_row, geo.height, geo.forward) == (45.0, 15.0, 0.145, -0.06)
    # mount_geometry's own mounts stay the first reading, "ours"; a run's config.json without
    # the camera or restart keys (made before they existed) ran with it and restarts "road"
    old = load_config("method-b", overrides=["camera_preset=ours"])
    assert world_options(old)["camera_geometry"] == mount_geometry("body")
    bare = world_options({"camera": "body"})
    assert bare["camera_geometry"] == mount_geometry("body") and bare["restart_heading"] == "road"


def test_a_preset_sets_the_camera_keys_and_a_key_beside_it_wins() -> None:
    c = load_config("method-a", overrides=["camera_preset=webots"])
    assert c.camera_hfov_deg == 45.0 and c.camera_horizon_row == 15.0
    c = load_config("method-a", overrides=["camera_preset=webots", "camera_hfov_deg=50"])
    assert c.camera_hfov_deg == 50.0 and c.camera_horizon_row == 15.0
    # a later preset replaces an earlier key again: layers apply in order
    c = load_config("method-a", overrides=["camera_hfov_deg=50", "camera_preset=webots"])
    assert c.camera_hfov_deg == 45.0


@pytest.mark.parametrize(
    ("item", "says"),
    [
        ("camera_preset=fisheye", "camera_preset = 'fisheye'"),
        ("body_camera_height=0.2", "body_camera_height = 0.2 is out of range"),
        ("nobody_camera_forward=0.1", "nobody_camera_forward = 0.1 is out of range"),
        ("far_distance=0.9", "far_distance = 0.9 is out of range"),
        ("restart_heading=north", "restart_heading = 'north'; choose one of road, four, random"),
        ("camera_noise=-0.1", "camera_noise = -0.1 is out of range"),
        ("rmsprop_momentum=1.0", "rmsprop_momentum = 1.0 is out of range"),
    ],
)
def test_bad_values_are_refused_naming_the_key(item: str, says: str) -> None:
    with pytest.raises(DqnRobotError, match=None) as e:
        load_config("method-b", overrides=[item])
    assert says in str(e.value)


def test_probe_reuse_needs_the_probe() -> None:
    with pytest.raises(DqnRobotError, match="reuse_measure"):
        load_config("method-g", overrides=["probe_starts=false"])
    assert load_config("method-g").reuse_measure == "probe"


def test_far_distance_moves_the_plus_ten() -> None:
    # centred on the concave course's long left side, facing up: the side sensors read
    # 0.30 - 0.08 = 0.22 m
    rewards = {}
    for far in (0.12, 0.25):
        env = RobotEnv("concave", far_distance=far)
        env.reset(options={"pose": (0.35, 1.5, 0.5 * math.pi)})
        rewards[far] = env.step(FORWARD)[1]
    assert rewards == {0.12: 10.0, 0.25: 0.0}


def _poses_after_recovery(env: RobotEnv, seeds: int) -> list[tuple[float, float, float]]:
    """Drive into the wall once per seed, then restart: the pose each recovery restarts from."""
    poses = []
    for seed in range(seeds):
        env.reset(seed=seed, options={"pose": (2.05, 1.5, -0.4)})
        term = False
        while not term:
            _, _, term, _, info = env.step(FORWARD)
        _, info = env.reset(options={"start": "recover"})
        poses.append(info["pose"])
    return poses


def test_random_restart_heading_is_any_direction() -> None:
    env = RobotEnv(restart_heading="random")
    offsets = []
    for x, y, h in _poses_after_recovery(env, 8):
        _, _, tangent, _ = env.track.nearest(x, y)
        offsets.append(abs(math.sin(h - tangent)))
    # "road" gives sin = 0 every time; a uniform heading almost never does
    assert max(offsets) > 0.3 and sum(o > 1e-6 for o in offsets) == 8


def test_four_restart_headings_are_the_training_starts_directions() -> None:
    env = RobotEnv(restart_heading="four")
    headings = {round(math.degrees(h)) % 360 for _, _, h in _poses_after_recovery(env, 12)}
    # up/down/left/right only, and more than the two a road direction gives
    assert headings <= {0, 90, 180, 270} and len(headings) >= 3


def test_without_the_center_line_no_pixel_is_white() -> None:
    with_line = RobotEnv()
    without = RobotEnv(center_line=False)
    pose = {"pose": (1.2, 1.5, 0.0)}  # looking along the line
    a, _ = with_line.reset(options=pose)
    b, _ = without.reset(options=pose)
    # white is 255 in every channel; the floor is 128 and the body (30, 60, 210)
    assert a.min(axis=2).max() == 255 and b.min(axis=2).max() <= 128
    assert (a != b).any()


def test_camera_noise_is_seeded_and_of_the_asked_size() -> None:
    clean, _ = RobotEnv().reset(seed=3, options={"pose": (1.2, 1.5, 0.0)})
    env = RobotEnv(camera_noise=0.05)
    a, _ = env.reset(seed=3, options={"pose": (1.2, 1.5, 0.0)})
    b, _ = RobotEnv(camera_noise=0.05).reset(seed=3, options={"pose": (1.2, 1.5, 0.0)})
    assert (a == b).all()  # same seed, same noise
    diff = a.astype(float) - clean
    inside = (clean > 20) & (clean < 235)  # away from the clipping at 0 and 255
    assert diff[inside].std() == pytest.approx(0.05 * 255, rel=0.15)


def test_actuator_noise_scales_distance_and_angle() -> None:
    travelled, turned = [], []
    env = RobotEnv(actuator_noise=0.1)
    env.reset(seed=0, options={"pose": (1.2, 1.5, 0.0)})
    for _ in range(30):
        x0, y0, h0 = env.physics.pose
        env.step(FORWARD)
        x1, y1, _ = env.physics.pose
        travelled.append(math.hypot(x1 - x0, y1 - y0))
        env.reset(options={"pose": (1.2, 1.5, 0.0)})
        env.step(TURN_LEFT)
        turned.append(math.degrees(env.physics.pose[2]))
        env.reset(options={"pose": (1.2, 1.5, 0.0)})
    travelled, turned = np.array(travelled), np.array(turned)
    assert travelled.mean() == pytest.approx(0.05, rel=0.08)
    assert travelled.std() == pytest.approx(0.005, rel=0.5)  # 10 % of 5 cm
    assert turned.mean() == pytest.approx(13.2, rel=0.08) and turned.std() > 0.5
    exact = RobotEnv()
    exact.reset(options={"pose": (1.2, 1.5, 0.0)})
    exact.step(FORWARD)
    assert exact.physics.pose[0] - 1.2 == pytest.approx(0.05, abs=1e-3)


def test_the_webots_preset_sees_the_body_from_behind_and_the_other_mount_does_not() -> None:
    c = {**CAMERA_PRESETS["webots"], "camera": "body"}
    body = make_run_env(c, 10).unwrapped
    nobody = make_run_env({**c, "camera": "nobody"}, 10).unwrapped
    assert body.camera.geometry.forward == -0.06 and body.camera.geometry.hfov_deg == 45.0
    assert body.camera.geometry.tilt_deg == pytest.approx(0.0)  # level
    mask = body.camera.body_mask
    rows = np.flatnonzero(mask.max(axis=1) > 0)
    assert rows.min() >= 24 and rows.max() == 29  # a strip at the bottom
    assert mask.sum() > 2 * mount_geometry("body").body_rows_at_centre  # wider than ours
    assert nobody.camera.body_mask.sum() == 0
    frame = body.camera.render(1.2, 1.5, 0.0)
    assert (frame[29, 25] == np.array(BODY_RGB)).all()


def test_check_env_passes_with_every_knob_turned() -> None:
    env = RobotEnv(
        camera_geometry=mount_geometry("body", hfov_deg=45.0, horizon_row=15.0, forward=-0.06),
        far_distance=0.2,
        restart_heading="random",
        center_line=False,
        camera_noise=0.02,
        actuator_noise=0.05,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)


@pytest.mark.parametrize("precision", [*FAST_PRECISIONS, "fp32"])
def test_graves_style_rmsprop_runs_torchs_step_not_the_plain_kernel(precision: str) -> None:
    """Momentum and centring exist only in torch's RMSprop: every step must be torch's (the
    one-pass kernels compute the plain update only), so its momentum buffer moves each step."""
    import torch

    from dqnrobot.agent.learner import DQNLearner
    from dqnrobot.agent.replay import Batch

    config = load_config(
        "method-b",
        overrides=[f"precision={precision}", "rmsprop_momentum=0.9", "rmsprop_centered=true"],
    )
    learner = DQNLearner(config, seed=0)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (34, 30, 50), dtype=np.uint8)
    obs = np.stack([frames[i : i + 2] for i in range(32)])
    batch = Batch(
        obs,
        rng.integers(4, size=32),
        rng.choice([-20.0, 0.0, 10.0], 32).astype(np.float32),
        np.stack([frames[i + 1 : i + 3] for i in range(32)]),
        np.zeros(32, np.float32),
        np.arange(32),
    )
    opt = learner.engine.optimizer
    buffers = []
    for _ in range(4):
        learner.update(batch)
        state = next(iter(opt.state.values()))
        assert {"momentum_buffer", "grad_avg"} <= set(state)
        buffers.append(state["momentum_buffer"].clone())
    for before, after in zip(buffers, buffers[1:], strict=False):
        assert not torch.equal(before, after)
