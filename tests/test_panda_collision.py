"""Exact collision checking of Panda trajectories (models/panda_collision.py): self-collision on the
SRDF pairs, world objects through a broadphase manager, sub-steps from a sound motion bound,
and world objects held to Coal's own distance (ARCHITECTURE.md §6)."""
from __future__ import annotations

import os
import threading

import coal
import numpy as np
import pinocchio as pin
import pytest

from flowmp.models.panda import READY, geometry_vertices, panda_model
from flowmp.models.panda_collision import (PandaCollisionChecker, WorldBox, WorldCylinder, WorldSphere,
                                           joint_reach, world_objects)
from flowmp.models.panda_travel import segment_travel
from flowmp.models.scenes import Box, Sphere

# Found by sampling within the limits: the hand comes down onto the base.
HAND_ON_BASE = (0.794, -0.812, -2.66, -3.022, 1.815, 3.424, 0.618)
# What joint 7 carries: link 7, the hand and the open fingers.
ON_JOINT_7 = {"panda_link7_0", "panda_hand_0"} | {f"panda_{side}finger_{k}" for side in ("left", "right") for k in range(4)}


def sweep(amplitude: float) -> np.ndarray:
    """Two waypoints, the ready posture with joint 1 at -amplitude and +amplitude: the hand
    swings across the plane y = 0."""
    a, b = np.array(READY), np.array(READY)
    a[0], b[0] = -amplitude, amplitude
    return np.stack([a, b])[None]


def world_geometry(q):
    """The arm's solid geometry and placements at q, straight from Pinocchio."""
    panda = panda_model()
    model, geometry = panda.model, panda.solid_model
    data, gdata = model.createData(), geometry.createData()
    pin.updateGeometryPlacements(model, data, geometry, gdata, np.asarray(q, dtype=np.float64))
    return geometry, gdata


def test_ready_is_collision_free_without_objects():
    checker = PandaCollisionChecker()
    assert not checker.configurations_in_collision(READY)[0]
    assert checker.colliding_pair(READY) is None
    report = checker.check(np.array(READY)[None, None])
    assert report.collision_free.tolist() == [True] and report.first_collision.tolist() == [-1]
    assert np.isnan(report.first_at[0]) and report.pairs == (None,)


def test_a_box_through_the_forearm_collides():
    panda = panda_model()
    data = panda.model.createData()
    pin.forwardKinematics(panda.model, data, np.array(READY))
    pin.updateFramePlacements(panda.model, data)
    forearm = data.oMf[panda.model.getFrameId("panda_link5")].act(np.array([0.0, 0.0, -0.15]))
    rod = WorldBox(tuple(forearm), (0.02, 0.4, 0.02))          # a thin rod across the forearm
    checker = PandaCollisionChecker([rod])
    assert checker.colliding_pair(READY) == ("panda_link5_0", "world_0_box")
    report = checker.check(np.stack([np.array(READY)] * 3)[None])
    assert report.collision_free.tolist() == [False] and report.first_at[0] == 0.0
    assert report.first_collision[0] == 0 and report.pairs[0] == ("panda_link5_0", "world_0_box")
    moved = PandaCollisionChecker([WorldBox(tuple(forearm + [0, 0, 0.3]), (0.02, 0.4, 0.02))])
    assert moved.colliding_pair(READY) is None


def test_sub_steps_catch_a_thin_box_swept_between_two_free_waypoints():
    wall = WorldBox((0.307, 0.0, 0.56), (0.08, 0.004, 0.08))   # 4 mm thick, where the hand is at ready
    checker = PandaCollisionChecker([wall])
    q = sweep(0.6)
    assert not checker.configurations_in_collision(q[0]).any(), "both waypoints are free"
    assert checker.configurations_in_collision(READY)[0]
    report = checker.check(q)
    assert report.collision_free.tolist() == [False]
    assert report.first_collision[0] == 0 and 0 < report.first_at[0] < 0.5
    assert report.pairs[0][1] == "world_0_box" and report.pairs[0][0] in ON_JOINT_7
    assert report.checked[0] > 2
    waypoints_only = PandaCollisionChecker([wall], check_step=10.0)
    assert waypoints_only.check(q).collision_free.tolist() == [True]


