"""Which machines trained a run: ``machines.csv``, one row per process that trained it.

The CPU engines' sums follow the CPU: oneDNN and MKL pick AVX2, AVX-512 or NEON kernels when they
run, and their orders of sums differ. The same seed of the same config on the fp32-fast engine
gave another reward at its first test on a 2-core AMD EPYC (AVX2) than on an Intel Ice Lake Xeon
(AVX-512): results/reference/fp32-fast/method-a/seed-0 against the world study's
world-ours/method-a/seed-0 (280 against 90, 2026-12-22). A run that is killed and resumed on
another kind of machine is still a run of its config, trained by the same algorithm, but not the
run an uninterrupted one on either machine gives. This file says where each part ran, and a
resume on another machine says so in one line (:func:`record_machine`'s return).
"""

from __future__ import annotations

import csv
import platform
from pathlib import Path
from typing import Any

import torch

from dqnrobot import layout
from dqnrobot.agent.engine.cpuinfo import cpu_features, cpu_identity
from dqnrobot.experiment.files import CsvLog


def this_machine(engine: dict[str, Any]) -> dict[str, str]:
    """This process's row of machines.csv, but its step: what decides the run's bits here.

    Args:
        engine: config.json's ``"engine"`` (``learner.engine.describe()``): its name, how the
            update is computed and which kernels run.
    """
    features = cpu_features()
    return {
        "arch": platform.machine(),
        "cpu": cpu_identity(),
        "features": "+".join(name for name, present in features.items() if present),
        "torch": torch.__version__,
        "engine": " ".join(
            [
                str(engine.get("name", "?")),
                str(engine.get("update", "?")),
                *engine.get("kernels", []),
            ]
        ),
    }


def machines_of(run_dir: Path) -> list[dict[str, str]]:
    """The rows of a run's machines.csv (empty for a run made before the file existed)."""
    path = Path(run_dir) / layout.MACHINES_CSV
    if not path.is_file():
        return []
    with path.open(encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def record_machine(run_dir: Path, step: int, engine: dict[str, Any]) -> str | None:
    """Append this process's row to the run's machines.csv.

    Args:
        run_dir: the run folder (its config.json written, its logs cut back to the checkpoint).
        step: the step this process begins training at (0 for a fresh run).
        engine: what computes the networks here (see :func:`this_machine`).

    Returns:
        None, or for a run resumed on another machine than the one its last part ran on, one line
        that says what differs.
    """
    here = this_machine(engine)
    before = machines_of(run_dir)
    log = CsvLog(Path(run_dir) / layout.MACHINES_CSV, layout.MACHINE_COLUMNS)
    try:
        log.append([{"step": step, **here}])
    finally:
        log.close()
    if not before:
        return None
    last = before[-1]
    differ = [c for c in layout.MACHINE_COLUMNS[1:] if last.get(c) != here[c]]
    if not differ:
        return None
    what = "; ".join(f"{c} {last.get(c)!r} -> {here[c]!r}" for c in differ)
    return (
        f"resumes at step {step:,} on another machine than its last part ran on ({what}): the "
        f"engine's sums follow the machine, so from here the run is not the one an uninterrupted "
        f"run on either gives ({layout.MACHINES_CSV} records where each part ran)"
    )


def trained_on(run_dirs: list[Path]) -> str:
    """Which CPUs trained these runs, for a report: each CPU with its count of runs, a run resumed
    on another CPU counted as "several CPUs", a run made before machines.csv as "not recorded".

    Args:
        run_dirs: the run folders (finished ones, for a report).

    Returns:
        "-" for no runs, else e.g. ``"AMD EPYC (family 26 model 2) x 8; not recorded x 1"``, the
        CPUs by name, then the two kinds of run whose CPU is not one name.
    """
    counts: dict[str, int] = {}
    for run_dir in run_dirs:
        cpus = {row.get("cpu", "?") for row in machines_of(run_dir)}
        key = "not recorded" if not cpus else cpus.pop() if len(cpus) == 1 else "several CPUs"
        counts[key] = counts.get(key, 0) + 1
    unnamed = ["several CPUs", "not recorded"]
    order = sorted(set(counts) - set(unnamed)) + [k for k in unnamed if k in counts]
    return "; ".join(f"{k} x {counts[k]}" for k in order) or "-"
