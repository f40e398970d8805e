"""The robot's body and the walls in pymunk: a differential-drive disc among static wall segments.

An action sets the two wheel speeds for a fixed duration. Each substep sets the body's velocity
and angular velocity from the wheels (kinematic drive), then pymunk moves the body and resolves
contacts, so a wall physically stops the robot: it slides along or stops at a wall, never passes
through it. The space is rebuilt on every :meth:`Physics.reset`, because a reused space keeps
contact caches and spatial-index history that would make runs depend on earlier episodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymunk

from dqnrobot.actions import BACKWARD, FORWARD, TURN_LEFT, TURN_RIGHT
from dqnrobot.world.base import SLIP_PERIOD

#: pymunk collision type of the robot's disc (walls keep the default, 0).
ROBOT_TYPE = 1
#: Shape-filter category of the robot's disc; walls keep pymunk's default (every category).
ROBOT_CATEGORY = 0b01
#: The filter for sensor rays: every shape except the robot's own disc, i.e. the walls.
WALLS_ONLY = pymunk.ShapeFilter(mask=pymunk.ShapeFilter.ALL_MASKS() ^ ROBOT_CATEGORY)


@dataclass(frozen=True)
class RobotSpec:
    """The robot and how an action becomes wheel motion.

    The paper fixes the body (Table 1) and the motion per action (§4.3); the axle track, the
    action's duration and the substeps are ours (docs/choices/world.md).

    Attributes:
        diameter: body diameter (m), paper 16 cm.
        height: body height (m), paper 12 cm (the camera sits on top).
        wheel_diameter: wheel diameter (m), paper 5 cm (only converts travel to wheel turns).
        axle_track: distance between the two wheels' contact points (m).
        step_forward: travel of one forward/backward action on open floor (m), paper 5.0 cm.
        turn_travel: travel of the centre during one turn action (m), paper 7.0 cm.
        turn_angle_deg: heading change of one turn action (degrees), paper 13.2.
        action_duration: seconds one action's wheel speeds are held.
        substeps: pymunk steps per action.
    """

    diameter: float = 0.16
    height: float = 0.12
    wheel_diameter: float = 0.05
    axle_track: float = 0.14
    step_forward: float = 0.05
    turn_travel: float = 0.07
    turn_angle_deg: float = 13.2
    action_duration: float = 0.5
    substeps: int = 5

    @property
    def radius(self) -> float:
        """Body radius (m)."""
        return self.diameter / 2

    def wheel_speeds(self, action: int) -> tuple[float, float]:
        """Ground speeds (m/s) of the (left, right) wheels during ``action``.

        Args:
            action: 0 forward, 1 turn right, 2 turn left, 3 backward.
        """
        t = self.action_duration
        if action == FORWARD:
            return self.step_forward / t, self.step_forward / t
        if action == BACKWARD:
            return -self.step_forward / t, -self.step_forward / t
        # s = (sl + sr) / 2, dtheta = (sr - sl) / b  ->  sl, sr = s -+ b dtheta / 2
        half_diff = self.axle_track * math.radians(self.turn_angle_deg) / 2
        fast, slow = (self.turn_travel + half_diff) / t, (self.turn_travel - half_diff) / t
        if action == TURN_RIGHT:
            return fast, slow  # left wheel faster -> clockwise
        if action == TURN_LEFT:
            return slow, fast
        raise ValueError(f"action must be 0..3, got {action!r}")

    def body_speeds(self, action: int) -> tuple[float, float]:
        """(forward speed m/s, angular speed rad/s, CCW positive) of the body during ``action``.

        Args:
            action: 0 forward, 1 turn right, 2 turn left, 3 backward.
        """
        vl, vr = self.wheel_speeds(action)
        return (vl + vr) / 2, (vr - vl) / self.axle_track


def wrap_angle(a: float) -> float:
    """``a`` wrapped into [-pi, pi).

    Args:
        a: an angle in radians.
    """
    return (a + math.pi) % (2 * math.pi) - math.pi


class Physics:
    """The robot disc and the static walls of one course.

    Args:
        walls: (N, 4) wall segments x1, y1, x2, y2 (m).
        spec: the robot's dimensions and drive.
    """

    def __init__(
        self,
        walls: np.ndarray,
        spec: RobotSpec | None = None,
        *,
        wheel_slip: float = 0.0,
        wall_contact: str = "slide",
    ) -> None:
        self.spec = spec or RobotSpec()
        self.walls = np.asarray(walls, dtype=np.float64)
        if not 0.0 <= wheel_slip < 1.0:
            raise ValueError(f"wheel_slip must be in [0, 1), got {wheel_slip!r}")
        if wall_contact not in ("slide", "stop"):
            raise ValueError(f"wall_contact must be 'slide' or 'stop', got {wall_contact!r}")
        self.wheel_slip = float(wheel_slip)
        self.stop_at_walls = wall_contact == "stop"
        self._wall_list = [tuple(w) for w in self.walls.tolist()]
        self._speeds = [self.spec.body_speeds(a) for a in range(4)]
        self._wheels = [self.spec.wheel_speeds(a) for a in range(4)]
        self._dt = self.spec.action_duration / self.spec.substeps
        # With slip, one substep per slip draw: the action cut into pieces of at most
        # SLIP_PERIOD (0.5 s -> 16 of 31.25 ms), each wheel's speed redrawn for every piece.
        self._slip_substeps = math.ceil(self.spec.action_duration / SLIP_PERIOD - 1e-9)
        self._touching = False
        self._normals: list[tuple[float, float]] = []
        self.space, self._wall_shapes = self._walled_space()
        self.body: pymunk.Body
        self._disc: pymunk.Circle
        self._add_robot(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def _walled_space(self) -> tuple[pymunk.Space, list[pymunk.Segment]]:
        """The space and the course's wall shapes, made once (a reset refills the space)."""
        space = pymunk.Space()
        # pymunk's defaults are in pixels: 0.1 would allow 10 cm of overlap in our metres.
        space.collision_slop = 1e-4
        static = space.static_body
        # Walls keep pymunk's default shape settings (friction 0, every filter category, no
        # collision type): making the ~150 shapes was half of a reset's cost, so they are kept.
        Segment = pymunk.Segment
        walls = [Segment(static, (x1, y1), (x2, y2), 0.0) for x1, y1, x2, y2 in self._wall_list]
        # the robot's only possible partner is a wall, so a wildcard handler sees every contact
        space.on_collision(ROBOT_TYPE, None, pre_solve=self._on_contact)
        return space, walls

    def reset(
        self, x: float, y: float, heading: float, vx: float = 0.0, vy: float = 0.0, w: float = 0.0
    ) -> None:
        """Refill the space: a new robot at a pose (and, for a restore, with velocities), then the
        walls, as if the space were built afresh.

        Everything leaves the space first, the walls included, and comes back in the order a
        new space gets it: the robot, then the walls. Chipmunk remembers the robot's candidate
        walls in the order the walls entered the space while the robot was in it, and resolves
        two contacts at once in that order; leaving the walls in and replacing only the robot
        gave other trajectories at double contacts (5 mm apart within 25 actions). Removing
        the robot also drops its cached contacts and their accumulated impulses.

        Args:
            x: centre x (m).
            y: centre y (m).
            heading: heading (rad, 0 = +x, CCW positive).
            vx: velocity x (m/s).
            vy: velocity y (m/s).
            w: angular velocity (rad/s).
        """
        self.space.remove(self.body, self._disc, *self._wall_shapes)
        self._add_robot(x, y, heading, vx, vy, w)

    def _add_robot(
        self, x: float, y: float, heading: float, vx: float, vy: float, w: float
    ) -> None:
        r = self.spec.radius
        mass = 1.0
        body = pymunk.Body(mass, pymunk.moment_for_circle(mass, 0.0, r))
        body.position = (float(x), float(y))
        body.angle = float(heading)
        body.velocity = (float(vx), float(vy))
        body.angular_velocity = float(w)
        disc = pymunk.Circle(body, r)
        disc.collision_type = ROBOT_TYPE
        # no friction: a wall must not twist the robot, the wheels alone set the heading
        disc.friction = 0.0
        disc.elasticity = 0.0
        disc.filter = pymunk.ShapeFilter(categories=ROBOT_CATEGORY)
        self.space.add(body, disc, *self._wall_shapes)
        self.body, self._disc = body, disc
        self._normals.clear()

    def _on_contact(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        # pre_solve runs on every substep in which the disc overlaps a wall (the first included)
        self._touching = True
        n = arbiter.normal  # from the robot (the handler's shape a) towards the wall
        self._normals.append((n.x, n.y))

    def step(
        self,
        action: int,
        distance_factor: float = 1.0,
        angle_factor: float = 1.0,
        rng: np.random.Generator | None = None,
    ) -> bool:
        """Drive one action; return True when the robot touched a wall during it.

        Args:
            action: 0 forward, 1 turn right, 2 turn left, 3 backward.
            distance_factor: scales the action's travel (actuator noise; 1 = exact).
            angle_factor: scales the action's heading change (actuator noise; 1 = exact).
            rng: draws the wheel slip; needed only when ``wheel_slip`` > 0.
        """
        self._touching = False
        if self.wheel_slip > 0.0:
            if rng is None:
                raise ValueError("wheel_slip > 0 needs an rng to draw the slip from")
            self._slipping_action(action, distance_factor, angle_factor, rng)
            return self._touching
        v, w = self._speeds[action]
        if distance_factor != 1.0 or angle_factor != 1.0:
            v, w = v * distance_factor, w * angle_factor
        for _ in range(self.spec.substeps):
            self._substep(v, w, self._dt)
        return self._touching

    def _slipping_action(
        self, action: int, distance_factor: float, angle_factor: float, rng: np.random.Generator
    ) -> None:
        # Webots' DifferentialWheels slipNoise: each wheel's commanded speed x (1 + U(-s, s)),
        # drawn independently per wheel for every simulation step of SLIP_PERIOD.
        vl0, vr0 = self._wheels[action]
        s, track = self.wheel_slip, self.spec.axle_track
        n = self._slip_substeps
        dt = self.spec.action_duration / n
        for ul, ur in rng.uniform(-s, s, (n, 2)).tolist():
            vl, vr = vl0 * (1.0 + ul), vr0 * (1.0 + ur)
            self._substep((vl + vr) / 2 * distance_factor, (vr - vl) / track * angle_factor, dt)

    def _substep(self, v: float, w: float, dt: float) -> None:
        body = self.body
        # the midpoint heading of the substep makes each substep a chord of the true arc
        a = body.angle + 0.5 * w * dt
        vx, vy = v * math.cos(a), v * math.sin(a)
        # pymunk moves the body with this velocity *before* it looks for contacts, so a wall
        # touched in the last substep must be honoured here: drop the velocity's component
        # into it (the robot slides along or stops at the wall), or with wall_contact "stop"
        # the whole velocity (Webots' kinematics mode: the robot "will not slide on a wall")
        for nx, ny in self._normals:
            into = vx * nx + vy * ny
            if into > 0.0:
                if self.stop_at_walls:
                    vx, vy = 0.0, 0.0
                    break
                vx, vy = vx - into * nx, vy - into * ny
        self._normals.clear()
        body.velocity = (vx, vy)
        body.angular_velocity = w
        self.space.step(dt)

    @property
    def contact_normals(self) -> list[tuple[float, float]]:
        """The wall normals touched in the last substep (the next substep honours them)."""
        return list(self._normals)

    @contact_normals.setter
    def contact_normals(self, normals: list[tuple[float, float]]) -> None:
        self._normals[:] = [(float(a), float(b)) for a, b in normals]

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x, y, heading) with the heading wrapped into [-pi, pi)."""
        p = self.body.position
        return p.x, p.y, wrap_angle(self.body.angle)

    def state(self) -> dict[str, float]:
        """The body's full state as plain floats (the raw, unwrapped angle)."""
        b = self.body
        return {
            "x": b.position.x,
            "y": b.position.y,
            "angle": b.angle,
            "vx": b.velocity.x,
            "vy": b.velocity.y,
            "w": b.angular_velocity,
        }

    def set_state(self, state: dict[str, float]) -> None:
        """Refill the space with a robot in ``state`` (as returned by :meth:`state`).

        Args:
            state: a dict with keys x, y, angle, vx, vy, w.
        """
        self.reset(state["x"], state["y"], state["angle"], state["vx"], state["vy"], state["w"])
