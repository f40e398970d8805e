"""The paper's figures 6, 8, 9, 11, 12 and 13, and one beyond the paper (the probe's reward by
start and test), drawn from the results files only.

``plot_all(results)`` draws every figure the runs on disk allow into ``results/figures/`` (PNG and
PDF each) and prints one line for every figure it has to skip, naming the runs it needs.
Which trajectory each figure shows is fixed by rules, never picked by eye
(docs/choices/analysis.md):

- the seed shown is the lowest seed of the method that has the data (no cherry-picking);
- fig9 and the training-course half of fig12 prefer the Experiment-2 rollouts on the training
  course (``dqnrobot evaluate <method> --track figure8``), where every method starts from the same
  pose ``FIXED_START``; without them they fall back to each run's last test run (trajectories.csv),
  whose start was drawn at random, and say so in the panel title;
- fig13's situations are found on those rollouts by sensor and geometry conditions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import matplotlib

matplotlib.use("Agg")  # files only; never open a window (and work without a display)

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.gridspec import GridSpec  # noqa: E402

from dqnrobot.actions import NUM_ACTIONS, short_name  # noqa: E402
from dqnrobot.analysis import stats  # noqa: E402
from dqnrobot.analysis.experiment2 import ANALYSED_METHOD, TEST_COURSE  # noqa: E402
from dqnrobot.analysis.results import (  # noqa: E402
    analysed_runs,
    load_eval_trajectories,
    load_evals,
    load_probe,
    load_trajectories,
    method_label,
    methods_of,
    probe_scores,
    reversal_starts,
)
from dqnrobot.analysis.starts import STARTS_FIGURE, start_matrix  # noqa: E402
from dqnrobot.env import REWARD_FAR  # noqa: E402
from dqnrobot.layout import PROBE_CSV, Q_COLUMNS, Run, track_stem  # noqa: E402
from dqnrobot.world.camera import ray_segment_hits  # noqa: E402

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from dqnrobot.env import RobotEnv

#: The test start every method's path in fig9 / fig11 / fig12 begins from (index into the course's
#: ``test_starts``), when the Experiment-2 rollouts exist.
FIXED_START = 0
FIGURE_NAMES = (
    "fig6_camera",
    "fig8_rewards",
    "fig9_trajectories",
    "fig11_generalisation",
    "fig12_state_value",
    "fig13_q_values",
)
#: The figures beyond the paper's (REPORT.md shows them in their own sections).
BEYOND_FIGURE_NAMES = (STARTS_FIGURE,)
#: Look-ahead along the center line when deciding whether a bend is coming (metres). About two
#: robot lengths of travel per action times five actions: the horizon Profit Sharing uses (K = 5).
BEND_LOOKAHEAD = 0.45
#: A bend is a change of road direction of at least this much over the look-ahead (degrees).
BEND_MIN_DEG = 35.0
_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2")
_DPI = 150


class _Skip(Exception):
    """A figure cannot be drawn from the runs on disk; the message names what it needs."""


def _color(methods: list[str], method: str) -> str:
    return _COLORS[methods.index(method) % len(_COLORS)]


def _save(fig: Figure, out_dir: Path, name: str) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{name}.png", out_dir / f"{name}.pdf"]
    fig.savefig(paths[0], dpi=_DPI)
    fig.savefig(paths[1])
    return paths


# --- the course ----------------------------------------------------------------------------------


def _load_track(name: str) -> Any:
    from dqnrobot.world.track import load_track

    return load_track(name)


def _draw_course(ax: Any, track: Any) -> None:
    """The top-down floor picture with its walls, in metres (row 0 of ``floor`` is y = 0)."""
    w, h = track.arena
    ax.imshow(track.floor, origin="lower", extent=(0, w, 0, h), interpolation="nearest")
    segs = np.asarray(track.walls, dtype=float).reshape(-1, 2, 2)
    # ignore: LineCollection takes an (N, 2, 2) array; matplotlib's stubs say a Sequence
    ax.add_collection(LineCollection(segs, colors="black", linewidths=1.5))  # type: ignore[arg-type]
    ax.set_xlim(0, w)
    ax.set_ylim(0, h)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _draw_path(ax: Any, ep: pd.DataFrame, color: str, label: str | None = None) -> None:
    """One episode's path: start marker, line, heading arrow at the start, collision cross."""
    ax.plot(ep["x"], ep["y"], "-", color=color, lw=1.6, label=label)
    x0, y0, h0 = ep[["x", "y", "heading"]].iloc[0]
    ax.plot([x0], [y0], "o", color=color, ms=7, mec="white", mew=1.2)
    ax.annotate(
        "",
        xy=(x0 + 0.18 * np.cos(h0), y0 + 0.18 * np.sin(h0)),
        xytext=(x0, y0),
        arrowprops={"arrowstyle": "->", "color": color, "lw": 1.8},
    )
    hits = ep[ep["collided"]]
    if len(hits):
        ax.plot(
            hits["x"],
            hits["y"],
            "X",
            color="red",
            ms=11,
            mec="black",
            mew=0.8,
            label="collision" if label is None else None,
        )


