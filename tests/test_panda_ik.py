"""Batched damped-least-squares IK of the Panda hand (models/panda_ik.py, ARCHITECTURE.md §6): it
recovers poses of random valid configurations, finds nothing where nothing is (out of reach, or
every solution in a box), keeps to the joint limits, deduplicates, ranks, and repeats itself."""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from flowmp.models.panda import READY, panda_model
from flowmp.models.panda_collision import PandaCollisionChecker, WorldBox
from flowmp.models.panda_ik import IKResult, hand_pose, pose_errors, solve_ik
from flowmp.models.scenes import Box


@pytest.fixture(scope="module")
def checker() -> PandaCollisionChecker:
    return PandaCollisionChecker()


def free_configurations(checker: PandaCollisionChecker, count: int, seed: int) -> np.ndarray:
    panda = panda_model()
    q = np.random.default_rng(seed).uniform(panda.lower, panda.upper, size=(8 * count, panda.dof))
    return q[~checker.configurations_in_collision(q)][:count]


def pinocchio_hand(q) -> pin.SE3:
    """The hand frame's pose, straight from Pinocchio."""
    panda = panda_model()
    data = panda.model.createData()
    pin.framesForwardKinematics(panda.model, data, np.asarray(q, dtype=np.float64))
    return data.oMf[panda.model.getFrameId("panda_hand")].copy()


def ros_target(q) -> tuple[np.ndarray, np.ndarray]:
    """The hand pose at q as the service gets it: position and quaternion [x, y, z, w]."""
    placement = pinocchio_hand(q)
    quaternion = pin.Quaternion(placement.rotation)
    return placement.translation.copy(), np.array([quaternion.x, quaternion.y, quaternion.z, quaternion.w])


def errors_to(q, target: pin.SE3) -> tuple[float, float]:
    placement = pinocchio_hand(q)
    angle = np.linalg.norm(pin.log3(placement.rotation.T @ target.rotation))
    return float(np.linalg.norm(placement.translation - target.translation)), float(angle)


def test_ik_recovers_the_hand_pose_of_random_valid_configurations(checker):
    for k, q in enumerate(free_configurations(checker, 6, seed=11)):
        position, orientation = ros_target(q)
        result = solve_ik(position, orientation, rng=k, checker=checker)
        assert isinstance(result, IKResult) and result.found, f"configuration {k}: no solution"
        assert result.seeds == 64 and 1 <= result.iterations <= 100 and result.time_s > 0
        target = pinocchio_hand(q)
        for solution, p_err, r_err in zip(result.solutions, result.position_errors, result.orientation_errors):
            position_error, orientation_error = errors_to(solution, target)
            assert position_error <= 1e-3 and orientation_error <= 1e-2
            assert p_err == pytest.approx(position_error, abs=1e-9)
            assert r_err == pytest.approx(orientation_error, abs=1e-7)
        assert not checker.configurations_in_collision(result.solutions).any()


def test_hand_pose_and_pose_errors_speak_ros_order(checker):
    q = free_configurations(checker, 1, seed=3)[0]
    position, orientation = hand_pose(q)
    expected_position, expected_orientation = ros_target(q)
    assert np.allclose(position, expected_position) and np.allclose(orientation, expected_orientation)
    p_err, r_err = pose_errors(q[None], position + [0.0, 0.0, 0.01], orientation)
    assert p_err[0] == pytest.approx(0.01) and r_err[0] == pytest.approx(0.0, abs=1e-7)
    assert pose_errors(q[None], position, -orientation)[1][0] == pytest.approx(0.0, abs=1e-7)   # -q: same rotation
    scalar_first = np.roll(orientation, 1)                    # [w, x, y, z]: another rotation
    assert pose_errors(q[None], position, scalar_first)[1][0] > 0.1


def test_an_unreachable_target_gives_an_empty_result_not_an_error(checker):
    result = solve_ik([2.0, 0.0, 0.4], [1.0, 0.0, 0.0, 0.0], rng=0, checker=checker)
    assert not result.found and result.solutions.shape == (0, 7)
    assert result.position_errors.shape == result.orientation_errors.shape == result.distances.shape == (0,)
    assert result.converged == 0 and result.seeds == 64 and result.iterations == 100


def test_stalled_seeds_stop_early_and_the_solutions_stay(checker):
    # unreachable: every seed stalls, so the call ends long before max_iterations
    result = solve_ik([2.0, 0.0, 0.4], [1.0, 0.0, 0.0, 0.0], rng=0, checker=checker, stall_window=10)
    assert not result.found and result.converged == 0 and result.iterations < 60
    kept, total = 0, 0
    for k, q in enumerate(free_configurations(checker, 4, seed=13)):
        position, orientation = ros_target(q)
        full = solve_ik(position, orientation, rng=k, checker=checker)
        quick = solve_ik(position, orientation, rng=k, checker=checker, stall_window=10)
        assert quick.found and quick.converged <= full.converged
        target = pinocchio_hand(q)
        for solution in quick.solutions:
            position_error, orientation_error = errors_to(solution, target)
            assert position_error <= 1e-3 and orientation_error <= 1e-2
        kept, total = kept + len(quick.solutions), total + len(full.solutions)
    assert kept >= 0.8 * total
    with pytest.raises(ValueError):
        solve_ik([0.5, 0.0, 0.4], [1.0, 0.0, 0.0, 0.0], checker=checker, stall_window=0)
    with pytest.raises(ValueError):
        solve_ik([0.5, 0.0, 0.4], [1.0, 0.0, 0.0, 0.0], checker=checker, stall_window=5, stall_drop=1.0)


