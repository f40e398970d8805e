"""The small writers of a run folder, each safe against a crash at any moment (where the files
live and what they hold: :mod:`dqnrobot.layout`).

Every whole file (config.json, target.pt, checkpoint.pt, DONE) is written to a temporary name in
the same folder, fsynced, then moved over the real name with ``os.replace`` (atomic on POSIX). The
CSV logs are append-only; each append is flushed and fsynced, and a checkpoint records their byte
lengths so that a resume can cut off the rows written after it (they are regenerated identically).
The lock of a run folder lives beside it, ``<out>/<method>/.seed-<k>.lock``, so that ``--force``
can move the folder aside while holding it; it exists only while a process trains the run (or
after one was killed).
"""

from __future__ import annotations

import csv
import fcntl
import io
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment import faults
from dqnrobot.layout import lock_path

# --- atomic whole-file writes ------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    # The rename itself must reach the disk too, or a crash can bring back the old name.
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """Write ``path`` so that readers see the old file or the new one, never a part: ``write``
    fills a temporary file in the same folder, which is fsynced and moved over ``path``.

    Args:
        path: the final file name; its folder must exist.
        write: writes the whole content into the open binary file it is given (what it
            returns is ignored).

    Raises:
        DqnRobotError: :func:`dqnrobot.experiment.faults.write_failed`'s, for an I/O fault (the
            old file stays); anything else that ``write`` raises passes through.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except Exception as e:  # a full disk: one line naming the file; the old file stays
        faults.raise_write_failed(path, e)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """:func:`atomic_write` of ``data``, the whole content."""
    atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path: Path, text: str) -> None:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, obj: Any) -> None:
    """:func:`atomic_write_bytes` for a JSON document (sorted keys, indented, final newline)."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


# --- CSV logs ----------------------------------------------------------------------------------


def _fmt(value: Any) -> str:
    if isinstance(value, bool | np.bool_):
        return str(int(value))
    if isinstance(value, float | np.floating):
        value = float(value)
        # repr is the shortest string that reads back as the same float: exact and stable.
        return "" if math.isnan(value) else repr(value)
    return str(value)


class CsvLog:
    """An append-only CSV file whose every append reaches the disk (flush + fsync).

    Args:
        path: the CSV file; created with a header line when missing or empty.
        columns: the column names, in order.
    """

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        # Unbuffered: a write that fails (a full disk) leaves no bytes behind in a buffer.
        self._file = open(self.path, "ab", buffering=0)  # noqa: SIM115 - closed in close()
        if self._file.tell() == 0:
            self._write([self.columns])

    def _write(self, rows: Iterable[Sequence[Any]]) -> None:
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        for row in rows:
            writer.writerow([_fmt(v) for v in row])
        data = memoryview(buf.getvalue().encode("utf-8"))
        start = self._file.tell()
        try:
            while data:
                data = data[self._file.write(data) :]
            os.fsync(self._file.fileno())
        except OSError as e:
            # A part of the rows may have gone in: cut it off, so the file holds whole rows.
            os.ftruncate(self._file.fileno(), start)
            self._file.seek(start)
            faults.raise_write_failed(self.path, e)

    def append(self, rows: Iterable[Mapping[str, Any]]) -> None:
        """Append rows (dicts with every column) in one write, then flush and fsync.

        Raises:
            KeyError: when a row lacks a column (a programming error, not user input).
        """
        self._write([[row[c] for c in self.columns] for row in rows])

    def size(self) -> int:
        """The file's length in bytes now (what a checkpoint records)."""
        return self._file.tell()

    def close(self) -> None:
        self._file.close()


def truncate_to(path: Path, length: int) -> None:
    """Cut ``path`` back to ``length`` bytes (the length recorded by the last checkpoint).

    Raises:
        DqnRobotError: :func:`dqnrobot.experiment.faults.check_length`'s, when the file is missing
            or already shorter (it is never lengthened).
    """
    path = Path(path)
    faults.check_length(path, length)
    if path.stat().st_size > length:
        with open(path, "r+b") as f:
            f.truncate(length)
            f.flush()
            os.fsync(f.fileno())


# --- locks -------------------------------------------------------------------------------------


class RunLock:
    """An exclusive ``fcntl.flock`` on a run folder's lock file, which holds the owner's pid.

    The kernel drops the lock when its process dies (SIGKILL included), so a stale lock file never
    blocks a rerun; only a live process does. The file is removed on release, so a clean run
    leaves nothing behind. Use as a context manager.

    Args:
        rdir: the run folder to lock (it need not exist yet; its parent is created).
    """

    def __init__(self, rdir: Path) -> None:
        self.rdir = Path(rdir)
        self.path = lock_path(self.rdir)
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock or raise.

        Raises:
            DqnRobotError: naming the pid that holds it, when another process trains this folder.
        """
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
                os.close(fd)
                raise DqnRobotError(
                    f"{self.rdir} is being trained by another process (pid {holder}); wait for "
                    f"it or stop it first"
                ) from None
            # The holder we waited on may have removed the file before we locked it; a lock on
            # a removed file guards nothing, so try again on the file that is there now.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            os.fsync(fd)
        except OSError as e:  # a full disk
            self.path.unlink(missing_ok=True)
            os.close(fd)
            faults.raise_write_failed(self.path, e)
        self._fd = fd
        # Only the lock's holder writes into the folder, so a temporary file there now is one
        # that a killed writer never renamed into place (up to a whole checkpoint): drop it.
        if self.rdir.is_dir():
            for tmp in self.rdir.glob(".*.tmp-*"):
                tmp.unlink(missing_ok=True)

    def release(self) -> None:
        """Remove the lock file, then drop the lock (in this order, see :meth:`acquire`)."""
        if self._fd is not None:
            self.path.unlink(missing_ok=True)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def check_unlocked(rdir: Path) -> None:
    """Raise the lock's error now if another process holds ``rdir``; an early check only (the
    trainer takes the lock itself). Creates nothing when no lock file exists."""
    if lock_path(rdir).is_file():
        lock = RunLock(rdir)
        lock.acquire()
        lock.release()


# --- moving a run aside ------------------------------------------------------------------------


def move_aside(rdir: Path) -> Path:
    """Rename a run folder to ``seed-<k>.old-<timestamp>`` (never delete results) and return the
    new path."""
    rdir = Path(rdir)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    target = rdir.with_name(f"{rdir.name}.old-{stamp}")
    n = 1
    while target.exists():
        n += 1
        target = rdir.with_name(f"{rdir.name}.old-{stamp}-{n}")
    os.replace(rdir, target)
    return target
