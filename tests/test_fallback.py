"""The fallback stage: RRT-Connect paths through the same finish when the field falls short
(real OMPL, Coal, Ruckig; the tiny random network cannot find its way through the maze)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from flowmp.models.baselines import ompl_rrt
from flowmp.models.baselines.ompl_forked import plan_rrt_isolated_many
from flowmp.models.fallback import path_channels
from flowmp.models.field.checkpoint import load_checkpoint
from flowmp.models.planner import plan
from flowmp.models.requests import FallbackMode, PlanRequest, ReturnMode, Source
from flowmp.models.robots import get_robot
from flowmp.models.scenes import Box, load_scene

ROBOT = get_robot("point_mass_2d")
START, GOAL = (-0.85, 0.85), (0.85, -0.85)  # across the maze
ROOM = (Box((0.5, 0.5), (0.6, 0.02)), Box((0.5, 0.2), (0.6, 0.02)), Box((0.2, 0.35), (0.02, 0.32)),
        Box((0.8, 0.35), (0.02, 0.32)))  # a closed room around (0.5, 0.35): no path gets in


@pytest.fixture(scope="module")
def tiny(tiny_checkpoints):
    return load_checkpoint(next(tiny_checkpoints.glob("*.json")))


def maze_request(**options) -> PlanRequest:
    return PlanRequest(robot=ROBOT.name, scene="maze2d", start=START, goal=GOAL, num_trajectories=8, seed=3,
                       polish_iterations=15, return_mode=ReturnMode.ALL, **options)


def test_path_channels_follow_the_polyline_and_rest_at_both_ends():
    path = np.array([[-0.8, -0.8], [0.0, -0.8], [0.0, 0.5], [0.7, 0.6]])
    channels = path_channels([path], 64)
    q, qd, qdd = (c[0].numpy() for c in (channels.q, channels.qd, channels.qdd))
    assert np.allclose(q[0], path[0]) and np.allclose(q[-1], path[-1])
    assert np.all(qd[[0, -1]] == 0) and np.all(qdd[[0, -1]] == 0)
    # every sample lies on one of the polyline's segments
    a, b = path[:-1], path[1:]
    t = np.clip(np.einsum("nsd,sd->ns", q[:, None] - a, b - a) / np.einsum("sd,sd->s", b - a, b - a), 0, 1)
    distance = np.linalg.norm(q[:, None] - (a + t[..., None] * (b - a)), axis=-1).min(axis=1)
    assert distance.max() < 1e-9
    # at rest at the ends, fastest in the middle (the smoothstep's arc-length profile)
    step = np.linalg.norm(np.diff(q, axis=0), axis=1)
    assert step[0] < 0.1 * step[len(step) // 2] and step[-1] < 0.1 * step[len(step) // 2]


def test_the_fallback_answers_what_the_field_alone_does_not(tiny):
    alone = plan(tiny, maze_request(fallback=FallbackMode.NEVER))
    assert alone.num_valid == 0 and alone.timing_ms.fallback == 0.0
    assert alone.trajectories and all(t.source is Source.FIELD for t in alone.trajectories)

    helped = plan(tiny, maze_request())
    assert helped.status.value == "SUCCESS" and helped.timing_ms.fallback > 0
    sources = {t.source for t in helped.trajectories}
    assert sources == {Source.FIELD, Source.FALLBACK}
    best = helped.trajectories[helped.best]
    assert best.valid and best.source is Source.FALLBACK and best.collision_free and best.within_limits
    assert np.allclose(best.q[0], START, atol=1e-9) and np.allclose(best.q[-1], GOAL, atol=1e-9)
    assert helped.num_sampled > alone.num_sampled  # the field's 8 and the fallback's


def test_a_seeded_fallback_is_reproducible_and_min_valid_zero_never_runs_it(tiny):
    first, second = plan(tiny, maze_request()), plan(tiny, maze_request())
    assert first.num_valid == second.num_valid > 0
    assert np.array_equal(first.trajectories[first.best].q, second.trajectories[second.best].q)
    skipped = plan(tiny, maze_request(min_valid=0))
    assert skipped.timing_ms.fallback == 0.0 and all(t.source is Source.FIELD for t in skipped.trajectories)


def test_forked_rrt_connect_honours_each_seed_and_leaves_no_child_behind():
    """Different seeds give different maze paths, the same seed the same path, and this
    process never draws OMPL random numbers itself (which would void every forked seed)."""
    obstacles = load_scene("maze2d").obstacles
    first = plan_rrt_isolated_many(ROBOT, obstacles, START, GOAL, 2.0, seeds=(11, 12, 11))
    assert all(p is not None and np.allclose(p[0], START) and np.allclose(p[-1], GOAL) for p in first)
    assert np.array_equal(first[0], first[2]) and not np.array_equal(first[0], first[1])
    assert not ompl_rrt.rng_started()
    channels = path_channels(first, 64)
    assert channels.q.shape == (3, 64, 2) and torch.isfinite(channels.qdd).all()


def test_a_child_past_the_deadline_is_stopped_and_reaped(monkeypatch):
    """A run that cannot finish (an unreachable goal inside a closed box, 5 s of RRT) is killed
    at the caller's deadline; nothing of it is left (its pid no longer exists)."""
    import os
    import time

    from flowmp.models.baselines import ompl_forked

    pids = []
    real_fork_children = ompl_forked._fork_children
    monkeypatch.setattr(ompl_forked, "_fork_children",
                        lambda *a: (lambda c: pids.extend(pid for _, pid in c.values()) or c)(real_fork_children(*a)))

    started = time.monotonic()
    (path,) = plan_rrt_isolated_many(ROBOT, ROOM, (-0.8, -0.8), (0.5, 0.35), 5.0, seeds=(1,),
                                     deadline_monotonic=time.monotonic() + 0.3)
    elapsed = time.monotonic() - started
    assert path is None and 0.25 < elapsed < 1.5  # it ran (a valid query) until the deadline stopped it
    assert len(pids) == 1
    with pytest.raises(ProcessLookupError):  # killed and reaped: not even a zombie is left
        os.kill(pids[0], 0)


