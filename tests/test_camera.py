"""The first-person camera on a tiny synthetic course: a straight corridor 0.6 m wide, closed at
both ends, with a 2 cm white line painted down its middle (y = 0.3; the courses' is 3 cm)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dqnrobot.errors import DqnRobotError
from dqnrobot.world.camera import (
    BODY_RGB,
    FLOOR_RGB,
    GRAY_WEIGHTS,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    LINE_RGB,
    MOUNTS,
    WALL_RGB,
    Camera,
    gray_level,
    mount_geometry,
)

RES = 0.01  # metres per floor pixel, as the course files use
LENGTH = 3.0  # corridor length (m), along x
WIDTH = 0.6  # corridor width (m), along y
LINE = 0.02  # center line width (m): 2 floor pixels, symmetric about y = 0.3 (a pixel edge)
WALL_HEIGHT = 0.15


def corridor_walls() -> np.ndarray:
    """Four walls: the two long sides (y = 0, y = WIDTH) and the two ends (x = 0, x = LENGTH)."""
    return np.array(
        [
            [0.0, 0.0, LENGTH, 0.0],
            [0.0, WIDTH, LENGTH, WIDTH],
            [0.0, 0.0, 0.0, WIDTH],
            [LENGTH, 0.0, LENGTH, WIDTH],
        ]
    )


def corridor_floor() -> np.ndarray:
    """Gray floor picture with the white line along y = WIDTH / 2 (row 0 is y = 0)."""
    floor = np.empty((round(WIDTH / RES), round(LENGTH / RES), 3), dtype=np.uint8)
    floor[...] = FLOOR_RGB
    # In pixel units (exact), so the line is symmetric about the corridor's middle.
    centre = np.arange(floor.shape[0]) + 0.5 - WIDTH / 2 / RES
    floor[np.abs(centre) < LINE / RES / 2] = LINE_RGB
    return floor


def make(mount: str) -> Camera:
    """A camera of this mount on the corridor."""
    return Camera(mount, corridor_walls(), corridor_floor(), RES, WALL_HEIGHT)


def gray(img: np.ndarray) -> np.ndarray:
    """What gymnasium's GrayscaleObservation makes of a frame (same weights, truncation)."""
    return np.sum(img * np.array(GRAY_WEIGHTS), axis=-1).astype(np.uint8)


def blue(img: np.ndarray) -> np.ndarray:
    """Pixels that are mostly body blue (nothing else in the corridor has blue > red + 60)."""
    rgb = img.astype(np.int16)
    return (rgb[..., 2] - rgb[..., 0]) > 60


@pytest.fixture(scope="module")
def cams() -> dict[str, Camera]:
    """One camera per mount, shared by the tests (rendering does not change a camera)."""
    return {m: make(m) for m in MOUNTS}


def test_frame_shape_dtype_and_repeatable(cams: dict[str, Camera]) -> None:
    for cam in cams.values():
        a = cam.render(1.0, 0.3, 0.3)
        b = cam.render(1.0, 0.3, 0.3)
        assert a.shape == (IMAGE_HEIGHT, IMAGE_WIDTH, 3) == (30, 50, 3)
        assert a.dtype == np.uint8
        assert np.array_equal(a, b)
        # A render between them at another pose leaves no trace (the camera reuses buffers).
        cam.render(2.0, 0.2, -2.0)
        assert np.array_equal(a, cam.render(1.0, 0.3, 0.3))
        # Frames are independent arrays: keeping one does not see the next render.
        kept = cam.render(1.0, 0.3, 0.3)
        cam.render(0.5, 0.3, math.pi)
        assert np.array_equal(kept, a)


def test_bad_mount_names_the_allowed_values() -> None:
    with pytest.raises(DqnRobotError, match="body.*nobody"):
        make("roof")
    with pytest.raises(DqnRobotError, match="body.*nobody"):
        mount_geometry("front")


def test_bad_arrays_and_low_walls_raise() -> None:
    with pytest.raises(DqnRobotError, match="walls"):
        Camera("body", np.zeros((3, 3)), corridor_floor(), RES)
    with pytest.raises(DqnRobotError, match="floor"):
        Camera("body", corridor_walls(), corridor_floor().astype(np.float32), RES)
    with pytest.raises(DqnRobotError, match="wall_height"):
        Camera("body", corridor_walls(), corridor_floor(), RES, wall_height=0.10)


