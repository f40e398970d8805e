"""Seeds x methods: finished runs are skipped, unfinished ones resume, ``jobs`` train at a time,
each in its own process (spawn), with a progress bar per run fed through a queue; or each as a
Ray task (``backend="ray"``), its files sent back to the driver. All runs of one command share
one pool, so ``dqnrobot run method-a method-b --seeds 5`` keeps every core busy to the end.

Everything that can be wrong with the request (the method, the overrides, a run folder of another
config, a folder another process trains) is found before anything is written.
"""

from __future__ import annotations

import os
import queue as queue_mod
import sys
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dqnrobot import layout
from dqnrobot.config import Config, load_config, method_name
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment import faults, store


@dataclass(frozen=True)
class _Job:
    """One (method, seed) run: its config, and where its files go."""

    method: str
    seed: int
    run_dir: Path
    config: Config
    cell: str = ""  #: the study cell the run belongs to ("" outside a study)

    @property
    def key(self) -> str:
        """How messages and reports name the run: ``method-d seed 3`` (``<cell>/method-d seed 3``
        in a study)."""
        name = f"{self.cell}/{self.method}" if self.cell else self.method
        return f"{name} seed {self.seed}"


@dataclass(frozen=True)
class Plan:
    """One method's runs in one results directory.

    Attributes:
        config: the method's resolved config.
        name: its results-folder name (``method-d``).
        out: the results directory its folder goes under.
        cell: the study cell it belongs to, for messages ("" outside a study).
    """

    config: Config
    name: str
    out: Path
    cell: str = ""


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def threads_per_job(jobs: int, cpus: int | None = None) -> int:
    """Torch threads for each of ``jobs`` concurrent runs, so that they do not fight for cores:
    ``max(1, cpus // jobs)``, capped by ``OMP_NUM_THREADS`` when that is set (the usual way to
    tell a program how many threads it may use on a shared machine).

    Args:
        jobs: runs at a time, >= 1.
        cpus: cores to share (default: ``os.cpu_count()``).
    """
    n = max(1, (cpus or os.cpu_count() or 1) // jobs)
    cap = os.environ.get("OMP_NUM_THREADS", "")
    if cap.isdigit() and int(cap) >= 1:
        n = min(n, int(cap))
    return n


def _die_with_parent(parent: int) -> None:
    # A worker whose driver was killed (SIGKILL leaves no chance to clean up) must not train on
    # unseen and hold the run's lock: ask Linux to kill it with its parent.
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        pr_set_pdeathsig = 1
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL)
    if os.getppid() != parent:  # the driver died before the line above took effect
        os._exit(1)


def _worker(job: _Job, protocol: str | None, threads: int, q: Any, parent: int) -> None:
    """The body of one spawned process: train one seed, tell the driver how it went."""
    _die_with_parent(parent)
    import torch

    torch.set_num_threads(threads)
    from dqnrobot.experiment.loop import train_seed

    def progress(d: dict[str, Any]) -> None:
        q.put(("progress", job.key, d))

    try:
        train_seed(
            job.config, job.seed, job.run_dir, progress, method=job.method, protocol=protocol
        )
        q.put(("done", job.key, None))
    except DqnRobotError as e:
        q.put(("failed", job.key, str(e)))
    except KeyboardInterrupt:
        q.put(("failed", job.key, "interrupted"))
    except BaseException as e:  # report anything, so the driver can name the seed
        where = traceback.extract_tb(e.__traceback__)[-1]
        why = f"{type(e).__name__}: {e} (at {Path(where.filename).name}:{where.lineno})"
        q.put(("failed", job.key, why))


