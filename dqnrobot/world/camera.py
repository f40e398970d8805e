"""The robot's first-person camera: a vectorised numpy raycaster, 50 x 30 RGB.

The paper (Sasaki, Horiuchi & Kato 2017, section 4.2, Fig. 6) renders the camera in Webots; we
rebuild it. Walls are black and ``wall_height`` tall, the floor is sampled from the course's
top-down floor picture (gray with a white center line), the robot's own body is blue and, for the
``"body"`` mount, a strip of it shows at the bottom of the image.

Design (why it is cheap): the camera is a *level* pinhole camera whose principal point sits
near the top of the image (a vertical lens shift) instead of a tilted one. Every image column is
then a vertical plane in the world, so

* walls: one 2D ray per column against all wall segments (50 x N, vectorised); the nearest hit's
  depth gives the wall's bottom and top rows analytically;
* floor: the floor point seen by each (sub-)pixel, in camera coordinates, depends only on its
  row and column, never on the pose; per frame it is rotated/translated and looked up in the
  floor picture (``cv2.remap``, bilinear);
* body: the body moves with the camera, so its pixels are a fixed mask per mount.

The image is rendered at ``SUPERSAMPLE`` x the resolution and area-averaged down, so the thin
center line stays visible (as lighter pixels) far ahead instead of flickering in and out.

Frame: metres, heading 0 = +x, counter-clockwise positive; ``(x, y)`` is the body's centre.
Image column 0 is the left of the view, row 0 the top.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, cast

import cv2
import numpy as np

from dqnrobot.errors import DqnRobotError

# OpenCV's own thread pool splits each remap / resize of these tiny images across every core: the
# wall time barely moves, the CPU time doubles on 2 cores, and parallel training jobs (one core
# each) then fight over the cores. One thread: 2,600 instead of 1,300 env steps per CPU second.
cv2.setNumThreads(1)

#: Image size (paper section 4.2: 50 x 30 pixels).
IMAGE_WIDTH = 50
IMAGE_HEIGHT = 30

#: Colours (RGB) the camera paints itself. Chosen to stay far apart after gymnasium's
#: GrayscaleObservation (``GRAY_WEIGHTS``): wall 0, body 64, floor 128, line 255.
WALL_RGB: tuple[int, int, int] = (0, 0, 0)
#: Above the walls' top: black, like Webots' default Background (skyColor 0 0 0). The renderer
#: paints background and wall alike (it does not trace the walls' top edge).
BACKGROUND_RGB: tuple[int, int, int] = WALL_RGB
#: A mid blue; pure (0, 0, 255) would turn gray 18, nearly as dark as the walls.
BODY_RGB: tuple[int, int, int] = (30, 60, 210)
#: The floor picture's colours as the course painter uses them (dqnrobot.world.track);
#: listed here so the colour classes can be checked and documented in one place.
FLOOR_RGB: tuple[int, int, int] = (128, 128, 128)
LINE_RGB: tuple[int, int, int] = (255, 255, 255)
#: gymnasium.wrappers.GrayscaleObservation's RGB weights.
GRAY_WEIGHTS: tuple[float, float, float] = (0.2125, 0.7154, 0.0721)

#: The robot's body (paper Table 1): a cylinder 16 cm across, 12 cm tall.
BODY_RADIUS = 0.08
BODY_HEIGHT = 0.12

#: Sub-samples per pixel along each image axis: the image is rendered at 2x and area-averaged
#: (2x2 has a fast exact path in cv2.resize INTER_AREA; 3x3 costs ~10x more there).
SUPERSAMPLE = 2

MOUNTS: tuple[str, ...] = ("body", "nobody")

# Depth given to a column with no wall (open course): far, but finite so products stay finite.
_FAR = 1.0e6
# Nearest depth a wall may have (m): a camera touching a wall sees only wall, no division by 0.
_NEAR = 1.0e-4
# Floor-picture padding (pixels) and a map coordinate far off the padded picture.
_PAD = 32
_OFF_PICTURE = -1.0e4


@dataclass(frozen=True)
class MountGeometry:
    """Where the camera sits on the robot and how it looks.

    Attributes:
        mount: "body" (methods b-d: sees a strip of its body) or "nobody" (method a).
        height: height of the optical centre above the floor (m).
        forward: how far ahead of the body's centre the optical centre is (m).
        hfov_deg: horizontal field of view (degrees).
        horizon_row: principal point's row (pixels from the image's top edge); the horizon
            is drawn there. A level camera with this lens shift sees what a camera tilted
            down by ``tilt_deg`` would, without the tilt's converging verticals.
    """

    mount: str
    height: float
    forward: float
    hfov_deg: float
    horizon_row: float

    @property
    def focal_px(self) -> float:
        """Focal length in pixels (square pixels, so the same both ways)."""
        return (IMAGE_WIDTH / 2) / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def tilt_deg(self) -> float:
        """The downward tilt of an equivalent centred camera: the image centre's angle below
        the horizontal (degrees)."""
        return math.degrees(math.atan((IMAGE_HEIGHT / 2 - self.horizon_row) / self.focal_px))

    @property
    def nearest_floor(self) -> float:
        """Distance (m) ahead of the body's centre of the nearest floor point seen at the
        image's centre column (below it is the bottom edge or the body)."""
        f = self.focal_px
        slope = (IMAGE_HEIGHT - self.horizon_row) / f
        if self.forward < BODY_RADIUS and self.height > BODY_HEIGHT:
            # The body's front rim hides the floor nearer than the ray grazing it.
            rim = (self.height - BODY_HEIGHT) / (BODY_RADIUS - self.forward)
            slope = min(slope, rim)
        return self.forward + self.height / slope

    @property
    def body_rows_at_centre(self) -> float:
        """How many rows of body the centre column shows (fractional: partly covered rows)."""
        if self.forward >= BODY_RADIUS or self.height <= BODY_HEIGHT:
            return 0.0
        rim_row = self.horizon_row + self.focal_px * (self.height - BODY_HEIGHT) / (
            BODY_RADIUS - self.forward
        )
        return max(0.0, IMAGE_HEIGHT - rim_row)


