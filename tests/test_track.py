"""Courses: geometry of the shipped tracks and the validation of course files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point

from dqnrobot.errors import DqnRobotError
from dqnrobot.world.track import FLOOR_GRAY, LINE_WHITE, load_track, track_names

FIGURE8 = Path(__file__).resolve().parents[1] / "dqnrobot" / "tracks" / "figure8.toml"


def test_package_tracks_are_listed() -> None:
    assert {"figure8", "concave"} <= set(track_names())


def test_figure8_geometry() -> None:
    t = load_track("figure8")
    assert t.name == "figure8" and t.arena == (3.0, 3.0) and t.road_width == 0.6
    # closed dense center line, about 1 cm spacing: 4 straights of 0.55 + 2 x 270 deg of r 0.55
    length = float(np.linalg.norm(np.diff(t.centerline, axis=0), axis=1).sum())
    assert length == pytest.approx(4 * 0.55 + 2 * 1.5 * math.pi * 0.55, rel=1e-3)
    assert np.allclose(t.centerline[0], t.centerline[-1])
    # the 8's loops: outer walls 0.85 from the loop centres, 0.10 inside the arena
    minx, miny, maxx, maxy = t.road.bounds
    assert (minx, miny, maxx, maxy) == pytest.approx((0.1, 0.1, 2.9, 2.9), abs=1e-3)
    assert len(t.road.interiors) == 2  # one island inside each loop
    assert 100 <= len(t.walls) <= 500 and t.walls.shape[1] == 4
    # every wall point is road_width / 2 from the center line (the road is the buffer)
    ends = t.walls[:, :2]
    d = np.array([t.offset(x, y) for x, y in ends])
    assert np.allclose(d, 0.3, atol=2e-3)
    # the crossing: the four directions at the centre lie along the road
    for h in (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi):
        x, y = 1.5 + 0.25 * math.cos(h), 1.5 + 0.25 * math.sin(h)
        assert t.offset(x, y) == pytest.approx(0.0, abs=1e-9)


def test_figure8_starts() -> None:
    t = load_track("figure8")
    assert [round(math.degrees(h)) for *_, h in t.train_starts] == [0, 90, 180, 270]
    assert all(p[:2] == (1.5, 1.5) for p in t.train_starts)
    assert len(t.test_starts) == 24
    positions = sorted({p[:2] for p in t.test_starts})
    assert len(positions) == 3
    for x, y in positions:  # on the 8's slanted axis (the diagonal) and on the center line
        assert x == pytest.approx(y) and t.offset(x, y) < 1e-4
    heads = [round(math.degrees(h)) for *_, h in t.test_starts[:8]]
    assert heads == [0, 45, 90, 135, 180, 225, 270, 315]


def test_concave_geometry() -> None:
    t = load_track("concave")
    assert len(t.road.interiors) == 1 and len(t.train_starts) == 4 and len(t.test_starts) == 24
    minx, miny, maxx, maxy = t.road.bounds
    assert minx >= 0 and miny >= 0 and maxx <= 3 and maxy <= 3
    # counter-clockwise, the turns: six left, two right (the notch)
    d = np.diff(t.centerline, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    turn = np.diff(heading)
    assert math.degrees(turn.sum()) == pytest.approx(360, abs=1)
    assert math.degrees(turn[turn < 0].sum()) == pytest.approx(-180, abs=1)
    # walls stay apart: the island between the two arms and the notch is >= 0.15 m thick
    hole = t.road.interiors[0]
    assert Point(0.725, 2.0).within(t.road.convex_hull) and not t.road.contains(Point(0.725, 2.0))
    assert hole.distance(t.road.exterior) > 0.5


def test_floor_picture() -> None:
    t = load_track("figure8")
    assert t.floor.shape == (300, 300, 3) and t.floor.dtype == np.uint8
    assert t.floor_resolution == 0.01
    # row 0 is y = 0: the horizontal crossing straight (y = 1.5) is white at row 150
    assert tuple(t.floor[150, 170]) == LINE_WHITE
    assert tuple(t.floor[140, 170]) == FLOOR_GRAY
    # the vertical straight x = 1.5 at y = 1.8 (row 180, column 150)
    assert tuple(t.floor[180, 150]) == LINE_WHITE
    # the line is ~3 pixels wide
    assert 2 <= int((t.floor[100:200, 170] == 255).all(axis=1).sum()) <= 4
    assert not t.floor.flags.writeable


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "course.toml"
    p.write_text(text)
    return p


def _variant(old: str, new: str) -> str:
    text = FIGURE8.read_text()
    assert old in text
    return text.replace(old, new, 1)


def test_user_file_by_path(tmp_path: Path) -> None:
    t = load_track(_write(tmp_path, _variant('name = "figure8"', 'name = "mine"')))
    assert t.name == "mine" and len(t.test_starts) == 24


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("road_width = 0.60\n", "", "missing field 'road_width'"),
        ("road_width = 0.60", 'road_width = "wide"', "field 'road_width' must be a number"),
        ("arena = [3.0, 3.0]", "arena = [3.0]", "field 'arena' must be a list of 2 numbers"),
        (
            "{ straight = 0.55 },\n    { arc = 270",
            "{ straight = 0.50 },\n    { arc = 270",
            "does not close",
        ),
        ("{ arc = 270, radius = 0.55 }", "{ arc = 270, radius = -1 }", "field 'radius' must be"),
        ("{ arc = 270, radius = 0.55 }", "{ turn = 270 }", r"pieces\[1\] must have"),
        ("position = [1.5, 1.5]", "position = [1.9, 1.1]", "off the road"),
        ("[0.561091, 0.561091]", "[0.3, 0.3]", "off the road"),
        ("headings = [0, 90, 180, 270]", "headings = []", "field 'headings'"),
        ('name = "figure8"', "name = 8", "field 'name'"),
    ],
)
def test_bad_course_files(tmp_path: Path, old: str, new: str, message: str) -> None:
    path = _write(tmp_path, _variant(old, new))
    with pytest.raises(DqnRobotError, match=message) as err:
        load_track(path)
    assert str(path) in str(err.value)  # the message names the file


def test_bad_names(tmp_path: Path) -> None:
    with pytest.raises(DqnRobotError, match="unknown course 'nowhere'; known: .*figure8"):
        load_track("nowhere")
    with pytest.raises(DqnRobotError, match="course file not found"):
        load_track(tmp_path / "missing.toml")
    with pytest.raises(DqnRobotError, match="malformed TOML"):
        load_track(_write(tmp_path, "name = [\n"))


def test_nearest_gives_the_road_direction() -> None:
    t = load_track("figure8")
    px, py, tangent, dist = t.nearest(1.5 + 0.05, 1.2)  # beside the vertical straight (south)
    assert (px, py, dist) == pytest.approx((1.5, 1.2, 0.05), abs=1e-9)
    assert abs(math.sin(tangent)) == pytest.approx(1.0)


# --- limits: what a course file may ask for --------------------------------------------------


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (
            "arena = [3.0, 3.0]",
            "arena = [3000.0, 3.0]",
            r"field 'arena' = \[3000, 3\] m: each side may be at most 30 m \(a floor picture of "
            r"3,000 pixels a side\)",
        ),
        (
            "{ straight = 0.55 },\n    { arc = 270",
            "{ straight = 1e9 },\n    { arc = 270",
            r"pieces\[0\]: field 'straight' = 1e\+09 m is longer than the arena's perimeter, 12 m",
        ),
        (
            "{ arc = 270, radius = 0.55 }",
            "{ arc = 1e12, radius = 0.55 }",
            r"pieces\[1\]: field 'arc' = 1e\+12 degrees turns more than a full circle; at most 360",
        ),
        (
            "{ arc = 270, radius = 0.55 }",
            "{ arc = 270, radius = 1e6 }",
            r"pieces\[1\]: arc = 270 degrees of radius 1e\+06 m: 4\.71239e\+06 m is longer than "
            r"the arena's perimeter, 12 m",
        ),
        ("road_width = 0.60", "road_width = 3.5", r"field 'road_width' = 3\.5 m: the road must"),
        ("line_width = 0.03", "line_width = 1e-9", r"field 'line_width' = 1e-09 m; at least"),
        ("wall_height = 0.15", "wall_height = 1e300", r"field 'wall_height' = 1e\+300 m; at most"),
        (
            "start = [1.5, 1.5, 0.0]",
            "start = [1e300, 1.5, 0.0]",
            r"field 'start' = \[1e\+300, 1\.5, 0\] lies outside the arena \[0, 3\] x \[0, 3\]",
        ),
        (
            "headings = [0, 45, 90, 135, 180, 225, 270, 315]",
            "headings = [" + ", ".join(["0"] * 361) + "]",
            r"\[starts.test\]: field 'headings' has 361 headings; at most 360",
        ),
        (
            "positions = [[1.5, 1.5],",
            "positions = [" + "[1.5, 1.5], " * 126 + "[1.5, 1.5],",
            r"129 positions x 8 headings make 1,032 test starts; at most 1,000",
        ),
        (
            "arena = [3.0, 3.0]",
            "arena = [99999999999999999999999, 3.0]",
            r"field 'arena' must be a list of 2 numbers",
        ),
    ],
    ids=[
        "arena",
        "straight",
        "arc-turn",
        "arc-length",
        "road-width",
        "line-width",
        "wall-height",
        "start",
        "headings",
        "test-starts",
        "beyond-64-bits",
    ],
)
def test_course_limits_are_one_line_naming_field_value_and_limit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, old: str, new: str, message: str
) -> None:
    """Each limit refuses before anything is built: no center line walked, no floor painted."""
    import dqnrobot.world.track as track

    def never(*args: object) -> None:
        raise AssertionError("built before the limit was checked")

    monkeypatch.setattr(track, "_floor", never)
    if "starts" not in message and "headings" not in message:
        monkeypatch.setattr(track, "_turtle", never)
    path = _write(tmp_path, _variant(old, new))
    with pytest.raises(DqnRobotError, match=message) as err:
        load_track(path)
    assert str(err.value).startswith(f"course file {path}: ")
    assert "\n" not in str(err.value)


def test_pieces_and_road_length_limits(tmp_path: Path) -> None:
    text = FIGURE8.read_text()
    pieces = text.split("pieces = [\n", 1)[1].split("\n]", 1)[0]
    # 8 laps of the 8 over itself: 48 pieces, 59 m of road: a course that loads
    laps = text.replace(pieces, ",\n".join([pieces.rstrip(",")] * 8))
    assert len(load_track(_write(tmp_path, laps)).centerline) > 8 * 700
    many = text.replace(pieces, ",\n".join([pieces.rstrip(",")] * 170))
    with pytest.raises(DqnRobotError, match=r"field 'pieces' has 1,020 pieces; at most 1,000"):
        load_track(_write(tmp_path, many))
    long = text.replace(pieces, ",\n".join([pieces.rstrip(",")] * 70))
    with pytest.raises(DqnRobotError, match=r"makes a road 516\.854 m long; at most 500 m"):
        load_track(_write(tmp_path, long))


def test_a_course_file_over_a_mebibyte_is_refused_unread(tmp_path: Path) -> None:
    path = _write(tmp_path, FIGURE8.read_text() + "#" * (1 << 20) + "\n")
    size = path.stat().st_size
    with pytest.raises(DqnRobotError, match=f"is {size:,} bytes; a course file may have at most"):
        load_track(path)


def test_a_course_file_that_is_not_text(tmp_path: Path) -> None:
    path = tmp_path / "course.toml"
    path.write_bytes(b'name = "\xff"\n')
    with pytest.raises(DqnRobotError, match="is not UTF-8 text"):
        load_track(path)


def test_the_shipped_courses_are_well_inside_the_limits() -> None:
    import dqnrobot.world.track as track

    for name in track_names():
        t = load_track(name)
        assert max(t.arena) * 10 <= track.MAX_ARENA_SIDE
        length = float(np.linalg.norm(np.diff(t.centerline, axis=0), axis=1).sum())
        assert length * 40 < track.MAX_ROAD_LENGTH
        assert len(t.test_starts) * 40 < track.MAX_TEST_STARTS
