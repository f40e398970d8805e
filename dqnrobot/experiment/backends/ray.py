"""The Ray backend: each (method, seed) is one Ray task that declares the CPUs its torch threads
use. No disk is shared: the driver sends the files of an unfinished run with the task (so it
resumes from its checkpoint), the task trains in a temporary folder on its node and sends the
run's files back after every test (checkpoint included) and at the end; the driver writes them
into the results directory, holding the run's lock. A driver killed mid-run therefore resumes, on
the next command, from the last checkpoint it received.
"""

from __future__ import annotations

import ipaddress
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

from dqnrobot import layout
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.backends.base import Bars, Job, say, threads_per_job
from dqnrobot.experiment.files import RunLock, atomic_write_bytes

#: Files a task sends back after each test; checkpoint.pt last, so a driver killed while writing
#: them leaves CSVs at least as long as the checkpoint records (the resume cuts them back).
_SYNC_ORDER = (
    layout.CONFIG_JSON,
    layout.EVALS_CSV,
    layout.TRAIN_CSV,
    layout.TRAJECTORIES_CSV,
    layout.PROBE_CSV,
    layout.EVENTS_FILE,
    layout.MACHINES_CSV,
    layout.CHECKPOINT_PT,
)
#: ... and at the end; DONE last of all.
_FINAL_ORDER = (*_SYNC_ORDER, layout.MODEL_PT, layout.TARGET_PT, layout.DONE)

#: How often a run whose worker process or node died is sent out again, from the last checkpoint
#: the driver received, before it is reported as failed (an error of the run itself is not).
RAY_RETRIES = 2

#: The one address a Ray instance this project starts itself listens on: loopback, never this
#: machine's network address (where its GCS, raylet and workers could be reached from outside).
LOOPBACK = "127.0.0.1"
#: Ray's own switch for a Ray of this machine only (read when ray is imported; made for Windows
#: and macOS). Off, Ray keeps a node address of 127.0.0.1 instead of turning it into this
#: machine's network address (``services.resolve_ip_for_localhost``).
_RAY_CLUSTER_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


@contextmanager
def _this_machine_only() -> Iterator[None]:
    """Ray as a Ray of this machine only while it starts or connects (``_RAY_CLUSTER_ENV``)."""
    from ray._private import ray_constants

    before = os.environ.get(_RAY_CLUSTER_ENV), ray_constants.ENABLE_RAY_CLUSTER
    # For this process (ray is imported already) and for the Ray processes it starts.
    os.environ[_RAY_CLUSTER_ENV], ray_constants.ENABLE_RAY_CLUSTER = "0", False
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = before[1]
        if before[0] is None:
            os.environ.pop(_RAY_CLUSTER_ENV, None)
        else:
            os.environ[_RAY_CLUSTER_ENV] = before[0]


def _on_loopback(address: str) -> bool:
    host = address.split("://")[-1].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def init(address: str | None) -> bool:
    """Connect this process to Ray, unless it is already.

    Args:
        address: the cluster's address for ``ray.init``; None: the one in ``RAY_ADDRESS``, else
            (or ``"local"``) a new local Ray instance of this machine only, on loopback. A
            cluster on loopback (127.0.0.1:port) is reached there, not through this machine's
            network address (Ray's default, which a cluster on loopback does not answer).

    Returns:
        Whether it connected here (the caller then shuts Ray down).

    Raises:
        DqnRobotError: the local Ray instance did not stay on loopback.
    """
    import ray

    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or "local"
    if address != "local":
        with _this_machine_only() if _on_loopback(address) else nullcontext():
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        return True
    with _this_machine_only():
        # "local": a new instance, never one whose address a stray `ray start` left in /tmp/ray.
        ray.init(
            address="local",
            _node_ip_address=LOOPBACK,
            include_dashboard=False,
            log_to_driver=False,
        )
    node = ray.util.get_node_ip_address()
    if node != LOOPBACK:
        ray.shutdown()
        raise DqnRobotError(
            f"the local Ray instance took the node address {node}, not {LOOPBACK}: "
            f"start a Ray cluster yourself and pass its --address"
        )
    return True


def _read_files(rdir: Path, names: Sequence[str]) -> dict[str, bytes]:
    return {n: (rdir / n).read_bytes() for n in names if (rdir / n).is_file()}


def _write_files(rdir: Path, files: dict[str, bytes], order: Sequence[str]) -> None:
    rdir.mkdir(parents=True, exist_ok=True)
    for name in order:
        if name in files:
            atomic_write_bytes(rdir / name, files[name])


