"""Experience replay memory D (§3, §6.1.1: 100,000 transitions, uniform minibatches of 32).

A transition's two states overlap: ``obs = (phi_{t-1}, phi_t)`` and
``next_obs = (phi_t, phi_{t+1})``, and the next transition's ``obs`` is this one's ``next_obs``.
Storing both stacks would keep every camera frame four times (6 kB a transition, 600 MB for the
paper's memory). Instead each frame is written once into a ring of frames, and a transition keeps
the ``stack + 1`` frame numbers it needs; ``sample`` gathers the stacks back from those numbers.

Frame numbers are absolute (they only grow); frame ``n`` lives in slot ``n % frame_capacity``.
A transition is alive while all its frames are still in the ring, so the stacks it rebuilds are
exactly the ones that were added, across episode boundaries (an episode's first state gets its own
frames) and across the ring's wrap-around (frame numbers never wrap, slots do).

Layout, oldest transition first at ``_start``:
    _frames (frame_capacity, H, W) uint8   every camera frame, once
    _ids    (capacity, stack + 1) int32    obs = frames[ids[:stack]], next_obs = frames[ids[1:]]
            (int32 frame numbers: 2**31 frames is ~8,000 paper runs; keeps a transition < 1.6 kB)
    _actions uint8, _rewards float32, _terminated bool   per transition
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch

from dqnrobot.errors import DqnRobotError


class Batch(NamedTuple):
    """A minibatch of transitions, numpy arrays with the batch size B first."""

    obs: np.ndarray  #: (B, stack, H, W) uint8, s_j (obs[:, -1] newest)
    actions: np.ndarray  #: (B,) int64, a_j
    rewards: np.ndarray  #: (B,) float32, r_j
    next_obs: np.ndarray  #: (B, stack, H, W) uint8, s_{j+1}
    dones: np.ndarray  #: (B,) float32, 1.0 where s_{j+1} is terminal (a collision), else 0.0
    #: (B,) int64 transition numbers (the n-th transition ever added is number n), or None: they
    #: name a transition for its whole life in the memory (the CPU engine keys values on them).
    transition_ids: np.ndarray | None = None


class ReplayMemory:
    """Uniform replay memory that stores each camera frame once.

    Args:
        capacity: most transitions kept; the oldest is evicted first (paper: 100,000).
        frame_shape: ``(H, W)`` of one gray frame (paper: 30 x 50).
        stack: frames per state (paper: 2, ``{phi_t, phi_{t-1}}``).
        seed: seed of the memory's own ``numpy.random.Generator`` used by ``sample``.
        frame_headroom: frames kept beyond ``capacity``, as a fraction of it. Each episode's first
            state needs its own frame(s) on top of the one new frame per transition, so with mean
            episode length L the memory holds ``capacity`` transitions as long as
            ``L >= 1 / frame_headroom`` (20 steps for the default); with shorter episodes the
            oldest transitions go when their frames are overwritten and ``len`` stays a little
            below ``capacity``.

    Transitions of one episode must arrive in order. After a transition with ``terminated`` or
    ``truncated``, the next ``add`` starts a new episode.
    """

    def __init__(
        self,
        capacity: int,
        frame_shape: tuple[int, int] = (30, 50),
        stack: int = 2,
        seed: int = 0,
        frame_headroom: float = 0.05,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if stack < 1:
            raise ValueError(f"stack must be >= 1, got {stack}")
        if len(frame_shape) != 2 or min(frame_shape) < 1:
            raise ValueError(f"frame_shape must be (H, W) with H, W >= 1, got {frame_shape}")
        if frame_headroom < 0:
            raise ValueError(f"frame_headroom must be >= 0, got {frame_headroom}")
        self.capacity = int(capacity)
        self.frame_shape = (int(frame_shape[0]), int(frame_shape[1]))
        self.stack = int(stack)
        self.seed = int(seed)
        self.frame_headroom = float(frame_headroom)
        # + stack + 1: even a one-transition memory must hold a whole first transition's frames.
        self.frame_capacity = self.capacity + int(self.capacity * frame_headroom) + self.stack + 1

        self._frames = np.zeros((self.frame_capacity, *self.frame_shape), dtype=np.uint8)
        self._ids = np.zeros((self.capacity, self.stack + 1), dtype=np.int32)
        self._actions = np.zeros(self.capacity, dtype=np.uint8)
        self._rewards = np.zeros(self.capacity, dtype=np.float32)
        self._terminated = np.zeros(self.capacity, dtype=bool)
        self._start = 0  # slot of the oldest transition
        self._size = 0  # transitions alive
        self._added = 0  # transitions ever added: the oldest alive is number _added - _size
        self._frames_written = 0  # absolute number of the next frame
        self._episode_open = False  # the next add continues an episode
        # frames of the last next_obs (int64 here, then int32 rows copied from _ids)
        self._last_ids: np.ndarray = np.zeros(self.stack, dtype=np.int64)
        self._rng = np.random.default_rng(self.seed)

    # ------------------------------------------------------------------ size
    def __len__(self) -> int:
        return self._size

    @property
    def nbytes(self) -> int:
        """Bytes held by the memory's arrays (allocated once, whatever ``len`` is)."""
        arrays = (self._frames, self._ids, self._actions, self._rewards, self._terminated)
        return sum(a.nbytes for a in arrays)

    def bytes_per_transition(self) -> float:
        """``nbytes / capacity``: about 1.59 kB for 30x50 frames and the default headroom."""
        return self.nbytes / self.capacity

    # ------------------------------------------------------------------ add
    def _check_stack(self, name: str, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        want = (self.stack, *self.frame_shape)
        if x.shape != want or x.dtype != np.uint8:
            raise ValueError(f"{name} must be uint8 {want}, got {x.dtype} {x.shape}")
        return x

    def _write_frame(self, frame: np.ndarray) -> int:
        n = self._frames_written
        self._frames[n % self.frame_capacity] = frame
        self._frames_written = n + 1
        return n

    def add(
        self,
        obs: np.ndarray,
        action: int,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
    ) -> None:
        """Store one transition ``(s_t, a_t, r_t, s_{t+1})``.

        Args:
            obs: ``(stack, H, W)`` uint8 state s_t, ``obs[-1]`` the newest frame.
            action: action index a_t, ``0 <= action < 256``.
            reward: reward r_t (already rewritten by Profit Sharing, where used).
            next_obs: ``(stack, H, W)`` uint8 state s_{t+1}; ``next_obs[:-1]`` must equal
                ``obs[1:]`` (the frame stack slides by one).
            terminated: s_{t+1} is terminal (collision): the Q-target bootstraps nothing.
            truncated: the episode was cut (step cap): s_{t+1} is not terminal, but the next add
                starts a new episode.

        Raises:
            ValueError: wrong shapes or dtypes, a stack that does not slide by one, or an ``obs``
                that does not continue the previous transition's ``next_obs`` within an episode.
        """
        obs = self._check_stack("obs", obs)
        next_obs = self._check_stack("next_obs", next_obs)
        if not 0 <= int(action) < 256:
            raise ValueError(f"action must be in [0, 256), got {action}")
        if not np.array_equal(next_obs[:-1], obs[1:]):
            raise ValueError("next_obs[:-1] must equal obs[1:] (a frame stack slides by one)")

        if self._episode_open:
            # The caller promised s_t is the last s_{t+1}; compare with the stored frames so a
            # broken order fails here rather than silently pairing the wrong frames. obs[-1] is
            # the frame that differs when the order breaks; the older ones ride along for free.
            stored = self._frames[self._last_ids % self.frame_capacity]
            if not np.array_equal(stored, obs):
                raise ValueError(
                    "obs does not continue the previous transition's next_obs: transitions of an "
                    "episode must be added in order (end the episode with terminated or "
                    "truncated before starting another)"
                )
            obs_ids = self._last_ids.copy()
        else:
            # A new episode: its first state's frames are stored here. Consecutive equal frames
            # (gymnasium's FrameStack pads a reset by repeating the first frame) are kept once.
            obs_ids = np.empty(self.stack, dtype=np.int64)
            for j in range(self.stack):
                if j > 0 and np.array_equal(obs[j], obs[j - 1]):
                    obs_ids[j] = obs_ids[j - 1]
                else:
                    obs_ids[j] = self._write_frame(obs[j])
        new_id = self._write_frame(next_obs[-1])

        if self._size == self.capacity:
            self._start = (self._start + 1) % self.capacity
            self._size -= 1
        slot = (self._start + self._size) % self.capacity
        self._ids[slot, : self.stack] = obs_ids
        self._ids[slot, self.stack] = new_id
        self._actions[slot] = action
        self._rewards[slot] = reward
        self._terminated[slot] = bool(terminated)
        self._size += 1
        self._added += 1
        # Evict the oldest transitions whose frames the ring has just overwritten. Frame numbers
        # grow with the transitions, so they are always the oldest ones.
        oldest_alive = self._frames_written - self.frame_capacity
        while self._size > 0 and self._ids[self._start].min() < oldest_alive:
            self._start = (self._start + 1) % self.capacity
            self._size -= 1

        self._last_ids = self._ids[slot, 1:].copy()
        self._episode_open = not (terminated or truncated)

    # ------------------------------------------------------------------ sample
    def sample(self, batch_size: int) -> Batch:
        """A minibatch drawn uniformly, with replacement, from the stored transitions.

        Args:
            batch_size: transitions in the minibatch; at most ``len(self)``.

        Raises:
            ValueError: ``batch_size`` < 1 or more than the transitions stored.
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if batch_size > self._size:
            raise ValueError(f"cannot sample {batch_size} transitions, only {self._size} stored")
        ages = self._rng.integers(0, self._size, size=batch_size)  # 0 = the oldest alive
        slots = (self._start + ages) % self.capacity
        slots_ids = self._ids[slots] % self.frame_capacity  # (B, stack + 1)
        return Batch(
            obs=self._frames[slots_ids[:, : self.stack]],
            actions=self._actions[slots].astype(np.int64),
            rewards=self._rewards[slots].copy(),
            next_obs=self._frames[slots_ids[:, 1:]],
            dones=self._terminated[slots].astype(np.float32),
            transition_ids=self._added - self._size + ages,
        )

    def transition(self, i: int) -> Batch:
        """The i-th stored transition, oldest first (``i = -1`` the newest), as a batch of one."""
        if not -self._size <= i < self._size:
            raise IndexError(f"transition {i} out of range for {self._size} stored")
        slot = (self._start + i % self._size) % self.capacity
        ids = self._ids[slot] % self.frame_capacity
        return Batch(
            obs=self._frames[ids[None, : self.stack]],
            actions=self._actions[[slot]].astype(np.int64),
            rewards=self._rewards[[slot]].copy(),
            next_obs=self._frames[ids[None, 1:]],
            dones=self._terminated[[slot]].astype(np.float32),
            transition_ids=np.array([self._added - self._size + i % self._size], dtype=np.int64),
        )

    def transition_ids(self) -> np.ndarray:
        """``(len,)`` int64 numbers of the stored transitions, oldest first, as
        ``Batch.transition_ids`` names them."""
        return np.arange(self._added - self._size, self._added, dtype=np.int64)

    def next_states(self, ids: np.ndarray) -> np.ndarray:
        """``(len(ids), stack, H, W)`` uint8 next states s_{j+1} of stored transitions, by number.

        Raises:
            IndexError: a number that is not a stored transition's (evicted or not yet added).
        """
        ages = np.asarray(ids, dtype=np.int64) - (self._added - self._size)
        if ages.size and (ages.min() < 0 or ages.max() >= self._size):
            raise IndexError(
                f"transition numbers must be in [{self._added - self._size}, {self._added}), "
                f"got {int(np.min(ids))}..{int(np.max(ids))}"
            )
        slots = (self._start + ages) % self.capacity
        return self._frames[self._ids[slots, 1:] % self.frame_capacity]

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue identically: torch tensors and plain Python values only
        (``torch.load(weights_only=True)`` reads it). Only live transitions and the frames they
        use are saved, oldest first, so an early checkpoint is small."""
        order = (self._start + np.arange(self._size)) % self.capacity
        first_frame = int(self._ids[order].min()) if self._size else self._frames_written
        if self._episode_open:
            first_frame = min(first_frame, int(self._last_ids.min()))
        frame_numbers = np.arange(first_frame, self._frames_written) % self.frame_capacity
        return {
            "capacity": self.capacity,
            "frame_shape": list(self.frame_shape),
            "stack": self.stack,
            "frame_capacity": self.frame_capacity,
            "frames_written": self._frames_written,
            "added": self._added,
            "first_frame": first_frame,
            "frames": torch.from_numpy(self._frames[frame_numbers]),
            "ids": torch.from_numpy(self._ids[order]),
            "actions": torch.from_numpy(self._actions[order]),
            "rewards": torch.from_numpy(self._rewards[order]),
            "terminated": torch.from_numpy(self._terminated[order]),
            "episode_open": self._episode_open,
            "last_ids": self._last_ids.tolist(),
            "rng": self._rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from ``state_dict()``; the memory must have the same capacity, frame shape,
        stack and headroom. Raises DqnRobotError when the checkpoint does not fit."""
        mine = {
            "capacity": self.capacity,
            "frame_shape": list(self.frame_shape),
            "stack": self.stack,
            "frame_capacity": self.frame_capacity,
        }
        theirs = {k: state.get(k) for k in mine}
        if theirs != mine:
            raise DqnRobotError(f"replay checkpoint {theirs} does not fit this memory {mine}")
        size = int(state["ids"].shape[0])
        first, written = int(state["first_frame"]), int(state["frames_written"])
        self._frames[np.arange(first, written) % self.frame_capacity] = state["frames"].numpy()
        self._start = 0
        self._size = size
        self._ids[:size] = state["ids"].numpy()
        self._actions[:size] = state["actions"].numpy()
        self._rewards[:size] = state["rewards"].numpy()
        self._terminated[:size] = state["terminated"].numpy()
        self._frames_written = written
        # Checkpoints from before transition numbers existed: number the live ones from 0.
        self._added = int(state.get("added", size))
        self._episode_open = bool(state["episode_open"])
        self._last_ids = np.asarray(state["last_ids"], dtype=np.int64)
        self._rng = np.random.default_rng()
        self._rng.bit_generator.state = state["rng"]
