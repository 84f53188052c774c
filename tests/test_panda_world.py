"""The Panda's world for the planner's stages (models.panda_world, models.worlds; ARCHITECTURE.md
§5, §6): the covering spheres' clearance and its joint gradient against autograd, the checker's
report against the exact one, OMPL's state validity against Coal, the polish moving an arm off
an obstacle, the point robots keeping their own world, and pose goals resolved and answered."""
from __future__ import annotations

from dataclasses import replace

import time

import numpy as np
import pytest
import torch

from flowmp.models.baselines.ompl_rrt import StateChecker
from flowmp.models.collision import CollisionChecker
from flowmp.models.distance_grid import ClearanceField
from flowmp.models.fallback import FallbackSettings, path_channels
from flowmp.models.field.checkpoint import load_checkpoint
from flowmp.models.finish import fit_for_horizon
from flowmp.models.panda_collision import SPHERE_SLACK, PandaCollisionChecker, world_objects
from flowmp.models.panda_kinematics import panda_kinematics, sphere_centers, sphere_jacobian
from flowmp.models.panda_world import POLISH_CAP, PandaChecker, PandaClearance, PandaStateChecker
from flowmp.models.card import read_card
from flowmp.models.registry import shipped_checkpoint_dir
from flowmp.models.planner import IK_GOALS, _shares, plan, plan_resolved
from flowmp.models.polish import PolishConfig, polish
from flowmp.models.requests import GoalPose, GuidanceWeights, PlanRequest, PlanStatus
from flowmp.models.resolve import PlanInputError, resolve_request
from flowmp.models.robots import get_robot
from flowmp.models.sampler import sample_flow
from flowmp.models.smooth import SmoothConfig
from flowmp.models.scenes import Box, ObstacleTensors, Sphere, signed_distance
from flowmp.models.worlds import collision_checker, guidance_field, polish_field, state_checker

from .conftest import write_tiny_checkpoint, write_tiny_panda_checkpoint

PANDA = get_robot("panda")
READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
OBSTACLES = (Box((0.5, -0.3, 0.35), (0.2, 0.1, 0.5)), Sphere((0.35, 0.25, 0.5), 0.08),
             Box((-0.4, 0.4, 0.5), (0.15, 0.15, 0.3), (0.0, 0.0, 0.3826834, 0.9238795)))

ROUNDED_BOXES = (Box((0.5, -0.3, 0.35), (0.2, 0.1, 0.5)), Sphere((0.35, 0.25, 0.5), 0.08),
                 Box((-0.4, 0.4, 0.5), (0.15, 0.15, 0.3)), Sphere((0.0, -0.5, 0.8), 0.1))


