"""The bodies of the pybullet world: the floor with its picture, the walls, the robot.

:func:`build_scene` fills one pybullet client with a course and a robot, the same every time it
is called with the same arguments (pybullet gives bodies the ids of their creation order). The
tiny renderer draws a body that has no visual shape from its collision shapes, so every body
here has a visual shape of its own:

* **floor**: a static box whose top is z = 0 (the collision floor), a metre wider than the arena
  all round, carrying as its visual a two-triangle quad mesh over the arena whose texture
  coordinates map the course's floor picture onto it (a textured ``GEOM_BOX`` does not show its
  texture in the tiny renderer; a mesh with texture coordinates does).
* **walls**: a box per wall segment, ``wall_height`` tall and :data:`WALL_THICKNESS` thick, its
  face on the segment and its bulk off the road, drawn black; 16 boxes to a static body (the
  most a pybullet shape array holds; 155 one-box bodies cost more per step than the robot).
* **robot** (Table 1): a URDF written here: a blue cylinder 16 cm across whose top is 12 cm
  above the floor (its visual an exact mesh: pybullet draws a URDF cylinder 1 mm too large all
  round), two driven wheels 5 cm across on continuous joints ``axle_track`` apart, and a
  frictionless caster sphere in front and behind (fixed links, so they have their own friction).
  The wheels and casters are drawn fully transparent: the camera never sees under the body, and
  drawing them costs 0.3 ms a frame. The base's inertial frame is the body's centre, so the
  base position's x and y are the pose's.

Collision groups keep the rays and the collision test on the walls: a ray's mask is
:data:`GROUP_WALLS`, and the floor and the walls never pair with each other.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from shapely.geometry import Point, Polygon

from dqnrobot.world.camera import BODY_RGB, WALL_RGB

#: Collision-filter groups (bits): robot, walls, floor. A pair collides when each one's group
#: is in the other's mask; rays (``rayTestBatch``'s ``collisionFilterMask``) test GROUP_WALLS.
GROUP_ROBOT = 0b001
GROUP_WALLS = 0b010
GROUP_FLOOR = 0b100
#: What the robot collides with: walls and floor (never itself).
ROBOT_MASK = GROUP_WALLS | GROUP_FLOOR
#: The most shapes one pybullet body's shape array holds.
SHAPES_PER_BODY = 16
#: The floor slab's thickness (m), below z = 0.
FLOOR_DEPTH = 0.1
#: Wall boxes' thickness (m), all of it off the road: the face is on the wall segment.
WALL_THICKNESS = 0.02
#: How far off a wall segment's middle its road side is probed (m): 5 x the walls' 2 mm
#: simplification tolerance, far below the 60 cm road's half width.
SIDE_PROBE = 0.01
#: The body's bottom above the floor (m): clears the floor, below the 2.5 cm wheel axle.
BODY_CLEARANCE = 0.005
#: Masses (kg): the paper gives none; a small robot's ~1 kg, as in the 2D world.
BODY_MASS = 1.0
WHEEL_MASS = 0.05
CASTER_MASS = 0.01
#: Wheel width (m): a thin tyre, so its contact stays near the axle track's ends.
WHEEL_WIDTH = 0.01
#: Caster sphere radius (m); one 6 cm ahead of and one 6 cm behind the centre.
CASTER_RADIUS = 0.01
CASTER_OFFSET = 0.06
#: Sliding friction: tyres on the floor grip (1.0 x 1.0); the casters slide freely (0);
#: the body's shell against a wall keeps pybullet's default (0.5 x 0.5 = 0.25 combined).
WHEEL_FRICTION = 1.0
FLOOR_FRICTION = 1.0
CASTER_FRICTION = 0.0
SHELL_FRICTION = 0.5
WALL_FRICTION = 0.5

#: Flat sides of the body's visual mesh.
BODY_SIDES = 96
#: Link indices in the URDF below (the base is -1).
LEFT_WHEEL, RIGHT_WHEEL, FRONT_CASTER, BACK_CASTER = 0, 1, 2, 3


@dataclass(frozen=True)
class Scene:
    """The ids of one built scene.

    Attributes:
        floor: the floor's body id (the slab, drawn as the textured quad).
        walls: the walls' body ids (16 boxes each; none for an open floor).
        robot: the robot's body id.
        wheels: the (left, right) wheel joint indices.
        body_z: the base's (inertial frame's) height above the floor at rest (m).
    """

    floor: int
    walls: tuple[int, ...]
    robot: int
    wheels: tuple[int, int]
    body_z: float


def robot_urdf(radius: float, height: float, wheel_radius: float, axle_track: float) -> str:
    """The robot of Table 1 as URDF text, its base link's origin at the body's centre.

    Args:
        radius: body radius (m), paper 8 cm.
        height: height of the body's top above the floor (m), paper 12 cm.
        wheel_radius: wheel radius (m), paper 2.5 cm.
        axle_track: distance between the wheels' mid-planes (m).
    """
    length = height - BODY_CLEARANCE
    zc = BODY_CLEARANCE + length / 2  # body centre above the floor
    ixx = BODY_MASS * (3 * radius**2 + length**2) / 12
    izz = BODY_MASS * radius**2 / 2
    iw = WHEEL_MASS * (3 * wheel_radius**2 + WHEEL_WIDTH**2) / 12
    iwa = WHEEL_MASS * wheel_radius**2 / 2
    ic = 2 * CASTER_MASS * CASTER_RADIUS**2 / 5
    r, g, b = (c / 255 for c in BODY_RGB)
    axle_z = wheel_radius - zc  # axle height relative to the body's centre
    caster_z = CASTER_RADIUS - zc

    def wheel(name: str, y: float) -> str:
        # The link frame's z axis is the wheel's axis (a cylinder's axis is its z): rolled by
        # -90 deg about x it points along +y, so a positive joint speed rolls it forward (+x).
        return f"""
  <link name="{name}">
    <inertial><mass value="{WHEEL_MASS}"/>
      <inertia ixx="{iw}" iyy="{iw}" izz="{iwa}" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><geometry><cylinder radius="{wheel_radius}" length="{WHEEL_WIDTH}"/></geometry>
      <material name="hidden"><color rgba="0.2 0.2 0.2 0"/></material></visual>
    <collision><geometry><cylinder radius="{wheel_radius}" length="{WHEEL_WIDTH}"/></geometry>
    </collision>
  </link>
  <joint name="{name}_joint" type="continuous">
    <parent link="body"/><child link="{name}"/>
    <origin xyz="0 {y} {axle_z}" rpy="{-math.pi / 2} 0 0"/><axis xyz="0 0 1"/>
  </joint>"""

    def caster(name: str, x: float) -> str:
        return f"""
  <link name="{name}">
    <inertial><mass value="{CASTER_MASS}"/>
      <inertia ixx="{ic}" iyy="{ic}" izz="{ic}" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><geometry><sphere radius="{CASTER_RADIUS}"/></geometry>
      <material name="hidden"><color rgba="0.2 0.2 0.2 0"/></material></visual>
    <collision><geometry><sphere radius="{CASTER_RADIUS}"/></geometry></collision>
  </link>
  <joint name="{name}_joint" type="fixed">
    <parent link="body"/><child link="{name}"/><origin xyz="{x} 0 {caster_z}"/>
  </joint>"""

    return f"""<?xml version="1.0"?>
