"""The paper's two modifications of DQN (§5): Profit Sharing of the collision penalty (§5.2) and
reuse of the best target network (§5.1). Both sit beside the learner, not inside it:

    env -> ProfitSharing.push -> ReplayMemory.add          (rewards rewritten on the way in)
    test run -> BestTargetReuse.observe(reward, target)    (target replaced after a slump)
"""

from __future__ import annotations

from collections import deque
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn


class Transition(NamedTuple):
    """One step of experience, in the argument order of ``ReplayMemory.add``."""

    obs: np.ndarray  #: (2, 30, 50) uint8 s_t
    action: int  #: a_t
    reward: float  #: r_t
    next_obs: np.ndarray  #: (2, 30, 50) uint8 s_{t+1}
    terminated: bool  #: s_{t+1} terminal (collision)
    truncated: bool  #: episode cut at the step cap


class ProfitSharing:
    """A FIFO of the last K transitions between the loop and the replay memory (§5.2, eq. 1).

    When a transition with reward ``trigger_reward`` (the -20 collision penalty) arrives, the K
    transitions before it get ``r_{t-i} = alpha**i * r_t`` (i = 1..K; the old reward is replaced,
    not added to) and all are released for the replay memory. Otherwise the FIFO holds the last K
    and releases the oldest once it holds more, so a transition reaches the memory K steps late.

    Args:
        k: K, how many transitions before the trigger are rewritten (paper: 5).
        alpha: damping factor, ``0 < alpha < 1`` (paper: 0.7).
        trigger_reward: the reward that is shared backwards (paper: only the -20 penalty). It is
            compared with ``==``: the environment gives it as an exact constant.

    Usage: ``for t in ps.push(transition): memory.add(*t)``. Set ``enabled = False`` to switch it
    off mid-run: the next ``push`` releases what is pending, unchanged, and then passes through.
    """

    def __init__(self, k: int = 5, alpha: float = 0.7, trigger_reward: float = -20.0) -> None:
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        if not 0.0 < alpha < 1.0:
            raise ValueError(f"alpha must be in (0, 1), got {alpha}")
        self.k = int(k)
        self.alpha = float(alpha)
        self.trigger_reward = float(trigger_reward)
        self.enabled = True
        self.triggers = 0  #: how many times the penalty was shared
        self._pending: deque[Transition] = deque()

    def __len__(self) -> int:
        """Transitions held back, not yet released."""
        return len(self._pending)

    def push(self, transition: Transition | tuple[Any, ...]) -> list[Transition]:
        """Take the newest transition; return those now ready for the replay memory, oldest first.

        Args:
            transition: ``(obs, action, reward, next_obs, terminated, truncated)``.

        An episode's end (``terminated`` or ``truncated``) releases everything, so a penalty is
        never shared back into the previous episode.
        """
        t = Transition(*transition)
        if not self.enabled:
            return [*self.flush(), t]
        if t.reward == self.trigger_reward:
            # _pending[-1] is r_{t-1}: i counts back from the newest.
            n = len(self._pending)
            shared = [
                p._replace(reward=self.alpha ** (n - j) * self.trigger_reward)
                for j, p in enumerate(self._pending)
            ]
            self._pending.clear()
            self.triggers += 1
            return [*shared, t]
        self._pending.append(t)
        if t.terminated or t.truncated:
            return self.flush()
        if len(self._pending) > self.k:
            return [self._pending.popleft()]
        return []

    def flush(self) -> list[Transition]:
        """Release everything pending, rewards unchanged (an episode ended without the trigger,
        or the run stops)."""
        out = list(self._pending)
        self._pending.clear()
        return out

    def state_dict(self) -> dict[str, Any]:
        """Settings and pending transitions as tensors and plain values (weights_only-loadable)."""
        return {
            "k": self.k,
            "alpha": self.alpha,
            "trigger_reward": self.trigger_reward,
            "enabled": self.enabled,
            "triggers": self.triggers,
            "pending": [
                {
                    "obs": torch.from_numpy(np.array(t.obs)),
                    "action": int(t.action),
                    "reward": float(t.reward),
                    "next_obs": torch.from_numpy(np.array(t.next_obs)),
                    "terminated": bool(t.terminated),
                    "truncated": bool(t.truncated),
                }
                for t in self._pending
            ],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from ``state_dict()`` (settings included)."""
        self.k = int(state["k"])
        self.alpha = float(state["alpha"])
        self.trigger_reward = float(state["trigger_reward"])
        self.enabled = bool(state["enabled"])
        self.triggers = int(state["triggers"])
        self._pending = deque(
            Transition(
                p["obs"].numpy(),
                p["action"],
                p["reward"],
                p["next_obs"].numpy(),
                p["terminated"],
                p["truncated"],
            )
            for p in state["pending"]
        )


class BestTargetReuse:
    """Keep the best target network so far; after a slump, put it back (§5.1, §6.1.1).

    Call ``observe`` after every test run with the reward that run got and the target network it
    was driven by. A reward above the best so far stores a copy of that target's weights. A reward
    below ``threshold * best`` (30 % in the paper) loads the stored weights into the target and
    returns True. The online network is left alone; the next regular sync overwrites the target
    again, as in the paper's Fig. 2 loop.

    Only a positive best can fire: with best <= 0, "less than 30 % of the best" would hold for
    every non-improving reward (0.3 * -100 = -30 > -100), so the rule would fire after every test
    and reward nothing; the paper's rule is about a sudden fall from a good run.

    Args:
        threshold: fraction of the best reward below which the best target is reused (paper: 0.3).
    """

    def __init__(self, threshold: float = 0.3) -> None:
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {threshold}")
        self.threshold = float(threshold)
        self.best_reward: float | None = None
        self.best_state: dict[str, torch.Tensor] | None = None  #: weights of the best target
        self.fired = 0  #: how many times the best target was put back

    def observe(self, test_reward: float, target: nn.Module) -> bool:
        """Record one test run; return True when ``target`` was replaced by the best one.

        Args:
            test_reward: the total reward of the test run just done.
            target: the target network that drove the run (its weights are copied or replaced).
        """
        test_reward = float(test_reward)
        if self.best_reward is None or test_reward > self.best_reward:
            self.best_reward = test_reward
            self.best_state = {k: v.detach().clone() for k, v in target.state_dict().items()}
            return False
        if self.best_reward > 0 and test_reward < self.threshold * self.best_reward:
            assert self.best_state is not None  # set together with best_reward
            target.load_state_dict(self.best_state)
            self.fired += 1
            return True
        return False

    def state_dict(self) -> dict[str, Any]:
        """Threshold, best reward and best weights (None before the first test)."""
        return {
            "threshold": self.threshold,
            "best_reward": self.best_reward,
            "best_state": self.best_state,
            "fired": self.fired,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from ``state_dict()``."""
        self.threshold = float(state["threshold"])
        self.best_reward = None if state["best_reward"] is None else float(state["best_reward"])
        best = state["best_state"]
        self.best_state = None if best is None else {k: v.clone() for k, v in best.items()}
        self.fired = int(state["fired"])
