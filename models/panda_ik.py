"""Batched damped-least-squares inverse kinematics of the Panda hand (ARCHITECTURE.md §6).

`solve_ik` drives many seeds at once (random ones within the joint limits, plus any given,
such as the start configuration) towards a `panda_hand` pose: position (3,) in the base frame
and orientation quaternion [x, y, z, w] (ROS order). Each iteration, per active seed:

- error e = [p* - p; log3(R* R^T)], world-aligned: the position error in metres and the
  rotation (axis times angle, radians) that takes the hand onto the target orientation;
- Jacobian J of the hand frame, LOCAL_WORLD_ALIGNED (Pinocchio's `computeJointJacobians` +
  `getFrameJacobian`; the same as `computeFrameJacobian`), so J dq predicts the change of e;
- the damped step dq = J^T (J J^T + damping^2 I)^-1 e, its largest joint move capped at
  `max_step`, then q clamped to the joint limits.

A seed stops once within the tolerance (position metres and orientation radians both), or, with
`stall_window`, once its error (in tolerances, the larger of position and orientation) has not
fallen by `stall_drop` in that many iterations: a seed pinned against a joint limit or circling
a singularity runs the full `max_iterations` otherwise. Measured on 15 held-out queries each of
cage, shelf, spheres, table top and spheres3d: 60% of the 65 seeds never converge; stopping them
after 10 stalled iterations took the call from 32-49 ms to 11-18 ms, kept 95-97% of the
solutions and every query's having one, and left the nearest solution unchanged in 66 of 75.
The planner uses it; scene generation does not (its instances stay those the shipped models and
held-out queries were drawn from). Why
Pinocchio and not a batched torch version on models/panda_kinematics.py: the 6 x 6 solves are
batched over seeds in numpy, and the kinematics of one seed cost ~3 us in Pinocchio's C++
(Jacobians, frame, log3), so 64 seeds x 100 iterations take ~30 ms on the 2-core dev CPU,
while torch's forward kinematics and solve alone took ~90 ms (small tensors: per-op overhead
dominates), and converged seeds leave the Pinocchio loop for free.

The converged seeds are re-measured, checked with Coal (`PandaCollisionChecker`: self-collision
and the world objects), deduplicated (two solutions whose joints all differ by less than
`duplicate_within` are one) and ranked by Euclidean joint distance from a reference (default:
the first given seed, else the ready posture). When none survives, the result is empty (the
service's NO_IK_SOLUTION); nothing raises for an unreachable or blocked target. The colliding
ones are kept as `blocked`: `sweep_self_motion` walks the arm's self-motion from them (along the
Jacobian's null space, the hand held on the pose), where free solutions of a blocked goal often
lie.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
import pinocchio as pin

from .panda import READY, PandaModel, panda_model
from .panda_collision import PandaCollisionChecker, WorldObject, world_objects
from .oriented import Cylinder
from .scenes import Box, Obstacle, Sphere

__all__ = ["IKResult", "solve_ik", "sweep_self_motion", "distinct", "hand_pose", "hand_poses", "pose_errors", "HAND_FRAME"]

HAND_FRAME = "panda_hand"
DUPLICATE_WITHIN = 0.05  # rad: two solutions whose joints all differ by less are one


@dataclass(frozen=True)
class IKResult:
    """Solutions of one IK call, best first (K may be 0: no solution).

    solutions:          (K, 7) collision-free, distinct configurations within the tolerance
    position_errors:    (K,) metres from the target position (Pinocchio's forward kinematics)
    orientation_errors: (K,) radians, angle of the rotation from the hand to the target
    distances:          (K,) Euclidean joint distance from the reference (the ranking key)
    seeds:              seeds tried (random plus given)
    iterations:         iterations run (the most any seed took)
    converged:          seeds that reached the tolerance, before the collision check and dedup
    in_collision:       of those, how many Coal found in collision
    time_s:             wall time of the call
    blocked:            (B, 7) those in collision, distinct (a self-motion search starts there)

    `sweep_self_motion` returns one too, its fields counted over its walk (see its docstring).
    """

    solutions: np.ndarray
    position_errors: np.ndarray
    orientation_errors: np.ndarray
    distances: np.ndarray
    seeds: int
    iterations: int
    converged: int
    in_collision: int
    time_s: float
    blocked: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))

    @property
    def found(self) -> bool:
        return len(self.solutions) > 0


def _rotation(orientation) -> np.ndarray:
    x, y, z, w = (float(c) for c in orientation)    # ROS order [x, y, z, w]
    quaternion = pin.Quaternion(w, x, y, z)
    if not quaternion.norm() > 1e-9:
        raise ValueError(f"orientation {orientation} is no rotation")
    quaternion.normalize()
    return quaternion.matrix()


def hand_poses(q, panda: PandaModel | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Hand positions (N, 3) and orientations (N, 4) [x, y, z, w] for configurations (N, 7)."""
    panda = panda or panda_model()
    model, data = panda.model, panda.model.createData()
    frame = model.getFrameId(HAND_FRAME)
    q = np.asarray(q, dtype=np.float64).reshape(-1, panda.dof)
    positions, orientations = np.empty((len(q), 3)), np.empty((len(q), 4))
    for i, qi in enumerate(q):
        pin.forwardKinematics(model, data, qi)
        placement = pin.updateFramePlacement(model, data, frame)
        positions[i] = placement.translation
        orientations[i] = pin.Quaternion(placement.rotation).coeffs()   # Eigen's order: x, y, z, w
    return positions, orientations


def hand_pose(q, panda: PandaModel | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The hand's position (3,) and orientation (4,) [x, y, z, w] at configuration q (7,)."""
    positions, orientations = hand_poses(np.asarray(q)[None], panda)
    return positions[0], orientations[0]


def pose_errors(q, position, orientation, panda: PandaModel | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(N,) position errors (m) and (N,) orientation errors (rad) of configurations (N, 7)."""
    positions, orientations = hand_poses(q, panda)
    target = _rotation(orientation)
    angles = np.array([np.linalg.norm(pin.log3(_rotation(o).T @ target)) for o in orientations])
    return np.linalg.norm(positions - np.asarray(position, dtype=np.float64), axis=1), angles


def _checker(obstacles: Sequence[Obstacle | WorldObject], checker: PandaCollisionChecker | None,
             panda: PandaModel) -> PandaCollisionChecker:
    if checker is not None:
        return checker
    objects = [world_objects([o])[0] if isinstance(o, (Sphere, Box, Cylinder)) else o for o in obstacles]
    return PandaCollisionChecker(objects, panda=panda)


def distinct(candidates: np.ndarray, within: float = DUPLICATE_WITHIN) -> np.ndarray:
    """Indices of candidates (in their order) kept when each one closer than `within` (max joint
    difference) to an earlier kept one is dropped."""
    kept: list[int] = []
    for i, c in enumerate(candidates):
        if not kept or np.abs(candidates[kept] - c).max(axis=1).min() >= within:
            kept.append(i)
    return np.array(kept, dtype=np.int64)


def solve_ik(position, orientation, *, seeds=None, random_seeds: int = 64,
             rng: np.random.Generator | int | None = 0,
             obstacles: Sequence[Obstacle | WorldObject] = (), checker: PandaCollisionChecker | None = None,
             position_tolerance: float = 1e-3, orientation_tolerance: float = 1e-2,
             max_iterations: int = 100, damping: float = 0.05, max_step: float = 0.5,
             stall_window: int | None = None, stall_drop: float = 0.1,
             duplicate_within: float = DUPLICATE_WITHIN, reference=None, panda: PandaModel | None = None) -> IKResult:
    """Collision-free configurations that put the hand at `position` (3,) with `orientation`
    [x, y, z, w], within `position_tolerance` (m) and `orientation_tolerance` (rad).

    seeds:         (S, 7) given seeds, tried first (clamped to the limits); `random_seeds` more
                   are drawn uniformly within the joint limits from `rng` (a Generator or a
                   seed: the same seed gives the same result)
    obstacles / checker: the world (scene obstacles or world objects, or a built checker);
                   self-collision is always checked
    reference:     (7,) the ranking's reference; default the first given seed, else READY
    stall_window:  drop a seed whose error has not fallen by the fraction `stall_drop` in this
                   many iterations (None: every seed runs until it converges or max_iterations)
    """
    if stall_window is not None and (stall_window < 1 or not 0.0 < stall_drop < 1.0):
        raise ValueError(f"stall_window must be >= 1 and stall_drop in (0, 1), got {stall_window} and {stall_drop}")
    start = time.perf_counter()
    panda = panda or panda_model()
    model, data = panda.model, panda.model.createData()
    frame = model.getFrameId(HAND_FRAME)
    lower, upper = panda.lower, panda.upper
    target_p = np.asarray(position, dtype=np.float64).reshape(3)
    target_r = _rotation(orientation)
    given = np.zeros((0, panda.dof)) if seeds is None else np.asarray(seeds, dtype=np.float64).reshape(-1, panda.dof)
    generator = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    q = np.concatenate([np.clip(given, lower, upper),
                        generator.uniform(lower, upper, size=(random_seeds, panda.dof))])
    n = len(q)
    done = np.zeros(n, dtype=bool)
    stalled = np.zeros(n, dtype=bool)
    # each seed's error (in tolerances) of the last stall_window + 1 iterations, a ring
    history = np.full((stall_window + 1, n), np.inf) if stall_window else None
    damping_sq = damping * damping * np.eye(6)
    jacobians, errors = np.empty((n, 6, panda.dof)), np.empty((n, 6))
    iterations = 0
    for iteration in range(max_iterations + 1):
        active = np.flatnonzero(~done & ~stalled)
        if not len(active):
            break
        _measure(model, data, frame, q, active, target_p, target_r, errors, jacobians)
        e = errors[active]
        position_error, orientation_error = np.linalg.norm(e[:, :3], axis=1), np.linalg.norm(e[:, 3:], axis=1)
        converged = (position_error <= position_tolerance) & (orientation_error <= orientation_tolerance)
        done[active] = converged
        active = active[~converged]
        if history is not None and len(active):
            error = np.maximum(position_error / position_tolerance,
                               orientation_error / orientation_tolerance)[~converged]
            history[iteration % (stall_window + 1), active] = error
            if iteration >= stall_window:
                earlier = history[(iteration + 1) % (stall_window + 1), active]
                stop = error > (1.0 - stall_drop) * earlier
                stalled[active[stop]] = True
                active = active[~stop]
        if iteration == max_iterations or not len(active):
            break
        iterations = iteration + 1
        J = jacobians[active]
        y = np.linalg.solve(J @ J.transpose(0, 2, 1) + damping_sq, errors[active][..., None])
        dq = (J.transpose(0, 2, 1) @ y)[..., 0]
        largest = np.abs(dq).max(axis=1, keepdims=True)
        dq *= np.minimum(1.0, max_step / np.maximum(largest, 1e-12))
        q[active] = np.clip(q[active] + dq, lower, upper)
    checker = _checker(obstacles, checker, panda)
    if reference is None:
        reference = given[0] if len(given) else np.array(READY)
    return _result(q[done], target_p, orientation, checker, reference, duplicate_within, panda, seeds=n,
                   iterations=iterations, started=start)


def _measure(model, data, frame: int, q: np.ndarray, rows: np.ndarray, target_p: np.ndarray, target_r: np.ndarray,
             errors: np.ndarray, jacobians: np.ndarray) -> None:
    """errors[rows] (pose error [position; log3 rotation], world-aligned) and jacobians[rows]
    (the hand's, LOCAL_WORLD_ALIGNED) at q[rows]: ~3 us a row in Pinocchio's C++."""
    for i in rows:
        pin.computeJointJacobians(model, data, q[i])
        hand = pin.updateFramePlacement(model, data, frame)
        errors[i, :3] = target_p - hand.translation
        errors[i, 3:] = pin.log3(target_r @ hand.rotation.T)
        jacobians[i] = pin.getFrameJacobian(model, data, frame, pin.LOCAL_WORLD_ALIGNED)


def _result(candidates: np.ndarray, target_p: np.ndarray, orientation, checker: PandaCollisionChecker, reference,
            duplicate_within: float, panda: PandaModel, seeds: int, iterations: int, started: float,
            collides: np.ndarray | None = None) -> IKResult:
    """Configurations within the tolerance -> IKResult: Coal drops those in collision (kept,
    distinct, as `blocked`; `collides`: its verdicts, when already known), the rest are
    deduplicated and ranked by distance from `reference`."""
    if collides is None:
        collides = checker.configurations_in_collision(candidates) if len(candidates) else np.zeros(0, dtype=bool)
    free = candidates[~collides]
    distances = np.linalg.norm(free - np.asarray(reference, dtype=np.float64).reshape(1, panda.dof), axis=1)
    order = np.argsort(distances, kind="stable")
    keep = order[distinct(free[order], duplicate_within)] if len(free) else np.zeros(0, dtype=np.int64)
    solutions = free[keep]
    position_errors, orientation_errors = pose_errors(solutions, target_p, orientation, panda) if len(solutions) \
        else (np.zeros(0), np.zeros(0))
    hit = candidates[collides]
    blocked = hit[distinct(hit, duplicate_within)] if len(hit) else np.zeros((0, panda.dof))
    return IKResult(solutions=solutions, position_errors=position_errors, orientation_errors=orientation_errors,
                    distances=distances[keep], seeds=seeds, iterations=iterations, converged=len(candidates),
                    in_collision=int(collides.sum()), time_s=time.perf_counter() - started, blocked=blocked)


def sweep_self_motion(blocked, position, orientation, *, checker: PandaCollisionChecker,
                      position_tolerance: float = 1e-3, orientation_tolerance: float = 1e-2,
                      origins: int = 16, steps: int = 60, step: float = 0.05, corrections: int = 2,
                      spread: float = 0.3, duplicate_within: float = DUPLICATE_WITHIN, reference=None,
                      panda: PandaModel | None = None) -> IKResult:
    """Free solutions of a blocked pose goal, found along the arm's self-motion.

    A 7-joint arm holding a 6-D pose keeps one degree of freedom: the configurations that
    reach the pose form curves (one per branch: elbow, wrist). Where every solution random
    seeds found collides, free ones often lie further along the same curve (the elbow swung
    clear of a board). From up to `origins` of the blocked solutions (`blocked`, (B, 7), in
    their order; one kept when its largest joint difference from every earlier one is at least
    `spread` rad), a walker each way: a step of `step` rad along the Jacobian's null space (its
    last right singular vector, its sign kept from step to step), then `corrections`
    Gauss-Newton steps back onto the pose (each at most `step` rad in any joint: near a
    singularity it would leap), `steps` times; a walker stops at a joint limit or once it loses
    the pose (10x the tolerance). Every configuration met within the tolerance goes to Coal in one
    call; of each walker's runs of free steps, the middle one is a solution (a run's ends only
    just clear the objects: a goal a motion can hardly reach with room), ranked like
    `solve_ik`'s. The IKResult's `seeds` counts the walkers, `iterations` the steps run,
    `converged` and `in_collision` the configurations met and those in collision, `blocked` the
    origins walked from. Measured on blocked goals among tilted boards (bench/panda_novel.py):
    16 origins x 2 ways x 60 steps took 15-80 ms."""
    started = time.perf_counter()
    panda = panda or panda_model()
    model, data = panda.model, panda.model.createData()
    frame = model.getFrameId(HAND_FRAME)
    target_p = np.asarray(position, dtype=np.float64).reshape(3)
    target_r = _rotation(orientation)
    blocked = np.asarray(blocked, dtype=np.float64).reshape(-1, panda.dof)
    starts = blocked[distinct(blocked, spread)][:origins] if len(blocked) else blocked
    q = np.concatenate([starts, starts])
    way = np.repeat([1.0, -1.0], len(starts))
    n = len(q)
    direction = np.zeros((n, panda.dof))
    alive = np.ones(n, dtype=bool)
    errors, jacobians = np.empty((n, 6)), np.empty((n, 6, panda.dof))
    lost = 10.0 * np.array([position_tolerance, orientation_tolerance])
    walk = np.full((steps, n, panda.dof), np.nan)                            # the configurations met, per step
    taken = 0
    _measure(model, data, frame, q, np.arange(n), target_p, target_r, errors, jacobians)
    for _ in range(steps):
        rows = np.flatnonzero(alive)
        if not len(rows):
            break
        null = np.linalg.svd(jacobians[rows])[2][:, -1]                       # (R, 7) unit, sign arbitrary
        reference_way = np.where((direction[rows] != 0).any(axis=1, keepdims=True), direction[rows],
                                 way[rows, None] * np.sign(null[:, :1] + 1e-12) * null)
        null *= np.where((null * reference_way).sum(axis=1, keepdims=True) < 0, -1.0, 1.0)
        direction[rows] = null
        q[rows] += step * null
        broken = np.zeros(len(rows), dtype=bool)
        for _ in range(corrections):
            _measure(model, data, frame, q, rows, target_p, target_r, errors, jacobians)
            J = jacobians[rows]
            y = np.linalg.solve(J @ J.transpose(0, 2, 1) + 1e-6 * np.eye(6), errors[rows][..., None])
            dq = (J.transpose(0, 2, 1) @ y)[..., 0]
            dq *= np.minimum(1.0, step / np.maximum(np.abs(dq).max(axis=1, keepdims=True), 1e-12))
            q[rows] += dq
            broken |= ~np.isfinite(q[rows]).all(axis=1)
            q[rows[broken]] = starts[rows[broken] % len(starts)]              # kept finite; the walker stops
        _measure(model, data, frame, q, rows, target_p, target_r, errors, jacobians)
        taken += 1
        outside = broken | ((q[rows] < panda.lower) | (q[rows] > panda.upper)).any(axis=1)
        position_error = np.linalg.norm(errors[rows, :3], axis=1)
        orientation_error = np.linalg.norm(errors[rows, 3:], axis=1)
        alive[rows[outside | (position_error > lost[0]) | (orientation_error > lost[1])]] = False
        within = ~outside & (position_error <= position_tolerance) & (orientation_error <= orientation_tolerance)
        walk[taken - 1, rows[within]] = q[rows[within]]
    met = np.isfinite(walk).all(axis=2)                                      # (steps, n)
    free = np.zeros_like(met)
    if met.any():
        free[met] = ~checker.configurations_in_collision(walk[met])
    middles = [walk[(a + b) // 2, w] for w in range(n) for a, b in _runs(free[:, w])]
    reference = READY if reference is None else reference
    result = _result(np.array(middles).reshape(-1, panda.dof), target_p, orientation, checker, reference,
                     duplicate_within, panda, seeds=n, iterations=taken, started=started,
                     collides=np.zeros(len(middles), dtype=bool))  # Coal found them free above
    return replace(result, converged=int(met.sum()), in_collision=int((met & ~free).sum()), blocked=starts)


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each run of True in a 1-D bool array."""
    edges = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))
