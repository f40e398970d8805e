"""The second, independent world: the course and the robot as 3D rigid bodies in pybullet.

Issue 35 asks whether the replication's verdicts are the 2D world's. This world shares nothing
with it but the course file, the robot's dimensions, the camera's geometry and the colours:

* **bodies** (:mod:`dqnrobot.world.bullet_build`): the floor with the course's floor picture
  as its texture, the walls as boxes ``wall_height`` tall along every wall segment, the robot
  of Table 1 (a 16 cm blue cylinder 12 cm tall, two 5 cm wheels on continuous joints
  ``axle_track`` apart, a frictionless caster sphere in front and behind) from a URDF.
* **motion**: pybullet's dynamics. An action sets the two wheel joints' velocity motors
  (``VELOCITY_CONTROL``, torque limit :data:`MOTOR_TORQUE`) for :data:`STEPS_PER_ACTION` steps
  of :data:`TIME_STEP`; the tyres' friction on the floor moves the body. The wheel speeds are
  the spec's kinematic ones (:meth:`RobotSpec.wheel_speeds`) times a per-action calibration
  (:data:`CALIBRATION`) measured on the open floor so that the mean travel and turn are the
  paper's (docs/choices/bullet.md). ``wheel_slip`` s > 0 multiplies each wheel's speed by
  ``1 + U(-s, s)``, drawn from the env's ``rng`` per wheel every :data:`~dqnrobot.world.base.
  SLIP_PERIOD` of simulated time (every :data:`STEPS_PER_SLIP` steps); 0 draws nothing.
  ``wall_contact`` is not used: pybullet's contacts (friction included) are this world's own.
* **collision**: any contact point between a link of the robot and a wall, no farther apart
  than :data:`CONTACT_DISTANCE`, after any step of the action.
* **sensors**: 8 rays (``rayTestBatch``, walls only) at ``heading + k * 45 deg``, read from the
  body's surface, clipped to [0.01, 0.70] m as :mod:`dqnrobot.world.sensors` does.
* **camera**: pybullet's CPU renderer (``ER_TINY_RENDERER``) at 50 x 30 from the mount (the
  geometry's ``height`` above the floor, ``forward`` of the body's centre along the heading,
  rigidly on the body), ``hfov_deg`` wide with square pixels, the principal point on
  ``horizon_row`` (an off-centre frustum), flat colours (ambient light only), and the
  background above the walls painted wall black (Webots' black sky).

Determinism and snapshots: the world keeps a clean saved state (``saveState`` after building,
before any step) and every :meth:`reset`, :meth:`set_state` and :meth:`drive` starts from it:
the robot's links leave and rejoin the collision groups (which drops every contact pair and
manifold they had, with its warm-start impulses), the clean state is restored, and the robot's
base pose, base velocity and wheel joints are written from plain values. An action therefore
depends on those values (and the ``rng``) alone; :meth:`state` returns them, so a world built in
another process and given them takes the same path bit for bit, whether or not the original
round-tripped its state (tests/test_bullet_world.py). The clean start costs ~45 us an action
and allocates nothing (``resetSimulation`` and reloading leak memory per pybullet's issue
tracker, so neither is done after building); 3,000 resets grow the process by < 0.1 MB.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import time
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from dqnrobot.actions import NUM_ACTIONS
from dqnrobot.errors import DqnRobotError
from dqnrobot.world.base import SLIP_PERIOD, WorldOptions
from dqnrobot.world.bullet_build import GROUP_ROBOT, GROUP_WALLS, ROBOT_MASK, build_scene
from dqnrobot.world.camera import IMAGE_HEIGHT, IMAGE_WIDTH, WALL_RGB, MountGeometry
from dqnrobot.world.physics import RobotSpec, wrap_angle
from dqnrobot.world.sensors import NUM_SENSORS, SENSOR_ANGLES, SENSOR_MAX, SENSOR_MIN
from dqnrobot.world.track import floor_picture

if TYPE_CHECKING:
    from dqnrobot.world.track import Pose, Track

#: Physics step (s): Webots' default basic time step (WorldInfo.basicTimeStep 32 ms), the step
#: the paper's simulator most likely ran at, and the period of its wheel slip draws.
TIME_STEP = SLIP_PERIOD
#: Steps a slip factor holds: one (SLIP_PERIOD of simulated time).
STEPS_PER_SLIP = 1
#: Steps per action: 0.512 s = 16 basic steps, the nearest whole number of them to the 2D
#: world's 0.5 s, so an action holds exactly 16 slip draws.
STEPS_PER_ACTION = 16
#: Constraint-solver iterations per step: pybullet's default 50. With 10 the wheel motors and
#: the tyres' contacts do not converge (the robot runs 4-10 % off its wheel speeds, by the
#: action); with 50 it is within 1 %, which the calibration takes up (docs/choices/bullet.md).
SOLVER_ITERATIONS = 50
#: Friction model: 0 = Bullet's classic two-direction (pyramid) friction, 17 % cheaper per
#: action than pybullet's cone friction and, calibrated, as close to the paper's motion.
CONE_FRICTION = 0
#: The wheel motors' torque limit (N m): the velocity motors reach their target within a step
#: or two, the tyres' grip (not the motor) limits the acceleration.
MOTOR_TORQUE = 0.2
#: A contact point no farther apart than this (m) is a touch: pybullet keeps points up to its
#: contact threshold apart, and a body resting on a wall sits within a few microns of it.
CONTACT_DISTANCE = 0.001
#: Height of the sensor rays above the floor (m): mid-body, below the walls' top.
RAY_HEIGHT = 0.06
#: The camera's near and far clipping planes (m): the near plane must lie closer than the
#: nearest body point in view (2.5 cm under a camera on a post above the top disc).
NEAR_PLANE = 0.005
FAR_PLANE = 10.0
#: Where the tiny renderer samples a pixel, from its centre (pixels, to the left and down).
PIXEL_SHIFT = 0.5
#: Per action (forward, right, left, backward): the factors on the spec's (forward speed,
#: turn rate) that give the paper's mean travel and turn on the open floor (measured by
#: :func:`dqnrobot.analysis.worlds.calibrate` at zero slip; docs/choices/bullet.md has the
#: table).
CALIBRATION: tuple[tuple[float, float], ...] = (
    (1.0157, 1.0),
    (1.0117, 1.0011),
    (1.0128, 1.0069),
    (1.0419, 1.0),
)


@contextlib.contextmanager
def quiet_c_stdout() -> Iterator[None]:
    """Send what C code prints to stdout and stderr inside the block to /dev/null.

    pybullet's C code prints "pybullet build time: ..." (stderr) when imported and "argv[0]="
    (stdout) at every connect, straight to the file descriptors: in a command's output they
    would stand beside its own lines (and its one ``error:`` line). C's buffers are flushed
    before the descriptors are put back.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None).fflush(None)
        for fd, copy in zip((1, 2), saved, strict=True):
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


