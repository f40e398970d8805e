"""A run's environment: its config's world keys -> ``make_env``. The one place that maps the
config (or a run's config.json) onto the world, so training, the probe, Experiment 2 and the
videos all see the course through the same camera and rules."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym

from dqnrobot.config import Config


def world_options(config: Config | Mapping[str, Any]) -> dict[str, Any]:
    """RobotEnv's keyword settings from a config.

    Args:
        config: a Config, or the ``config`` object of a run's config.json (a key it lacks, from
            a run older than that key, takes RobotEnv's default: the value it ran with).
    """
    from dqnrobot.world.camera import mount_geometry

    c = config.to_dict() if isinstance(config, Config) else dict(config)
    mount = c.get("camera", "body")
    geometry: dict[str, float] = {}
    for key, field in (
        (f"{mount}_camera_height", "height"),
        (f"{mount}_camera_forward", "forward"),
        ("camera_hfov_deg", "hfov_deg"),
        ("camera_horizon_row", "horizon_row"),
    ):
        if key in c:
            geometry[field] = c[key]
    options: dict[str, Any] = {"camera_geometry": mount_geometry(mount, **geometry)}
    for key in (
        "far_distance",
        "restart_heading",
        "center_line",
        "camera_noise",
        "actuator_noise",
    ):
        if key in c:
            options[key] = c[key]
    return options


def paper_robot_env(
    track: str | Path = "figure8",
    camera: str = "body",
    max_episode_steps: int | None = 1000,
    render_mode: str | None = None,
    **world: Any,
) -> gym.Env:
    """The registered ids' entry point: a RobotEnv in the world of ``experiments/paper.toml``
    (the camera, restart and reward keys a run trains with), for the mount asked.

    Args:
        track: a shipped course's name or a course file.
        camera: the mount, ``"body"`` or ``"nobody"``: its geometry comes from the paper's keys.
        max_episode_steps: the episode's step cap (``gymnasium.make`` adds the TimeLimit).
        render_mode: None or ``"rgb_array"``.
        world: RobotEnv keywords that override the paper's (``restart_heading="road"``, ...).
    """
    from dqnrobot.config import paper_defaults
    from dqnrobot.env import RobotEnv

    options = world_options({**paper_defaults(), "camera": camera}) | world
    return RobotEnv(track, camera, max_episode_steps, render_mode, **options)


def make_run_env(
    config: Config | Mapping[str, Any],
    max_steps: int,
    track: str | Path | None = None,
    render_mode: str | None = None,
) -> gym.Env:
    """``make_env`` with a run's course, camera mount and world keys.

    Args:
        config: a Config or a run's config.json ``config`` object.
        max_steps: the episode's step cap.
        track: another course than the config's (Experiment 2).
        render_mode: None or ``"rgb_array"``.
    """
    from dqnrobot.env import make_env

    c = config.to_dict() if isinstance(config, Config) else dict(config)
    return make_env(
        track if track is not None else c.get("track", "figure8"),
        c.get("camera", "body"),
        max_steps=max_steps,
        render_mode=render_mode,
        **world_options(c),
    )
