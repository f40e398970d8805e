"""The results layout: where a run's files live, their names and columns, and finding runs.

The one owner of the layout: the experiment writes it, the analysis reads it, and both import
it from here (docs/ARCHITECTURE.md, "Results layout")::

    <results>/<method>/seed-<k>/
        config.json        the exact config the run ran with (sealed by a digest)
        evals.csv          one row per test run (the paper's curve)
        probe.csv          one row per test start per test (beyond the paper)
        train.csv          one row per learning episode
        trajectories.csv   one row per step of every test run
        target.pt          the final target network: weights only, bfloat16, compressed
        model.pt           every network in float32: online, target, best target (never published)
        checkpoint.pt      everything a resume needs, replay memory included (never published)
        machines.csv       one row per process that trained the run: where each part ran
        events.out.tfevents.dqnrobot   the live curves, with --tensorboard (never published)
        DONE               written last
    <results>/<method>/eval-<track>.csv (+ eval-<track>-trajectories.csv, Experiment 2)

A *published* run (``dqnrobot publish``, the folders under ``results/paper`` and
``results/studies``) keeps the big per-step logs compressed, ``<name>.csv.xz``; every reader
finds a file through :func:`stored`, which takes the plain file or its compressed twin.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dqnrobot.errors import DqnRobotError

CONFIG_JSON = "config.json"
EVALS_CSV = "evals.csv"
TRAIN_CSV = "train.csv"
TRAJECTORIES_CSV = "trajectories.csv"
PROBE_CSV = "probe.csv"
TARGET_PT = "target.pt"
MODEL_PT = "model.pt"
CHECKPOINT_PT = "checkpoint.pt"
DONE = "DONE"
MACHINES_CSV = "machines.csv"
#: The run's TensorBoard event file (``dqnrobot run --tensorboard``, experiment/live.py): a fixed
#: name, so a resume cuts it back like a CSV log and the Ray backend syncs it like one.
EVENTS_FILE = "events.out.tfevents.dqnrobot"
#: The suffix of a published, compressed file (pandas reads it by the suffix).
COMPRESSED = ".xz"

EVALS_COLUMNS = (
    "test",
    "step",
    "reward",
    "steps",
    "collided",
    "reuse_fired",
    "start_index",
    "wall_time",
)
#: One row per test start per test (the probe, experiment/probe.py).
PROBE_COLUMNS = (
    "test",
    "step",
    "start_index",
    "reward",
    "steps",
    "collided",
    "far_share",
    "seconds",
)
TRAIN_COLUMNS = (
    "episode",
    "step",
    "steps",
    "return",
    "collisions",
    "mean_loss",
    "mean_max_q",
    "wall_time",
)
Q_COLUMNS = ("q0", "q1", "q2", "q3")
TRAJECTORY_COLUMNS = (
    "test",
    "start_index",
    "t",
    "x",
    "y",
    "heading",
    "action",
    "reward",
    "collided",
    "min_sensor",
    *Q_COLUMNS,
)
#: One row per process that trained the run (experiment/machines.py): the step it began at and
#: what computed it.
MACHINE_COLUMNS = ("step", "arch", "cpu", "features", "torch", "engine")
#: Decimals of a trajectory row's pose (m, rad) and minimum sensor reading (m): a tenth of a
#: millimetre (0.1 mrad), far finer than anything drawn or tested (the robot moves 5 cm a step);
#: 4 rather than 6 cuts a compressed trajectories file by a fifth, for the 60 MB of results.
TRAJECTORY_DECIMALS = 4
#: Decimals of a wall time (s) in a train log: a millisecond (full float64 digits of a clock
#: reading are noise, and they made a third of a compressed train log).
WALL_TIME_DECIMALS = 3


def as_float32(value: float) -> float:
    """A float32 quantity (a Q-value, a mean loss) as the logs keep it: the shortest decimal that
    reads back as the same float32.

    Lossless at the network's precision, and order-preserving (an action is still the argmax of
    its logged Q-values), while a float32 printed as a float64 carries 16-17 digits of which
    the last 8 are noise. The value returned is the one written, so a row in memory equals the
    row read back.
    """
    return float(np.format_float_positional(np.float32(value), unique=True))


#: Experiment 2's summary, one row per (seed, start).
EVAL_COLUMNS = (
    "seed",
    "start_index",
    "reward",
    "steps",
    "collided",
    "far_share",
    "left_turns",
    "right_turns",
)
#: Per-step rows of an Experiment-2 rollout: the trajectories.csv columns, with ``seed`` first
#: (the ``test`` column holds -1: these steps belong to no test run of the training).
EVAL_TRAJECTORY_COLUMNS = ("seed", *TRAJECTORY_COLUMNS)
#: The rows of eval-<track>-trajectories.csv belong to no test run of the training.
EVAL_TEST = -1

_SEED_DIR = re.compile(r"^seed-(\d+)$")


def run_dir(out: Path, method: str, seed: int) -> Path:
    """The folder of one (method, seed) run.

    Args:
        out: the results directory (``--out``).
        method: the results-folder name of the method (``method-d``).
        seed: the seed, >= 0.
    """
    return Path(out) / method / f"seed-{seed}"


def lock_path(rdir: Path) -> Path:
    """The lock file of a run folder; beside it, not inside, so the folder can be moved aside."""
    return Path(rdir).parent / f".{Path(rdir).name}.lock"


def is_done(rdir: Path) -> bool:
    """True when the run in ``rdir`` finished (its DONE marker exists)."""
    return (Path(rdir) / DONE).is_file()


def compressed(path: Path) -> Path:
    """The published, compressed twin of a file: ``train.csv`` -> ``train.csv.xz``."""
    path = Path(path)
    return path.with_name(path.name + COMPRESSED)


def stored(path: Path) -> Path:
    """The file a reader opens for ``path``: ``path`` itself, else its published twin
    ``path.xz``, else ``path`` (so that the reader's error names the plain file)."""
    path = Path(path)
    if path.is_file():
        return path
    twin = compressed(path)
    return twin if twin.is_file() else path


def track_stem(track: str) -> str:
    """The name a course takes in file names: ``concave`` or the stem of a course file path."""
    return Path(track).stem


def eval_paths(results: Path, method: str, track: str) -> tuple[Path, Path]:
    """``(eval-<track>.csv, eval-<track>-trajectories.csv)`` of one method."""
    stem = track_stem(track)
    d = Path(results) / method
    return d / f"eval-{stem}.csv", d / f"eval-{stem}-trajectories.csv"


@dataclass(frozen=True)
class Run:
    """One training run found on disk.

    Attributes:
        method: the method folder name (``method-d``).
        seed: the seed number ``k`` of ``seed-<k>``.
        path: the run folder.
        meta: the parsed ``config.json`` (``method``, ``seed``, ``version``, ``protocol``,
            ``config``).
    """

    method: str
    seed: int
    path: Path
    meta: dict[str, Any] = field(repr=False)

    @property
    def config(self) -> dict[str, Any]:
        """Every Config key of the run (the ``config`` object of config.json)."""
        return self.meta.get("config", {})

    @property
    def done(self) -> bool:
        """True when the run finished (its DONE marker exists)."""
        return is_done(self.path)

    def file(self, name: str) -> Path:
        """The file a reader opens for one of the run's files (:func:`stored`), e.g.
        ``run.file("train.csv")``, which is ``train.csv.xz`` in a published run."""
        return stored(self.path / name)


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DqnRobotError(f"malformed JSON in {path}: {e.msg} (line {e.lineno})") from None
    except OSError as e:
        raise DqnRobotError(f"cannot read {path}: {e.strerror}") from None
    if not isinstance(data, dict):
        raise DqnRobotError(f"{path} must hold a JSON object")
    return data


def find_runs(results: Path, finished: bool = False) -> list[Run]:
    """Every ``<method>/seed-<k>/`` folder under ``results`` that has a config.json, sorted.

    Args:
        results: the results directory.
        finished: only the runs that finished (DONE).

    Raises:
        DqnRobotError: when ``results`` is not a directory.
    """
    results = Path(results)
    if not results.is_dir():
        raise DqnRobotError(f"results directory not found: {results}")
    runs = []
    for method_dir in sorted(p for p in results.iterdir() if p.is_dir()):
        for seed_dir in method_dir.iterdir():
            m = _SEED_DIR.match(seed_dir.name)
            if m and (seed_dir / CONFIG_JSON).is_file() and (is_done(seed_dir) or not finished):
                meta = _read_json(seed_dir / CONFIG_JSON)
                runs.append(Run(method_dir.name, int(m.group(1)), seed_dir, meta))
    return sorted(runs, key=lambda r: (r.method, r.seed))