def _episode_title(ep: pd.DataFrame) -> str:
    steps = len(ep)
    end = "collision" if ep["collided"].any() else "no collision"
    return f"{steps} steps, reward {ep['reward'].sum():.0f}, {end}"


# --- choosing the trajectories -----------------------------------------------------------------


@dataclass
class _Episode:
    """One chosen episode: its rows, where it came from (for titles), and its course."""

    rows: pd.DataFrame
    source: str
    track: str
    seed: int


def _training_track(runs: list[Run], method: str) -> str:
    tracks = {r.config.get("track", "figure8") for r in runs if r.method == method}
    return sorted(tracks)[0] if tracks else "figure8"


def _eval_episode(results: Path, method: str, track: str) -> _Episode | None:
    """The Experiment-2 rollout of the lowest seed from FIXED_START (or its lowest start)."""
    df = load_eval_trajectories(results, method, track)
    if df is None or df.empty:
        return None
    seed = int(df["seed"].min())
    d = df[df["seed"] == seed]
    start = FIXED_START if (d["start_index"] == FIXED_START).any() else int(d["start_index"].min())
    ep = d[d["start_index"] == start].sort_values("t")
    return _Episode(ep.reset_index(drop=True), f"seed {seed}, start {start}", track, seed)


def _last_test_episode(traj: pd.DataFrame, runs: list[Run], method: str) -> _Episode | None:
    """The last test run of the lowest seed that logged trajectories (random start)."""
    d = traj[traj["method"] == method]
    if d.empty:
        return None
    seed = int(d["seed"].min())
    d = d[d["seed"] == seed]
    last = int(d["test"].max())
    ep = d[d["test"] == last].sort_values("t")
    start = int(ep["start_index"].iloc[0])
    return _Episode(
        ep.reset_index(drop=True),
        f"seed {seed}, last test ({last}), start {start}",
        _training_track(runs, method),
        seed,
    )


def _training_episode(
    results: Path, runs: list[Run], traj: pd.DataFrame, method: str
) -> _Episode | None:
    track = _training_track(runs, method)
    return _eval_episode(results, method, track) or _last_test_episode(traj, runs, method)


# --- fig 6 -------------------------------------------------------------------------------------


def plot_camera(results: Path, runs: list[Run]) -> list[Path]:
    """Fig. 6: sample camera images of both mounts (drawn by world_figures.write_camera_sheet)."""
    from dqnrobot.analysis.world_figures import write_camera_sheet

    out = results / "figures"
    out.mkdir(parents=True, exist_ok=True)
    return [Path(write_camera_sheet(out / f"fig6_camera.{ext}")) for ext in ("png", "pdf")]


# --- fig 8 -------------------------------------------------------------------------------------


