"""The local backend: each run in its own spawned process, ``jobs`` at a time, progress fed
to the driver through a queue; with one job at a time, the runs train in the driver itself."""

from __future__ import annotations

import os
import queue as queue_mod
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.backends.base import Bars, Job, say, threads_per_job


def run(todo: list[Job], protocol: str | None, jobs: int | None, progress: bool) -> dict[str, str]:
    """Train the jobs on this machine, ``jobs`` at a time.

    Args:
        todo: the runs to train (at least one).
        protocol: the protocol overlay the runs were configured with, or None.
        jobs: runs at a time (default: ``os.cpu_count()``), at most ``len(todo)``.
        progress: draw a progress bar per run.

    Returns:
        {run key: why} of the runs that failed.
    """
    n_jobs = min(jobs or os.cpu_count() or 1, len(todo))
    threads = threads_per_job(n_jobs)
    if n_jobs == 1:
        # One at a time: train here, so that killing this process kills the training with it.
        return _run_here(todo, protocol, threads, progress)
    return _run_processes(todo, protocol, n_jobs, threads, progress)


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


def _worker(job: Job, protocol: str | None, threads: int, q: Any, parent: int) -> None:
    """The body of one spawned process: train one seed, tell the driver how it went."""
    _die_with_parent(parent)
    import torch

    torch.set_num_threads(threads)
    from dqnrobot.experiment.loop import train_seed

    def progress(d: dict[str, Any]) -> None:
        q.put(("progress", job.key, d))

    try:
        train_seed(
            job.config,
            job.seed,
            job.run_dir,
            progress,
            method=job.method,
            protocol=protocol,
            tensorboard=job.tensorboard,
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


def _run_here(
    todo: list[Job], protocol: str | None, threads: int, progress: bool
) -> dict[str, str]:
    """Run the jobs one after another in this process; returns {run key: why} of the failed."""
    import torch

    from dqnrobot.experiment.loop import train_seed

    torch.set_num_threads(threads)
    failed: dict[str, str] = {}
    bars = Bars(progress, todo)
    try:
        for job in todo:
            try:
                train_seed(
                    job.config,
                    job.seed,
                    job.run_dir,
                    # ignore: mypy cannot type a lambda with a default argument against
                    # Progress (a one-argument Callable); it is called with one
                    lambda d, k=job.key: bars.update(k, d),  # type: ignore[misc]
                    method=job.method,
                    protocol=protocol,
                    tensorboard=job.tensorboard,
                )
            except (DqnRobotError, MemoryError) as e:
                # A MemoryError gets here only past the memory check (--ignore-memory, or a
                # machine that filled up meanwhile): one line, like any failed run's.
                why = str(e) if isinstance(e, DqnRobotError) else f"out of memory: {e}"
                failed[job.key] = why
                if len(todo) > 1:
                    say(f"{job.key} failed: {why}")
                continue
            if not progress:
                say(f"{job.key}: done")
    finally:
        bars.stop()
    return failed


def _run_processes(
    todo: list[Job],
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
    bars = Bars(progress, todo)

    def settle(key: str, why: str | None) -> None:
        finished[key] = why
        if why is not None:
            failed[key] = why
            say(f"{key} failed: {why}")
        elif not progress:
            say(f"{key}: done")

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
