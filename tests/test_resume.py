"""Reliability: a killed run resumes to the same results; bad checkpoints, locks and config
changes are refused with one clear line; the store's files are written atomically."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import (
    TIMES,
    csv_rows,
    files_digest,
    kill_after_first_checkpoint,
    run_command,
    run_in_process,
)
from protocols import FOUR_TESTS, as_sets

from dqnrobot import layout
from dqnrobot.agent.engine.cpuinfo import cpu_identity
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.files import (
    CsvLog,
    RunLock,
    atomic_write_json,
    atomic_write_text,
    truncate_to,
)
from dqnrobot.experiment.machines import machines_of, trained_on
from dqnrobot.experiment.saved_state import load_checkpoint, save_checkpoint

# 4 tests: the first checkpoint comes at step 250, then 150 more steps to kill in.
SETS = as_sets(FOUR_TESTS)
#: ``dqnrobot run``'s methods and seed here (``run_command``, ``run_in_process``).
METHOD_D_SEED_0 = ("method-d", "--seed", "0")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("whole")
    subprocess.run(
        run_command(out, *METHOD_D_SEED_0, sets=SETS), check=True, capture_output=True, timeout=300
    )
    return out / "method-d" / "seed-0"


def test_a_run_killed_after_a_checkpoint_resumes_to_the_same_results(
    tmp_path: Path, uninterrupted: Path
) -> None:
    rdir = tmp_path / "method-d" / "seed-0"
    cmd = run_command(tmp_path, *METHOD_D_SEED_0, sets=SETS)
    kill_after_first_checkpoint(cmd, rdir)
    ckpt = load_checkpoint(rdir / "checkpoint.pt")
    assert 250 <= ckpt["step"] < 400
    # As if the first part had run on another CPU: the resume must say so, and record both
    (first,) = machines_of(rdir)
    assert first["step"] == "0" and first["cpu"] == cpu_identity()
    foreign = {**first, "cpu": "AMD EPYC 7B13 (family 25 model 1)", "features": "AVX2+FMA"}
    (rdir / layout.MACHINES_CSV).write_text(
        ",".join(layout.MACHINE_COLUMNS) + "\n" + ",".join(foreign.values()) + "\n"
    )

    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (rdir / "DONE").is_file()
    said = [line for line in (r.stdout + r.stderr).splitlines() if "another machine" in line]
    assert len(said) == 1 and "AMD EPYC 7B13" in said[0] and f"step {ckpt['step']:,}" in said[0]
    assert [m["step"] for m in machines_of(rdir)] == ["0", str(ckpt["step"])]
    assert machines_of(rdir)[1] == {**first, "step": str(ckpt["step"])}
    assert [m["step"] for m in machines_of(uninterrupted)] == ["0"]
    # a report counts it under neither CPU; a folder without the file is "not recorded"
    assert trained_on([uninterrupted, rdir, tmp_path]) == (
        f"{cpu_identity()} x 1; several CPUs x 1; not recorded x 1"
    )
    for name in ("evals.csv", "train.csv", "trajectories.csv"):
        assert csv_rows(rdir / name) == csv_rows(uninterrupted / name), name
    # the probe's rows too, but for its wall times
    probe = csv_rows(rdir / "probe.csv", drop=TIMES)
    whole = csv_rows(uninterrupted / "probe.csv", drop=TIMES)
    assert probe == whole and len(probe) == 4 * 24
    assert len(csv_rows(rdir / "evals.csv")) == 4
    a = torch.load(rdir / "model.pt", weights_only=True)
    b = torch.load(uninterrupted / "model.pt", weights_only=True)
    for part in ("online", "target", "best_target"):
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), (part, k)


def test_a_finished_run_is_skipped_and_force_moves_it_aside(
    tmp_path: Path, uninterrupted: Path
) -> None:
    out = tmp_path / "results"
    _finished(out, uninterrupted)
    before = files_digest(out)
    r = run_in_process(out, *METHOD_D_SEED_0, sets=SETS)
    assert r.exit_code == 0, r.stderr
    assert "method-d seed 0: finished" in r.stderr and "skipped" in r.stderr
    assert files_digest(out) == before

    r = run_in_process(out, *METHOD_D_SEED_0, "--force", sets=SETS)
    assert r.exit_code == 0, r.stderr
    old = [p for p in (out / "method-d").iterdir() if p.name.startswith("seed-0.old-")]
    assert len(old) == 1 and f"moved {out / 'method-d' / 'seed-0'} aside" in r.stderr
    # The old run is kept byte for byte; the new one is the same seed, so the same results.
    assert files_digest(old[0]) == {
        k[len("method-d/seed-0/") :]: v
        for k, v in before.items()
        if k.startswith("method-d/seed-0/")
    }
    assert csv_rows(out / "method-d" / "seed-0" / "evals.csv") == csv_rows(
        uninterrupted / "evals.csv"
    )


def test_a_finished_run_of_another_config_is_not_taken_for_this_one(
    tmp_path: Path, uninterrupted: Path
) -> None:
    """A finished quick run must not be skipped as if it were the paper's protocol."""
    out = tmp_path / "results"
    _finished(out, uninterrupted)
    before = files_digest(out)
    r = run_in_process(out, *METHOD_D_SEED_0, sets=[*SETS, "--set", "num_tests=5"])
    assert r.exit_code == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert "holds a finished run with another config: num_tests (4 -> 5)" in lines[0]
    assert files_digest(out) == before