<robot name="dqnrobot">
  <link name="body">
    <inertial><mass value="{BODY_MASS}"/>
      <inertia ixx="{ixx}" iyy="{ixx}" izz="{izz}" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><geometry><mesh filename="body.obj"/></geometry>
      <material name="blue"><color rgba="{r} {g} {b} 1"/></material></visual>
    <collision><geometry><cylinder radius="{radius}" length="{length}"/></geometry></collision>
  </link>{wheel("left_wheel", axle_track / 2)}{wheel("right_wheel", -axle_track / 2)}\
{caster("front_caster", CASTER_OFFSET)}{caster("back_caster", -CASTER_OFFSET)}
</robot>
"""


def cylinder_obj(radius: float, length: float, sides: int = BODY_SIDES) -> str:
    """A closed cylinder about the z axis, centred on the origin, as an OBJ mesh.

    pybullet draws a URDF ``<cylinder>`` visual 1 mm too large all round (measured: 16.2 cm
    across for 16 cm), which moves the body's rim in the camera by a row; this mesh is exact
    to within ``radius * (1 - cos(pi / sides))`` (0.04 mm).

    Args:
        radius: the radius (m).
        length: the length along z (m).
        sides: how many flat sides approximate the round.
    """
    lines = []
    for z in (length / 2, -length / 2):
        lines.append(f"v 0 0 {z}")
        for k in range(sides):
            a = 2 * math.pi * k / sides
            lines.append(f"v {radius * math.cos(a)} {radius * math.sin(a)} {z}")
    top, bottom = 1, sides + 2  # the caps' centres (OBJ counts from 1)
    for k in range(sides):
        i, j = k, (k + 1) % sides
        lines.append(f"f {top} {top + 1 + i} {top + 1 + j}")  # top cap, counter-clockwise
        lines.append(f"f {bottom} {bottom + 1 + j} {bottom + 1 + i}")
        lines.append(f"f {top + 1 + i} {bottom + 1 + i} {bottom + 1 + j}")  # side
        lines.append(f"f {top + 1 + i} {bottom + 1 + j} {top + 1 + j}")
    return "\n".join(lines) + "\n"


def quad_obj(width: float, height: float) -> str:
    """A ``width`` x ``height`` rectangle at z = 0 from the origin, as a 2-triangle OBJ mesh
    whose texture coordinates span the whole texture (v = 0 at y = 0)."""
    return (
        f"v 0 0 0\nv {width} 0 0\nv {width} {height} 0\nv 0 {height} 0\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\n"
        "f 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n"
    )


def wall_boxes(walls: np.ndarray, road: Polygon) -> list[tuple[float, float, float, float]]:
    """One box per wall segment, off the road: (centre x, centre y, length, angle) each.

    Args:
        walls: (N, 4) wall segments x1, y1, x2, y2 (m).
        road: the road surface the walls bound (the box goes to the side away from it).
    """
    out = []
    for x1, y1, x2, y2 in np.asarray(walls, dtype=np.float64).tolist():
        length = math.hypot(x2 - x1, y2 - y1)
        angle = math.atan2(y2 - y1, x2 - x1)
        nx, ny = -math.sin(angle), math.cos(angle)  # the segment's left normal
        mx, my = (x1 + x2) / 2, (y1 + y2) / 2
        # Probe a centimetre off the middle: a chord of a curved wall lies up to the walls'
        # 2 mm simplification inside the true road edge, so a closer probe can be on the road
        # on both sides.
        if road.contains(Point(mx + SIDE_PROBE * nx, my + SIDE_PROBE * ny)):
            nx, ny = -nx, -ny  # the road is on the left: the box goes right
        half = WALL_THICKNESS / 2
        out.append((mx + half * nx, my + half * ny, length, angle))
    return out


def build_scene(
    client: Any,
    floor_picture: np.ndarray,
    floor_resolution: float,
    walls: np.ndarray,
    road: Polygon,
    wall_height: float,
    radius: float,
    height: float,
    wheel_radius: float,
    axle_track: float,
) -> Scene:
    """Fill an empty pybullet client with the floor, the walls and the robot (at the origin).

    Args:
        client: a ``pybullet_utils.bullet_client.BulletClient`` (DIRECT).
        floor_picture: (H, W, 3) uint8 RGB floor picture, row 0 at y = 0.
        floor_resolution: metres per floor pixel.
        walls: (N, 4) wall segments x1, y1, x2, y2 (m); N may be 0 (an open floor).
        road: the road polygon (which side of a segment is off the road).
        wall_height: the walls' height (m).
        radius: body radius (m).
        height: the body's top above the floor (m).
        wheel_radius: wheel radius (m).
        axle_track: distance between the wheels (m).
    """
    import pybullet as p

    pic = np.ascontiguousarray(floor_picture, dtype=np.uint8)
    size_y, size_x = pic.shape[0] * floor_resolution, pic.shape[1] * floor_resolution
    with tempfile.TemporaryDirectory(prefix="dqnrobot-bullet-") as tmp:
        folder = Path(tmp)
        # The texture's first PNG row is v = 1 (top), so the picture goes in upside down.
        cv2.imwrite(str(folder / "floor.png"), np.flipud(pic)[:, :, ::-1])
        (folder / "floor.obj").write_text(quad_obj(size_x, size_y))
        (folder / "body.obj").write_text(cylinder_obj(radius, height - BODY_CLEARANCE))
        (folder / "robot.urdf").write_text(robot_urdf(radius, height, wheel_radius, axle_track))

        # The floor's collision box (its top at z = 0, a metre wider than the arena all round)
        # carries the quad as its visual shape.
        half = [size_x / 2 + 1.0, size_y / 2 + 1.0, FLOOR_DEPTH / 2]
        slab = client.createCollisionShape(p.GEOM_BOX, halfExtents=half)
        visual = client.createVisualShape(
            p.GEOM_MESH,
            fileName=str(folder / "floor.obj"),
            visualFramePosition=[-size_x / 2, -size_y / 2, FLOOR_DEPTH / 2],
        )
        floor = client.createMultiBody(0, slab, visual, [size_x / 2, size_y / 2, -FLOOR_DEPTH / 2])
        texture = client.loadTexture(str(folder / "floor.png"))
        client.changeVisualShape(floor, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1])

        # Implicit cylinders: otherwise a URDF cylinder collides as a polygonal hull, and the
        # wheels roll on its corners (the robot creeps and yaws while standing still).
        flags = p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_IMPLICIT_CYLINDER
        robot = client.loadURDF(str(folder / "robot.urdf"), [0, 0, 0], flags=flags)
    client.changeDynamics(floor, -1, lateralFriction=FLOOR_FRICTION)
    client.setCollisionFilterGroupMask(floor, -1, GROUP_FLOOR, GROUP_ROBOT)

    # pybullet updates every body's bounding box on every step, so 155 one-box bodies cost
    # more than the robot; a body holds at most 16 shapes (its shape arrays' limit), so the
    # boxes go 16 to a body, in the order of the wall rings (neighbours share a body).
    black = [c / 255 for c in WALL_RGB] + [1.0]
    boxes = wall_boxes(walls, road)
    wall_ids = []
    for first in range(0, len(boxes), SHAPES_PER_BODY):
        chunk = boxes[first : first + SHAPES_PER_BODY]
        half = [[length / 2, WALL_THICKNESS / 2, wall_height / 2] for _, _, length, _ in chunk]
        where = [[cx, cy, wall_height / 2] for cx, cy, _, _ in chunk]
        turn = [client.getQuaternionFromEuler([0, 0, a]) for _, _, _, a in chunk]
        kinds = [p.GEOM_BOX] * len(chunk)
        shape = client.createCollisionShapeArray(
            kinds, halfExtents=half, collisionFramePositions=where, collisionFrameOrientations=turn
        )
        look = client.createVisualShapeArray(
            kinds, halfExtents=half, visualFramePositions=where, visualFrameOrientations=turn
        )
        wid = client.createMultiBody(0, shape, look, [0, 0, 0])
        client.changeVisualShape(wid, -1, rgbaColor=black)
        client.changeDynamics(wid, -1, lateralFriction=WALL_FRICTION)
        client.setCollisionFilterGroupMask(wid, -1, GROUP_WALLS, GROUP_ROBOT)
        wall_ids.append(wid)

    for link in range(-1, client.getNumJoints(robot)):
        client.setCollisionFilterGroupMask(robot, link, GROUP_ROBOT, ROBOT_MASK)
    client.changeDynamics(robot, -1, lateralFriction=SHELL_FRICTION)
    for link in (LEFT_WHEEL, RIGHT_WHEEL):
        client.changeDynamics(robot, link, lateralFriction=WHEEL_FRICTION)
    for link in (FRONT_CASTER, BACK_CASTER):
        client.changeDynamics(robot, link, lateralFriction=CASTER_FRICTION)
    body_z = BODY_CLEARANCE + (height - BODY_CLEARANCE) / 2
    return Scene(floor, tuple(wall_ids), robot, (LEFT_WHEEL, RIGHT_WHEEL), body_z)
