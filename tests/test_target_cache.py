"""The CPU engine's target-value cache changes no number and never serves a value of another
target network."""

import dataclasses

import numpy as np
import pytest
import torch
from engines import FAST_ENGINES, FAST_PRECISIONS

from dqnrobot.agent.engine import cpu
from dqnrobot.agent.engine.cpu import FILL_CHUNK, TargetValueCache, weights_version
from dqnrobot.agent.learner import DQNLearner
from dqnrobot.agent.network import QNetwork
from dqnrobot.agent.replay import ReplayMemory
from dqnrobot.agent.variants import BestTargetReuse
from dqnrobot.config import experiments_dir, load_config


@pytest.fixture(scope="module")
def memory() -> ReplayMemory:
    """600 transitions of random frames in episodes of 50."""
    rng = np.random.default_rng(0)
    mem = ReplayMemory(1000, seed=0)
    obs = rng.integers(0, 256, (2, 30, 50), dtype=np.uint8)
    for t in range(600):
        nxt = np.stack([obs[1], rng.integers(0, 256, (30, 50), dtype=np.uint8)])
        end = (t + 1) % 50 == 0
        mem.add(obs, int(rng.integers(4)), float(rng.normal()), nxt, end and t % 100 == 49, end)
        obs = rng.integers(0, 256, (2, 30, 50), dtype=np.uint8) if end else nxt
    return mem


def _config(precision: str = "fp32-fast", method: str = "method-d"):
    return load_config(method, overrides=[f"precision={precision!r}"])


@pytest.mark.parametrize("precision", FAST_PRECISIONS)
def test_only_the_cpu_fast_paths_cache(precision: str) -> None:
    assert DQNLearner(_config(precision), seed=0).engine.cache is not None
    fp32 = DQNLearner(_config("fp32"), seed=0)
    assert not fp32.engine.describe()["target_cache"]


def _fast_net(seed: int, precision: str = "fp32-fast", by_hand: bool = True, monkeypatch=None):
    """A CPU engine's Q-values of a fresh target network (bf16: by hand or through the
    operators)."""
    if not by_hand:
        monkeypatch.setattr(cpu, "BY_HAND", False)
    learner = DQNLearner(_config(precision), seed=seed)
    return lambda states: learner.engine.q_values(learner.target, states)


@pytest.mark.parametrize("precision, by_hand", FAST_ENGINES)
def test_a_state_gets_the_same_q_values_in_any_batch(
    precision: str, by_hand: bool, monkeypatch
) -> None:
    # What makes caching exact on the CPU fast paths: the network's output for one state does
    # not depend on the other states of its batch. (MKL's fp32 GEMM does not promise this, so
    # the fp32 engine's Q-values take the fully connected layers row by row; the plain fp32
    # reference learner does not cache.)
    net = _fast_net(0, precision, by_hand, monkeypatch)
    x = torch.randint(0, 256, (32, 2, 30, 50), dtype=torch.uint8)
    full = net(x)
    for rows in ([0], [3, 4, 5], list(range(7, 23)), list(range(31, -1, -2))):
        assert torch.equal(net(x[rows]), full[rows])


@pytest.mark.parametrize("precision, by_hand", FAST_ENGINES)
def test_a_state_gets_the_same_q_values_in_a_fill_chunk_as_alone(
    precision: str, by_hand: bool, monkeypatch
) -> None:
    # The cache fills itself in chunks of FILL_CHUNK states through the target (bf16: its bf16
    # copy) and serves those values to minibatches: chunk and minibatch must agree to the bit.
    shadow = _fast_net(1, precision, by_hand, monkeypatch)
    x = torch.randint(0, 256, (FILL_CHUNK, 2, 30, 50), dtype=torch.uint8)
    chunk = shadow(x)
    for rows in ([5], list(range(16)), list(range(FILL_CHUNK - 1, 0, -4)), list(range(32, 64))):
        assert torch.equal(shadow(x[rows]), chunk[rows])


@pytest.mark.parametrize("precision", FAST_PRECISIONS)
@pytest.mark.parametrize(
    "method, with_memory",
    [("method-d", False), ("method-e", False), ("method-d", True), ("method-e", True)],
)  # e: Double DQN; with_memory: the cache fills itself from the replay memory
def test_learning_with_the_cache_is_identical_to_learning_without(
    memory, method: str, with_memory: bool, precision: str
) -> None:
    config = _config(precision, method)
    plain = DQNLearner(config, seed=0)
    plain.engine.cache = None  # every target value forwarded
    cached = DQNLearner(config, seed=0)
    assert plain.engine.cache is None and cached.engine.cache is not None
    got_plain, got_cached = [], []
    for i in range(120):
        if i % 40 == 0:
            plain.sync_target()
            cached.sync_target()
        batch = memory.sample(32)
        got_plain.append(plain.update(batch))
        got_cached.append(cached.update(batch, memory if with_memory else None))
    assert got_plain == got_cached  # losses and max-Q, every update, bit for bit
    for a, b in zip(plain.online.parameters(), cached.online.parameters(), strict=True):
        assert torch.equal(a, b)
    # 40 updates x 32 draws from 600 transitions: most values were served, not recomputed
    cache = cached.engine.cache
    assert cache.hits > cache.misses > 0
    if with_memory:  # each target's first minibatch misses and fills all 600, nothing else
        assert cache.misses == 3 * 32 and cache.forwarded == 3 * len(memory)
    else:
        assert cache.forwarded == cache.misses


