"""What every backend shares: the job (one run to train), the threads each job gets, the
progress bars and the one-line messages on stderr."""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dqnrobot.config import Config


@dataclass(frozen=True)
class Job:
    """One (method, seed) run: its config, and where its files go."""

    method: str
    seed: int
    run_dir: Path
    config: Config
    cell: str = ""  #: the study cell the run belongs to ("" outside a study)
    #: write the run's live curves for TensorBoard (a run option, not a config key)
    tensorboard: bool = False

    @property
    def key(self) -> str:
        """How messages and reports name the run: ``method-d seed 3`` (``<cell>/method-d seed 3``
        in a study)."""
        name = f"{self.cell}/{self.method}" if self.cell else self.method
        return f"{name} seed {self.seed}"


def say(line: str) -> None:
    """Print one message line on stderr at once (progress bars draw on stdout)."""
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


class Bars:
    """One rich progress bar per run (or nothing when progress is off)."""

    def __init__(self, enabled: bool, jobs: list[Job]) -> None:
        """Draw a bar per job (not started until its first progress report).

        Args:
            enabled: draw the bars; when False, only the resume lines are printed.
            jobs: the runs, one bar each.
        """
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
        """Show one progress report of a run (a resumed run's start is said in a line).

        Args:
            key: the run's :attr:`Job.key`.
            d: the progress dict the training loop reports.
        """
        if d.get("event") == "start" and d.get("step", 0) > 0:
            # A run that resumes says from where: a rerun after a crash shows what was kept.
            lines = [f"{key}: resumed from its checkpoint of test {d['test']} (step {d['step']})"]
            if d.get("other_machine"):
                lines.append(f"{key}: {d['other_machine']}")
            for line in lines:
                if self.enabled:
                    self.progress.console.print(line)
                else:
                    say(line)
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
        """Stop drawing (the bars stay on screen)."""
        if self.enabled:
            self.progress.stop()
