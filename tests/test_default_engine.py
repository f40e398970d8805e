"""The default engine (``precision = "auto"``, what this CPU gets) never loses to the plain
PyTorch engine: their updates on the same minibatches, in one process, timed in alternating rounds
(a ratio of times, so the machine's speed and load cancel out; an absolute time would not)."""

import dataclasses
import statistics
import time

import pytest

from dqnrobot.agent.engine import select
from dqnrobot.agent.learner import DQNLearner
from dqnrobot.bench.update import DRAWS_PER_TARGET, learner_step
from dqnrobot.bench.yardstick import THREADS, random_memory, torch_threads
from dqnrobot.config import experiments_dir, load_config

#: Warm-up updates, rounds and updates per round: ~3 s on AMX, ~15 s on an AVX2-only core
#: (~90 ms a plain update there).
WARM, ROUNDS, PER_ROUND = 3, 9, 4
#: The median ratio plain / default may fall this far below 1 before the test calls it a loss:
#: timing noise of a shared machine, not a slower engine.
NOISE = 0.05


def test_default_engine_is_at_least_as_fast_as_the_plain_one() -> None:
    paper = dataclasses.replace(load_config(str(experiments_dir() / "paper.toml")), device="cpu")
    resolution = select.resolve_precision(paper.precision, "cpu")
    if resolution.precision == "fp32":
        pytest.skip(f"the default is the plain engine here ({resolution.why})")
    # The bench's protocol: a round is one target's life in a memory drawn 1.6 times per target,
    # as in the paper's run, so the default's target-value cache saves what it saves there.
    size = round(PER_ROUND * paper.batch_size / DRAWS_PER_TARGET)
    memory = random_memory(size, size)
    batches = [memory.sample(paper.batch_size) for _ in range(WARM + ROUNDS * PER_ROUND)]
    with torch_threads(THREADS):
        learners = {
            precision: DQNLearner(dataclasses.replace(paper, precision=precision), seed=0)
            for precision in ("fp32", paper.precision)
        }
        plain, default = learners.values()
        assert default.config.precision == resolution.precision
        steps = {p: learner_step(lr, memory, WARM, PER_ROUND) for p, lr in learners.items()}
        for batch in batches[:WARM]:
            for step in steps.values():
                step(batch)
        ratios = []
        for r in range(ROUNDS):
            chunk = batches[WARM + r * PER_ROUND : WARM + (r + 1) * PER_ROUND]
            took = {}
            # alternate which goes first, so a warm cache or a busy moment favours neither
            for p in list(steps)[:: 1 if r % 2 == 0 else -1]:
                t0 = time.process_time()
                for batch in chunk:
                    steps[p](batch)
                took[p] = time.process_time() - t0
            ratios.append(took["fp32"] / took[paper.precision])
    ratio = statistics.median(ratios)
    print(f"plain / default ({resolution.precision}): {ratio:.2f}")  # shown with pytest -s
    assert ratio >= 1.0 - NOISE, (
        f"the default ({resolution.precision}, {default.engine.describe()['name']}) is slower "
        f"than the plain engine: plain / default = {ratio:.2f} (rounds: "
        f"{', '.join(f'{x:.2f}' for x in ratios)})"
    )
    assert plain.engine.describe()["name"] == "plain"
