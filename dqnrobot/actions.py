"""The robot's four actions (§4.3): the one owner of their numbers and names.

The numbers are the paper's order a1..a4 and the order of the Q-network's outputs; the physics
gives them their motion, the env their reward, the analysis their labels.
"""

from __future__ import annotations

FORWARD, TURN_RIGHT, TURN_LEFT, BACKWARD = 0, 1, 2, 3
NUM_ACTIONS = 4
#: Names in the order of the numbers (and of the Q outputs q0..q3).
ACTION_NAMES = ("forward", "turn right", "turn left", "backward")


def short_name(action: int) -> str:
    """The label of an action on a figure's axis or a video frame: ``forward``, ``right``..."""
    return ACTION_NAMES[action].removeprefix("turn ")
