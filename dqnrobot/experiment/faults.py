"""Faults of the results store: a full disk, and a run folder damaged by hand.

Each becomes one :class:`DqnRobotError` naming the file, raised before anything of the run is
changed, so that the CLI prints one ``error:`` line and the results stay as they were:

- :func:`write_failed` turns a failed write (``OSError``, or the ``RuntimeError`` that
  ``torch.save`` makes of one) into a line that names the file and says the disk is full;
- :func:`check_finished` refuses a run with ``DONE`` whose network or ``evals.csv`` is missing or
  cut short (it would otherwise be skipped as finished);
- :func:`check_resume` refuses a checkpoint of another run, and CSV files that no longer hold the
  rows the checkpoint records (:func:`check_length`), before any CSV is cut back;
- :func:`check_fresh` refuses to start afresh where a checkpoint has gone.

A ``config.json`` edited by hand is refused where it is read
(:func:`dqnrobot.experiment.record.read_config_record`).
"""

from __future__ import annotations

import errno
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NoReturn

from dqnrobot import layout
from dqnrobot.errors import DqnRobotError

_FULL = (errno.ENOSPC, errno.EDQUOT)


# --- a full disk ---------------------------------------------------------------------------------


def _os_error(exc: BaseException) -> OSError | None:
    """The OSError behind ``exc``: itself, or one in its chain (torch.save wraps the OSError of
    its file's ``write`` into a RuntimeError "unexpected pos ...")."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, OSError) and e.errno is not None:
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def _free_bytes(folder: Path) -> int | None:
    try:
        st = os.statvfs(folder)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def write_failed(path: Path, exc: BaseException) -> DqnRobotError | None:
    """The one-line error for a failed write of ``path``, or None when ``exc`` is no I/O fault
    (a programming error, which should keep its traceback).

    Args:
        path: the file being written (its final name, not the temporary one).
        exc: what the write raised.
    """
    path = Path(path)
    os_err = _os_error(exc)
    if os_err is None and isinstance(exc, RuntimeError):
        # A torch.save error without its cause: call it a full disk only when it is one.
        free = _free_bytes(path.parent)
        if free is not None and free < 1 << 20:
            os_err = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    if os_err is None:
        return None
    if os_err.errno in _FULL:
        return DqnRobotError(
            f"the disk is full: writing {path} failed ({os.strerror(os_err.errno)}); the last "
            f"checkpoint and the rows it records are intact: free some space and run the same "
            f"command again to resume"
        )
    return DqnRobotError(f"cannot write {path} ({os_err.strerror or os_err})")


def raise_write_failed(path: Path, exc: BaseException) -> NoReturn:
    """Raise :func:`write_failed`'s one-line error (from None), or ``exc`` itself when it is no
    I/O fault, as a write's ``except`` clause must.

    Args:
        path: the file being written (its final name, not the temporary one).
        exc: what the write raised.
    """
    error = write_failed(path, exc)
    if error is None:
        raise exc
    raise error from None


# --- damaged run folders -------------------------------------------------------------------------


def _damaged(path: Path, what: str) -> DqnRobotError:
    return DqnRobotError(
        f"{path} {what}: the run folder is damaged and was left as it is; put the file back, or "
        f"use --force to move the run aside and train afresh"
    )


def _csv_rows(path: Path, header: tuple[str, ...], data: bytes) -> int:
    """The number of data rows of a CSV log's content; raises when it is not one."""
    if not data:
        return -1
    lines = data.split(b"\n")
    if lines[0].decode("utf-8", "replace").split(",") != list(header):
        raise _damaged(path, "does not start with its header line")
    if not data.endswith(b"\n"):
        raise _damaged(path, "ends in the middle of a row (truncated)")
    return len(lines) - 2


def check_length(path: Path, length: int) -> None:
    """Refuse a CSV log that is missing or shorter than the ``length`` bytes its checkpoint
    recorded: rows the checkpoint relies on are gone, so the run cannot be resumed exactly.

    Raises:
        DqnRobotError: naming the file and both lengths.
    """
    path = Path(path)
    size = path.stat().st_size if path.is_file() else -1
    if size < length:
        raise _damaged(
            path,
            f"is shorter ({max(size, 0)} bytes) than its checkpoint recorded ({length} "
            f"bytes), so the run cannot be resumed exactly",
        )


def check_finished(rdir: Path, num_tests: int) -> None:
    """Refuse a run whose DONE marker stands over missing or cut results, instead of skipping it
    as finished.

    Args:
        rdir: a run folder with DONE.
        num_tests: the number of test rows its config makes.

    Raises:
        DqnRobotError: naming the file that is missing, truncated or not what it should be.
    """

    rdir = Path(rdir)
    model = rdir / layout.TARGET_PT
    if not model.is_file():
        raise _damaged(rdir / layout.DONE, f"says the run finished, but {model.name} is missing")
    if not zipfile.is_zipfile(model):
        raise _damaged(model, "is truncated or not a saved network")
    evals = rdir / layout.EVALS_CSV
    if not evals.is_file():
        raise _damaged(rdir / layout.DONE, f"says the run finished, but {evals.name} is missing")
    rows = _csv_rows(evals, layout.EVALS_COLUMNS, evals.read_bytes())
    if rows != num_tests:
        raise _damaged(evals, f"holds {max(rows, 0)} of the run's {num_tests} test rows")


def check_resume(
    rdir: Path, ckpt: Mapping[str, Any], identity: Mapping[str, Any], tests: int
) -> None:
    """Before a resume changes anything: the checkpoint must be this run's, and every CSV must
    still hold at least the bytes the checkpoint recorded, evals.csv exactly its tests.

    Args:
        rdir: the run folder.
        ckpt: its loaded checkpoint.
        identity: :func:`dqnrobot.experiment.record.run_identity` of the run being resumed.
        tests: the checkpoint's test counter.

    Raises:
        DqnRobotError: naming the checkpoint or the CSV file.
    """

    rdir = Path(rdir)
    ckpt_path = rdir / layout.CHECKPOINT_PT
    theirs = ckpt.get("run")
    if theirs is not None and dict(theirs) != dict(identity):
        if (theirs.get("method"), theirs.get("seed")) != (identity["method"], identity["seed"]):
            whose = f"{theirs.get('method')} seed {theirs.get('seed')}"
        else:
            whose = "a run of another config"
        raise _damaged(
            ckpt_path,
            f"belongs to {whose}, not to {identity['method']} seed {identity['seed']} "
            f"(copied in from another run?)",
        )
    for name, length in ckpt["csv_sizes"].items():
        check_length(rdir / name, length)
    evals = rdir / layout.EVALS_CSV
    with open(evals, "rb") as f:
        head = f.read(ckpt["csv_sizes"][layout.EVALS_CSV])
    rows = _csv_rows(evals, layout.EVALS_COLUMNS, head)
    if rows != tests:
        raise _damaged(
            evals, f"holds {max(rows, 0)} test rows where its checkpoint recorded {tests}"
        )


def check_fresh(rdir: Path) -> None:
    """Before a run without a checkpoint starts afresh (and drops the rows a killed first attempt
    left): more than one test row means a checkpoint was there and has gone."""

    evals = Path(rdir) / layout.EVALS_CSV
    if evals.is_file() and evals.read_bytes().count(b"\n") > 2:
        raise _damaged(
            Path(rdir) / layout.CHECKPOINT_PT,
            f"is missing although {evals.name} holds several tests (it was deleted?)",
        )
