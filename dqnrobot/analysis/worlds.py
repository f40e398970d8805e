"""The two worlds side by side, measured (issue 35, item 5).

The 2D world (pymunk bodies, kinematic wheels, the raycast camera of
:mod:`dqnrobot.world.camera`) and the 3D one (:class:`~dqnrobot.world.bullet.BulletWorld`:
pybullet bodies, wheel motors, pybullet's CPU renderer) are put at the same poses of the same
course with the same camera, and compared:

* :func:`frames_side_by_side`: both worlds' camera frames and, per world, the share of wall,
  floor, center-line and body pixels (each pixel counted as the class whose colour is nearest,
  :func:`dqnrobot.analysis.camera_view.pixel_classes`), and the share of pixels whose class
  agrees between the worlds;
* :func:`sensors_side_by_side`: the 8 distance sensors in both and their largest difference;
* :func:`trajectories`: one scripted action sequence from the same start in both, pose by pose;
* :func:`worlds_figure`: a Fig.-6-style sheet of both worlds' frames from the same poses;
* :func:`action_spread`: on an open floor, each action's mean and SD of travel and turn.

Both worlds are built as the env builds them (:func:`~dqnrobot.world.base.build_world`), without
the env itself. Every function returns plain dicts, lists and numpy arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from shapely.geometry import Polygon

from dqnrobot.actions import ACTION_NAMES, NUM_ACTIONS
from dqnrobot.analysis.camera_view import CLASSES, class_shares, pixel_classes
from dqnrobot.config import CAMERA_PRESETS
from dqnrobot.world.base import World, WorldOptions, build_world
from dqnrobot.world.camera import MountGeometry, mount_geometry
from dqnrobot.world.physics import RobotSpec, wrap_angle
from dqnrobot.world.track import FLOOR_GRAY, Pose, Track, load_track

#: The open floor of :func:`action_spread`: a square this wide (m), no walls, the robot starting
#: at its centre; a random walk of a few hundred 5-7 cm actions stays well inside it.
OPEN_FLOOR_SIZE = 10.0
#: Its floor picture's resolution (m per pixel): plain gray, so coarse is enough.
OPEN_FLOOR_RESOLUTION = 0.1
#: Actions between returns to the open floor's centre in :func:`action_spread` (a return puts
#: the robot at rest, so one action in this many starts from rest, as after an env reset).
SPREAD_EPISODE = 100


def camera_geometry(mount: str, preset: str = "webots") -> MountGeometry:
    """The camera of a mount under a named camera preset (``dqnrobot.config.CAMERA_PRESETS``).

    Args:
        mount: ``"body"`` (methods b-d) or ``"nobody"`` (method a).
        preset: ``"webots"`` (the default since issue 14) or ``"ours"``.
    """
    keys = CAMERA_PRESETS[preset]
    return mount_geometry(
        mount,
        height=keys[f"{mount}_camera_height"],
        forward=keys[f"{mount}_camera_forward"],
        hfov_deg=keys["camera_hfov_deg"],
        horizon_row=keys["camera_horizon_row"],
    )


def make_worlds(
    track: str | Path | Track = "figure8",
    mount: str = "body",
    preset: str = "webots",
    center_line: bool = True,
    wheel_slip: float = 0.0,
) -> tuple[World, World]:
    """The 2D and the 3D world of one course and camera, ``(pymunk, pybullet)``, as the env
    builds them (:func:`~dqnrobot.world.base.build_world`).

    Args:
        track: a course name, file or Track.
        mount: the camera mount, ``"body"`` or ``"nobody"``.
        preset: the camera preset, ``"webots"`` or ``"ours"``.
        center_line: paint the white center line.
        wheel_slip: both worlds' wheel slip.
    """
    t = track if isinstance(track, Track) else load_track(track)
    geometry = camera_geometry(mount, preset)
    spec = RobotSpec()
    return (
        build_world(WorldOptions("pymunk", wheel_slip), t, spec, geometry, center_line),
        build_world(WorldOptions("pybullet", wheel_slip), t, spec, geometry, center_line),
    )


def _close(*worlds: World) -> None:
    for w in worlds:
        w.close()


def frames_side_by_side(
    poses: Sequence[Pose] | None = None,
    track: str | Path | Track = "figure8",
    mount: str = "body",
    preset: str = "webots",
    center_line: bool = True,
) -> dict[str, Any]:
    """Both worlds' camera frames from the same poses, and how alike they are.

    Args:
        poses: where to look from; default the course's test starts (24 on the figure-8).
        track: a course name, file or Track.
        mount: the camera mount.
        preset: the camera preset.
        center_line: paint the white center line.

    Returns:
        ``poses`` (list of tuples), ``frames`` ({"pymunk", "pybullet"}: lists of (30, 50, 3)
        uint8 arrays), ``shares`` ({world: {class: share of all pixels}}), ``pose_shares``
        ({world: (n, 4) array, per pose the share of wall, floor, line, body}),
        ``share_difference`` ({class: largest |difference| of a pose's share between the
        worlds}), ``agreement`` (share of all pixels whose class is the same in both) and
        ``pose_agreement`` ((n,) array, per pose).
    """
    ours, bullet = make_worlds(track, mount, preset, center_line)
    try:
        if poses is None:
            t = track if isinstance(track, Track) else load_track(track)
            poses = t.test_starts
        frames: dict[str, list[np.ndarray]] = {"pymunk": [], "pybullet": []}
        for pose in poses:
            ours.reset(pose)
            bullet.reset(pose)
            frames["pymunk"].append(ours.frame())
            frames["pybullet"].append(bullet.frame())
    finally:
        _close(ours, bullet)
    pose_shares = {
        w: np.array([[class_shares([f])[c] for c in CLASSES] for f in fs])
        for w, fs in frames.items()
    }
    same = np.array(
        [
            float(np.mean(pixel_classes(a) == pixel_classes(b)))
            for a, b in zip(frames["pymunk"], frames["pybullet"], strict=True)
        ]
    )
    diff = np.abs(pose_shares["pymunk"] - pose_shares["pybullet"]).max(axis=0)
    return {
        "poses": [tuple(float(v) for v in p) for p in poses],
        "frames": frames,
        "shares": {w: class_shares(fs) for w, fs in frames.items()},
        "pose_shares": pose_shares,
        "share_difference": {c: float(d) for c, d in zip(CLASSES, diff, strict=True)},
        "agreement": float(same.mean()),
        "pose_agreement": same,
    }


def sensors_side_by_side(
    poses: Sequence[Pose] | None = None, track: str | Path | Track = "figure8"
) -> dict[str, Any]:
    """The 8 distance sensors of both worlds from the same poses.

    Args:
        poses: where to read from; default the course's test starts.
        track: a course name, file or Track.

    Returns:
        ``poses``, ``pymunk`` and ``pybullet`` ((n, 8) float arrays, m), ``max_difference``
        and ``mean_difference`` (of |pymunk - pybullet| over every pose and sensor, m).
    """
    ours, bullet = make_worlds(track)
    try:
        if poses is None:
            t = track if isinstance(track, Track) else load_track(track)
            poses = t.test_starts
        a, b = [], []
        for pose in poses:
            ours.reset(pose)
            bullet.reset(pose)
            a.append(ours.sensors())
            b.append(bullet.sensors())
    finally:
        _close(ours, bullet)
    ra, rb = np.array(a), np.array(b)
    d = np.abs(ra - rb)
    return {
        "poses": [tuple(float(v) for v in p) for p in poses],
        "pymunk": ra,
        "pybullet": rb,
        "max_difference": float(d.max()),
        "mean_difference": float(d.mean()),
    }


def trajectories(
    actions: Sequence[int],
    start: Pose | None = None,
    track: str | Path | Track = "figure8",
    wheel_slip: float = 0.0,
    seed: int = 0,
) -> dict[str, Any]:
    """One scripted action sequence from the same start in both worlds, pose by pose.

    A collision does not stop the sequence (both worlds keep the robot at the wall).

    Args:
        actions: the actions (0 forward, 1 right, 2 left, 3 backward).
        start: the start pose; default the course's first training start.
        track: a course name, file or Track.
        wheel_slip: the 3D world's wheel slip.
        seed: seeds the 3D world's slip draws.

    Returns:
        ``pymunk`` and ``pybullet``: (len(actions) + 1, 3) arrays of (x, y, heading), the start
        first; ``collided``: {world: list of bools per action}; ``distance``: (len(actions) + 1,)
        array, the distance (m) between the two robots' centres after each action;
        ``heading_difference``: the same for the headings (rad, wrapped).
    """
    t = track if isinstance(track, Track) else load_track(track)
    ours, bullet = make_worlds(t, wheel_slip=wheel_slip)
    rng = np.random.default_rng(seed)
    pose = start if start is not None else t.train_starts[0]
    out: dict[str, Any] = {"collided": {"pymunk": [], "pybullet": []}}
    try:
        for name, world in (("pymunk", ours), ("pybullet", bullet)):
            world.reset(pose)
            path = [world.pose]
            for a in actions:
                out["collided"][name].append(bool(world.drive(int(a), rng)))
                path.append(world.pose)
            out[name] = np.array(path)
    finally:
        _close(ours, bullet)
    a, b = out["pymunk"], out["pybullet"]
    out["distance"] = np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])
    out["heading_difference"] = np.array([wrap_angle(v) for v in a[:, 2] - b[:, 2]])
    return out


def worlds_figure(
    path: Path,
    poses: Sequence[tuple[str, float, float, float, str]] | None = None,
    preset: str = "webots",
) -> Path:
    """A Fig.-6-style sheet: per pose, both worlds' frames for both mounts, side by side.

    Args:
        path: output file (.png or .pdf).
        poses: (course, x, y, heading in degrees, caption) per row; default the camera
            sheet's poses (:data:`dqnrobot.analysis.world_figures.CAMERA_POSES`).
        preset: the camera preset.

    Returns:
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")  # files only; never open a window
    import matplotlib.pyplot as plt

    from dqnrobot.analysis.world_figures import CAMERA_POSES

    rows = list(poses if poses is not None else CAMERA_POSES)
    columns = [(m, w) for m in ("body", "nobody") for w in ("pymunk", "pybullet")]
    frames: dict[tuple[int, str, str], np.ndarray] = {}
    for course in dict.fromkeys(r[0] for r in rows):
        for mount in ("body", "nobody"):
            got = frames_side_by_side(
                [(x, y, math.radians(h)) for c, x, y, h, _ in rows if c == course],
                course,
                mount,
                preset,
            )
            which = [i for i, r in enumerate(rows) if r[0] == course]
            for world in ("pymunk", "pybullet"):
                for i, f in zip(which, got["frames"][world], strict=True):
                    frames[(i, mount, world)] = f
    fig, axes = plt.subplots(
        len(rows),
        len(columns),
        figsize=(2.2 * len(columns), 1.45 * len(rows)),
        dpi=150,
        squeeze=False,
    )
    names = {"pymunk": "2D (pymunk, raycast)", "pybullet": "3D (pybullet, renderer)"}
    for i, row in enumerate(rows):
        for j, (mount, world) in enumerate(columns):
            ax = axes[i, j]
            ax.imshow(frames[(i, mount, world)], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"{names[world]}\nmount {mount}", fontsize=7)
            if j == 0:
                ax.set_ylabel(row[4], fontsize=6)
    fig.suptitle(f"The same poses in both worlds (camera preset {preset!r})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def open_floor(size: float = OPEN_FLOOR_SIZE) -> Track:
    """A plain gray floor ``size`` metres square with no walls, the start at its centre."""
    res = OPEN_FLOOR_RESOLUTION
    n = int(round(size / res))
    floor = np.empty((n, n, 3), dtype=np.uint8)
    floor[...] = np.array(FLOOR_GRAY, dtype=np.uint8)
    floor.setflags(write=False)
    walls = np.zeros((0, 4))
    walls.setflags(write=False)
    centre = (size / 2, size / 2, 0.0)
    line = np.array([centre[:2], centre[:2]])
    return Track(
        name="open floor",
        source=Path("<open floor>"),
        arena=(size, size),
        road_width=size,
        wall_height=0.15,
        line_width=0.03,
        start=centre,
        centerline=line,
        walls=walls,
        floor=floor,
        floor_resolution=res,
        train_starts=[centre],
        test_starts=[centre],
        road=Polygon([(0, 0), (size, 0), (size, size), (0, size)]),
    )


def action_spread(
    options: WorldOptions,
    n: int = 400,
    seed: int = 0,
    spec: RobotSpec | None = None,
    calibration: Sequence[tuple[float, float]] | None = None,
) -> dict[str, dict[str, float]]:
    """Each action's travel and turn on an open floor: mean and SD over a random sequence.

    The robot drives ``n`` uniformly random actions from the floor's centre (back to the centre,
    at rest, every :data:`SPREAD_EPISODE` actions), so each action is measured after whatever
    came before it, as in an episode. Travel is the arc length of the centre's move, from the
    chord and the turn (``chord * (dtheta / 2) / sin(dtheta / 2)``: exact for a move of
    constant curvature; the chord itself for a straight move).

    Args:
        options: which world and its wheels (``world``, ``wheel_slip``).
        n: how many actions.
        seed: seeds the actions and the slip.
        spec: the robot (default :class:`RobotSpec`).
        calibration: the 3D world's per-action factors (default its own
            :data:`~dqnrobot.world.bullet.CALIBRATION`); not used by the 2D world.

    Returns:
        {action name: {``count``, ``travel_mean_cm``, ``travel_sd_cm``, ``chord_mean_cm``,
        ``turn_mean_deg`` (counter-clockwise positive), ``turn_sd_deg``}}.
    """
    spec = spec or RobotSpec()
    track = open_floor()
    world: Any
    if options.world == "pybullet" and calibration is not None:
        from dqnrobot.world.bullet import BulletWorld

        geometry = camera_geometry("body")
        world = BulletWorld(track, spec, geometry, False, options, calibration=calibration)
    else:
        world = build_world(options, track, spec, camera_geometry("body"), False)
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, NUM_ACTIONS, n).tolist()
    travel: list[list[float]] = [[] for _ in range(NUM_ACTIONS)]
    chord: list[list[float]] = [[] for _ in range(NUM_ACTIONS)]
    turn: list[list[float]] = [[] for _ in range(NUM_ACTIONS)]
    try:
        for k, a in enumerate(actions):
            if k % SPREAD_EPISODE == 0:
                world.reset(track.start)
            x0, y0, h0 = world.pose
            world.drive(a, rng)
            x1, y1, h1 = world.pose
            d = math.hypot(x1 - x0, y1 - y0)
            dh = wrap_angle(h1 - h0)
            half = abs(dh) / 2
            travel[a].append(d * (half / math.sin(half) if half > 1e-9 else 1.0))
            chord[a].append(d)
            turn[a].append(dh)
    finally:
        _close(world)
    out: dict[str, dict[str, float]] = {}
    for a in range(NUM_ACTIONS):
        s, c, h = np.array(travel[a]), np.array(chord[a]), np.degrees(turn[a])
        out[ACTION_NAMES[a]] = {
            "count": float(s.size),
            "travel_mean_cm": float(100 * s.mean()) if s.size else math.nan,
            "travel_sd_cm": float(100 * s.std(ddof=1)) if s.size > 1 else math.nan,
            "chord_mean_cm": float(100 * c.mean()) if c.size else math.nan,
            "turn_mean_deg": float(h.mean()) if h.size else math.nan,
            "turn_sd_deg": float(h.std(ddof=1)) if h.size > 1 else math.nan,
        }
    return out


