"""Helpers the test modules share: a run's CSV rows without their wall times, digests of folders
(to show that a command wrote nothing, or that a run is the same), the real CLI's ``run`` and
``study`` commands, and RING, a small valid course."""

from __future__ import annotations

import csv
import hashlib
import signal
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

from click.testing import Result
from protocols import CLI
from typer.testing import CliRunner

from dqnrobot import layout
from dqnrobot.cli import app

# --- a run's CSVs ----------------------------------------------------------------------------

#: The column of evals.csv and train.csv that a rerun changes: the wall time.
WALL_TIME = ("wall_time",)
#: The wall time and the seconds of each probe episode (probe.csv): every column of time.
TIMES = ("wall_time", "seconds")


def csv_rows(path: Path, drop: Sequence[str] = WALL_TIME) -> list[dict[str, str]]:
    """The rows of the CSV file ``path``, each a dict of its text, without the columns ``drop``
    (by default the wall time, so that two runs of one seed compare equal)."""
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


def evals_rows(rdir: Path) -> list[dict[str, str]]:
    """The rows of the run folder ``rdir``'s evals.csv without the wall time."""
    return csv_rows(rdir / layout.EVALS_CSV)


# --- digests of folders ----------------------------------------------------------------------


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tree_digest(root: Path) -> dict[str, str]:
    """Every path under ``root`` (relative to it, at any depth), folders included: a file's
    sha256, ``"dir"`` for a folder. Equal digests: no file written, changed or removed, and no
    folder made or removed."""
    return {
        str(p.relative_to(root)): "dir" if p.is_dir() else _sha256(p)
        for p in sorted(root.rglob("*"))
    }


def files_digest(root: Path) -> dict[str, str]:
    """Every file under ``root`` (relative to it, at any depth): its sha256. Folders do not count:
    an empty one made or removed leaves the digest as it was."""
    return {str(p.relative_to(root)): _sha256(p) for p in sorted(root.rglob("*")) if p.is_file()}


def run_digest(rdir: Path) -> dict[str, str]:
    """The files directly in the run folder ``rdir`` (which holds no folder), by name: their
    sha256."""
    return {p.name: _sha256(p) for p in sorted(rdir.iterdir())}


# --- the CLI ---------------------------------------------------------------------------------


def run_args(out: Path, *args: str, sets: Sequence[str] = ()) -> list[str]:
    """``dqnrobot run``'s arguments: ``args`` (the methods, then options such as ``--seed 0``),
    the results folder ``out``, no progress bars, then ``sets`` (a protocol's ``--set`` pairs,
    ``protocols.as_sets``; of two pairs for one key the last wins)."""
    return ["run", *args, "--out", str(out), "--no-progress", *sets]


def run_command(out: Path, *args: str, sets: Sequence[str] = ()) -> list[str]:
    """``run_args`` for the real CLI in a process of its own (``protocols.CLI``)."""
    return [*CLI, *run_args(out, *args, sets=sets)]


def run_in_process(out: Path, *args: str, sets: Sequence[str] = ()) -> Result:
    """``run_args`` through the CLI in this process (typer's ``CliRunner``: no process to start)."""
    return CliRunner().invoke(app, run_args(out, *args, sets=sets))


def study_in_process(file: Path, out: Path) -> Result:
    """``dqnrobot study FILE --out OUT --no-progress`` in this process."""
    return CliRunner().invoke(app, ["study", str(file), "--out", str(out), "--no-progress"])


def run_study(toml_text: str, file: Path) -> tuple[Path, Path, Result]:
    """Write the study file ``toml_text`` as ``file`` and train its grid into ``file``'s folder's
    ``out`` (``study_in_process``), which must succeed.

    Returns:
        the study file, the results folder and the CLI's result.
    """
    file.write_text(toml_text)
    out = file.parent / "out"
    r = study_in_process(file, out)
    assert r.exit_code == 0, r.output
    return file, out, r


# --- a course --------------------------------------------------------------------------------

#: A small valid course (a rounded square): test_cli_errors.py breaks it in one way at a time, so
#: that each variant fails for the one reason it is meant to; test_ray_cluster.py puts it where
#: only the driver can read it.
RING = """\
name = "ring"
arena = [3.0, 3.0]
road_width = 0.60
wall_height = 0.15
line_width = 0.03
start = [0.8, 0.4, 0.0]
pieces = [
  { straight = 1.4 }, { arc = 90, radius = 0.4 },
  { straight = 1.4 }, { arc = 90, radius = 0.4 },
  { straight = 1.4 }, { arc = 90, radius = 0.4 },
  { straight = 1.4 }, { arc = 90, radius = 0.4 },
]

[starts.train]
position = [1.5, 0.4]
headings = [0, 180]

[starts.test]
positions = [[1.5, 0.4], [2.6, 1.5]]
headings = [0, 180]
"""


def kill_after_first_checkpoint(cmd: list[str], rdir: Path, after: float = 0.4) -> None:
    """Start ``cmd`` (a run into the run folder ``rdir``), wait for its first checkpoint, let it
    write ``after`` seconds more (rows a resume must cut off), then kill it hard (SIGKILL)."""
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while not (rdir / "checkpoint.pt").is_file():
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        assert time.monotonic() < deadline
        time.sleep(0.02)
    time.sleep(after)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not (rdir / "DONE").exists()
