"""The memory benchmark of `dqnrobot bench train`: the peak RSS of a run's pieces with a full
replay memory, measured in a fresh interpreter (``python -m dqnrobot.bench.memory N PRECISION``)
so that the other measurements do not inflate it.

The fresh process holds what a training process holds at its peak: both envs (training and test),
a learner at ``PRECISION`` with the allocator set as training sets it, a replay memory of ``N``
transitions (the paper's 100,000), 20 updates, and a checkpoint's copies of the learner's and the
memory's state. It prints one line of JSON.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the fresh process imports nothing of the project before its allocator setting
    from dqnrobot.config import Config

#: Transitions in the memory of the peak-RSS run (the paper's replay memory).
FULL_MEMORY = 100_000


def measure(transitions: int, precision: str) -> dict[str, Any]:
    """Build a run's pieces with ``transitions`` in the memory and return the peak RSS; meant to
    run in a fresh interpreter (:func:`bench_memory` starts one), since the peak is the
    process's.

    Args:
        transitions: transitions in the replay memory.
        precision: the learner's precision.
    """
    import resource

    import torch

    torch.set_num_threads(1)
    from dqnrobot.agent.engine.allocator import keep_freed_memory

    keep_freed_memory()  # as training does: the process keeps its peak heap
    from dqnrobot.agent.learner import DQNLearner
    from dqnrobot.bench.yardstick import random_memory
    from dqnrobot.config import load_config
    from dqnrobot.experiment.envs import make_run_env

    config = load_config("method-d", overrides=[f"precision={precision!r}"])
    env = make_run_env(config, config.train_max_steps)
    test_env = make_run_env(config, config.test_max_steps)
    env.reset(seed=0)
    learner = DQNLearner(config, seed=0)
    memory = random_memory(transitions, transitions)
    for _ in range(20):
        env.step(0)
        learner.update(memory.sample(config.batch_size))
    # a checkpoint is written every test: its copies count too
    state, ckpt = learner.state_dict(), memory.state_dict()
    out = {
        "replay_transitions": len(memory),
        "replay_bytes_per_transition": memory.bytes_per_transition(),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    del state, ckpt, test_env
    return out


def bench_memory(config: Config, transitions: int = FULL_MEMORY) -> dict[str, Any]:
    """Run :func:`measure` in a fresh interpreter at ``config.precision``.

    Args:
        config: gives the precision.
        transitions: transitions in the replay memory.

    Returns:
        ``replay_transitions``, ``replay_bytes_per_transition`` and ``peak_rss_mb``; where the
        process failed, ``peak_rss_mb`` None and ``memory_error`` its last line of stderr.
    """
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "dqnrobot.bench.memory", str(transitions), config.precision],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if proc.returncode != 0:
        return {"peak_rss_mb": None, "memory_error": proc.stderr.strip().splitlines()[-1:]}
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def main(argv: list[str] | None = None) -> None:
    """``python -m dqnrobot.bench.memory TRANSITIONS PRECISION``: print :func:`measure` as JSON."""
    args = sys.argv[1:] if argv is None else argv
    print(json.dumps(measure(int(args[0]), args[1])))


if __name__ == "__main__":
    main()
