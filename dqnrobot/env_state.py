"""The snapshot of a whole (wrapped) env mid-episode, for checkpoints: what RobotEnv holds
(:meth:`~dqnrobot.env.RobotEnv.get_state`) and what its gymnasium wrappers hold (TimeLimit's step
count, the frame stack, OrderEnforcing's reset flag), as plain Python values that ``torch.save``
+ ``torch.load(weights_only=True)`` round-trip.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import FrameStackObservation, OrderEnforcing, TimeLimit

from dqnrobot.env import RobotEnv
from dqnrobot.errors import DqnRobotError


def _chain(env: gym.Env) -> list[gym.Env]:
    out = [env]
    while isinstance(out[-1], gym.Wrapper):
        out.append(out[-1].env)
    if not isinstance(out[-1], RobotEnv):
        raise DqnRobotError(f"not a dqnrobot env: the innermost env is {type(out[-1]).__name__}")
    return out


def snapshot(env: gym.Env) -> dict[str, Any]:
    """The whole state of a (wrapped) RobotEnv mid-episode, as plain Python values.

    Holds the body's pose and velocities, the step counters of RobotEnv and TimeLimit, the
    frame-stack contents, the trail and the RNG state; ``torch.save`` +
    ``torch.load(weights_only=True)`` round-trip it.

    Args:
        env: a RobotEnv or any gymnasium wrapper chain around one (``make_env``, ``gym.make``).
    """
    layers = []
    for e in _chain(env):
        state: dict[str, Any] = {"type": type(e).__name__}
        if isinstance(e, RobotEnv):
            state["env"] = e.get_state()
        elif isinstance(e, TimeLimit):
            state["elapsed_steps"] = e._elapsed_steps
        elif isinstance(e, FrameStackObservation):
            state["frames"] = [np.asarray(f).tolist() for f in e.obs_queue]
        elif isinstance(e, OrderEnforcing):
            state["has_reset"] = e._has_reset
        layers.append(state)
    return {"kind": "dqnrobot-env", "version": 1, "layers": layers}


def restore(env: gym.Env, state: dict[str, Any]) -> None:
    """Put a snapshot into an env built the same way; the next steps then repeat the original's.

    Args:
        env: an env with the same wrapper chain as the one the snapshot came from.
        state: a dict from :func:`snapshot`.

    Raises:
        DqnRobotError: the snapshot is not one, or its wrapper chain differs from ``env``'s.
    """
    if not isinstance(state, dict) or state.get("kind") != "dqnrobot-env":
        raise DqnRobotError("not an env snapshot (made by dqnrobot.env_state.snapshot)")
    chain = _chain(env)
    layers = state["layers"]
    have = [type(e).__name__ for e in chain]
    want = [layer["type"] for layer in layers]
    if have != want:
        raise DqnRobotError(f"snapshot wrappers {want} do not match the env's {have}")
    for e, layer in zip(chain, layers, strict=True):
        if isinstance(e, RobotEnv):
            e.set_state(layer["env"])
        elif isinstance(e, TimeLimit):
            e._elapsed_steps = layer["elapsed_steps"]
        elif isinstance(e, FrameStackObservation):
            space = e.env.observation_space
            frames = [
                np.asarray(f, dtype=space.dtype).reshape(space.shape) for f in layer["frames"]
            ]
            e.obs_queue = deque(frames, maxlen=e.stack_size)
        elif isinstance(e, OrderEnforcing):
            e._has_reset = layer["has_reset"]
