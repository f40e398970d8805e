"""Synthetic results whose right verdicts are known, for the tests of the report, the figures and
the analyses beyond the paper.

The builders write a results tree exactly per docs/ARCHITECTURE.md: config.json, evals.csv,
train.csv, trajectories.csv, the Experiment-2 files of evaluate.py and the probe's probe.csv,
from per-seed curves chosen by each test.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from dqnrobot import layout
from dqnrobot.config import load_config

TEST_MAX_STEPS = 30  # best possible test reward 300, reward margin 30
NUM_TESTS = 10  # early window 1-4, late 6-10, final 9-10
METHODS = ("method-a", "method-b", "method-c", "method-d")

#: q(min_sensor, rng) -> the four Q-values of a step with that minimum sensor reading.
QFn = Callable[[float, np.random.Generator], np.ndarray]


def q_follows_sensor(min_sensor: float, rng: np.random.Generator) -> np.ndarray:
    """Q rises with the distance to the wall, forward best: the paper's Fig. 12/13 picture."""
    base = 200.0 * min_sensor
    return base + np.array([5.0, -30.0, 2.0, -60.0]) + rng.normal(0, 1, 4)


def q_against_sensor(min_sensor: float, rng: np.random.Generator) -> np.ndarray:
    """Q falls with the distance to the wall (the opposite of the claim)."""
    return -200.0 * min_sensor + np.array([5.0, -30.0, 2.0, -60.0]) + rng.normal(0, 1, 4)


def q_random(min_sensor: float, rng: np.random.Generator) -> np.ndarray:
    return rng.normal(0, 50, 4)


