"""The fallback's ways to an answer where the learned batch has none (real OMPL, Coal, Ruckig):
several goals (a pose goal's IK solutions), world objects grown by a margin for the arm's
search, the polyline finished as it is, and the deadline keeping what was verified."""
from __future__ import annotations

import threading
from dataclasses import replace

import coal
import numpy as np
import pytest

from flowmp.models import fallback as fallback_module
from flowmp.models.baselines.ompl_forked import plan_rrt_isolated_many
from flowmp.models.collision import CollisionChecker
from flowmp.models.deadline import Deadline
from flowmp.models.fallback import FallbackSettings, path_channels, run_fallback
from flowmp.models.field.checkpoint import load_checkpoint
from flowmp.models.finish import fit_for_horizon
from flowmp.models.panda import READY
from flowmp.models.panda_collision import WorldBox, WorldCylinder, WorldSphere, inflated
from flowmp.models.panda_ik import hand_pose
from flowmp.models.panda_world import PandaStateChecker
from flowmp.models.planner import finish_inputs, plan_resolved
from flowmp.models.requests import PlanRequest, PlanStatus, ReturnMode, Source
from flowmp.models.resolve import resolve_request
from flowmp.models.robots import get_robot
from flowmp.models.scenes import Box, Sphere

ROBOT = get_robot("point_mass_2d")
# a pocket closed on all four sides around (0.5, 0.5): no path reaches a goal inside it
POCKET = (Box(center=(0.5, 0.66), size=(0.4, 0.08)), Box(center=(0.5, 0.34), size=(0.4, 0.08)),
          Box(center=(0.34, 0.5), size=(0.08, 0.4)), Box(center=(0.66, 0.5), size=(0.08, 0.4)))
START, INSIDE, OUTSIDE = np.array([-0.8, -0.8]), np.array([0.5, 0.5]), np.array([-0.6, 0.7])


@pytest.fixture(scope="module")
def tiny(tiny_checkpoints):
    return load_checkpoint(next(tiny_checkpoints.glob("*.json")))


def _coal_distance(shape, placement, points: np.ndarray) -> np.ndarray:
    probe, request, result = coal.Sphere(0.0), coal.DistanceRequest(), coal.DistanceResult()
    transform = coal.Transform3s(placement.rotation, placement.translation)
    return np.array([coal.distance(probe, coal.Transform3s(np.eye(3), p), shape, transform, request, result)
                     for p in points])


@pytest.mark.parametrize("obj", [
    WorldSphere((0.1, 0.2, 0.3), 0.1),
    WorldBox((0.0, 0.1, 0.2), (0.3, 0.1, 0.2), (0.1, 0.3, 0.2, 0.927)),
    WorldCylinder((0.2, -0.1, 0.4), 0.05, 0.3, (0.5, 0.5, 0.0, 0.707)),
])
def test_an_inflated_object_holds_every_point_within_the_margin_and_not_much_more(obj):
    margin = 0.02
    (grown,) = inflated([obj], margin)
    points = np.asarray(obj.center) + np.random.default_rng(0).uniform(-0.25, 0.25, size=(3000, 3))
    before = _coal_distance(obj.geometry(), obj.placement(), points)
    after = _coal_distance(grown.geometry(), grown.placement(), points)
    near = (before > 0) & (before < margin)
    assert near.sum() > 50  # the band is sampled, not empty
    assert np.all(after[near] <= 1e-9)
    far = before > np.sqrt(3) * margin  # a box's corners grow by at most sqrt(3) margins
    assert far.sum() > 50 and np.all(after[far] > 0)
    assert inflated([obj], 0.0) == (obj,)


def test_the_arms_search_keeps_the_margin_from_the_world_objects():
    """A sphere brought towards the hand: some gap is free for Coal but within the 5 cm margin."""
    panda, ready = get_robot("panda"), np.array(READY)
    hand, _ = hand_pose(ready)
    seen = []
    for gap in np.arange(0.2, 0.0, -0.005):
        obstacles = (Sphere(center=tuple(hand + np.array([0.1 + gap, 0.0, 0.0])), radius=0.1),)
        plain, grown = PandaStateChecker(panda, obstacles, 0.0), PandaStateChecker(panda, obstacles, 0.05)
        seen.append((plain.valid_point(ready), grown.valid_point(ready)))
    assert (True, True) in seen and (True, False) in seen and (False, False) in seen
    assert (False, True) not in seen  # the margin never frees what Coal finds colliding