def calibrate(
    n: int = 800, rounds: int = 3, seed: int = 0, spec: RobotSpec | None = None
) -> list[tuple[float, float]]:
    """The 3D world's per-action factors (forward speed, turn rate) that give the paper's mean
    travel and turn on the open floor at zero slip (:data:`dqnrobot.world.bullet.CALIBRATION`).

    Starts from factors 1 and, each round, scales them by target / measured mean
    (:func:`action_spread`, ``n`` actions); forward and backward correct their travel only.

    Args:
        n: actions measured per round.
        rounds: correction rounds.
        seed: seeds the action sequence.
        spec: the robot (default :class:`RobotSpec`): its ``step_forward``, ``turn_travel``
            and ``turn_angle_deg`` are the targets.

    Returns:
        per action (forward, right, left, backward): ``(speed factor, turn-rate factor)``.
    """
    spec = spec or RobotSpec()
    factors = [(1.0, 1.0)] * NUM_ACTIONS
    targets = [
        (100 * spec.step_forward, 0.0),
        (100 * spec.turn_travel, -spec.turn_angle_deg),
        (100 * spec.turn_travel, spec.turn_angle_deg),
        (100 * spec.step_forward, 0.0),
    ]
    for _ in range(rounds):
        got = action_spread(WorldOptions("pybullet"), n, seed, spec, calibration=factors)
        new = []
        for a, (travel, turn) in enumerate(targets):
            m = got[ACTION_NAMES[a]]
            kv, kw = factors[a]
            kv *= travel / m["travel_mean_cm"]
            if turn:
                kw *= turn / m["turn_mean_deg"]
            new.append((kv, kw))
        factors = new
    return factors