def test_first_collision_follows_the_path_and_marks_waypoints_like_models_collision():
    wall = WorldBox((0.307, 0.0, 0.56), (0.08, 0.004, 0.08))
    free, ready = sweep(0.6)[0, 0], np.array(READY)          # ready: the hand in the wall
    q = np.stack([np.stack([free, free, ready, free]), np.stack([ready, free, free, free]), np.stack([free] * 4)])
    report = PandaCollisionChecker([wall]).check(q)
    assert report.collision_free.tolist() == [False, False, True]
    assert 1.0 < report.first_at[0] < 2.0 and report.first_at[1] == 0.0 and np.isnan(report.first_at[2])
    assert report.first_collision.tolist() == [1, 0, -1]
    assert report.checked[1] == 1 and report.checked[2] == 4   # zero-length segments: one check each
    # Checked at the waypoints only, waypoint 2 is the first hit: it counts to segment 1, the
    # segment that ends there.
    coarse = PandaCollisionChecker([wall], check_step=10.0).check(q[:1])
    assert coarse.first_at.tolist() == [2.0] and coarse.first_collision.tolist() == [1]


def test_the_hand_on_the_base_is_a_self_collision():
    panda = panda_model()
    q = np.array(HAND_ON_BASE)
    assert np.all((panda.lower <= q) & (q <= panda.upper))
    assert ("panda_link0_0", "panda_hand_0") in panda.self_collisions(q)   # Pinocchio, every pair
    checker = PandaCollisionChecker([WorldSphere((2.0, 2.0, 2.0), 0.1)])
    pair = checker.colliding_pair(q)
    assert pair is not None and pair[0] == "panda_link0_0" and pair[1] in ON_JOINT_7
    report = checker.check(np.stack([np.array(READY), q])[None])
    assert report.collision_free.tolist() == [False] and report.pairs[0][0] == "panda_link0_0"


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _coal_distance(shape, rotation: np.ndarray, center: np.ndarray, q) -> float:
    """Smallest Coal distance from the object (built here, independently) to any arm geometry."""
    geometry, gdata = world_geometry(q)
    tf = coal.Transform3s(rotation, center)
    best = np.inf
    for k, obj in enumerate(geometry.geometryObjects):
        arm = coal.Transform3s(gdata.oMg[k].rotation, gdata.oMg[k].translation)
        best = min(best, coal.distance(obj.geometry, arm, shape, tf, coal.DistanceRequest(), coal.DistanceResult()))
    return best


@pytest.mark.parametrize("kind", ["box", "cylinder"])
def test_oriented_objects_agree_with_coal_distance_near_the_hand(kind):
    geometry, gdata = world_geometry(READY)
    hand = geometry.getGeometryId("panda_hand_0")
    placement = gdata.oMg[hand]
    vertices = geometry_vertices(geometry.geometryObjects[hand].geometry) @ placement.rotation.T + placement.translation
    middle = vertices.mean(axis=0)
    if kind == "box":   # a thin plate, turned 45 degrees about z
        angle = np.pi / 4
        obj = lambda c: WorldBox(tuple(c), (0.12, 0.008, 0.03), (0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)))
        shape, rotation = coal.Box(0.12, 0.008, 0.03), _rotation_z(angle)
        unturned = lambda c: WorldBox(tuple(c), (0.12, 0.008, 0.03))
    else:               # a thin rod along its local z, laid along the world's y by 90 degrees about x
        angle = np.pi / 2
        obj = lambda c: WorldCylinder(tuple(c), 0.006, 0.12, (np.sin(angle / 2), 0.0, 0.0, np.cos(angle / 2)))
        shape, rotation = coal.Cylinder(0.006, 0.12), _rotation_x(angle)
        unturned = lambda c: WorldCylinder(tuple(c), 0.006, 0.12)
    signs, disagreements_unturned = [], 0
    for v in vertices[::9]:
        outward = (v - middle) / np.linalg.norm(v - middle)
        for offset in (-0.004, 0.006, 0.015, 0.03):
            center = v + offset * outward
            distance = _coal_distance(shape, rotation, center, READY)
            if abs(distance) < 1e-3:
                continue                      # too close to call either way
            hit = PandaCollisionChecker([obj(center)]).configurations_in_collision(READY)[0]
            assert hit == (distance < 0), (kind, center, distance)
            signs.append(distance < 0)
            disagreements_unturned += PandaCollisionChecker([unturned(center)]).configurations_in_collision(READY)[0] != hit
    assert any(signs) and not all(signs), "both colliding and free placements were sampled"
    assert disagreements_unturned > 0, "the orientation changes verdicts, so it was applied"