def test_several_goals_the_path_ends_exactly_at_a_reachable_one():
    # forked (plan_rrt_isolated_many): OMPL random numbers drawn in this process would void every
    # later forked seed of the test session
    path, shut_in = plan_rrt_isolated_many(ROBOT, POCKET, START, None, 1.0, seeds=(4, 4),
                                           goals=[np.stack([INSIDE, OUTSIDE]), INSIDE])
    assert path is not None and np.array_equal(path[-1], OUTSIDE) and np.array_equal(path[0], START)
    assert shut_in is None


def test_stopping_at_vertices_is_the_polyline_at_rest_at_every_vertex():
    path = np.array([[-0.8, -0.8], [0.0, -0.8], [0.0, 0.5], [0.7, 0.6]])
    horizon = 256
    channels = path_channels([path], horizon, stop_at_vertices=True)
    q = channels.q[0].numpy()
    a, b = path[:-1], path[1:]
    t = np.clip(np.einsum("nsd,sd->ns", q[:, None] - a, b - a) / np.einsum("sd,sd->s", b - a, b - a), 0, 1)
    assert np.linalg.norm(q[:, None] - (a + t[..., None] * (b - a)), axis=-1).min(axis=1).max() < 1e-9
    # the speed dips to (near) rest at each inner vertex: the corner is never cut
    step = np.linalg.norm(np.diff(q, axis=0), axis=1)
    for vertex in path[1:-1]:
        at = int(np.argmin(np.linalg.norm(q - vertex, axis=1)))
        assert np.linalg.norm(q[at] - vertex) < 1e-3 and step[max(at - 1, 0)] < 0.05 * step.max()
    # and its tight fit keeps to the polyline
    fit = fit_for_horizon(horizon, 128)
    control = fit.fit(channels.q, channels.qd, channels.qdd)
    curve = fit.evaluate(control, horizon, (0,))[0][0].numpy()
    assert np.abs(curve - q).max() < 0.01


def _request(tiny, deadline: Deadline | None = None):
    request = PlanRequest(robot=ROBOT.name, start=tuple(START), goal=tuple(INSIDE), obstacles=POCKET[:3],
                          num_trajectories=4, seed=5, polish_iterations=10, return_mode=ReturnMode.ALL)
    return resolve_request(request, tiny, deadline)


def test_each_run_searches_towards_its_own_goal_and_finishes_towards_the_one_reached(tiny):
    closed = replace(_request(tiny), obstacles=POCKET)  # the fourth wall: INSIDE is shut in
    inputs = finish_inputs(closed, CollisionChecker(ROBOT, POCKET))
    settings = FallbackSettings(rounds=1, time_limit_s=0.5)
    outcome = run_fallback(closed, inputs, needed=1, settings=settings, goals=np.stack([INSIDE, OUTSIDE]))
    assert len(outcome.paths) == 1 and np.array_equal(outcome.paths[0][-1], OUTSIDE)
    trajectories = [t for batch in outcome.verified for t in batch.trajectories]
    assert trajectories and all(t.source is Source.FALLBACK for t in trajectories)
    valid = [t for t in trajectories if t.valid]
    assert valid and all(np.allclose(t.q[-1], OUTSIDE, atol=1e-9) for t in valid)
    # the exact polyline came first, then the path polished towards each clearance goal, in one batch
    assert len(outcome.verified) == 2
    assert len(outcome.verified[1].trajectories) == len(settings.polish_margins)


class _ExpiresOnDemand(Deadline):
    """A deadline that passes when the test says so (at a known step, not at a wall-clock time)."""

    def __init__(self):
        super().__init__(None, None)
        object.__setattr__(self, "passed", [False])

    def expired(self) -> bool:
        return self.passed[0]

    def remaining(self) -> float | None:
        return 0.0 if self.passed[0] else None


