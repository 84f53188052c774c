"""The planner pipeline without HTTP: statuses before sampling, return modes, exact
endpoints, the no-network control through the same stages, runaway samples."""
import numpy as np
import pytest
import torch

from flowmp.models.baselines.straight_lines import bent_lines
from flowmp.models.collision import CollisionChecker
from flowmp.models.field.checkpoint import load_checkpoint
from flowmp.models.finish import FinishInputs, finish, sanitise
from flowmp.models.planner import plan
from flowmp.models.polish import PolishConfig
from flowmp.models.requests import FallbackMode, Limits, PlanRequest, PlanStatus, ReturnMode
from flowmp.models.resolve import PlanInputError, resolve_limits
from flowmp.models.robots import get_robot
from flowmp.models.scenes import ObstacleTensors, Sphere, load_scene, signed_distance
from flowmp.models.splines import QuinticFit
from flowmp.models.verify import Rejection

from .conftest import write_tiny_checkpoint


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    return load_checkpoint(write_tiny_checkpoint(tmp_path_factory.mktemp("planner")))


def request(**kw):
    base = dict(robot="point_mass_2d", start=(-0.8, -0.8), goal=(0.8, 0.75), scene="simple2d", num_trajectories=6,
                seed=3, steps=3)
    return PlanRequest(**{**base, **kw})


def test_statuses_are_answered_before_sampling(tiny_model):
    scene = load_scene("simple2d")
    inside = scene.obstacles[0].center
    assert plan(tiny_model, request(start=tuple(inside))).status is PlanStatus.START_IN_COLLISION
    assert plan(tiny_model, request(goal=tuple(inside))).status is PlanStatus.GOAL_IN_COLLISION
    assert plan(tiny_model, request(start=(1.2, 0.0))).status is PlanStatus.START_OUT_OF_LIMITS
    assert plan(tiny_model, request(goal=(0.0, -1.01))).status is PlanStatus.GOAL_OUT_OF_LIMITS
    # a request obstacle counts like a scene obstacle
    blocked = request(obstacles=(Sphere((-0.8, -0.8), 0.05),))
    assert plan(tiny_model, blocked).status is PlanStatus.START_IN_COLLISION


def test_return_modes_and_exact_endpoints(tiny_model):
    everything = plan(tiny_model, request(return_mode=ReturnMode.ALL, polish_iterations=40))
    assert everything.num_sampled == 6 and len(everything.trajectories) == 6
    valid_flags = [t.valid for t in everything.trajectories]
    assert valid_flags == sorted(valid_flags, reverse=True)  # valid ones ranked first
    for t in everything.trajectories:
        assert np.array_equal(t.q[0], [-0.8, -0.8]) and np.array_equal(t.q[-1], [0.8, 0.75])
        assert np.allclose(t.qd[[0, -1]], 0, atol=1e-9) and np.allclose(t.qdd[[0, -1]], 0, atol=1e-6)
        assert t.t[0] == 0 and np.isclose(t.t[-1], t.duration)
    valid = plan(tiny_model, request(polish_iterations=40))
    assert all(t.valid for t in valid.trajectories) and len(valid.trajectories) == valid.num_valid
    best = plan(tiny_model, request(return_mode=ReturnMode.BEST, polish_iterations=40))
    assert len(best.trajectories) == min(1, best.num_valid)
    # same request + seed = same answer
    again = plan(tiny_model, request(return_mode=ReturnMode.ALL, polish_iterations=40))
    assert all(np.array_equal(a.q, b.q) for a, b in zip(everything.trajectories, again.trajectories))


def test_requested_length_and_duration(tiny_model):
    result = plan(tiny_model, request(length=200, duration=12.0, return_mode=ReturnMode.ALL,
                                      fallback=FallbackMode.NEVER))
    assert all(t.q.shape == (200, 2) and t.duration == 12.0 for t in result.trajectories)


def test_wrong_dimensions_are_input_errors(tiny_model):
    with pytest.raises(PlanInputError) as err:
        plan(tiny_model, request(start=(0.0, 0.0, 0.0)))
    assert err.value.field == "start"
    with pytest.raises(PlanInputError):
        plan(tiny_model, request(scene="spheres3d"))
    with pytest.raises(PlanInputError):
        resolve_limits(get_robot("point_mass_2d"), Limits(max_velocity=(1.0,)))