class _Bars:
    """One rich progress bar per run (or nothing when progress is off)."""

    def __init__(self, enabled: bool, jobs: list[_Job]) -> None:
        self.enabled = enabled
        self.tasks: dict[str, Any] = {}
        if not enabled:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("test {task.fields[test]}/{task.fields[num_tests]}"),
            TextColumn("last {task.fields[last]}"),
            TextColumn("{task.fields[sps]} steps/s"),
            TimeRemainingColumn(),
            transient=False,
        )
        for job in jobs:
            self.tasks[job.key] = self.progress.add_task(
                job.key,
                total=job.config.total_steps,
                test=0,
                num_tests=job.config.num_tests,
                last="-",
                sps="-",
                start=False,
            )
        self.progress.start()

    def update(self, key: str, d: dict[str, Any]) -> None:
        if d.get("event") == "start" and d.get("step", 0) > 0:
            # A run that resumes says from where: a rerun after a crash shows what was kept.
            line = f"{key}: resumed from its checkpoint of test {d['test']} (step {d['step']})"
            if self.enabled:
                self.progress.console.print(line)
            else:
                _say(line)
        if not self.enabled:
            return
        task = self.tasks[key]
        self.progress.start_task(task)
        last = d["last_reward"]
        self.progress.update(
            task,
            completed=d["step"],
            test=d["test"],
            last="-" if last is None else f"{last:.0f}",
            sps=f"{d['steps_per_s']:.0f}",
        )

    def stop(self) -> None:
        if self.enabled:
            self.progress.stop()


def _prepare(plan: Plan, seeds: Sequence[int], force: bool) -> tuple[list[_Job], list[Path]]:
    """Decide per seed: skip (finished), move aside (--force), resume or start. Changes nothing:
    returns (the jobs to run, the folders to move aside first), so that every method and seed is
    checked before the results directory is touched."""
    jobs, aside = [], []
    config, name = plan.config, plan.name
    label = f"{plan.cell}/{name}" if plan.cell else name
    for seed in seeds:
        rdir = layout.run_dir(plan.out, name, seed)
        store.check_unlocked(rdir)
        if rdir.exists() and force:
            aside.append(rdir)
        else:
            # A finished run counts as done only for the config it ran: a quick run in the same
            # folder must not stand in for the paper's protocol.
            why = store.config_mismatch(rdir, config.to_dict(), seed)
            if why:
                raise DqnRobotError(f"{why}; use --force to move it aside, or another --out")
            if layout.is_done(rdir):
                faults.check_finished(rdir, config.num_tests)  # DONE over a damaged run
                _say(
                    f"{label} seed {seed}: finished ({rdir / layout.DONE} exists), skipped; "
                    f"--force trains it afresh"
                )
                continue
        jobs.append(_Job(name, seed, rdir, config, plan.cell))
    return jobs, aside


def run_methods(
    methods: Sequence[str],
    seeds: Sequence[int],
    jobs: int | None = None,
    out: Path = Path("results"),
    overrides: Sequence[str] = (),
    protocol: str | None = None,
    force: bool = False,
    backend: str = "process",
    address: str | None = None,
    progress: bool = True,
) -> list[Path]:
    """Train each method for each seed into ``<out>/<method>/seed-<k>/``, all runs in one pool.

    Args:
        methods: method names under ``experiments/`` or paths to method TOML files.
        seeds: the seeds to train (each >= 0).
        jobs: runs at a time (default: ``min(number of runs, os.cpu_count())``).
        out: the results directory.
        overrides: ``KEY=VALUE`` config overrides (``--set``), applied to every method.
        protocol: a protocol overlay (``quick``) or None.
        force: move existing run folders aside and train those seeds afresh.
        backend: ``"process"`` (local processes) or ``"ray"``.
        address: the Ray cluster address (backend ``"ray"`` only).
        progress: draw a progress bar per run.

    Returns:
        The run folders trained (finished now), skipped ones excluded.

    Raises:
        DqnRobotError: bad input (before anything is written), or at the end when any run failed
            (each failure is reported with its method and seed as it happens; the others go on).
    """

    methods = list(dict.fromkeys(methods))
    if not methods:
        raise DqnRobotError("no method to train")
    names = [method_name(m) for m in methods]
    if len(set(names)) < len(names):
        raise DqnRobotError(f"two methods would share a results folder: {', '.join(methods)}")
    configs = [load_config(m, protocol, list(overrides)) for m in methods]
    plans = [Plan(c, n, Path(out)) for c, n in zip(configs, names, strict=True)]
    return run_plans(plans, seeds, jobs, protocol, force, backend, address, progress)