#: The world study's three levels (experiments/studies/world.toml) as world options.
STUDY_WORLDS: tuple[tuple[str, WorldOptions], ...] = (
    ("ours", WorldOptions("pymunk", 0.0, "slide")),
    ("era", WorldOptions("pymunk", 0.1, "stop")),
    ("pybullet", WorldOptions("pybullet", 0.0, "slide")),
)


def likeness_markdown(spread_actions: int = 400) -> str:
    """The worlds side by side in numbers, as ``dqnrobot world`` writes them (``worlds.md``).

    Per course and mount (the Webots camera preset, the default): each world's pixel shares of
    wall, floor, line and body from the test starts, the share of pixels of the same class in
    both, and the largest sensor difference; then each study world's open-floor motion per
    action (mean and SD of travel and turn over ``spread_actions`` random actions).

    Args:
        spread_actions: random actions per world for the motion table.
    """
    lines = [
        "# The two worlds side by side",
        "",
        "Written by `dqnrobot world` (dqnrobot/analysis/worlds.py). Camera preset `webots`.",
        "",
        "## Camera frames from the test starts",
        "",
        "| course | mount | world | wall | floor | line | body | same class in both |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for course in ("figure8", "concave"):
        for mount in ("body", "nobody"):
            got = frames_side_by_side(track=course, mount=mount)
            for world in ("pymunk", "pybullet"):
                s = got["shares"][world]
                shares = " | ".join(f"{100 * s[c]:.1f} %" for c in CLASSES)
                lines.append(
                    f"| {course} | {mount} | {world} | {shares} | {100 * got['agreement']:.1f} % |"
                )
    lines += ["", "## Distance sensors from the test starts", ""]
    for course in ("figure8", "concave"):
        got = sensors_side_by_side(track=course)
        lines.append(
            f"- {course}: largest |pymunk - pybullet| {1000 * got['max_difference']:.2f} mm, "
            f"mean {1000 * got['mean_difference']:.3f} mm ({len(got['poses'])} poses x 8)"
        )
    lines += [
        "",
        f"## Motion per action on an open floor ({spread_actions} random actions a world)",
        "",
        "| world | action | travel (cm) | turn (deg) |",
        "|---|---|---|---|",
    ]
    for name, options in STUDY_WORLDS:
        for action, m in action_spread(options, spread_actions).items():
            lines.append(
                f"| {name} | {action} | {m['travel_mean_cm']:.2f} ± {m['travel_sd_cm']:.2f} | "
                f"{m['turn_mean_deg']:.2f} ± {m['turn_sd_deg']:.2f} |"
            )
    return "\n".join(lines) + "\n"