@pytest.mark.parametrize("spread", [0.05, 0.4])
def test_no_point_moves_more_than_check_step_between_sub_steps(spread):
    """Every vertex of the geometry Coal checks, followed at 8 looks between two checks, on short
    segments (a planner's 64 waypoints: the speed bound decides) and long ones (the joint
    reach decides)."""
    panda = panda_model()
    checker = PandaCollisionChecker(check_step=0.01)
    model, geometry = panda.model, panda.solid_model
    data, gdata = model.createData(), geometry.createData()
    local = [geometry_vertices(o.geometry) for o in geometry.geometryObjects]

    def points(q):
        pin.updateGeometryPlacements(model, data, geometry, gdata, q)
        return np.concatenate([v @ gdata.oMg[k].rotation.T + gdata.oMg[k].translation for k, v in enumerate(local)])

    rng = np.random.default_rng(0)
    worst, sharper = 0.0, []
    for _ in range(12):
        a = rng.uniform(panda.lower, panda.upper)
        b = np.clip(a + rng.uniform(-spread, spread, size=7), panda.lower, panda.upper)
        segment = np.stack([a, b])[None]
        # far from every object (the clearance proves it), only the sharper bound sets the sub-steps
        steps = int(checker.substeps(segment, clearance=np.full((1, 2), np.inf))[0, 0])
        reach_steps = np.ceil(float(np.abs(b - a) @ checker.reach) / checker.check_step)
        assert int(checker.substeps(segment)[0, 0]) == int(checker.substeps(segment, clearance=np.zeros((1, 2)))[0, 0]) == reach_steps
        sharper.append(steps / reach_steps)
        fine = np.linspace(0.0, 1.0, 8 * steps + 1)           # 8 looks between two checks
        p = np.stack([points(a + t * (b - a)) for t in fine])
        for s in range(steps):
            window = p[8 * s: 8 * s + 9]
            worst = max(worst, float(np.linalg.norm(window - window[0], axis=-1).max()))
    assert worst <= checker.check_step
    assert worst > (0.6 if spread < 0.1 else 0.3) * checker.check_step, "the bound is not absurdly loose"
    if spread < 0.1:
        assert np.mean(sharper) < 0.7, "on short segments the ends' speeds give a sharper bound"
    reach = joint_reach(panda)
    assert reach.shape == (7,) and np.all(reach > 0) and np.all(np.diff(reach) <= 1e-12)