_GEOMETRY: dict[str, MountGeometry] = {
    # Camera on a short post halfway between the centre and the front rim, 2 cm above the top
    # disc and 1 cm below the walls' top: the rim shows as a 5-row strip at the centre columns.
    "body": MountGeometry("body", height=0.14, forward=0.04, hfov_deg=60.0, horizon_row=3.0),
    # The same camera moved to the front rim: every ray leaves the body's footprint at once.
    "nobody": MountGeometry("nobody", height=0.14, forward=0.08, hfov_deg=60.0, horizon_row=3.0),
}


def mount_geometry(mount: str, **changes: float) -> MountGeometry:
    """The camera geometry of a mount, with any of its fields changed.

    Args:
        mount: "body" or "nobody".
        changes: ``height``, ``forward``, ``hfov_deg`` or ``horizon_row`` to use instead of the
            mount's default (the config's camera keys, ``experiments/paper.toml``).

    Raises:
        DqnRobotError: for any other name (the message names the allowed values).
    """
    try:
        geometry = _GEOMETRY[mount]
    except (KeyError, TypeError):
        raise DqnRobotError(
            f"unknown camera mount {mount!r}: choose one of {', '.join(MOUNTS)}"
        ) from None
    # cast: mypy checks **kwargs against every field, the str `mount` included
    return dataclasses.replace(
        geometry, **cast(dict[str, Any], {k: float(v) for k, v in changes.items()})
    )


def ray_segment_hits(
    qx: np.ndarray,
    qy: np.ndarray,
    ex: np.ndarray,
    ey: np.ndarray,
    dx: np.ndarray | float,
    dy: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray]:
    """Where rays ``o + t d`` cross the lines of segments ``p + w e``: ``(t, w)``, broadcast.

    ``t = (q x e) / (d x e)`` along the ray (in units of ``|d|``), ``w = (q x d) / (d x e)``
    along the segment (0 at its start, 1 at its end), with ``q = p - o``. For a segment parallel
    to the ray they are inf or nan, which fail every comparison, so a hit test such as
    ``(w >= 0) & (w <= 1) & (t >= 0)`` drops it.

    Args:
        qx: segment start minus ray origin, x.
        qy: the same, y.
        ex: segment end minus segment start, x.
        ey: the same, y.
        dx: ray direction, x.
        dy: ray direction, y.
    """
    q_cross_e = qx * ey - qy * ex
    denom = dx * ey - dy * ex
    q_cross_d = qx * dy - qy * dx
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / denom
        return q_cross_e * inv, q_cross_d * inv


