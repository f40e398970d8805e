"""Where the runs train: ``"process"`` (:mod:`.process`, local processes) or ``"ray"``
(:mod:`.ray`, Ray tasks). The runner plans the jobs (:class:`~.base.Job`) and hands them to
:func:`run_jobs`; every backend returns {run key: why} of the runs that failed and reports each
failure, and each finished run when progress is off, on stderr as it happens.
"""

from __future__ import annotations

from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.backends.base import Job

#: The backends' names, as ``--backend`` takes them.
BACKENDS = ("process", "ray")


def check_backend(backend: str, address: str | None) -> None:
    """Fail before anything is written when the backend cannot be used as asked.

    Args:
        backend: ``"process"`` or ``"ray"``.
        address: the Ray cluster address, or None (backend ``"ray"`` only).

    Raises:
        DqnRobotError: an unknown backend, an address without Ray, or Ray not installed.
    """
    if backend not in BACKENDS:
        raise DqnRobotError(f"backend must be 'process' or 'ray', got {backend!r}")
    if address is not None and backend != "ray":
        raise DqnRobotError("--address is only for --backend ray")
    if backend == "ray":
        try:
            import ray  # noqa: F401 - only to fail here, before anything is written
        except ImportError:
            raise DqnRobotError("the ray backend needs ray: pip install 'dqnrobot[ray]'") from None


def run_jobs(
    backend: str,
    todo: list[Job],
    protocol: str | None,
    jobs: int | None,
    address: str | None,
    progress: bool,
    memory: dict[str, int] | None = None,
) -> dict[str, str]:
    """Train the jobs on ``backend`` (checked by :func:`check_backend`).

    Args:
        backend: ``"process"`` or ``"ray"``.
        todo: the runs to train (at least one), their folders prepared by the runner.
        protocol: the protocol overlay the runs were configured with, or None.
        jobs: runs at a time, or None for the backend's default.
        address: the Ray cluster address (backend ``"ray"``), or None.
        progress: draw a progress bar per run.
        memory: each run's estimated peak memory in bytes, by its key, or None (unchecked:
            ``--ignore-memory``); the Ray backend declares it to Ray's scheduler (the local one
            has had its runs at a time fitted to it already).

    Returns:
        {run key: why} of the runs that failed.
    """
    if backend == "ray":
        from dqnrobot.experiment.backends import ray as ray_backend

        return ray_backend.run(todo, protocol, address, jobs, progress, memory)
    from dqnrobot.experiment.backends import process

    return process.run(todo, protocol, jobs, progress)
