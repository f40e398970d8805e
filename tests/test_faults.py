"""Faults of the results store, on real processes and a real file system: a disk that fills while
a run writes (a small tmpfs as the results folder), and run folders damaged by hand. Each is one
``error:`` line naming the file, a non-zero exit and a results folder left as it was; after the
fault is gone a rerun resumes to the results of an uninterrupted run."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import csv_rows, run_command, run_in_process, tree_digest
from protocols import FOUR_TESTS, as_sets

from dqnrobot import layout
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.files import CsvLog
from dqnrobot.experiment.saved_state import load_checkpoint

# 4 tests: checkpoints at steps 250, 300, 350, 400 (the protocol of tests/test_resume.py).
SETS = as_sets(FOUR_TESTS)


@pytest.fixture(scope="module")
def whole(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Uninterrupted runs of method-d seeds 0 and 1 (one thread each); returns the results dir."""
    out = tmp_path_factory.mktemp("whole")
    subprocess.run(
        run_command(out, "method-d", "--seeds", "2", "--jobs", "2", sets=SETS),
        check=True,
        capture_output=True,
        timeout=300,
    )
    return out


# --- a full disk ---------------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 32 MiB tmpfs mounted at ``tmp_path/disk`` (needs root, or CAP_SYS_ADMIN)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=32m", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or 'not root'})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(folder: Path, leave: int) -> Path:
    """Fill the file system of ``folder`` until a write fails, then free ``leave`` bytes."""
    filler = folder / "filler"
    chunk = b"\0" * (1 << 20)
    with open(filler, "wb", buffering=0) as f:
        try:
            while True:
                f.write(chunk)
        except OSError as e:
            assert e.errno == errno.ENOSPC
        while True:  # the last partial MiB
            try:
                f.write(b"\0" * 4096)
            except OSError:
                break
        if leave:
            f.truncate(max(0, f.tell() - leave))
    return filler


@pytest.mark.slow
@pytest.mark.parametrize("leave", [1 << 20, 0], ids=["checkpoint", "full"])
def test_a_full_disk_is_one_line_naming_the_file_and_a_rerun_resumes(
    small_disk: Path, whole: Path, leave: int
) -> None:
    """The disk fills after the first checkpoint: with 1 MiB left the next checkpoint (3.6 MB)
    cannot be written; with nothing left, whichever file grows next fails."""
    out = small_disk / "results"
    rdir = out / "method-d" / "seed-0"
    cmd = run_command(out, "method-d", "--seed", "0", sets=SETS)
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not (rdir / "checkpoint.pt").is_file():
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline
        time.sleep(0.01)
    proc.send_signal(signal.SIGSTOP)  # hold it still while the disk fills
    before = load_checkpoint(rdir / "checkpoint.pt")
    assert before["test"] == 1
    ckpt_bytes = (rdir / "checkpoint.pt").read_bytes()
    filler = _fill(small_disk, leave)
    proc.send_signal(signal.SIGCONT)
    err = proc.communicate(timeout=120)[1]

    assert proc.returncode == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: the disk is full: writing "), lines
    named = lines[0].split("writing ")[1].split(" failed")[0]
    assert Path(named).parent == rdir and Path(named).name in {
        "checkpoint.pt",
        "evals.csv",
        "train.csv",
        "trajectories.csv",
    }
    if leave:
        assert Path(named).name == "checkpoint.pt"
    assert "No space left on device" in lines[0] and "run the same command again" in lines[0]
    # The previous checkpoint is the one on disk, byte for byte, and no temporary file is left.
    assert (rdir / "checkpoint.pt").read_bytes() == ckpt_bytes
    assert not [p for p in rdir.iterdir() if ".tmp-" in p.name]
    assert not layout.is_done(rdir)
    # Every row that checkpoint records is there; a CSV ends in a whole row.
    for name, length in before["csv_sizes"].items():
        data = (rdir / name).read_bytes()
        assert len(data) >= length and data.endswith(b"\n"), name
    assert (
        csv_rows(rdir / "evals.csv")[:1]
        == csv_rows(whole / "method-d" / "seed-0" / "evals.csv")[:1]
    )

    filler.unlink()  # space freed: the same command resumes and ends as an uninterrupted run
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    for name in ("evals.csv", "train.csv", "trajectories.csv"):
        assert csv_rows(rdir / name) == csv_rows(whole / "method-d" / "seed-0" / name), name


def test_a_csv_append_on_a_full_disk_keeps_whole_rows(small_disk: Path) -> None:
    path = small_disk / "evals.csv"
    log = CsvLog(path, ("a", "b"))
    log.append([{"a": 1, "b": 0.5}])
    good = path.read_bytes()
    _fill(small_disk, 0)
    row = {"a": 2, "b": "x" * 200}
    with pytest.raises(DqnRobotError) as e:
        for _ in range(100):  # the file's last page takes a few rows before the disk says no
            log.append([row] * 10)
            good = path.read_bytes()
    log.close()
    assert str(e.value).startswith(f"the disk is full: writing {path} failed")
    assert path.read_bytes() == good  # the failed append left no part of a row


