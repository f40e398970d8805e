"""`dqnrobot bench train --quick`: the numbers exist, are positive and agree with each other, and
the yardstick is the paper's DQN update."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dqnrobot.agent.learner import DQNLearner
from dqnrobot.bench.train import (
    DRAWS_PER_TARGET,
    BaselineUpdate,
    _random_memory,
    _update_counts,
    bench_train,
)
from dqnrobot.config import experiments_dir, load_config

KEYS = {
    "baseline_update_ms",
    "update_ms",
    "update_speedup",
    "act_ms",
    "env_steps_per_s",
    "train_steps_per_s",
    "replay_bytes_per_transition",
    "peak_rss_mb",
    "threads",
    "torch",
    "cpu",
}


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict]:
    path = tmp_path_factory.mktemp("bench") / "train.json"
    out = bench_train(json_path=path, quick=True)
    return out, json.loads(Path(path).read_text())


def test_quick_bench_numbers_are_complete_and_consistent(quick: tuple[dict, dict]) -> None:
    out, written = quick
    assert set(out) >= KEYS
    assert written == json.loads(json.dumps(out))  # the JSON holds what was returned
    for key in KEYS - {"torch", "cpu", "threads"}:
        assert out[key] is not None and out[key] > 0, key
    assert out["update_speedup"] == pytest.approx(out["baseline_update_ms"] / out["update_ms"])
    assert out["threads"] == 1
    assert out["torch"] == torch.__version__
    assert out["precision"] == load_config(str(experiments_dir() / "paper.toml")).precision
    # the paper's memory: 100,000 transitions of 30x50 uint8 frames, each frame stored once
    assert out["replay_transitions"] == 100_000
    assert 1500 <= out["replay_bytes_per_transition"] < 6000
    # a run holds at least the memory's frames (150 MB) and less than the whole machine
    assert 150 < out["peak_rss_mb"] < 24_000
    # an update is milliseconds, a greedy action (batch of one, forward only) is cheaper
    assert 0.1 < out["update_ms"] < 1000
    assert out["act_ms"] < out["update_ms"]
    # one learning step is at least an update: steps/s cannot beat 1000 / update_ms. The two are
    # timed at different moments of a shared machine (a busy moment can double one of them), so
    # the bound has room: it catches a loop that skips its updates, not timing noise.
    assert out["train_steps_per_s"] < 3 * 1000 / out["update_ms"]
    # Every round is one target's life: its first minibatch misses and fills the whole memory,
    # which holds as many transitions as the round draws / 1.6 (the paper's full memory over C
    # steps): 20 target forwards per update, as in a paper run, and the other minibatches hit.
    _, _, per_round = _update_counts(quick=True)
    assert out["target_forwards_per_update"] == pytest.approx(32 / DRAWS_PER_TARGET, rel=0.05)
    assert out["target_cache_hit_rate"] == pytest.approx(1 - 1 / per_round)
    assert out["engine"]["name"] == "cpu-bf16" and isinstance(out["engine"]["kernels"], list)


def test_baseline_is_the_papers_update() -> None:
    """The yardstick computes the same loss and step as the project's fp32 learner."""
    paper = load_config(str(experiments_dir() / "paper.toml"))
    learner = DQNLearner(dataclasses.replace(paper, precision="fp32"), seed=0)
    baseline = BaselineUpdate(paper, seed=3)
    with torch.no_grad():  # same parameter order in both: conv1, conv2, fc1, fc2 (w, b)
        for dst, src in zip(baseline.online.parameters(), learner.online.parameters(), strict=True):
            dst.copy_(src)
        for dst, src in zip(baseline.target.parameters(), learner.target.parameters(), strict=True):
            dst.copy_(src)
    assert sum(p.numel() for p in baseline.online.parameters()) == 185_668
    memory = _random_memory(500, 500)
    assert len(memory) == 500
    with torch.random.fork_rng(devices=[]):
        for _ in range(3):
            batch = memory.sample(32)
            want, _ = learner.update(batch)
            got = baseline.update(batch)
            assert got == pytest.approx(want, rel=1e-5)
    probe = torch.as_tensor(memory.sample(8).obs)
    np.testing.assert_allclose(
        baseline.online(probe.float() / 255.0).detach().numpy(),
        learner.online(probe).detach().numpy(),
        rtol=1e-5,
        atol=1e-6,
    )
