"""Verification: torch signed distance vs Coal, the Coal collision checker (also shared by
threads), Ruckig limit checks, workspace and endpoint checks and the per-trajectory report.
Real Coal and Ruckig, no mocks."""
from __future__ import annotations

import sys
from concurrent.futures import ThreadPoolExecutor

import coal
import numpy as np
import pytest
import ruckig
import torch

from flowmp.models.collision import CollisionChecker, CollisionReport, coal_geometry
from flowmp.models.limits import LimitReport, _ruckig_duration, check_limits
from flowmp.models.robots import get_robot
from flowmp.models.scenes import Box, Sphere, load_scene, signed_distance
from flowmp.models.splines import QuinticFit, minimum_duration, via_point_operators
from flowmp.models.verify import (Rejection, VerificationReport, positions_within_limits, trajectory_reports,
                                  verify_endpoints)

ROBOT2 = get_robot("point_mass_2d")
ROBOT3 = get_robot("point_mass_3d")


def _robot(dim):
    return ROBOT2 if dim == 2 else ROBOT3


def _tf(p):
    tf = coal.Transform3s()
    tf.setTranslation(np.asarray(p, dtype=np.float64))
    return tf


def _coal_signed_distance(points: np.ndarray, obstacles, dim: int) -> np.ndarray:
    """min over obstacles of coal.distance between a point (zero-radius sphere) and each one."""
    point = coal.Sphere(0.0)
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    geoms = [coal_geometry(o, dim) for o in obstacles]
    tfs = [_tf(c) for _, c in geoms]
    out = np.full(len(points), np.inf)
    for i, p in enumerate(points):
        p3 = np.zeros(3)
        p3[:dim] = p
        tp = _tf(p3)
        for (g, _), tg in zip(geoms, tfs):
            res.clear()
            out[i] = min(out[i], coal.distance(point, tp, g, tg, req, res))
    return out


# ---------------------------------------------------------------------------------------
# 1. analytic signed distance vs Coal
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, count", [("dense2d", 2000), ("spheres3d", 2000), ("maze2d", 1000)])
def test_torch_signed_distance_matches_coal(name, count):
    scene = load_scene(name).with_extra()
    rng = np.random.default_rng(1)
    points = rng.uniform(-1.0, 1.0, size=(count, scene.dim))
    torch_d = signed_distance(torch.as_tensor(points, dtype=torch.float32), scene.tensors()).double().numpy()
    torch_d64 = signed_distance(torch.as_tensor(points), scene.tensors(dtype=torch.float64)).numpy()
    coal_d = _coal_signed_distance(points, scene.obstacles, scene.dim)
    outside = coal_d > 0
    assert outside.sum() > 0.5 * count and (~outside).sum() > 0.02 * count  # both cases sampled
    # outside: exact distances
    np.testing.assert_allclose(torch_d[outside], coal_d[outside], atol=1e-5)
    np.testing.assert_allclose(torch_d64[outside], coal_d[outside], atol=1e-9)
    # inside: same verdict; on this Coal build sphere/sphere and sphere/box penetration depth
    # is exact as well (2-D boxes get a z edge >= their other edges, see coal_geometry)
    assert np.all(torch_d64[~outside] <= 1e-12)
    np.testing.assert_allclose(torch_d64[~outside], coal_d[~outside], atol=1e-9)


# ---------------------------------------------------------------------------------------
# 2. points_in_collision vs the analytic verdict
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["dense2d", "spheres3d", "maze2d", "narrow_passage2d"])
def test_points_in_collision_matches_analytic_sign(name):
    scene = load_scene(name)
    robot = _robot(scene.dim)
    checker = CollisionChecker(robot, scene.obstacles)
    rng = np.random.default_rng(2)
    points = rng.uniform(-1.0, 1.0, size=(4000, scene.dim))
    clearance = signed_distance(torch.as_tensor(points), scene.tensors(dtype=torch.float64)).numpy() - robot.collision_radius
    keep = np.abs(clearance) > 1e-4
    hit = checker.points_in_collision(points[keep])
    expected = clearance[keep] < 0
    assert expected.sum() > 50
    np.testing.assert_array_equal(hit, expected)
    # boundary: the robot's radius counts
    np.testing.assert_allclose(checker.clearance(points), clearance, atol=1e-12)