def test_a_target_inside_a_box_gives_no_solution(checker):
    q = free_configurations(checker, 1, seed=5)[0]
    position, orientation = ros_target(q)
    assert solve_ik(position, orientation, rng=1, checker=checker).found       # free, it is reachable
    box = Box(tuple(position), (0.2, 0.2, 0.2))                               # the hand would be inside it
    result = solve_ik(position, orientation, rng=1, obstacles=[box])
    assert result.converged > 0 and result.in_collision == result.converged
    assert not result.found and result.solutions.shape == (0, 7)
    # world objects and scene obstacles are the same to it
    same = solve_ik(position, orientation, rng=1, obstacles=[WorldBox(tuple(position), (0.2, 0.2, 0.2))])
    assert same.converged == result.converged and not same.found


def test_solutions_respect_the_joint_limits_and_are_distinct_and_ranked(checker):
    panda = panda_model()
    q = free_configurations(checker, 1, seed=8)[0]
    position, orientation = ros_target(q)
    outside = np.stack([panda.upper + 1.0, panda.lower - 1.0])                  # seeds beyond the limits
    reference = np.array(READY)
    result = solve_ik(position, orientation, seeds=outside, rng=2, checker=checker, reference=reference)
    assert result.found and result.seeds == 66
    assert np.all(result.solutions >= panda.lower) and np.all(result.solutions <= panda.upper)
    for i in range(len(result.solutions)):
        for j in range(i):
            assert np.abs(result.solutions[i] - result.solutions[j]).max() >= 0.05
    assert np.allclose(result.distances, np.linalg.norm(result.solutions - reference, axis=1))
    assert np.all(np.diff(result.distances) >= 0)


def test_a_seed_that_already_solves_ranks_first(checker):
    q = free_configurations(checker, 1, seed=9)[0]
    position, orientation = ros_target(q)
    result = solve_ik(position, orientation, seeds=[q], rng=3, checker=checker)   # reference: the seed
    assert result.found and np.array_equal(result.solutions[0], q) and result.distances[0] == 0.0


def test_ik_is_deterministic_for_a_seed(checker):
    q = free_configurations(checker, 1, seed=12)[0]
    position, orientation = ros_target(q)
    first = solve_ik(position, orientation, rng=4, checker=checker)
    again = solve_ik(position, orientation, rng=np.random.default_rng(4), checker=checker)
    assert first.found and np.array_equal(first.solutions, again.solutions)
    assert np.array_equal(first.position_errors, again.position_errors) and first.iterations == again.iterations


def test_cylinders_among_the_obstacles_are_checked_not_fatal():
    from flowmp.models.oriented import Cylinder
    from flowmp.models.panda_ik import solve_ik

    far = Cylinder((0.0, -0.8, 0.5), 0.05, 0.3, None)  # nowhere near the target
    position, orientation = np.array([0.45, 0.0, 0.4]), np.array([1.0, 0.0, 0.0, 0.0])
    result = solve_ik(position, orientation, obstacles=[far], rng=0)
    assert len(result.solutions) > 0


def test_a_goal_blocked_at_the_elbow_is_freed_along_the_self_motion():
    """A sphere where the elbow of a reaching posture q0 is: the solutions near q0 collide; the
    self-motion search from q0 alone swings the elbow clear, keeping the hand on the pose."""
    from flowmp.models.panda_collision import WorldSphere
    from flowmp.models.panda_ik import sweep_self_motion

    panda = panda_model()
    q0 = np.array([0.0, 0.3, 0.0, -1.8, 0.0, 2.1, 0.785])
    data = panda.model.createData()
    pin.forwardKinematics(panda.model, data, q0)
    elbow = data.oMi[4].translation.copy()
    position, orientation = ros_target(q0)
    world = PandaCollisionChecker([WorldSphere(tuple(elbow), 0.08)])
    assert world.configurations_in_collision(q0[None])[0]
    blocked = solve_ik(position, orientation, seeds=q0[None], random_seeds=0, checker=world)
    assert not blocked.found and len(blocked.blocked) == 1                  # IK from q0 stays at q0
    freed = sweep_self_motion(blocked.blocked, position, orientation, checker=world, reference=q0)
    assert freed.found and freed.in_collision > 0                           # it walked through the blocked part
    assert not world.configurations_in_collision(freed.solutions).any()
    assert np.all(freed.solutions >= panda.lower) and np.all(freed.solutions <= panda.upper)
    target = pinocchio_hand(q0)
    for q in freed.solutions:
        distance, angle = errors_to(q, target)
        assert distance <= 1e-3 and angle <= 1e-2
        pin.forwardKinematics(panda.model, data, q)
        assert np.linalg.norm(data.oMi[4].translation - elbow) > 0.08         # the elbow moved out of the sphere
    assert np.all(np.diff(freed.distances) >= 0)                             # ranked from the reference
    again = sweep_self_motion(blocked.blocked, position, orientation, checker=world, reference=q0)
    assert np.array_equal(again.solutions, freed.solutions)                  # no randomness in it
