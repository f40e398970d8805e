"""Courses: a turtle-style TOML description -> center line, walls, floor picture and start poses.

A course file holds, in metres and degrees::

    name = "figure8"
    arena = [3.0, 3.0]          # width, height of the floor
    road_width = 0.60
    wall_height = 0.15
    line_width = 0.03           # the white center line
    start = [1.5, 1.5, 0.0]     # where the turtle starts drawing: x, y, heading
    pieces = [{ straight = 0.55 }, { arc = 270, radius = 0.55 }, ...]   # arc > 0 turns left

    [starts.train]              # the training start: one position, several headings
    position = [1.5, 1.5]
    headings = [0, 90, 180, 270]

    [starts.test]               # test starts: every position x every heading
    positions = [[1.5, 1.5], [2.44, 2.44]]
    headings = [0, 45, 90, 135, 180, 225, 270, 315]

Everything else (walls, floor) is derived from the center line, so a course is data only.

What a course may ask for is bounded (the ``MAX_*`` constants below; docs/choices/world.md says
why each): every size is checked, and refused in one line naming the field, its value and the
limit, before any point, wall or pixel is made.
"""

from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

from dqnrobot.errors import DqnRobotError

Pose = tuple[float, float, float]

#: Floor picture colours (RGB). The paper: gray floor, white center line.
FLOOR_GRAY = (128, 128, 128)
LINE_WHITE = (255, 255, 255)
#: Metres per floor pixel: 1 cm keeps a 3 m course at 300 x 300 and the 3 cm line 3 pixels wide.
FLOOR_RESOLUTION = 0.01
#: Center-line sample spacing (m). 1 cm keeps the polyline within 0.1 mm of a 0.55 m arc.
CENTERLINE_STEP = 0.01
#: Wall rings are simplified to this tolerance (m): ~150 segments per course keep the camera, the
#: sensors and the per-reset space rebuild cheap; 2 mm is far below a camera pixel.
WALL_TOLERANCE = 0.002
#: A road closes when the turtle's end pose matches its start within these.
CLOSE_POSITION_TOL = 0.001
CLOSE_HEADING_TOL_DEG = 0.1

# --- limits: what a course file may ask for (docs/choices/world.md, "Limits") ------------------
#: A course file's size: the shipped ones are 2 kB; the file is read whole before it is parsed.
MAX_FILE_BYTES = 1 << 20
#: An arena's side (m): ten times the paper's 3 m. The floor picture is then at most
#: 3,000 x 3,000 pixels at 1 cm (27 MB; a run holds a few copies: the course, each camera's).
MAX_ARENA_SIDE = 30.0
#: The narrowest road and center line (m): a millimetre, a tenth of a floor pixel (the paper's
#: are 0.60 m and 3 cm); narrower ones leave the geometry nothing to draw.
MIN_WIDTH = 0.001
#: A wall's height (m): the paper's are 0.15 m; the camera sees black above a lens-high wall.
MAX_WALL_HEIGHT = 10.0
#: Pieces of the road: the shipped courses have 6 and 17.
MAX_PIECES = 1000
#: One arc's turn (degrees): an arc that turns more than a full circle only runs over itself.
MAX_ARC_DEG = 360.0
#: The whole center line (m): 500 m is 50,000 center-line points and a lap of 10,000 forward
#: steps of 5 cm (the paper's 8 is 7.4 m). The road's geometry grows faster than its length:
#: 5.5 s for 500 m of laps run over each other, 28 s for 1 km (measured, 2 cores).
MAX_ROAD_LENGTH = 500.0
#: Headings in one ``headings`` list: one a degree.
MAX_HEADINGS = 360
#: Test starts (positions x headings): the probe and Experiment 2 drive every one of them at
#: every test (the paper's 8 has 24).
MAX_TEST_STARTS = 1000
#: TOML integers are 64-bit; Python's reader takes larger ones, which no float can hold.
_INT64 = 1 << 63