def test_points_in_collision_near_boundary():
    checker = CollisionChecker(ROBOT2, [Sphere((0.0, 0.0), 0.2), Box((0.5, 0.0), (0.2, 0.4))])
    r = ROBOT2.collision_radius
    eps = 1e-6
    points = np.array([[0.2 + r - eps, 0.0], [0.2 + r + eps, 0.0],          # sphere, +x
                       [0.4 - r + eps, 0.1], [0.4 - r - eps, 0.1],          # box, -x face
                       [0.6 + r * np.sqrt(0.5) - eps, 0.2 + r * np.sqrt(0.5) - eps],  # box corner
                       [0.6 + r * np.sqrt(0.5) + eps, 0.2 + r * np.sqrt(0.5) + eps]])
    np.testing.assert_array_equal(checker.points_in_collision(points), [True, False, True, False, True, False])


# ---------------------------------------------------------------------------------------
# 3. check(): dense path checking
# ---------------------------------------------------------------------------------------

def _line(a, b, length):
    s = np.linspace(0.0, 1.0, length)[:, None]
    return np.asarray(a, float) + s * (np.asarray(b, float) - np.asarray(a, float))


def test_check_line_through_obstacle_and_free_line():
    checker = CollisionChecker(ROBOT2, [Sphere((0.0, 0.0), 0.2)])
    through = _line((-0.5, 0.0), (0.5, 0.0), 11)      # waypoints every 0.1; x = -0.2 is waypoint 3
    free = _line((-0.5, 0.5), (0.5, 0.5), 11)
    report = checker.check(np.stack([through, free]))
    assert isinstance(report, CollisionReport)
    np.testing.assert_array_equal(report.collision_free, [False, True])
    # the robot's sphere first touches at x = -0.21, inside segment 2 (x from -0.3 to -0.2)
    np.testing.assert_array_equal(report.first_collision, [2, -1])
    np.testing.assert_allclose(report.min_clearance, [-0.21, 0.29], atol=1e-12)


def test_check_first_collision_at_waypoint_counts_to_incoming_segment():
    checker = CollisionChecker(ROBOT2, [Sphere((0.0, 0.0), 0.2)])
    # segment 1 (x -0.3 -> -0.2095) gets 19 sub-steps; the last one before waypoint 2 is at
    # x = -0.2143 (free), so waypoint 2 itself is the first colliding point
    q = np.array([[-0.5, 0.0], [-0.3, 0.0], [-0.2095, 0.0], [-0.2095, 0.5]])
    assert checker.points_in_collision(q).tolist() == [False, False, True, False]
    assert checker.check(q[None]).first_collision[0] == 1
    # waypoint 0 in collision: segment 0
    assert checker.check(np.array([[[-0.1, 0.0], [-0.1, 0.5]]])).first_collision[0] == 0


def test_check_substeps_catch_corner_between_far_waypoints():
    checker = CollisionChecker(ROBOT2, [Box((0.0, 0.0), (0.2, 0.2))])
    # the line x + y = -0.19 cuts the corner (-0.1, -0.1) of the box by 0.01 / sqrt(2)
    a, b = np.array([-0.6, 0.41]), np.array([0.41, -0.6])
    assert not checker.points_in_collision(np.stack([a, b])).any()
    report = checker.check(np.stack([a, b])[None])
    assert not report.collision_free[0] and report.first_collision[0] == 0
    # the same segment shifted away by 2 * radius is free, and its clearance is the corner's
    shift = 0.03 * np.sqrt(0.5)
    report = checker.check((np.stack([a, b]) - shift)[None])
    assert report.collision_free[0]
    expected = (0.03 - 0.01 / np.sqrt(2)) - ROBOT2.collision_radius
    assert abs(report.min_clearance[0] - expected) < 2 * ROBOT2.check_step ** 2  # sampled near the corner


