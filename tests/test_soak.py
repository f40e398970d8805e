"""A soak: 8 tiny runs on the process pool, the runner killed with SIGKILL 12 times at random
moments, then a final rerun: every run's files equal those of an uninterrupted run, and no run
that had finished was trained again.

The moments follow this machine's pace, as the uninterrupted reference run shows it (its start-up
to the first result file written, and the time between two checkpoints of a run), so that the
kills land alike on a fast and on a slow CPU: 3 kills come at a random time while the runner and
its workers start up; 6 at a random time, up to two checkpoint intervals, after this attempt's
training first changed a result file (a CSV row, a checkpoint, DONE), so that they land anywhere
in the training, its writes included; 3 at a random time, up to one interval, after this attempt
wrote a checkpoint, so that the soak advances between kills and the next attempt resumes whatever
the CPU's speed. ~1.5-2 min on 2 cores. (20 kills until 2026-12-25, 5/10/5: 186 s on the 2-core
Zen 3 EPYC, where the suite had grown past 10 minutes; every attempt's cost is mostly the start-up
of the runner and its workers, so fewer kills of each kind keep what the soak tests.)"""

from __future__ import annotations

import random
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from helpers import csv_rows, run_command, run_digest
from protocols import SIX_TESTS_NO_PROBE, as_sets

METHODS = ["method-a", "method-b", "method-c", "method-d"]
SEEDS = 2  # 4 methods x 2 seeds = 8 runs
SETS = as_sets(SIX_TESTS_NO_PROBE)
#: The kinds of moment, shuffled (see the module's docstring): their counts do not depend on luck.
MOMENTS = ["start-up"] * 3 + ["training"] * 6 + ["checkpoint"] * 3
KILLS = len(MOMENTS)
#: Seconds without a result file written that mean the reference run is stuck.
STALL = 300


def _cmd(out: Path) -> list[str]:
    return run_command(out, *METHODS, "--seeds", str(SEEDS), "--jobs", "2", sets=SETS)


def _runs(out: Path) -> list[Path]:
    return [out / m / f"seed-{s}" for m in METHODS for s in range(SEEDS)]


def _children(pid: int) -> list[int]:
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(d.name))
    return kids