def test_colour_classes_stay_apart_in_gray() -> None:
    levels = sorted(gray_level(c) for c in (WALL_RGB, BODY_RGB, FLOOR_RGB, LINE_RGB))
    assert levels == [0, 64, 128, 255]
    assert min(np.diff(levels)) >= 40
    # The course painter's colours are the ones checked here.
    from dqnrobot.world import track

    assert tuple(track.FLOOR_GRAY) == FLOOR_RGB
    assert tuple(track.LINE_WHITE) == LINE_RGB


@pytest.mark.parametrize("mount", MOUNTS)
def test_wall_close_ahead_fills_the_view(cams: dict[str, Camera], mount: str) -> None:
    # Body centre 0.2 m from the end wall, facing it: the wall's foot is below the image.
    img = cams[mount].render(LENGTH - 0.2, WIDTH / 2, 0.0)
    g = gray(img)
    body_rows = math.ceil(mount_geometry(mount).body_rows_at_centre)
    middle = g[: IMAGE_HEIGHT - max(body_rows, 1) - 1]
    assert np.all(middle == 0), "every pixel above the body should be wall black"
    assert middle.shape[0] >= 20


@pytest.mark.parametrize("d", [0.35, 0.5, 0.8, 1.2])
def test_wall_foot_row_matches_the_pinhole(cams: dict[str, Camera], d: float) -> None:
    cam = cams["nobody"]
    geo = cam.geometry
    # Camera d metres from the end wall, on the corridor's centre, facing it.
    x = LENGTH - d - geo.forward
    g = gray(cam.render(x, WIDTH / 2, 0.0))
    # Foot of a wall at depth d: row coordinate horizon + f * height / d (pixel-edge units).
    foot = geo.horizon_row + geo.focal_px * geo.height / d
    col = 20  # off the line, and the end wall (not a side wall) at these distances
    # Each pixel of the column is a mix of wall black and floor gray; the wall's share summed
    # down the column is where its foot lies (black above the horizon counts as wall too).
    share = (128 - g[:, col].astype(float)) / 128
    assert abs(share.sum() - foot) <= 0.5, (share.sum(), foot)  # 2 sub-rows per row
    # Rows wholly below the foot: plain floor gray; wholly above it: black.
    assert np.all(g[math.ceil(foot) :, col] == 128)
    assert np.all(g[: math.floor(foot), col] == 0)
    # The end wall's depth as the renderer sees it: flat, so the same for the central columns
    # (the outer ones meet the side walls first).
    np.testing.assert_allclose(cam.wall_depths(x, WIDTH / 2, 0.0)[18:32], d, atol=1e-9)


