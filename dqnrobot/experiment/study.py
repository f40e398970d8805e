"""A study: a grid of config cells x methods x seeds, run through the same runner as ``run``.

A study file (TOML, ``experiments/studies/*.toml``)::

    description = "what the study asks"
    protocol = "paper"                 # a protocol overlay (``quick``, a path) or "paper" (none)
    seeds = 3                          # seeds 0..seeds-1 of every method in every cell
    methods = ["method-b", "method-c"] # in every cell

    [set]                              # config keys of every cell (after the protocol)
    num_tests = 20

    [factors.gamma]                    # a factor: its levels, each a set of config keys
    "0.9" = { gamma = 0.9 }
    "0.99" = { gamma = 0.99 }

    [[extra]]                          # more methods, only in the cells whose levels match
    methods = ["method-a", "method-d"]
    where = { gamma = "0.99" }

The cells are every combination of one level per factor, in the file's order; a cell's folder is
``<out>/<factor>-<level>_<factor>-<level>.../`` with the usual results layout inside, so
``plot``, ``report`` and ``evaluate`` work on a cell as on any results directory. Everything is
checked (every key of every level resolves into a valid config) before anything is written.
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dqnrobot.config import Config, experiments_dir, load_config, method_name
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.runner import MAX_SEEDS

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")
_TOP_KEYS = ("description", "protocol", "seeds", "methods", "set", "factors", "extra")
#: Where ``dqnrobot study`` writes a study by default: ``results/studies/<file stem>``.
STUDIES_OUT = Path("results") / "studies"
#: Cells of one grid: every one is resolved into configs when the file is read (the shipped
#: studies have 2 to 8).
MAX_CELLS = 10_000
#: A cell's folder name in bytes: the file systems' limit on one name (NAME_MAX).
MAX_CELL_NAME = 255


@dataclass(frozen=True)
class Cell:
    """One combination of levels.

    Attributes:
        name: the folder name, ``gamma-0.99_terminal-no``.
        levels: ``{factor: level}``.
        keys: the config keys the levels set, in factor order.
        methods: the methods trained in this cell.
    """

    name: str
    levels: dict[str, str]
    keys: list[tuple[str, dict[str, Any]]]
    methods: list[str]


@dataclass(frozen=True)
class Study:
    """A parsed study file.

    Attributes:
        path: the file.
        name: its stem (``sensitivity``).
        description: its ``description``.
        protocol: the protocol overlay or None for the paper's protocol.
        seeds: the seeds of every run.
        base: the keys of every cell.
        factors: ``{factor: {level: keys}}`` in the file's order.
        cells: the grid.
    """

    path: Path
    name: str
    description: str
    protocol: str | None
    seeds: list[int]
    base: dict[str, Any]
    factors: dict[str, dict[str, dict[str, Any]]]
    cells: list[Cell] = field(default_factory=list)

    @property
    def methods(self) -> list[str]:
        """Every method of any cell, first seen first."""
        return list(dict.fromkeys(m for c in self.cells for m in c.methods))

    def config(self, cell: Cell, method: str) -> Config:
        """The resolved config of one method in one cell."""
        layers = [(f"{self.path} [set]", self.base)]
        layers += [(f"{self.path} [factors.{f}.{lv}]", keys) for f, (lv, keys) in _zip(cell)]
        return load_config(method, self.protocol, layers=layers)


def _zip(cell: Cell) -> list[tuple[str, tuple[str, dict[str, Any]]]]:
    return [(f, (cell.levels[f], keys)) for f, keys in cell.keys]


def resolve_study_file(name_or_path: str | Path) -> Path:
    """A study file: a path, or a name under ``experiments/studies/``."""
    p = Path(name_or_path)
    if _is_file(p):
        return p
    if p.suffix != ".toml" and p.parent == Path("."):
        candidate = experiments_dir() / "studies" / f"{p}.toml"
        if _is_file(candidate):
            return candidate
    raise DqnRobotError(f"study file not found: {name_or_path}")


def _is_file(p: Path) -> bool:
    """``p.is_file()``, False too for a name the system refuses (too long: ENAMETOOLONG)."""
    try:
        return p.is_file()
    except OSError:
        return False


def _str_list(value: Any, key: str, where: str) -> list[str]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise DqnRobotError(f"{where}: '{key}' must be a non-empty list of method names")
    return list(dict.fromkeys(value))


def load_study(name_or_path: str | Path) -> Study:
    """Parse and check a study file; every cell's config is resolved once to find bad keys.

    Args:
        name_or_path: a study file or a name under ``experiments/studies/``.

    Raises:
        DqnRobotError: a malformed file, an unknown key, a bad level, or an empty grid.
    """
    path = resolve_study_file(name_or_path)
    where = str(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise DqnRobotError(f"malformed TOML in {path}: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DqnRobotError(f"cannot read {path}: {e}") from None
    unknown = [k for k in data if k not in _TOP_KEYS]
    if unknown:
        raise DqnRobotError(
            f"{where}: unknown study key {unknown[0]!r}; known: {', '.join(_TOP_KEYS)}"
        )
    methods = _str_list(data.get("methods"), "methods", where)
    seeds = data.get("seeds", 3)
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise DqnRobotError(f"{where}: 'seeds' must be an integer >= 1, got {seeds!r}")
    if seeds > MAX_SEEDS:
        raise DqnRobotError(f"{where}: 'seeds' = {seeds:.3g}; at most {MAX_SEEDS:,}")
    protocol = data.get("protocol", "paper")
    if not isinstance(protocol, str):
        raise DqnRobotError(f"{where}: 'protocol' must be a name or path, got {protocol!r}")
    base = data.get("set", {})
    if not isinstance(base, dict):
        raise DqnRobotError(f"{where}: [set] must be a table of config keys")
    factors = data.get("factors", {})
    if not isinstance(factors, dict) or not factors:
        raise DqnRobotError(f"{where}: the study has no [factors.<name>] table: an empty grid")
    for f, levels in factors.items():
        if not _NAME.match(f) or "_" in f:
            raise DqnRobotError(f"{where}: factor name {f!r} must be letters, digits, '.', '-'")
        if not isinstance(levels, dict) or not levels:
            raise DqnRobotError(f"{where}: factor {f!r} has no levels: an empty grid")
        for lv, keys in levels.items():
            if not _NAME.match(lv) or "_" in lv:
                raise DqnRobotError(
                    f"{where}: level name {f}.{lv!r} must be letters, digits, '.', '-', '+'"
                )
            if not isinstance(keys, dict):
                raise DqnRobotError(f"{where}: level {f}.{lv} must be a table of config keys")
    extras = data.get("extra", [])
    if not isinstance(extras, list):
        raise DqnRobotError(f"{where}: 'extra' must be an array of tables ([[extra]])")
    for i, ex in enumerate(extras):
        if not isinstance(ex, dict) or set(ex) - {"methods", "where"}:
            raise DqnRobotError(f"{where}: [[extra]] #{i + 1} takes only 'methods' and 'where'")
        _str_list(ex.get("methods"), "methods", f"{where} [[extra]] #{i + 1}")
        for f, lv in ex.get("where", {}).items():
            if f not in factors or lv not in factors[f]:
                raise DqnRobotError(
                    f"{where}: [[extra]] #{i + 1} names {f} = {lv!r}, which is no factor level"
                )
    n_cells = math.prod(len(levels) for levels in factors.values())
    if n_cells > MAX_CELLS:  # counted before a single one is made
        raise DqnRobotError(f"{where}: the factors make {n_cells:,} cells; at most {MAX_CELLS:,}")
    cells = []
    for combo in itertools.product(*(list(levels) for levels in factors.values())):
        levels = dict(zip(factors, combo, strict=True))
        cell_methods = list(methods)
        for ex in extras:
            if all(levels[f] == lv for f, lv in ex.get("where", {}).items()):
                cell_methods += [m for m in ex["methods"] if m not in cell_methods]
        name = "_".join(f"{f}-{lv}" for f, lv in levels.items())
        if len(name.encode()) > MAX_CELL_NAME:
            raise DqnRobotError(
                f"{where}: cell {name[:40]}... has a folder name of {len(name.encode())} bytes; "
                f"at most {MAX_CELL_NAME} (shorter factor or level names)"
            )
        keys = [(f, factors[f][lv]) for f, lv in levels.items()]
        cells.append(Cell(name, levels, keys, cell_methods))
    study = Study(
        path=path,
        name=path.stem,
        description=str(data.get("description", "")),
        protocol=None if protocol == "paper" else protocol,
        seeds=list(range(seeds)),
        base=base,
        factors=factors,
        cells=cells,
    )
    names = [method_name(m) for m in study.methods]
    if len(set(names)) < len(names):
        raise DqnRobotError(f"{where}: two methods would share a results folder")
    for cell in cells:
        for m in cell.methods:
            study.config(cell, m)  # raises on an unknown key or a bad value, naming the level
    return study


def run_study(
    study: Study,
    out: Path | None = None,
    jobs: int | None = None,
    force: bool = False,
    backend: str = "process",
    address: str | None = None,
    progress: bool = True,
    cells: list[str] | None = None,
    seeds: list[int] | None = None,
    check_memory: bool = True,
) -> Path:
    """Train every (cell, method, seed) of ``study`` into ``out`` (default
    ``results/studies/<name>``) in one pool; finished runs are skipped, unfinished ones resume.

    Args:
        cells: only these cells (names as ``dqnrobot study FILE --list`` prints them).
        seeds: only these of the study's seeds.
        check_memory: check the runs' memory first (``run_methods``' ``check_memory``).

    Returns:
        The study's results directory (it also holds a copy of the study file, ``study.toml``).
    """
    from dqnrobot.experiment.files import atomic_write_text
    from dqnrobot.experiment.runner import Plan, run_plans

    out = Path(out) if out is not None else STUDIES_OUT / study.name
    chosen = study.cells
    if cells:
        names = {c.name for c in study.cells}
        unknown = [c for c in cells if c not in names]
        if unknown:
            raise DqnRobotError(
                f"study {study.name} has no cell {unknown[0]!r}; `dqnrobot study {study.path} "
                "--list` names them"
            )
        chosen = [c for c in study.cells if c.name in cells]
    plans = [
        Plan(study.config(cell, m), method_name(m), out / cell.name, cell.name)
        for cell in chosen
        for m in cell.methods
    ]
    copy = out / "study.toml"
    text = study.path.read_text(encoding="utf-8")

    def keep_a_copy() -> None:
        # Once every run is checked (run_plans calls it before it writes): a refused study
        # leaves its results folder as it was.
        if not copy.is_file():
            out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(copy, text)

    if seeds is not None:
        outside = sorted(set(seeds) - set(study.seeds))
        if outside:
            raise DqnRobotError(
                f"study {study.name} has seeds {study.seeds[0]}..{study.seeds[-1]}; "
                f"not {outside[0]}"
            )
    chosen_seeds = [s for s in study.seeds if seeds is None or s in seeds]
    run_plans(
        plans,
        chosen_seeds,
        jobs,
        study.protocol,
        force,
        backend,
        address,
        progress,
        check_memory=check_memory,
        before_writing=keep_a_copy,
    )
    # The file the finished grid ran with (a run's config.json has its exact keys).
    atomic_write_text(copy, text)
    return out
