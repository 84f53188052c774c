"""MoveIt's world objects as request obstacles: `obstacles_from_planning_scene` reads a
`moveit_msgs/PlanningScene` given as a dict (as read from YAML or JSON, e.g. a saved scene or
`ros2 topic echo` output) and returns the client's obstacle helpers (Sphere, Box, Cylinder).

What it reads of each `world.collision_objects[*]`: `id`, `header.frame_id`, `pose` (the object's
pose, optional), `primitives` (`{type, dimensions}`), `primitive_poses` and `operation`. A
primitive's world pose is `pose * primitive_pose` when the object has a pose, else its
`primitive_pose` (older MoveIt: primitive poses in the header frame). Quaternions are
`{x, y, z, w}`; one of all zeros (a message's default) is the identity, as MoveIt takes it.
Attached objects (`robot_state.attached_collision_objects`) and the octomap are not world
obstacles and are not read.
"""
from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from typing import Any

from .records import Box, Cylinder, Sphere, WireObstacle

__all__ = ["obstacles_from_planning_scene", "PLANNING_FRAMES"]

PLANNING_FRAMES = ("world", "panda_link0", "")  # frames taken as the planning frame by default
QUATERNION_TOLERANCE = 1e-3                     # the service's: |norm - 1| beyond this is refused

# shape_msgs/SolidPrimitive types; moveit_msgs/CollisionObject operations
_PRIMITIVES = {1: "BOX", 2: "SPHERE", 3: "CYLINDER", 4: "CONE", 5: "PRISM"}
_OPERATIONS = {0: "ADD", 1: "REMOVE", 2: "APPEND", 3: "MOVE"}
_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def _name(value: Any, codes: dict[int, str], what: str, object_id: str) -> str:
    if isinstance(value, (bytes, bytearray)) and len(value) == 1:   # a byte field from ROS 2 output
        value = value[0]
    if isinstance(value, int) and not isinstance(value, bool) and value in codes:
        return codes[value]
    if isinstance(value, str) and value.strip().upper() in codes.values():
        return value.strip().upper()
    raise ValueError(f"collision object {object_id!r}: unknown {what} {value!r}")


def _quaternion(q: Mapping | None, object_id: str) -> tuple[float, float, float, float]:
    if q is None:
        return _IDENTITY
    x, y, z, w = (float(q.get(k, 0.0)) for k in ("x", "y", "z", "w"))
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if norm == 0.0:
        return _IDENTITY
    if not abs(norm - 1.0) <= QUATERNION_TOLERANCE:
        raise ValueError(f"collision object {object_id!r}: orientation {q} is not a unit quaternion (norm {norm:.6g})")
    return x / norm, y / norm, z / norm, w / norm


def _pose(pose: Mapping | None, object_id: str) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    pose = pose or {}
    p = pose.get("position") or {}
    return (float(p.get("x", 0.0)), float(p.get("y", 0.0)), float(p.get("z", 0.0))), \
        _quaternion(pose.get("orientation"), object_id)


