"""Our world: the pymunk 2D course and the raycast camera, as a :class:`~dqnrobot.world.base.World`.

The robot is a disc among static wall segments (:mod:`dqnrobot.world.physics`), its 8 distance
sensors are pymunk segment queries (:mod:`dqnrobot.world.sensors`) and its camera is the numpy
raycaster of :mod:`dqnrobot.world.camera`. Every published run trained here with exact wheels
(``wheel_slip = 0``) and walls the robot slides along (``wall_contact = "slide"``); the era's
wheels (issue 35: Webots' DifferentialWheels slip, its kinematics-mode walls) are the two keys
switched on.

Version history:
    v1 (issue 35): the env's physics, sensors and camera behind the World interface; the bits of
        every earlier run unchanged (``tests/test_worlds.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dqnrobot.world.base import WorldOptions
from dqnrobot.world.camera import Camera, MountGeometry
from dqnrobot.world.physics import Physics, RobotSpec
from dqnrobot.world.sensors import read_sensors
from dqnrobot.world.track import Pose, Track, floor_picture


class PymunkWorld:
    """The robot disc on one course in pymunk, seen through the raycast camera.

    Args:
        track: the course.
        spec: the robot's dimensions and drive.
        geometry: the camera's mount and optics.
        center_line: paint the white center line (False: the road is plain gray).
        options: the wheels' slip and what a wall contact does.
    """

    def __init__(
        self,
        track: Track,
        spec: RobotSpec,
        geometry: MountGeometry,
        center_line: bool,
        options: WorldOptions,
    ) -> None:
        self.spec = spec
        self.track = track
        floor = floor_picture(track, center_line)
        self.camera = Camera(
            geometry.mount,
            track.walls,
            floor,
            track.floor_resolution,
            track.wall_height,
            geometry=geometry,
        )
        self.physics = Physics(
            track.walls, spec, wheel_slip=options.wheel_slip, wall_contact=options.wall_contact
        )

    def reset(self, pose: Pose) -> None:
        """Refill the space with a new robot at rest at ``pose`` (Physics.reset)."""
        self.physics.reset(*pose)

    def drive(
        self,
        action: int,
        rng: np.random.Generator,
        distance_factor: float = 1.0,
        angle_factor: float = 1.0,
    ) -> bool:
        """Drive one action; True if the robot touched a wall during it (see World.drive)."""
        return self.physics.step(action, distance_factor, angle_factor, rng)

    @property
    def pose(self) -> Pose:
        """(x, y, heading) now, the heading wrapped into [-pi, pi)."""
        return self.physics.pose

    def sensors(self) -> np.ndarray:
        """The 8 distance sensors now (m)."""
        x, y, h = self.physics.pose
        return read_sensors(self.physics.space, x, y, h, self.spec.radius)

    def frame(self) -> np.ndarray:
        """The camera frame now, (30, 50, 3) uint8 RGB."""
        return self.camera.render(*self.physics.pose)

    def state(self) -> dict[str, Any]:
        """The body's state and the wall normals the next substep honours.

        The keys are those of the env snapshots made before the World interface ("body",
        "normals"), so checkpoints of either age restore into the other.
        """
        return {
            "body": self.physics.state(),
            "normals": [list(n) for n in self.physics.contact_normals],
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Refill the space with the body in ``state`` and its remembered wall normals."""
        self.physics.set_state(state["body"])
        self.physics.contact_normals = [(n[0], n[1]) for n in state["normals"]]

    def close(self) -> None:
        """Nothing to release: the space is plain Python objects."""
