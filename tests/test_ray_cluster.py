"""The Ray backend on a real local cluster of two nodes (``ray.cluster_utils.Cluster``, one CPU
each), driven by the real CLI in its own process: a worker process killed with SIGKILL, the
driver killed with SIGKILL, a run that fails only on the worker, a node that dies.

Workers' disks are not shared: where the test may (root), the cluster runs in its own mount
namespace with an empty tmpfs over the driver's folder, so a task that read or wrote the driver's
results folder directly would find nothing there, and whatever it wrote there would be seen
(the test asks the nodes what they see at the end). The nodes and the drivers listen on loopback
only (tests/ray_listeners.py has the check).

No wait has a fixed total: a wait fails only when nothing has moved (the results folder's files,
the CPU time of the cluster's training tasks) for a stall period sized after this machine's pace
(the time the same runs take on the local process pool), so a slow or loaded CPU only makes it
longer. ~2 min on 2 cores.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers import RING, evals_rows, run_command, run_digest
from protocols import THREE_TESTS, as_sets

from dqnrobot.experiment.saved_state import load_checkpoint

pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")  # ray brings it along
from ray_listeners import beyond_loopback, listeners  # noqa: E402 (it needs psutil)

pytestmark = pytest.mark.slow

SETS = as_sets(THREE_TESTS)
HOST = Path(__file__).with_name("ray_cluster_host.py")
#: The least stall period (s): Ray's start-up (a driver connecting, a task's process starting)
#: moves nothing that the watch sees, and does not follow the training's pace.
STALL_MIN = 120
#: Added to the stall period once the worker node is removed. The driver hears of the lost task
#: within seconds (its connections to the node's killed processes break; measured 3-6 s to the
#: driver's end on the 2-core Xeon with two trainings beside it), but the run sent out again
#: starts in a fresh worker process, which moves nothing the watch sees, and Ray declares the node
#: itself dead only after its health checks have failed (every 3 s, 5 failures, each waiting up
#: to 10 s). The stalls seen in CI rehearsals (> 120 s, then 300 s) fit a frozen worker that
#: outlived its node (tests/ray_cluster_host.py: ``_remove``), which Ray finds lost only when its
#: gRPC keepalive gives up (measured 356 s).
NODE_DEATH_ALLOWANCE = 180


def _env() -> dict[str, str]:
    # The test cluster runs without token authentication (Cluster(enable_token_auth=False)): its
    # drivers must be told so (conftest.py has set one thread for every process already).
    return {**os.environ, "RAY_AUTH_MODE": "disabled"}


class Cluster:
    """The host process of a two-node cluster (tests/ray_cluster_host.py)."""

    def __init__(self, base: Path) -> None:
        self.hidden = base / "driver"  # the driver's folder; the nodes see an empty tmpfs there
        self.hidden.mkdir()
        self.private = os.geteuid() == 0 and shutil.which("unshare") is not None
        cmd = [sys.executable, str(HOST), str(self.hidden), "1" if self.private else "0"]
        if self.private:
            cmd = ["unshare", "--mount", "--propagation", "private", *cmd]
        # RAY_TMPDIR of its own: the cluster's address file stays out of /tmp/ray, so that no
        # other `ray.init()` on this machine connects to it by accident.
        env = {**_env(), "RAY_TMPDIR": str(base)}
        self.proc = subprocess.Popen(
            cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait(timeout=60)
            pytest.skip("could not start a local Ray cluster of two nodes")
        info = json.loads(line)
        self.address, self.head, self.worker = info["address"], info["head"], info["worker"]
        self.worker_raylet = info["raylet"]

    def ask(self, cmd: str) -> str:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        return self.proc.stdout.readline().strip()

    def close(self) -> None:
        self.proc.stdin.close()
        try:
            self.proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="module")
def base() -> Iterator[Path]:
    # Short: Ray's unix sockets live under it, and their paths must stay under 108 bytes.
    path = Path(tempfile.mkdtemp(prefix="dqr-", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster(base: Path) -> Iterator[Cluster]:
    c = Cluster(base)
    yield c
    c.close()


@pytest.fixture(scope="module")
def reference(base: Path) -> tuple[Path, float]:
    """The same runs on the local process pool, one thread each, as the cluster's tasks run; and
    the seconds they took."""
    out = base / "local"
    cmd = run_command(out, "method-d", "--seeds", "3", "--jobs", "2", sets=SETS)
    t0 = time.monotonic()
    subprocess.run(cmd, check=True, env=_env(), timeout=600)
    return out, time.monotonic() - t0


@pytest.fixture(scope="module")
def local(reference: tuple[Path, float]) -> Path:
    return reference[0]


@pytest.fixture(scope="module")
def stall(reference: tuple[Path, float]) -> float:
    """Seconds of nothing moving that mean a driver is stuck: as long as all the local runs took
    (each run's tests come several times faster), and never less than STALL_MIN."""
    return max(STALL_MIN, reference[1])


def _driver(c: Cluster, out: Path, *args: str) -> list[str]:
    return run_command(out, *args, "--backend", "ray", "--address", c.address, sets=SETS)


def _cpu_seconds(pids: list[int]) -> int:
    """The whole seconds of CPU time the processes ``pids`` have used."""
    ticks = 0
    for pid in pids:
        try:
            fields = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        ticks += int(fields[11]) + int(fields[12])  # utime, stime
    return ticks // os.sysconf("SC_CLK_TCK")


class Watch:
    """What moves while a driver's runs advance: the files of its results folder (``out``) and
    the CPU time of the cluster's training tasks. ``check`` fails once nothing has moved for
    ``stall`` seconds; it never fails a run that is slow but going."""

    def __init__(self, cluster: Cluster, out: Path, stall: float) -> None:
        self.cluster, self.out, self.stall = cluster, out, stall
        self.mark, self.since = self._mark(), time.monotonic()
        self.looked = self.since

    def _mark(self) -> tuple:
        files = []
        for p in self.out.rglob("*"):
            try:
                st = p.stat()
            except OSError:  # replaced while we looked
                continue
            files.append((str(p), st.st_size, st.st_mtime_ns))
        return tuple(sorted(files)), _cpu_seconds(_task_workers(self.cluster.proc.pid))

    def check(self, what: str) -> None:
        now = time.monotonic()
        if now - self.looked < 1:  # a look walks /proc: once a second is enough
            return
        self.looked, mark = now, self._mark()
        if mark != self.mark:
            self.mark, self.since = mark, now
        assert now - self.since < self.stall, f"no {what}: nothing moved in {self.stall:.0f} s"


def _wait(proc: subprocess.Popen, done: Any, what: str, watch: Watch) -> None:
    while not done():
        assert proc.poll() is None, f"the driver ended before {what}: {proc.communicate()[1]}"
        watch.check(what)
        time.sleep(0.02)


def _finish(proc: subprocess.Popen, watch: Watch) -> str:
    """The driver's stderr once it has ended by itself (read all along: its pipe never fills)."""
    while True:
        try:
            return proc.communicate(timeout=1)[1]
        except subprocess.TimeoutExpired:
            watch.check("end of the driver")


def _run(cmd: list[str], watch: Watch) -> tuple[int, str]:
    """Run a driver to its end: its exit status and stderr."""
    proc = subprocess.Popen(
        cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    err = _finish(proc, watch)
    return proc.returncode, err


def _task_workers(root: int) -> list[int]:
    """The processes under ``root`` that run a training task now (title ``ray::_ray_task``)."""
    parent: dict[int, int] = {}
    title: dict[int, str] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
                title[int(d.name)] = (d / "cmdline").read_bytes().split(b"\0")[0].decode()
            except (OSError, ValueError, IndexError):
                continue
    found = []
    for pid, name in title.items():
        if not name.startswith("ray::_ray_task"):
            continue
        p = pid
        while p in parent and p not in (0, 1, root):
            p = parent[p]
        if p == root:
            found.append(pid)
    return found


def _stopped(pid: int) -> bool:
    """Whether the process ``pid`` runs no more code of its own: stopped, in the kernel (a
    parent whose vfork child was stopped before it could exec waits there), or gone."""
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True
    return state not in ("R", "S")


def _same_as_local(out: Path, local: Path, seeds: range) -> None:
    for seed in seeds:
        rdir, ref = out / "method-d" / f"seed-{seed}", local / "method-d" / f"seed-{seed}"
        assert (rdir / "DONE").is_file(), rdir
        assert sorted(p.name for p in rdir.iterdir()) == sorted(p.name for p in ref.iterdir())
        assert evals_rows(rdir) == evals_rows(ref), rdir


def test_the_test_cluster_listens_on_loopback_only(cluster: Cluster) -> None:
    assert cluster.address.startswith("127.0.0.1:"), cluster.address
    seen = listeners(cluster.proc.pid)
    # both nodes' servers were seen (the check would pass on a process that listens on nothing)
    assert [n for _, n, _, _ in seen].count("raylet") >= 2 and "gcs_server" in str(seen), seen
    assert beyond_loopback(cluster.proc.pid) == [], seen


def test_a_killed_worker_process_is_sent_out_again_and_ends_as_a_local_run(
    cluster: Cluster, local: Path, stall: float
) -> None:
    out = cluster.hidden / "worker-killed"
    watch = Watch(cluster, out, stall)
    proc = subprocess.Popen(
        _driver(cluster, out, "method-d", "--seeds", "2"),
        env=_env(),
        stderr=subprocess.PIPE,
        text=True,
    )
    # A checkpoint has come back to the driver, and a task is training: kill its process.
    _wait(proc, lambda: list(out.glob("method-d/seed-*/checkpoint.pt")), "checkpoint", watch)
    _wait(proc, lambda: _task_workers(cluster.proc.pid), "task process", watch)
    # the driver connected, the tasks at work: still nothing listens beyond loopback
    assert beyond_loopback(proc.pid, cluster.proc.pid) == []
    victim = _task_workers(cluster.proc.pid)[0]
    os.kill(victim, signal.SIGKILL)
    err = _finish(proc, watch)
    assert proc.returncode == 0, err
    lines = [ln for ln in err.splitlines() if "sent out again" in ln]
    assert len(lines) == 1, err
    assert lines[0].startswith("method-d seed ") and "WorkerCrashedError" in lines[0], lines
    assert "(retry 1 of 2)" in lines[0]
    _same_as_local(out, local, range(2))
    # the same command again: every run is finished and skipped
    code, err = _run(_driver(cluster, out, "method-d", "--seeds", "2"), watch)
    assert code == 0 and err.count(": finished (") == 2, err


def test_a_killed_driver_resumes_from_the_last_checkpoint_it_received(
    cluster: Cluster, local: Path, stall: float
) -> None:
    out = cluster.hidden / "driver-killed"
    watch = Watch(cluster, out, stall)
    cmd = _driver(cluster, out, "method-d", "--seeds", "3")
    proc = subprocess.Popen(cmd, env=_env(), stderr=subprocess.PIPE, text=True)
    runs = [out / "method-d" / f"seed-{s}" for s in range(3)]

    def finished_and_resumable() -> bool:
        done = [r for r in runs if (r / "DONE").is_file()]
        started = [r for r in runs if (r / "checkpoint.pt").is_file() and r not in done]
        return bool(done) and bool(started)

    _wait(proc, finished_and_resumable, "finished run beside an unfinished one", watch)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = {r: run_digest(r) for r in runs if (r / "DONE").is_file()}
    held = {
        r: load_checkpoint(r / "checkpoint.pt")["test"]
        for r in runs
        if r not in done and (r / "checkpoint.pt").is_file()
    }

    code, err = _run(cmd, watch)
    assert code == 0, err
    for rdir in done:  # nothing finished is trained again
        assert f"method-d {rdir.name.replace('-', ' ')}: finished (" in err
        assert run_digest(rdir) == done[rdir]
    for rdir, test in held.items():  # each unfinished run goes on from the last checkpoint held
        key = f"method-d {rdir.name.replace('-', ' ')}"
        assert f"{key}: resumed from its checkpoint of test {test} " in err, err
    _same_as_local(out, local, range(3))


def test_a_run_that_fails_only_on_the_worker_is_one_line_and_the_others_finish(
    cluster: Cluster, local: Path, stall: float
) -> None:
    if not cluster.private:
        pytest.skip("needs a mount namespace (root) to hide a file from the nodes")
    ring = cluster.hidden / "ring.toml"
    ring.write_text(RING)
    method = cluster.hidden / "ringed.toml"
    method.write_text(f'extends = "method-d"\ntrack = "{ring}"\n')
    out = cluster.hidden / "fails"
    code, err = _run(
        _driver(cluster, out, "method-d", str(method), "--seed", "0"), Watch(cluster, out, stall)
    )
    assert code == 2, err
    lines = err.strip().splitlines()
    failed = [ln for ln in lines if ln.startswith("ringed seed 0 failed: ")]
    assert len(failed) == 1, lines
    assert f"course file not found: {str(ring)!r}" in failed[0] and "(on Ray node " in failed[0]
    assert lines[-1] == "error: 1 of 2 runs failed: ringed seed 0"
    assert "Traceback" not in err
    _same_as_local(out, local, range(1))
    assert not (out / "ringed" / "seed-0" / "DONE").exists()


def test_a_dead_node_takes_only_its_runs_which_finish_on_the_other(
    cluster: Cluster, local: Path, stall: float
) -> None:
    """Last in this module: the cluster has one node left afterwards."""
    out = cluster.hidden / "node-died"
    watch = Watch(cluster, out, stall)
    proc = subprocess.Popen(
        _driver(cluster, out, "method-d", "--seeds", "2"),
        env=_env(),
        stderr=subprocess.PIPE,
        text=True,
    )
    # A checkpoint has come back and a run trains on the worker node: freeze that run's process
    # (so that it cannot finish while the node goes down), then kill all the node's processes,
    # the frozen one too (tests/ray_cluster_host.py: `remove`).
    _wait(proc, lambda: list(out.glob("method-d/seed-*/checkpoint.pt")), "checkpoint", watch)
    _wait(proc, lambda: _task_workers(cluster.worker_raylet), "task on the worker node", watch)
    frozen = _task_workers(cluster.worker_raylet)
    for pid in frozen:
        os.kill(pid, signal.SIGSTOP)
    # A SIGSTOP lands asynchronously (later still on a loaded machine): wait until it has.
    _wait(proc, lambda: all(_stopped(pid) for pid in frozen), "frozen task process", watch)
    assert cluster.ask("remove") == "removed"
    watch.stall += NODE_DEATH_ALLOWANCE
    err = _finish(proc, watch)
    print(err)
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "ActorDiedError" not in err
    lines = [ln for ln in err.splitlines() if "sent out again" in ln]
    assert len(lines) == 1 and "(retry 1 of 2)" in lines[0], err
    _same_as_local(out, local, range(2))
    if cluster.private:  # the nodes never saw, nor wrote into, the driver's folder
        assert json.loads(cluster.ask("ls")) == []