def _finished(out: Path, uninterrupted: Path) -> Path:
    """A copy of the finished run as ``out/method-d/seed-0``."""
    rdir = out / "method-d" / "seed-0"
    rdir.parent.mkdir(parents=True)
    subprocess.run(["cp", "-r", str(uninterrupted), str(rdir)], check=True)
    return rdir


def _unfinished(out: Path, uninterrupted: Path) -> Path:
    """A copy of the finished run without DONE: what a killed run leaves."""
    rdir = _finished(out, uninterrupted)
    (rdir / "DONE").unlink()
    return rdir


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
def test_a_corrupt_checkpoint_is_an_error_naming_the_file(
    tmp_path: Path, uninterrupted: Path, damage: str
) -> None:
    rdir = _unfinished(tmp_path, uninterrupted)
    ckpt = rdir / "checkpoint.pt"
    data = ckpt.read_bytes()
    ckpt.write_bytes(
        {"truncated": data[: len(data) // 2], "garbage": b"\x00junk" * 100, "empty": b""}[damage]
    )
    before = files_digest(tmp_path)
    r = run_in_process(tmp_path, *METHOD_D_SEED_0, sets=SETS)
    assert r.exit_code == 2
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: checkpoint ")
    assert str(ckpt) in lines[0] and "corrupt" in lines[0]
    assert files_digest(tmp_path) == before  # never a silent fresh start


def test_an_unfinished_run_of_another_config_is_refused(
    tmp_path: Path, uninterrupted: Path
) -> None:
    _unfinished(tmp_path, uninterrupted)
    before = files_digest(tmp_path)
    r = run_in_process(tmp_path, *METHOD_D_SEED_0, sets=[*SETS, "--set", "epsilon=0.1"])
    assert r.exit_code == 2
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert "another config: epsilon (0.2 -> 0.1)" in lines[0] and "--force" in lines[0]
    assert files_digest(tmp_path) == before


def test_a_second_process_on_the_same_run_names_the_pid_holding_it(tmp_path: Path) -> None:
    rdir = layout.run_dir(tmp_path, "method-d", 0)
    with RunLock(rdir):
        cmd = run_command(tmp_path, *METHOD_D_SEED_0, sets=SETS)
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2
        lines = r.stderr.splitlines()
        assert len(lines) == 1, lines
        assert lines[0].startswith("error: ") and f"pid {os.getpid()}" in lines[0]
        assert not rdir.exists()
    # Released (as the kernel does when a holder dies), the folder can be locked again.
    with RunLock(rdir) as lock:
        assert lock.path.read_text().strip() == str(os.getpid())
    assert not lock.path.exists()  # a clean release leaves no lock file behind


def test_a_lock_held_by_a_killed_process_does_not_block(tmp_path: Path) -> None:
    rdir = layout.run_dir(tmp_path, "method-d", 0)
    code = (
        "import sys, time; from dqnrobot.experiment.files import RunLock; "
        f"RunLock({str(rdir)!r}).acquire(); print('locked', flush=True); time.sleep(60)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    with pytest.raises(DqnRobotError, match=f"pid {holder.pid}"):
        RunLock(rdir).acquire()
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    with RunLock(rdir):
        pass


def test_resume_cuts_the_csvs_back_to_the_checkpoint_and_refuses_shorter_ones(
    tmp_path: Path,
) -> None:
    path = tmp_path / "log.csv"
    log = CsvLog(path, ("a", "b"))
    log.append([{"a": 1, "b": 0.1}, {"a": 2, "b": float("nan")}])
    size = log.size()
    log.append([{"a": 3, "b": True}])
    log.close()
    assert path.read_text() == "a,b\n1,0.1\n2,\n3,1\n"
    truncate_to(path, size)
    assert path.read_text() == "a,b\n1,0.1\n2,\n"
    with pytest.raises(DqnRobotError, match="shorter"):
        truncate_to(path, size + 1)


def test_checkpoint_round_trip_is_weights_only_and_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    rng.random(3)
    random.seed(3)
    state = {
        "step": 5,
        "obs": np.arange(3000, dtype=np.uint8).reshape(2, 30, 50),
        "python": random.getstate(),
        "numpy_legacy": np.random.get_state(),
        "gen": rng.bit_generator.state,
        "torch": torch.get_rng_state(),
        "acc": (1.5, 3, np.float32(2.5)),
        "none": None,
    }
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, state)
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]  # no temp file left
    torch.load(path, weights_only=True)  # loadable without arbitrary unpickling
    back = load_checkpoint(path)
    assert back["obs"].dtype == np.uint8 and np.array_equal(back["obs"], state["obs"])
    random.setstate(back["python"])
    drawn = random.random()
    random.seed(3)
    assert drawn == random.random()
    np.random.set_state(back["numpy_legacy"])
    other = np.random.default_rng()
    other.bit_generator.state = back["gen"]
    assert other.random() == rng.random()
    assert torch.equal(back["torch"], state["torch"])
    assert back["acc"] == (1.5, 3, 2.5) and back["none"] is None


def test_atomic_write_replaces_whole_files(tmp_path: Path) -> None:
    path = tmp_path / "config.json"
    atomic_write_json(path, {"b": 1, "a": [1, 2]})
    assert path.read_text() == '{\n  "a": [\n    1,\n    2\n  ],\n  "b": 1\n}\n'
    atomic_write_text(path, "x")
    assert path.read_text() == "x"
    assert [p.name for p in tmp_path.iterdir()] == ["config.json"]