def test_control_lines_go_through_the_same_stages_and_polish_helps():
    from flowmp.models.queries import sample_queries

    robot = get_robot("point_mass_2d")
    scene = load_scene("dense2d")
    query = sample_queries(robot, scene.obstacles, 1, seed=7)[0]
    start, goal = query.start, query.goal
    fit = QuinticFit.build(64)
    checker = CollisionChecker(robot, scene.obstacles)
    obstacles = ObstacleTensors.from_obstacles(scene.obstacles, 2)
    limits = resolve_limits(robot, Limits())
    counts = []
    for iterations in (0, 60):
        lines = bent_lines(start, goal, 16, generator=np.random.default_rng(0))
        verified, _ = finish(lines, FinishInputs(robot, checker, fit, obstacles, limits, start, goal, 64,
                                                 PolishConfig(iterations=iterations)))
        counts.append(sum(t.valid for t in verified.trajectories))
        for t in verified.trajectories:
            if t.valid:  # the verdict agrees with the analytic distance on the returned waypoints
                sdf = signed_distance(torch.as_tensor(t.q), obstacles.__class__.from_obstacles(scene.obstacles, 2, dtype=torch.float64))
                assert float(sdf.min()) > robot.collision_radius
    assert counts[1] > counts[0]


def test_a_curve_deep_in_an_obstacle_is_neither_smoothed_nor_retimed_and_a_free_one_is(monkeypatch):
    from flowmp.models import finish as finish_module
    from flowmp.models.finish import HOPELESS_DEPTH_POINT
    from flowmp.models.requests import Channels
    from flowmp.models.retime import RetimeConfig
    from flowmp.models.scenes import Box

    robot = get_robot("point_mass_2d")
    box = Box(center=(0.0, 0.0), size=(0.4, 0.4))
    start, goal = np.array([-0.8, 0.0]), np.array([0.8, 0.0])
    s = np.linspace(0.0, 1.0, 64)[:, None]
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5                                 # rest to rest
    line, bump = start + blend * (goal - start), np.sin(np.pi * s) ** 2 * np.array([0.0, 1.0])
    through, around = line + 0.15 * bump, line + 0.6 * bump                 # 5 cm deep in the box; over it
    q = torch.as_tensor(np.stack([through, around]))
    qd = torch.gradient(q, spacing=1.0 / 63, dim=1)[0]
    channels = Channels(q, qd, torch.gradient(qd, spacing=1.0 / 63, dim=1)[0])
    obstacles = ObstacleTensors.from_obstacles((box,), 2)
    inputs = dict(robot=robot, checker=CollisionChecker(robot, (box,)), fit=QuinticFit.build(64), obstacles=obstacles,
                  limits=resolve_limits(robot, Limits()), start=start, goal=goal, length=64,
                  polish=PolishConfig(iterations=0))
    rows = {}
    smooth, retime = finish_module.smooth_controls, finish_module.retime_controls
    monkeypatch.setattr(finish_module, "smooth_controls", lambda control, *a, **k:
                        rows.setdefault("smooth_controls", len(control)) and smooth(control, *a, **k))
    monkeypatch.setattr(finish_module, "retime_controls", lambda fit, control, *a, **k:
                        rows.setdefault("retime_controls", len(control)) and retime(fit, control, *a, **k))
    finished, _ = finish(channels, FinishInputs(**inputs))
    assert rows == {"smooth_controls": 1, "retime_controls": 1}            # the free curve's work only
    monkeypatch.undo()
    uniform, _ = finish(channels, FinishInputs(**inputs, retime=RetimeConfig(enabled=False)))
    deep, clear = finished.trajectories
    assert float(signed_distance(torch.as_tensor(deep.q).float(), obstacles).min()) < -HOPELESS_DEPTH_POINT
    assert not deep.valid and clear.valid and deep.rejected_by
    assert deep.duration == uniform.trajectories[0].duration and np.array_equal(deep.q, uniform.trajectories[0].q)
    assert clear.duration < 0.95 * uniform.trajectories[1].duration      # retimed


def test_runaway_samples_are_replaced_by_the_straight_line():
    robot = get_robot("point_mass_2d")
    control = torch.zeros(3, 32, 2, dtype=torch.float64)
    control[1, 10] = 1e9
    control[2, 5] = float("nan")
    out = sanitise(control, robot, np.array([-0.5, 0.0]), np.array([0.5, 0.0]))
    assert torch.equal(out[0], control[0])
    assert torch.isfinite(out).all() and out[1:, :, 0].abs().max() <= 0.5


