"""The results store: how a run's files are written so that a crash never leaves a half-written
one (where they live and what they hold: :mod:`dqnrobot.layout`).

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
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch

from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment import faults
from dqnrobot.layout import CONFIG_JSON, is_done, lock_path

# --- atomic whole-file writes ------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    # The rename itself must reach the disk too, or a crash can bring back the old name.
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_write(path: Path, write: Callable[[BinaryIO], None]) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except Exception as e:  # a full disk: one line naming the file; the old file stays
        error = faults.write_failed(path, e)
        if error is None:
            raise
        raise error from None
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never a part.

    Args:
        path: the final file name; its folder must exist.
        data: the whole content.
    """
    _atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path: Path, text: str) -> None:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, obj: Any) -> None:
    """:func:`atomic_write_bytes` for a JSON document (sorted keys, indented, final newline)."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def atomic_torch_save(path: Path, obj: Any) -> None:
    """``torch.save`` to a temporary file, then moved over ``path`` (see
    :func:`atomic_write_bytes`); streamed, so a large replay memory is not copied in memory."""
    _atomic_write(path, lambda f: torch.save(obj, f))


# --- the final network -------------------------------------------------------------------------


def save_target_network(path: Path, state: Mapping[str, torch.Tensor]) -> None:
    """Write a run's final target network as its published form: the weights only, in bfloat16,
    in torch's zip format with every entry deflated (``torch.load(weights_only=True)`` reads it).

    Bfloat16 because the training's own test runs drive the target's bfloat16 copy (the CPU
    engine's ``.to(torch.bfloat16)``, the same bits), and it halves the file
    (docs/choices/analysis.md).

    Args:
        path: the file (``target.pt``).
        state: the network's ``state_dict()`` (float32 tensors).
    """
    half = {k: v.detach().to("cpu", torch.bfloat16).contiguous() for k, v in state.items()}
    raw = io.BytesIO()
    torch.save(half, raw)
    raw.seek(0)
    packed = io.BytesIO()
    with (
        zipfile.ZipFile(raw) as src,
        zipfile.ZipFile(packed, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as dst,
    ):
        for item in src.infolist():
            # Keep the entry names and order torch wrote: its reader looks them up by name.
            dst.writestr(item.filename, src.read(item.filename))
    atomic_write_bytes(path, packed.getvalue())


def load_target_network_state(path: Path) -> dict[str, torch.Tensor]:
    """The float32 state dict of a ``target.pt`` (see :func:`save_target_network`).

    Raises:
        DqnRobotError: when the file is missing, unreadable or holds no tensors.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise DqnRobotError(f"missing network file: {path}") from None
    except Exception as e:  # torch raises several types for a truncated or foreign file
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DqnRobotError(f"cannot read {path}: {reason}") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DqnRobotError(f"{path} holds no network weights")
    return {k: v.float() for k, v in state.items()}


# --- checkpoints -------------------------------------------------------------------------------

_NP_TAG = "__ndarray__"


def to_safe(obj: Any) -> Any:
    """Make ``obj`` loadable by ``torch.load(weights_only=True)``: numpy arrays become tagged
    tensors, numpy scalars become Python scalars; dicts, lists, tuples and tensors pass through.

    Args:
        obj: nested dicts / lists / tuples of numbers, strings, None, tensors and numpy values.
    """
    if isinstance(obj, np.ndarray):
        # Copy, so the tensor never aliases a buffer that the caller keeps mutating.
        tensor = torch.from_numpy(np.ascontiguousarray(obj).copy())
        return {_NP_TAG: tensor, "dtype": str(obj.dtype)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        return {k: to_safe(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return tuple(to_safe(v) for v in obj)
    if isinstance(obj, list):
        return [to_safe(v) for v in obj]
    return obj


def from_safe(obj: Any) -> Any:
    """The inverse of :func:`to_safe`: tagged tensors become numpy arrays again."""
    if isinstance(obj, Mapping):
        if _NP_TAG in obj:
            return obj[_NP_TAG].numpy().astype(obj["dtype"], copy=True)
        return {k: from_safe(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return tuple(from_safe(v) for v in obj)
    if isinstance(obj, list):
        return [from_safe(v) for v in obj]
    return obj


def save_checkpoint(path: Path, state: Mapping[str, Any]) -> None:
    """Write a resume state atomically (see :func:`to_safe` for what it may hold).

    Args:
        path: usually ``<run dir>/checkpoint.pt``.
        state: the resume state.
    """
    atomic_torch_save(path, to_safe(dict(state)))


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        DqnRobotError: naming the file, when it is truncated, corrupt or not a checkpoint. A bad
            checkpoint is never a reason to start afresh silently: that would throw away a run.
    """
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises RuntimeError, UnpicklingError, EOFError, ... here
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DqnRobotError(
            f"checkpoint {path} is corrupt or truncated ({reason}); move it away to restart the "
            f"run from scratch, or use --force"
        ) from None
    if not isinstance(state, dict) or "step" not in state:
        raise DqnRobotError(f"checkpoint {path} is not a dqnrobot checkpoint")
    return from_safe(state)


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
            raise faults.write_failed(self.path, e) from None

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
        DqnRobotError: when the file is missing or already shorter: rows the checkpoint relies on
            are gone, so the run cannot be resumed exactly.
    """
    path = Path(path)
    size = path.stat().st_size if path.is_file() else -1
    if size < length:
        raise DqnRobotError(
            f"{path} is shorter ({max(size, 0)} bytes) than its checkpoint recorded ({length} "
            f"bytes); the run cannot be resumed exactly (use --force to start afresh)"
        )
    if size > length:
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
            raise faults.write_failed(self.path, e) from None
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


# --- run records -------------------------------------------------------------------------------


def config_record(
    config: dict[str, Any],
    method: str,
    seed: int,
    protocol: str | None,
    engine: dict[str, Any] | None = None,
) -> dict:
    """The content of config.json: the resolved config with what produced it.

    Args:
        config: ``Config.to_dict()``.
        method: the method's results-folder name.
        seed: the run's seed.
        protocol: the protocol overlay's name, or None.
        engine: what computed the networks (``learner.engine.describe()``), if known.
    """
    from importlib.metadata import PackageNotFoundError, version

    try:
        pkg_version = version("dqnrobot")
    except PackageNotFoundError:  # running from a checkout that was never installed
        pkg_version = "unknown"
    record = {
        "method": method,
        "seed": seed,
        "version": pkg_version,
        "protocol": protocol,
        "config": dict(config),
    }
    if engine is not None:
        record["engine"] = engine
    # A seal over the rest, so that a hand edit is refused (read_config_record).
    record[faults.DIGEST_KEY] = faults.config_digest(record)
    return record


def read_config_record(rdir: Path) -> dict[str, Any] | None:
    """The config.json of a run folder, or None when there is none.

    Raises:
        DqnRobotError: when config.json exists but is not valid JSON, or was edited by hand.
    """
    path = Path(rdir) / CONFIG_JSON
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DqnRobotError(f"{path} is not valid JSON ({e}); move the run folder away") from None
    if not isinstance(record, dict):
        raise DqnRobotError(f"{path} is not a run's config record; move the run folder away")
    faults.check_config_digest(path, record)
    return record


def paper_defaults() -> dict[str, Any]:
    """Every key's default (``experiments/paper.toml``)."""
    from dqnrobot.config import paper_defaults as defaults

    return defaults()


def config_mismatch(rdir: Path, config: dict[str, Any], seed: int) -> str | None:
    """Why the run in ``rdir`` does not belong to ``config``, or None when it does.

    Resuming with other settings would mix two configs in one run's curves, and a finished run
    of another config must not be skipped as if it were this one.
    """
    record = read_config_record(rdir)
    if record is None:
        return None
    old = dict(record.get("config", {}))
    # A key added after the run was made did not exist then: every key is added with the
    # behaviour before it as its default, so the run matches a config that keeps that default.
    defaults = paper_defaults()
    for k in set(config) - set(old):
        if k in defaults:
            old[k] = defaults[k]
    diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
    if record.get("seed") != seed:
        diff.insert(0, "seed")
    if not diff:
        return None
    shown = ", ".join(f"{k} ({old.get(k)!r} -> {config.get(k)!r})" for k in diff[:3])
    more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
    state = "a finished" if is_done(rdir) else "an unfinished"
    return f"{rdir} holds {state} run with another config: {shown}{more}"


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
