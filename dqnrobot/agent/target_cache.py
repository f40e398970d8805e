"""Q-hat(s', .) of replayed transitions, kept until the target network changes.

The target network Q-hat is frozen for C = 5,000 steps between clones (§3, Fig. 2), and a
transition's next state never changes, so Q-hat(s_{j+1}, .) is the same number every time the
transition is drawn within one target period. With the paper's numbers a transition is drawn
32 x 5,000 / 100,000 = 1.6 times per period on average, so about half the target forwards of a
full memory recompute a value already computed. This cache keeps them: the learner forwards only
the transitions it has not seen since the target last changed.

It changes no number: on the CPU the network's output for one state does not depend on which other
states share its batch (tests/test_target_cache.py checks this bit for bit), so a cached value is
exactly the value a fresh forward would give. It is therefore not a setting and not part of a
checkpoint: a resumed run refills it with the same values.

Given the replay memory the minibatch came from, a miss fills the value of every stored
transition the cache lacks, in chunks of ``FILL_CHUNK`` states, not just the minibatch's few: a
forward costs ~35 us a state in a chunk of 128 against ~100 us in the ~16 misses of one minibatch
(docs/choices/speed.md). Right after the target changes that is the whole memory (100,000
states once per C = 5,000 steps: 20 a step); afterwards only the transitions added since the last
fill, about 80 at a time. Every drawn value is then served from the cache. The values are the same
bits either way, for the reason above.

"Changed" is read off the target's parameters themselves: every in-place write to a tensor
(``load_state_dict``, ``copy_``, an optimiser step) bumps its autograd version counter, so a clone
(``sync_target``), a best-target reuse (``BestTargetReuse.observe``) or a checkpoint load empties
the cache without any caller having to remember to.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from dqnrobot.agent.replay import ReplayMemory

#: States per forward when the cache fills itself from the replay memory: the cheapest per state
#: of 16-1024 on this CPU with one thread (34 us at 128, 36 at 256, 42 at 64, 65 at 32).
FILL_CHUNK = 128


def weights_version(net: nn.Module) -> tuple[int, ...]:
    """Where ``net``'s parameters and buffers live and their autograd version counters: any
    in-place write to any of them (``Tensor._version``, the counter autograd itself relies on to
    detect in-place changes), or a tensor swapped for another, changes this tuple."""
    return tuple(x for t in (*net.parameters(), *net.buffers()) for x in (t.data_ptr(), t._version))


class TargetValueCache:
    """Q-hat(s', .) per transition number, valid while the target network's weights are unchanged.

    Args:
        capacity: entries kept, at least the replay memory's capacity: entry ``n % capacity``
            holds transition number ``n`` (``Batch.transition_ids``), and the transitions alive
            in a memory of that capacity have distinct entries.
        num_actions: Q-values per state (paper: 4).
    """

    def __init__(self, capacity: int, num_actions: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self._ids = np.full(self.capacity, -1, dtype=np.int64)
        self._values = np.zeros((self.capacity, num_actions), dtype=np.float32)
        self._version: tuple[int, ...] | None = None
        self._shadow: nn.Module | None = None  # bf16 copy of the target, see _forward
        self.hits = 0  #: values served from the cache since construction
        self.misses = 0  #: values not in the cache when asked for (each forwarded or filled)
        self.forwarded = 0  #: states forwarded through the target, by fills and for misses

    def target_q(
        self,
        target: nn.Module,
        next_obs: torch.Tensor,
        ids: np.ndarray,
        memory: ReplayMemory | None = None,
    ) -> torch.Tensor:
        """Q-hat(s', .) ``(B, num_actions)`` float32 for a minibatch, forwarding only the misses.

        Args:
            target: the target network Q-hat.
            next_obs: ``(B, stack, H, W)`` next states on the target's device.
            ids: ``(B,)`` int64 transition numbers of those next states (``Batch.transition_ids``).
            memory: the replay memory the minibatch was drawn from; with it a miss fills the
                values of all its transitions the cache lacks (see the module docstring).
        """
        version = weights_version(target)
        if version != self._version:
            self._ids.fill(-1)
            self._version = version
            self._shadow = None
        ids = np.asarray(ids, dtype=np.int64)
        slots = ids % self.capacity
        miss = self._ids[slots] != ids
        n_miss = int(miss.sum())
        if n_miss and memory is not None:
            self._fill(target, memory, next_obs.device)
            miss = self._ids[slots] != ids  # numbers the memory does not hold stay misses
        if miss.any():
            rows = torch.from_numpy(np.flatnonzero(miss)).to(next_obs.device)
            fresh = self._forward(target, next_obs.index_select(0, rows))
            # A transition drawn twice in one batch is forwarded twice and stored twice, the same.
            self._values[slots[miss]] = fresh
            self._ids[slots[miss]] = ids[miss]
            self.forwarded += len(fresh)
        self.hits += len(ids) - n_miss
        self.misses += n_miss
        return torch.from_numpy(self._values[slots]).to(next_obs.device)

    def _fill(self, target: nn.Module, memory: ReplayMemory, device: torch.device) -> None:
        """Forward, in chunks, every transition stored in ``memory`` that the cache lacks."""
        if memory.capacity > self.capacity:
            raise ValueError(
                f"a memory of {memory.capacity} transitions needs a cache of at least as many "
                f"entries, this one has {self.capacity}"
            )
        stored = memory.transition_ids()
        lacking = stored[self._ids[stored % self.capacity] != stored]
        for start in range(0, len(lacking), FILL_CHUNK):
            chunk = lacking[start : start + FILL_CHUNK]
            states = torch.from_numpy(memory.next_states(chunk)).to(device)
            self._values[chunk % self.capacity] = self._forward(target, states)
            self._ids[chunk % self.capacity] = chunk
            self.forwarded += len(chunk)

    def _forward(self, target: nn.Module, states: torch.Tensor) -> np.ndarray:
        # The CPU fast path computes in bf16 under autocast, which casts every weight to bf16 on
        # every call. The target's weights stay put for a whole target period, so cast them once:
        # a bf16 copy of the network gives the same bits without the casts.
        if getattr(target, "precision", None) == "bf16" and states.device.type == "cpu":
            if self._shadow is None:
                self._shadow = copy.deepcopy(target).to(torch.bfloat16)
            target = self._shadow
        return target(states).float().cpu().numpy()