def random_configurations(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(PANDA.lower, PANDA.upper, size=(n, 7))


def test_sphere_jacobian_is_autograds():
    q = torch.as_tensor(random_configurations(6), dtype=torch.float64)
    chosen = torch.tensor([0, 5, 20, 40, 60, 74])
    center, jacobian = sphere_jacobian(q, chosen)
    torch.testing.assert_close(center, sphere_centers(q)[torch.arange(6), chosen])
    for b in range(6):
        reference = torch.autograd.functional.jacobian(lambda x: sphere_centers(x[None])[0, chosen[b]], q[b])
        torch.testing.assert_close(jacobian[b], reference, atol=1e-10, rtol=0)


@pytest.mark.parametrize("rounded", [False, True], ids=["with an oriented box", "rounded boxes"])
def test_clearance_and_its_gradient_are_the_nearest_spheres(rounded):
    obstacles = ROUNDED_BOXES if rounded else OBSTACLES
    field = PandaClearance(obstacles, dtype=torch.float64)
    q = torch.as_tensor(random_configurations(40, seed=1).reshape(4, 10, 7), dtype=torch.float64)
    clearance, gradient = field.distance_with_gradient(q)
    assert clearance.shape == (4, 10) and gradient.shape == (4, 10, 7)
    tensors = ObstacleTensors.from_obstacles(obstacles, 3, dtype=torch.float64)
    kin = panda_kinematics()
    arm = kin.sphere_joint != 0          # the base's spheres never move: left to Coal

    def direct(x):
        return (signed_distance(sphere_centers(x.reshape(-1, 7))[:, arm], tensors) - kin.radii[arm]).amin(dim=-1)

    torch.testing.assert_close(clearance.reshape(-1), direct(q))
    torch.testing.assert_close(field.distance(q), clearance)
    flat = q.reshape(-1, 7).clone().requires_grad_(True)
    direct(flat).sum().backward()
    torch.testing.assert_close(gradient.reshape(-1, 7), flat.grad, atol=1e-9, rtol=1e-6)
    assert PandaClearance(()).count == 0 and field.count == len(obstacles)


@pytest.mark.parametrize("obstacles", [OBSTACLES, ROUNDED_BOXES], ids=["with an oriented box", "rounded boxes"])
def test_capped_clearance_is_exact_below_the_cap_and_the_cap_beyond(obstacles):
    """The culled clearance (a joint's spheres skipped when their bounding ball is beyond the cap
    or the best so far) against every arm sphere measured, on configurations near and far."""
    cap = 0.1
    field = PandaClearance(obstacles, dtype=torch.float64, cap=cap)
    q = torch.as_tensor(random_configurations(300, seed=3), dtype=torch.float64)
    kin = panda_kinematics()
    arm = kin.sphere_joint != 0
    tensors = ObstacleTensors.from_obstacles(obstacles, 3, dtype=torch.float64)
    direct = (signed_distance(sphere_centers(q)[:, arm], tensors) - kin.radii[arm]).amin(dim=-1)
    clearance, gradient = field.distance_with_gradient(q)
    below = direct < cap
    assert 30 < int(below.sum()) < 270      # both sides of the cap are exercised
    torch.testing.assert_close(clearance, direct.clamp(max=cap))
    assert torch.all(gradient[~below] == 0) and torch.all(gradient[below].norm(dim=-1) > 0)
    _, exact_gradient = PandaClearance(obstacles, dtype=torch.float64).distance_with_gradient(q)
    torch.testing.assert_close(gradient[below], exact_gradient[below])


def test_checker_reports_coal_and_the_spheres_clearance():
    checker = PandaChecker(PANDA, OBSTACLES)
    exact = PandaCollisionChecker(world_objects(OBSTACLES))
    q = np.stack([np.linspace(READY, goal, 24) for goal in random_configurations(5, seed=2)])
    report, reference = checker.check(q), exact.check(q)
    np.testing.assert_array_equal(report.collision_free, reference.collision_free)
    np.testing.assert_array_equal(report.first_collision, reference.first_collision)
    spheres = PandaClearance(OBSTACLES, dtype=torch.float64).distance(torch.as_tensor(q)).numpy().min(axis=1)
    np.testing.assert_allclose(report.min_clearance, spheres)
    points = random_configurations(30, seed=3)
    np.testing.assert_array_equal(checker.points_in_collision(points), exact.configurations_in_collision(points))
    assert np.all(np.isinf(PandaChecker(PANDA, ()).check(q).min_clearance))


def test_the_checker_thins_sub_steps_only_where_the_spheres_prove_a_segment_clear(monkeypatch):
    """Its premise first: the spheres' clearance, less SPHERE_SLACK, is below Coal's own distance
    from the meshes' hulls. Then: a segment whose ends' clearances cannot cover how far the arm
    moves keeps the joint reach's sub-steps, one far from every object gets fewer."""
    import pinocchio as pin

    exact = PandaCollisionChecker(world_objects(OBSTACLES))
    model, geometry = exact.panda.model, exact._geometry
    data, gdata = model.createData(), geometry.createData()
    spheres = PandaClearance(OBSTACLES, dtype=torch.float64)
    world = [k for k, p in enumerate(geometry.collisionPairs) if geometry.geometryObjects[p.second].name.startswith("world_")]
    # near contact, where the bound matters: the free configurations the spheres put closest, of
    # those with a positive clearance (below it the inequality holds whatever Coal says)
    candidates = random_configurations(2000, seed=5)
    clear = spheres.distance(torch.as_tensor(candidates)).numpy()
    near = candidates[np.argsort(np.where(clear > 0, clear, np.inf))][:60]
    gaps = []
    for q in near[~exact.configurations_in_collision(near)][:30]:
        pin.computeDistances(model, data, geometry, gdata, q)
        coal_distance = min(gdata.distanceResults[k].min_distance for k in world)
        gaps.append(coal_distance - (float(spheres.distance(torch.as_tensor(q))) - SPHERE_SLACK))
    assert len(gaps) == 30 and min(gaps) >= 0.0
    checker = PandaChecker(PANDA, OBSTACLES)
    starts = random_configurations(400, seed=6)
    clear = checker.clearance(starts)
    far, near = starts[np.argmax(clear)], starts[np.argmin(np.where(clear > 0, clear, np.inf))]
    segments = np.stack([np.linspace(far, far + 0.1, 6), np.linspace(near, near + 0.1, 6)])
    clearance = checker.clearance(segments)
    reach_steps, thinned = exact.substeps(segments), exact.substeps(segments, clearance)
    free = clearance[:, :-1] + clearance[:, 1:] - 2 * SPHERE_SLACK > exact._travel.bound(segments)
    assert free[0].all() and not free[1].any(), "the test's segments are far and near as meant"
    assert (thinned[0] < reach_steps[0]).all()
    # the checker measures that clearance itself and hands it to Coal's check; a non-finite
    # waypoint has none
    handed = []
    real_check = PandaCollisionChecker.check

    def spy(self, q, clearance=None):
        handed.append(clearance)
        return real_check(self, q, clearance)

    monkeypatch.setattr(PandaCollisionChecker, "check", spy)
    checker.check(segments)
    np.testing.assert_array_equal(handed[0], clearance)
    broken = segments.copy()
    broken[1, 2, 3] = np.nan
    assert checker.clearance(broken)[1, 2] == -np.inf and np.isfinite(checker.clearance(broken)[0]).all()
    np.testing.assert_array_equal(thinned[1], reach_steps[1])


def test_state_checker_is_coal_within_the_limits():
    validity = PandaStateChecker(PANDA, OBSTACLES)
    exact = PandaCollisionChecker(world_objects(OBSTACLES))
    points = random_configurations(40, seed=4)
    assert [validity.valid_point(p) for p in points] == list(~exact.configurations_in_collision(points))
    outside = READY.copy()
    outside[3] = PANDA.upper[3] + 0.01
    assert validity.valid_point(READY) and not validity.valid_point(outside)
    assert not validity.valid_point(np.full(7, np.nan))
    # OMPL's call on its own states gives the same verdicts
    from ompl import base as ob

    space = ob.RealVectorStateSpace(7)
    bounds = ob.RealVectorBounds(7)
    for i in range(7):
        bounds.setLow(i, float(PANDA.lower[i]))
        bounds.setHigh(i, float(PANDA.upper[i]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    state = si.allocState()
    verdicts = []
    for p in [*points, outside, np.full(7, np.nan)]:
        for i in range(7):
            state[i] = float(p[i])
        verdicts.append(validity(state))
    assert verdicts == [validity.valid_point(p) for p in points] + [False, False]
    assert any(verdicts) and not all(verdicts)


def test_worlds_keep_the_point_robots_own():
    robot = get_robot("point_mass_2d")
    obstacles = (Sphere((0.0, 0.0), 0.2),)
    assert type(collision_checker(robot, obstacles)) is CollisionChecker
    assert type(polish_field(robot, obstacles, ())) is ClearanceField
    assert type(guidance_field(robot, obstacles)) is ObstacleTensors
    assert type(state_checker(robot, obstacles, 0.005)) is StateChecker
    assert type(collision_checker(PANDA, OBSTACLES)) is PandaChecker
    assert type(polish_field(PANDA, OBSTACLES[:1], OBSTACLES[1:])) is PandaClearance
    assert polish_field(PANDA, OBSTACLES[:1], OBSTACLES[1:]).count == 3
    assert type(guidance_field(PANDA, OBSTACLES)) is PandaClearance
    assert type(state_checker(PANDA, OBSTACLES, 0.005)) is PandaStateChecker


def test_polish_moves_the_arm_off_an_obstacle():
    """A straight joint-space motion whose hand sweeps through a sphere: the polish, reading the
    spheres' clearance over configurations, pulls it clear; the ends stay exact."""
    goal = np.array([1.2, -0.3, 0.0, -2.0, 0.0, 1.8, 0.785])
    wall = (Sphere((0.25, 0.25, 0.55), 0.07),)
    field = PandaClearance(wall)
    fit = fit_for_horizon(64)
    line = path_channels([np.stack([READY, goal])], 64)  # rest to rest along the line
    control = fit.fit(line.q, line.qd, line.qdd).float()
    before = field.distance(torch.einsum("lc,ncd->nld", fit.basis(128, 0, control), control)).min()
    lower, upper = (torch.as_tensor(v, dtype=torch.float32) for v in (PANDA.lower, PANDA.upper))
    polished = polish(control, fit, field, 0.0, lower, upper, PolishConfig(iterations=60))
    after = field.distance(torch.einsum("lc,ncd->nld", fit.basis(128, 0, polished), polished)).min()
    assert before < 0 and after > before + 0.02
    torch.testing.assert_close(polished[:, :3], control[:, :3], rtol=0, atol=0)
    torch.testing.assert_close(polished[:, -3:], control[:, -3:], rtol=0, atol=0)


def test_the_arms_learning_rate_clears_in_fewer_steps_and_the_planner_uses_it(models):
    """The same sweep through a sphere: 15 steps at the arm's learning rate clear more than 30 at
    the point robots' (Adam moves a control point by about the rate per step, here radians)."""
    from flowmp.models.planner import ARM_POLISH_LEARNING_RATE, finish_inputs

    goal = np.array([1.2, -0.3, 0.0, -2.0, 0.0, 1.8, 0.785])
    wall = (Sphere((0.25, 0.25, 0.55), 0.07),)
    field = PandaClearance(wall)
    fit = fit_for_horizon(64)
    line = path_channels([np.stack([READY, goal])], 64)
    control = fit.fit(line.q, line.qd, line.qdd).float()
    lower, upper = (torch.as_tensor(v, dtype=torch.float32) for v in (PANDA.lower, PANDA.upper))

    def clearance(iterations: int, rate: float) -> float:
        polished = polish(control, fit, field, 0.0, lower, upper,
                          PolishConfig(iterations=iterations, learning_rate=rate, early_stop=False))
        return float(field.distance(torch.einsum("lc,ncd->nld", fit.basis(128, 0, polished), polished)).min())

    assert ARM_POLISH_LEARNING_RATE > PolishConfig(iterations=1).learning_rate
    # measured: +2.5 cm after 15 steps at 0.08 rad, still -4.7 cm inside after 30 at 0.01
    assert clearance(15, ARM_POLISH_LEARNING_RATE) > 0.0 > clearance(30, PolishConfig(iterations=1).learning_rate)
    model = models[1]
    request = resolve_request(PlanRequest(robot="panda", start=tuple(READY), goal=tuple(goal), obstacles=wall), model)
    inputs = finish_inputs(request, collision_checker(PANDA, wall))
    assert inputs.polish.learning_rate == ARM_POLISH_LEARNING_RATE
    # the fallback's RRT paths keep their own, smaller step (models.fallback)
    assert FallbackSettings.for_robot(PANDA).polish_learning_rate < ARM_POLISH_LEARNING_RATE
    point = resolve_request(PlanRequest(robot="point_mass_2d", start=(-0.5, -0.5), goal=(0.5, 0.5)), models[0])
    assert finish_inputs(point, collision_checker(point.robot, ())).polish.learning_rate == 0.01   # metres: its own


def test_shares_split_the_batch_between_the_goals():
    assert _shares(25, 3) == [9, 8, 8] and _shares(2, 3) == [1, 1] and _shares(7, 1) == [7]


def test_the_clearance_cap_is_above_every_margin_its_readers_use():
    # beyond the cap every clearance reads as the cap: a reader whose margin reached it would
    # see an obstacle's pull vanish before its hinge does
    margins = [PolishConfig(iterations=1).margin, SmoothConfig().keep, SmoothConfig().room, GuidanceWeights(collision=0.0).margin,
               *FallbackSettings.for_robot(PANDA).polish_margins,
               *(read_card(p).recommended.guidance.margin for p in sorted(shipped_checkpoint_dir().glob("panda-*.json")))]
    assert len(margins) >= 7 and max(margins) < POLISH_CAP
    # a card's guidance margin beyond it widens the guidance's cap with it
    assert guidance_field(PANDA, OBSTACLES, margin=0.05).cap == 0.1 and guidance_field(PANDA, OBSTACLES).cap == POLISH_CAP


def test_a_pose_goal_samples_and_finishes_its_goals_in_one_batch(models):
    # the batch is shared between the best IK solutions: one sampler call with a goal per row,
    # and every returned trajectory ends at one of them (the one its row was given)
    calls = []

    def counting(model, start, goal, batch, *args, **kwargs):
        calls.append((np.asarray(goal).copy(), batch))
        return sample_flow(model, start, goal, batch, *args, **kwargs)

    request = resolve_request(PlanRequest(robot="panda", start=tuple(READY), goal_pose=GoalPose(
        (0.45, 0.0, 0.45), (1.0, 0.0, 0.0, 0.0), 0.005, 0.02), obstacles=OBSTACLES, seed=3, num_trajectories=10,
        fallback="never", return_mode="all"), models[1])
    result = plan_resolved(request, sampler=counting)
    assert len(calls) == 1
    goal, batch = calls[0]
    assert batch == 10 and goal.shape == (10, 7)
    goals = np.unique(goal, axis=0)
    assert 2 <= len(goals) <= IK_GOALS and result.num_sampled == 10
    ends = np.array([t.q[-1] for t in result.trajectories])
    assert np.abs(ends[:, None] - goals[None]).max(axis=2).min(axis=1).max() < 1e-6


def test_a_pose_goal_whose_deadline_passes_after_sampling_answers_timed_out_with_its_stages(models):
    # the batch is one stage for all its goals: past the deadline inside the finish there is no
    # earlier share to answer with, and the answer reports the IK and the sampling it spent
    def late(model, start, goal, batch, *args, deadline=None, **kwargs):
        sampled = sample_flow(model, start, goal, batch, *args, deadline=deadline, **kwargs)
        while not deadline.expired():
            time.sleep(0.01)
        return sampled

    request = resolve_request(PlanRequest(robot="panda", start=tuple(READY), goal_pose=GoalPose(
        (0.45, 0.0, 0.45), (1.0, 0.0, 0.0, 0.0), 0.005, 0.02), obstacles=OBSTACLES, seed=3, num_trajectories=10,
        fallback="never", timeout_s=2.0), models[1])
    result = plan_resolved(request, sampler=late)
    assert result.status is PlanStatus.TIMED_OUT and result.trajectories == ()
    assert result.timing_ms.ik > 0 and result.timing_ms.sampling > 0 and result.timing_ms.polish == 0


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    directory = tmp_path_factory.mktemp("panda_world")
    return load_checkpoint(write_tiny_checkpoint(directory)), load_checkpoint(write_tiny_panda_checkpoint(directory))


POSE = GoalPose((0.4, 0.1, 0.5), (1.0, 0.0, 0.0, 0.0))


@pytest.mark.parametrize("robot, change, field", [
    ("point_mass_2d", {"goal": None, "goal_pose": POSE}, "goal_pose"),
    ("panda", {"goal_pose": POSE}, "goal_pose"),
    ("panda", {"goal": None}, "goal"),
    ("panda", {"goal": None, "goal_pose": GoalPose((0.4, 0.1), (1.0, 0.0, 0.0, 0.0))}, "goal_pose.position"),
    ("panda", {"goal": None, "goal_pose": GoalPose((0.4, 0.1, 0.5), (1.0, 0.0, 0.0, 0.5))}, "goal_pose.orientation"),
    ("panda", {"goal": None, "goal_pose": GoalPose((0.4, 0.1, 0.5), (1.0, 0.0, 0.0, 0.0), 0.0)},
     "goal_pose.tolerance.position"),
])
def test_pose_goals_are_resolved_for_the_panda_only(models, robot, change, field):
    point, panda = models
    model, start, goal = (point, (0.0, 0.0), (0.5, 0.5)) if robot != "panda" else (panda, tuple(READY), tuple(READY))
    with pytest.raises(PlanInputError) as info:
        resolve_request(PlanRequest(**{"robot": robot, "start": start, "goal": goal, **change}), model)
    assert info.value.field == field


def test_an_unreachable_pose_answers_no_ik_solution(models):
    result = plan(models[1], PlanRequest(robot="panda", start=tuple(READY), goal_pose=GoalPose(
        (1.5, 0.0, 0.5), (1.0, 0.0, 0.0, 0.0)), obstacles=OBSTACLES, seed=0))
    assert result.status is PlanStatus.NO_IK_SOLUTION and result.trajectories == () and result.num_sampled == 0
    assert result.timing_ms.ik > 0 and result.timing_ms.sampling == 0


def test_a_self_motion_search_that_frees_the_goal_ends_the_ik(models, monkeypatch):
    # the first call's solutions all collide; the search from them finds a free one: its solutions
    # are the goals, and no retry of random seeds runs
    from flowmp.models import panda_ik
    from flowmp.models.planner import IK_SEEDS, ik_goals
    from flowmp.models.worlds import collision_checker

    asked, searched, real = [], [], panda_ik.solve_ik
    monkeypatch.setattr(panda_ik, "solve_ik", lambda *a, **k: asked.append(k["random_seeds"]) or
                        (lambda r: replace(r, solutions=r.solutions[:0], blocked=r.solutions[::-1]))(real(*a, **k)))
    freed = np.array([READY, READY], dtype=float)
    freed[1, 0] += 0.4

    def search(blocked, *a, **k):
        searched.append(np.array(blocked))
        return panda_ik.IKResult(freed, np.zeros(2), np.zeros(2), np.zeros(2), 2, 1, 2, 0, 0.0, blocked=blocked[:1])

    monkeypatch.setattr(panda_ik, "sweep_self_motion", search)
    position, orientation = panda_ik.hand_pose(np.array(READY))
    request = PlanRequest(robot="panda", start=tuple(READY), seed=0, goal_pose=GoalPose(tuple(position), tuple(orientation)))
    resolved = resolve_request(request, models[1])
    goals = ik_goals(resolved, collision_checker(resolved.robot, resolved.obstacles))
    assert asked == [IK_SEEDS] and len(searched) == 1 and len(searched[0]) > 0
    assert np.array_equal(goals, freed)
    # the search starts from the blocked solutions nearest the start (IK's came farthest first)
    distance = np.linalg.norm(searched[0] - np.array(READY), axis=1)
    assert len(searched[0]) >= 3 and np.all(np.diff(distance) >= 0)


def test_a_later_self_motion_search_starts_only_where_none_walked(models, monkeypatch):
    # the first search walks from one of two blocked solutions; the retry's blocked solutions near
    # that one are left out of the second search, the unwalked one and a new one are not
    from flowmp.models import panda_ik
    from flowmp.models.planner import ik_goals
    from flowmp.models.worlds import collision_checker

    a = np.array(READY, dtype=float)
    b, c, near_a = a.copy(), a.copy(), a.copy()
    b[0] += 1.0
    c[2] += 1.5
    near_a[1] += 0.1
    calls = iter([np.stack([a, b]), np.stack([near_a, b, c])])
    empty = np.zeros((0, 7))

    def blocked_only(*args, **kwargs):
        blocked = next(calls, np.stack([near_a, b, c]))
        return panda_ik.IKResult(empty, np.zeros(0), np.zeros(0), np.zeros(0), 64, 10, len(blocked), len(blocked), 0.0,
                                 blocked=blocked)

    searched = []

    def search(blocked, *args, **kwargs):  # walks from the first origin only the first time, all later
        searched.append(np.array(blocked))
        walked = blocked[:1] if len(searched) == 1 else blocked
        return panda_ik.IKResult(empty, np.zeros(0), np.zeros(0), np.zeros(0), 2, 60, 0, 0, 0.0, blocked=walked)

    monkeypatch.setattr(panda_ik, "solve_ik", blocked_only)
    monkeypatch.setattr(panda_ik, "sweep_self_motion", search)
    position, orientation = panda_ik.hand_pose(a)
    request = PlanRequest(robot="panda", start=tuple(READY), seed=0, goal_pose=GoalPose(tuple(position), tuple(orientation)))
    resolved = resolve_request(request, models[1])
    assert len(ik_goals(resolved, collision_checker(resolved.robot, resolved.obstacles))) == 0
    assert len(searched) == 2                                   # then everything blocked has been walked from
    np.testing.assert_array_equal(searched[0], np.stack([a, b]))   # nearest the start first
    np.testing.assert_array_equal(searched[1], np.stack([b, c]))   # near_a is within reach of a's walk


def test_a_blocked_pose_gets_more_ik_seeds_while_the_deadline_allows_and_an_unreachable_one_does_not(models, monkeypatch):
    # seeds that reach the pose but all collide: IK_LAST_SEEDS more before NO_IK_SOLUTION, when the
    # deadline leaves IK_LAST_NEEDS_S; a pose out of reach (no seed converges) does not pay for them
    from flowmp.models import panda_ik
    from flowmp.models.planner import IK_LAST_NEEDS_S, IK_LAST_SEEDS, IK_RETRY_SEEDS, IK_SEEDS, IK_STALL_WINDOW

    asked, stalls, real = [], [], panda_ik.solve_ik

    def recorded(*a, **k):
        asked.append(k["random_seeds"])
        stalls.append(k.get("stall_window"))
        return real(*a, **k)

    monkeypatch.setattr(panda_ik, "solve_ik", recorded)
    swept, real_sweep = [], panda_ik.sweep_self_motion
    monkeypatch.setattr(panda_ik, "sweep_self_motion", lambda blocked, *a, **k: swept.append(len(blocked)) or
                        real_sweep(blocked, *a, **k))
    turned = np.array(READY, dtype=float)
    turned[0] += 1.5
    position, orientation = panda_ik.hand_pose(turned)
    blocked = PlanRequest(robot="panda", start=tuple(READY), seed=0, goal_pose=GoalPose(tuple(position), tuple(orientation)),
                          obstacles=(Box(tuple(position), (0.2, 0.2, 0.2)),))
    result = plan(models[1], blocked)
    chunks = [IK_RETRY_SEEDS] * (IK_LAST_SEEDS // IK_RETRY_SEEDS)
    assert result.status is PlanStatus.NO_IK_SOLUTION and asked == [IK_SEEDS, IK_RETRY_SEEDS, *chunks]
    # only the first call drops stalled seeds: the retries run every seed, as a blocked goal needs
    assert IK_STALL_WINDOW is not None and stalls == [IK_STALL_WINDOW] + [None] * (len(asked) - 1)
    # each call's blocked solutions not yet swept start a self-motion search (none frees a hand in a box)
    assert 1 <= len(swept) <= len(asked) and all(n > 0 for n in swept)
    asked.clear()
    swept.clear()
    short = replace(blocked, timeout_s=IK_LAST_NEEDS_S / 2)
    assert plan(models[1], short).status is PlanStatus.NO_IK_SOLUTION and asked == [IK_SEEDS, IK_RETRY_SEEDS]
    asked.clear()
    swept.clear()
    away = PlanRequest(robot="panda", start=tuple(READY), seed=0, goal_pose=GoalPose((1.5, 0.0, 0.5), (1.0, 0.0, 0.0, 0.0)))
    assert plan(models[1], away).status is PlanStatus.NO_IK_SOLUTION and asked == [IK_SEEDS, IK_RETRY_SEEDS]
    assert not swept  # out of reach: nothing blocked to search from
