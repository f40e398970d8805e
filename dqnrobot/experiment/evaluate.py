"""Experiment 2 (§6.2): trained networks, unchanged and greedy, from every test start of a course.

``evaluate_method("method-d", "concave", results)`` drives each seed's final TARGET network (the
one the test runs of training drive with, SPEC §2) from every test pose of the course, each run
up to that seed's ``test_max_steps``, and writes

    results/<method>/eval-<track>.csv               seed, start_index, reward, steps, collided,
                                                    far_share, left_turns, right_turns
    results/<method>/eval-<track>-trajectories.csv  seed + the trajectories.csv columns (test = -1)

Both are written atomically. The per-step rows follow the loop's test runs exactly (pose, minimum
sensor reading and Q-values of the state where the action was chosen, then its reward and
collision), so the figures read them like trajectories.csv.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.files import atomic_write_text
from dqnrobot.experiment.rollout import Episode, StepHook, greedy_episode
from dqnrobot.experiment.saved_state import load_target_network_state
from dqnrobot.layout import (
    EVAL_COLUMNS,
    EVAL_TEST,
    EVAL_TRAJECTORY_COLUMNS,
    TARGET_PT,
    Run,
    compressed,
    eval_paths,
    find_runs,
)


def load_target_network(path: Path) -> torch.nn.Module:
    """A run's final target network (its ``target.pt``), in eval mode on the CPU, float32.

    Raises:
        DqnRobotError: when the file is unreadable or its weights do not fit :class:`QNetwork`.
    """
    from dqnrobot.agent.network import QNetwork

    net = QNetwork()
    try:
        net.load_state_dict(load_target_network_state(path))
    except RuntimeError as e:
        raise DqnRobotError(f"{path}: the network does not fit QNetwork ({e})") from None
    return net.eval()


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Run torch on one thread inside the block, then restore the previous setting.

    One state at a time through a 185k-parameter net is far too little work to split: on a
    loaded machine the thread hand-offs made each forward pass ~10x slower than one thread.
    """
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def greedy_q(net: torch.nn.Module, obs: np.ndarray) -> np.ndarray:
    """Q-values (4,) of one stacked observation (2, 30, 50)."""
    with torch.inference_mode():
        return net(torch.from_numpy(np.ascontiguousarray(obs))[None]).numpy()[0].astype(float)


def run_episode(
    env: Any, net: torch.nn.Module, start_index: int, hook: StepHook | None = None
) -> Episode:
    """Drive ``net`` greedily from test start ``start_index`` until a collision or the step cap
    (:func:`dqnrobot.experiment.rollout.greedy_episode`; the reset is seeded by the start index).

    Args:
        env: an env from ``make_env(track, camera, max_steps=...)``; its cap ends the episode.
        net: the Q-network; the action is ``argmax_a Q(s, a)`` (ties: the lowest action).
        start_index: index into the course's test start poses.
        hook: called with ``(obs, q, info, env)`` for every state, the final one included.
    """
    return greedy_episode(env, lambda obs: greedy_q(net, obs), start_index, start_index, hook)


def trained_runs(results: Path, method: str) -> list[Run]:
    """The runs of ``method`` under ``results`` that have a final network (target.pt).

    Raises:
        DqnRobotError: when there is none.
    """
    runs = [r for r in find_runs(results) if r.method == method and r.file(TARGET_PT).is_file()]
    if not runs:
        raise DqnRobotError(
            f"no trained runs of {method} under {results} (expected "
            f"{Path(results) / method}/seed-<k>/{TARGET_PT}); "
            f"train first with `dqnrobot run {method}`"
        )
    return runs


def evaluate_method(method: str, track: str = "concave", results: Path = Path("results")) -> Path:
    """Experiment 2: every trained seed of ``method``, greedily, from every test start of ``track``.

    Args:
        method: the method's results-folder name (``method-d``).
        track: a course name (``concave``, ``figure8``) or the path of a course file.
        results: the results directory.

    Returns:
        The path of ``results/<method>/eval-<track>.csv`` (the per-step rows go beside it to
        ``eval-<track>-trajectories.csv``).

    Raises:
        DqnRobotError: no trained runs, an unknown course, or an unreadable target.pt.
    """
    from dqnrobot.world.track import load_track

    results = Path(results)
    runs = trained_runs(results, method)
    n_starts = len(load_track(track).test_starts)
    summary, steps = [], []
    with single_thread():
        for run in runs:
            summary_run, steps_run = _evaluate_run(run, track, n_starts)
            summary += summary_run
            steps += steps_run
    summary_path, traj_path = eval_paths(results, method, track)
    # The trajectories first: a reader that sees the new summary also finds its steps.
    _write_csv(pd.DataFrame(steps, columns=list(EVAL_TRAJECTORY_COLUMNS)), traj_path)
    return _write_csv(pd.DataFrame(summary, columns=list(EVAL_COLUMNS)), summary_path)


def _write_csv(df: pd.DataFrame, path: Path) -> Path:
    """Write ``df`` atomically; a published (compressed) twin of the old file goes, so that
    readers (:func:`dqnrobot.layout.stored`) find the new one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, df.to_csv(index=False))
    compressed(path).unlink(missing_ok=True)
    return path


def _evaluate_run(
    run: Run, track: str, n_starts: int
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(summary rows, per-step rows) of one seed from every one of ``n_starts`` test starts."""
    from dqnrobot.experiment.envs import make_run_env

    net = load_target_network(run.file(TARGET_PT))
    cap = int(run.config.get("test_max_steps", 300))
    # The run's own camera and world keys, on the evaluation's course.
    env = make_run_env(run.config, cap, track=track)
    summary, steps = [], []
    try:
        for i in range(n_starts):
            ep = run_episode(env, net, i)
            summary.append(
                {
                    "seed": run.seed,
                    "start_index": i,
                    "reward": ep.reward,
                    "steps": ep.steps,
                    "collided": ep.collided,
                    "far_share": ep.far_share,
                    "left_turns": ep.left_turns,
                    "right_turns": ep.right_turns,
                }
            )
            steps += [
                {"seed": run.seed, "test": EVAL_TEST, "start_index": i, **row} for row in ep.rows
            ]
    finally:
        env.close()
    return summary, steps