def gray_level(rgb: tuple[int, int, int]) -> int:
    """The gray level gymnasium's GrayscaleObservation gives an RGB colour (truncated)."""
    return int(sum(w * c for w, c in zip(GRAY_WEIGHTS, rgb, strict=True)))


class Camera:
    """The forward camera on the robot; ``render(x, y, heading)`` gives a (30, 50, 3) RGB frame.

    Args:
        mount: "body" (sees a strip of its own blue body, methods b-d) or "nobody" (never sees
            it, method a).
        walls: (N, 4) float wall segments ``x1, y1, x2, y2`` in metres.
        floor: (H, W, 3) uint8 RGB top-down floor picture; ``floor[i, j]`` covers
            ``x in [j*res, (j+1)*res)``, ``y in [i*res, (i+1)*res)`` (row 0 is y = 0). Beyond its
            edges the edge pixels repeat for 32 pixels, then it is wall black.
        floor_resolution: metres per floor pixel (``res``).
        wall_height: wall height (m); the paper's walls are 15 cm. Must exceed the camera's
            height (0.14 m).
        geometry: the mount's geometry when not its default (``mount_geometry(mount, ...)``).

    Attributes:
        mount: the mount's name.
        geometry: the mount's ``MountGeometry`` (height, offset, field of view, horizon row).
        wall_height: as given.
        floor_resolution: as given.

    A camera reuses one internal buffer per render: share it between threads only with a lock.
    Each returned frame is a new array.

    Raises:
        DqnRobotError: for an unknown mount, malformed arrays or walls lower than the camera.
    """

    def __init__(
        self,
        mount: str,
        walls: np.ndarray,
        floor: np.ndarray,
        floor_resolution: float,
        wall_height: float = 0.15,
        geometry: MountGeometry | None = None,
    ) -> None:
        self.geometry = mount_geometry(mount) if geometry is None else geometry
        if self.geometry.mount != mount:
            raise DqnRobotError(
                f"camera geometry of mount {self.geometry.mount!r} given for {mount!r}"
            )
        self.mount = mount
        walls = np.asarray(walls, dtype=np.float64)
        if walls.ndim != 2 or walls.shape[1] != 4:
            raise DqnRobotError(f"walls must be an (N, 4) array of segments, got {walls.shape}")
        floor = np.asarray(floor)
        if floor.ndim != 3 or floor.shape[2] != 3 or floor.dtype != np.uint8:
            raise DqnRobotError(
                f"floor must be an (H, W, 3) uint8 picture, got {floor.shape} {floor.dtype}"
            )
        if not floor_resolution > 0:
            raise DqnRobotError(f"floor_resolution must be > 0, got {floor_resolution}")
        if not wall_height > self.geometry.height:
            # A wall lower than the lens would show the floor behind it, which is not drawn.
            raise DqnRobotError(
                f"wall_height must exceed the camera height {self.geometry.height} m, "
                f"got {wall_height}"
            )
        self.wall_height = float(wall_height)
        self.floor_resolution = float(floor_resolution)
        # Padded by repeating its edge, so floor just past the picture's edge keeps its colour;
        # further out remap paints WALL_RGB (a closed course never shows it).
        self._floor = cv2.copyMakeBorder(
            np.ascontiguousarray(floor), _PAD, _PAD, _PAD, _PAD, cv2.BORDER_REPLICATE
        )

        g = self.geometry
        f = g.focal_px
        ss = SUPERSAMPLE
        # Segments as rows px, py, ex, ey (start point, edge vector): the ray test is cross
        # products of these. Endpoints (2, N, 2) for the per-frame field-of-view cull.
        self._seg = np.stack(
            [walls[:, 0], walls[:, 1], walls[:, 2] - walls[:, 0], walls[:, 3] - walls[:, 1]]
        )
        self._ends = np.stack([walls[:, 0:2], walls[:, 2:4]])

        # Columns: the ray through each column's centre, as an angle to the right of the axis.
        u = np.arange(IMAGE_WIDTH) + 0.5
        lateral = (u - IMAGE_WIDTH / 2) / f  # tan of the angle to the right of the axis
        theta = np.arctan(lateral)
        self._cos_t = np.cos(theta)
        self._sin_t = np.sin(theta)
        # Rays start on the line through the body's centre across the heading (inside the body),
        # so a wall between that line and a camera pushed into it still counts (depth -> 0).
        self._back = g.forward / self._cos_t
        # Field-of-view cull: a wedge a degree wider than the outermost column ray, its apex
        # ``forward`` (+1 cm) behind the body's centre so it also holds the rays' back parts.
        self._cull_half = math.atan(IMAGE_WIDTH / 2 / f) + math.radians(1.0)
        self._cull_back = 2 * max(g.forward, 0.0) + 0.01

        # Sub-pixels of the supersampled image: tangent of the angle below the horizon per
        # sub-row, to the right of the axis per sub-column.
        sub_v = (np.arange(IMAGE_HEIGHT * ss) + 0.5) / ss
        sub_u = (np.arange(IMAGE_WIDTH * ss) + 0.5) / ss
        down = (sub_v - g.horizon_row) / f
        right = (sub_u - IMAGE_WIDTH / 2) / f
        # Sub-rows that can see the floor (below the horizon) and their floor depth.
        row0 = int(np.searchsorted(down, 0.0, side="right"))
        floor_down = down[row0:]
        depth = g.height / floor_down
        self._floor_depth_m = depth.astype(np.float32)
        self._floor_depth = (depth / self.floor_resolution).astype(np.float32)  # floor pixels
        self._right = right

        # Body mask: a sub-ray below the horizon meets the top disc's plane at depth dz / down;
        # it is body if that point lies inside the disc. The camera is above the disc, so the
        # disc hides everything behind it and the cylinder's side is never in view.
        dz = g.height - BODY_HEIGHT
        body = np.zeros((IMAGE_HEIGHT * ss, IMAGE_WIDTH * ss), dtype=bool)
        if dz > 0:
            with np.errstate(divide="ignore"):
                zb = np.where(down > 0, dz / down, np.inf)[:, None]
            body = ((g.forward + zb) ** 2 + (right[None, :] * zb) ** 2) <= BODY_RADIUS**2
        self._body = body
        self._body_floor = body[row0:]
        # After the area-average, a body sub-pixel counts 1 / ss^2 of its pixel: what blue adds
        # over the wall colour it was rendered as.
        share = body.reshape(IMAGE_HEIGHT, ss, IMAGE_WIDTH, ss).mean(axis=(1, 3)).ravel()
        self._body_idx = np.flatnonzero(share)
        blue_minus_wall = np.subtract(BODY_RGB, WALL_RGB, dtype=np.float64)
        self._body_add = np.rint(share[self._body_idx, None] * blue_minus_wall).astype(np.int16)

        # The supersampled frame, reused: rows above the horizon stay WALL_RGB (= background);
        # each render writes the rows below through the view ``_hr_floor``.
        self._hr = np.empty((IMAGE_HEIGHT * ss, IMAGE_WIDTH * ss, 3), dtype=np.uint8)
        self._hr[...] = np.array(WALL_RGB, dtype=np.uint8)
        self._hr_floor = self._hr[row0:]

    @property
    def body_mask(self) -> np.ndarray:
        """(30, 50) float: the share of each pixel covered by the robot's body (fixed per mount)."""
        ss = SUPERSAMPLE
        b = self._body.reshape(IMAGE_HEIGHT, ss, IMAGE_WIDTH, ss)
        return b.mean(axis=(1, 3))

    def wall_depths(self, x: float, y: float, heading: float) -> np.ndarray:
        """(50,) depth (m, along the optical axis) of the nearest wall seen by each column.

        Args:
            x: body centre x (m).
            y: body centre y (m).
            heading: heading (rad, 0 = +x, counter-clockwise).
        """
        c = math.cos(heading)
        s = math.sin(heading)
        fwd = self.geometry.forward
        ox = x + fwd * c
        oy = y + fwd * s
        seg = self._seg
        if seg.shape[1] == 0:
            return np.full(IMAGE_WIDTH, _FAR)
        # Drop the segments wholly outside the view wedge (both ends beyond one of its sides):
        # the 50 x N test below is most of a frame's cost, and most walls are out of view.
        back = self._cull_back
        apex = np.array([ox - back * c, oy - back * s])
        left = heading + self._cull_half
        right = heading - self._cull_half
        # For each end and each side: cross(side direction, end - apex), one matrix product.
        sides = np.array([[-math.sin(left), -math.sin(right)], [math.cos(left), math.cos(right)]])
        crosses = (self._ends - apex) @ sides  # (2 ends, N, 2 sides)
        out_left = crosses[..., 0] > 0.0
        out_right = crosses[..., 1] < 0.0
        keep = ~((out_left[0] & out_left[1]) | (out_right[0] & out_right[1]))
        seg = seg[:, keep]
        if seg.shape[1] == 0:
            return np.full(IMAGE_WIDTH, _FAR)
        px, py, ex, ey = seg
        # Column directions: the heading turned clockwise by each column's angle.
        dx = (c * self._cos_t + s * self._sin_t)[:, None]
        dy = (s * self._cos_t - c * self._sin_t)[:, None]
        t, w = ray_segment_hits(px - ox, py - oy, ex, ey, dx, dy)  # (50 columns, N)
        hit = (w >= 0.0) & (w <= 1.0) & (t > -self._back[:, None])
        t = np.min(t, axis=1, where=hit, initial=_FAR)
        return np.maximum(t, _NEAR) * self._cos_t

    def render(self, x: float, y: float, heading: float) -> np.ndarray:
        """The camera frame at a pose.

        Args:
            x: body centre x (m).
            y: body centre y (m).
            heading: heading (rad, 0 = +x, counter-clockwise).

        Returns:
            (30, 50, 3) uint8 RGB image, row 0 at the top, column 0 at the left.
        """
        g = self.geometry
        depth = self.wall_depths(x, y, heading)
        # Floor: the sub-pixel's floor point, camera (depth ahead, lateral right) -> world ->
        # floor-picture pixel coordinates (pixel centres at integers, as remap expects; the
        # picture is padded by _PAD pixels).
        c = math.cos(heading)
        s = math.sin(heading)
        res = self.floor_resolution
        camx = (x + g.forward * c) / res - 0.5 + _PAD
        camy = (y + g.forward * s) / res - 0.5 + _PAD
        kx = (c + self._right * s).astype(np.float32)
        ky = (s - self._right * c).astype(np.float32)
        mx = np.multiply.outer(self._floor_depth, kx)
        mx += np.float32(camx)
        my = np.multiply.outer(self._floor_depth, ky)
        my += np.float32(camy)
        # A sub-pixel whose floor point lies beyond its column's wall (or on the body) sees the
        # wall: send it off the picture, where remap paints the border colour, WALL_RGB. Both
        # sub-columns of a pixel use the wall depth of the pixel's centre ray.
        hidden = self._floor_depth_m[:, None] >= np.repeat(depth, SUPERSAMPLE)[None, :]
        hidden |= self._body_floor
        np.putmask(mx, hidden, np.float32(_OFF_PICTURE))
        self._hr_floor[...] = cv2.remap(
            self._floor,
            mx,
            my,
            interpolation=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=WALL_RGB,
        )
        frame = cv2.resize(self._hr, (IMAGE_WIDTH, IMAGE_HEIGHT), interpolation=cv2.INTER_AREA)
        if self._body_idx.size:
            # Body sub-pixels were painted wall above; add what blue adds, pixel by pixel.
            flat = frame.reshape(-1, 3)
            flat[self._body_idx] = np.clip(
                flat[self._body_idx].astype(np.int16) + self._body_add, 0, 255
            ).astype(np.uint8)
        return frame