@pytest.mark.parametrize("mount", MOUNTS)
def test_center_line_in_perspective(cams: dict[str, Camera], mount: str) -> None:
    # Driving along the line, 2.5 m of corridor ahead.
    cam = cams[mount]
    g = gray(cam.render(0.3, WIDTH / 2, 0.0)).astype(int)
    centre = g[:, 24:26].max(axis=1)  # the line straddles the two centre columns
    body_top = IMAGE_HEIGHT - math.ceil(cam.geometry.body_rows_at_centre)
    lower = range(IMAGE_HEIGHT // 2, body_top)
    # Lower half: light line at the centre, plain floor gray either side.
    assert all(centre[r] >= 200 for r in lower), centre
    assert np.all(np.abs(g[IMAGE_HEIGHT // 2 : body_top, [12, 37]] - 128) <= 2)
    # ~1 m ahead: the row seeing depth 1 m still shows the line clearly lighter than floor.
    row_1m = int(cam.geometry.horizon_row + cam.geometry.focal_px * cam.geometry.height / 1.0)
    assert centre[row_1m] >= 128 + 40, (row_1m, centre[row_1m])
    # Symmetric pose: the line's light is centred on the image's middle (between columns 24
    # and 25) in every row that shows it. (Not pixel-exact: texel edges fall on sample points.)
    for r in lower:
        weights = np.clip(g[r] - 128, 0, None)
        assert abs((weights * np.arange(IMAGE_WIDTH)).sum() / weights.sum() - 24.5) < 0.5


def test_line_offset_appears_on_the_right_side(cams: dict[str, Camera]) -> None:
    # Robot 0.1 m left of the line (y larger), facing +x: the line is on its right.
    g = gray(cams["nobody"].render(0.3, WIDTH / 2 + 0.1, 0.0)).astype(int)
    row = 20
    light = np.flatnonzero(g[row] > 180)
    assert light.size > 0 and light.min() > 25


def test_columns_run_left_to_right(cams: dict[str, Camera]) -> None:
    # Near the left wall (y = 0.6) facing +x, at an angle toward it: left columns see it nearer.
    cam = cams["nobody"]
    depth = cam.wall_depths(1.0, 0.45, math.radians(20))
    assert depth[0] < depth[-1]
    g = gray(cam.render(1.0, 0.45, math.radians(20)))
    black_rows = (g < 64).sum(axis=0)
    assert black_rows[:10].mean() > black_rows[-10:].mean()


def test_body_strip_at_the_bottom(cams: dict[str, Camera]) -> None:
    cam = cams["body"]
    expected = cam.geometry.body_rows_at_centre
    assert 3 <= expected <= 6
    rng = np.random.default_rng(1)
    for x, y, h in zip(
        rng.uniform(0.3, LENGTH - 0.3, 20),
        rng.uniform(0.15, WIDTH - 0.15, 20),
        rng.uniform(-math.pi, math.pi, 20),
        strict=True,
    ):
        img = cam.render(x, y, h)
        is_blue = blue(img)
        rows = np.flatnonzero(is_blue.any(axis=1))
        assert rows.min() >= IMAGE_HEIGHT - math.ceil(expected), rows
        # The strip is as tall at the centre column as the rim's pinhole row says.
        assert abs(is_blue[:, 25].sum() - expected) <= 1.0
        # Pixels fully inside the body are exactly body blue.
        assert np.all(img[-1, 20:30] == BODY_RGB)
    # The rim bulges: the strip is taller at the centre than at the edges (Fig. 6).
    assert is_blue[:, 25].sum() > is_blue[:, 0].sum()


def test_body_mask_is_bottom_only() -> None:
    share = make("body").body_mask
    assert share.shape == (IMAGE_HEIGHT, IMAGE_WIDTH)
    assert share[: IMAGE_HEIGHT - 6].sum() == 0
    assert np.all(share[-1] == 1.0)
    assert make("nobody").body_mask.sum() == 0


def test_nobody_never_sees_the_body(cams: dict[str, Camera]) -> None:
    cam = cams["nobody"]
    rng = np.random.default_rng(2)
    for x, y, h in zip(
        rng.uniform(0.1, LENGTH - 0.1, 200),
        rng.uniform(0.09, WIDTH - 0.09, 200),
        rng.uniform(-math.pi, math.pi, 200),
        strict=True,
    ):
        assert not blue(cam.render(x, y, h)).any()


@pytest.mark.parametrize("mount", MOUNTS)
def test_camera_pushed_into_a_wall_sees_only_wall(cams: dict[str, Camera], mount: str) -> None:
    # Body centre 1 cm closer to the end wall than the camera's offset: the lens is past the
    # wall's plane. The renderer must not look through the wall.
    cam = cams[mount]
    x = LENGTH - cam.geometry.forward + 0.01
    g = gray(cam.render(x, WIDTH / 2, 0.0))
    assert np.all(g[:-6] == 0)


def test_geometry_numbers() -> None:
    body = mount_geometry("body")
    nobody = mount_geometry("nobody")
    assert body.height < WALL_HEIGHT and nobody.height < WALL_HEIGHT
    assert nobody.forward >= 0.08  # at the front rim
    assert nobody.body_rows_at_centre == 0.0
    assert body.focal_px == pytest.approx(25 / math.tan(math.radians(30)))
    # Both see the floor from about 0.3 m ahead of the body's centre.
    assert 0.25 < body.nearest_floor < 0.35 and 0.25 < nobody.nearest_floor < 0.35
