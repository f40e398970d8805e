"""Publishing finished runs: the form in which results are committed (``results/paper``,
``results/studies/<name>``) and read back on a fresh clone.

A published run folder holds what the report, the figures, ``evaluate`` and ``video`` need, and
nothing a resume needs: ``config.json``, ``evals.csv``, ``DONE``, ``target.pt`` (the final
target network, bfloat16 weights only), ``machines.csv`` (where each part of the run ran) and
the per-step logs compressed (``train.csv.xz``, ``trajectories.csv.xz``, ``probe.csv.xz``); a
method folder's ``eval-<track>-trajectories.csv`` is compressed the same way. ``checkpoint.pt``
(the replay memory) stays where it is and is ignored by git. A published run still counts as
finished for ``run`` and ``study``: they skip it.

A study's run (``<study>/<cell>/<method>/seed-<k>``, the study folder holding study.toml)
publishes its per-step test-run log, ``trajectories.csv.xz``, only for the method whose steps a
study report reads (:data:`STUDY_TRAJECTORY_METHODS`: C7's); the others' stay on disk, compressed,
out of the list of files (about 0.1 MB a run, 8 MB of the 80 MB for the studies of 2026-12).

A seed folder may be a symbolic link to a finished run elsewhere: a study cell whose run is, config
for config, another cell's (``scripts/studies.sh`` links it rather than training it twice). Git
stores the link; the run is published where it lives, and both go in the list of files.

Publishing is done in place and changes no number: each compressed file is read back and
compared with the plain one before the plain one goes.
"""

from __future__ import annotations

import lzma
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from dqnrobot import layout
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.files import atomic_write_bytes
from dqnrobot.experiment.saved_state import save_target_network

#: The per-step logs of a run that are published compressed (the small ones stay plain).
COMPRESSED_LOGS = (layout.TRAIN_CSV, layout.TRAJECTORIES_CSV, layout.PROBE_CSV)
#: The methods whose per-step test-run logs a study publishes: C7 reads (d)'s steps
#: (analysis/experiment2.py's ANALYSED_METHOD); no study report reads another's.
STUDY_TRAJECTORY_METHODS = ("method-d",)
_EVAL_TRAJECTORIES = re.compile(r"^eval-.+-trajectories\.csv$")
_SEED_DIR = re.compile(r"^seed-\d+$")


@dataclass
class Published:
    """What :func:`publish` did.

    Attributes:
        runs: the finished run folders, now in published form.
        unfinished: run folders without DONE, left as they are.
        links: seed folders that are links to a finished run elsewhere.
        files: every file a commit of the published runs needs.
    """

    runs: list[Path] = field(default_factory=list)
    unfinished: list[Path] = field(default_factory=list)
    links: list[Path] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)


def compress_file(path: Path) -> Path:
    """Replace ``path`` by its compressed twin (``path.xz``), checked by reading it back.

    Returns:
        The compressed file.
    """
    data = path.read_bytes()
    packed = lzma.compress(data, preset=9)
    if lzma.decompress(packed) != data:  # pragma: no cover - lzma itself is checked upstream
        raise DqnRobotError(f"compressing {path} did not give the file back; it is left as is")
    twin = layout.compressed(path)
    atomic_write_bytes(twin, packed)
    path.unlink()
    return twin


def _target_from_model(rdir: Path) -> None:
    # A run made before target.pt existed has its networks only in model.pt.
    import torch

    old = rdir / layout.MODEL_PT
    try:
        state = torch.load(old, map_location="cpu", weights_only=True)["target"]
    except Exception as e:  # a truncated or foreign file: one line naming it
        raise DqnRobotError(f"cannot read the target network of {old}: {e}") from None
    save_target_network(rdir / layout.TARGET_PT, state)