@dataclass(frozen=True, eq=False)
class Track:
    """One course, with everything derived from its file. Arrays are read-only (tracks are cached).

    Attributes:
        name: the course's name (from the file).
        source: the file it was read from.
        arena: (width, height) of the floor in metres.
        road_width: road width between the walls (m).
        wall_height: wall height (m), for the camera.
        line_width: width of the white center line (m).
        start: the turtle's start pose (x, y, heading in radians).
        centerline: (M, 2) dense closed polyline of the road's center (first point repeated last).
        walls: (N, 4) wall segments x1, y1, x2, y2.
        floor: (H, W, 3) uint8 RGB floor picture; ``floor[i, j]`` covers
            ``x in [j*res, (j+1)*res)``, ``y in [i*res, (i+1)*res)`` (row 0 is y = 0).
        floor_resolution: metres per floor pixel.
        train_starts: training start poses (x, y, heading in radians).
        test_starts: test start poses, position-major (index = position * n_headings + heading).
        road: the road surface as a shapely polygon (walls are its boundary).
    """

    name: str
    source: Path
    arena: tuple[float, float]
    road_width: float
    wall_height: float
    line_width: float
    start: Pose
    centerline: np.ndarray
    walls: np.ndarray
    floor: np.ndarray
    floor_resolution: float
    train_starts: list[Pose]
    test_starts: list[Pose]
    road: Polygon = field(repr=False)

    def nearest(self, x: float, y: float) -> tuple[float, float, float, float]:
        """The center-line point nearest to (x, y).

        Args:
            x: query point x (m).
            y: query point y (m).

        Returns:
            ``(px, py, tangent, distance)``: the nearest point, the road's direction there in
            radians (the drawing direction; the opposite direction is equally a road direction)
            and the distance from (x, y) to it.
        """
        a = self.centerline[:-1]
        d = self._seg_delta
        t = ((x - a[:, 0]) * d[:, 0] + (y - a[:, 1]) * d[:, 1]) * self._seg_inv_len2
        np.clip(t, 0.0, 1.0, out=t)
        px = a[:, 0] + t * d[:, 0]
        py = a[:, 1] + t * d[:, 1]
        dist2 = (px - x) ** 2 + (py - y) ** 2
        k = int(np.argmin(dist2))
        tangent = math.atan2(d[k, 1], d[k, 0])
        return float(px[k]), float(py[k]), tangent, math.sqrt(float(dist2[k]))

    def offset(self, x: float, y: float) -> float:
        """Distance (m) from (x, y) to the center line.

        Args:
            x: query point x (m).
            y: query point y (m).
        """
        # GEOS on a prepared line is ~3x faster than the numpy scan in nearest(); this is per step
        return float(shapely.distance(self._line, shapely.points(x, y)))

    @functools.cached_property
    def _line(self) -> LineString:
        line = LineString(self.centerline)
        shapely.prepare(line)
        return line

    @functools.cached_property
    def _seg_delta(self) -> np.ndarray:
        return np.diff(self.centerline, axis=0)

    @functools.cached_property
    def _seg_inv_len2(self) -> np.ndarray:
        d = self._seg_delta
        return 1.0 / np.maximum((d * d).sum(axis=1), 1e-18)


def floor_picture(track: Track, center_line: bool = True) -> np.ndarray:
    """The floor picture a world paints: the course's, or with ``center_line`` False the same
    size in plain road gray (the camera study's road without its line).

    Args:
        track: the course.
        center_line: paint the white center line.
    """
    if center_line:
        return track.floor
    plain = np.empty_like(track.floor)
    plain[...] = np.array(FLOOR_GRAY, dtype=np.uint8)
    return plain


def track_names() -> list[str]:
    """Names of the courses shipped with the package (``dqnrobot/tracks/*.toml``)."""
    folder = resources.files("dqnrobot") / "tracks"
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def _is_file(p: Path) -> bool:
    """``p.is_file()``, False too for a name the system refuses (too long: ENAMETOOLONG)."""
    try:
        return p.is_file()
    except OSError:
        return False


