"""What the env needs from a world: one small interface, two builds of it.

:class:`World` is everything :class:`~dqnrobot.env.RobotEnv` asks of the simulated robot and its
course: put the robot at a pose, drive one action (-> touched a wall or not), read the 8 distance
sensors and the camera frame, and hand over its whole state for a snapshot. Rewards, starts, the
restart after a collision, noise on the pixels and the Gymnasium contract live in the env, once,
over whichever world the config names (``world = "pymunk"`` or ``"pybullet"``):

* :class:`~dqnrobot.world.pymunk_world.PymunkWorld`: our 2D course (pymunk contacts, kinematic
  wheels, the raycast camera of :mod:`dqnrobot.world.camera`), the world of every published run;
* :class:`~dqnrobot.world.bullet.BulletWorld`: a second, independent 3D world in pybullet (rigid
  bodies, wheels driven by its motors, its CPU renderer), the cross-check of issue 35.

:class:`WorldOptions` holds what the config says about the world itself (which one, the wheels'
slip, what a wall contact does); :func:`build_world` makes the world it names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from dqnrobot.world.camera import MountGeometry
    from dqnrobot.world.physics import RobotSpec
    from dqnrobot.world.track import Pose, Track

#: The worlds a config may name (``world`` key).
WORLDS = ("pymunk", "pybullet")
#: What a wall contact does (``wall_contact`` key): "slide" (the velocity's component into the
#: wall is dropped, the robot slides along it: every published run) or "stop" (the robot stops
#: moving while its velocity points into the wall: Webots' kinematics mode, "will not slide on a
#: wall").
WALL_CONTACTS = ("slide", "stop")
#: Webots' default basic time step (s): its DifferentialWheels node draws a new slip factor per
#: wheel every simulation step, so our slip is drawn this often (``wheel_slip`` key).
SLIP_PERIOD = 0.032


@dataclass(frozen=True)
class WorldOptions:
    """The world's own settings, from the config's ``world``, ``wheel_slip``, ``wall_contact``.

    Attributes:
        world: ``"pymunk"`` (ours) or ``"pybullet"`` (the 3D cross-check).
        wheel_slip: s of Webots' DifferentialWheels ``slipNoise``: each wheel's speed is
            multiplied by ``1 + U(-s, s)``, drawn independently per wheel every
            :data:`SLIP_PERIOD` of simulated time; 0 draws no random numbers.
        wall_contact: ``"slide"`` or ``"stop"`` (:data:`WALL_CONTACTS`).
    """

    world: str = "pymunk"
    wheel_slip: float = 0.0
    wall_contact: str = "slide"


class World(Protocol):
    """One robot on one course, as the env drives it.

    Poses are ``(x, y, heading)``: metres, heading in radians, 0 = +x, counter-clockwise, wrapped
    into [-pi, pi). A world owns no random generator: whatever it draws (wheel slip) it draws
    from the ``rng`` handed to :meth:`drive`, the env's, so the env's seed and snapshot cover it.
    """

    #: the robot's dimensions and the motion each action asks for
    spec: RobotSpec

    def reset(self, pose: Pose) -> None:
        """Put the robot at rest at ``pose``, with no contact remembered from before."""
        ...

    def drive(
        self,
        action: int,
        rng: np.random.Generator,
        distance_factor: float = 1.0,
        angle_factor: float = 1.0,
    ) -> bool:
        """Drive one action (0 forward, 1 right, 2 left, 3 backward); True if it touched a wall.

        ``distance_factor`` and ``angle_factor`` scale the action's travel and turn (the env's
        actuator noise; 1 = exact).
        """
        ...

    @property
    def pose(self) -> Pose:
        """The robot's pose now."""
        ...

    def sensors(self) -> np.ndarray:
        """The 8 distance sensors now: float64 (8,), sensor k at ``heading + k * 45 deg``,
        the distance from the body's surface to the first wall, in [0.01, 0.70] m."""
        ...

    def frame(self) -> np.ndarray:
        """The camera frame now: (30, 50, 3) uint8 RGB, row 0 at the top."""
        ...

    def state(self) -> dict[str, Any]:
        """The whole state as plain Python values (``torch.save``/``weights_only`` safe)."""
        ...

    def set_state(self, state: dict[str, Any]) -> None:
        """Put back what :meth:`state` returned; the next :meth:`drive` calls then repeat the
        original's, and an uninterrupted run that round-trips its state does the same."""
        ...

    def close(self) -> None:
        """Release what the world holds outside Python (pybullet's physics client)."""
        ...


def build_world(
    options: WorldOptions,
    track: Track,
    spec: RobotSpec,
    geometry: MountGeometry,
    center_line: bool,
) -> World:
    """The world ``options.world`` names, for one course, robot and camera.

    Args:
        options: which world, and its wheels and contacts.
        track: the course (walls, floor picture, wall height).
        spec: the robot's dimensions and drive.
        geometry: the camera's mount and optics.
        center_line: paint the white center line (False: a plain gray road).

    Raises:
        DqnRobotError: an unknown world, or pybullet not installed for ``"pybullet"``.
    """
    from dqnrobot.errors import DqnRobotError

    if options.world == "pymunk":
        from dqnrobot.world.pymunk_world import PymunkWorld

        return PymunkWorld(track, spec, geometry, center_line, options)
    if options.world == "pybullet":
        try:
            from dqnrobot.world.bullet import import_pybullet

            import_pybullet()
        except ImportError:
            raise DqnRobotError(
                "world = 'pybullet' needs the pybullet package: pip install pybullet "
                "(make install includes it)"
            ) from None
        from dqnrobot.world.bullet import BulletWorld

        return BulletWorld(track, spec, geometry, center_line, options)
    raise DqnRobotError(f"world = {options.world!r}; choose one of {', '.join(WORLDS)}")