def publish_run(rdir: Path) -> list[Path]:
    """Put one finished run folder in published form.

    Returns:
        The run's published files.

    Raises:
        DqnRobotError: when the run has no DONE, or no network to publish.
    """
    rdir = Path(rdir)
    if not layout.is_done(rdir):
        raise DqnRobotError(f"{rdir} is not finished (no {layout.DONE}); nothing to publish")
    if not (rdir / layout.TARGET_PT).is_file():
        if not (rdir / layout.MODEL_PT).is_file():
            raise DqnRobotError(f"{rdir} has {layout.DONE} but no {layout.TARGET_PT}")
        _target_from_model(rdir)
    for name in COMPRESSED_LOGS:
        if (rdir / name).is_file():
            compress_file(rdir / name)
    names = (
        layout.CONFIG_JSON,
        layout.EVALS_CSV,
        layout.MACHINES_CSV,
        layout.TARGET_PT,
        layout.DONE,
    )
    files = [rdir / n for n in names]
    logs: tuple[str, ...] = COMPRESSED_LOGS
    if _in_study(rdir) and rdir.parent.name not in STUDY_TRAJECTORY_METHODS:
        logs = tuple(n for n in logs if n != layout.TRAJECTORIES_CSV)
    files += [layout.compressed(rdir / n) for n in logs]
    return [f for f in files if f.is_file()]


def _in_study(rdir: Path) -> bool:
    """Whether a run folder is a study cell's (``<study>/<cell>/<method>/seed-<k>``)."""
    parents = Path(os.path.abspath(rdir)).parents
    return len(parents) > 2 and (parents[2] / "study.toml").is_file()


def _seed_folders(results: Path) -> tuple[list[Path], list[Path]]:
    """The run folders under ``results`` and, apart, the seed folders that are symbolic links
    (not walked into: a linked run is published where it lives)."""
    runs: list[Path]
    links: list[Path]
    runs, links = [], []
    found = [results] + [Path(root) / d for root, dirs, _ in os.walk(results) for d in dirs]
    for path in found:  # os.walk's default: links to folders are listed, not followed
        if _SEED_DIR.match(path.name) and (path / layout.CONFIG_JSON).is_file():
            (links if path.is_symlink() else runs).append(path)
    return sorted(runs), sorted(links)


def publish(results: Path) -> Published:
    """Publish every finished run under ``results``: a results directory, a study's folder (its
    cells) or any folder above them. Unfinished runs are left alone and listed.

    Args:
        results: the folder to walk.

    Raises:
        DqnRobotError: when ``results`` is not a directory.
    """
    results = Path(results)
    if not results.is_dir():
        raise DqnRobotError(f"results directory not found: {results}")
    out = Published()
    run_dirs, links = _seed_folders(results)
    for link in links:
        if not layout.is_done(link):
            out.unfinished.append(link)
            continue
        # The link's own path (relative links stay relative), so that git can add both.
        target = Path(os.path.normpath(link.parent / os.readlink(link)))
        out.files += [link, *publish_run(target)]
        out.links.append(link)
    for rdir in run_dirs:
        if not layout.is_done(rdir):
            out.unfinished.append(rdir)
            continue
        out.files += publish_run(rdir)
        out.runs.append(rdir)
    # A method folder of linked runs only holds its own Experiment-2 files (or links to them).
    method_dirs = sorted({r.parent for r in out.runs} | {link.parent for link in out.links})
    for mdir in method_dirs:
        for path in sorted(mdir.iterdir()):
            if _EVAL_TRAJECTORIES.match(path.name) and not path.is_symlink():
                compress_file(path)
        for path in sorted(mdir.iterdir()):
            if path.name.startswith("eval-") and path.is_file():
                out.files.append(path)
                if path.is_symlink():
                    # Another cell's evaluation of the same runs: git needs the file it names.
                    out.files.append(Path(os.path.normpath(mdir / os.readlink(path))))
    # What the analysis wrote from them: REPORT.md, or a study's STUDY.md and its file.
    for pattern in ("README.md", "REPORT.md", "STUDY.md", "study.toml", "figures/*.png"):
        out.files += sorted(results.glob(pattern))
    out.files = list(dict.fromkeys(out.files))  # a linked run may be under ``results`` too
    return out