def _resolve(name_or_path: str | Path) -> Path:
    text = str(name_or_path)
    p = Path(text)
    if text.endswith(".toml") or p.parent != Path("."):
        if not _is_file(p):
            raise DqnRobotError(f"course file not found: {_short(text, 1000)}")
        return p
    candidate = Path(str(resources.files("dqnrobot") / "tracks" / f"{text}.toml"))
    if _is_file(candidate):
        return candidate
    raise DqnRobotError(f"unknown course {_short(text, 1000)}; known: {', '.join(track_names())}")


def load_track(name_or_path: str | Path) -> Track:
    """Load and validate a course.

    Args:
        name_or_path: a package course name (``"figure8"``, ``"concave"``) or a path to a
            ``.toml`` course file.

    Raises:
        DqnRobotError: unknown course, unreadable file, a missing or mistyped field, a road that
            does not close, or a start pose off the road (the message names the file and field).
    """
    path = _resolve(name_or_path)
    try:
        stat = path.stat()
    except OSError as e:
        raise DqnRobotError(f"cannot read course file {path}: {e.strerror}") from None
    if stat.st_size > MAX_FILE_BYTES:
        # Checked before reading: tomllib holds the whole text and every value it parses.
        raise DqnRobotError(
            f"course file {path} is {stat.st_size:,} bytes; a course file may have at most "
            f"{MAX_FILE_BYTES:,} (1 MiB)"
        )
    return _load_cached(str(path.resolve()), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=16)