def test_dense_points_respect_check_step():
    checker = CollisionChecker(ROBOT2, [Sphere((0.0, 0.0), 0.2)])
    rng = np.random.default_rng(3)
    q = np.cumsum(rng.normal(0, 0.05, size=(5, 20, 2)), axis=1)
    q[:, 3] = q[:, 2]  # a zero-length segment
    points, traj, seg = checker.dense_points(q)
    for i in range(5):
        p = points[traj == i]
        assert np.all(np.linalg.norm(np.diff(p, axis=0), axis=1) <= ROBOT2.check_step + 1e-12)
        np.testing.assert_array_equal(p[0], q[i, 0])
        np.testing.assert_array_equal(p[-1], q[i, -1])
        # every waypoint is among the checked points
        assert all(np.any(np.all(p == w, axis=1)) for w in q[i])
        assert np.all(np.diff(seg[traj == i]) >= 0)


@pytest.mark.parametrize("name,length", [("dense2d", 32), ("spheres3d", 32), ("maze2d", 32), ("dense2d", 256),
                                         ("maze2d", 200)])
def test_check_matches_brute_force(name, length):
    """The prefilters change nothing: same verdict, first segment and min clearance as
    Coal on every dense point (L > 64 also takes the coarse-to-fine waypoint clearance)."""
    scene = load_scene(name)
    robot = _robot(scene.dim)
    checker = CollisionChecker(robot, scene.obstacles)
    rng = np.random.default_rng(4)
    n = 16
    s = np.linspace(0, 1, length)[None, :, None]
    a = rng.uniform(-0.9, 0.9, (n, 1, scene.dim))
    b = rng.uniform(-0.9, 0.9, (n, 1, scene.dim))
    q = a + s * (b - a) + rng.normal(0, 0.15, (n, 1, scene.dim)) * np.sin(np.pi * s)
    q[:4] = q[:4] * 0.2 + 0.8 * q[:4].mean(axis=1, keepdims=True)  # some short paths
    report = checker.check(q)
    points, traj, seg = checker.dense_points(q)
    hit = checker.points_in_collision(points)
    clear = checker.clearance(points)
    for i in range(n):
        mine = traj == i
        hits = np.flatnonzero(hit & mine)
        assert report.collision_free[i] == (len(hits) == 0)
        assert report.first_collision[i] == (seg[hits[0]] if len(hits) else -1)
        assert report.min_clearance[i] == pytest.approx(clear[mine].min(), abs=1e-12)
    assert 0 < report.collision_free.sum() < n


def test_check_empty_scene_and_3d():
    empty = CollisionChecker(ROBOT2, [])
    rep = empty.check(_line((-1, -1), (1, 1), 8)[None])
    assert rep.collision_free[0] and rep.min_clearance[0] == np.inf and rep.first_collision[0] == -1
    checker = CollisionChecker(ROBOT3, [Sphere((0.0, 0.0, 0.0), 0.3)])
    q = np.stack([_line((-0.5, 0, 0), (0.5, 0, 0), 6), _line((-0.5, 0.5, 0.5), (0.5, 0.5, 0.5), 6)])
    rep = checker.check(q)
    np.testing.assert_array_equal(rep.collision_free, [False, True])
    assert rep.first_collision[0] == 0  # x from -0.5 to -0.3 reaches -0.31


def test_check_non_finite_path_is_not_free():
    checker = CollisionChecker(ROBOT2, [Sphere((0.0, 0.0), 0.2)])
    q = np.stack([_line((-0.5, 0.5), (0.5, 0.5), 8)] * 2)
    q[1, 4] = np.nan
    rep = checker.check(q)
    np.testing.assert_array_equal(rep.collision_free, [True, False])
    assert rep.first_collision[1] == 3


