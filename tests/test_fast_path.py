"""The fast path (precision = "bf16": channels-last, pool before ReLU, bf16 autocast) learns like
the fp32 reference: same initial weights, same batches, a few hundred updates, then losses and
Q-values compared with the tolerances stated below (docs/choices/speed.md has the measured gaps)."""

import copy
import dataclasses

import numpy as np
import pytest
import torch

from dqnrobot.agent.engine.cpu import layers
from dqnrobot.agent.learner import DQNLearner
from dqnrobot.agent.network import QNetwork
from dqnrobot.agent.replay import ReplayMemory
from dqnrobot.config import Config, experiments_dir, load_config
from dqnrobot.env import make_env

UPDATES = 300
SYNC_EVERY = 100  # a few target clones, so bootstrapped targets enter the comparison
WINDOW = 50
#: Windowed mean losses may differ by this fraction (measured: <= 1 %).
LOSS_RTOL = 0.03
#: max |Q_fast - Q_ref| on probe states, as a fraction of how far training moved Q_ref from its
#: initial values (measured: ~2 %): the rounding noise is small next to what was learned.
Q_REL_TO_LEARNED = 0.05
#: Probe states on which both pick the same greedy action (measured: 95-100 %; near-ties flip).
ARGMAX_AGREE = 0.9


@pytest.fixture(scope="module")
def paper() -> Config:
    return load_config(str(experiments_dir() / "paper.toml"))


@pytest.fixture(scope="module")
def memory() -> ReplayMemory:
    """Real camera experience: 2,000 random-policy steps on the figure-8, as in the warm-up."""
    env = make_env("figure8", "body", max_steps=1000)
    mem = ReplayMemory(2_000, seed=0)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(2_000):
        action = int(rng.integers(4))
        nxt, reward, terminated, truncated, _ = env.step(action)
        mem.add(obs, action, float(reward), nxt, terminated, truncated)
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset(options={"start": "recover" if terminated else "train"})
    env.close()
    return mem


def test_same_function_at_init() -> None:
    torch.manual_seed(0)
    ref = QNetwork()
    fast = copy.deepcopy(ref).to(memory_format=torch.channels_last)  # the CPU engine's layout
    x = torch.randint(0, 256, (16, 2, 30, 50), dtype=torch.uint8)
    with torch.no_grad():
        q_ref = ref(x)
        q_fast = layers([p.to(torch.bfloat16) for p in fast.parameters()], x)
    assert q_fast.dtype == torch.float32 and q_fast.shape == (16, 4)
    # bf16 keeps 8 bits of mantissa: ~0.4 % relative error per rounding, a few roundings deep
    scale = q_ref.abs().max().item()
    assert (q_fast - q_ref).abs().max().item() <= 0.02 * scale
    assert not torch.equal(q_fast, q_ref)  # it really is another computation
    # the fast path keeps the reference's parameters, names and float32 masters
    learner = DQNLearner(load_config("method-d"), seed=0)
    assert list(learner.online.state_dict()) == list(ref.state_dict())
    assert all(p.dtype == torch.float32 for p in learner.online.parameters())


def test_fast_path_learns_like_the_reference(paper: Config, memory: ReplayMemory) -> None:
    ref = DQNLearner(dataclasses.replace(paper, precision="fp32"), seed=0)
    fast = DQNLearner(dataclasses.replace(paper, precision="bf16"), seed=0)
    assert all(
        torch.equal(a, b)
        for a, b in zip(ref.online.parameters(), fast.online.parameters(), strict=True)
    )
    probe = memory.sample(64).obs
    q_init = ref.q_values(probe, net="online")
    losses_ref, losses_fast = [], []
    for i in range(UPDATES):
        batch = memory.sample(32)
        losses_ref.append(ref.update(batch)[0])
        losses_fast.append(fast.update(batch)[0])
        if (i + 1) % SYNC_EVERY == 0:
            ref.sync_target()
            fast.sync_target()

    lr = np.asarray(losses_ref).reshape(-1, WINDOW).mean(axis=1)
    lf = np.asarray(losses_fast).reshape(-1, WINDOW).mean(axis=1)
    np.testing.assert_allclose(lf, lr, rtol=LOSS_RTOL)

    for net in ("online", "target"):
        q_ref = ref.q_values(probe, net=net)
        q_fast = fast.q_values(probe, net=net)
        learned = np.abs(q_ref - q_init).max()
        # training moved Q (rewards are +-10, -20), so the comparison means something
        assert learned > 1.0
        assert np.abs(q_fast - q_ref).max() <= Q_REL_TO_LEARNED * learned
        assert (q_fast.argmax(axis=1) == q_ref.argmax(axis=1)).mean() >= ARGMAX_AGREE