def _load_cached(path_str: str, _mtime_ns: int, _size: int) -> Track:
    path = Path(path_str)
    try:
        with path.open("rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise DqnRobotError(f"malformed TOML in course file {path}: {e}") from None
    except OSError as e:
        raise DqnRobotError(f"cannot read course file {path}: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise DqnRobotError(f"course file {path} is not UTF-8 text: {e.reason}") from None
    return _build(data, path)


# --- validation helpers -------------------------------------------------------------------------


def _num(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    if isinstance(v, int):  # math.isfinite raises on an int too large for a float
        return -_INT64 <= v < _INT64
    return math.isfinite(v)


def _fmt(v: float) -> str:
    """A number as a message quotes it: ``3000``, ``0.55``, ``1e+12``."""
    return f"{v:g}"


def _field(data: dict[str, Any], key: str, where: str) -> Any:
    if key not in data:
        raise DqnRobotError(f"{where}: missing field '{key}'")
    return data[key]


def _positive(data: dict[str, Any], key: str, where: str) -> float:
    v = _field(data, key, where)
    if not _num(v) or v <= 0:
        raise DqnRobotError(f"{where}: field '{key}' must be a number > 0, got {_short(v)}")
    return float(v)


def _vector(v: Any, n: int, key: str, where: str) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n or not all(_num(e) for e in v):
        raise DqnRobotError(
            f"{where}: field '{key}' must be a list of {n} numbers, got {_short(v)}"
        )
    return tuple(float(e) for e in v)


def _headings(v: Any, key: str, where: str) -> list[float]:
    if isinstance(v, list) and len(v) > MAX_HEADINGS:
        raise DqnRobotError(
            f"{where}: field '{key}' has {len(v)} headings; at most {MAX_HEADINGS} (one a degree)"
        )
    if not isinstance(v, list) or not v or not all(_num(e) for e in v):
        raise DqnRobotError(
            f"{where}: field '{key}' must be a non-empty list of degrees, got {_short(v)}"
        )
    return [math.radians(float(e)) for e in v]


def _short(v: Any, limit: int = 80) -> str:
    """``repr(v)``, cut to ``limit`` characters: a message stays one readable line."""
    text = repr(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --- geometry -----------------------------------------------------------------------------------


#: A checked piece: ("straight", length, 0.0) or ("arc", degrees, radius).
Piece = tuple[str, float, float]


def _pieces(pieces: Any, arena: tuple[float, ...], where: str) -> list[Piece]:
    """Check every piece and the road's length against the limits, before any point is made.

    A piece longer than the arena's perimeter cannot stay inside the arena (a straight is at most
    its diagonal; an arc of at most a full circle is a convex curve, no longer than the
    perimeter of any rectangle that holds it), so that limit refuses no course that fits.
    """
    if not isinstance(pieces, list) or not pieces:
        raise DqnRobotError(f"{where}: field 'pieces' must be a non-empty list of tables")
    if len(pieces) > MAX_PIECES:
        raise DqnRobotError(
            f"{where}: field 'pieces' has {len(pieces):,} pieces; at most {MAX_PIECES:,}"
        )
    perimeter = 2.0 * (arena[0] + arena[1])
    checked: list[Piece] = []
    total = 0.0
    for i, piece in enumerate(pieces):
        here = f"{where}: pieces[{i}]"
        if not isinstance(piece, dict):
            raise DqnRobotError(
                f"{here} must be a table like {{ straight = 0.5 }}, got {_short(piece)}"
            )
        keys = set(piece)
        if keys == {"straight"}:
            length = _positive(piece, "straight", here)
            checked.append(("straight", length, 0.0))
            what = f"field 'straight' = {_fmt(length)} m"
        elif keys == {"arc", "radius"}:
            deg = piece["arc"]
            if not _num(deg) or deg == 0:
                raise DqnRobotError(f"{here}: field 'arc' must be a non-zero number of degrees")
            if abs(deg) > MAX_ARC_DEG:
                raise DqnRobotError(
                    f"{here}: field 'arc' = {_fmt(deg)} degrees turns more than a full circle; "
                    f"at most {_fmt(MAX_ARC_DEG)} either way"
                )
            radius = _positive(piece, "radius", here)
            checked.append(("arc", float(deg), radius))
            length = math.radians(abs(float(deg))) * radius
            what = f"arc = {_fmt(deg)} degrees of radius {_fmt(radius)} m: {_fmt(length)} m"
        else:
            raise DqnRobotError(
                f"{here} must have either 'straight' or 'arc' and 'radius', "
                f"got keys {_short(sorted(keys))}"
            )
        if length > perimeter:
            raise DqnRobotError(
                f"{here}: {what} is longer than the arena's perimeter, {_fmt(perimeter)} m: "
                f"no piece that long stays inside the arena"
            )
        total += length
    if total > MAX_ROAD_LENGTH:
        raise DqnRobotError(
            f"{where}: field 'pieces' makes a road {_fmt(total)} m long; at most "
            f"{_fmt(MAX_ROAD_LENGTH)} m"
        )
    return checked


def _turtle(start: Pose, pieces: list[Piece]) -> tuple[np.ndarray, Pose]:
    """Walk the checked pieces from ``start``; return the dense polyline and the end pose."""
    x, y, h = start
    pts = [(x, y)]
    for kind, a, radius in pieces:
        if kind == "straight":
            length = a
            n = max(1, math.ceil(length / CENTERLINE_STEP))
            for k in range(1, n + 1):
                s = length * k / n
                pts.append((x + s * math.cos(h), y + s * math.sin(h)))
            x, y = pts[-1]
        else:
            sweep = math.radians(a)
            side = 1.0 if sweep > 0 else -1.0  # centre to the left for a left (CCW) turn
            cx, cy = x - side * radius * math.sin(h), y + side * radius * math.cos(h)
            phi0 = math.atan2(y - cy, x - cx)
            n = max(2, math.ceil(abs(sweep) * radius / CENTERLINE_STEP))
            for k in range(1, n + 1):
                phi = phi0 + sweep * k / n
                pts.append((cx + radius * math.cos(phi), cy + radius * math.sin(phi)))
            x, y = pts[-1]
            h += sweep
    return np.asarray(pts, dtype=np.float64), (x, y, h)


def _wall_segments(road: Polygon) -> np.ndarray:
    rings = [road.exterior, *road.interiors]
    segs = []
    for ring in rings:
        c = np.asarray(shapely.simplify(ring, WALL_TOLERANCE).coords)
        segs.append(np.hstack([c[:-1], c[1:]]))
    return np.vstack(segs)


def _floor(centerline: LineString, arena: tuple[float, ...], line_width: float) -> np.ndarray:
    res = FLOOR_RESOLUTION
    w, h = math.ceil(arena[0] / res - 1e-9), math.ceil(arena[1] / res - 1e-9)
    img = np.empty((h, w, 3), dtype=np.uint8)
    img[:] = FLOOR_GRAY
    line = centerline.buffer(line_width / 2, cap_style="flat", join_style="round")
    polys = list(line.geoms) if hasattr(line, "geoms") else [line]
    shift = 4  # sub-pixel vertices for cv2

    def px(ring: Any) -> np.ndarray:
        # pixel (i, j) has its centre at ((j + 0.5) res, (i + 0.5) res); row 0 is y = 0
        c = np.asarray(ring.coords) / res - 0.5
        return np.round(c * (1 << shift)).astype(np.int32)

    for poly in polys:
        if poly.is_empty:  # nothing to paint (and cv2 refuses an empty outline)
            continue
        cv2.fillPoly(img, [px(poly.exterior)], LINE_WHITE, lineType=cv2.LINE_8, shift=shift)
        for hole in poly.interiors:
            cv2.fillPoly(img, [px(hole)], FLOOR_GRAY, lineType=cv2.LINE_8, shift=shift)
    return img


def _starts(data: dict[str, Any], road: Polygon, where: str) -> tuple[list[Pose], list[Pose]]:
    """The training and test start poses, checked against their limits and the road."""
    starts = _field(data, "starts", where)
    if not isinstance(starts, dict):
        raise DqnRobotError(f"{where}: field 'starts' must be a table with 'train' and 'test'")
    train = _field(starts, "train", f"{where}: [starts]")
    test = _field(starts, "test", f"{where}: [starts]")
    if not isinstance(train, dict) or not isinstance(test, dict):
        raise DqnRobotError(f"{where}: 'starts.train' and 'starts.test' must be tables")
    tw = f"{where}: [starts.train]"
    tx, ty = _vector(_field(train, "position", tw), 2, "position", tw)
    train_starts = [(tx, ty, h) for h in _headings(_field(train, "headings", tw), "headings", tw)]
    sw = f"{where}: [starts.test]"
    positions = _field(test, "positions", sw)
    if not isinstance(positions, list) or not positions:
        raise DqnRobotError(f"{sw}: field 'positions' must be a non-empty list of [x, y]")
    test_heads = _headings(_field(test, "headings", sw), "headings", sw)
    if len(positions) * len(test_heads) > MAX_TEST_STARTS:
        raise DqnRobotError(
            f"{sw}: {len(positions):,} positions x {len(test_heads)} headings make "
            f"{len(positions) * len(test_heads):,} test starts; at most {MAX_TEST_STARTS:,}"
        )
    test_starts = []
    for k, p in enumerate(positions):
        px_, py_ = _vector(p, 2, f"positions[{k}]", sw)
        test_starts += [(px_, py_, h) for h in test_heads]
    for label, poses in (("starts.train", train_starts), ("starts.test", test_starts)):
        for x, y, _ in poses:
            if not road.contains(Point(x, y)):
                raise DqnRobotError(f"{where}: a '{label}' position ({x}, {y}) is off the road")
    return train_starts, test_starts


#: A course's fields before its road: name, arena, road width, wall height, line width, start.
Header = tuple[str, tuple[float, ...], float, float, float, Pose]


def _header(data: dict[str, Any], where: str) -> Header:
    """The course's scalar fields, checked against their types and limits."""
    name = _field(data, "name", where)
    if not isinstance(name, str) or not name:
        raise DqnRobotError(f"{where}: field 'name' must be a non-empty string, got {_short(name)}")
    arena = _vector(_field(data, "arena", where), 2, "arena", where)
    if min(arena) <= 0:
        raise DqnRobotError(f"{where}: field 'arena' must be two sizes > 0, got {list(arena)}")
    if max(arena) > MAX_ARENA_SIDE:
        # The floor picture has arena / FLOOR_RESOLUTION pixels a side (and so has the pybullet
        # world's floor texture): refused here, before any of it is made.
        raise DqnRobotError(
            f"{where}: field 'arena' = [{_fmt(arena[0])}, {_fmt(arena[1])}] m: each side may be "
            f"at most {_fmt(MAX_ARENA_SIDE)} m (a floor picture of "
            f"{round(MAX_ARENA_SIDE / FLOOR_RESOLUTION):,} pixels a side)"
        )
    road_width = _positive(data, "road_width", where)
    wall_height = _positive(data, "wall_height", where)
    line_width = _positive(data, "line_width", where)
    if line_width >= road_width:
        raise DqnRobotError(f"{where}: field 'line_width' must be smaller than 'road_width'")
    if line_width < MIN_WIDTH:
        raise DqnRobotError(
            f"{where}: field 'line_width' = {_fmt(line_width)} m; at least {_fmt(MIN_WIDTH)} m"
        )
    if road_width >= min(arena):
        raise DqnRobotError(
            f"{where}: field 'road_width' = {_fmt(road_width)} m: the road must be narrower "
            f"than the arena's shorter side, {_fmt(min(arena))} m"
        )
    if wall_height > MAX_WALL_HEIGHT:
        raise DqnRobotError(
            f"{where}: field 'wall_height' = {_fmt(wall_height)} m; at most "
            f"{_fmt(MAX_WALL_HEIGHT)} m"
        )
    sx, sy, sh = _vector(_field(data, "start", where), 3, "start", where)
    if not (0.0 <= sx <= arena[0] and 0.0 <= sy <= arena[1]):
        # The road begins there, so it lies in the arena; checked before the walk, which keeps
        # every point within the road's length of it.
        raise DqnRobotError(
            f"{where}: field 'start' = [{_fmt(sx)}, {_fmt(sy)}, {_fmt(sh)}] lies outside the "
            f"arena [0, {_fmt(arena[0])}] x [0, {_fmt(arena[1])}]"
        )
    start: Pose = (sx, sy, math.radians(sh))
    return name, arena, road_width, wall_height, line_width, start


def _build(data: dict[str, Any], path: Path) -> Track:
    where = f"course file {path}"
    name, arena, road_width, wall_height, line_width, start = _header(data, where)
    sx, sy = start[0], start[1]
    pts, (ex, ey, eh) = _turtle(start, _pieces(_field(data, "pieces", where), arena, where))
    gap = math.hypot(ex - sx, ey - sy)
    turn = (math.degrees(eh - start[2]) + 180.0) % 360.0 - 180.0
    if gap > CLOSE_POSITION_TOL or abs(turn) > CLOSE_HEADING_TOL_DEG:
        raise DqnRobotError(
            f"{where}: the road does not close: it ends at ({ex:.4f}, {ey:.4f}, "
            f"{math.degrees(eh):.2f} deg), {gap * 1000:.1f} mm and {turn:.2f} deg from 'start'"
        )
    pts[-1] = pts[0]  # close exactly; the gap is below tolerance
    line = LineString(pts)
    road = line.buffer(road_width / 2, cap_style="flat", join_style="round")
    if not isinstance(road, Polygon):
        raise DqnRobotError(f"{where}: the road is not one connected surface")
    minx, miny, maxx, maxy = road.bounds
    if minx < 0 or miny < 0 or maxx > arena[0] or maxy > arena[1]:
        raise DqnRobotError(
            f"{where}: the walls leave the arena: bounds ({minx:.3f}, {miny:.3f}, "
            f"{maxx:.3f}, {maxy:.3f}) vs arena {list(arena)}"
        )

    train_starts, test_starts = _starts(data, road, where)
    walls = _wall_segments(road)
    floor = _floor(line, arena, line_width)
    for a in (pts, walls, floor):
        a.setflags(write=False)
    return Track(
        name=name,
        source=path,
        arena=(arena[0], arena[1]),
        road_width=road_width,
        wall_height=wall_height,
        line_width=line_width,
        start=start,
        centerline=pts,
        walls=walls,
        floor=floor,
        floor_resolution=FLOOR_RESOLUTION,
        train_starts=train_starts,
        test_starts=test_starts,
        road=road,
    )