def _short_paths(rng, n, length, dim, reach=0.3, wiggle=0.05):
    """Bent lines of at most `reach` per axis: in maze2d some are free, most not."""
    s = np.linspace(0, 1, length)[None, :, None]
    a = rng.uniform(-0.9, 0.9, (n, 1, dim))
    b = a + rng.uniform(-reach, reach, (n, 1, dim))
    return a + s * (b - a) + rng.normal(0, wiggle, (n, 1, dim)) * np.sin(np.pi * s)


def test_one_checker_shared_by_threads_matches_serial_checks():
    """One checker, eight threads: every check / points_in_collision equals its serial
    answer, because each call moves its own CollisionScratch. A 1 us switch interval makes
    the threads interleave inside the Coal loops (a shared moving object would be moved by
    one thread between another's setTranslation and its collide)."""
    scene = load_scene("maze2d")
    checker = CollisionChecker(ROBOT2, scene.obstacles)
    rng = np.random.default_rng(6)
    batches = [_short_paths(rng, 12, 48, 2) for _ in range(8)]
    serial = [checker.check(q) for q in batches]
    serial_hits = [checker.points_in_collision(q.reshape(-1, 2)) for q in batches]
    # the comparison can fail: both verdicts occur, in different batches at different points
    assert all(0 < r.collision_free.sum() < 12 for r in serial)
    assert all(0 < h.sum() < h.size for h in serial_hits)
    assert len({r.first_collision.tobytes() for r in serial}) == len(serial)

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        with ThreadPoolExecutor(max_workers=8) as pool:
            jobs = [(k, pool.submit(checker.check, batches[k]), pool.submit(checker.points_in_collision,
                                                                            batches[k].reshape(-1, 2)))
                    for _ in range(4) for k in range(len(batches))]
            results = [(k, report.result(), hits.result()) for k, report, hits in jobs]
    finally:
        sys.setswitchinterval(interval)
    assert len(results) == 4 * len(batches)
    for k, report, hits in results:
        np.testing.assert_array_equal(report.collision_free, serial[k].collision_free)
        np.testing.assert_array_equal(report.first_collision, serial[k].first_collision)
        np.testing.assert_array_equal(report.min_clearance, serial[k].min_clearance)
        np.testing.assert_array_equal(hits, serial_hits[k])


# ---------------------------------------------------------------------------------------
# 4. Ruckig limit checks
# ---------------------------------------------------------------------------------------

V, A, J = ROBOT2.max_velocity, ROBOT2.max_acceleration, ROBOT2.max_jerk


def _timed_splines(n=25, length=64, v=V, a=A, j=J, speedup=1.0, seed=5):
    """Rest-to-rest quintic splines start -> 3 via points -> goal, timed with
    minimum_duration (dense grid 1024, margin 1.01), sampled at `length` waypoints."""
    rng = np.random.default_rng(seed)
    start, goal = np.array([-0.8, -0.6]), np.array([0.7, 0.8])
    vias = rng.uniform(-0.8, 0.8, size=(n, 3, 2))
    nodes = np.concatenate([np.broadcast_to(start, (n, 1, 2)), vias, np.broadcast_to(goal, (n, 1, 2))], axis=1)
    ops = via_point_operators(3, 64)
    channels = [torch.as_tensor(np.einsum("lk,nkd->nld", op, nodes)) for op in ops]
    fit = QuinticFit.build(64, 32)
    control = fit.fit(*channels)
    d1, d2, d3 = fit.evaluate(control, 1024, (1, 2, 3))
    lim = [torch.as_tensor(x, dtype=torch.float64) for x in (v, a, j)]
    duration = minimum_duration(d1, d2, d3, *lim, margin=1.01) / speedup
    s0, s1, s2 = fit.evaluate(control, length, (0, 1, 2))
    tt = duration[:, None, None]
    q, qd, qdd = s0.numpy(), (s1 / tt).numpy(), (s2 / tt ** 2).numpy()
    return q, qd, qdd, (duration / (length - 1)).numpy(), start, goal


