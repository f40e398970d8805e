"""The bench's yardstick and the pieces every bench job shares: a plain fp32 eager DQN update of
the paper's network written without the project's code (:class:`YardstickUpdate`), a replay
memory of random frames (:func:`random_memory`), the torch thread count of a measurement
(:func:`torch_threads`) and alternating timing rounds (:func:`interleaved`).
"""

from __future__ import annotations

import contextlib
import copy
import statistics
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dqnrobot.config import Config

#: Torch threads of every measurement: one, as each of the two jobs of `dqnrobot run` on a
#: 2-core machine gets (experiment/backends/base.py, threads_per_job).
THREADS = 1


class YardstickUpdate:
    """The yardstick: a plain fp32, eager, contiguous-NCHW DQN update of the paper's network
    (conv 32@8x8 -> ReLU -> 2x2 max-pool -> conv 32@8x8 -> ReLU -> 2x2 max-pool -> FC 256 -> 4),
    written without any of the project's code so that a change there cannot move the yardstick.

    Args:
        config: gives gamma and the RMSProp constants (the same the learner uses).
        seed: seeds the initial weights.
    """

    def __init__(self, config: Config, seed: int = 0) -> None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.online = nn.Sequential(
                nn.Conv2d(2, 32, 8),
                nn.ReLU(),
                nn.MaxPool2d(2),
                nn.Conv2d(32, 32, 8),
                nn.ReLU(),
                nn.MaxPool2d(2),
                nn.Flatten(),
                nn.Linear(448, 256),
                nn.ReLU(),
                nn.Linear(256, 4),
            )
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        self.gamma = config.gamma
        self.optimizer = torch.optim.RMSprop(
            self.online.parameters(),
            lr=config.learning_rate,
            alpha=config.rmsprop_alpha,
            eps=config.rmsprop_eps,
        )

    def update(self, batch: Any) -> float:
        """One update on a numpy ``Batch`` from ``ReplayMemory.sample``; returns the loss."""
        obs = torch.as_tensor(batch.obs).float() / 255.0
        next_obs = torch.as_tensor(batch.next_obs).float() / 255.0
        actions = torch.as_tensor(batch.actions, dtype=torch.int64)
        rewards = torch.as_tensor(batch.rewards, dtype=torch.float32)
        dones = torch.as_tensor(batch.dones, dtype=torch.float32)
        with torch.no_grad():
            y = rewards + self.gamma * (1.0 - dones) * self.target(next_obs).max(dim=1).values
        q = self.online(obs).gather(1, actions.unsqueeze(1)).squeeze(1)
        loss = F.mse_loss(q, y)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return float(loss.item())


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch threads, then put the number back."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def random_memory(capacity: int, transitions: int, seed: int = 0) -> Any:
    """A ReplayMemory holding ``transitions`` transitions of random frames in episodes of 200.

    Args:
        capacity: the memory's capacity.
        transitions: how many transitions to add.
        seed: seeds the frames, actions, rewards and the memory's sampling.
    """
    from dqnrobot.agent.replay import ReplayMemory

    rng = np.random.default_rng(seed)
    memory = ReplayMemory(capacity, seed=seed)
    # A pool of frames reused in a shifting order: drawing 100k fresh random frames would cost
    # more time than the memory itself, and the memory copies whatever it is given.
    pool = rng.integers(0, 256, (257, 30, 50), dtype=np.uint8)
    obs = np.stack([pool[0], pool[0]])
    for t in range(transitions):
        end = (t + 1) % 200 == 0
        nxt = np.stack([obs[1], pool[(t * 7 + 1) % 257]])
        memory.add(obs, int(rng.integers(4)), float(rng.normal()), nxt, end, False)
        obs = np.stack([pool[t % 257], pool[t % 257]]) if end else nxt
    return memory


def interleaved(
    fns: dict[str, Callable[[], Any]], rounds: int, per_round: int
) -> dict[str, tuple[float, float]]:
    """Median (CPU ms, wall ms) per call of each fn, timed in alternating rounds.

    Args:
        fns: name -> the call to time.
        rounds: rounds; each times every fn once.
        per_round: calls of a fn per round.
    """
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    wall: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            c0, w0 = time.process_time(), time.perf_counter()
            for _ in range(per_round):
                fn()
            cpu[k].append((time.process_time() - c0) / per_round * 1e3)
            wall[k].append((time.perf_counter() - w0) / per_round * 1e3)
    return {k: (statistics.median(cpu[k]), statistics.median(wall[k])) for k in fns}