def _np(net):
    return lambda states: net(states).numpy()


def test_a_fill_forwards_only_what_the_cache_lacks() -> None:
    rng = np.random.default_rng(2)
    mem = ReplayMemory(300, seed=0)
    net = _fast_net(2)
    cache = TargetValueCache(capacity=300, num_actions=4)

    obs = rng.integers(0, 256, (2, 30, 50), dtype=np.uint8)

    def add(n: int) -> None:  # one endless episode: one new frame a transition
        nonlocal obs
        for _ in range(n):
            nxt = np.stack([obs[1], rng.integers(0, 256, (30, 50), dtype=np.uint8)])
            mem.add(obs, 0, 0.0, nxt, False, False)
            obs = nxt

    def ask(batch) -> torch.Tensor:
        return cache.values(
            _np(net), (0,), torch.as_tensor(batch.next_obs), batch.transition_ids, mem
        )

    add(200)
    b = mem.sample(32)
    assert torch.equal(ask(b), net(torch.as_tensor(b.next_obs)))
    assert cache.forwarded == 200  # the whole memory, in chunks of 128 and 72
    add(150)  # 50 evicted, 150 new
    assert cache.forwarded == 200
    newest = mem.transition(-1)
    assert torch.equal(ask(newest), net(torch.as_tensor(newest.next_obs)))
    assert cache.forwarded == 350  # only the 150 new ones
    old = mem.transition(0)
    ask(old)
    assert cache.forwarded == 350 and cache.misses == 32 + 1  # a hit: filled before

    with pytest.raises(ValueError, match="needs a cache of at least"):
        TargetValueCache(capacity=100, num_actions=4).values(
            _np(net), (0,), torch.as_tensor(b.next_obs), b.transition_ids, mem
        )


@pytest.mark.parametrize("precision", FAST_PRECISIONS)
def test_every_change_of_the_target_empties_the_cache(memory, precision: str) -> None:
    config = load_config(
        str(experiments_dir() / "paper.toml"), overrides=[f"precision={precision!r}"]
    )
    learner = DQNLearner(config, seed=0)
    batch = memory.sample(32)
    ids = batch.transition_ids
    next_obs = torch.as_tensor(batch.next_obs)

    def fresh() -> torch.Tensor:  # a forward of the target's weights as they are now
        if precision == "fp32-fast":
            return cpu.layers(list(learner.target.parameters()), next_obs, rowwise=True)
        weights = [p.to(torch.bfloat16) for p in learner.target.parameters()]
        return cpu.layers(weights, next_obs)

    def served() -> torch.Tensor:
        return learner.engine.target_values(next_obs, ids)

    assert torch.equal(served(), fresh())
    misses = learner.engine.cache.misses
    assert torch.equal(served(), fresh()) and learner.engine.cache.misses == misses  # all hits

    for _ in range(3):  # the online network moves away from the target
        learner.update(memory.sample(32))
    learner.sync_target()  # 1. a clone
    assert torch.equal(served(), fresh()) and learner.engine.cache.misses > misses

    reuse = BestTargetReuse(0.3)
    reuse.observe(100.0, learner.target)  # the best target so far is stored
    for _ in range(3):
        learner.update(memory.sample(32))
    learner.sync_target()
    before = served()
    assert reuse.observe(1.0, learner.target)  # 2. a slump puts the best target back
    after = served()
    assert torch.equal(after, fresh()) and not torch.equal(before, after)

    state = learner.state_dict()  # 3. a checkpoint load into another learner
    other = DQNLearner(dataclasses.replace(config, gamma=0.5), seed=7)
    other.engine.target_values(next_obs, ids)
    other.load_state_dict(state)
    assert torch.equal(other.engine.target_values(next_obs, ids), after)


def test_weights_version_sees_in_place_writes_and_swaps() -> None:
    net = QNetwork()
    v0 = weights_version(net)
    with torch.no_grad():
        net.head[-1].bias.add_(1.0)
    v1 = weights_version(net)
    net.head[-1].bias.data = torch.zeros(4)
    assert len({v0, v1, weights_version(net)}) == 3


def test_cache_keys_on_transition_numbers_not_slots() -> None:
    net = _fast_net(3)
    cache = TargetValueCache(capacity=4, num_actions=4)
    states = torch.randint(0, 256, (2, 2, 30, 50), dtype=torch.uint8)
    first = cache.values(_np(net), (0,), states, np.array([1, 2]))
    # number 5 lands in the slot of number 1: a different transition, so it is forwarded
    second = cache.values(_np(net), (0,), states[[1]], np.array([5]))
    assert cache.misses == 3 and torch.equal(second[0], first[1])
    assert torch.equal(cache.values(_np(net), (0,), states[[0]], np.array([1])), net(states[[0]]))
    assert cache.misses == 4