# --- damaged results -----------------------------------------------------------------------------


def _copy(whole: Path, out: Path, seed: int = 0, done: bool = True) -> Path:
    rdir = out / "method-d" / f"seed-{seed}"
    shutil.copytree(whole / "method-d" / f"seed-{seed}", rdir)
    if not done:
        (rdir / "DONE").unlink()
        (rdir / "model.pt").unlink()
        (rdir / "target.pt").unlink()
    return rdir


def _refused(out: Path, fragment: str, *extra: str) -> str:
    before = tree_digest(out)
    r = run_in_process(out, "method-d", "--seed", "0", sets=[*SETS, *extra])
    lines = r.stderr.strip().splitlines()
    assert r.exit_code == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert fragment in lines[0], lines[0]
    assert tree_digest(out) == before  # nothing trained over, nothing deleted
    return lines[0]


def test_a_truncated_evals_csv_is_refused(tmp_path: Path, whole: Path) -> None:
    # a finished run: it would have been skipped as finished
    done = _copy(whole, tmp_path / "a")
    data = (done / "evals.csv").read_bytes()
    (done / "evals.csv").write_bytes(data[: data.rindex(b"\n", 0, len(data) - 1) + 1])
    _refused(tmp_path / "a", f"{done / 'evals.csv'} holds 3 of the run's 4 test rows")
    (done / "evals.csv").write_bytes(data[:-7])  # cut inside a row
    _refused(tmp_path / "a", f"{done / 'evals.csv'} ends in the middle of a row")
    # an unfinished run: shorter than its checkpoint records
    rdir = _copy(whole, tmp_path / "b", done=False)
    (rdir / "evals.csv").write_bytes(data[:120])
    _refused(tmp_path / "b", f"{rdir / 'evals.csv'} is shorter (120 bytes) than its checkpoint")


def test_a_checkpoint_of_another_run_copied_in_is_refused(tmp_path: Path, whole: Path) -> None:
    rdir = _copy(whole, tmp_path, done=False)
    shutil.copy(whole / "method-d" / "seed-1" / "checkpoint.pt", rdir / "checkpoint.pt")
    _refused(
        tmp_path, f"{rdir / 'checkpoint.pt'} belongs to method-d seed 1, not to method-d seed 0"
    )


def test_a_config_json_edited_by_hand_is_refused(tmp_path: Path, whole: Path) -> None:
    for done in (True, False):
        out = tmp_path / str(done)
        rdir = _copy(whole, out, done=done)
        record = json.loads((rdir / "config.json").read_text())
        record["config"]["epsilon"] = 0.1
        (rdir / "config.json").write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
        # neither the original command nor one that matches the edit trains on
        _refused(out, f"{rdir / 'config.json'} was edited by hand")
        _refused(out, f"{rdir / 'config.json'} was edited by hand", "--set", "epsilon=0.1")


def test_done_without_a_network_and_a_deleted_checkpoint_are_refused(
    tmp_path: Path, whole: Path
) -> None:
    rdir = _copy(whole, tmp_path / "a")
    (rdir / "target.pt").unlink()
    _refused(tmp_path / "a", f"{rdir / 'DONE'} says the run finished, but target.pt is missing")
    (rdir / "target.pt").write_bytes(b"")
    _refused(tmp_path / "a", f"{rdir / 'target.pt'} is truncated")
    rdir = _copy(whole, tmp_path / "b", done=False)
    (rdir / "checkpoint.pt").unlink()
    _refused(tmp_path / "b", f"{rdir / 'checkpoint.pt'} is missing although evals.csv holds")


def test_a_damaged_run_with_force_is_moved_aside_not_deleted(tmp_path: Path, whole: Path) -> None:
    rdir = _copy(whole, tmp_path)
    (rdir / "target.pt").unlink()
    kept = tree_digest(rdir)
    r = run_in_process(tmp_path, "method-d", "--seed", "0", "--force", sets=SETS)
    assert r.exit_code == 0, r.stderr
    (old,) = [p for p in rdir.parent.iterdir() if p.name.startswith("seed-0.old-")]
    assert tree_digest(old) == kept
    assert csv_rows(rdir / "evals.csv") == csv_rows(whole / "method-d" / "seed-0" / "evals.csv")


def test_a_write_error_that_is_no_disk_fault_keeps_its_own_exception(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An OSError without an errno is no disk fault: it passes through as itself (it was once
    raised as None, a TypeError that hid it)."""
    log = CsvLog(tmp_path / "evals.csv", ["test"])
    log.append([{"test": 1}])

    def broken(fd: int) -> None:
        raise OSError("an OSError without an errno")

    monkeypatch.setattr(os, "fsync", broken)
    with pytest.raises(OSError, match="without an errno"):
        log.append([{"test": 2}])
    monkeypatch.undo()
    log.close()
    assert (tmp_path / "evals.csv").read_text() == "test\n1\n"  # the half-written row is cut off
