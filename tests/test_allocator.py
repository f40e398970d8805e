"""With the allocator set as training sets it, an update stops faulting in fresh pages."""

import subprocess
import sys

import pytest

from dqnrobot.experiment import allocator

SCRIPT = """
import resource, sys, torch
torch.set_num_threads(1)
if sys.argv[1] == "1":
    from dqnrobot.experiment.allocator import keep_freed_memory
    assert keep_freed_memory()
from dqnrobot.agent.learner import DQNLearner
from dqnrobot.bench.train import _random_memory
from dqnrobot.config import load_config
learner = DQNLearner(load_config("method-d"), seed=0)
memory = _random_memory(500, 500)
batches = [memory.sample(32) for _ in range(60)]
for b in batches[:40]:  # the heap reaches its steady size
    learner.update(b)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for b in batches[40:]:
    learner.update(b)
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 20)
"""


def _faults_per_update(keep: bool) -> float:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, "1" if keep else "0"],
        capture_output=True,
        text=True,
        check=True,
    )
    return float(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt only")
def test_updates_reuse_their_memory() -> None:
    plain, kept = _faults_per_update(False), _faults_per_update(True)
    # measured: ~790 page faults per update with glibc's defaults, ~19 with the thresholds
    assert kept < 100 < plain


def test_keep_freed_memory_is_idempotent() -> None:
    first = allocator.keep_freed_memory()
    assert allocator.keep_freed_memory() == first