def _autograd_polish(control, fit, obstacles, radius, lower, upper, config):
    """The polish loss differentiated by autograd: the reference for the analytic gradient."""
    from flowmp.models.polish import FIXED, collision_hinge

    head, tail = control[:, :FIXED], control[:, -FIXED:]
    free = control[:, FIXED:-FIXED].clone().requires_grad_(True)
    optimiser = torch.optim.Adam([free], lr=config.learning_rate)
    b0, b3 = fit.basis(config.dense, 0, control), fit.basis(config.dense, 3, control)
    jerk_ref = torch.einsum("lc,ncd->nld", b3, control).pow(2).mean(dim=(1, 2)).clamp(min=1e-9)
    for _ in range(config.iterations):
        ctrl = torch.cat([head, free, tail], dim=1)
        points = torch.einsum("lc,ncd->nld", b0, ctrl)
        limits = (torch.relu(points - upper) + torch.relu(lower - points)).sum(dim=(1, 2))
        jerk = torch.einsum("lc,ncd->nld", b3, ctrl).pow(2).mean(dim=(1, 2)) / jerk_ref
        loss = (collision_hinge(points, obstacles, radius, config.margin) + 10.0 * limits
                + config.jerk_weight * jerk).sum()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return torch.cat([head, free.detach(), tail], dim=1)


@pytest.mark.parametrize("scene_name,robot_name", [("dense2d", "point_mass_2d"), ("maze2d", "point_mass_2d"),
                                                   ("spheres3d", "point_mass_3d")])
def test_polish_analytic_gradient_matches_autograd(scene_name, robot_name):
    from flowmp.models.polish import polish

    robot, scene = get_robot(robot_name), load_scene(scene_name)
    d = robot.dof
    fit = QuinticFit.build(64)
    start, goal = np.full(d, -0.8), np.full(d, 0.8)
    ch = bent_lines(start, goal, 8, 64, 6, 0.4, np.random.default_rng(1))
    # sample 0 is the straight diagonal: in the symmetric maze it meets exact distance ties,
    # where autograd splits the gradient between the tied obstacles and we pick one
    control = fit.fit(ch.q, ch.qd, ch.qdd)[1:]
    obstacles = ObstacleTensors.from_obstacles(scene.obstacles, d, dtype=torch.float64)
    lower = torch.as_tensor(robot.lower, dtype=torch.float64)
    upper = torch.as_tensor(robot.upper, dtype=torch.float64)
    config = PolishConfig(iterations=10, early_stop=False)
    ours = polish(control, fit, obstacles, robot.collision_radius, lower, upper, config)
    reference = _autograd_polish(control, fit, obstacles, robot.collision_radius, lower, upper, config)
    assert not torch.allclose(ours, control)  # it moved
    assert torch.allclose(ours, reference, atol=1e-9)


def test_polish_leaves_clear_trajectories_as_they_are_and_polishes_the_rest():
    # a trajectory clear of the margin leaves the polish at once (its points written back as they
    # were); the others go on, and the early stop gives what the full loop gives them
    from flowmp.models.polish import polish

    robot = get_robot("point_mass_2d")
    fit = QuinticFit.build(64)
    obstacles = ObstacleTensors.from_obstacles((Sphere((0.0, 0.0), 0.2),), 2, dtype=torch.float64)
    start, goal = np.array([-0.8, 0.0]), np.array([0.8, 0.0])
    lines = [bent_lines(start, goal, 1, 64, 6, 0.0, np.random.default_rng(0)),                 # through the sphere
             bent_lines(start + [0.0, 0.6], goal + [0.0, 0.6], 1, 64, 6, 0.0, np.random.default_rng(0))]  # clear
    control = torch.cat([fit.fit(ch.q, ch.qd, ch.qdd) for ch in lines])
    control[0, 10:20, 1] += 0.01  # off the symmetric diagonal, where the push has no side
    lower = torch.as_tensor(robot.lower, dtype=torch.float64)
    upper = torch.as_tensor(robot.upper, dtype=torch.float64)
    config = PolishConfig(iterations=30)
    out = polish(control, fit, obstacles, robot.collision_radius, lower, upper, config)
    assert torch.equal(out[1], control[1])
    assert not torch.allclose(out[0], control[0])
    alone = polish(control[:1], fit, obstacles, robot.collision_radius, lower, upper, config)
    torch.testing.assert_close(out[:1], alone, atol=1e-12, rtol=0)
    before, after = (signed_distance(torch.einsum("lc,ncd->nld", fit.basis(128, 0, c), c), obstacles).amin(dim=1)
                     for c in (control[:1], out[:1]))
    assert float(after) > float(before)


