"""``dqnrobot world``: pictures of the courses, their start poses and the camera (paper Figs. 4, 6,
7 and 10), made from the same data and code the env uses.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never open a window
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dqnrobot.world.camera import Camera  # noqa: E402
from dqnrobot.world.topdown import course_picture, draw_robot  # noqa: E402
from dqnrobot.world.track import Track, load_track  # noqa: E402

#: Sample poses of the camera sheet: (course, x, y, heading in degrees, caption).
CAMERA_POSES: tuple[tuple[str, float, float, float, str], ...] = (
    ("figure8", 1.5, 1.5, 0.0, "8: centre, facing right"),
    ("figure8", 2.05, 1.5, 0.0, "8: entering the left curve"),
    ("figure8", 1.5, 1.0, 0.0, "8: facing the wall"),
    ("figure8", 1.62, 1.0, 60.0, "8: off-centre, 30 deg to road"),
    ("concave", 1.5, 0.35, 0.0, "concave: long straight"),
    ("concave", 1.5, 1.65, 180.0, "concave: notch bottom"),
)


def _course_axes(ax: plt.Axes, track: Track, size: int = 600) -> None:
    ax.imshow(course_picture(track, size), extent=(0, track.arena[0], 0, track.arena[1]))
    ax.set_xlim(0, track.arena[0])
    ax.set_ylim(0, track.arena[1])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")


def _arrows(ax: plt.Axes, poses: list[tuple[float, float, float]], color: str, label: str) -> None:
    xs = np.array([p[0] for p in poses])
    ys = np.array([p[1] for p in poses])
    hs = np.array([p[2] for p in poses])
    ax.quiver(
        xs,
        ys,
        np.cos(hs),
        np.sin(hs),
        color=color,
        angles="xy",
        scale_units="xy",
        scale=1 / 0.16,
        width=0.006,
        label=label,
        zorder=3,
    )
    ax.plot(xs, ys, "o", color=color, markersize=4, zorder=4)


def course_figure(track: Track, path: Path, title: str, starts: bool) -> Path:
    """A top-down picture of a course, optionally with its start poses as arrows.

    Args:
        track: the course.
        path: output file (.png or .pdf).
        title: the figure title.
        starts: draw the training (blue) and test (orange) start poses.
    """
    fig, ax = plt.subplots(figsize=(5.2, 5.2), dpi=150)
    _course_axes(ax, track)
    if starts:
        _arrows(ax, track.test_starts, "tab:orange", f"test starts ({len(track.test_starts)})")
        _arrows(ax, track.train_starts, "tab:blue", f"training start ({len(track.train_starts)})")
        ax.legend(loc="upper left", fontsize=7, framealpha=0.9)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_camera_sheet(path: Path) -> Path:
    """Sample camera images of both mounts at several poses (paper Fig. 6).

    Each row is one pose: where the robot stands (top-down), then the 50 x 30 camera image of
    the ``"body"`` mount, the same in gray as the network sees it, and the ``"nobody"`` mount.

    Args:
        path: output file (.png or .pdf); its folder is created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tracks = {name: load_track(name) for name in {p[0] for p in CAMERA_POSES}}
    cams = {
        (name, mount): Camera(mount, t.walls, t.floor, t.floor_resolution, t.wall_height)
        for name, t in tracks.items()
        for mount in ("body", "nobody")
    }
    rows = len(CAMERA_POSES)
    fig, axes = plt.subplots(
        rows, 4, figsize=(8.4, 1.55 * rows), dpi=150, gridspec_kw={"width_ratios": [0.6, 1, 1, 1]}
    )
    weights = np.array([0.2125, 0.7154, 0.0721])  # gymnasium's GrayscaleObservation
    for r, (name, x, y, deg, caption) in enumerate(CAMERA_POSES):
        t = tracks[name]
        h = math.radians(deg)
        where = course_picture(t, 300)
        draw_robot(where, t, (x, y, h), None, 0.08)
        body = cams[(name, "body")].render(x, y, h)
        nobody = cams[(name, "nobody")].render(x, y, h)
        gray = (body.astype(np.float64) @ weights).astype(np.uint8)
        panels = [
            (where, None, caption),
            (body, None, "body (methods b-d)"),
            (gray, "gray", "body, gray (network input)"),
            (nobody, None, "nobody (method a)"),
        ]
        for c, (img, cmap, label) in enumerate(panels):
            ax = axes[r, c]
            ax.imshow(img, cmap=cmap, vmin=0, vmax=255, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(label, fontsize=7)
    fig.suptitle("Camera images, 50 x 30 pixels (cf. paper Fig. 6)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_world_figures(out: Path) -> list[Path]:
    """Write the world's figures as PNGs into ``out`` (created).

    Files: ``fig4_course.png`` (the 8), ``fig7_starts.png`` (its training and test starts),
    ``fig10_concave.png`` (the generalisation course and its starts), ``fig6_camera.png``;
    where pybullet is installed, ``fig6_worlds.png`` (the same poses in both worlds) and
    ``worlds.md`` (how alike the worlds' frames, sensors and motion are:
    :func:`dqnrobot.analysis.worlds.likeness_markdown`).

    Args:
        out: the output folder.

    Returns:
        the paths written.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    eight, concave = load_track("figure8"), load_track("concave")
    written = [
        course_figure(eight, out / "fig4_course.png", "The 8 course (cf. paper Fig. 4)", False),
        course_figure(
            eight, out / "fig7_starts.png", "Start poses on the 8 (cf. paper Fig. 7)", True
        ),
        course_figure(
            concave, out / "fig10_concave.png", "The concave course (cf. paper Fig. 10)", True
        ),
        write_camera_sheet(out / "fig6_camera.png"),
    ]
    try:
        from dqnrobot.world.bullet import import_pybullet

        import_pybullet()
    except ImportError:
        return written  # the 3D world is not installed: the 2D pictures only
    from dqnrobot.analysis.worlds import likeness_markdown, worlds_figure

    written.append(worlds_figure(out / "fig6_worlds.png"))
    (out / "worlds.md").write_text(likeness_markdown(), encoding="utf-8")
    return [*written, out / "worlds.md"]
