"""The Franka Emika Panda arm (ARCHITECTURE.md §6): its Pinocchio model and collision geometry,
built once from example-robot-data's URDF and SRDF and shared read-only.

- The URDF has nine joints; the two finger joints are locked OPEN (0.04 m each) by
  `pinocchio.buildReducedModel`, the variant that also reduces the collision model, so the hand
  and both fingers ride rigidly on joint 7 and their geometry stays in the collision model. Closed,
  the two finger boxes touch.
- Self-collision pairs: every pair of the reduced collision model (Pinocchio skips geometries on
  the same joint), minus those the SRDF disables (`pinocchio.removeCollisionPairs`).
- The link meshes are convex to within a millimetre (vertices lie up to 1 mm beyond a face's
  plane; their hulls' volumes are 0.002-0.03% larger), so `solid_model` holds them as coal.Convex:
  the same vertices and triangles, checked as solids (GJK, whose support function sees, in
  effect, the vertices' hull), with signed distances. As triangle meshes, Coal would see
  surfaces only and miss an object wholly inside a link.
- Joint position limits are the URDF's; velocity, acceleration and jerk limits are Franka's
  published ones (the URDF has velocities only).

`panda_model()` builds the record once (lru_cache). Nobody may change the Pinocchio objects
it holds: make a Data / GeometryData per use (`model.createData()`, `collision_model.createData()`).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin
from example_robot_data import getModelPath

__all__ = ["PandaModel", "panda_model", "joint_axis", "geometry_vertices", "link_vertices",
           "ARM_JOINTS", "FINGER_OPENING", "READY", "MAX_VELOCITY", "MAX_ACCELERATION", "MAX_JERK"]

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
FINGER_OPENING = 0.04   # m per finger: fully open
# The usual "ready" posture (the SRDF's "default" group state, rounded).
READY = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
# Franka's limits for the arm (rad/s, rad/s^2, rad/s^3).
MAX_VELOCITY = (2.175,) * 4 + (2.61,) * 3
MAX_ACCELERATION = (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)
MAX_JERK = (7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0)

_DESCRIPTION = "panda_description"
_URDF = f"{_DESCRIPTION}/urdf/panda.urdf"
_SRDF = f"{_DESCRIPTION}/srdf/panda.srdf"


def _frozen(values) -> np.ndarray:
    arr = np.array(values, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class PandaModel:
    """The reduced Panda, read-only once built.

    model:            Pinocchio model of the 7 arm joints (nq = nv = 7), base at the origin
    collision_model:  the links' collision geometry (meshes; the fingers are boxes), with the
                      SRDF-filtered self-collision pairs
    solid_model:      the same, each mesh as a coal.Convex (a solid for GJK), same pairs
    lower, upper:     (7,) URDF position limits (rad)
    max_velocity / max_acceleration / max_jerk: (7,) Franka's limits
    link_names:       the link frames that carry collision geometry, base to fingers
    urdf_path, srdf_path: where the description came from
    """

    model: pin.Model
    collision_model: pin.GeometryModel
    solid_model: pin.GeometryModel
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray
    max_acceleration: np.ndarray
    max_jerk: np.ndarray
    link_names: tuple[str, ...]
    urdf_path: str
    srdf_path: str

    @property
    def dof(self) -> int:
        return self.model.nq

    @property
    def ready(self) -> np.ndarray:
        return np.array(READY)

    def pair_names(self, pair_index: int) -> tuple[str, str]:
        """The two geometry names of a collision pair of `collision_model`."""
        cp = self.collision_model.collisionPairs[pair_index]
        objects = self.collision_model.geometryObjects
        return objects[cp.first].name, objects[cp.second].name

    def self_collisions(self, q) -> list[tuple[str, str]]:
        """The self-collision pairs in collision at configuration q (7,), by geometry name."""
        data, geom_data = self.model.createData(), self.collision_model.createData()
        pin.computeCollisions(self.model, data, self.collision_model, geom_data,
                              np.asarray(q, dtype=np.float64), False)
        return [self.pair_names(k) for k, r in enumerate(geom_data.collisionResults) if r.isCollision()]


def _description_root() -> Path:
    return Path(getModelPath(_URDF))


@lru_cache(maxsize=1)
def panda_model() -> PandaModel:
    """Build the reduced Panda once (~20 ms: the URDF, the collision meshes and their hulls, the SRDF)."""
    root = _description_root()
    urdf, srdf = root / _URDF, root / _SRDF
    full = pin.buildModelFromUrdf(str(urdf))
    # The URDF's mesh URIs are package://example-robot-data/robots/..., relative to root/../..
    full_geometry = pin.buildGeomFromUrdf(full, str(urdf), pin.GeometryType.COLLISION,
                                          package_dirs=[str(root.parent.parent)])
    reference = pin.neutral(full)
    locked = []
    for name in FINGER_JOINTS:
        joint = full.getJointId(name)
        reference[full.joints[joint].idx_q] = FINGER_OPENING
        locked.append(joint)
    model, geometry = pin.buildReducedModel(full, full_geometry, locked, reference)
    if tuple(model.names[1:]) != ARM_JOINTS:
        raise RuntimeError(f"unexpected Panda joints {tuple(model.names)}")
    # Pairs after the reduction: the fingers now share joint 7 with the hand and are not paired with it.
    geometry.addAllCollisionPairs()
    pin.removeCollisionPairs(model, geometry, str(srdf))
    links = []
    solid = geometry.copy()
    for obj in solid.geometryObjects:
        if isinstance(obj.geometry, coal.BVHModelBase):
            mesh = obj.geometry.clone()
            mesh.buildConvexRepresentation(False)   # the mesh as a Convex (no hull is computed)
            obj.geometry = mesh.convex
    for obj in geometry.geometryObjects:
        name = model.frames[obj.parentFrame].name
        if name not in links:
            links.append(name)
    return PandaModel(
        model=model, collision_model=geometry, solid_model=solid,
        lower=_frozen(model.lowerPositionLimit), upper=_frozen(model.upperPositionLimit),
        max_velocity=_frozen(MAX_VELOCITY), max_acceleration=_frozen(MAX_ACCELERATION),
        max_jerk=_frozen(MAX_JERK), link_names=tuple(links), urdf_path=str(urdf), srdf_path=str(srdf))


def joint_axis(model: pin.Model, joint: int) -> np.ndarray:
    """The unit axis (3,) of a revolute joint in its own frame, read from its motion subspace."""
    model_joint = model.joints[joint]
    jdata = model_joint.createData()
    model_joint.calc(jdata, np.zeros(model_joint.nq))
    motion = np.asarray(jdata.S).reshape(6, -1)       # [linear; angular]
    if model_joint.nq != 1 or motion.shape[1] != 1 or np.abs(motion[:3]).max() > 0:
        raise NotImplementedError(f"joint {model.names[joint]!r} is not revolute")
    return motion[3:, 0] / np.linalg.norm(motion[3:, 0])


def geometry_vertices(geometry) -> np.ndarray:
    """(V, 3) vertices of a collision geometry in its own frame: a mesh's vertices, a box's
    corners. Distances from a point or a line are convex, so over a mesh or a box they peak
    at one of these."""
    if isinstance(geometry, coal.Box):
        half = np.asarray(geometry.halfSide, dtype=np.float64)
        return np.array(list(itertools.product(*[(-h, h) for h in half])))
    if isinstance(geometry, coal.ConvexBase):
        return np.array(geometry.points(), dtype=np.float64).reshape(-1, 3)
    if hasattr(geometry, "vertices"):
        return np.array(geometry.vertices(), dtype=np.float64).reshape(-1, 3)
    raise NotImplementedError(f"no vertices for {type(geometry).__name__}")


def link_vertices(panda: PandaModel) -> dict[str, np.ndarray]:
    """Every link's collision-geometry vertices in that link's frame, {link name: (V, 3)}."""
    out: dict[str, list[np.ndarray]] = {}
    for obj in panda.collision_model.geometryObjects:
        frame = panda.model.frames[obj.parentFrame]
        # GeometryObject.placement is relative to the parent joint; the frame's too
        to_link = frame.placement.inverse() * obj.placement
        v = geometry_vertices(obj.geometry)
        out.setdefault(frame.name, []).append(v @ to_link.rotation.T + to_link.translation)
    return {name: np.concatenate(parts) for name, parts in out.items()}
