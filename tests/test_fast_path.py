"""The fast paths (precision = "bf16": the AMX kernels in bf16; "fp32-fast": channels-last, pool
before ReLU, fused kernels in fp32) learn like the plain fp32 reference: same initial weights,
same batches, a few hundred updates, then losses and Q-values compared.

The margin is not one machine's gap: it is a share of how far the reference itself moves when
only its seed (its initial weights) changes, measured in the same test on the same CPU. A fast
path whose rounding mattered to learning would differ from the reference by as much as another
seed does; one that computes the same function rounds below that. Measured on the AMX machine
(200 updates, seeds 1 and 2 against 0): the loss curves' distance is 12 % of the nearest other
seed's for bf16 and 3 % for fp32-fast; the largest Q-value gap 32 % and 7 %; the margin is 50 %."""

import copy
import dataclasses

import numpy as np
import pytest
import torch
from engines import FAST_PRECISIONS

from dqnrobot.agent.engine.cpu import layers
from dqnrobot.agent.learner import DQNLearner
from dqnrobot.agent.network import QNetwork
from dqnrobot.agent.replay import ReplayMemory
from dqnrobot.config import Config, experiments_dir, load_config
from dqnrobot.env import make_env

UPDATES = 200
SYNC_EVERY = 100  # a few target clones, so bootstrapped targets enter the comparison
WINDOW = 50
#: Reference seeds beside seed 0 whose spread sets the margin.
OTHER_SEEDS = (1, 2)
#: The fast path's windowed mean losses may lie this share of the nearest other seed's distance
#: from the reference's (distances: root mean square over the windows).
LOSS_SHARE_OF_SEED_SPREAD = 0.5
#: max |Q_fast - Q_ref| on probe states, as a share of the smallest max |Q_ref(seed k) -
#: Q_ref(seed 0)|.
Q_SHARE_OF_SEED_SPREAD = 0.5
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
    # fp32-fast: the same function in fp32, another order of the sums (channels-last)
    with torch.no_grad():
        q_fp32 = layers(list(fast.parameters()), x)
        q_rows = layers(list(fast.parameters()), x, rowwise=True)
    assert (q_fp32 - q_ref).abs().max().item() <= 1e-5 * scale
    assert (q_rows - q_ref).abs().max().item() <= 1e-5 * scale
    # the fast path keeps the reference's parameters, names and float32 masters
    learner = DQNLearner(load_config("method-d"), seed=0)
    assert list(learner.online.state_dict()) == list(ref.state_dict())
    assert all(p.dtype == torch.float32 for p in learner.online.parameters())


def _train(config: Config, seed: int, batches: list) -> tuple[DQNLearner, np.ndarray]:
    """A learner of ``seed`` trained on ``batches``, and its windowed mean losses."""
    learner = DQNLearner(config, seed=seed)
    losses = []
    for i, batch in enumerate(batches):
        losses.append(learner.update(batch)[0])
        if (i + 1) % SYNC_EVERY == 0:
            learner.sync_target()
    return learner, np.asarray(losses).reshape(-1, WINDOW).mean(axis=1)


@pytest.fixture(scope="module")
def reference(paper: Config, memory: ReplayMemory) -> dict:
    """The plain fp32 reference at seed 0 and at OTHER_SEEDS on the same batches: what the fast
    paths are compared with, and how much a change of seed alone moves it."""
    batches = [memory.sample(32) for _ in range(UPDATES)]
    probe = memory.sample(64).obs
    fp32 = dataclasses.replace(paper, precision="fp32")
    runs = {seed: _train(fp32, seed, batches) for seed in (0, *OTHER_SEEDS)}
    init = DQNLearner(fp32, seed=0).q_values(probe, net="online")
    return {"batches": batches, "probe": probe, "runs": runs, "init": init}


@pytest.mark.parametrize("precision", FAST_PRECISIONS)
def test_fast_path_learns_like_the_reference(
    paper: Config, reference: dict, precision: str
) -> None:
    ref, ref_losses = reference["runs"][0]
    fast, fast_losses = _train(
        dataclasses.replace(paper, precision=precision), 0, reference["batches"]
    )
    assert fast.engine.describe()["name"] != "plain"  # it really is the fast engine
    fresh = DQNLearner(dataclasses.replace(paper, precision=precision), seed=0)
    assert all(
        torch.equal(a, b)
        for a, b in zip(
            DQNLearner(dataclasses.replace(paper, precision="fp32"), seed=0).online.parameters(),
            fresh.online.parameters(),
            strict=True,
        )
    )  # the same initial weights

    # distances between loss curves: the root mean square of the windows' differences
    def distance(losses: np.ndarray) -> float:
        return float(np.sqrt(np.mean((losses - ref_losses) ** 2)))

    seed_spread = min(distance(reference["runs"][s][1]) for s in OTHER_SEEDS)
    assert seed_spread > 0
    assert distance(fast_losses) <= LOSS_SHARE_OF_SEED_SPREAD * seed_spread, (
        fast_losses,
        ref_losses,
        seed_spread,
    )

    probe = reference["probe"]
    for net in ("online", "target"):
        q_ref = ref.q_values(probe, net=net)
        q_fast = fast.q_values(probe, net=net)
        q_seed_spread = min(
            np.abs(reference["runs"][s][0].q_values(probe, net=net) - q_ref).max()
            for s in OTHER_SEEDS
        )
        # training moved Q (rewards are +-10, -20), so the comparison means something
        assert np.abs(q_ref - reference["init"]).max() > 1.0
        gap = np.abs(q_fast - q_ref).max()
        assert gap <= Q_SHARE_OF_SEED_SPREAD * q_seed_spread, (net, gap, q_seed_spread)
        assert (q_fast.argmax(axis=1) == q_ref.argmax(axis=1)).mean() >= ARGMAX_AGREE
