"""A run's environment: its config's world keys (``env.world_options``) -> ``make_env``, so
training, the probe, Experiment 2 and the videos all see the course through the same camera and
rules."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym

from dqnrobot.config import Config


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
    from dqnrobot.env import make_env, world_options

    c = config.to_dict() if isinstance(config, Config) else dict(config)
    return make_env(
        track if track is not None else c.get("track", "figure8"),
        c.get("camera", "body"),
        max_steps=max_steps,
        render_mode=render_mode,
        **world_options(c),
    )