def test_the_speed_bound_holds_every_vertex_and_is_nan_where_a_waypoint_is():
    panda = panda_model()
    travel = segment_travel()
    kin = travel.kinematics
    joint, local = kin.sphere_joint.numpy(), kin.sphere_local.numpy()
    # every vertex of the convex geometry lies in a grown sphere of its own joint
    for obj in panda.solid_model.geometryObjects:
        v = geometry_vertices(obj.geometry) @ obj.placement.rotation.T + obj.placement.translation
        mine = joint == obj.parentJoint
        gap = np.linalg.norm(v[:, None] - local[mine][None], axis=-1) - travel.radii[mine][None]
        assert gap.min(axis=1).max() <= 1e-12, obj.name
    assert np.all(travel.radii >= kin.radii.numpy())
    q = np.stack([np.array(READY)] * 4)[None].copy()
    q[0, 1:, 0] += 0.05
    q[0, 3, 2] = np.nan
    bound = travel.bound(q)[0]
    assert bound[0] > 0 and bound[1] == 0 and np.isnan(bound[2])   # joint 1 turning; standing still; nan
    checker = PandaCollisionChecker()
    assert int(checker.substeps(q)[0, 2]) == 1
    # a clearance that calls the non-finite end far from everything does not thin it either
    assert int(checker.substeps(q, clearance=np.full((1, 4), np.inf))[0, 2]) == 1


def test_non_finite_configurations_are_reported_in_collision():
    q = np.stack([np.array(READY)] * 3)[None].copy()
    q[0, 1, 2] = np.nan
    report = PandaCollisionChecker().check(q)
    assert report.collision_free.tolist() == [False] and report.pairs == (None,)
    assert report.first_collision[0] == 0


def test_scene_obstacles_map_to_world_objects_and_bad_input_is_refused():
    objects = world_objects([Sphere((0.5, 0.0, 0.5), 0.1), Box((0.0, 0.5, 0.2), (0.1, 0.2, 0.3))])
    assert objects == (WorldSphere((0.5, 0.0, 0.5), 0.1), WorldBox((0.0, 0.5, 0.2), (0.1, 0.2, 0.3)))
    with pytest.raises(ValueError):
        world_objects([Sphere((0.5, 0.0), 0.1)])
    with pytest.raises(ValueError):
        PandaCollisionChecker([WorldBox((0, 0, 0), (1, 1, 1), (0.0, 0.0, 0.0, 0.0))])
    with pytest.raises(ValueError):
        PandaCollisionChecker().check(np.zeros((1, 2, 3)))


def test_one_checker_is_shared_by_threads():
    rng = np.random.default_rng(1)
    panda = panda_model()
    checker = PandaCollisionChecker([WorldSphere((0.4, 0.0, 0.4), 0.15), WorldBox((0.0, 0.4, 0.3), (0.2, 0.2, 0.6))])
    start = rng.uniform(panda.lower, panda.upper, size=(6, 7))
    q = start[:, None] + np.linspace(0, 1, 8)[None, :, None] * rng.uniform(-0.3, 0.3, size=(6, 1, 7))
    expected = checker.check(q)
    results = [None] * 3

    def run(i):
        results[i] = checker.check(q)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in results:
        np.testing.assert_array_equal(r.first_collision, expected.first_collision)
        assert r.pairs == expected.pairs