def _multiply(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    """The Hamilton product a * b of quaternions [x, y, z, w]."""
    x1, y1, z1, w1 = a
    x2, y2, z2, w2 = b
    return (w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2)


def _rotate(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """v rotated by the unit quaternion q: v + 2w (u x v) + 2 u x (u x v), u = (x, y, z)."""
    x, y, z, w = q
    tx, ty, tz = 2 * (y * v[2] - z * v[1]), 2 * (z * v[0] - x * v[2]), 2 * (x * v[1] - y * v[0])
    return (v[0] + w * tx + y * tz - z * ty, v[1] + w * ty + z * tx - x * tz, v[2] + w * tz + x * ty - y * tx)


def _compose(outer, inner):
    """outer * inner of poses (position, quaternion)."""
    (p1, q1), (p2, q2) = outer, inner
    r = _rotate(q1, p2)
    q = _multiply(q1, q2)
    norm = math.sqrt(sum(c * c for c in q))
    return (p1[0] + r[0], p1[1] + r[1], p1[2] + r[2]), tuple(c / norm for c in q)


def _primitive(primitive: Mapping, pose, object_id: str) -> WireObstacle:
    kind = _name(primitive.get("type"), _PRIMITIVES, "primitive type", object_id)
    dims = [float(d) for d in primitive.get("dimensions") or ()]
    center, orientation = pose
    oriented = None if orientation[:3] == (0.0, 0.0, 0.0) else list(orientation)
    need = {"BOX": 3, "SPHERE": 1, "CYLINDER": 2}.get(kind)
    if need is None:
        raise ValueError(f"collision object {object_id!r}: {kind} primitives are not supported "
                         "(boxes, spheres and cylinders are)")
    if len(dims) < need or not all(d > 0 and math.isfinite(d) for d in dims[:need]):
        raise ValueError(f"collision object {object_id!r}: a {kind} needs {need} positive dimensions, got {dims}")
    if kind == "BOX":           # [x, y, z]: full edge lengths
        return Box(list(center), dims[:3], oriented)
    if kind == "SPHERE":        # [radius]
        return Sphere(list(center), dims[0])
    return Cylinder(list(center), radius=dims[1], length=dims[0], orientation=oriented)  # [height, radius]


def obstacles_from_planning_scene(scene: Mapping, accepted_frames: Collection[str] = PLANNING_FRAMES) -> list[WireObstacle]:
    """The world objects of a MoveIt PlanningScene dict as obstacles for `plan(obstacles=...)`.

    The objects are read in order, as MoveIt applies them: ADD, APPEND and a missing operation
    add the object's primitives; REMOVE drops what earlier entries added under its id (an
    empty id: everything so far). ValueError, naming the object's id, for what cannot be sent as it is: a frame
    outside `accepted_frames` (the planning frame: no transforms are looked up), a CONE or other
    unsupported primitive, meshes or planes, a MOVE (it needs the object's earlier pose), a
    primitive without its pose, or malformed dimensions or quaternions.
    """
    world = scene.get("world") or {}
    placed_by: list[tuple[str, WireObstacle]] = []  # (object id, obstacle), in order
    for i, obj in enumerate(world.get("collision_objects") or ()):
        object_id = str(obj.get("id", f"collision_objects[{i}]"))
        operation = _name(obj.get("operation", 0), _OPERATIONS, "operation", object_id)
        if operation == "REMOVE":
            placed_by = [(owner, o) for owner, o in placed_by if str(obj.get("id", "")) and owner != object_id]
            continue
        if operation == "MOVE":
            raise ValueError(f"collision object {object_id!r}: MOVE needs the object's earlier pose; "
                             "send the object itself (ADD)")
        frame = str((obj.get("header") or {}).get("frame_id", "")).lstrip("/")
        if frame not in accepted_frames:
            raise ValueError(f"collision object {object_id!r}: frame {frame!r} is not the planning frame "
                             f"({', '.join(repr(f) for f in accepted_frames)})")
        for unsupported in ("meshes", "planes"):
            if obj.get(unsupported):
                raise ValueError(f"collision object {object_id!r}: {unsupported} are not supported "
                                 "(boxes, spheres and cylinders are)")
        primitives = list(obj.get("primitives") or ())
        poses = list(obj.get("primitive_poses") or ())
        if len(poses) != len(primitives):
            raise ValueError(f"collision object {object_id!r}: {len(primitives)} primitives but "
                             f"{len(poses)} primitive_poses")
        outer = _pose(obj["pose"], object_id) if obj.get("pose") is not None else None
        for primitive, pose in zip(primitives, poses):
            placed = _pose(pose, object_id)
            placed_by.append((object_id, _primitive(primitive, _compose(outer, placed) if outer else placed, object_id)))
    return [o for _, o in placed_by]