def test_ruckig_accepts_timed_spline_and_rejects_sped_up():
    q, qd, qdd, dt, start, goal = _timed_splines()
    report = check_limits(q, qd, qdd, dt, V, A, J)
    assert isinstance(report, LimitReport)
    assert report.within_limits.all(), report.failing_segment
    assert np.all(report.failing_segment == -1)
    assert np.all(report.limit_ratio <= 1.0) and np.all(report.limit_ratio > 0.5)
    assert verify_endpoints(q, start, goal).all()

    q, qd, qdd, dt, _, _ = _timed_splines(speedup=1.2)
    report = check_limits(q, qd, qdd, dt, V, A, J)
    assert not report.within_limits.any()
    assert np.all(report.failing_segment >= 0) and np.all(report.failing_segment < q.shape[1] - 1)
    assert np.all(report.limit_ratio > 1.0)


def test_ruckig_catches_jerk_between_waypoints():
    """Only the jerk limit binds: every waypoint state is within v / a, Ruckig rejects."""
    big = np.full(2, 100.0)
    q, qd, qdd, dt, _, _ = _timed_splines(n=8, v=big, a=big, j=J)
    assert check_limits(q, qd, qdd, dt, big, big, J).within_limits.all()
    q, qd, qdd, dt, _, _ = _timed_splines(n=8, v=big, a=big, j=J, speedup=1.2)
    assert np.all(np.abs(qd) <= big) and np.all(np.abs(qdd) <= big)
    report = check_limits(q, qd, qdd, dt, big, big, J)
    assert not report.within_limits.any() and np.all(report.failing_segment >= 0)
    assert np.all(report.limit_ratio > 1.0) and np.all(np.isfinite(report.limit_ratio))


def test_segments_for_limits_ruckig_to_the_candidates():
    """Trajectories outside `segments_for` keep only the waypoint-state verdict: a jerk-only
    violation passes there unseen and is caught where Ruckig runs."""
    big = np.full(2, 100.0)
    q, qd, qdd, dt, _, _ = _timed_splines(n=4, v=big, a=big, j=J, speedup=1.2)
    mask = np.array([True, False, True, False])
    report = check_limits(q, qd, qdd, dt, big, big, J, segments_for=mask)
    np.testing.assert_array_equal(report.within_limits, ~mask)
    assert np.all(report.limit_ratio > 1.0)  # the vectorised ratio still sees the mean jerk


def test_waypoint_state_out_of_limits():
    q, qd, qdd, dt, _, _ = _timed_splines(n=3)
    qd = qd.copy(); qdd = qdd.copy()
    qd[0, 10, 1] = 1.5           # velocity over the limit at waypoint 10 -> segment 9
    qdd[1, 0, 0] = -2.5          # acceleration at waypoint 0 -> segment 0
    qd[2, 20, 0] = np.nan        # non-finite: fails, no exception
    report = check_limits(q, qd, qdd, dt, V, A, J)
    np.testing.assert_array_equal(report.within_limits, [False, False, False])
    np.testing.assert_array_equal(report.failing_segment, [9, 0, 19])
    assert report.limit_ratio[0] == pytest.approx(1.5) and report.limit_ratio[1] >= 1.25
    assert report.limit_ratio[2] == np.inf
    # a non-finite position fails its waypoint too (position bounds are the workspace check)
    q, qd, qdd, dt, _, _ = _timed_splines(n=2)
    q[0, 30, 0] = np.inf
    rep = check_limits(q, qd, qdd, dt, V, A, J)
    np.testing.assert_array_equal(rep.failing_segment, [29, -1])
    np.testing.assert_array_equal(rep.within_limits, [False, True])


