"""The input surface, fuzzed (hypothesis): course files, ``--set`` values, method files and study
files, generated, each through the real CLI (typer's CliRunner, in this process).

Whatever is generated, the command ends in one of two ways: a run that works (exit code 0), or
exit code 2 with exactly one ``error:`` line on stderr and nothing else, never a traceback; and
it writes nothing into the results folder it is given, which already holds a finished run and
a file: a refusal leaves it byte for byte as it was, a run that works adds its own run folder
and changes nothing that was there.

The generators start from valid inputs (a small course, the tiny protocol) and change them:
a value of the right type, out of range, of another type, NaN or infinite, beyond 64 bits, far
too large for the machine; a field missing, an unknown one; a file cut short or not text. The
keys that set a run's length (its steps, tests and test runs) get only short values, or
invalid ones: a valid long run would work, just not in a test's time.

Budgets: ``make test`` runs a short one (the same examples every time, a few seconds per
property); ``DQNROBOT_FUZZ=long`` runs ``DQNROBOT_FUZZ_EXAMPLES`` (default 2,000) random examples
per property, for as long as that takes (docs/reliability.md quotes a long run's count).
"""

from __future__ import annotations

import math
import os
import re
import tempfile
import tomllib
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import pytest
from click.testing import Result
from helpers import RING, files_digest, tree_digest
from hypothesis import HealthCheck, Phase, event, example, given, settings
from hypothesis import strategies as st
from hypothesis.errors import InvalidArgument
from typer.testing import CliRunner

from dqnrobot.cli import app
from dqnrobot.config import CHOICES, FIELDS

LONG = os.environ.get("DQNROBOT_FUZZ") == "long"
#: Examples per property: the short budget of ``make test``, or the long one on demand.
EXAMPLES = {
    "course": 20,
    "set": 30,
    "method": 15,
    "study": 10,
}


def budget(name: str) -> settings:
    """The hypothesis settings of one property: short and the same every time by default."""
    if LONG:
        n = int(os.environ.get("DQNROBOT_FUZZ_EXAMPLES", "2000"))
        return settings(
            max_examples=n,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
            # Reported as found: shrinking an input that trains runs can take many minutes.
            phases=[Phase.explicit, Phase.generate],
        )
    return settings(
        max_examples=EXAMPLES[name],
        deadline=None,
        database=None,  # nothing written into the checkout (.hypothesis/)
        derandomize=True,
        suppress_health_check=list(HealthCheck),
    )


#: The keys that set how long a run takes, and the short protocol every generated run starts
#: from (a fuzzed value of one of these keys is short or invalid).
LENGTH_KEYS = (
    "warmup_steps",
    "test_interval",
    "num_tests",
    "test_max_steps",
    "train_max_steps",
    "target_update_interval",
)
TINY = {
    "warmup_steps": 8,
    "test_interval": 4,
    "target_update_interval": 4,
    "num_tests": 1,
    "test_max_steps": 3,
    "batch_size": 4,
    "train_max_steps": 10,
    "replay_capacity": 64,
    "probe_starts": False,
}


# --- TOML text of generated values -------------------------------------------------------------