def _gone(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def _progress(out: Path) -> tuple:
    """What changes when training advances (not config.json or locks, written at start-up)."""
    marks = []
    for rdir in _runs(out):
        for name in ("train.csv", "evals.csv", "checkpoint.pt", "DONE"):
            try:
                st = (rdir / name).stat()
            except OSError:
                continue
            marks.append((str(rdir), name, st.st_size, st.st_mtime_ns))
    return tuple(marks)


def _checkpoints(out: Path) -> dict[str, int]:
    """{run folder: its checkpoint's mtime} of the runs that have one now."""
    marks = {}
    for rdir in _runs(out):
        try:
            marks[str(rdir)] = (rdir / "checkpoint.pt").stat().st_mtime_ns
        except OSError:
            continue
    return marks


@dataclass
class Pace:
    """This machine's pace, as an uninterrupted run of the soak's command shows it."""

    start_up: float  # seconds from the runner's start to its first result file written
    interval: float  # seconds between two checkpoints of a run (the median)


def _reference(out: Path, log: Path) -> Pace:
    """Run the soak's command uninterrupted into ``out``, watching how fast it goes."""
    t0 = last = time.monotonic()
    start_up, marks = None, _progress(out)
    seen: dict[str, list[int]] = {}  # run -> the mtimes of its checkpoints, as they come
    with open(log, "w") as err:
        proc = subprocess.Popen(_cmd(out), stdout=err, stderr=err)
        while proc.poll() is None:
            now = time.monotonic()
            if _progress(out) != marks:
                marks, last = _progress(out), now
                start_up = now - t0 if start_up is None else start_up
            # a generous stall, not a total: it trains as slowly as the CPU makes it
            assert now - last < STALL, f"the reference run wrote nothing in {STALL} s"
            for rdir, mtime in _checkpoints(out).items():
                if mtime not in seen.setdefault(rdir, []):
                    seen[rdir].append(mtime)
            time.sleep(0.01)
    assert proc.returncode == 0, log.read_text()
    gaps = sorted((b - a) / 1e9 for m in seen.values() for a, b in zip(m, m[1:], strict=False))
    assert start_up is not None and gaps, f"no checkpoints seen coming: {seen}"
    return Pace(start_up=start_up, interval=gaps[len(gaps) // 2])


def _wait_for_a_moment(proc: subprocess.Popen, out: Path, kind: str, u: float, pace: Pace) -> bool:
    """Wait for a moment of this attempt of the kind given (``u`` in [0, 1) picks where in its
    window); False when the runner ended by itself first."""
    now = time.monotonic()
    start, checkpoints = _progress(out), _checkpoints(out)
    # start-up: within 1.5 start-ups of the reference run (the others: once their event is seen)
    moment = now + u * 1.5 * pace.start_up if kind == "start-up" else None
    trained = False
    while moment is None or now < moment:
        if proc.poll() is not None:
            return False
        if not trained and _progress(out) != start:  # this attempt's first result file written
            trained = True
            if kind == "training":
                moment = now + u * 2 * pace.interval
            elif kind == "start-up":  # its training began first: kill it near that start
                moment = min(moment, now + u * pace.interval)
        if (
            kind == "checkpoint"
            and moment is None
            and any(checkpoints.get(r) != m for r, m in _checkpoints(out).items())
        ):  # this attempt wrote a checkpoint
            moment = now + u * pace.interval
        time.sleep(0.01)
        now = time.monotonic()
    return proc.poll() is None


@pytest.mark.slow
def test_a_soak_of_12_random_kills_ends_with_every_run_as_if_uninterrupted(
    tmp_path: Path,
) -> None:
    whole = tmp_path / "whole"
    pace = _reference(whole, tmp_path / "whole.err")

    out = tmp_path / "soak"
    rng = random.Random(16)
    moments = list(MOMENTS)
    rng.shuffle(moments)
    kills = resumes = 0
    finished: dict[Path, dict[str, str]] = {}  # run -> its files when first seen finished
    attempts = 0
    for kind in moments:
        attempts += 1
        log = tmp_path / f"attempt-{attempts}.err"
        with open(log, "w") as err:
            proc = subprocess.Popen(_cmd(out), stderr=err)
            if _wait_for_a_moment(proc, out, kind, rng.random(), pace):
                kids = _children(proc.pid)
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                kills += 1
                deadline = time.monotonic() + 60  # its workers die with it (PR_SET_PDEATHSIG)
                while not all(_gone(k) for k in kids):
                    assert time.monotonic() < deadline, "a worker outlived its killed runner"
                    time.sleep(0.02)
            proc.wait()
        text = log.read_text()
        resumes += text.count(": resumed from its checkpoint of test ")
        assert "Traceback" not in text, text
        if proc.returncode == 0:  # everything finished before the kill came: start over
            pytest.fail(f"the soak finished before {KILLS} kills; make the protocol longer")
        assert proc.returncode == -signal.SIGKILL, text
        for rdir in _runs(out):
            if (rdir / "DONE").is_file():
                finished.setdefault(rdir, run_digest(rdir))

    r = subprocess.run(_cmd(out), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    resumes += r.stderr.count(": resumed from its checkpoint of test ")
    skipped = r.stderr.count(": finished (")
    print(
        f"soak: {kills} kills in {attempts} attempts, {resumes} resumes, "
        f"pace: start-up {pace.start_up:.2f} s, {pace.interval:.2f} s between checkpoints, "
        f"{len(finished)} runs finished during the kills ({skipped} skipped by the final rerun), "
        f"{len(_runs(out))} runs checked"
    )
    assert resumes >= 3, "the kills never landed after a checkpoint: the soak tested nothing"
    for rdir, files in finished.items():
        assert run_digest(rdir) == files, f"{rdir} was finished and then trained again"
    for rdir in _runs(out):
        ref = whole / rdir.relative_to(out)
        # no temporary file of a killed writer is left, no lock file of a killed runner
        assert not list(rdir.parent.glob(".seed-*.lock")), rdir.parent
        assert sorted(p.name for p in rdir.iterdir()) == sorted(p.name for p in ref.iterdir())
        assert (rdir / "config.json").read_bytes() == (ref / "config.json").read_bytes()
        for name in ("evals.csv", "train.csv", "trajectories.csv"):
            assert csv_rows(rdir / name) == csv_rows(ref / name), (rdir, name)
        a = torch.load(rdir / "model.pt", weights_only=True)
        b = torch.load(ref / "model.pt", weights_only=True)
        for part in ("online", "target"):
            for k in a[part]:
                assert torch.equal(a[part][k], b[part][k]), (rdir, part, k)
        assert (a["best_target"] is None) == (b["best_target"] is None)
