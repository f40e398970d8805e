"""``dqnrobot bench env``: how fast the world runs, single thread, and where the time goes.

Rates are per second of this process's CPU time (``time.process_time``) with OpenCV held to one
thread, so that other work on a shared machine does not distort them; the wall-clock rate of the
main measurement is printed beside it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, cast

import cv2
import numpy as np

from dqnrobot.config import load_config
from dqnrobot.env import RobotEnv
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.envs import make_run_env
from dqnrobot.world.sensors import read_sensors

#: The paper's protocol is 260,000 steps per run; at this rate the world costs ~2 min of it.
TARGET_STEPS_PER_S = 2000.0
#: The 3D world (issue 35): at this rate a run there takes at most ~1.3x as long as in ours.
TARGET_3D_STEPS_PER_S = 200.0


def _rate(n: int, fn: Callable[[int], Any]) -> float:
    """Calls per second of ``fn(i)`` over ``n`` calls."""
    t0 = time.process_time()
    for i in range(n):
        fn(i)
    return n / (time.process_time() - t0)


def _drive(env: Any, steps: int, seed: int) -> tuple[float, float, int]:
    """(CPU, wall) env steps per second of a random policy, and its number of resets.

    The policy restarts by recovery after each collision (as learning does), so the rate
    includes the resets: about one per 25 steps, far more often than a trained policy.
    """
    actions = np.random.default_rng(seed).integers(0, 4, steps)
    env.reset(seed=seed)
    resets = 0
    t0, w0 = time.process_time(), time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(int(a))
        if terminated or truncated:
            env.reset(options={"start": "recover"})
            resets += 1
    return steps / (time.process_time() - t0), steps / (time.perf_counter() - w0), resets


def bench_env(steps: int = 3000, world: str = "pymunk") -> dict[str, float]:
    """Measure env steps/s (physics + sensors + camera) and its parts, and render frames/s.

    Args:
        steps: env steps of the main measurement (the parts use the same count).
        world: ``"pymunk"`` (ours: the keys below), ``"pybullet"`` (the 3D world: the keys of
            :func:`bench_3d`, prefixed ``3d_``) or ``"both"``.

    Returns:
        a dict of rates per CPU second: ``env_steps_per_s`` (RobotEnv under a random policy,
        resets included; ``env_steps_wall_per_s`` the same per wall second, ``resets_in_run``
        how many), ``paper_env_steps_per_s`` (make_env: + gray + frame stack),
        ``env_steps_no_reset_per_s``, ``reset_per_s``, ``physics_per_s``,
        ``space_rebuild_per_s``, ``sensors_per_s``, ``camera_frames_per_s``, ``offset_per_s``,
        ``render_frames_per_s``; printed too.
    """
    if world not in ("pymunk", "pybullet", "both"):
        raise DqnRobotError(f"--world must be pymunk, pybullet or both, got {world!r}")
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        out = _bench(steps) if world != "pybullet" else {}
        if world != "pymunk":
            out.update({f"3d_{k}": v for k, v in bench_3d(max(1, steps // 3)).items()})
        return out
    finally:
        cv2.setNumThreads(threads)


def bench_3d(steps: int = 1000) -> dict[str, float]:
    """The pybullet world's rates: the paper env (``world = "pybullet"``, gray + frame stack)
    under a random policy with its recoveries, and the world's own parts per call.

    Args:
        steps: env steps to time (the world's parts use the same count).

    Returns:
        ``env_steps_per_s`` (per CPU second), ``env_steps_wall_per_s``, and from
        :func:`dqnrobot.world.bullet.bench_world` ``world_steps_per_s``, ``drive_ms``,
        ``sensors_ms``, ``frame_ms``; printed too, with the target.
    """
    from dqnrobot.world.bullet import bench_world

    env = make_run_env(load_config("method-d", overrides=["world=pybullet"]), 1000)
    out: dict[str, float] = {}
    out["env_steps_per_s"], out["env_steps_wall_per_s"], _ = _drive(env, steps, seed=0)
    robot = cast(RobotEnv, env.unwrapped)
    parts = bench_world(robot.world, robot.track.train_starts[0], steps)
    out["world_steps_per_s"] = parts["steps_per_s"]
    for key in ("drive_ms", "sensors_ms", "frame_ms"):
        out[key] = parts[key]
    env.close()
    for key, value in out.items():
        print(f"3d {key:23s} {value:10.2f}")
    verdict = "meets" if out["env_steps_per_s"] >= TARGET_3D_STEPS_PER_S else "is below"
    print(f"3d env steps/s {verdict} the target of {TARGET_3D_STEPS_PER_S:.0f}")
    return out


def _bench(steps: int) -> dict[str, float]:
    env = RobotEnv("figure8", camera="body", render_mode="rgb_array")
    out: dict[str, float] = {}
    out["env_steps_per_s"], wall, resets = _drive(env, steps, seed=0)
    out["env_steps_wall_per_s"] = wall
    out["resets_in_run"] = float(resets)
    paper_env = make_run_env(load_config("method-d"), 1000)  # the paper's camera and rules
    out["paper_env_steps_per_s"], _, _ = _drive(paper_env, steps, seed=0)

    x, y, h = env.track.train_starts[0]
    env.reset(options={"pose": (x, y, h)})
    # forward/backward pairs in the open crossing: stepping without resets (a trained policy)
    out["env_steps_no_reset_per_s"] = _rate(steps, lambda i: env.step(0 if i % 2 == 0 else 3))
    out["reset_per_s"] = _rate(max(1, steps // 20), lambda i: env.reset(options={"start": "train"}))
    physics = env.physics
    x, y, h = env.track.train_starts[0]
    physics.reset(x, y, h)
    # forward/backward pairs keep the robot in the open crossing, away from walls
    out["physics_per_s"] = _rate(steps, lambda i: physics.step(0 if i % 2 == 0 else 3))
    out["space_rebuild_per_s"] = _rate(max(1, steps // 20), lambda i: physics.reset(x, y, h))
    space, r = physics.space, physics.spec.radius
    out["sensors_per_s"] = _rate(steps, lambda i: read_sensors(space, x, y, h + 1e-3 * i, r))
    cam = env.camera
    out["camera_frames_per_s"] = _rate(steps, lambda i: cam.render(x, y, h + 1e-3 * i))
    out["offset_per_s"] = _rate(steps, lambda i: env.track.offset(x + 1e-5 * i, y))
    env.reset(seed=0)
    for _ in range(50):
        env.step(0 if env.steps % 2 == 0 else 3)
    out["render_frames_per_s"] = _rate(max(1, steps // 10), lambda i: env.render())

    for key, value in out.items():
        print(f"{key:26s} {value:10.0f}")
    verdict = "meets" if out["env_steps_per_s"] >= TARGET_STEPS_PER_S else "is below"
    print(f"env steps/s {verdict} the target of {TARGET_STEPS_PER_S:.0f}")
    return out