def run_plans(
    plans: Sequence[Plan],
    seeds: Sequence[int],
    jobs: int | None = None,
    protocol: str | None = None,
    force: bool = False,
    backend: str = "process",
    address: str | None = None,
    progress: bool = True,
) -> list[Path]:
    """Train every plan for each seed, all runs in one pool (``run_methods``' engine; a study's
    cells come through here too). Arguments as in :func:`run_methods`.

    Raises:
        DqnRobotError: bad input (before anything is written), or at the end when any run failed.
    """
    from dqnrobot.world.track import load_track

    for plan in plans:
        # A course file that does not close or whose starts are off the road fails here, before
        # any folder is made, not later inside a worker.
        load_track(plan.config.track)
    if backend not in ("process", "ray"):
        raise DqnRobotError(f"backend must be 'process' or 'ray', got {backend!r}")
    if address is not None and backend != "ray":
        raise DqnRobotError("--address is only for --backend ray")
    if backend == "ray":
        try:
            import ray  # noqa: F401 - only to fail here, before anything is written
        except ImportError:
            raise DqnRobotError("the ray backend needs ray: pip install 'dqnrobot[ray]'") from None
    seeds = list(dict.fromkeys(seeds))
    if not seeds:
        raise DqnRobotError("no seeds to train")
    if any(s < 0 for s in seeds):
        raise DqnRobotError(f"seeds must be >= 0, got {seeds}")
    if jobs is not None and jobs < 1:
        raise DqnRobotError(f"jobs must be >= 1, got {jobs}")
    todo, aside = [], []
    for plan in plans:
        more, more_aside = _prepare(plan, seeds, force)
        todo += more
        aside += more_aside
    for rdir in aside:
        with store.RunLock(rdir):
            _say(f"moved {rdir} aside to {store.move_aside(rdir)}")
    if not todo:
        return []
    n_jobs = min(jobs or os.cpu_count() or 1, len(todo))
    threads = threads_per_job(n_jobs)
    if backend == "ray":
        failed = _run_ray(todo, protocol, address, jobs, progress)
    elif n_jobs == 1:
        # One at a time: train here, so that killing this process kills the training with it.
        failed = _run_here(todo, protocol, threads, progress)
    else:
        failed = _run_processes(todo, protocol, n_jobs, threads, progress)
    if len(todo) == 1 and failed:
        raise DqnRobotError(failed[todo[0].key])  # one run: its own line says it all
    if failed:
        listed = ", ".join(sorted(failed))
        raise DqnRobotError(f"{len(failed)} of {len(todo)} runs failed: {listed}")
    return [j.run_dir for j in todo]


def _run_here(
    todo: list[_Job], protocol: str | None, threads: int, progress: bool
) -> dict[str, str]:
    """Run the jobs one after another in this process; returns {run key: why} of the failed."""
    import torch

    from dqnrobot.experiment.loop import train_seed

    torch.set_num_threads(threads)
    failed: dict[str, str] = {}
    bars = _Bars(progress, todo)
    try:
        for job in todo:
            try:
                train_seed(
                    job.config,
                    job.seed,
                    job.run_dir,
                    lambda d, k=job.key: bars.update(k, d),
                    method=job.method,
                    protocol=protocol,
                )
            except DqnRobotError as e:
                failed[job.key] = str(e)
                if len(todo) > 1:
                    _say(f"{job.key} failed: {e}")
                continue
            if not progress:
                _say(f"{job.key}: done")
    finally:
        bars.stop()
    return failed