def test_a_batch_of_row_margins_polishes_each_row_as_its_own_margin_would():
    # the fallback polishes each path towards several clearance goals in one call; a clear row
    # leaves at once, so the per-row margins are compacted with the active rows
    from dataclasses import replace as with_
    from flowmp.models.polish import polish

    robot = get_robot("point_mass_2d")
    fit = QuinticFit.build(64)
    obstacles = ObstacleTensors.from_obstacles((Sphere((0.0, 0.0), 0.2),), 2, dtype=torch.float64)
    start, goal = np.array([-0.8, 0.0]), np.array([0.8, 0.0])
    lines = [bent_lines(start + [0.0, 0.6], goal + [0.0, 0.6], 1, 64, 6, 0.0, np.random.default_rng(0)),  # clear
             bent_lines(start, goal, 1, 64, 6, 0.0, np.random.default_rng(0))]                   # through it
    control = torch.cat([fit.fit(ch.q, ch.qd, ch.qdd) for ch in lines])
    control[1, 10:20, 1] += 0.01  # off the symmetric diagonal, where the push has no side
    control = control[[0, 1, 1, 1]]
    lower = torch.as_tensor(robot.lower, dtype=torch.float64)
    upper = torch.as_tensor(robot.upper, dtype=torch.float64)
    config = PolishConfig(iterations=40)
    margins = (0.02, 0.02, 0.08, 0.005)
    batch = polish(control, fit, obstacles, robot.collision_radius, lower, upper, with_(config, row_margins=margins))
    for row, margin in enumerate(margins):
        alone = polish(control[row:row + 1], fit, obstacles, robot.collision_radius, lower, upper,
                       with_(config, margin=margin))
        torch.testing.assert_close(batch[row:row + 1], alone, atol=1e-12, rtol=0)
    assert torch.equal(batch[0], control[0])
    clearance = (signed_distance(torch.einsum("lc,ncd->nld", fit.basis(128, 0, batch), batch), obstacles)
                 - robot.collision_radius).amin(dim=1)
    assert float(clearance[2]) > float(clearance[1]) > float(clearance[3])  # the wider the margin, the further
    with pytest.raises(ValueError, match="row margins"):
        polish(control[:1], fit, obstacles, robot.collision_radius, lower, upper, with_(config, row_margins=margins))


def test_guidance_collision_gradient_matches_autograd(tiny_model):
    """The posterior field's analytic hinge gradient (before clipping and smoothing) equals
    autograd through decode and the signed distance."""
    from flowmp.models.sampler import Condition, GuidanceWeights, PosteriorField

    scene = load_scene("dense2d")
    obstacles = ObstacleTensors.from_obstacles(scene.obstacles, 2)
    norm = tiny_model.normalisation
    g = torch.Generator().manual_seed(0)
    x1 = torch.randn(6, 6, tiny_model.horizon, generator=g) * 0.6
    weights = GuidanceWeights(collision=1.0, clip=1e9, margin=0.05)
    field = PosteriorField(tiny_model, Condition(torch.zeros(2), torch.zeros(2), 6), obstacles, 0.02, weights)
    field._smooth = [torch.eye(tiny_model.horizon)] * 3  # isolate the raw gradient from its smoothing
    ours = field.cost_gradient(x1)[:, :2].transpose(1, 2)  # (B, H, d), unit direction per waypoint

    qn = x1[:, :2].transpose(1, 2).clone().requires_grad_(True)
    q = norm.decode(torch.cat([qn.transpose(1, 2), x1[:, 2:]], dim=1))[0]
    hinge = torch.relu(weights.margin - (signed_distance(q, obstacles) - 0.02)).sum()
    (ref,) = torch.autograd.grad(hinge, qn)
    ref = ref / ref.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    active = ref.norm(dim=-1) > 0
    assert active.any() and (~active).any()
    assert torch.allclose(ours[active], ref[active], atol=1e-5)
    assert torch.all(ours[~active] == 0)


