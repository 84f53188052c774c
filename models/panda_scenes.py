"""Procedural, seeded Panda scenes of the kind MoveIt users build, each with a picking query
(ARCHITECTURE.md §6).

Families (`FAMILIES`), in the robot's base frame (base at the origin, z up), built facing +x
and then turned about z by -90, 0 or 90 degrees (axis-aligned boxes stay axis-aligned):

- `table_top`: a table top (a slab in front of the robot, top 0-0.2 m high) with 2-6 objects
  on it: boxes, spheres and cylinders ("cans", written as a column of overlapping spheres of
  the can's radius, spaced by it, until oriented cylinders reach the scene records);
- `shelf`: a shelf 0.45-0.65 m ahead: boards, two side walls, a back wall, 2-4 levels, maybe a
  divider, objects standing near the front of its compartments;
- `cage`: a thin-walled box around the goal region, open at the top or at the side facing the
  robot, with one object on its floor;
- `spheres`: 6-14 spheres of radius 0.04-0.1 m at 0.35-0.8 m from the shoulder, all around.

Beside the families, the shipped point scenes in 3-D (`spheres3d`, MPD's sphere field, in
metres around the base) are Panda scenes too (`SHIPPED`): their obstacles are fixed, and only
the query (a picking task on one of their objects) is drawn per seed.

No object enters the base's own volume (`BASE_RADIUS` around the z axis, below `BASE_HEIGHT`).

The query (`PandaQuery`) is a picking task's: a target object and an approach direction along a
base axis (down onto its top, or horizontally away from the robot into its near side); the hand's
z axis points along the approach, its fingertips `standoff` (2-6 cm) short of the object's
bounding box: the pre-grasp pose. `solve_ik` (models/panda_ik.py) gives collision-free
solutions; the goal is the one nearest the ready posture whose hand geometry (hand and fingers)
lies within `GOAL_REACH` (10 cm, Coal's distance) of the target object. The start is drawn
uniformly within the joint limits, collision-free and at least `MIN_SEPARATION` (1.5 rad) from
the goal in the max-norm (some joint turns by 1.5 rad). Both keep the arm above the floor
plane z = 0 (the covering spheres of links 1 to the fingers; the floor is no obstacle).

`sample_panda_scene(family, seed)` draws scene and query from one numpy Generator seeded by
(family, seed): the same arguments give the same instance. A draw that yields no valid query
is redrawn, at most `attempts` times; then `PandaSceneError` says so.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Sequence

import coal
import numpy as np
import pinocchio as pin
import torch

from .panda import READY, geometry_vertices, panda_model
from .panda_collision import PandaCollisionChecker, world_objects
from .panda_ik import HAND_FRAME, solve_ik
from .panda_kinematics import panda_kinematics, sphere_centers, sphere_radii
from .scenes import Box, Obstacle, Sphere, load_scene

__all__ = ["FAMILIES", "SHIPPED", "PANDA_SCENE_NAMES", "PandaQuery", "PandaSceneInstance", "PandaSceneError", "sample_panda_scene",
           "hand_distance", "intersects_base", "above_floor", "BASE_RADIUS", "BASE_HEIGHT", "GOAL_REACH",
           "MIN_SEPARATION"]

BASE_RADIUS, BASE_HEIGHT = 0.15, 0.3   # m: the base's own volume, kept free of objects
GOAL_REACH = 0.10                      # m: the goal's hand geometry to the target object, at most
MIN_SEPARATION = 1.5                   # rad: start to goal, max-norm, at least
STANDOFF = (0.02, 0.06)                # m: fingertips to the target's bounding box
HAND_LINKS = ("panda_hand", "panda_leftfinger", "panda_rightfinger")
DOWN = np.array([0.0, 0.0, -1.0])
AHEAD = np.array([1.0, 0.0, 0.0])


class PandaSceneError(RuntimeError):
    """A family produced no valid instance within its attempts."""


def _frozen(values) -> np.ndarray:
    arr = np.array(values, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class PandaQuery:
    """start, goal:   (7,) collision-free configurations, >= MIN_SEPARATION apart (max-norm)
    goal_position:    (3,) the `panda_hand` frame's position at the goal
    goal_orientation: (4,) its orientation, [x, y, z, w] (ROS order)
    approach:         (3,) unit direction of the hand's z axis, towards the target
    target:           indices into the instance's obstacles of the object to pick"""

    start: np.ndarray
    goal: np.ndarray
    goal_position: np.ndarray
    goal_orientation: np.ndarray
    approach: np.ndarray
    target: tuple[int, ...]