def import_pybullet() -> Any:
    """The pybullet module, imported without its build-time banner on stdout."""
    with quiet_c_stdout():
        import pybullet

    return pybullet


class BulletWorld:
    """One robot on one course in its own pybullet client (``p.DIRECT``, CPU only).

    Several worlds in one process do not interfere: each has its own physics client and every
    call names it (``pybullet_utils.bullet_client.BulletClient``).

    Args:
        track: the course (walls, floor picture, wall height, road, starts).
        spec: the robot's dimensions and the motion each action asks for.
        geometry: the camera's mount and optics.
        center_line: paint the white center line (False: a plain gray floor).
        options: the world options (``wheel_slip`` is used, ``wall_contact`` is not).
        calibration: per action, the factors on the spec's forward speed and turn rate
            (default :data:`CALIBRATION`; :func:`dqnrobot.analysis.worlds.calibrate` measures
            them).

    Attributes:
        spec: as given.
        geometry: as given.
        options: as given.
    """

    def __init__(
        self,
        track: Track,
        spec: RobotSpec,
        geometry: MountGeometry,
        center_line: bool,
        options: WorldOptions,
        *,
        calibration: Sequence[tuple[float, float]] = CALIBRATION,
    ) -> None:
        p = import_pybullet()
        from pybullet_utils.bullet_client import BulletClient

        self.spec = spec
        self.geometry = geometry
        self.options = options
        self._slip = float(options.wheel_slip)
        floor = floor_picture(track, center_line)
        with quiet_c_stdout():
            self._client: Any = BulletClient(connection_mode=p.DIRECT)
        c = self._client
        self._scene = build_scene(
            c,
            floor,
            track.floor_resolution,
            track.walls,
            track.road,
            track.wall_height,
            spec.radius,
            spec.height,
            spec.wheel_diameter / 2,
            spec.axle_track,
        )
        c.setGravity(0.0, 0.0, -9.81)
        c.setPhysicsEngineParameter(
            fixedTimeStep=TIME_STEP,
            numSolverIterations=SOLVER_ITERATIONS,
            enableConeFriction=CONE_FRICTION,
            deterministicOverlappingPairs=1,
        )
        # Saved before any step: no contact manifold, no warm start, nothing a set_state could
        # not write back (module docstring).
        self._clean = c.saveState()
        self._robot = self._scene.robot
        self._floor = self._scene.floor
        self._wheels = list(self._scene.wheels)
        self._links = list(range(-1, c.getNumJoints(self._robot)))
        self._wheel_radius = spec.wheel_diameter / 2
        # (left, right) wheel ground speeds per action: the spec's travel and turn, calibrated,
        # over this world's action duration
        half = spec.axle_track / 2
        duration = STEPS_PER_ACTION * TIME_STEP
        self._wheel_speeds: list[tuple[float, float]] = []
        for a in range(NUM_ACTIONS):
            v, w = spec.body_speeds(a)
            kv, kw = calibration[a]
            travel, turn = v * kv * spec.action_duration, w * kw * spec.action_duration
            self._wheel_speeds.append(
                ((travel - turn * half) / duration, (travel + turn * half) / duration)
            )
        f = geometry.focal_px
        n = NEAR_PLANE
        # An off-centre frustum: the principal point sits on ``horizon_row`` (a level camera
        # with a vertical lens shift), square pixels of focal length f. The tiny renderer
        # samples each pixel at its lower left corner, not its centre (measured against a
        # 20x finer render: 465 of 12,000 pixels differ, 62 with this shift), so the principal
        # point moves half a pixel left and down to sample the centres.
        cx = IMAGE_WIDTH / 2 - PIXEL_SHIFT
        cy = geometry.horizon_row + PIXEL_SHIFT
        self._projection = c.computeProjectionMatrix(
            -n * cx / f,
            n * (IMAGE_WIDTH - cx) / f,
            -n * (IMAGE_HEIGHT - cy) / f,
            n * cy / f,
            n,
            FAR_PLANE,
        )
        # The lens in the base's frame (the base's origin is the body's centre).
        self._lens = np.array(
            [geometry.forward, 0.0, geometry.height - self._scene.body_z], dtype=np.float64
        )
        self._renderer = p.ER_TINY_RENDERER
        self._velocity_control = p.VELOCITY_CONTROL
        self._values: dict[str, Any] = {}
        x, y, h = track.train_starts[0]
        self.reset((x, y, h))

    # --- the World protocol --------------------------------------------------------------

    def reset(self, pose: Pose) -> None:
        """Put the robot at rest at ``pose`` (level, its wheels and casters on the floor), no
        contact remembered.

        Args:
            pose: ``(x, y, heading)``, metres and radians.
        """
        x, y, h = (float(v) for v in pose)
        quat = self._client.getQuaternionFromEuler([0.0, 0.0, h])
        self._write(
            {
                "position": [x, y, self._scene.body_z],
                "orientation": list(quat),
                "linear": [0.0, 0.0, 0.0],
                "angular": [0.0, 0.0, 0.0],
                "joints": [[0.0, 0.0], [0.0, 0.0]],
            }
        )

    def drive(
        self,
        action: int,
        rng: np.random.Generator,
        distance_factor: float = 1.0,
        angle_factor: float = 1.0,
    ) -> bool:
        """Drive one action; True when a link of the robot touched a wall after any step.

        Args:
            action: 0 forward, 1 turn right, 2 left, 3 backward.
            rng: the env's generator; wheel slip (if any) is drawn from it, 2 numbers every
                :data:`STEPS_PER_SLIP` steps.
            distance_factor: scales the action's travel (the env's actuator noise; 1 = exact).
            angle_factor: scales the action's turn.
        """
        c = self._client
        # Every action starts from the clean state and the plain values (module docstring).
        self._write(self._values)
        vl, vr = self._wheel_speeds[action]
        if distance_factor != 1.0 or angle_factor != 1.0:
            v, w = (vl + vr) / 2 * distance_factor, (vr - vl) / 2 * angle_factor
            vl, vr = v - w, v + w
        robot, floor, wheels = self._robot, self._floor, self._wheels
        inv_r = 1.0 / self._wheel_radius
        torque = [MOTOR_TORQUE, MOTOR_TORQUE]
        step, contacts = c.stepSimulation, c.getContactPoints
        touched = False
        for k in range(STEPS_PER_ACTION):
            if k == 0 or (self._slip > 0.0 and k % STEPS_PER_SLIP == 0):
                fl = fr = 1.0
                if self._slip > 0.0:
                    fl, fr = (1.0 + rng.uniform(-self._slip, self._slip, 2)).tolist()
                c.setJointMotorControlArray(
                    robot,
                    wheels,
                    self._velocity_control,
                    targetVelocities=[vl * fl * inv_r, vr * fr * inv_r],
                    forces=torque,
                )
            step()
            if not touched:
                for point in contacts(robot):
                    if point[2] != floor and point[8] <= CONTACT_DISTANCE:
                        touched = True
                        break
        self._values = self._read()
        return touched

    @property
    def pose(self) -> Pose:
        """``(x, y, heading)`` of the body's centre, the heading wrapped into [-pi, pi)."""
        x, y, _ = self._values["position"]
        return x, y, wrap_angle(_yaw(self._values["orientation"]))

    def sensors(self) -> np.ndarray:
        """The 8 distance sensors: float64 (8,), sensor k at ``heading + k * 45 deg``, the
        distance from the body's surface to the first wall, in [0.01, 0.70] m.

        The rays start at the body's centre (a wall the body overlaps then reads 0.01 rather
        than being missed) and reach ``radius + 0.70`` m; the body's radius is subtracted.
        """
        x, y, h = self.pose
        r = self.spec.radius
        reach = r + SENSOR_MAX
        starts = [[x, y, RAY_HEIGHT]] * NUM_SENSORS
        ends = [
            [x + reach * math.cos(h + a), y + reach * math.sin(h + a), RAY_HEIGHT]
            for a in SENSOR_ANGLES
        ]
        hits = self._client.rayTestBatch(starts, ends, collisionFilterMask=GROUP_WALLS)
        out = np.array([hit[2] * reach - r if hit[0] >= 0 else SENSOR_MAX for hit in hits])
        np.clip(out, SENSOR_MIN, SENSOR_MAX, out=out)
        return out

    def frame(self) -> np.ndarray:
        """The camera frame: (30, 50, 3) uint8 RGB, row 0 at the top, from pybullet's CPU
        renderer; pixels that see nothing (the sky above the walls) are wall black."""
        c = self._client
        rot = np.array(c.getMatrixFromQuaternion(self._values["orientation"])).reshape(3, 3)
        eye = np.asarray(self._values["position"]) + rot @ self._lens
        view = c.computeViewMatrix(eye.tolist(), (eye + rot[:, 0]).tolist(), rot[:, 2].tolist())
        _, _, rgba, _, seg = c.getCameraImage(
            IMAGE_WIDTH,
            IMAGE_HEIGHT,
            view,
            self._projection,
            shadow=0,
            lightAmbientCoeff=1.0,
            lightDiffuseCoeff=0.0,
            lightSpecularCoeff=0.0,
            renderer=self._renderer,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(IMAGE_HEIGHT, IMAGE_WIDTH, 4)[..., :3]
        rgb = rgb.copy()
        rgb[np.asarray(seg).reshape(IMAGE_HEIGHT, IMAGE_WIDTH) < 0] = WALL_RGB
        return rgb

    def state(self) -> dict[str, Any]:
        """The robot's base pose and velocity and its wheel joints, as lists of floats: all
        there is, since every action starts from the clean saved state and these.

        Returns:
            ``{"bullet": {"position": [x, y, z], "orientation": [qx, qy, qz, qw],
            "linear": [vx, vy, vz], "angular": [wx, wy, wz], "joints": [[angle, speed],
            [angle, speed]]}}`` (base inertial frame = the body's centre; left, right wheel).
        """
        v = self._values
        return {
            "bullet": {
                "position": list(v["position"]),
                "orientation": list(v["orientation"]),
                "linear": list(v["linear"]),
                "angular": list(v["angular"]),
                "joints": [list(j) for j in v["joints"]],
            }
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Put back what :meth:`state` returned.

        Args:
            state: a dict holding :meth:`state`'s ``"bullet"`` entry (other keys, such as the
                env's own, are ignored).

        Raises:
            DqnRobotError: a state without the ``"bullet"`` entry (one of the 2D world's).
        """
        if "bullet" not in state:
            raise DqnRobotError(
                "this snapshot is not of the pybullet world (no 'bullet' entry): restore it "
                "into an env of the world it was taken in"
            )
        b = state["bullet"]
        self._write(
            {
                "position": [float(v) for v in b["position"]],
                "orientation": [float(v) for v in b["orientation"]],
                "linear": [float(v) for v in b["linear"]],
                "angular": [float(v) for v in b["angular"]],
                "joints": [[float(a), float(w)] for a, w in b["joints"]],
            }
        )

    # --- lifetime ------------------------------------------------------------------------

    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        client = self.__dict__.pop("_client", None)
        if client is not None:
            # at interpreter shutdown pybullet may be gone already
            with contextlib.suppress(Exception):
                client.disconnect()

    def __del__(self) -> None:
        self.close()

    # --- internals -----------------------------------------------------------------------

    def _write(self, values: dict[str, Any]) -> None:
        """Restore the clean state, then write the robot's base and wheels from ``values``."""
        c, robot = self._client, self._robot
        # Contact manifolds (their points' warm-start impulses, and their order, which is the
        # solver's) outlive restoreState, and the broadphase drops a stale pair only a few per
        # step. Taking the robot's links out of every collision group and putting them back
        # re-registers them: all their pairs and manifolds go at once, and the next step finds
        # them afresh, in the same order as in a world just built (tested).
        for link in self._links:
            c.setCollisionFilterGroupMask(robot, link, 0, 0)
        c.performCollisionDetection()
        for link in self._links:
            c.setCollisionFilterGroupMask(robot, link, GROUP_ROBOT, ROBOT_MASK)
        c.restoreState(self._clean)
        c.resetBasePositionAndOrientation(robot, values["position"], values["orientation"])
        c.resetBaseVelocity(robot, values["linear"], values["angular"])
        for joint, (angle, speed) in zip(self._wheels, values["joints"], strict=True):
            c.resetJointState(robot, joint, angle, speed)
        self._values = values

    def _read(self) -> dict[str, Any]:
        c, robot = self._client, self._robot
        position, orientation = c.getBasePositionAndOrientation(robot)
        linear, angular = c.getBaseVelocity(robot)
        joints = [list(s[:2]) for s in c.getJointStates(robot, self._wheels)]
        return {
            "position": list(position),
            "orientation": list(orientation),
            "linear": list(linear),
            "angular": list(angular),
            "joints": joints,
        }


def _yaw(q: list[float]) -> float:
    """The heading (rotation about z) of a quaternion (x, y, z, w)."""
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def bench_world(world: Any, start: Pose, steps: int = 1000, seed: int = 0) -> dict[str, float]:
    """Time a world as the env uses it: drive + sensors + frame per step, random actions, back
    to ``start`` after a collision.

    Args:
        world: any :class:`~dqnrobot.world.base.World` (the 3D or the 2D one).
        start: the start pose (e.g. the course's first training start).
        steps: how many steps to time.
        seed: seeds the random actions (and the slip, if any).

    Returns:
        ``steps_per_s`` (drive + sensors + frame), ``drive_ms``, ``sensors_ms``, ``frame_ms``
        (per call, process CPU time), ``resets`` (how many collisions sent the robot back to
        its start pose).
    """
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, NUM_ACTIONS, steps)
    world.reset(start)
    clock = time.process_time
    t_drive = t_sense = t_frame = 0.0
    resets = 0
    for a in actions.tolist():
        t0 = clock()
        hit = world.drive(a, rng)
        t1 = clock()
        world.sensors()
        t2 = clock()
        world.frame()
        t3 = clock()
        t_drive += t1 - t0
        t_sense += t2 - t1
        t_frame += t3 - t2
        if hit:
            world.reset(start)
            resets += 1
    total = t_drive + t_sense + t_frame
    return {
        "steps_per_s": steps / total,
        "drive_ms": 1e3 * t_drive / steps,
        "sensors_ms": 1e3 * t_sense / steps,
        "frame_ms": 1e3 * t_frame / steps,
        "resets": float(resets),
    }
