"""Which start poses of a course cannot be survived without reversing.

Some of the paper's 24 test starts face a wall closer than the robot can turn away from: a turn
action moves 7 cm for 13.2°, a circle of radius 0.30 m, and a loop point facing the outer wall has
it ~0.2 m ahead. From such a start every greedy policy that does not reverse collides, so its test
reward says nothing about how well the network learned. The paper's measure (one random start per
test) mixes these in; the probe's summary reports them apart.

The search is exact for the robot's own physics: a depth-first search over the three actions that
do not reverse (forward, right, left), pruned at the first collision, looking for any sequence that
survives ``horizon`` actions.
"""

from __future__ import annotations

import functools

from dqnrobot.actions import FORWARD, TURN_LEFT, TURN_RIGHT
from dqnrobot.world.physics import Physics, RobotSpec
from dqnrobot.world.track import Track

#: Actions that survive this many steps (0.8 m of forward travel) count as getting away.
SURVIVAL_HORIZON = 16
#: Forward first, then the turns: a start along the road is cleared by its first path.
_ACTIONS = (FORWARD, TURN_LEFT, TURN_RIGHT)


def survives_without_reversing(
    physics: Physics, pose: tuple[float, float, float], horizon: int = SURVIVAL_HORIZON
) -> bool:
    """True when some sequence of forward/turn actions from ``pose`` avoids every wall for
    ``horizon`` actions.

    Args:
        physics: a Physics of the course (its state is overwritten).
        pose: the start pose (x, y, heading).
        horizon: actions to survive.
    """
    physics.reset(*pose)

    def search(depth: int) -> bool:
        if depth == horizon:
            return True
        state = physics.state()
        for action in _ACTIONS:
            if not physics.step(action) and search(depth + 1):
                return True
            physics.set_state(state)
        return False

    return search(0)


@functools.lru_cache(maxsize=16)
def _needing_reversal(track: Track, horizon: int) -> tuple[int, ...]:
    physics = Physics(track.walls, RobotSpec())
    return tuple(
        i
        for i, pose in enumerate(track.test_starts)
        if not survives_without_reversing(physics, pose, horizon)
    )


def starts_needing_reversal(track: Track, horizon: int = SURVIVAL_HORIZON) -> tuple[int, ...]:
    """Indices of ``track.test_starts`` from which only reversing avoids a collision.

    Args:
        track: the course (tracks are cached by ``load_track``, so is this answer).
        horizon: actions a start must be survivable for.
    """
    return _needing_reversal(track, horizon)
