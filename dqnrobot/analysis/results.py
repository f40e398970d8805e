"""Reading the results tree (its layout: :mod:`dqnrobot.layout`) into pandas tables.

Everything the figures and the report show is read through this module, so a malformed or
missing file fails here with one clear :class:`DqnRobotError` line instead of a pandas traceback.
A published run's compressed logs (``train.csv.xz``) read like the plain files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.files import atomic_write_text as _store_write_text
from dqnrobot.layout import (
    EVAL_COLUMNS,
    EVAL_TRAJECTORY_COLUMNS,
    EVALS_COLUMNS,
    EVALS_CSV,
    PROBE_COLUMNS,
    PROBE_CSV,
    Q_COLUMNS,
    TRAIN_COLUMNS,
    TRAIN_CSV,
    TRAJECTORIES_CSV,
    TRAJECTORY_COLUMNS,
    Run,
    eval_paths,
    find_runs,
    stored,
)

#: How the paper names the methods (§6.1.1); e and f are this project's additions.
METHOD_LABELS = {
    "method-a": "(a) DQN, body not visible",
    "method-b": "(b) DQN, body visible",
    "method-c": "(c) best-target reuse",
    "method-d": "(d) best-target reuse + Profit Sharing",
    "method-e": "(e) (d) + Double DQN",
    "method-f": "(f) (d), Profit Sharing only early",
    "method-g": "(g) (c), reuse judged on the probe",
}


def method_label(method: str) -> str:
    """The display name of a method folder: the paper's wording for a–d, ours for e–g, else
    the folder name."""
    return METHOD_LABELS.get(method, method)


def require_runs(results: Path, finished: bool = False) -> list[Run]:
    """Like :func:`find_runs`, but an empty tree is a user-facing error."""
    runs = find_runs(results, finished)
    if not runs:
        raise DqnRobotError(
            f"no runs under {results} (expected {results}/<method>/seed-<k>/config.json); "
            "train first with `dqnrobot run <method>`"
        )
    return runs


def analysed_runs(results: Path) -> list[Run]:
    """The runs the report and the figures analyse: the finished ones, or, while none has
    finished yet, every run (a tree still training gets a report of what is there).

    A run still training beside finished ones (a later method being added) is left out, so the
    report of the finished runs does not change while it trains.

    Raises:
        DqnRobotError: when ``results`` holds no runs.
    """
    runs = require_runs(results)
    done = [r for r in runs if r.done]
    return done or runs


def methods_of(runs: list[Run]) -> list[str]:
    """The method names of ``runs``, in display order (a, b, c, d, then the rest by name)."""
    names = {r.method for r in runs}
    known = [m for m in METHOD_LABELS if m in names]
    return known + sorted(names - set(known))


def read_csv(path: Path, columns: tuple[str, ...]) -> pd.DataFrame:
    """Read one results CSV and check that it has ``columns``.

    Args:
        path: the CSV file.
        columns: the columns the contract promises; extra columns are kept.

    Raises:
        DqnRobotError: when the file is missing, unreadable, or lacks a column.
    """
    try:
        df = pd.read_csv(path)
    except FileNotFoundError:
        raise DqnRobotError(f"missing results file: {path}") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise DqnRobotError(f"malformed CSV {path}: {str(e).splitlines()[0]}") from None
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise DqnRobotError(f"{path} lacks columns: {', '.join(missing)}")
    for col in ("collided", "reuse_fired"):
        # Written by Python's csv module as True/False, by pandas as True/False or 1/0: one dtype.
        if col in df.columns:
            df[col] = _as_bool(df[col], path, col)
    return df


def _as_bool(s: pd.Series, path: Path, col: str) -> pd.Series:
    if s.dtype == bool:
        return s
    mapping = {"true": True, "false": False, "1": True, "0": False, "1.0": True, "0.0": False}
    out = s.astype(str).str.strip().str.lower().map(mapping)
    if out.isna().any():
        bad = s[out.isna()].iloc[0]
        raise DqnRobotError(f"{path}: column {col} holds {bad!r}, expected True/False")
    return out.astype(bool)


def _load_per_run(runs: list[Run], name: str, columns: tuple[str, ...]) -> pd.DataFrame:
    frames = []
    for run in runs:
        path = run.file(name)
        if not path.is_file():
            continue
        df = read_csv(path, columns)
        df.insert(0, "seed", run.seed)
        df.insert(0, "method", run.method)
        frames.append(df)
    if not frames:
        return pd.DataFrame(columns=["method", "seed", *columns])
    return pd.concat(frames, ignore_index=True)


def load_evals(runs: list[Run]) -> pd.DataFrame:
    """All evals.csv rows with ``method``, ``seed`` and ``test_number`` (1, 2, ... per run).

    ``test_number`` is the rank of ``test`` within a run, so the analysis does not depend on
    whether the loop counts tests from 0 or 1; the paper's Fig. 8 counts from 1.
    """
    df = _load_per_run(runs, EVALS_CSV, EVALS_COLUMNS)
    if len(df):
        df = df.sort_values(["method", "seed", "test"], kind="stable").reset_index(drop=True)
        df["test_number"] = df.groupby(["method", "seed"])["test"].rank(method="dense").astype(int)
    else:
        df["test_number"] = pd.Series(dtype=int)
    return df


def load_train(runs: list[Run]) -> pd.DataFrame:
    """All train.csv rows with ``method`` and ``seed`` columns."""
    return _load_per_run(runs, TRAIN_CSV, TRAIN_COLUMNS)


def load_trajectories(runs: list[Run]) -> pd.DataFrame:
    """All trajectories.csv rows with ``method``, ``seed`` and ``v`` = max_a Q(s, a)."""
    df = _load_per_run(runs, TRAJECTORIES_CSV, TRAJECTORY_COLUMNS)
    df["v"] = df[list(Q_COLUMNS)].max(axis=1) if len(df) else pd.Series(dtype=float)
    return df


def reversal_starts(track: str) -> tuple[int, ...]:
    """Test starts of a course that only reversing survives (``world/reversal.py``).

    Args:
        track: a course name or file.
    """
    from dqnrobot.world.reversal import starts_needing_reversal
    from dqnrobot.world.track import load_track

    return starts_needing_reversal(load_track(track))


def load_probe(runs: list[Run]) -> pd.DataFrame:
    """All probe.csv rows with ``method``, ``seed``, ``test_number`` (as in :func:`load_evals`)
    and ``needs_reversal`` (the start is one that only reversing survives on the run's course)."""
    df = _load_per_run(runs, PROBE_CSV, PROBE_COLUMNS)
    probed = set(zip(df["method"], df["seed"], strict=True))
    rev = {
        (r.method, r.seed): set(reversal_starts(str(r.config.get("track", "figure8"))))
        for r in runs
        if (r.method, r.seed) in probed
    }
    keys = zip(df["method"], df["seed"], df["start_index"], strict=True)
    df["needs_reversal"] = [s in rev[(m, k)] for m, k, s in keys]
    if df.empty:
        df["test_number"] = pd.Series(dtype=int)
        return df
    df["test_number"] = df.groupby(["method", "seed"])["test"].rank(method="dense").astype(int)
    return df


def probe_scores(probe: pd.DataFrame) -> pd.DataFrame:
    """One row per (method, seed, test): the probe's low-noise summary of that test's network.

    Columns: ``method, seed, test, test_number, step``; ``reward``, ``steps`` and ``collided``
    (mean reward, mean steps and collision share over the starts that can be survived without
    reversing, the columns :func:`load_evals` has, so the same statistics apply);
    ``reversal_reward`` and ``reversal_collided`` (the same over the starts that need reversing).
    """
    cols = ["method", "seed", "test", "test_number", "step"]
    if probe.empty:
        return pd.DataFrame(
            columns=[*cols, "reward", "steps", "collided", "reversal_reward", "reversal_collided"]
        )
    keys = ["method", "seed", "test"]
    fwd = probe[~probe["needs_reversal"]].groupby(keys)
    out = probe.groupby(keys)[["test_number", "step"]].first()
    out["reward"] = fwd["reward"].mean()
    out["steps"] = fwd["steps"].mean()
    out["collided"] = fwd["collided"].mean()
    rev = probe[probe["needs_reversal"]].groupby(keys)
    out["reversal_reward"] = rev["reward"].mean()
    out["reversal_collided"] = rev["collided"].mean()
    return out.reset_index()


#: The columns in which two runs of the same computation differ: the clock (evals.csv's
#: ``wall_time``, probe.csv's ``seconds``), and what the readers add (the method, the seed).
CLOCK_COLUMNS = ("wall_time", "seconds")
_ADDED_COLUMNS = ("method", "seed", "test_number", "needs_reversal")


def _same_per_test(table: pd.DataFrame, x: str, y: str) -> pd.Series:
    """Per (seed, test_number) that either method has: whether the two runs' rows of that test
    in ``table`` (a per-test log) are the same, their clock aside."""
    keys = ["seed", "test_number"]
    if table.duplicated(["method", *keys]).any():
        keys.append("start_index")  # the probe: one row per start of a test
    values = [c for c in table.columns if c not in (*CLOCK_COLUMNS, *_ADDED_COLUMNS, *keys)]
    a, b = (table[table["method"] == m].set_index(keys)[values] for m in (x, y))
    a, b = a.align(b, join="outer")
    same = (a == b).all(axis=1)  # a row on one side only is NaN on the other: not the same
    return same.groupby(level=["seed", "test_number"]).all()


def repeated_tests(
    evals: pd.DataFrame, probe: pd.DataFrame | None, x: str, y: str
) -> dict[int, int]:
    """Per seed that both methods ran: over how many first tests the run of ``x`` repeats the
    run of ``y`` row for row, its clock aside (evals.csv and, where both runs have one,
    probe.csv). Two methods whose configs differ in a switch that has not acted yet (Profit
    Sharing switched off after test 20, a best-target reuse that never fires) compute the same
    run up to then: a comparison over those tests compares a run with itself.

    Args:
        evals: :func:`load_evals` of the runs (with ``test_number``).
        probe: :func:`load_probe` of the runs, or None.
        x: one method.
        y: the other.

    Returns:
        {seed: the number of first tests whose rows agree}, for the seeds both methods ran.
    """
    seeds = sorted(
        set(evals.loc[evals["method"] == x, "seed"]) & set(evals.loc[evals["method"] == y, "seed"])
    )
    if not seeds:
        return {}
    same = _same_per_test(evals[evals["seed"].isin(seeds)], x, y)
    if probe is not None and not probe.empty:
        p = probe[probe["seed"].isin(seeds) & probe["method"].isin((x, y))]
        both = [s for s in seeds if p.loc[p["seed"] == s, "method"].nunique() == 2]
        if both:
            on_probe = _same_per_test(p[p["seed"].isin(both)], x, y)
            same = same & on_probe.reindex(same.index, fill_value=True)
    out = {}
    for seed in seeds:
        per_test = same.xs(seed, level="seed").sort_index().to_numpy(dtype=bool)
        out[int(seed)] = int(np.cumprod(per_test).sum())
    return out


def load_eval(results: Path, method: str, track: str) -> pd.DataFrame | None:
    """The Experiment-2 summary of one method on one course, or None when it was not run."""
    path = stored(eval_paths(results, method, track)[0])
    return read_csv(path, EVAL_COLUMNS) if path.is_file() else None


def load_eval_trajectories(results: Path, method: str, track: str) -> pd.DataFrame | None:
    """The Experiment-2 per-step rows (with ``v``) of one method on one course, or None."""
    path = stored(eval_paths(results, method, track)[1])
    if not path.is_file():
        return None
    df = read_csv(path, EVAL_TRAJECTORY_COLUMNS)
    df["v"] = df[list(Q_COLUMNS)].max(axis=1)
    return df


def atomic_write_text(text: str, path: Path) -> Path:
    """Write ``text`` to ``path`` atomically (the store's temp file + fsync + os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _store_write_text(path, text)
    return path
