"""The driving loop: capture -> preprocess -> greedy action -> wheels, one action's duration each.

As in the simulation, each action's wheel speeds are held for the action's duration (0.5 s),
then the next image is taken and the next action chosen from it; the wheels keep turning through
the few milliseconds that takes. Whatever ends the loop, the end of a recording, Ctrl-C or any
error, the motors are stopped first.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dqnrobot_drive.cameras import FrameSource
from dqnrobot_drive.motors import Motors
from dqnrobot_drive.policy import Policy
from dqnrobot_drive.preprocess import Preprocessor


@dataclass(frozen=True)
class Step:
    """One step of the loop.

    Attributes:
        t: the step's number.
        action: the action taken.
        q: its state's four Q-values.
        seconds: from asking for the image to the wheel command (capture, preprocessing,
            inference and the command).
    """

    t: int
    action: int
    q: np.ndarray
    seconds: float


def preprocessor_for(
    policy: Policy, camera_hfov_deg: float | None = None, axis_row: float | None = None
) -> Preprocessor:
    """The preprocessing policy.json asks for, for a camera of the given field of view.

    Args:
        policy: the exported policy.
        camera_hfov_deg: the real camera's horizontal field of view, or None.
        axis_row: the frame row on the real camera's optical axis, or None (a level camera).
    """
    camera = policy.camera
    return Preprocessor(
        float(camera["hfov_deg"]),
        float(camera["horizon_row"]),
        policy.gray_weights,
        policy.frame_size,
        camera_hfov_deg,
        axis_row,
    )


def run(
    source: FrameSource,
    policy: Policy,
    motors: Motors,
    preprocess: Preprocessor,
    steps: int | None = None,
    pace: bool = True,
    on_step: Callable[[Step], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> list[Step]:
    """Drive until the source ends, ``steps`` actions were taken, Ctrl-C or an error.

    Args:
        source: where the images come from.
        policy: the exported network.
        motors: where the actions go.
        preprocess: images -> states (:func:`preprocessor_for`).
        steps: the most actions to take (None: until the source ends or Ctrl-C).
        pace: hold each action for its duration before the next image (False: as fast as it
            goes, for recorded input and benchmarks).
        on_step: called after each wheel command (a log line, a display).
        clock: seconds, monotonic (the tests give their own).
        sleep: waits that many seconds.

    Returns:
        every step taken.

    Raises:
        whatever the source, the network or the motors raised, KeyboardInterrupt included,
        after the motors have stopped.
    """
    taken: list[Step] = []
    try:
        while steps is None or len(taken) < steps:
            start = clock()
            image = source.read()
            if image is None:
                break
            action, q = policy.act(preprocess(image))
            motors.drive(policy.actions[action])
            step = Step(len(taken), action, q, clock() - start)
            taken.append(step)
            if on_step is not None:
                on_step(step)
            if pace:
                sleep(max(0.0, start + policy.duration - clock()))
    finally:
        motors.stop()  # before anything else happens: an error must not leave the wheels on
    return taken