def test_ruckig_audits_the_best_trajectory_even_when_certified():
    """A wrong certificate cannot put a trajectory Ruckig rejects first: verify_and_rank runs
    Ruckig over every segment of the best certified one and falls back to the next."""
    import dataclasses
    from flowmp.models.finish import time_trajectories, verify_and_rank
    from flowmp.models.resolve import DynamicLimits
    from tests.test_splines import _via_point_controls
    robot = get_robot("point_mass_2d")
    fit, control = _via_point_controls(n=6, seed=3)
    big = np.full(2, 100.0)
    limits = DynamicLimits(big, big, np.asarray(robot.max_jerk))
    timed = time_trajectories(fit, control, 64, limits, None)
    ok = verify_and_rank(robot, CollisionChecker(robot, ()), timed, limits, control[0, 0].numpy(), control[0, -1].numpy())
    assert all(t.valid for t in ok.trajectories)
    # the same paths 20% faster: only the jerk between waypoints is over; claim them certified
    fast = time_trajectories(fit, control, 64, limits, None)
    fast = time_trajectories(fit, control, 64, limits, float(fast.duration.max()) / 1.2)
    lying = dataclasses.replace(fast, certified=torch.ones(6, dtype=torch.bool))
    assert np.all(np.abs(lying.qd.numpy()) <= 100) and np.all(np.abs(lying.qdd.numpy()) <= 100)
    ranked = verify_and_rank(robot, CollisionChecker(robot, ()), lying, limits, control[0, 0].numpy(),
                             control[0, -1].numpy())
    assert not ranked.trajectories[ranked.order[0]].valid  # every audit failed, so none is ranked valid
    assert not any(t.valid for t in ranked.trajectories)



def test_trajectories_say_why_they_were_rejected():
    """One verification report per trajectory: rejected_by names the failed checks in the
    fixed order (collision, limits, workspace, endpoints) and is empty exactly when valid."""
    from flowmp.models.finish import time_trajectories, verify_and_rank
    from flowmp.models.resolve import DynamicLimits
    from tests.test_splines import _via_point_controls

    robot = get_robot("point_mass_2d")
    fit, control = _via_point_controls(n=8, seed=4)
    start, goal = control[0, 0].numpy(), control[0, -1].numpy()
    limits = DynamicLimits(robot.max_velocity, robot.max_acceleration, robot.max_jerk)
    checker = CollisionChecker(robot, (Sphere((0.0, 0.1), 0.2),))  # in the way of some paths
    default = verify_and_rank(robot, checker, time_trajectories(fit, control, 64, limits, None), limits, start, goal)
    reasons = [t.rejected_by for t in default.trajectories]
    assert reasons.count(()) >= 2 and reasons.count((Rejection.COLLISION,)) >= 2
    for t in default.trajectories:
        assert t.rejected_by == (() if t.valid else (Rejection.COLLISION,))
        assert t.collision_free == t.valid == t.verification.valid
    # a velocity limit no path keeps at the requested duration: every trajectory says "limits",
    # after "collision" where it collides too (the paths are the same, only slower)
    slow = DynamicLimits(np.full(2, 0.05), robot.max_acceleration, robot.max_jerk)
    slowed = verify_and_rank(robot, checker, time_trajectories(fit, control, 64, slow, 12.0), slow, start, goal)
    for fast, t in zip(default.trajectories, slowed.trajectories):
        assert t.rejected_by == fast.rejected_by + (Rejection.LIMITS,)
        assert not t.valid and not t.within_limits and t.limit_ratio > 1
        assert t.verification.failing_segment is not None

    # workspace and endpoints, in free space: one path pushed above the upper bound, then a
    # goal the trajectories do not end at
    control = control[:3].clone()
    control[1, 3:-3, 1] += 1.5  # interior control points only: the ends stay
    timed = time_trajectories(fit, control, 64, limits, None)
    free = CollisionChecker(robot, ())
    verified = verify_and_rank(robot, free, timed, limits, start, goal)
    assert [t.rejected_by for t in verified.trajectories] == [(), (Rejection.WORKSPACE,), ()]
    assert not verified.trajectories[1].within_limits  # the wire's within_limits includes the bounds
    moved = verify_and_rank(robot, free, timed, limits, start, goal + 1e-3)
    assert [t.rejected_by for t in moved.trajectories] == [
        (Rejection.ENDPOINTS,), (Rejection.WORKSPACE, Rejection.ENDPOINTS), (Rejection.ENDPOINTS,)]
