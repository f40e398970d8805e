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
from dqnrobot.experiment.rollout import greedy_episode


def _probe_reset_seed(seed: int, test: int, start_index: int) -> int:
    # Only camera or actuator noise draws from the env's RNG in a greedy episode; each start of
    # each test gets its own stream, a function of (seed, test, start) alone.
    return ((seed * 1_000_003 + test) * 101 + start_index + 7) % 2**31


def run_probe(config: Config, learner: Any, seed: int, test: int, n_starts: int) -> list[dict]:
    """Greedy runs of ``learner``'s target network from every test start of the config's course.

    Args:
        config: the run's config (course, camera, world keys, ``test_max_steps``).
        learner: the DQNLearner whose ``target`` network drives.
        seed: the run's seed.
        test: the test number.
        n_starts: how many test starts the course has.

    Returns:
        one row per start: ``start_index, reward, steps, collided, far_share, seconds``
        (probe.csv's columns without ``test`` and ``step``; ``seconds`` is the episode's wall
        time, the probe's cost).
    """
    env = make_run_env(config, config.test_max_steps)
    rows = []
    try:
        for i in range(n_starts):
            t0 = time.monotonic()
            ep = greedy_episode(
                env,
                lambda obs: learner.q_values(obs, net="target"),
                i,
                _probe_reset_seed(seed, test, i),
            )
            rows.append(
                {
                    "start_index": i,
                    "reward": ep.reward,
                    "steps": ep.steps,
                    "collided": ep.collided,
                    "far_share": ep.far_share,
                    "seconds": time.monotonic() - t0,  # the probe's cost, not a result
                }
            )
    finally:
        env.close()
    return rows


def probe_score(rows: list[dict], needing_reversal: tuple[int, ...]) -> float:
    """The probe's summary of one test: the mean reward over the starts that can be survived
    without reversing (all starts when none can)."""
    kept = [r["reward"] for r in rows if r["start_index"] not in needing_reversal]
    return float(np.mean(kept if kept else [r["reward"] for r in rows]))