def test_ruckig_adapter_handles_exceptions_and_errors():
    otg, inp, traj = ruckig.Ruckig(2), ruckig.InputParameter(2), ruckig.Trajectory(2)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [1.0, 1.0], [2.0, 2.0], [10.0, 10.0]
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [0.1, 0.0], [0.0, 0.0], [0.0, 0.0]
    inp.minimum_duration = 2.0
    assert _ruckig_duration(otg, inp, traj) == pytest.approx(2.0)
    inp.minimum_duration = 0.0
    inp.target_velocity = [1.5, 0.0]   # raises RuckigError on this build
    assert _ruckig_duration(otg, inp, traj) is None
    inp.target_velocity = [0.0, 0.0]
    inp.current_position = [float("nan"), 0.0]
    assert _ruckig_duration(otg, inp, traj) is None


def test_rest_segments_and_per_trajectory_dt():
    q = np.zeros((2, 5, 2)); q[1] = 0.3
    zeros = np.zeros_like(q)
    rep = check_limits(q, zeros, zeros, np.array([0.01, 0.2]), V, A, J)
    assert rep.within_limits.all() and np.all(rep.limit_ratio == 0.0)
    # a jump no motion can make in dt
    q[1, 3] = 0.9
    rep = check_limits(q, zeros, zeros, 0.05, V, A, J)
    np.testing.assert_array_equal(rep.failing_segment, [-1, 2])
    assert rep.limit_ratio[1] > 1
    with pytest.raises(ValueError):
        check_limits(q, zeros, zeros, np.array([0.1, 0.0]), V, A, J)


# ---------------------------------------------------------------------------------------
# 5. endpoints, workspace, the per-trajectory report
# ---------------------------------------------------------------------------------------

def test_verify_endpoints():
    start, goal = np.array([-0.5, 0.2]), np.array([0.6, -0.1])
    q = np.stack([_line(start, goal, 16)] * 4)
    q[1, 0, 0] += 5e-7
    q[2, -1, 1] -= 2e-6
    q[3, 0, 1] += 1e-3
    np.testing.assert_array_equal(verify_endpoints(q, start, goal), [True, True, False, False])
    np.testing.assert_array_equal(verify_endpoints(q, start, goal, tol=1e-2), [True] * 4)
    starts = np.broadcast_to(start, (4, 2)).copy(); starts[3, 1] += 1e-3
    np.testing.assert_array_equal(verify_endpoints(q, starts, goal), [True, True, False, True])


def test_positions_within_limits_and_trajectory_reports():
    q = np.stack([_line((-0.9, 0.0), (0.9, 0.0), 8)] * 6)
    q[1, 3, 1] = 1.0 + 1e-6
    q[5, 2, 0] = -1.5
    workspace = positions_within_limits(ROBOT2, q)
    np.testing.assert_array_equal(workspace, [True, False, True, True, True, False])
    collision = CollisionReport(np.array([True, True, False, True, True, False]),
                                np.array([0.1, 0.1, -0.02, 0.1, 0.1, -0.3]), np.array([-1, -1, 4, -1, -1, 1]))
    limits = LimitReport(np.array([True, True, True, False, True, False]), np.array([0.9, 0.9, 0.9, 1.3, 0.9, 2.0]),
                         np.array([-1, -1, -1, 6, -1, 0]))
    endpoints = np.array([True, True, True, True, False, False])
    reports = trajectory_reports(collision, limits, workspace, endpoints)
    assert all(isinstance(r, VerificationReport) for r in reports) and len(reports) == 6
    assert [r.rejected_by for r in reports] == [
        (), (Rejection.WORKSPACE,), (Rejection.COLLISION,), (Rejection.LIMITS,), (Rejection.ENDPOINTS,),
        (Rejection.COLLISION, Rejection.LIMITS, Rejection.WORKSPACE, Rejection.ENDPOINTS)]  # the fixed order
    assert [r.valid for r in reports] == [True, False, False, False, False, False]
    assert [r.value for r in reports[5].rejected_by] == ["collision", "limits", "workspace", "endpoints"]
    assert reports[2].first_collision == 4 and reports[0].first_collision is None
    assert reports[3].failing_segment == 6 and reports[3].limit_ratio == pytest.approx(1.3)
    assert reports[0].failing_segment is None
    # within_limits (the wire's) is the dynamic limits and the position bounds together
    assert [r.within_limits for r in reports] == [True, False, True, False, True, False]
    assert isinstance(reports[0].min_clearance, float) and isinstance(reports[0].collision_free, bool)
    with pytest.raises(ValueError):
        trajectory_reports(collision, limits, workspace[:5], endpoints)