def _run_processes(
    todo: list[_Job],
    protocol: str | None,
    n_jobs: int,
    threads: int,
    progress: bool,
) -> dict[str, str]:
    """Run the jobs, ``n_jobs`` processes at a time; returns {run key: why} of the failed ones."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    pending = list(todo)
    running: dict[str, Any] = {}
    finished: dict[str, str | None] = {}
    failed: dict[str, str] = {}
    bars = _Bars(progress, todo)

    def settle(key: str, why: str | None) -> None:
        finished[key] = why
        if why is not None:
            failed[key] = why
            _say(f"{key} failed: {why}")
        elif not progress:
            _say(f"{key}: done")

    try:
        while pending or running:
            while pending and len(running) < n_jobs:
                job = pending.pop(0)
                p = ctx.Process(
                    target=_worker,
                    args=(job, protocol, threads, q, os.getpid()),
                    name=f"dqnrobot-{job.key.replace('/', '-').replace(' ', '-')}",
                )
                p.start()
                running[job.key] = p
            try:
                kind, key, payload = q.get(timeout=0.5)
            except queue_mod.Empty:
                kind = None
            if kind == "progress":
                bars.update(key, payload)
            elif kind in ("done", "failed"):
                settle(key, payload if kind == "failed" else None)
            for key, p in list(running.items()):
                if p.is_alive():
                    continue
                p.join()
                if key not in finished:
                    # Its last message may still be on its way; give it a moment, then decide.
                    deadline = time.monotonic() + 2.0
                    while key not in finished and time.monotonic() < deadline:
                        try:
                            k, s, pl = q.get(timeout=0.1)
                        except queue_mod.Empty:
                            continue
                        if k == "progress":
                            bars.update(s, pl)
                        else:
                            settle(s, pl if k == "failed" else None)
                    if key not in finished:
                        settle(key, f"its process died (exit code {p.exitcode})")
                del running[key]
    except KeyboardInterrupt:
        for p in running.values():
            p.terminate()
        for p in running.values():
            p.join()
        raise
    finally:
        bars.stop()
    return failed


# --- the ray backend -----------------------------------------------------------------------------
#
# Each (method, seed) is one Ray task that declares the CPUs its torch threads use. No disk is
# shared: the driver sends the files of an unfinished run with the task (so it resumes from its
# checkpoint), the task trains in a temporary folder on its node and sends the run's files back
# after every test (checkpoint included) and at the end; the driver writes them into the results
# directory, holding the run's lock. A driver killed mid-run therefore resumes, on the next
# command, from the last checkpoint it received.

#: Files a task sends back after each test; checkpoint.pt last, so a driver killed while writing
#: them leaves CSVs at least as long as the checkpoint records (the resume cuts them back).
_SYNC_ORDER = (
    layout.CONFIG_JSON,
    layout.EVALS_CSV,
    layout.TRAIN_CSV,
    layout.TRAJECTORIES_CSV,
    layout.PROBE_CSV,
    layout.CHECKPOINT_PT,
)
#: ... and at the end; DONE last of all.
_FINAL_ORDER = (*_SYNC_ORDER, layout.MODEL_PT, layout.TARGET_PT, layout.DONE)

#: How often a run whose worker process or node died is sent out again, from the last checkpoint
#: the driver received, before it is reported as failed (an error of the run itself is not).
RAY_RETRIES = 2


def _read_files(rdir: Path, names: Sequence[str]) -> dict[str, bytes]:
    return {n: (rdir / n).read_bytes() for n in names if (rdir / n).is_file()}


def _write_files(rdir: Path, files: dict[str, bytes], order: Sequence[str]) -> None:
    rdir.mkdir(parents=True, exist_ok=True)
    for name in order:
        if name in files:
            store.atomic_write_bytes(rdir / name, files[name])


def _ray_task(
    job: _Job, protocol: str | None, threads: int, files: dict[str, bytes], q: Any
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
            train_seed(job.config, job.seed, rdir, progress, method=job.method, protocol=protocol)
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


def _run_ray(
    todo: list[_Job],
    protocol: str | None,
    address: str | None,
    jobs: int | None,
    progress: bool,
) -> dict[str, str]:
    """Run the jobs as Ray tasks; returns {run key: why} of the failed ones."""
    import ray
    import ray.exceptions
    from ray.util.queue import Empty, Queue
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        # jobs at a time over the cluster's CPUs; by default every run at once.
        threads = threads_per_job(min(jobs or len(todo), len(todo)), cpus=cpus)
        # The queue lives on the driver's own node: a worker node that dies takes its runs with
        # it (they are sent out again), never the driver's way of hearing from the others.
        here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=False)
        q = Queue(actor_options={"num_cpus": 0, "scheduling_strategy": here})
        task = ray.remote(num_cpus=threads, max_retries=0)(_ray_task)
        tries: dict[str, int] = {}
        locks: list[store.RunLock] = []
        failed: dict[str, str] = {}
        bars = _Bars(progress, todo)
        try:
            for job in todo:
                # The driver holds the lock: the results live here, whichever node trains.
                locks.append(store.RunLock(job.run_dir))
                locks[-1].acquire()

            def submit(job: _Job) -> Any:
                # The run's files as the driver holds them now: its last checkpoint received.
                return task.remote(
                    job, protocol, threads, _read_files(job.run_dir, _FINAL_ORDER), q
                )

            refs = {submit(job): job for job in todo}

            by_key = {job.key: job for job in todo}

            # The files a run sent after each test, oldest first, written once they have arrived:
            # never waited for, so that files lost with a dead node hold nothing up.
            pending: dict[str, list[Any]] = {}

            def drain() -> None:
                while True:
                    try:
                        kind, key, payload = q.get_nowait()
                    except Empty:
                        return
                    except ray.exceptions.RayError as e:
                        raise DqnRobotError(
                            f"the Ray cluster lost the driver's own node "
                            f"({type(e).__name__}); run the same command again to resume every "
                            f"run from the last checkpoint received"
                        ) from None
                    if kind == "files":
                        pending.setdefault(key, []).append(payload)
                    else:
                        bars.update(key, payload)

            def write_arrived() -> None:
                for key, fifo in pending.items():
                    while fifo:
                        arrived, _ = ray.wait(fifo[:1], timeout=0)
                        if not arrived:
                            break
                        try:
                            files = ray.get(fifo.pop(0), timeout=60)
                        except Exception:  # its task ended and took the object along:
                            continue  # its final result brings the same files
                        _write_files(by_key[key].run_dir, files, _SYNC_ORDER)

            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.5)
                drain()
                write_arrived()
                for ref in ready:
                    job = refs.pop(ref)
                    # Its result brings the run's latest files; what it sent before is done with
                    # (and owned by a process that may be gone).
                    pending.pop(job.key, None)
                    try:
                        result = ray.get(ref)
                    except Exception as e:  # a crashed task or a lost node
                        why, lost = _ray_failure(e)
                        n = tries.get(job.key, 0)
                        if lost and n < RAY_RETRIES:
                            tries[job.key] = n + 1
                            _say(
                                f"{job.key}: {why}; sent out again from the last checkpoint "
                                f"received (retry {n + 1} of {RAY_RETRIES})"
                            )
                            refs[submit(job)] = job
                            continue
                        result = {"error": why}
                    if "error" in result:
                        failed[job.key] = result["error"]
                        _say(f"{job.key} failed: {result['error']}")
                        continue
                    _write_files(job.run_dir, result["files"], _FINAL_ORDER)
                    if not progress:
                        _say(f"{job.key}: done")
        finally:
            bars.stop()
            for lock in locks:
                lock.release()
        return failed
    finally:
        if started_here:
            ray.shutdown()
