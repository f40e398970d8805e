"""The gymnasium environment: the robot on a course, seen through its camera.

``RobotEnv`` gives the raw (30, 50, 3) RGB camera frame; ``make_env`` (and the registered ids
``dqnrobot/Figure8-v0``, ``dqnrobot/Concave-v0``) add gymnasium's TimeLimit, GrayscaleObservation
and FrameStackObservation(2), the paper's state ``{phi_t, phi_{t-1}}`` as a (2, 30, 50) uint8
array. Unless told otherwise, all of them build the world of ``experiments/paper.toml`` (its
camera, restart and reward keys, :func:`world_options`), the world a run trains in; the episode's
step cap is the TimeLimit's alone. The top-down picture is drawn by
:mod:`dqnrobot.world.topdown`; ``snapshot``/``restore`` (:mod:`dqnrobot.env_state`) carry a whole
(wrapped) env mid-episode through ``torch.save``.

Reward (paper §4.3), checked in this order: -20 when the robot touched a wall during the action
(a collision also ends the episode), else -10 when the action was "backward", else +10 when the
robot is far from the wall (every sensor reads >= ``FAR_DISTANCE``), else 0. A collision wins
over backward because it is the outcome the agent must learn to avoid above all (and Profit
Sharing keys on the -20); backward wins over "far" so that reversing is never rewarded.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import FrameStackObservation, GrayscaleObservation, TimeLimit

from dqnrobot.actions import BACKWARD, NUM_ACTIONS
from dqnrobot.config import Config, config_as_run, paper_defaults
from dqnrobot.errors import DqnRobotError
from dqnrobot.world.base import WALL_CONTACTS, WORLDS, World, WorldOptions, build_world
from dqnrobot.world.camera import (
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    Camera,
    MountGeometry,
    mount_geometry,
)
from dqnrobot.world.physics import Physics, RobotSpec, wrap_angle
from dqnrobot.world.topdown import course_picture, draw_robot
from dqnrobot.world.track import Pose, Track, load_track

REWARD_FAR = 10.0
REWARD_BACKWARD = -10.0
REWARD_COLLISION = -20.0
#: "Far from the wall": the smallest of the 8 sensor readings is at least this (m). On a straight
#: the side sensors read 0.30 - 0.08 - |offset|, so 0.12 m means the centre is within 0.10 m of
#: the center line (and nothing ahead is closer than 0.12 m).
FAR_DISTANCE = 0.12
#: Recovery after a collision: back up until the centre is this close to the center line (m) ...
RECOVER_TOLERANCE = 0.03
#: ... or for at most this many backward actions (1.0 m), then place it on the line.
RECOVER_MAX_STEPS = 20
#: ... or until a backward action brings it less than this much closer (m); then it is placed on
#: the nearest center-line point.
RECOVER_MIN_GAIN = 0.001

#: After a collision the robot faces one of the two road directions ("road"), one of the four
#: directions up/down/left/right the training start draws from ("four"), or any ("random").
RESTART_HEADINGS = ("road", "four", "random")

_START_KINDS = ("train", "test", "recover")
_OPTION_KEYS = ("start", "index", "pose")


class RobotEnv(gym.Env):
    """The two-wheeled robot on a course; the observation is its RGB camera frame.

    Every world keyword left at None takes the value of ``experiments/paper.toml`` (as the
    registered ids do), so ``RobotEnv()`` is the world a run at the defaults trains in. The env
    never truncates: the step cap is gymnasium's TimeLimit (``make_env``, ``gymnasium.make``),
    whose count :mod:`dqnrobot.env_state` snapshots with the rest.

    Args:
        track: a course name (``"figure8"``, ``"concave"``), a course file path, or a Track.
        camera: the camera mount, ``"body"`` (sees its own body) or ``"nobody"``.
        render_mode: None or ``"rgb_array"`` (a top-down picture of course, robot and trail).
        camera_geometry: the camera's geometry
            (``dqnrobot.world.camera.mount_geometry(mount, hfov_deg=..., ...)``).
        far_distance: +10 when every sensor reads at least this (m).
        restart_heading: after a collision, face one of the two road directions (``"road"``),
            one of the four directions up/down/left/right (``"four"``, the set §6.1.1 draws the
            initial direction from) or a uniformly random heading (``"random"``).
        center_line: paint the white center line (False: the road is plain gray).
        camera_noise: SD of Gaussian noise added to every RGB channel of every pixel, as a
            share of the full range (Webots' ``Camera.noise``); 0 = none.
        actuator_noise: SD of the random factors ``1 + N(0, SD)`` by which each action's
            travel and heading change are scaled (independently); 0 = exact actions.
        world: the world that simulates robot and course: ``"pymunk"`` (ours, 2D, the raycast
            camera) or ``"pybullet"`` (the 3D cross-check; :mod:`dqnrobot.world.base`).
        wheel_slip: Webots' DifferentialWheels ``slipNoise``: each wheel's speed x
            ``1 + U(-s, s)``, redrawn per wheel every 32 ms of simulated time; 0 = exact wheels.
        wall_contact: ``"slide"`` (the robot slides along a wall it touches) or ``"stop"`` (it
            stops, as in Webots' kinematics mode).

    Attributes:
        world: the :class:`~dqnrobot.world.base.World` the env drives.

    Version history:
        v0 (dqnrobot/Figure8-v0): the pymunk world only. Issue 35 added the ``world``,
            ``wheel_slip`` and ``wall_contact`` keywords; at their defaults every frame,
            sensor reading and pose is bit for bit what it was (tests/test_worlds.py).

    Raises:
        DqnRobotError: an unknown course, camera mount, render mode or world setting.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        track: str | Path | Track = "figure8",
        camera: str = "body",
        render_mode: str | None = None,
        *,
        camera_geometry: MountGeometry | None = None,
        far_distance: float | None = None,
        restart_heading: str | None = None,
        center_line: bool | None = None,
        camera_noise: float | None = None,
        actuator_noise: float | None = None,
        world: str | None = None,
        wheel_slip: float | None = None,
        wall_contact: str | None = None,
    ) -> None:
        settings: dict[str, Any] = {
            "camera_geometry": camera_geometry,
            "far_distance": far_distance,
            "restart_heading": restart_heading,
            "center_line": center_line,
            "camera_noise": camera_noise,
            "actuator_noise": actuator_noise,
            "world": world,
            "wheel_slip": wheel_slip,
            "wall_contact": wall_contact,
        }
        if any(v is None for v in settings.values()):
            paper = world_options({**paper_defaults(), "camera": camera})
            settings = {k: paper[k] if v is None else v for k, v in settings.items()}
        _check_settings(settings)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise DqnRobotError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.track = track if isinstance(track, Track) else load_track(track)
        self.mount = camera
        geometry: MountGeometry = settings["camera_geometry"]
        if geometry.mount != camera:
            raise DqnRobotError(f"camera geometry of mount {geometry.mount!r} given for {camera!r}")
        self.far_distance = float(settings["far_distance"])
        self.restart_heading: str = settings["restart_heading"]
        self.camera_noise = float(settings["camera_noise"])
        self.actuator_noise = float(settings["actuator_noise"])
        self.render_mode = render_mode
        self.spec_robot = RobotSpec()
        options = WorldOptions(
            settings["world"], float(settings["wheel_slip"]), settings["wall_contact"]
        )
        self.world: World = build_world(
            options, self.track, self.spec_robot, geometry, bool(settings["center_line"])
        )
        self.observation_space = spaces.Box(0, 255, (IMAGE_HEIGHT, IMAGE_WIDTH, 3), np.uint8)
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self.steps = 0
        self.trail: list[tuple[float, float]] = []
        #: Backward actions taken by the last ``{"start": "recover"}`` reset (not experience).
        self.recover_steps = 0
        self._has_pose = False
        self._picture: np.ndarray | None = None
        self.world.reset(self.track.train_starts[0])

    @property
    def physics(self) -> Physics:
        """The pymunk world's robot and walls (``world = "pymunk"`` only)."""
        return self._pymunk_part("physics")

    @property
    def camera(self) -> Camera:
        """The pymunk world's raycast camera (``world = "pymunk"`` only)."""
        return self._pymunk_part("camera")

    def _pymunk_part(self, name: str) -> Any:
        from dqnrobot.world.pymunk_world import PymunkWorld

        if not isinstance(self.world, PymunkWorld):
            raise DqnRobotError(f"env.{name} is the pymunk world's; this env's world is another")
        return getattr(self.world, name)

    def close(self) -> None:
        """Release the world (the pybullet world's physics client)."""
        self.world.close()
        super().close()

    # --- gymnasium API ---------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode.

        Args:
            seed: seeds the env's RNG (start directions) when given.
            options: ``{"start": "train"}`` (default: the training start, random of its
                directions), ``{"start": "test"}`` (random of the test poses),
                ``{"start": "train"|"test", "index": i}``, ``{"pose": (x, y, heading)}``, or
                ``{"start": "recover"}`` (back up from where the last episode ended until
                roughly on the center line, then face a direction drawn as ``restart_heading``
                says).

        Raises:
            DqnRobotError: an unknown option, start kind or index.
        """
        super().reset(seed=seed)
        pose = self._start_pose(options or {})
        self.world.reset(pose)
        self._has_pose = True
        self.steps = 0
        x, y, h = self.world.pose
        self.trail = [(x, y)]
        return self._observe(), self._info(x, y, h, False)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Drive one action.

        Args:
            action: 0 forward, 1 turn right, 2 turn left, 3 backward.

        Returns:
            ``(obs, reward, terminated, truncated, info)``; terminated on a collision, never
            truncated (the TimeLimit around it caps the episode).
        """
        a = int(action)
        if not 0 <= a <= 3:
            raise DqnRobotError(f"action must be 0..3, got {action!r}")
        if self.actuator_noise > 0:
            f_distance, f_angle = 1.0 + self.actuator_noise * self.np_random.standard_normal(2)
            collided = self.world.drive(a, self.np_random, float(f_distance), float(f_angle))
        else:
            collided = self.world.drive(a, self.np_random)
        self.steps += 1
        x, y, h = self.world.pose
        self.trail.append((x, y))
        info = self._info(x, y, h, collided)
        if collided:
            reward = REWARD_COLLISION
        elif a == BACKWARD:
            reward = REWARD_BACKWARD
        elif info["far"]:
            reward = REWARD_FAR
        else:
            reward = 0.0
        return self._observe(), reward, collided, False, info

    def render(self) -> np.ndarray | None:
        """The top-down picture (RGB uint8, y up) with ``render_mode="rgb_array"``, else None."""
        if self.render_mode != "rgb_array":
            return None
        if self._picture is None:
            self._picture = course_picture(self.track)
        img = self._picture.copy()
        draw_robot(img, self.track, self.world.pose, self.trail, self.spec_robot.radius)
        return img

    # --- helpers ---------------------------------------------------------------------------

    def _observe(self) -> np.ndarray:
        frame = self.world.frame()
        if self.camera_noise > 0:
            # Webots: SD = noise x the channel range, 256 for a colour camera
            noise = self.np_random.normal(0.0, 256.0 * self.camera_noise, frame.shape)
            frame = np.clip(np.rint(frame + noise), 0, 255).astype(np.uint8)
        return frame

    def _info(self, x: float, y: float, h: float, collided: bool) -> dict[str, Any]:
        sensors = self.world.sensors()
        return {
            "pose": (x, y, h),
            "sensors": tuple(sensors.tolist()),
            "collided": collided,
            "far": bool(sensors.min() >= self.far_distance),
            "offset": self.track.offset(x, y),
        }

    def _start_pose(self, options: dict[str, Any]) -> Pose:
        for key in options:
            if key not in _OPTION_KEYS:
                raise DqnRobotError(
                    f"unknown reset option {key!r}; known: {', '.join(_OPTION_KEYS)}"
                )
        if "pose" in options:
            if "start" in options or "index" in options:
                raise DqnRobotError("reset option 'pose' cannot be combined with 'start'/'index'")
            p = options["pose"]
            try:
                x, y, h = (float(v) for v in p)
            except (TypeError, ValueError):
                raise DqnRobotError(
                    f"reset option 'pose' must be (x, y, heading), got {p!r}"
                ) from None
            if not all(math.isfinite(v) for v in (x, y, h)):
                raise DqnRobotError(f"reset option 'pose' must be finite, got {p!r}")
            return x, y, h
        kind = options.get("start", "train")
        if kind not in _START_KINDS:
            raise DqnRobotError(
                f"reset option 'start' must be one of {', '.join(_START_KINDS)}, got {kind!r}"
            )
        if kind == "recover":
            if "index" in options:
                raise DqnRobotError("reset option 'index' does not apply to start='recover'")
            if self._has_pose:
                return self._recover()
            kind = "train"  # nothing to recover from yet: the first episode starts normally
        poses = self.track.train_starts if kind == "train" else self.track.test_starts
        if "index" in options:
            i = options["index"]
            if (
                isinstance(i, bool)
                or not isinstance(i, int | np.integer)
                or not 0 <= i < len(poses)
            ):
                raise DqnRobotError(
                    f"reset option 'index' must be an int in 0..{len(poses) - 1} for "
                    f"start={kind!r}, got {i!r}"
                )
            return poses[int(i)]
        return poses[int(self.np_random.integers(len(poses)))]

    def _recover(self) -> Pose:
        """Back up physically from the current pose towards the center line, pick a direction."""
        world, track = self.world, self.track
        x, y, _ = world.pose
        offset = track.offset(x, y)
        self.recover_steps = 0
        while offset >= RECOVER_TOLERANCE and self.recover_steps < RECOVER_MAX_STEPS:
            world.drive(BACKWARD, self.np_random)
            self.recover_steps += 1
            x, y, _ = world.pose
            new = track.offset(x, y)
            # not getting closer (parallel to the line, or past it): backing up will not get there
            stuck = new > offset - RECOVER_MIN_GAIN
            offset = new
            if stuck:
                break
        px, py, tangent, dist = track.nearest(x, y)
        if dist >= RECOVER_TOLERANCE:
            x, y = px, py  # stuck (e.g. scraping along a wall): place it on the line
        if self.restart_heading == "random":
            # The paper's "restarted in a randomly selected direction", read literally.
            return x, y, wrap_angle(float(self.np_random.uniform(-math.pi, math.pi)))
        if self.restart_heading == "four":
            # The same four directions the paper's training start draws from (§6.1.1).
            quarter = int(self.np_random.integers(4))
            return x, y, wrap_angle(quarter * math.pi / 2)
        # One of the two road directions, not a random absolute one: inside a loop most
        # absolute directions face a wall a few centimetres away.
        flip = int(self.np_random.integers(2))
        return x, y, wrap_angle(tangent + math.pi * flip)

    # --- snapshot support --------------------------------------------------------------------

    def get_state(self) -> dict[str, Any]:
        """The env's own state as plain Python values (see :func:`snapshot`)."""
        return {
            **self.world.state(),
            "steps": self.steps,
            "trail": [list(p) for p in self.trail],
            "has_pose": self._has_pose,
            "recover_steps": self.recover_steps,
            "rng": _rng_state(self.np_random),
            "rng_seed": self._np_random_seed,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`get_state` returned (refills the physics space: contact caches go).

        Args:
            state: a dict from :meth:`get_state`.
        """
        self.world.set_state(state)
        self.steps = int(state["steps"])
        self.trail = [(float(a), float(b)) for a, b in state["trail"]]
        self._has_pose = bool(state["has_pose"])
        self.recover_steps = int(state["recover_steps"])
        self.np_random.bit_generator.state = _rng_from_plain(state["rng"])
        self._np_random_seed = state["rng_seed"]


def _rng_state(rng: np.random.Generator) -> dict[str, Any]:
    # PCG64's state is a dict of ints and strings; ints above 2**63 are kept as decimal strings
    # so the snapshot also survives formats without big integers
    def plain(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: plain(e) for k, e in v.items()}
        if isinstance(v, int) and not isinstance(v, bool) and abs(v) >= 2**63:
            return {"bigint": str(v)}
        return v

    return plain(rng.bit_generator.state)


def _rng_from_plain(state: dict[str, Any]) -> dict[str, Any]:
    def back(v: Any) -> Any:
        if isinstance(v, dict):
            if set(v) == {"bigint"}:
                return int(v["bigint"])
            return {k: back(e) for k, e in v.items()}
        return v

    return back(state)


# --- the paper's state ---------------------------------------------------------------------


#: The config keys that are RobotEnv keywords of the same name (:func:`world_options`).
WORLD_KEYS = (
    "far_distance",
    "restart_heading",
    "center_line",
    "camera_noise",
    "actuator_noise",
    "world",
    "wheel_slip",
    "wall_contact",
)


def _check_settings(settings: dict[str, Any]) -> None:
    """RobotEnv's world keywords in range (the config checks them too: an env built by hand)."""
    if settings["restart_heading"] not in RESTART_HEADINGS:
        raise DqnRobotError(
            f"restart_heading must be one of {', '.join(RESTART_HEADINGS)}, "
            f"got {settings['restart_heading']!r}"
        )
    if not (
        settings["camera_noise"] >= 0
        and settings["actuator_noise"] >= 0
        and settings["far_distance"] > 0
    ):
        raise DqnRobotError("camera_noise and actuator_noise must be >= 0, far_distance > 0")
    if settings["world"] not in WORLDS:
        raise DqnRobotError(f"world must be one of {', '.join(WORLDS)}, got {settings['world']!r}")
    if not 0.0 <= settings["wheel_slip"] < 1.0:
        raise DqnRobotError(f"wheel_slip must be in [0, 1), got {settings['wheel_slip']!r}")
    if settings["wall_contact"] not in WALL_CONTACTS:
        raise DqnRobotError(
            f"wall_contact must be one of {', '.join(WALL_CONTACTS)}, "
            f"got {settings['wall_contact']!r}"
        )


def world_options(config: Config | Mapping[str, Any]) -> dict[str, Any]:
    """RobotEnv's world keywords, every one of them, from a config.

    Args:
        config: a Config, ``config.paper_defaults()`` or the ``config`` object of a run's
            config.json (a key it lacks, from a run older than that key, takes the value the
            run ran with: :data:`dqnrobot.config.BEFORE_THE_KEY`).
    """
    c = config_as_run(config)
    mount = c.get("camera", "body")
    geometry = {
        field: c[key]
        for key, field in (
            (f"{mount}_camera_height", "height"),
            (f"{mount}_camera_forward", "forward"),
            ("camera_hfov_deg", "hfov_deg"),
            ("camera_horizon_row", "horizon_row"),
        )
    }
    options: dict[str, Any] = {"camera_geometry": mount_geometry(mount, **geometry)}
    for key in WORLD_KEYS:
        options[key] = c[key]
    return options


def make_env(
    track: str | Path | Track = "figure8",
    camera: str = "body",
    max_steps: int = 1000,
    render_mode: str | None = None,
    **world: Any,
) -> gym.Env:
    """The paper's env: RobotEnv + TimeLimit + GrayscaleObservation + FrameStackObservation(2).

    Args:
        track: a course name, course file path, or Track.
        camera: the camera mount, ``"body"`` or ``"nobody"``.
        max_steps: the step cap (TimeLimit's ``truncated`` at this many steps).
        render_mode: None or ``"rgb_array"``.
        world: RobotEnv's keyword-only settings (camera geometry, far distance, restart
            heading, center line, noise), each left out ``experiments/paper.toml``'s; a run's
            come from :func:`world_options`.

    Returns:
        an env whose observation is (2, 30, 50) uint8: ``obs[-1]`` the newest frame, ``obs[0]``
        the previous one (at reset both are the first frame).
    """
    env: gym.Env = RobotEnv(track, camera, render_mode=render_mode, **world)
    env = TimeLimit(env, max_steps)
    return _paper_wrappers(env)


def _paper_wrappers(env: gym.Env) -> gym.Env:
    env = GrayscaleObservation(env, keep_dim=False)
    return FrameStackObservation(env, stack_size=2)