def test_past_the_deadline_the_fallback_keeps_what_it_verified(tiny, monkeypatch):
    deadline = _ExpiresOnDemand()
    request = _request(tiny, deadline)
    inputs = finish_inputs(request, CollisionChecker(ROBOT, request.obstacles))
    real_finish, calls = fallback_module.finish, []

    def finish_then_expire(channels, finishing):
        calls.append(1)
        out = real_finish(channels, finishing)
        deadline.passed[0] = True  # the deadline passes right after the first finish (the exact path)
        return out

    monkeypatch.setattr(fallback_module, "finish", finish_then_expire)
    outcome = run_fallback(request, inputs, needed=1, settings=FallbackSettings(rounds=2, time_limit_s=1.0))
    assert len(calls) == 2  # the exact path; the batch of polishes saw the deadline and stopped
    assert len(outcome.verified) == 1 and len(outcome.paths) == 2
    assert any(t.valid for t in outcome.verified[0].trajectories)


def _plan_with_the_deadline_after_the_first_fallback_finish(tiny, monkeypatch, deadline, passes, after: int = 1):
    """Plan with the fallback forced (min_valid above the batch); `passes()` runs right after the
    fallback's `after`-th finish (the first: its exact polyline)."""
    real_finish, calls = fallback_module.finish, []

    def finish_then_pass(channels, finishing):
        out = real_finish(channels, finishing)
        calls.append(1)
        if len(calls) == after:
            passes()
        return out

    monkeypatch.setattr(fallback_module, "finish", finish_then_pass)
    request = replace(_request(tiny, deadline), min_valid=100)
    return plan_resolved(request)


def test_past_the_deadline_the_answer_holds_what_was_verified(tiny, monkeypatch):
    deadline = _ExpiresOnDemand()
    result = _plan_with_the_deadline_after_the_first_fallback_finish(
        tiny, monkeypatch, deadline, lambda: deadline.passed.__setitem__(0, True))
    assert result.status is PlanStatus.SUCCESS and result.num_valid > 0
    assert any(t.valid and t.source is Source.FALLBACK for t in result.trajectories)


@pytest.mark.parametrize("after", [1, 2])  # a round's finishes: the exact polylines, then the polishes
def test_a_cancelled_plan_answers_timed_out_whatever_it_found(tiny, monkeypatch, after):
    """Cancelled during the round's finishes, or after its last one (no finish left to see it:
    the next round sees it, and the planner answers TIMED_OUT though trajectories were valid)."""
    cancel = threading.Event()
    result = _plan_with_the_deadline_after_the_first_fallback_finish(tiny, monkeypatch, Deadline(None, cancel),
                                                                     cancel.set, after)
    assert cancel.is_set() and result.status is PlanStatus.TIMED_OUT and not result.trajectories
    # the answer still says what was spent: the field's sampling and finish, and the fallback
    timing = result.timing_ms
    assert timing.sampling > 0 and timing.polish > 0 and timing.fallback > 0 and timing.total >= timing.fallback


@pytest.mark.parametrize("goals, arm", [(1, False), (2, False), (3, False), (2, True), (8, True)])
def test_over_the_rounds_every_goal_is_searched_with_every_margin(tiny, monkeypatch, goals, arm):
    """The runs' (seed, margin, goal), recorded without planning: a point robot's single goal keeps
    the seeds request.seed + 7919 j and the margins in turn; several goals each see both margins."""
    asked, calls = [], []
    monkeypatch.setattr(fallback_module, "plan_rrt_isolated_many",
                        lambda robot, obstacles, start, goal, time_limit, seeds, margins, goals, **k:
                        calls.append((list(margins), k["first_path"])) or
                        asked.extend(zip(seeds, margins, [tuple(g) for g in goals])) or [None] * len(seeds))
    request = _request(tiny)
    settings = replace(FallbackSettings.for_robot(get_robot("panda")) if arm else FallbackSettings(), rounds=8,
                       time_limit_s=0.1)
    targets = np.array([[0.1 * i, -0.5] for i in range(goals)])
    inputs = finish_inputs(request, CollisionChecker(ROBOT, request.obstacles))
    run_fallback(request, inputs, needed=1, settings=settings, goals=targets)
    assert len(asked) == 2 * settings.rounds
    # the arm keeps a round's first path, its runs ordered by margin (the round waits for the runs
    # before the one it keeps); the point robots keep every run's path in run order
    assert all(first is arm for _, first in calls)
    if arm:
        assert all(margins == sorted(margins) for margins, _ in calls)
        calls.clear()
        run_fallback(request, inputs, needed=2, settings=settings, goals=targets)
        assert calls and not any(first for _, first in calls)  # two more needed: every path counts
        asked[:] = asked[:2 * settings.rounds]
    if goals == 1:
        assert [s for s, _, _ in asked] == [(request.seed + 7919 * j) % (2**31 - 1) for j in range(len(asked))]
        assert [m for _, m, _ in asked] == [settings.margins[j % 2] for j in range(len(asked))]
    for target in targets:
        assert {m for _, m, g in asked if g == tuple(target)} == set(settings.margins)