def toml_value(v: Any) -> str:
    """``v`` as a TOML value (an inline table for a dict)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def toml_string(text: str) -> str:
    """A TOML basic string: backslash, quote and control characters escaped."""

    def escape(c: str) -> str:
        if c in '"\\':
            return "\\" + c
        return f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c

    return '"' + "".join(escape(c) for c in text) + '"'


def toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else toml_string(k)


def toml_document(data: dict[str, Any]) -> str:
    """A TOML document of ``data``: one ``key = value`` line per key (tables inline)."""
    return "".join(f"{toml_key(k)} = {toml_value(v)}\n" for k, v in data.items())


# --- values ------------------------------------------------------------------------------------

EDGES = [0, -1, 1, 2**63, -(2**63) - 1, 10**30, 1e9, 1e12, 1e300, -1e300, 5e-324, 3000.0, 30.0]
numbers = st.one_of(
    st.integers(-10, 10),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(EDGES),
    st.integers(),
)
scalars = st.one_of(numbers, st.booleans(), st.text(max_size=12))
anything = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=8,
)


def short_or_invalid() -> st.SearchStrategy[Any]:
    """A value for a key that sets a run's length: short (0..12 steps, or an invalid count),
    beyond 64 bits, or of another type."""
    return st.one_of(
        st.integers(-3, 12),
        st.integers(min_value=2**63),
        st.integers(max_value=-(2**63)),
        st.floats(-3.0, 12.0),
        st.floats(min_value=1e19),  # a float that is a whole number becomes an int
        st.sampled_from([math.nan, math.inf, -math.inf]),
        st.booleans(),
        st.text(max_size=8),
    )


def value_for(key: str) -> st.SearchStrategy[Any]:
    """A value for config key ``key``: mostly of its type (inside and outside its range), now
    and then anything."""
    kind = FIELDS[key] if isinstance(FIELDS[key], str) else FIELDS[key].__name__
    if key in LENGTH_KEYS:
        typed: st.SearchStrategy[Any] = short_or_invalid()
    elif key == "batch_size":
        typed = st.one_of(st.integers(-3, 12), st.integers(min_value=13), st.floats(-1.0, 8.0))
    elif key == "replay_capacity":
        typed = st.one_of(
            st.integers(-3, 5000),
            st.integers(0, 15).map(lambda e: 10**e),
            st.integers(min_value=2**62),
        )
    elif kind == "int":
        typed = st.one_of(st.integers(-3, 20), st.integers(), st.sampled_from(EDGES))
    elif kind == "float":
        typed = st.one_of(
            st.floats(-2.0, 2.0),
            st.floats(allow_nan=True, allow_infinity=True),
            st.sampled_from([0.0, 0.5, 0.99, 1.0, 0.12, 0.145, 0.08, 45.0, 15.0]),
        )
    elif kind == "bool":
        typed = st.booleans()
    elif key in CHOICES:
        typed = st.sampled_from(CHOICES[key]) | st.text(max_size=10)
    elif key == "track":
        typed = st.sampled_from(["figure8", "concave", "nowhere", "x.toml", "/", ""]) | st.text()
    else:
        typed = st.text(max_size=10)
    return st.one_of(typed, typed, typed, anything)


def set_items() -> st.SearchStrategy[list[str]]:
    """1-4 ``--set`` items: ``KEY=VALUE`` with a value as TOML or a bare word, or junk."""
    typed = st.sampled_from(sorted(FIELDS)).flatmap(
        lambda k: value_for(k).map(lambda v: f"{k}={toml_value(v)}")
    )
    bare = st.sampled_from(sorted(FIELDS)).flatmap(
        lambda k: st.text(max_size=12).map(lambda v: f"{k}={v}")
    )
    junk = st.text(max_size=20) | st.text(max_size=8).map(lambda k: f"{k}=1")
    return st.lists(st.one_of(typed, typed, typed, bare, junk), min_size=1, max_size=4)


# --- the CLI, in a results folder that already holds something ---------------------------------


@contextmanager
def workspace() -> Iterator[Path]:
    """A fresh folder with ``results/`` holding a finished run of method-a and a README."""
    with tempfile.TemporaryDirectory(prefix="dqnrobot-fuzz-") as d:
        root = Path(d)
        run = root / "results" / "method-a" / "seed-0"
        run.mkdir(parents=True)
        (run / "config.json").write_text('{"method": "method-a"}\n')
        (run / "DONE").write_text("earlier\n")
        (root / "results" / "README.md").write_text("# results\n")
        yield root


def invoke(args: list[str]) -> Result:
    return CliRunner().invoke(app, args)


def check(r: Result, results: Path, before: dict[str, str], before_files: dict[str, str]) -> None:
    """The property: a run that works, or one ``error:`` line with exit code 2; nothing that
    was in ``results`` changed, and nothing at all written on a refusal."""
    crashed = r.exception is not None and not isinstance(r.exception, SystemExit)
    assert not crashed, f"{type(r.exception).__name__}: {r.exception}\n{r.output}"
    assert "Traceback" not in r.output
    # --hypothesis-show-statistics counts them: how many inputs trained, how many were refused
    with suppress(InvalidArgument):  # outside a hypothesis test there are no events
        event("a run that works" if r.exit_code == 0 else "refused")
    if r.exit_code == 2:
        lines = r.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
        assert tree_digest(results) == before
    else:
        assert r.exit_code == 0, r.output
        after = files_digest(results)
        assert {k: after.get(k) for k in before_files} == before_files


def run_cli(root: Path, args: list[str], sets: list[str]) -> None:
    """``dqnrobot run ARGS --out results --set ...`` checked by :func:`check`."""
    results = root / "results"
    before, before_files = tree_digest(results), files_digest(results)
    argv = ["run", *args, "--out", str(results), "--no-progress"]
    argv += [a for s in sets for a in ("--set", s)]
    check(invoke(argv), results, before, before_files)


def tiny_sets(drop: tuple[str, ...] = ()) -> list[str]:
    return [f"{k}={toml_value(v)}" for k, v in TINY.items() if k not in drop]


# --- course files ------------------------------------------------------------------------------

BASE_COURSE = tomllib.loads(RING)
COURSE_FIELDS = [
    "name",
    "arena",
    "road_width",
    "wall_height",
    "line_width",
    "start",
    "pieces",
    "starts",
]


def usually(valid: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    """``valid`` three times in four, anything the fourth."""
    # hypothesis leans to small draws: the valid value is the small one
    return st.integers(0, 3).flatmap(lambda i: anything if i == 3 else valid)


def plausible_course_value(field: str) -> st.SearchStrategy[Any]:
    """A value for a course field that a course could well have (most of them still load)."""
    base = BASE_COURSE[field]
    if field == "name":
        return st.text(min_size=1, max_size=30)
    if field == "arena":
        return st.tuples(st.floats(3.0, 30.0), st.floats(3.0, 30.0)).map(list)
    if field == "road_width":
        return st.floats(0.05, 0.9)
    if field == "wall_height":
        return st.floats(1e-3, 10.0)
    if field == "line_width":
        return st.floats(1e-3, 0.2)
    if field == "start":
        return st.floats(-720.0, 720.0).map(lambda h: [*base[:2], h])
    if field == "pieces":
        return st.integers(1, 30).map(lambda k: base * k)  # the ring, k laps over itself
    if field == "starts":
        heads = st.lists(st.floats(-720.0, 720.0), min_size=1, max_size=40)
        positions = st.lists(st.sampled_from(base["test"]["positions"]), min_size=1, max_size=20)
        return st.tuples(heads, heads, positions).map(
            lambda t: {
                "train": {**base["train"], "headings": t[0]},
                "test": {"positions": t[2], "headings": t[1]},
            }
        )
    return st.just(base)


def course_value(field: str) -> st.SearchStrategy[Any]:
    """A value for a course field: one a course could have, one beyond a limit, one of another
    type or shape."""
    base = BASE_COURSE[field]
    if field == "arena":
        big = st.sampled_from([[3000.0, 3000.0], [30.0, 30.0], [30.01, 3.0], [1e300, 1e300]])
        wild = st.one_of(big, st.tuples(st.floats(0.0, 40.0), st.floats(0.0, 40.0)).map(list))
    elif field == "pieces":
        laps = st.integers(1, 1300).map(lambda k: base * k)  # beyond the pieces and length
        one = st.tuples(
            st.integers(0, len(base) - 1), st.sampled_from(["straight", "arc", "radius"])
        )
        changed = one.flatmap(
            lambda ik: numbers.map(lambda v: _replace_piece(base, ik[0], ik[1], v))
        )
        wild = st.one_of(laps, changed, st.lists(anything, max_size=3))
    elif field == "starts":
        heads = st.integers(0, 400).flatmap(
            lambda n: st.lists(numbers, min_size=n, max_size=n) | st.just([0.0] * n)
        )
        positions = st.integers(1, 600).map(lambda n: base["test"]["positions"][:1] * n)
        wild = st.one_of(
            st.tuples(heads, positions).map(
                lambda hp: {
                    "train": base["train"],
                    "test": {"positions": hp[1], "headings": hp[0]},
                }
            ),
            heads.map(lambda h: {"train": {**base["train"], "headings": h}, "test": base["test"]}),
        )
    elif isinstance(base, list):
        wild = st.lists(numbers, min_size=len(base), max_size=len(base))
    elif isinstance(base, str):
        wild = st.text()
    else:
        wild = numbers
    return st.one_of(plausible_course_value(field), plausible_course_value(field), wild, anything)


def _replace_piece(pieces: list[dict[str, Any]], i: int, key: str, value: Any) -> list[Any]:
    out = [dict(p) for p in pieces]
    if key == "radius" and "radius" not in out[i]:
        out[i] = {"arc": 90, "radius": value}
    elif key == "arc":
        out[i] = {"arc": value, "radius": out[i].get("radius", 0.4)}
    else:
        out[i] = {key: value}
    return out


MISSING = object()


@st.composite
def course_texts(draw: Callable[..., Any]) -> bytes:
    """A course file's bytes: RING with some fields changed, missing or added; or RING cut
    short, or text that is not TOML, or bytes that are not UTF-8."""
    kind = draw(st.sampled_from(["fields", "fields", "fields", "fields", "cut", "junk", "binary"]))
    if kind == "cut":
        return RING.encode()[: draw(st.integers(0, len(RING)))]
    if kind == "junk":
        return draw(st.text()).encode("utf-8", "surrogatepass")
    if kind == "binary":
        return draw(st.binary(max_size=200))
    data = dict(BASE_COURSE)
    for field in draw(st.lists(st.sampled_from(COURSE_FIELDS), min_size=1, max_size=3)):
        value = draw(st.one_of(course_value(field), st.just(MISSING)))
        if value is MISSING:
            data.pop(field, None)
        else:
            data[field] = value
    if draw(st.booleans()):
        data[draw(st.text(min_size=1, max_size=8))] = draw(anything)
    return toml_document(data).encode("utf-8", "surrogatepass")


#: What the long runs found, kept as examples of every run: walls lower than the camera's lens,
#: refused by the camera only once the run's folder was made; a center line too thin to paint.
FOUND_COURSES = [
    RING.replace("wall_height = 0.15", "wall_height = 0.125"),
    RING.replace("line_width = 0.03", "line_width = 3.053989325854963e-200"),
]


@budget("course")
@given(text=course_texts())
@example(text=FOUND_COURSES[0].encode())
@example(text=FOUND_COURSES[1].encode())
def test_any_course_file_is_a_run_that_works_or_one_error_line(text: bytes) -> None:
    with workspace() as root:
        course = root / "course.toml"
        course.write_bytes(text)
        run_cli(root, ["method-d", "--seed", "0"], [*tiny_sets(), f"track='{course}'"])


# --- --set values ------------------------------------------------------------------------------


@budget("set")
@given(items=set_items())
def test_any_set_value_is_a_run_that_works_or_one_error_line(items: list[str]) -> None:
    with workspace() as root:
        run_cli(root, ["method-d", "--seed", "0"], [*tiny_sets(), *items])


# --- method files ------------------------------------------------------------------------------


@st.composite
def method_layers(draw: Callable[..., Any]) -> dict[str, Any]:
    """A method file's keys: ``extends`` and a few config keys (typed, or anything), now and
    then an unknown key."""
    data: dict[str, Any] = {}
    known = st.sampled_from(["method-d", "method-a", "method-g", "paper", "quick"])
    extends = draw(
        st.one_of(
            known,
            known,
            known,
            st.just("SELF"),
            st.just("OTHER"),
            st.text(max_size=300),
            anything,
            st.just(MISSING),
        )
    )
    if extends is not MISSING:
        data["extends"] = extends
    keys = draw(st.lists(st.sampled_from(sorted(FIELDS)), max_size=4, unique=True))
    for key in keys:
        data[key] = draw(value_for(key))
    if draw(st.integers(0, 4)) == 4:
        data[draw(st.text(min_size=1, max_size=10))] = draw(anything)
    return data


@budget("method")
@given(first=method_layers(), second=method_layers(), junk=st.booleans() | st.text())
def test_any_method_file_is_a_run_that_works_or_one_error_line(
    first: dict[str, Any], second: dict[str, Any], junk: bool | str
) -> None:
    with workspace() as root:
        mine, other = root / "mine.toml", root / "other.toml"
        for path, data in ((mine, first), (other, second)):
            if data.get("extends") == "SELF":
                data["extends"] = str(path)
            elif data.get("extends") == "OTHER":
                data["extends"] = str(other if path == mine else mine)
            path.write_text(toml_document(data), encoding="utf-8", errors="surrogatepass")
        if isinstance(junk, str) and junk:
            other.write_text(junk, encoding="utf-8", errors="surrogatepass")
        # The run's length comes from the short protocol, given last (the method's own length
        # keys are still read and checked as it resolves).
        run_cli(root, [str(mine), "--seed", "0"], tiny_sets())


# --- study files -------------------------------------------------------------------------------

NAMES = st.one_of(
    st.sampled_from(["a", "b", "gamma", "0.9", "x-y"]),
    st.sampled_from(["a", "b", "gamma", "0.9", "x-y"]),
    st.sampled_from(["a_b", "", "long" * 70]),
    st.text(max_size=6),
)


def keys_table() -> st.SearchStrategy[dict[str, Any]]:
    """A table of 0-2 config keys, each with a value for it (or anything)."""
    return st.lists(st.sampled_from(sorted(FIELDS)), max_size=2, unique=True).flatmap(
        lambda ks: st.fixed_dictionaries({k: value_for(k) for k in ks})
    )


@st.composite
def study_documents(draw: Callable[..., Any]) -> dict[str, Any]:
    """A study file: a small grid (1-2 cells of 1-2 methods, the short protocol in [set]), or
    one far too large, with any field changed, missing or of another type."""
    methods = st.lists(st.sampled_from(["method-b", "method-d"]), min_size=1, max_size=2)
    levels = st.dictionaries(NAMES, usually(keys_table()), min_size=1, max_size=2)
    data: dict[str, Any] = {
        "description": draw(usually(st.text(max_size=20))),
        "protocol": draw(usually(st.sampled_from(["paper", "quick", "paper", "nowhere"]))),
        "seeds": draw(
            st.one_of(usually(st.integers(1, 2)), usually(st.integers(1, 2)), st.integers())
        ),
        "methods": draw(st.one_of(usually(methods), usually(methods), st.just(["method-z"]))),
        "set": {**TINY, **draw(keys_table())},
        "factors": draw(usually(st.dictionaries(NAMES, usually(levels), min_size=1, max_size=1))),
    }
    if draw(st.integers(0, 9)) == 9:  # a grid far beyond the limit on cells
        data["factors"] = {f"f{i}": {f"l{j}": {} for j in range(11)} for i in range(4)}
    if draw(st.integers(0, 3)) == 3:
        data["extra"] = draw(
            usually(
                st.lists(
                    st.fixed_dictionaries(
                        {"methods": usually(st.just(["method-c"]))},
                        optional={"where": usually(st.dictionaries(NAMES, NAMES, max_size=1))},
                    ),
                    max_size=1,
                )
            )
        )
    if draw(st.integers(0, 4)) == 4:
        del data[draw(st.sampled_from(sorted(data)))]
    return data


@budget("study")
@given(data=study_documents())
def test_any_study_file_is_a_run_that_works_or_one_error_line(data: dict[str, Any]) -> None:
    with workspace() as root:
        file = root / "mine.toml"
        file.write_text(toml_document(data), encoding="utf-8", errors="surrogatepass")
        results = root / "results"
        before, before_files = tree_digest(results), files_digest(results)
        argv = ["study", str(file), "--out", str(results), "--no-progress", "--seed", "0"]
        check(invoke(argv), results, before, before_files)


# --- what the long runs found in dqnrobot/config.py (not this module's to fix) -----------------

#: Method files that end in a traceback: a camera_preset of another type (TypeError: unhashable
#: type), an ``extends`` name too long for the file system (OSError: File name too long), a file
#: that is not UTF-8 (UnicodeDecodeError). Each should be one ``error:`` line.
CONFIG_FOUND = {
    "camera-preset-list": 'extends = "method-d"\ncamera_preset = []\n',
    "extends-too-long": f'extends = "{"x" * 300}"\n',
    "not-utf8": 'extends = "method-d"\ngamma = "\udcff"\n',
}


@pytest.mark.parametrize("text", list(CONFIG_FOUND.values()), ids=list(CONFIG_FOUND))
def test_method_files_the_long_run_found(text: str) -> None:
    with workspace() as root:
        mine = root / "mine.toml"
        mine.write_text(text, encoding="utf-8", errors="surrogateescape")
        run_cli(root, [str(mine), "--seed", "0"], tiny_sets())