def _centerline_path(start: int, n: int, spacing: float = 0.05) -> np.ndarray:
    """n poses (x, y, heading) along the figure-8 center line from point ``start``."""
    from dqnrobot.world.track import load_track

    c = np.asarray(load_track("figure8").centerline, dtype=float)[:-1]
    seg = np.hypot(*np.diff(np.vstack([c, c[:1]]), axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    s0 = s[start % len(c)]
    want = (s0 + spacing * np.arange(n + 1)) % total
    closed = np.vstack([c, c[:1]])
    x = np.interp(want, s, closed[:, 0])
    y = np.interp(want, s, closed[:, 1])
    heading = np.arctan2(np.diff(y), np.diff(x))
    return np.column_stack([x[:-1], y[:-1], heading])


def write_run(
    root: Path,
    method: str,
    seed: int,
    rewards: list[float],
    *,
    collided: list[bool] | None = None,
    steps: list[int] | None = None,
    qfn: QFn = q_follows_sensor,
    trajectories: bool = True,
    done: bool = True,
) -> Path:
    """One run folder with the given test rewards (one per test, numbered from 1)."""
    run = root / method / f"seed-{seed}"
    run.mkdir(parents=True)
    cfg = load_config(method).to_dict()
    cfg.update(num_tests=NUM_TESTS, test_max_steps=TEST_MAX_STEPS)
    meta = {
        "method": method,
        "seed": seed,
        "version": "9.9.9-test",
        "protocol": None,
        "config": cfg,
    }
    (run / "config.json").write_text(json.dumps(meta))
    n = len(rewards)
    collided = collided if collided is not None else [False] * n
    steps = steps if steps is not None else [TEST_MAX_STEPS] * n
    rng = np.random.default_rng(seed + 17 * METHODS.index(method) if method in METHODS else seed)
    evals = pd.DataFrame(
        {
            "test": np.arange(1, n + 1),
            "step": 100 * np.arange(1, n + 1),
            "reward": rewards,
            "steps": steps,
            "collided": [int(c) for c in collided],
            "reuse_fired": 0,
            "start_index": [(seed + t) % 24 for t in range(n)],
            "wall_time": 12.5 * np.arange(1, n + 1) + seed,
        }
    )
    evals.to_csv(run / "evals.csv", index=False)
    pd.DataFrame(
        {
            "episode": [1, 2],
            "step": [50, 100],
            "steps": [50, 50],
            "return": [10.0, 20.0],
            "collisions": [1, 0],
            "mean_loss": [0.5, 0.4],
            "mean_max_q": [1.0, 2.0],
            "wall_time": [1.0, 2.0],
        }
    ).to_csv(run / "train.csv", index=False)
    if trajectories:
        rows = []
        for t in range(n):
            rows += trajectory_rows(
                steps[t],
                collided[t],
                qfn,
                rng,
                start=37 * t + seed,
                test=t + 1,
                start_index=int(evals["start_index"][t]),
            )
        pd.DataFrame(rows).to_csv(run / "trajectories.csv", index=False)
    if done:
        (run / "DONE").write_text("done\n")
    return run


def trajectory_rows(
    steps: int,
    collided: bool,
    qfn: QFn,
    rng: np.random.Generator,
    *,
    start: int = 0,
    test: int = 1,
    start_index: int = 0,
) -> list[dict]:
    """Per-step rows of one episode along the center line, the sensor reading waving slowly."""
    poses = _centerline_path(start, steps)
    rows = []
    for k, (x, y, h) in enumerate(poses):
        last = k == steps - 1
        min_sensor = 0.01 if (collided and last) else 0.12 + 0.1 * np.sin(k / 3.0)
        q = qfn(min_sensor, rng)
        action = int(np.argmax(q))
        rows.append(
            {
                "test": test,
                "start_index": start_index,
                "t": k,
                "x": x,
                "y": y,
                "heading": h,
                "action": action,
                "reward": -20.0 if (collided and last) else 10.0,
                "collided": int(collided and last),
                "min_sensor": min_sensor,
                "q0": q[0],
                "q1": q[1],
                "q2": q[2],
                "q3": q[3],
            }
        )
    return rows


def write_eval(
    root: Path,
    method: str,
    track: str,
    seeds: list[int],
    collided: Callable[[int, int], bool],
    turns: Callable[[int, int], tuple[int, int]],
    qfn: QFn | dict[int, QFn] = q_follows_sensor,
) -> None:
    """eval-<track>.csv and eval-<track>-trajectories.csv for 24 starts per seed (``qfn``: one
    Q-function for every seed, or one per seed)."""
    summary, traj = [], []
    for seed in seeds:
        rng = np.random.default_rng(1000 + seed)
        for i in range(24):
            hit = collided(seed, i)
            n = 8 if hit else TEST_MAX_STEPS
            left, right = turns(seed, i)
            summary.append(
                {
                    "seed": seed,
                    "start_index": i,
                    "reward": 10.0 * n,
                    "steps": n,
                    "collided": hit,
                    "far_share": 0.8,
                    "left_turns": left,
                    "right_turns": right,
                }
            )
            fn = qfn[seed] if isinstance(qfn, dict) else qfn
            for r in trajectory_rows(n, hit, fn, rng, start=11 * i, test=-1, start_index=i):
                traj.append({"seed": seed, **r})
    pd.DataFrame(summary).to_csv(root / method / f"eval-{track}.csv", index=False)
    pd.DataFrame(traj).to_csv(root / method / f"eval-{track}-trajectories.csv", index=False)


def _ramp(values: list[float], seed: int) -> list[float]:
    return [v + 3.0 * ((seed * 7 + t) % 3 - 1) for t, v in enumerate(values)]


def build_good(root: Path, seeds: int = 5) -> Path:
    """Every claim of SPEC §3 holds clearly."""
    rise_c = [50, 100, 150, 200, 280, 280, 280, 280, 280, 280]
    rise_d = [200, 250, 280, 280, 280, 280, 280, 280, 280, 280]
    for s in range(seeds):
        crash = [t >= 8 for t in range(NUM_TESTS)]
        write_run(
            root,
            "method-a",
            s,
            _ramp([20] * NUM_TESTS, s),
            collided=crash,
            steps=[5 if c else TEST_MAX_STEPS for c in crash],
        )
        write_run(
            root,
            "method-b",
            s,
            _ramp([100] * NUM_TESTS, s),
            collided=crash,
            steps=[6 if c else TEST_MAX_STEPS for c in crash],
        )
        write_run(root, "method-c", s, _ramp(rise_c, s))
        write_run(root, "method-d", s, _ramp(rise_d, s))
    write_eval(
        root, "method-d", "concave", list(range(seeds)), lambda s, i: i == 0, lambda s, i: (12, 9)
    )
    write_eval(
        root, "method-d", "figure8", list(range(seeds)), lambda s, i: False, lambda s, i: (3, 20)
    )
    return root


def build_bad(root: Path, seeds: int = 5) -> Path:
    """Every claim of SPEC §3 fails clearly."""
    for s in range(seeds):
        crash = [t >= 8 for t in range(NUM_TESTS)]
        short = [6 if c else TEST_MAX_STEPS for c in crash]
        write_run(root, "method-a", s, _ramp([280] * NUM_TESTS, s), qfn=q_against_sensor)
        write_run(root, "method-b", s, _ramp([200] * NUM_TESTS, s), qfn=q_against_sensor)
        write_run(
            root,
            "method-c",
            s,
            _ramp([150] * 4 + [60] * 6, s),
            collided=crash,
            steps=short,
            qfn=q_against_sensor,
        )
        write_run(
            root,
            "method-d",
            s,
            _ramp([20] * 4 + [250] * 6, s),
            collided=crash,
            steps=short,
            qfn=q_against_sensor,
        )
    write_eval(
        root,
        "method-d",
        "concave",
        list(range(seeds)),
        lambda s, i: True,
        lambda s, i: (0, 7),
        qfn=q_against_sensor,
    )
    return root


def build_noisy(root: Path) -> Path:
    """Seeds disagree so wildly that no claim can be decided."""
    level = {0: 20.0, 1: 280.0, 2: 150.0}
    qfns = {0: q_follows_sensor, 1: q_against_sensor, 2: q_random}
    for s in range(3):
        crash = [s != 1] * NUM_TESTS
        for m in METHODS:
            write_run(
                root,
                m,
                s,
                # the methods' runs are other runs (a report finds runs that repeat each other
                # from their rows, and a comparison of a run with itself has no verdict)
                [level[s] + 0.5 * METHODS.index(m)] * NUM_TESTS,
                collided=crash,
                steps=[TEST_MAX_STEPS if s == 1 else 10 + 10 * s] * NUM_TESTS,
                qfn=qfns[s],
            )
    write_eval(
        root,
        "method-d",
        "concave",
        [0, 1, 2],
        lambda s, i: s == 0 or (s == 2 and i % 2),
        lambda s, i: (1, 1) if s == 1 or (s == 2 and i % 2 == 0) else (0, 5),
        qfn=qfns,  # the seeds disagree on the course too, not only in the tests
    )
    return root


def with_probe(run: Path, reward: Callable[[int, int], float], draw: int | None = None) -> None:
    """Give ``run`` a probe.csv with ``reward(test, start)`` from each of the 24 starts, and make
    its evals.csv the probe's reward at the drawn start (as the loop's are); ``draw``: the start
    every test drew instead of write_run's."""
    rows = [
        {
            "test": t,
            "step": 100 * t,
            "start_index": i,
            "reward": reward(t, i),
            "steps": 3 if i in (9, 21) else 30,
            "collided": i in (9, 21),
            "far_share": 0.5,
            "seconds": 0.01,
        }
        for t in range(1, NUM_TESTS + 1)
        for i in range(24)
    ]
    pd.DataFrame(rows).to_csv(run / layout.PROBE_CSV, index=False)
    ev = pd.read_csv(run / layout.EVALS_CSV)
    if draw is not None:
        ev["start_index"] = draw
    ev["reward"] = [
        reward(int(t), int(i)) for t, i in zip(ev["test"], ev["start_index"], strict=True)
    ]
    ev.to_csv(run / layout.EVALS_CSV, index=False)