def test_end_to_end_in_dense2d():
    scene = load_scene("dense2d")
    checker = CollisionChecker(ROBOT2, scene.obstacles)
    q, qd, qdd, dt, start, goal = _timed_splines(n=10)
    limits = check_limits(q, qd, qdd, dt, V, A, J)
    workspace, ends = positions_within_limits(ROBOT2, q), verify_endpoints(q, start, goal)
    reports = trajectory_reports(checker.check(q), limits, workspace, ends)
    free = trajectory_reports(CollisionChecker(ROBOT2, ()).check(q), limits, workspace, ends)
    assert len(reports) == len(free) == 10
    # timed within the limits, exact ends: only the obstacles and the workspace reject
    assert {r.rejected_by for r in reports} == {(Rejection.COLLISION,), (Rejection.COLLISION, Rejection.WORKSPACE)}
    assert [r.rejected_by for r in free] == [(Rejection.WORKSPACE,) if not ok else () for ok in workspace]
    assert 0 < sum(r.valid for r in free) < 10
    for r in reports + free:
        assert r.valid == (r.collision_free and r.within_limits and r.endpoints_ok)


@pytest.mark.parametrize("length", [64, 256])
def test_certified_trajectories_pass_ruckig_on_every_segment(length):
    """The certificate the timing issues (finish.Timed.certified) is held to Ruckig: every
    certified trajectory passes the full per-segment check; a too-short requested duration
    is not certified and Ruckig still catches it when given the certificate."""
    from flowmp.models.finish import time_trajectories
    from flowmp.models.resolve import DynamicLimits
    from tests.test_splines import _via_point_controls
    fit, control = _via_point_controls(n=25, seed=length)
    limits = DynamicLimits(np.asarray(V), np.asarray(A), np.asarray(J))
    timed = time_trajectories(fit, control, length, limits, None)
    assert timed.certified.all()
    args = [t.numpy() for t in (timed.q, timed.qd, timed.qdd)] + [(timed.duration / (length - 1)).numpy()]
    full = check_limits(*args, V, A, J)
    assert full.within_limits.all(), full.failing_segment

    fast = time_trajectories(fit, control, length, limits, float(timed.duration.min()) * 0.8)
    assert not fast.certified.any()
    args = [t.numpy() for t in (fast.q, fast.qd, fast.qdd)] + [(fast.duration / (length - 1)).numpy()]
    assert not check_limits(*args, V, A, J, certified=fast.certified).within_limits.any()


def test_certified_skips_ruckig_but_not_bad_waypoint_states():
    big = np.full(2, 100.0)
    q, qd, qdd, dt, _, _ = _timed_splines(n=4, v=big, a=big, j=J, speedup=1.2)   # jerk-only violation
    claimed = np.array([True, True, False, False])
    report = check_limits(q, qd, qdd, dt, big, big, J, certified=claimed)
    np.testing.assert_array_equal(report.within_limits, claimed)  # skipped where claimed, caught elsewhere
    q, qd, qdd, dt, _, _ = _timed_splines(n=2, speedup=1.2)                         # waypoint states out
    assert not check_limits(q, qd, qdd, dt, V, A, J, certified=np.ones(2, bool)).within_limits.any()