@dataclass(frozen=True)
class PandaSceneInstance:
    family: str
    seed: int
    obstacles: tuple[Obstacle, ...]
    query: PandaQuery
    attempts: int              # draws it took (1: the first was valid)


@dataclass(frozen=True)
class _Target:
    """An object to pick: its obstacles (indices), bounding box and possible approaches."""

    indices: tuple[int, ...]
    center: np.ndarray
    half: np.ndarray
    approaches: tuple[np.ndarray, ...]


# -- geometry helpers -----------------------------------------------------------------------

def _box(center, size) -> Box:
    return Box(tuple(float(c) for c in center), tuple(float(s) for s in size))


def _sphere(center, radius) -> Sphere:
    return Sphere(tuple(float(c) for c in center), float(radius))


def _turn_vector(v, quarter: int) -> np.ndarray:
    x, y, z = (float(c) for c in v)
    for _ in range(quarter % 4):
        x, y = -y, x
    return np.array([x, y, z])


def _turn(o: Obstacle, quarter: int) -> Obstacle:
    center = _turn_vector(o.center, quarter)
    if isinstance(o, Sphere):
        return _sphere(center, o.radius)
    return _box(center, o.size if quarter % 2 == 0 else (o.size[1], o.size[0], o.size[2]))


def intersects_base(o: Obstacle) -> bool:
    """Whether an obstacle reaches into the base's volume: within BASE_RADIUS of the z axis,
    below BASE_HEIGHT."""
    if isinstance(o, Sphere):
        radial = max(0.0, float(np.hypot(o.center[0], o.center[1])) - BASE_RADIUS)
        vertical = max(0.0, float(o.center[2]) - BASE_HEIGHT)
        return bool(np.hypot(radial, vertical) < o.radius)
    low = np.asarray(o.center) - 0.5 * np.asarray(o.size)
    high = np.asarray(o.center) + 0.5 * np.asarray(o.size)
    nearest = np.clip(0.0, low[:2], high[:2])             # the box's xy point nearest the axis
    return bool(low[2] < BASE_HEIGHT and np.hypot(*nearest) < BASE_RADIUS)


def _object(rng: np.random.Generator, base: np.ndarray, kind: str, obstacles: list[Obstacle]) -> _Target:
    """An object standing on the surface point `base`: kind box, sphere or can (a column of
    spheres). Appends its obstacles; its target gets the top approach, and the side one when
    it is tall enough for the hand to come from the side."""
    first = len(obstacles)
    if kind == "box":
        size = np.array([rng.uniform(0.04, 0.1), rng.uniform(0.04, 0.1), rng.uniform(0.04, 0.2)])
        center = base + [0.0, 0.0, size[2] / 2]
        obstacles.append(_box(center, size))
        half = size / 2
    elif kind == "sphere":
        radius = rng.uniform(0.03, 0.06)
        center = base + [0.0, 0.0, radius]
        obstacles.append(_sphere(center, radius))
        half = np.full(3, radius)
    else:
        radius, height = rng.uniform(0.025, 0.045), rng.uniform(0.08, 0.2)
        count = max(1, int(round((height - 2 * radius) / radius)) + 1)
        zs = np.linspace(radius, max(radius, height - radius), count)
        obstacles.extend(_sphere(base + [0.0, 0.0, z], radius) for z in zs)
        height = zs[-1] + radius
        center, half = base + [0.0, 0.0, height / 2], np.array([radius, radius, height / 2])
    approaches = (DOWN, AHEAD) if half[2] >= 0.03 else (DOWN,)
    return _Target(tuple(range(first, len(obstacles))), center, half, approaches)


def _footprint_free(xy, radius, placed: list[tuple[np.ndarray, float]], gap: float = 0.04) -> bool:
    return all(np.linalg.norm(xy - p) >= radius + r + gap for p, r in placed)


# -- families (built facing +x) --------------------------------------------------------------

def _table_top(rng: np.random.Generator) -> tuple[list[Obstacle], list[_Target]]:
    top, thickness = rng.uniform(0.0, 0.2), 0.04
    near, depth, width = rng.uniform(0.25, 0.4), rng.uniform(0.5, 0.7), rng.uniform(0.8, 1.2)
    middle_y = rng.uniform(-0.1, 0.1)
    obstacles: list[Obstacle] = [_box([near + depth / 2, middle_y, top - thickness / 2], [depth, width, thickness])]
    targets: list[_Target] = []
    placed: list[tuple[np.ndarray, float]] = []
    far = min(near + depth, 0.8) - 0.08
    half_width = min(width / 2 - 0.08, 0.4)
    for _ in range(int(rng.integers(2, 7))):
        for _ in range(30):
            xy = np.array([rng.uniform(near + 0.08, far), middle_y + rng.uniform(-half_width, half_width)])
            if _footprint_free(xy, 0.07, placed):
                placed.append((xy, 0.07))
                kind = str(rng.choice(["box", "sphere", "can"]))
                targets.append(_object(rng, np.array([xy[0], xy[1], top]), kind, obstacles))
                break
    return obstacles, targets