def reward_matrix(evals: pd.DataFrame, method: str) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(test numbers, rewards as seeds x tests with NaN where a run has not got there, seeds).

    Args:
        evals: :func:`dqnrobot.analysis.results.load_evals` of the runs.
        method: the method folder name.
    """
    d = evals[evals["method"] == method]
    table = d.pivot_table(index="seed", columns="test_number", values="reward", aggfunc="first")
    return table.columns.to_numpy(dtype=int), table.to_numpy(dtype=float), list(table.index)


def plot_rewards(results: Path, runs: list[Run]) -> list[Path]:
    """Fig. 8: accumulated test reward per test run: seeds thin, mean bold, 95 % bootstrap band
    (the paper's one test run per test); dashed, where the runs have a probe.csv, the probe's
    mean over the starts that need no reversing, with its band."""
    evals = load_evals(runs)
    if evals.empty:
        raise _Skip("needs runs with evals.csv (train with `dqnrobot run <method>`)")
    scores = probe_scores(load_probe(runs))
    methods = [m for m in methods_of(runs) if (evals["method"] == m).any()]
    n = len(methods)
    ncols = min(n, 4) if n != 5 else 3
    nrows = -(-n // ncols)
    fig = Figure(figsize=(4.2 * ncols, 3.3 * (nrows + 1.3)), layout="constrained")
    gs = GridSpec(nrows + 1, ncols, figure=fig, height_ratios=[1] * nrows + [1.3])
    overlay = fig.add_subplot(gs[nrows, :])
    axes: list[Axes] = []
    for i, method in enumerate(methods):
        ax = fig.add_subplot(gs[i // ncols, i % ncols], sharey=axes[0] if axes else None)
        axes.append(ax)
        x, values, seeds = reward_matrix(evals, method)
        color = _color(methods, method)
        mean, lo, hi = stats.pointwise_mean_ci(values)
        for row in values:
            ax.plot(x, row, "-", color=color, lw=0.7, alpha=0.35)
        ax.fill_between(x, lo, hi, color=color, alpha=0.25, lw=0, label="95 % bootstrap CI")
        ax.plot(x, mean, "-", color=color, lw=2.0, label=f"mean of {len(seeds)} seeds")
        ax.plot([], [], "-", color=color, lw=0.7, alpha=0.5, label="single seeds")
        if (scores["method"] == method).any():
            px, pvalues, _ = reward_matrix(scores, method)
            pmean, plo, phi = stats.pointwise_mean_ci(pvalues)
            ax.fill_between(px, plo, phi, color="0.3", alpha=0.15, lw=0)
            ax.plot(px, pmean, "--", color="0.15", lw=1.6, label="probe: mean over starts")
            overlay.plot(px, pmean, "--", color=color, lw=1.4)
        ax.set_title(method_label(method), fontsize=10)
        ax.set_xlabel("test run")
        ax.set_ylabel("accumulated reward")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
        overlay.fill_between(x, lo, hi, color=color, alpha=0.18, lw=0)
        overlay.plot(
            x, mean, "-", color=color, lw=2.0, label=f"{method_label(method)} ({len(seeds)} seeds)"
        )
    title = "all methods: mean over seeds with 95 % bootstrap CI"
    if not scores.empty:
        title += " (dashed: the probe)"
    overlay.set_title(title, fontsize=10)
    overlay.set_xlabel("test run")
    overlay.set_ylabel("accumulated reward")
    overlay.grid(alpha=0.3)
    overlay.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.suptitle("Fig. 8: accumulated reward in each test run", fontsize=12)
    return _save(fig, results / "figures", "fig8_rewards")


# --- fig 9 -------------------------------------------------------------------------------------


def plot_trajectories(results: Path, runs: list[Run]) -> list[Path]:
    """Fig. 9: each method's trained robot on the training course, collisions marked."""
    traj = load_trajectories(runs)
    methods = methods_of(runs)
    episodes = {m: _training_episode(results, runs, traj, m) for m in methods}
    episodes = {m: e for m, e in episodes.items() if e is not None}
    if not episodes:
        raise _Skip(
            "needs trajectories.csv in a run, or eval-figure8-trajectories.csv "
            "(`dqnrobot evaluate <method> --track figure8`)"
        )
    n = len(episodes)
    ncols = min(n, 4) if n != 5 else 3
    nrows = -(-n // ncols)
    fig = Figure(figsize=(4.0 * ncols, 4.9 * nrows), layout="constrained")
    for i, (method, ep) in enumerate(episodes.items()):
        ax = fig.add_subplot(nrows, ncols, i + 1)
        _draw_course(ax, _load_track(ep.track))
        _draw_path(ax, ep.rows, _color(methods, method))
        ax.set_title(
            f"{method_label(method)}\n{ep.source}\n{_episode_title(ep.rows)}", fontsize=8.5
        )
    same = all(
        e.source.endswith(f"start {FIXED_START}") and "last test" not in e.source
        for e in episodes.values()
    )
    how = "same start pose for every method" if same else "each run's last test run"
    fig.suptitle(
        f"Fig. 9: trajectories after learning ({how}; circle = start, X = collision)", fontsize=11
    )
    return _save(fig, results / "figures", "fig9_trajectories")


# --- fig 11 ------------------------------------------------------------------------------------


def plot_generalisation(results: Path, runs: list[Run]) -> list[Path]:
    """Fig. 11: the method-(d) networks, one panel per seed, from one start on the unseen course."""
    df = load_eval_trajectories(results, ANALYSED_METHOD, TEST_COURSE)
    if df is None or df.empty:
        raise _Skip(
            f"needs {ANALYSED_METHOD}/eval-{TEST_COURSE}-trajectories.csv "
            f"(`dqnrobot evaluate {ANALYSED_METHOD} --track {TEST_COURSE}`)"
        )
    track = _load_track(TEST_COURSE)
    seeds = sorted(int(s) for s in df["seed"].unique())
    has_fixed = (df["start_index"] == FIXED_START).any()
    start = FIXED_START if has_fixed else int(df["start_index"].min())
    ncols = min(len(seeds), 3)
    nrows = -(-len(seeds) // ncols)
    fig = Figure(figsize=(4.2 * ncols, 5.0 * nrows + 0.4), layout="constrained")
    for i, seed in enumerate(seeds):
        ax = fig.add_subplot(nrows, ncols, i + 1)
        _draw_course(ax, track)
        ep = df[(df["seed"] == seed) & (df["start_index"] == start)].sort_values("t")
        if ep.empty:
            ax.set_title(f"seed {seed}: no rollout from start {start}", fontsize=9)
            continue
        _draw_path(ax, ep, "#d62728")
        lefts = int((ep["action"] == 2).sum())
        rights = int((ep["action"] == 1).sum())
        ax.set_title(
            f"seed {seed}: {_episode_title(ep)}\nturns left {lefts}, right {rights}", fontsize=9
        )
    fig.suptitle(
        f"Fig. 11: {method_label(ANALYSED_METHOD)}\non the unseen {TEST_COURSE} course "
        f"(start {start}; circle = start, X = collision)",
        fontsize=11,
    )
    return _save(fig, results / "figures", "fig11_generalisation")


# --- fig 12 ------------------------------------------------------------------------------------


def plot_state_value(results: Path, runs: list[Run]) -> list[Path]:
    """Fig. 12: V(s) = max_a Q(s, a) along a trajectory on both courses, over time and as a map."""
    traj = load_trajectories([r for r in runs if r.method == ANALYSED_METHOD])
    episodes = [
        _training_episode(results, runs, traj, ANALYSED_METHOD),
        _eval_episode(results, ANALYSED_METHOD, TEST_COURSE),
    ]
    episodes = [e for e in episodes if e is not None]
    if not episodes:
        raise _Skip(
            f"needs {ANALYSED_METHOD} runs with trajectories.csv or "
            f"{ANALYSED_METHOD}/eval-{TEST_COURSE}-trajectories.csv"
        )
    allv = np.concatenate([e.rows[list(Q_COLUMNS)].max(axis=1).to_numpy() for e in episodes])
    vmin, vmax = float(np.min(allv)), float(np.max(allv))
    if vmin == vmax:
        vmin, vmax = vmin - 1.0, vmax + 1.0
    fig = Figure(figsize=(5.2 * len(episodes), 8.4), layout="constrained")
    path_axes = []
    for j, ep in enumerate(episodes):
        v = ep.rows[list(Q_COLUMNS)].max(axis=1).to_numpy()
        t = ep.rows["t"].to_numpy()
        ax = fig.add_subplot(2, len(episodes), j + 1)
        ax.plot(t, v, "-", color="#1f77b4", lw=1.4)
        hit = ep.rows["collided"].to_numpy()
        if hit.any():
            ax.plot(t[hit], v[hit], "X", color="red", ms=10, mec="black", label="collision")
            ax.legend(fontsize=8)
        ax.set_xlabel("step t")
        ax.set_ylabel("V(s) = max_a Q(s, a)")
        ax.grid(alpha=0.3)
        ax.set_title(f"{track_stem(ep.track)} course: {ep.source}", fontsize=9)
        ax2 = fig.add_subplot(2, len(episodes), len(episodes) + j + 1)
        path_axes.append(ax2)
        _draw_course(ax2, _load_track(ep.track))
        sc = ax2.scatter(
            ep.rows["x"], ep.rows["y"], c=v, cmap="viridis", vmin=vmin, vmax=vmax, s=14, zorder=3
        )
        if hit.any():
            ax2.plot(ep.rows["x"][hit], ep.rows["y"][hit], "X", color="red", ms=10, mec="black")
        ax2.set_title(f"path coloured by V(s) ({_episode_title(ep.rows)})", fontsize=9)
    fig.colorbar(sc, ax=path_axes, label="V(s)", shrink=0.8)
    fig.suptitle(
        f"Fig. 12: state value along the trajectory, {method_label(ANALYSED_METHOD)}", fontsize=11
    )
    return _save(fig, results / "figures", "fig12_state_value")


# --- fig 13 ------------------------------------------------------------------------------------


def ray_distance(x: float, y: float, heading: float, walls: np.ndarray) -> float:
    """Distance from (x, y) along ``heading`` to the nearest wall segment (inf when none): the
    camera's ray test (:func:`dqnrobot.world.camera.ray_segment_hits`) for one ray."""
    w = np.asarray(walls, dtype=float)
    t, u = ray_segment_hits(
        w[:, 0] - x,
        w[:, 1] - y,
        w[:, 2] - w[:, 0],
        w[:, 3] - w[:, 1],
        np.cos(heading),
        np.sin(heading),
    )
    hit = (t >= 0) & (u >= 0) & (u <= 1)
    return float(t[hit].min()) if hit.any() else float("inf")


def bend_ahead(
    x: float, y: float, heading: float, centerline: np.ndarray, lookahead: float = BEND_LOOKAHEAD
) -> float:
    """Signed change of road direction (radians, + = left/CCW) over ``lookahead`` metres ahead.

    The robot is placed at the nearest center-line point whose direction agrees with its heading
    (so the crossing of the "8" picks the right branch), and the road is followed in the direction
    the robot faces.
    """
    c = np.asarray(centerline, dtype=float)
    if len(c) > 2 and np.allclose(c[0], c[-1]):
        c = c[:-1]  # a closed polyline repeats its first point; a zero-length segment has no angle
    tang = np.roll(c, -1, axis=0) - c
    seg = np.hypot(tang[:, 0], tang[:, 1])
    ang = np.arctan2(tang[:, 1], tang[:, 0])
    hvec = np.array([np.cos(heading), np.sin(heading)])
    align = (tang @ hvec) / np.maximum(seg, 1e-12)
    dist = np.hypot(c[:, 0] - x, c[:, 1] - y)
    # Prefer points on a branch running roughly along the heading (either way round).
    dist = np.where(np.abs(align) > 0.5, dist, dist + 10.0)
    i = int(np.argmin(dist))
    forward = align[i] >= 0
    n = len(c)
    travelled, j, turn = 0.0, i, 0.0
    prev = ang[i] if forward else ang[(i - 1) % n] + np.pi
    while travelled < lookahead and n > 1:
        j = (j + 1) % n if forward else (j - 1) % n
        cur = ang[j] if forward else ang[(j - 1) % n] + np.pi
        turn += (cur - prev + np.pi) % (2 * np.pi) - np.pi
        travelled += seg[j] if forward else seg[(j - 1) % n]
        prev = cur
        if j == i:
            break
    return float(turn)


#: The situations of Fig. 13 and the rule that finds each: a function of the candidate rows'
#: columns ``min_sensor`` (from the run), ``front`` (ray to the wall straight ahead) and ``bend``.
SITUATIONS: tuple[tuple[str, str], ...] = (
    ("far from the wall", "largest minimum sensor reading"),
    ("near a wall", "smallest minimum sensor reading with the road ahead open"),
    ("facing a wall", "shortest distance to a wall straight ahead"),
    (
        "before a left bend",
        f"road turns >= {BEND_MIN_DEG:.0f} deg left within {BEND_LOOKAHEAD:.2f} m, away from walls",
    ),
    (
        "before a right bend",
        f"road turns >= {BEND_MIN_DEG:.0f} deg right within "
        f"{BEND_LOOKAHEAD:.2f} m, away from walls",
    ),
)


def find_situations(rows: pd.DataFrame) -> dict[str, int]:
    """Row labels of ``rows`` for each situation of :data:`SITUATIONS` that occurs in them.

    Args:
        rows: trajectory rows with ``min_sensor``, ``front`` (metres) and ``bend`` (radians).

    Each row is used at most once; a situation without a qualifying row is left out.
    """
    chosen: dict[str, int] = {}
    free = rows.copy()
    open_ahead = free["front"] > free["front"].median()
    away = free["min_sensor"] >= free["min_sensor"].median()
    rules: dict[str, Callable[[pd.DataFrame], pd.Series]] = {
        "far from the wall": lambda d: d["min_sensor"],
        "near a wall": lambda d: (
            -d["min_sensor"].where(open_ahead.reindex(d.index, fill_value=False))
        ),
        "facing a wall": lambda d: -d["front"],
        "before a left bend": lambda d: d["bend"].where(
            (d["bend"] >= np.radians(BEND_MIN_DEG)) & away.reindex(d.index, fill_value=False)
        ),
        "before a right bend": lambda d: (
            -d["bend"].where(
                (d["bend"] <= -np.radians(BEND_MIN_DEG)) & away.reindex(d.index, fill_value=False)
            )
        ),
    }
    for name, _ in SITUATIONS:
        score = rules[name](free).replace([np.inf, -np.inf], np.nan).dropna()
        if score.empty:
            continue
        idx = score.idxmax()
        chosen[name] = idx
        free = free.drop(index=idx)
    return chosen


def _situation_rows(results: Path, runs: list[Run]) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Candidate rows of the analysed method's trained network on both courses, with geometry."""
    d_runs = [r for r in runs if r.method == ANALYSED_METHOD]
    traj = load_trajectories(d_runs)
    parts = []
    train_track = _training_track(runs, ANALYSED_METHOD)
    for track in (train_track, TEST_COURSE):
        df = load_eval_trajectories(results, ANALYSED_METHOD, track)
        if df is not None and not df.empty:
            df = df[df["seed"] == df["seed"].min()].assign(track=track)
            parts.append(df)
    if not parts and not traj.empty:
        # No Experiment-2 rollouts: the test runs of the last fifth of training (a trained net).
        seed = traj["seed"].min()
        t = traj[traj["seed"] == seed]
        tests = sorted(t["test"].unique())
        keep = tests[-max(1, len(tests) // 5) :]
        parts.append(t[t["test"].isin(keep)].assign(track=train_track))
    if not parts:
        raise _Skip(
            f"needs {ANALYSED_METHOD} runs with trajectories.csv or eval-*-trajectories.csv"
        )
    rows = pd.concat(parts, ignore_index=True)
    tracks = {name: _load_track(name) for name in rows["track"].unique()}
    rows["front"] = [
        ray_distance(r.x, r.y, r.heading, tracks[r.track].walls) for r in rows.itertuples()
    ]
    rows["bend"] = [
        bend_ahead(r.x, r.y, r.heading, tracks[r.track].centerline) for r in rows.itertuples()
    ]
    return rows, tracks


def _camera_image(run: Run | None, track: Any, x: float, y: float, heading: float) -> np.ndarray:
    from dqnrobot.experiment.envs import make_run_env

    # The run's own camera (mount, geometry, center line), noise-free.
    cfg = {k: v for k, v in (run.config if run is not None else {}).items() if k != "camera_noise"}
    env = make_run_env(cfg, 1, track=track)
    return cast("RobotEnv", env.unwrapped).camera.render(x, y, heading)


def plot_q_values(results: Path, runs: list[Run]) -> list[Path]:
    """Fig. 13: camera image above the Q(s, a) bars, for situations found automatically."""
    rows, tracks = _situation_rows(results, runs)
    chosen = find_situations(rows)
    if not chosen:
        raise _Skip("no situation of Fig. 13 occurs on the available trajectories")
    missing = [name for name, _ in SITUATIONS if name not in chosen]
    run = next((r for r in runs if r.method == ANALYSED_METHOD), None)
    n = len(chosen)
    fig = Figure(figsize=(2.9 * n, 5.6), layout="constrained")
    gs = GridSpec(2, n, figure=fig, height_ratios=[1, 1.6])
    qmin = min(rows.loc[list(chosen.values()), list(Q_COLUMNS)].min().min(), 0.0)
    qmax = max(rows.loc[list(chosen.values()), list(Q_COLUMNS)].max().max(), 0.0)
    pad = 0.08 * (qmax - qmin or 1.0)
    for j, (name, idx) in enumerate(chosen.items()):
        r = rows.loc[idx]
        ax_img = fig.add_subplot(gs[0, j])
        img = _camera_image(run, tracks[r["track"]], r["x"], r["y"], r["heading"])
        ax_img.imshow(img, interpolation="nearest")
        ax_img.set_xticks([])
        ax_img.set_yticks([])
        ax_img.set_title(f"{name}\n{track_stem(r['track'])}, t = {int(r['t'])}", fontsize=9)
        ax = fig.add_subplot(gs[1, j])
        q = r[list(Q_COLUMNS)].to_numpy(dtype=float)
        colors = ["#2ca02c" if v == q.max() else "#7f7f7f" for v in q]
        ax.bar(range(4), q, color=colors)
        ax.axhline(0, color="black", lw=0.8)
        ax.set_xticks(
            range(NUM_ACTIONS), [short_name(a) for a in range(NUM_ACTIONS)], rotation=30, fontsize=8
        )
        ax.set_ylim(qmin - pad, qmax + pad)
        ax.set_ylabel("Q(s, a)" if j == 0 else "")
        ax.set_title(
            f"min sensor {r['min_sensor']:.2f} m\nwall ahead {r['front']:.2f} m, "
            f"bend {np.degrees(r['bend']):+.0f} deg",
            fontsize=8,
        )
        ax.grid(axis="y", alpha=0.3)
    note = f" (not found: {', '.join(missing)})" if missing else ""
    fig.suptitle(
        f"Fig. 13: action values Q(s, a) of {method_label(ANALYSED_METHOD)} in several "
        f"situations; green = greedy action{note}",
        fontsize=10,
    )
    return _save(fig, results / "figures", "fig13_q_values")


# --- beyond the paper: reward by start and test ---------------------------------------------


def plot_starts(results: Path, runs: list[Run]) -> list[Path]:
    """The probe's reward of every test's network from every test start, mean over seeds, one
    heat map per method (rows tests, columns starts); the starts only reversing survives are
    marked, since their columns are the wall, not the network."""
    probed = [r for r in runs if r.file(PROBE_CSV).is_file()]
    if not probed:
        raise _Skip("needs runs with probe.csv (train with the probe on)")
    probe = load_probe(probed)
    methods = methods_of(probed)
    tracks = {str(r.config.get("track", "figure8")) for r in probed}
    rev = set(reversal_starts(tracks.pop())) if len(tracks) == 1 else set()
    ncols = min(len(methods), 4) if len(methods) != 5 else 3
    nrows = -(-len(methods) // ncols)
    fig = Figure(figsize=(4.0 * ncols + 1.0, 4.2 * nrows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    best = float(REWARD_FAR * max(int(r.config.get("test_max_steps", 0)) for r in probed))
    image = None
    for ax, method in zip(axes, methods, strict=False):
        mats = [start_matrix(probe, method, r.seed) for r in probed if r.method == method]
        mean = pd.concat(mats).groupby(level=0).mean().sort_index()
        if mean.empty:  # no test probed from every start yet
            ax.set_title(f"{method_label(method)}: no complete test", fontsize=9)
            continue
        image = ax.imshow(
            mean.to_numpy(dtype=float),
            aspect="auto",
            origin="lower",
            cmap="viridis",
            vmin=min(0.0, float(np.nanmin(mean.to_numpy()))),
            vmax=best if best > 0 else None,
            extent=(-0.5, mean.shape[1] - 0.5, mean.index.min() - 0.5, mean.index.max() + 0.5),
        )
        starts = list(mean.columns)
        ax.set_xticks(range(len(starts)), [str(s) for s in starts], fontsize=6)
        for tick, s in zip(ax.get_xticklabels(), starts, strict=True):
            if s in rev:
                tick.set_color("#d62728")
                tick.set_fontweight("bold")
        ax.set_title(f"{method_label(method)} ({len(mats)} seeds)", fontsize=9)
        ax.set_xlabel("test start (red: only reversing survives)", fontsize=8)
        ax.set_ylabel("test run")
    for ax in axes[len(methods) :]:
        ax.set_visible(False)
    if image is not None:
        fig.colorbar(image, ax=list(axes[: len(methods)]), label="accumulated reward (probe)")
    fig.suptitle("Beyond the paper: reward by start and test, mean over seeds", fontsize=11)
    return _save(fig, results / "figures", STARTS_FIGURE)


_FIGURES: tuple[tuple[str, Callable[[Path, list[Run]], list[Path]]], ...] = (
    ("fig6_camera", plot_camera),
    ("fig8_rewards", plot_rewards),
    ("fig9_trajectories", plot_trajectories),
    ("fig11_generalisation", plot_generalisation),
    ("fig12_state_value", plot_state_value),
    ("fig13_q_values", plot_q_values),
    (STARTS_FIGURE, plot_starts),
)


def plot_all(results: Path) -> list[Path]:
    """Draw every figure the runs under ``results`` allow into ``results/figures/``.

    Args:
        results: the results directory (``<results>/<method>/seed-<k>/...``).

    Returns:
        The PNG and PDF files written. A figure whose runs are missing is skipped with one printed
        line that names the runs it needs.

    Raises:
        DqnRobotError: when ``results`` holds no runs at all.
    """
    results = Path(results)
    runs = analysed_runs(results)
    written: list[Path] = []
    for name, draw in _FIGURES:
        try:
            written += draw(results, runs)
        except _Skip as e:
            print(f"skipped {name}: {e}")
    return written