def test_first_path_keeps_the_first_run_in_order_and_does_not_wait_for_later_ones():
    """first_path: a run that finds its path ends the round at once (a later run that can only
    fail is stopped, not waited for); a run before it that fails is waited for, and a later
    run's path is dropped however fast it came, so the answer follows the seeds."""
    import time

    inside, outside = (0.5, 0.35), (0.5, -0.6)
    started = time.monotonic()
    quick = plan_rrt_isolated_many(ROBOT, ROOM, (-0.8, -0.8), None, 5.0, seeds=(1, 2), goals=[outside, inside],
                                   first_path=True)
    elapsed = time.monotonic() - started
    assert quick[0] is not None and np.allclose(quick[0][-1], outside) and quick[1] is None
    assert elapsed < 2.5  # not the 5 s the shut-in run would have used
    again = plan_rrt_isolated_many(ROBOT, ROOM, (-0.8, -0.8), None, 5.0, seeds=(1, 2), goals=[outside, inside],
                                   first_path=True)
    assert np.array_equal(quick[0], again[0])

    started = time.monotonic()
    later = plan_rrt_isolated_many(ROBOT, ROOM, (-0.8, -0.8), None, 0.4, seeds=(3, 1), goals=[inside, outside],
                                   first_path=True)
    assert later[0] is None and np.array_equal(later[1], quick[0]) and time.monotonic() - started >= 0.35
    both = plan_rrt_isolated_many(ROBOT, ROOM, (-0.8, -0.8), None, 2.0, seeds=(1, 4), goals=[outside, outside],
                                  first_path=True)
    assert np.array_equal(both[0], quick[0]) and both[1] is None  # run 1 found one too: dropped


def test_first_path_holds_without_fork_too(monkeypatch):
    """Where the process cannot fork, the runs plan in turn in-process: with first_path the runs
    after the first that found a path are not planned at all."""
    import os

    planned = []

    def fake(robot, obstacles, start, goal, time_limit, seed, **kwargs):
        planned.append(seed)
        return None if seed == 1 else np.array([start, goal], dtype=float)

    monkeypatch.setattr(ompl_rrt, "plan_rrt_connect", fake)
    monkeypatch.delattr(os, "fork")
    paths = plan_rrt_isolated_many(ROBOT, (), START, GOAL, 1.0, seeds=(1, 2, 3), first_path=True)
    assert planned == [1, 2] and paths[0] is None and paths[1] is not None and paths[2] is None
    planned.clear()
    every = plan_rrt_isolated_many(ROBOT, (), START, GOAL, 1.0, seeds=(1, 2, 3))
    assert planned == [1, 2, 3] and every[0] is None and every[1] is not None and every[2] is not None


def test_source_and_the_fallback_timing_come_through_http(base_url):
    from flowmp_client import FlowMPClient

    with FlowMPClient(base_url) as client:
        helped = client.plan(robot=ROBOT.name, scene="maze2d", start=list(START), goal=list(GOAL), num_trajectories=4,
                             seed=3, polish_iterations=15, return_="all")
        alone = client.plan(robot=ROBOT.name, scene="maze2d", start=list(START), goal=list(GOAL), num_trajectories=4,
                            seed=3, polish_iterations=15, return_="all", fallback="never")
    assert helped.succeeded and helped.best.source == "fallback" and helped.timing_ms.fallback > 0
    assert {t.source for t in helped.trajectories} == {"field", "fallback"}
    assert alone.timing_ms.fallback == 0 and {t.source for t in alone.trajectories} == {"field"}
    assert len(alone.trajectories) == 4 < len(helped.trajectories)


def test_waiting_for_a_child_slot_keeps_the_deadline(monkeypatch):
    """With every child slot held by other requests' runs, a call whose deadline passes while
    it waits forks nothing and returns at its deadline."""
    import time

    from flowmp.models.baselines import ompl_forked

    held = [ompl_forked._slots.acquire(timeout=1.0) for _ in range(ompl_forked.MAX_CHILDREN)]
    assert all(held)
    try:
        forked = []
        monkeypatch.setattr(ompl_forked, "_fork_children", lambda *a: forked.append(a) or {})
        started = time.monotonic()
        paths = plan_rrt_isolated_many(ROBOT, (), START, GOAL, 2.0, seeds=(1, 2),
                                       deadline_monotonic=time.monotonic() + 0.2)
        elapsed = time.monotonic() - started
    finally:
        for _ in held:
            ompl_forked._slots.release()
    assert paths == [None, None] and not forked and 0.15 < elapsed < 1.0
