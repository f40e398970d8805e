"""Seeds x methods: finished runs are skipped, unfinished ones resume, ``jobs`` train at a time,
each in its own process (spawn), with a progress bar per run fed through a queue; or each as a
Ray task (``backend="ray"``), its files sent back to the driver. All runs of one command share
one pool, so ``dqnrobot run method-a method-b --seeds 5`` keeps every core busy to the end.

Everything that can be wrong with the request (the method, the overrides, a run folder of another
config, a folder another process trains) is found before anything is written. This module plans
the runs; :mod:`dqnrobot.experiment.backends` trains them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from dqnrobot import layout
from dqnrobot.config import Config, load_config, method_name
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment import backends, faults
from dqnrobot.experiment.backends.base import Job, say
from dqnrobot.experiment.files import RunLock, check_unlocked, move_aside
from dqnrobot.experiment.precision import pin_precision
from dqnrobot.experiment.record import config_mismatch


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


def _prepare(plan: Plan, seeds: Sequence[int], force: bool) -> tuple[list[Job], list[Path]]:
    """Decide per seed: skip (finished), move aside (--force), resume or start. Changes nothing:
    returns (the jobs to run, the folders to move aside first), so that every method and seed is
    checked before the results directory is touched."""
    jobs, aside = [], []
    name = plan.name
    label = f"{plan.cell}/{name}" if plan.cell else name
    for seed in seeds:
        rdir = layout.run_dir(plan.out, name, seed)
        check_unlocked(rdir)
        config = plan.config
        if rdir.exists() and force:
            aside.append(rdir)
        else:
            # A finished run counts as done only for the config it ran: a quick run in the same
            # folder must not stand in for the paper's protocol. "auto" is the precision a run
            # already began with (the worker pins it again, and decides a new run's).
            pinned = pin_precision(config, rdir)
            why = config_mismatch(rdir, pinned.to_dict(), seed)
            if why:
                raise DqnRobotError(f"{why}; use --force to move it aside, or another --out")
            if layout.is_done(rdir):
                faults.check_finished(rdir, config.num_tests)  # DONE over a damaged run
                say(
                    f"{label} seed {seed}: finished ({rdir / layout.DONE} exists), skipped; "
                    f"--force trains it afresh"
                )
                continue
        jobs.append(Job(name, seed, rdir, config, plan.cell))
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
    backends.check_backend(backend, address)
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
    # Seed by seed (every method's seed 0 first, then seed 1, ...): a long command cut short
    # leaves every method with the same seeds finished, a comparison rather than one method.
    todo.sort(key=lambda job: job.seed)
    for rdir in aside:
        with RunLock(rdir):
            say(f"moved {rdir} aside to {move_aside(rdir)}")
    if not todo:
        return []
    failed = backends.run_jobs(backend, todo, protocol, jobs, address, progress)
    if len(todo) == 1 and failed:
        raise DqnRobotError(failed[todo[0].key])  # one run: its own line says it all
    if failed:
        listed = ", ".join(sorted(failed))
        raise DqnRobotError(f"{len(failed)} of {len(todo)} runs failed: {listed}")
    return [j.run_dir for j in todo]
