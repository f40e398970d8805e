"""Seeds x methods: finished runs are skipped, unfinished ones resume, ``jobs`` train at a time,
each in its own process (spawn), with a progress bar per run fed through a queue; or each as a
Ray task (``backend="ray"``), its files sent back to the driver. All runs of one command share
one pool, so ``dqnrobot run method-a method-b --seeds 5`` keeps every core busy to the end.

Everything that can be wrong with the request (the method, the overrides, a run folder of another
config, a folder another process trains) is found before anything is written. This module plans
the runs; :mod:`dqnrobot.experiment.backends` trains them.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from dqnrobot import layout
from dqnrobot.config import Config, load_config, method_name
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment import backends, faults, memory
from dqnrobot.experiment.backends.base import Job, say
from dqnrobot.experiment.files import RunLock, check_unlocked, move_aside
from dqnrobot.experiment.precision import pin_precision
from dqnrobot.experiment.record import config_mismatch

#: The largest seed: numpy's legacy seeding (``np.random.seed``) takes 32 bits.
MAX_SEED = 2**32 - 1
#: Seeds of one method in one command (``--seeds``, a study's ``seeds``): far beyond any
#: comparison (the paper has 5), short of a list that would not fit in memory.
MAX_SEEDS = 10_000
#: TOML's integers are 64-bit (Python's reader takes larger ones); so are numpy's and torch's.
_INT64 = 2**63


def check_values(config: Config, where: str) -> None:
    """Refuse a number no config key can sensibly hold and the config's own range checks let
    through: a float that is NaN or infinite (a NaN learning rate trains NaN weights, and a
    config holding NaN never matches itself when its run resumes), an integer beyond 64 bits.

    Args:
        config: a resolved config.
        where: how the message names the run (``method-d``).

    Raises:
        DqnRobotError: naming the key and its value.
    """
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise DqnRobotError(f"{where}: {f.name} = {value} is not a finite number")
        if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= _INT64:
            raise DqnRobotError(
                f"{where}: {f.name} = {value:.3g} does not fit a 64-bit integer (TOML's integers)"
            )


def check_course(config: Config, wall_height: float, where: str) -> None:
    """Refuse a course whose walls are lower than the run's camera lens (the camera refuses it
    too, but only once the run's world is built, after its folder is made).

    Args:
        config: the run's config.
        wall_height: its course's wall height (m).
        where: how the message names the run.

    Raises:
        DqnRobotError: naming both heights and the keys that set them.
    """
    key = f"{config.camera}_camera_height"
    lens = getattr(config, key)
    if not wall_height > lens:
        raise DqnRobotError(
            f"{where}: the course's walls are {wall_height:g} m high, not above the camera's "
            f"lens ({key} = {lens:g} m), which would see the floor behind them; raise the "
            f"course's wall_height or lower {key}"
        )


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


def _prepare(
    plan: Plan, seeds: Sequence[int], force: bool, tensorboard: bool = False
) -> tuple[list[Job], list[Path]]:
    """Decide per seed: skip (finished), move aside (--force), resume or start. Changes nothing:
    returns (the jobs to run, the folders to move aside first), so that every method and seed is
    checked before the results directory is touched. ``tensorboard`` goes with each job."""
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
        jobs.append(Job(name, seed, rdir, config, plan.cell, tensorboard))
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
    tensorboard: bool = False,
    *,
    check_memory: bool = True,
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
        tensorboard: each run also writes its live curves for TensorBoard into its folder
            (:mod:`dqnrobot.experiment.live`; changes no bit of the runs).
        check_memory: estimate every run's memory first (:mod:`dqnrobot.experiment.memory`):
            refuse a run the machine cannot hold, train fewer at a time than ``jobs`` where that
            many would not fit (False: ``--ignore-memory``).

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
    return run_plans(
        plans,
        seeds,
        jobs,
        protocol,
        force,
        backend,
        address,
        progress,
        tensorboard,
        check_memory=check_memory,
    )


def _memory_plan(
    todo: Sequence[Job], floors: dict[str, int], jobs: int | None, backend: str
) -> tuple[int | None, dict[str, int]]:
    """Check the runs' memory before anything is written: refuse one that cannot fit; on the
    local backend, train fewer at a time than asked where that many would not fit, and say so.

    Args:
        todo: the runs to train (at least one).
        floors: each course's floor-picture bytes, by the config's ``track``.
        jobs: the runs at a time asked for, or None (the backend's default).
        backend: ``"process"`` or ``"ray"``.

    Returns:
        (the runs at a time to use, each run's estimated peak by its key: a Ray task declares
        it).
    """
    runs = [
        memory.RunMemory(job.key, memory.estimate_run(job.config, floors[job.config.track]))
        for job in todo
    ]
    peaks = {r.key: r.estimate.peak for r in runs}
    if backend != "process":
        # The runs train on the cluster's nodes, not here: the Ray backend checks each run
        # against the nodes' memory and declares it, so that Ray packs them by memory.
        return jobs, peaks
    memory.check_fits(runs)
    asked = min(jobs or os.cpu_count() or 1, len(todo))  # the process backend's own default
    fit, why = memory.fit_jobs(runs, asked)
    if why is not None:
        say(f"--jobs {jobs}: {why}" if jobs is not None else why)
        return fit, peaks
    return jobs, peaks


def run_plans(
    plans: Sequence[Plan],
    seeds: Sequence[int],
    jobs: int | None = None,
    protocol: str | None = None,
    force: bool = False,
    backend: str = "process",
    address: str | None = None,
    progress: bool = True,
    tensorboard: bool = False,
    *,
    check_memory: bool = True,
    before_writing: Callable[[], None] | None = None,
) -> list[Path]:
    """Train every plan for each seed, all runs in one pool (``run_methods``' engine; a study's
    cells come through here too). Arguments as in :func:`run_methods`, and:

    Args:
        before_writing: called once everything is checked, before anything is written (a study
            writes its file's copy there).

    Raises:
        DqnRobotError: bad input (before anything is written), or at the end when any run failed.
    """
    from dqnrobot.world.track import load_track

    floors = {}
    for plan in plans:
        where = f"{plan.cell}/{plan.name}" if plan.cell else plan.name
        check_values(plan.config, where)
        # A course file that does not close or whose starts are off the road (or asks for more
        # than a course may) fails here, before any folder is made, not later inside a worker.
        track = load_track(plan.config.track)
        check_course(plan.config, track.wall_height, where)
        floors[plan.config.track] = track.floor.nbytes
    backends.check_backend(backend, address)
    seeds = list(dict.fromkeys(seeds))
    if not seeds:
        raise DqnRobotError("no seeds to train")
    bad = [s for s in seeds if not 0 <= s <= MAX_SEED]
    if bad:
        raise DqnRobotError(f"seeds must be in 0..{MAX_SEED}, got {bad[0]}")
    if jobs is not None and jobs < 1:
        raise DqnRobotError(f"jobs must be >= 1, got {jobs}")
    todo, aside = [], []
    for plan in plans:
        more, more_aside = _prepare(plan, seeds, force, tensorboard)
        todo += more
        aside += more_aside
    # Seed by seed (every method's seed 0 first, then seed 1, ...): a long command cut short
    # leaves every method with the same seeds finished, a comparison rather than one method.
    todo.sort(key=lambda job: job.seed)
    peaks = None
    if todo and check_memory:
        jobs, peaks = _memory_plan(todo, floors, jobs, backend)
    if before_writing is not None:
        before_writing()
    for rdir in aside:
        with RunLock(rdir):
            say(f"moved {rdir} aside to {move_aside(rdir)}")
    if not todo:
        return []
    failed = backends.run_jobs(backend, todo, protocol, jobs, address, progress, peaks)
    if len(todo) == 1 and failed:
        raise DqnRobotError(failed[todo[0].key])  # one run: its own line says it all
    if failed:
        listed = ", ".join(sorted(failed))
        raise DqnRobotError(f"{len(failed)} of {len(todo)} runs failed: {listed}")
    return [j.run_dir for j in todo]
