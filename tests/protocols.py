"""The tiny protocols the tests train on, in one place: a few hundred real steps of the real loop.

The base: 200 warm-up steps, then a test (and a target clone) every 50 steps, 2,000 transitions
of replay memory, minibatches of 8, test runs of at most 50 steps and training episodes of at
most 100. Each named protocol below says what it changes from the base (the number of tests, the
probe), so the differences between the modules' protocols stay visible side by side; a test that
changes one more key adds it beside its call (``[*FOUR_TESTS, "num_tests=5"]``).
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


#: 4 tests: checkpoints at steps 250, 300, 350, 400, so a run killed after its first checkpoint
#: has 150 more steps to be killed in (test_resume.py, test_faults.py).
FOUR_TESTS = tiny(num_tests=4)
#: 3 tests, the probe on (test_ray_cluster.py).
THREE_TESTS = tiny(num_tests=3)
#: 3 tests 50 steps apart: 350 steps and 150 minibatch updates; the probe off, as it has tests
#: of its own (test_probe.py) and would only cost time (test_loop.py).
THREE_TESTS_NO_PROBE = tiny(num_tests=3, probe_starts=False)
#: 2 tests, the probe off (test_runner.py, test_ray_backend.py).
TWO_TESTS_NO_PROBE = tiny(num_tests=2, probe_starts=False)
#: 1 test, the probe off (test_precision.py).
ONE_TEST_NO_PROBE = tiny(num_tests=1, probe_starts=False)
#: 2 tests 100 steps apart (at steps 300 and 400), a target sync on each, test runs of at most
#: 40 steps, training episodes of the config's length; Profit Sharing until test 1 (only
#: method-f turns it on, so only it switches it off) (test_methods_e2e.py).
TWO_TESTS_100_APART = tiny(
    test_interval=100,
    num_tests=2,
    target_update_interval=100,
    test_max_steps=40,
    train_max_steps=None,
    ps_until_test=1,
)
#: 64 warm-up steps, then 2 tests 32 steps apart; test runs of at most 15 steps; the probe on
#: (test_probe.py, test_publish.py).
TWO_SHORT_TESTS = tiny(
    warmup_steps=64,
    test_interval=32,
    num_tests=2,
    target_update_interval=32,
    replay_capacity=500,
    test_max_steps=15,
    train_max_steps=60,
)
#: 6 tests after 100 warm-up steps, test runs of at most 40 steps; the probe off: its episodes
#: sit between a test's rows and its checkpoint, and without them the soak's kills, timed from
#: the first write, land around checkpoints (test_resume.py resumes the probe) (test_soak.py).
SIX_TESTS_NO_PROBE = tiny(
    warmup_steps=100,
    num_tests=6,
    replay_capacity=1000,
    test_max_steps=40,
    probe_starts=False,
)
#: 1 test after 60 warm-up steps and 40 more, test runs of at most 10 steps; the target clone
#: at the config's interval (test_install.py).
ONE_SHORT_TEST = tiny(
    warmup_steps=60,
    test_interval=40,
    target_update_interval=None,
    num_tests=1,
    replay_capacity=500,
    test_max_steps=10,
    train_max_steps=50,
)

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