def _ray_task(
    job: Job, protocol: str | None, threads: int, files: dict[str, bytes], q: Any
) -> dict[str, Any]:
    """One (method, seed) on a Ray worker: train in a temporary folder, return the run's files
    (or ``{"error": why}`` for a DqnRobotError)."""
    import tempfile

    import ray
    import torch

    from dqnrobot.experiment.loop import train_seed

    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory(prefix="dqnrobot-") as tmp:
        rdir = Path(tmp) / job.method / f"seed-{job.seed}"
        _write_files(rdir, files, _FINAL_ORDER)

        def progress(d: dict[str, Any]) -> None:
            if d["event"] == "test":
                # Through the object store, not the queue actor: a checkpoint holds the replay
                # memory (about 170 MB at the paper's size).
                q.put(("files", job.key, ray.put(_read_files(rdir, _SYNC_ORDER))))
            q.put(("progress", job.key, d))

        try:
            train_seed(
                job.config,
                job.seed,
                rdir,
                progress,
                method=job.method,
                protocol=protocol,
                tensorboard=job.tensorboard,
            )
        except DqnRobotError as e:
            # Name the driver's run folder, not this temporary copy, and the node it failed on.
            why = str(e).replace(str(rdir), str(job.run_dir))
            node = ray.get_runtime_context().get_node_id()[:8]
            return {"error": f"{why} (on Ray node {node})"}
        return {"files": _read_files(rdir, _FINAL_ORDER)}


def _ray_failure(e: BaseException) -> tuple[str, bool]:
    """(one line for an exception from a Ray task's result, whether its process or node was
    lost, so that sending the run out again may succeed)."""
    import ray.exceptions as rex

    if isinstance(e, rex.RayTaskError):  # the run's own code raised (not a DqnRobotError)
        cause = e.cause if isinstance(e.cause, BaseException) else e
        text = str(cause).strip().splitlines()
        return f"{type(cause).__name__}: {text[-1] if text else ''}".rstrip(": "), False
    text = str(e).strip().splitlines()
    # Ray's first line goes on about what to look at next: its first sentence says what happened.
    why = f"{type(e).__name__}: {text[0].split('. ')[0] if text else ''}".rstrip(": .")
    lost = isinstance(e, rex.RayError) and not isinstance(e, rex.TaskCancelledError)
    return why, lost


def check_node_memory(todo: list[Job], memory: dict[str, int]) -> bool:
    """Refuse, before any task is sent, a run whose estimated peak memory no node of the
    cluster has: Ray would leave its task waiting for such a node forever.

    Args:
        todo: the runs to train.
        memory: each run's estimated peak in bytes, by its key.

    Returns:
        Whether the nodes report their memory (False: nothing to check or declare against).

    Raises:
        DqnRobotError: naming the run, its estimate and the largest node's memory.
    """
    import ray

    from dqnrobot.experiment.memory import IGNORE_HINT, size

    nodes = [n for n in ray.nodes() if n.get("Alive")]
    most = max((n.get("Resources", {}).get("memory", 0) for n in nodes), default=0)
    if most <= 0:
        return False
    for job in todo:
        need = memory.get(job.key, 0)
        if need > most:
            raise DqnRobotError(
                f"{job.key} needs an estimated {size(need)} at its peak, more than any node of "
                f"the Ray cluster has ({size(most)} of Ray's memory resource); lower "
                f"replay_capacity ({IGNORE_HINT})"
            )
    return True


def run(
    todo: list[Job],
    protocol: str | None,
    address: str | None,
    jobs: int | None,
    progress: bool,
    memory: dict[str, int] | None = None,
) -> dict[str, str]:
    """Train the jobs as Ray tasks, ``jobs`` at a time over the cluster (default: all at once).

    Args:
        todo: the runs to train (at least one).
        protocol: the protocol overlay the runs were configured with, or None.
        address: the cluster's address for ``ray.init`` (None: the one this process is already
            connected to, or as ``init`` says: a local one on loopback).
        jobs: runs at a time, or None.
        progress: draw a progress bar per run.
        memory: each run's estimated peak memory in bytes, by its key: every task declares it
            (Ray's ``memory`` resource), so that Ray puts no more runs on a node than its memory
            holds; None: declare nothing (``--ignore-memory``).

    Returns:
        {run key: why} of the runs that failed.

    Raises:
        DqnRobotError: the cluster lost the driver's own node, a local Ray instance did not
            stay on loopback, or a run needs more memory than any node has.
    """
    import ray
    from ray.util.queue import Queue
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    started_here = init(address)
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        if memory is not None and not check_node_memory(todo, memory):
            memory = None
        # jobs at a time over the cluster's CPUs; by default every run at once.
        threads = threads_per_job(min(jobs or len(todo), len(todo)), cpus=cpus)
        # The queue lives on the driver's own node: a worker node that dies takes its runs with
        # it (they are sent out again), never the driver's way of hearing from the others.
        here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=False)
        q = Queue(actor_options={"num_cpus": 0, "scheduling_strategy": here})
        runs = _RayRuns(todo, protocol, threads, memory, q, Bars(progress, todo), progress)
        locks: list[RunLock] = []
        try:
            for job in todo:
                # The driver holds the lock: the results live here, whichever node trains.
                locks.append(RunLock(job.run_dir))
                locks[-1].acquire()
            return runs.until_done()
        finally:
            runs.bars.stop()
            for lock in locks:
                lock.release()
    finally:
        if started_here:
            ray.shutdown()