@pytest.mark.parametrize("threads", [1, 2])
def test_check_agrees_with_every_pair_checked_at_every_dense_configuration(monkeypatch, threads):
    """The broadphase and the batched call miss nothing, on one Coal thread or two: the reference
    is Pinocchio's plain loop over every collision pair, narrow phase each, at every dense configuration."""
    from flowmp.models import panda_collision

    monkeypatch.setattr(panda_collision, "coal_threads", lambda configurations: threads)
    panda = panda_model()
    rng = np.random.default_rng(2)
    objects = [WorldSphere(tuple(rng.uniform([-0.6, -0.6, 0.1], [0.6, 0.6, 0.9])), 0.08) for _ in range(3)]
    objects += [WorldBox(tuple(rng.uniform([-0.6, -0.6, 0.1], [0.6, 0.6, 0.9])), (0.1, 0.3, 0.05),
                         (0.0, 0.0, np.sin(0.4), np.cos(0.4))) for _ in range(3)]
    objects += [WorldCylinder(tuple(rng.uniform([-0.6, -0.6, 0.1], [0.6, 0.6, 0.9])), 0.04, 0.4) for _ in range(2)]
    checker = PandaCollisionChecker(objects)
    start = rng.uniform(panda.lower, panda.upper, size=(8, 7))
    goal = np.clip(start + rng.uniform(-0.5, 0.5, size=(8, 7)), panda.lower, panda.upper)
    q = start[:, None] + np.linspace(0, 1, 5)[None, :, None] * (goal - start)[:, None]
    report = checker.check(q)
    configs, traj, where = checker.dense_configurations(q)
    geometry = checker._geometry
    data, gdata = panda.model.createData(), geometry.createData()
    expected = np.full(len(q), np.nan)
    for c, t, w in zip(configs, traj, where):
        if np.isnan(expected[t]) and pin.computeCollisions(panda.model, data, geometry, gdata, c, False):
            expected[t] = w
    np.testing.assert_array_equal(report.first_at, expected)
    assert 0 < np.isnan(expected).sum() < len(q), "some trajectories collide, some do not"
    np.testing.assert_array_equal(checker.configurations_in_collision(configs),
                                  [pin.computeCollisions(panda.model, data, geometry, gdata, c, True) for c in configs])


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # Python 3.12+: a fork with OpenMP's threads alive
def test_a_forked_child_checks_a_batch_after_the_parent_checked_one_in_parallel(monkeypatch):
    """OpenMP's threads do not survive a fork: a child's batched check runs on one thread
    (panda_collision.coal_threads), where a parallel one would wait for them forever."""
    import signal
    import time

    from flowmp.models import panda_collision

    monkeypatch.setattr(panda_collision, "_CORES", 2)  # a parallel check in the parent, whatever the machine
    monkeypatch.setattr(panda_collision, "_setting", [None])
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert panda_collision.coal_threads(panda_collision.PARALLEL_FROM) == 2
    checker = PandaCollisionChecker(())
    batch = np.tile(np.asarray(READY), (panda_collision.PARALLEL_FROM, 1))
    assert not checker.configurations_in_collision(batch).any()
    pid = os.fork()
    if pid == 0:  # the child never returns into pytest: it exits, or the alarm's default action ends it
        code = 3
        try:
            signal.signal(signal.SIGALRM, signal.SIG_DFL)
            signal.alarm(20)
            ok = (panda_collision.coal_threads(panda_collision.PARALLEL_FROM) == 1
                  and not checker.configurations_in_collision(batch).any())
            code = 0 if ok else 3
        finally:
            os._exit(code)
    waited_until = time.monotonic() + 30
    while (reaped := os.waitpid(pid, os.WNOHANG))[0] == 0 and time.monotonic() < waited_until:
        time.sleep(0.05)
    if reaped[0] == 0:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        pytest.fail("the forked child's batched check did not finish")
    assert os.waitstatus_to_exitcode(reaped[1]) == 0


def test_a_parallel_check_leaves_torchs_threads_as_they_were(monkeypatch):
    """Pinocchio sets OpenMP's thread count for its calling thread; torch reads the same count."""
    import torch

    from flowmp.models import panda_collision

    monkeypatch.setattr(panda_collision, "_setting", [3])
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        checker = PandaCollisionChecker(())
        batch = np.tile(np.asarray(READY), (panda_collision.PARALLEL_FROM, 1))
        checker.configurations_in_collision(batch)
        checker.check(batch.reshape(16, -1, 7))
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_a_setting_or_omp_num_threads_sets_coals_threads(monkeypatch):
    from flowmp.models import panda_collision

    monkeypatch.setattr(panda_collision, "_setting", [None])  # whatever a served test set before
    monkeypatch.setattr(panda_collision, "_CORES", 8)
    big = panda_collision.PARALLEL_FROM
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert panda_collision.coal_threads(big) == panda_collision.MAX_COAL_THREADS
    assert panda_collision.coal_threads(big - 1) == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert panda_collision.coal_threads(big) == 3
    try:
        panda_collision.set_coal_threads(2)
        assert panda_collision.coal_threads(big) == 2
    finally:
        panda_collision.set_coal_threads(None)
    with pytest.raises(ValueError):
        panda_collision.set_coal_threads(0)