def test_paths_to_different_goals_are_finished_each_towards_its_own(tiny):
    other = np.array([0.7, -0.6])
    closed = replace(_request(tiny), obstacles=POCKET)
    inputs = finish_inputs(closed, CollisionChecker(ROBOT, POCKET))
    settings = FallbackSettings(rounds=1, time_limit_s=1.0)
    outcome = run_fallback(closed, inputs, needed=2, settings=settings, goals=np.stack([OUTSIDE, other]))
    ends = sorted(tuple(p[-1]) for p in outcome.paths)
    assert ends == sorted([tuple(OUTSIDE), tuple(other)])
    assert len(outcome.verified) == 2  # the exact polylines, then the polishes: a goal per row
    rows = [len(outcome.paths), len(outcome.paths) * len(settings.polish_margins)]
    assert [len(batch.trajectories) for batch in outcome.verified] == rows
    for batch in outcome.verified:  # row i is path i mod P, and ends where that path does
        ends = [tuple(np.round(t.q[-1], 9)) for t in batch.trajectories]
        assert ends == [tuple(np.round(outcome.paths[i % len(outcome.paths)][-1], 9)) for i in range(len(ends))]
    assert sum(t.valid for batch in outcome.verified for t in batch.trajectories) >= 2


def test_the_polishes_of_a_round_are_one_batch_margin_major(tiny, monkeypatch):
    # rows [every path at margin 0, every path at margin 1, ...], each with its path's goal
    real_finish, seen = fallback_module.finish, []

    def recording(channels, finishing):
        seen.append((channels.q.shape[0], np.array(finishing.goal), finishing.polish.row_margins))
        return real_finish(channels, finishing)

    monkeypatch.setattr(fallback_module, "finish", recording)
    other = np.array([0.7, -0.6])
    closed = replace(_request(tiny), obstacles=POCKET)
    settings = FallbackSettings(rounds=1, time_limit_s=1.0)
    outcome = run_fallback(closed, finish_inputs(closed, CollisionChecker(ROBOT, POCKET)), needed=2,
                           settings=settings, goals=np.stack([OUTSIDE, other]))
    paths, copies = len(outcome.paths), len(settings.polish_margins)
    assert paths == 2 and len(seen) == 2
    ends = np.stack([p[-1] for p in outcome.paths])
    (exact_rows, exact_goals, exact_margins), (rows, goals, margins) = seen
    assert exact_rows == paths and np.array_equal(exact_goals, ends) and exact_margins is None
    assert rows == paths * copies and np.array_equal(goals, np.tile(ends, (copies, 1)))
    assert margins == tuple(m for m in settings.polish_margins for _ in range(paths))


def test_at_a_fixed_rate_each_path_is_finished_alone_and_one_too_fine_is_left_out(tiny, monkeypatch):
    # a batch's rows x points are bounded like the request's own: at dt the rows go one by one,
    # and a rate no trajectory fits leaves them out instead of failing the request
    real_finish, rows = fallback_module.finish, []

    def recording(channels, finishing):
        rows.append(channels.q.shape[0])
        return real_finish(channels, finishing)

    monkeypatch.setattr(fallback_module, "finish", recording)
    request = _request(tiny)
    settings = FallbackSettings(rounds=1, time_limit_s=1.0)
    inputs = finish_inputs(request, CollisionChecker(ROBOT, request.obstacles))
    outcome = run_fallback(request, replace(inputs, dt=0.01), needed=1, settings=settings)
    assert len(outcome.paths) == 2 and rows == [1] * (2 * (1 + len(settings.polish_margins)))
    trajectories = [t for batch in outcome.verified for t in batch.trajectories]
    assert len(trajectories) == len(rows) and any(t.valid for t in trajectories)
    assert all(np.allclose(np.diff(t.t)[:-1], 0.01) for t in trajectories)
    refused = run_fallback(request, replace(inputs, dt=1e-6), needed=1, settings=settings)
    assert len(refused.paths) == 2 and not refused.verified
    assert sum(t.valid for batch in outcome.verified for t in batch.trajectories) >= 2