def _shelf(rng: np.random.Generator) -> tuple[list[Obstacle], list[_Target]]:
    front, depth, width = rng.uniform(0.45, 0.65), rng.uniform(0.25, 0.35), rng.uniform(0.6, 0.9)
    middle_y, bottom = rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.15)
    board, levels, level_height = 0.02, int(rng.integers(2, 5)), rng.uniform(0.22, 0.32)
    levels = max(1, min(levels, int((1.1 - bottom) // (level_height + board))))
    height = levels * (level_height + board) + board
    cx, cz = front + depth / 2, bottom + height / 2
    obstacles: list[Obstacle] = []
    for k in range(levels + 1):
        obstacles.append(_box([cx, middle_y, bottom + board / 2 + k * (level_height + board)], [depth, width, board]))
    for side in (-1, 1):
        obstacles.append(_box([cx, middle_y + side * (width / 2 + board / 2), cz], [depth, board, height]))
    obstacles.append(_box([front + depth + board / 2, middle_y, cz], [board, width + 2 * board, height]))
    bays = [(middle_y - width / 2, middle_y + width / 2)]
    if rng.random() < 0.5:
        split = middle_y + rng.uniform(-0.15, 0.15) * width
        obstacles.append(_box([cx, split, cz], [depth, board, height]))
        bays = [(bays[0][0], split - board / 2), (split + board / 2, bays[0][1])]
    targets: list[_Target] = []
    for k in range(levels):
        surface = bottom + board + k * (level_height + board)
        for low_y, high_y in bays:
            if high_y - low_y < 0.16:
                continue
            placed: list[tuple[np.ndarray, float]] = []
            for _ in range(int(rng.integers(0, 3))):
                xy = np.array([front + rng.uniform(0.06, 0.14), rng.uniform(low_y + 0.07, high_y - 0.07)])
                if not _footprint_free(xy, 0.07, placed):
                    continue
                placed.append((xy, 0.07))
                kind = str(rng.choice(["box", "sphere", "can"]))
                target = _object(rng, np.array([xy[0], xy[1], surface]), kind, obstacles)
                if 2 * target.half[2] > level_height - 0.05:    # leave the hand room above it
                    del obstacles[target.indices[0]:]
                    continue
                targets.append(_Target(target.indices, target.center, target.half, (AHEAD,)))
    return obstacles, targets


def _cage(rng: np.random.Generator) -> tuple[list[Obstacle], list[_Target]]:
    inner = np.array([rng.uniform(0.3, 0.42), rng.uniform(0.3, 0.42), rng.uniform(0.25, 0.35)])
    wall = rng.uniform(0.01, 0.02)
    center = np.array([rng.uniform(0.4, 0.6), rng.uniform(-0.2, 0.2), rng.uniform(0.0, 0.3) + inner[2] / 2])
    open_top = bool(rng.random() < 0.5)
    outer = inner + 2 * wall
    half_in = inner / 2
    faces = {"bottom": ([0, 0, -half_in[2] - wall / 2], [outer[0], outer[1], wall]),
             "top": ([0, 0, half_in[2] + wall / 2], [outer[0], outer[1], wall]),
             "back": ([half_in[0] + wall / 2, 0, 0], [wall, outer[1], inner[2]]),
             "front": ([-half_in[0] - wall / 2, 0, 0], [wall, outer[1], inner[2]]),
             "left": ([0, half_in[1] + wall / 2, 0], [inner[0], wall, inner[2]]),
             "right": ([0, -half_in[1] - wall / 2, 0], [inner[0], wall, inner[2]])}
    del faces["top" if open_top else "front"]
    obstacles: list[Obstacle] = [_box(center + np.array(c), s) for c, s in faces.values()]
    floor = center[2] - half_in[2]
    margin = 0.08
    x = rng.uniform(center[0] - half_in[0] + margin, center[0] + (half_in[0] - margin if open_top else 0.0))
    y = rng.uniform(center[1] - half_in[1] + margin, center[1] + half_in[1] - margin)
    target = _object(rng, np.array([x, y, floor]), str(rng.choice(["box", "sphere", "can"])), obstacles)
    if not open_top and 2 * target.half[2] > inner[2] - 0.08:
        return obstacles, []
    return obstacles, [_Target(target.indices, target.center, target.half, (DOWN,) if open_top else (AHEAD,))]


def _spheres(rng: np.random.Generator) -> tuple[list[Obstacle], list[_Target]]:
    shoulder = np.array([0.0, 0.0, 0.333])
    obstacles: list[Obstacle] = []
    targets: list[_Target] = []
    count = int(rng.integers(6, 15))
    while len(obstacles) < count:
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        center = shoulder + rng.uniform(0.35, 0.8) * direction
        sphere = _sphere(center, rng.uniform(0.04, 0.1))
        if not 0.05 <= center[2] <= 0.9 or intersects_base(sphere):
            continue
        axis = int(np.argmax(np.abs(center[:2])))          # towards it from the base, along x or y
        side = np.zeros(3)
        side[axis] = np.sign(center[axis])
        targets.append(_Target((len(obstacles),), center, np.full(3, sphere.radius), (DOWN, side)))
        obstacles.append(sphere)
    return obstacles, targets


def _shipped(name: str) -> Callable[[np.random.Generator], tuple[list[Obstacle], list[_Target]]]:
    """A shipped scene's fixed obstacles; every sphere or box above the floor is a target,
    approached from above or from the base's side."""
    def build(rng: np.random.Generator) -> tuple[list[Obstacle], list[_Target]]:
        obstacles = list(load_scene(name).obstacles)
        targets = []
        for i, o in enumerate(obstacles):
            center, half, radius = (np.asarray(v, dtype=np.float64) for v in o.rounded_box())
            half = half + radius
            if center[2] <= half[2]:                       # resting on the floor: from above only
                targets.append(_Target((i,), center, half, (DOWN,)))
                continue
            axis = int(np.argmax(np.abs(center[:2])))
            side = np.zeros(3)
            side[axis] = np.sign(center[axis])
            targets.append(_Target((i,), center, half, (DOWN, side)))
        return obstacles, targets
    return build


_BUILDERS: dict[str, Callable[[np.random.Generator], tuple[list[Obstacle], list[_Target]]]] = {
    "table_top": _table_top, "shelf": _shelf, "cage": _cage, "spheres": _spheres}
FAMILIES = tuple(_BUILDERS)             # the procedural families (the scene-agnostic prior's)
SHIPPED = ("spheres3d",)                # fixed shipped scenes, queries drawn per seed
_BUILDERS.update({name: _shipped(name) for name in SHIPPED})
PANDA_SCENE_NAMES = FAMILIES + SHIPPED
_UNTURNED = ("spheres",) + SHIPPED      # no quarter turn: symmetric, or fixed as shipped


# -- the query ----------------------------------------------------------------------------------

@lru_cache(maxsize=1)
def _hand_reach() -> float:
    """How far the hand geometry (fingertips) reaches along the hand frame's z axis (m)."""
    panda = panda_model()
    model, reach = panda.model, 0.0
    hand = model.frames[model.getFrameId(HAND_FRAME)].placement
    for obj in panda.collision_model.geometryObjects:
        if model.frames[obj.parentFrame].name in HAND_LINKS:
            # GeometryObject.placement is in its parent joint's frame, as the hand frame's is
            to_hand = hand.inverse() * obj.placement
            v = geometry_vertices(obj.geometry) @ to_hand.rotation.T + to_hand.translation
            reach = max(reach, float(v[:, 2].max()))
    return reach


def _pregrasp(target: _Target, approach: np.ndarray, standoff: float, rng: np.random.Generator):
    """The hand pose (position, [x, y, z, w]) whose fingertips stop `standoff` short of the
    target's bounding box, the hand's z axis along `approach`, fingers closing across it."""
    support = float(np.abs(approach) @ target.half)
    position = target.center - approach * (support + standoff + _hand_reach())
    if approach[2] < -0.5:                                   # from above: any of the box's two axes
        fingers = np.array([1.0, 0.0, 0.0]) if rng.random() < 0.5 else np.array([0.0, 1.0, 0.0])
    else:                                                    # from the side: fingers horizontal
        fingers = np.cross([0.0, 0.0, 1.0], approach)
    fingers = fingers * (1.0 if rng.random() < 0.5 else -1.0)
    rotation = np.column_stack([np.cross(fingers, approach), fingers, approach])
    return position, pin.Quaternion(rotation).coeffs().copy()      # Eigen's order: x, y, z, w


def hand_distance(q, obstacles: Sequence[Obstacle]) -> np.ndarray:
    """(len(obstacles),) Coal distance from the hand geometry (hand and fingers, solid) at
    configuration q (7,) to each obstacle; negative when they intersect."""
    panda = panda_model()
    model, geometry = panda.model, panda.solid_model
    data, geometry_data = model.createData(), geometry.createData()
    pin.updateGeometryPlacements(model, data, geometry, geometry_data, np.asarray(q, dtype=np.float64))
    hand = [(obj.geometry, coal.Transform3s(geometry_data.oMg[k].rotation, geometry_data.oMg[k].translation))
            for k, obj in enumerate(geometry.geometryObjects) if model.frames[obj.parentFrame].name in HAND_LINKS]
    out = np.empty(len(obstacles))
    for i, world in enumerate(world_objects(obstacles)):
        placement = world.placement()
        other = (world.geometry(), coal.Transform3s(placement.rotation, placement.translation))
        out[i] = min(coal.distance(g, t, *other, coal.DistanceRequest(), coal.DistanceResult()) for g, t in hand)
    return out


def above_floor(q) -> np.ndarray:
    """(N,) for configurations (N, 7): every covering sphere of links 1 to the fingers lies above z = 0."""
    kin = panda_kinematics()
    arm = torch.tensor([link != "panda_link0" for link in kin.sphere_link])
    centers = sphere_centers(torch.as_tensor(np.asarray(q, dtype=np.float64).reshape(-1, 7)), kin)
    low = centers[..., 2] - sphere_radii(torch.float64, kin=kin)
    return (low[:, arm] >= 0.0).all(dim=1).numpy()


def _query(rng: np.random.Generator, obstacles: list[Obstacle], targets: list[_Target]) -> PandaQuery | None:
    panda = panda_model()
    checker = PandaCollisionChecker(world_objects(obstacles), panda=panda)
    goal = None
    for t in rng.permutation(len(targets))[:3]:
        target = targets[int(t)]
        approach = target.approaches[int(rng.integers(len(target.approaches)))]
        position, orientation = _pregrasp(target, approach, float(rng.uniform(*STANDOFF)), rng)
        result = solve_ik(position, orientation, rng=rng, checker=checker, reference=READY, panda=panda)
        chosen = [q for q in result.solutions[above_floor(result.solutions)] if
                  hand_distance(q, [obstacles[i] for i in target.indices]).min() <= GOAL_REACH] \
            if result.found else []
        if chosen:
            goal = chosen[0]
            break
    if goal is None:
        return None
    starts = rng.uniform(panda.lower, panda.upper, size=(64, panda.dof))
    apart = np.abs(starts - goal).max(axis=1) >= MIN_SEPARATION
    starts = starts[apart & above_floor(starts)]
    starts = starts[~checker.configurations_in_collision(starts)] if len(starts) else starts
    if not len(starts):
        return None
    return PandaQuery(start=_frozen(starts[0]), goal=_frozen(goal), goal_position=_frozen(position),
                      goal_orientation=_frozen(orientation), approach=_frozen(approach), target=target.indices)


def sample_panda_scene(family: str, seed: int, attempts: int = 20) -> PandaSceneInstance:
    """A scene of `family` with its picking query, the same for the same (family, seed).

    Raises ValueError for an unknown family, PandaSceneError when `attempts` draws give no valid
    instance (no target object with a collision-free pre-grasp, or no start for it)."""
    if family not in _BUILDERS:
        raise ValueError(f"unknown Panda scene family {family!r}; known: {', '.join(PANDA_SCENE_NAMES)}")
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    rng = np.random.default_rng((PANDA_SCENE_NAMES.index(family), int(seed)))
    for attempt in range(1, attempts + 1):
        obstacles, targets = _BUILDERS[family](rng)
        if family not in _UNTURNED:
            quarter = int(rng.integers(-1, 2))
            obstacles = [_turn(o, quarter) for o in obstacles]
            targets = [_Target(t.indices, _turn_vector(t.center, quarter),
                               np.abs(_turn_vector(t.half, quarter)),
                               tuple(_turn_vector(a, quarter) for a in t.approaches)) for t in targets]
        if not targets or any(intersects_base(o) for o in obstacles):
            continue
        query = _query(rng, obstacles, targets)
        if query is not None:
            return PandaSceneInstance(family=family, seed=int(seed), obstacles=tuple(obstacles), query=query,
                                      attempts=attempt)
    raise PandaSceneError(f"no valid {family!r} instance for seed {seed} in {attempts} attempts")
