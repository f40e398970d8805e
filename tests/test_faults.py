"""Faults of the results store, on real processes and a real file system: a disk that fills while
a run writes (a small tmpfs as the results folder), and run folders damaged by hand. Each is one
``error:`` line naming the file, a non-zero exit and a results folder left as it was; after the
fault is gone a rerun resumes to the results of an uninterrupted run."""

from __future__ import annotations

import csv
import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from protocols import CLI, as_sets, tiny
from typer.testing import CliRunner

from dqnrobot import layout
from dqnrobot.cli import app
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment import store

# 4 tests: checkpoints at steps 250, 300, 350, 400 (the protocol of tests/test_resume.py).
TINY = tiny(num_tests=4)
SETS = as_sets(TINY)


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def _cli(out: Path, *extra: str) -> list[str]:
    return [*CLI, "run", "method-d", "--out", str(out), "--no-progress", *SETS, *extra]


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_time"} for r in csv.DictReader(f)]


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): "dir"
        if p.is_dir()
        else hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
    }


@pytest.fixture(scope="module")
def whole(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Uninterrupted runs of method-d seeds 0 and 1 (one thread each); returns the results dir."""
    out = tmp_path_factory.mktemp("whole")
    subprocess.run(
        _cli(out, "--seeds", "2", "--jobs", "2"),
        check=True,
        env=_env(),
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
    proc = subprocess.Popen(_cli(out, "--seed", "0"), env=_env(), stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not (rdir / "checkpoint.pt").is_file():
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline
        time.sleep(0.01)
    proc.send_signal(signal.SIGSTOP)  # hold it still while the disk fills
    before = store.load_checkpoint(rdir / "checkpoint.pt")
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
    assert _rows(rdir / "evals.csv")[:1] == _rows(whole / "method-d" / "seed-0" / "evals.csv")[:1]

    filler.unlink()  # space freed: the same command resumes and ends as an uninterrupted run
    r = subprocess.run(
        _cli(out, "--seed", "0"), env=_env(), capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr
    for name in ("evals.csv", "train.csv", "trajectories.csv"):
        assert _rows(rdir / name) == _rows(whole / "method-d" / "seed-0" / name), name


def test_a_csv_append_on_a_full_disk_keeps_whole_rows(small_disk: Path) -> None:
    path = small_disk / "evals.csv"
    log = store.CsvLog(path, ("a", "b"))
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
    before = _digest(out)
    r = CliRunner().invoke(
        app, ["run", "method-d", "--seed", "0", "--out", str(out), "--no-progress", *SETS, *extra]
    )
    lines = r.stderr.strip().splitlines()
    assert r.exit_code == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert fragment in lines[0], lines[0]
    assert _digest(out) == before  # nothing trained over, nothing deleted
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
    kept = _digest(rdir)
    r = CliRunner().invoke(
        app,
        ["run", "method-d", "--seed", "0", "--out", str(tmp_path), "--no-progress", *SETS]
        + ["--force"],
    )
    assert r.exit_code == 0, r.stderr
    (old,) = [p for p in rdir.parent.iterdir() if p.name.startswith("seed-0.old-")]
    assert _digest(old) == kept
    assert _rows(rdir / "evals.csv") == _rows(whole / "method-d" / "seed-0" / "evals.csv")


# --- the kernels' build lock ---------------------------------------------------------------------


def test_a_build_lock_left_by_a_killed_process_does_not_hang_the_next(tmp_path: Path) -> None:
    """torch's own baton is a file that a SIGKILL leaves behind (then every later build check
    waits for it forever); the runs use one on flock, which dies with its process."""
    import torch.utils.cpp_extension as cpp_extension

    from dqnrobot.experiment import faults

    faults.guard_kernel_build()
    assert cpp_extension.FileBaton is faults._FlockBaton
    lock = tmp_path / "lock"
    code = (
        "import sys, time; from dqnrobot.experiment.faults import _FlockBaton; "
        f"assert _FlockBaton({str(lock)!r}).try_acquire(); print('held', flush=True); "
        "time.sleep(60)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    assert lock.is_file()  # what torch's own baton waits on
    assert not faults._FlockBaton(str(lock)).try_acquire()  # held by a live process: wait
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert lock.is_file()  # left behind, as by torch's baton
    faults._FlockBaton(str(lock)).wait()  # returns: the holder is dead
    baton = faults._FlockBaton(str(lock))
    assert baton.try_acquire()
    baton.release()
    assert not lock.exists()
