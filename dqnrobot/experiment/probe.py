"""The probe: a low-noise measure beside the paper's one test run (beyond the paper).

At every test the paper drives the target network once, from one random start of 24 (§6.1.1), so
a test's reward is mostly which start it drew: four of the 8's starts face a wall closer than
the robot can turn away from (``world/reversal.py``). The probe drives the same target network,
greedily, from every test start, into ``probe.csv``; the paper's test run and everything it
drives (Fig. 8's paper curve, best-target reuse) are left as they were.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from dqnrobot.config import Config
from dqnrobot.experiment.envs import make_run_env


def _probe_reset_seed(seed: int, test: int, start_index: int) -> int:
    # Only camera or actuator noise draws from the env's RNG in a greedy episode; each start of
    # each test gets its own stream, a function of (seed, test, start) alone.
    return ((seed * 1_000_003 + test) * 101 + start_index + 7) % 2**31


def run_probe(
    config: Config, learner: Any, seed: int, test: int, n_starts: int
) -> list[dict[str, Any]]:
    """Greedy runs of ``learner``'s target network from every test start of the config's course.

    The episodes run side by side, one env per start, so that each step asks the network once
    for every episode still running (a batch; the CPU engine's Q-values of a state do not
    depend on the rest of its batch, so each episode is the one it would be alone).

    Args:
        config: the run's config (course, camera, world keys, ``test_max_steps``).
        learner: the DQNLearner whose ``target`` network drives.
        seed: the run's seed.
        test: the test number.
        n_starts: how many test starts the course has.

    Returns:
        one row per start: ``start_index, reward, steps, collided, far_share, seconds``
        (probe.csv's columns without ``test`` and ``step``; ``seconds`` is the probe's wall time
        shared out equally over its episodes: its cost, not a result).
    """
    t0 = time.monotonic()
    envs = [make_run_env(config, config.test_max_steps) for _ in range(n_starts)]
    obs, rows = [], []
    for i, env in enumerate(envs):
        o, _ = env.reset(
            seed=_probe_reset_seed(seed, test, i), options={"start": "test", "index": i}
        )
        obs.append(o)
        rows.append({"start_index": i, "reward": 0.0, "steps": 0, "collided": False, "far": 0})
    running = list(range(n_starts))
    while running:
        q = learner.q_values(np.stack([obs[i] for i in running]), net="target")
        still = []
        for k, i in enumerate(running):
            obs[i], reward, terminated, truncated, info = envs[i].step(int(np.argmax(q[k])))
            row = rows[i]
            row["reward"] += float(reward)
            row["steps"] += 1
            row["far"] += bool(info["far"])
            row["collided"] = bool(info["collided"])
            if not (terminated or truncated):
                still.append(i)
        running = still
    for env in envs:
        env.close()
    seconds = (time.monotonic() - t0) / max(1, n_starts)
    return [
        {
            "start_index": r["start_index"],
            "reward": r["reward"],
            "steps": r["steps"],
            "collided": r["collided"],
            "far_share": r["far"] / r["steps"],
            "seconds": seconds,
        }
        for r in rows
    ]


def probe_score(rows: list[dict[str, Any]], needing_reversal: tuple[int, ...]) -> float:
    """The probe's summary of one test: the mean reward over the starts that can be survived
    without reversing (all starts when none can)."""
    kept = [r["reward"] for r in rows if r["start_index"] not in needing_reversal]
    return float(np.mean(kept if kept else [r["reward"] for r in rows]))
