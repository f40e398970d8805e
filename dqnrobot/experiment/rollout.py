"""One greedy episode from a test start pose: how the training's test runs (§6.1.1) and
Experiment 2 (§6.2) both drive a trained network."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dqnrobot.actions import TURN_LEFT, TURN_RIGHT
from dqnrobot.layout import TRAJECTORY_DECIMALS, as_float32

#: Called once per state of an episode with ``(obs, q, info, env)``: the video hooks in here.
StepHook = Callable[[np.ndarray, np.ndarray, dict[str, Any], Any], None]


@dataclass
class Episode:
    """One greedy episode.

    Attributes:
        reward: accumulated reward.
        steps: actions taken.
        collided: whether it ended on a wall.
        far_steps: steps that ended far from the wall (``info["far"]``).
        left_turns: how often action 2 (turn left) was taken.
        right_turns: how often action 1 (turn right) was taken.
        rows: one dict per step: the pose, minimum sensor reading and Q-values of the state where
            the action was chosen, then the action, its reward and whether it collided (the
            trajectories.csv columns without ``test`` and ``start_index``).
    """

    reward: float = 0.0
    steps: int = 0
    collided: bool = False
    far_steps: int = 0
    left_turns: int = 0
    right_turns: int = 0
    rows: list[dict[str, Any]] = field(default_factory=list)

    @property
    def far_share(self) -> float:
        """Share of steps that ended far from the wall."""
        return self.far_steps / self.steps if self.steps else 0.0


def greedy_episode(
    env: Any,
    q_values: Callable[[np.ndarray], np.ndarray],
    start_index: int,
    reset_seed: int,
    hook: StepHook | None = None,
) -> Episode:
    """Drive greedily from test start ``start_index`` until a collision or the env's step cap.

    Args:
        env: an env from ``make_env(track, camera, max_steps=...)``; its cap ends the episode.
        q_values: the four Q-values of one stacked observation; the action is their argmax
            (ties: the lowest action).
        start_index: index into the course's test start poses.
        reset_seed: the seed of the episode's ``reset``.
        hook: called with ``(obs, q, info, env)`` for every state, the final one included (its
            ``q`` is computed too, so a video can show it).
    """
    obs, info = env.reset(seed=reset_seed, options={"start": "test", "index": start_index})
    ep = Episode()
    while True:
        q = q_values(obs)
        if hook is not None:
            hook(obs, q, info, env)
        action = int(np.argmax(q))
        x, y, heading = (round(float(v), TRAJECTORY_DECIMALS) for v in info["pose"])
        min_sensor = round(float(np.min(info["sensors"])), TRAJECTORY_DECIMALS)
        obs, reward, terminated, truncated, info = env.step(action)
        ep.collided = bool(info["collided"])
        ep.rows.append(
            {
                "t": ep.steps,
                "x": x,
                "y": y,
                "heading": heading,
                "action": action,
                "reward": float(reward),
                "collided": ep.collided,
                "min_sensor": min_sensor,
                **{f"q{a}": as_float32(q[a]) for a in range(len(q))},
            }
        )
        ep.reward += float(reward)
        ep.steps += 1
        ep.far_steps += bool(info["far"])
        ep.left_turns += action == TURN_LEFT
        ep.right_turns += action == TURN_RIGHT
        if terminated or truncated:
            if hook is not None:
                hook(obs, q_values(obs), info, env)
            return ep