class _RayRuns:
    """The driver's side of the runs out on the cluster: the tasks in flight, the files each run
    sent after its tests, the retries and the failures (:func:`run` makes it).

    Args:
        todo: the runs to train.
        protocol: the protocol overlay's name, or None.
        threads: torch threads per task (its ``num_cpus``).
        memory: each run's estimated peak in bytes, by its key, or None: declare nothing.
        q: the queue the tasks report on (progress and their files after each test).
        bars: the progress bars.
        progress: whether bars are drawn (else a line says when a run is done).
    """

    def __init__(
        self,
        todo: list[Job],
        protocol: str | None,
        threads: int,
        memory: dict[str, int] | None,
        q: Any,
        bars: Bars,
        progress: bool,
    ) -> None:
        import ray

        self.protocol, self.threads, self.memory, self.q = protocol, threads, memory, q
        self.bars, self.progress = bars, progress
        self.task = ray.remote(num_cpus=threads, max_retries=0)(_ray_task)
        self.by_key = {job.key: job for job in todo}
        self.todo = todo
        self.refs: dict[Any, Job] = {}
        self.tries: dict[str, int] = {}
        self.failed: dict[str, str] = {}
        # The files a run sent after each test, oldest first, written once they have arrived:
        # never waited for, so that files lost with a dead node hold nothing up.
        self.pending: dict[str, list[Any]] = {}

    def submit(self, job: Job) -> None:
        """Send a run out, with its files as the driver holds them now (its last checkpoint
        received)."""
        task = self.task
        declared = task.options(memory=self.memory[job.key]) if self.memory is not None else task
        ref = declared.remote(
            job, self.protocol, self.threads, _read_files(job.run_dir, _FINAL_ORDER), self.q
        )
        self.refs[ref] = job

    def until_done(self) -> dict[str, str]:
        """Send every run out and collect them all; {run key: why} of those that failed."""
        import ray

        for job in self.todo:
            self.submit(job)
        # A task is lost when Ray fails its ref: at once where its node's processes died (their
        # connections close), but for a node gone with its connections left open (cut off, or
        # powered down) only when gRPC's keepalive to the task's worker gives up: measured 356 s
        # for a worker frozen past its raylet's death, the GCS having declared the node dead
        # within 60 s. Bounded, so the run is then sent out again like any other.
        while self.refs:
            ready, _ = ray.wait(list(self.refs), num_returns=1, timeout=0.5)
            self.drain()
            self.write_arrived()
            for ref in ready:
                self.collect(ref)
        return self.failed

    def drain(self) -> None:
        """Take every report off the queue: progress to the bars, files to :attr:`pending`."""
        import ray.exceptions
        from ray.util.queue import Empty

        while True:
            try:
                kind, key, payload = self.q.get_nowait()
            except Empty:
                return
            except ray.exceptions.RayError as e:
                raise DqnRobotError(
                    f"the Ray cluster lost the driver's own node ({type(e).__name__}); run the "
                    f"same command again to resume every run from the last checkpoint received"
                ) from None
            if kind == "files":
                self.pending.setdefault(key, []).append(payload)
            else:
                self.bars.update(key, payload)

    def write_arrived(self) -> None:
        """Write each run's sent files that have arrived, oldest first, without waiting."""
        import ray

        for key, fifo in self.pending.items():
            while fifo:
                arrived, _ = ray.wait(fifo[:1], timeout=0)
                if not arrived:
                    break
                try:
                    files = ray.get(fifo.pop(0), timeout=60)
                except Exception:  # its task ended and took the object along:
                    continue  # its final result brings the same files
                _write_files(self.by_key[key].run_dir, files, _SYNC_ORDER)

    def collect(self, ref: Any) -> None:
        """A finished task: its run's final files written, or sent out again (its process or
        node lost, up to :data:`RAY_RETRIES` times), or its failure recorded."""
        import ray

        job = self.refs.pop(ref)
        # Its result brings the run's latest files; what it sent before is done with (and owned
        # by a process that may be gone).
        self.pending.pop(job.key, None)
        try:
            result = ray.get(ref)
        except Exception as e:  # a crashed task or a lost node
            why, lost = _ray_failure(e)
            n = self.tries.get(job.key, 0)
            if lost and n < RAY_RETRIES:
                self.tries[job.key] = n + 1
                say(
                    f"{job.key}: {why}; sent out again from the last checkpoint received "
                    f"(retry {n + 1} of {RAY_RETRIES})"
                )
                self.submit(job)
                return
            result = {"error": why}
        if "error" in result:
            self.failed[job.key] = result["error"]
            say(f"{job.key} failed: {result['error']}")
            return
        _write_files(job.run_dir, result["files"], _FINAL_ORDER)
        if not self.progress:
            say(f"{job.key}: done")
