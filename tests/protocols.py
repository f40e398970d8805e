"""The tiny protocols the tests train on, in one place: a few hundred real steps of the real loop.

The base: 200 warm-up steps, then a test (and a target clone) every 50 steps, 2,000 transitions
of replay memory, minibatches of 8, test runs of at most 50 steps and training episodes of at
most 100. Each test module names what it changes (the number of tests, the probe) beside the
call, so the differences between the modules' protocols stay visible.
"""

from __future__ import annotations

import sys

# The real CLI in a process of its own (the tests that kill it, or that need its exit status).
CLI = [sys.executable, "-c", "from dqnrobot.cli import main; main()"]

BASE = {
    "warmup_steps": 200,
    "test_interval": 50,
    "target_update_interval": 50,
    "replay_capacity": 2000,
    "test_max_steps": 50,
    "batch_size": 8,
    "train_max_steps": 100,
}


def tiny(**changes: object) -> list[str]:
    """The base protocol with ``changes`` as ``key=value`` overrides (``load_config``'s form).

    Args:
        changes: config keys to change or add; ``None`` drops a base key (the config default).
    """
    merged = {**BASE, **changes}
    return [f"{k}={_text(v)}" for k, v in merged.items() if v is not None]


def as_sets(overrides: list[str]) -> list[str]:
    """``overrides`` as the CLI's ``--set key=value`` pairs."""
    return [a for s in overrides for a in ("--set", s)]


def _text(value: object) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


#: A tiny study's ``[set]`` block (two tests of 40 steps), for the study files the tests write.
STUDY_SET = """\
[set]
warmup_steps = 40
test_interval = 40
target_update_interval = 40
num_tests = 2
replay_capacity = 500
test_max_steps = 10
batch_size = 8
"""
