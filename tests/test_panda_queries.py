"""Held-out Panda queries (models/panda_queries.py) and the calibration's Panda requests
(models/calibration.py), and the benchmark's own re-check (bench/panda_recheck.py): unseen
objects clear of the arm at both ends, seeds outside any dataset's draws, the re-check
rejecting what collides or leaves the limits."""
from __future__ import annotations

import numpy as np
import pytest

from flowmp.bench.panda_recheck import PandaRecheck
from flowmp.models.calibration import calibration_requests
from flowmp.models.card import read_card
from flowmp.models.panda import panda_model
from flowmp.models.panda_collision import PandaCollisionChecker, world_objects
from flowmp.models.panda_queries import BENCHMARK_SEEDS, CALIBRATION_SEEDS, panda_queries
from flowmp.models.panda_scenes import FAMILIES
from flowmp.models.scenes import Sphere, load_scene

from .conftest import write_tiny_panda_checkpoint

READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


def test_held_out_queries_with_unseen_objects_keep_both_ends_free():
    queries = panda_queries("table_top", 3, BENCHMARK_SEEDS, extra=True)
    assert [q.seed for q in queries] == [BENCHMARK_SEEDS + i for i in range(3)]
    assert all(2 <= len(q.extra) <= 4 for q in queries)
    for q in queries:
        assert q.scene is None and q.obstacles and q.request_obstacles == q.obstacles + q.extra
        checker = PandaCollisionChecker(world_objects(q.all_obstacles))
        assert not checker.configurations_in_collision(np.stack([q.start, q.goal])).any()
    again = panda_queries("table_top", 3, BENCHMARK_SEEDS, extra=True)
    assert [q.extra for q in again] == [q.extra for q in queries]


def test_a_shipped_scene_query_leaves_the_scene_to_the_service():
    (q,) = panda_queries("spheres3d", 1, BENCHMARK_SEEDS, extra=False)
    assert q.scene == "spheres3d" and q.obstacles == () and q.extra == ()
    assert q.scene_obstacles == tuple(load_scene("spheres3d").obstacles) == q.all_obstacles
    with pytest.raises(ValueError, match="unknown Panda scene"):
        panda_queries("kitchen", 1, 0, extra=False)


def test_calibration_asks_the_panda_its_own_queries(tmp_path):
    card = read_card(write_tiny_panda_checkpoint(tmp_path))
    requests = calibration_requests(card, 4, seed=0)
    assert [r.robot for r in requests] == ["panda"] * 4 and all(r.scene is None for r in requests)
    expected = [panda_queries(FAMILIES[i], 1, CALIBRATION_SEEDS + i, extra=i % 2 == 1)[0] for i in range(4)]
    for request, query in zip(requests, expected):
        assert np.allclose(request.start, query.start) and tuple(request.obstacles) == query.request_obstacles
    assert len(requests[1].obstacles) > len(expected[1].obstacles)   # every second one has unseen objects


class _Timed:
    def __init__(self, q, qd=None, qdd=None):
        self.q, self.qd = q, np.zeros_like(q) if qd is None else qd
        self.qdd = np.zeros_like(q) if qdd is None else qdd


def test_the_recheck_rejects_a_collision_between_waypoints_and_a_limit():
    panda = panda_model()
    goal = READY.copy()
    goal[0] = 1.2
    line = np.stack([READY, goal])         # the first joint turns 1.2 rad
    free = PandaRecheck(())
    assert free.verdict(_Timed(line), READY, goal=goal).sound
    # a small ball where the hand passes half way (the first joint at 0.6 rad): clear of both ends
    ball = Sphere((0.2534, 0.1734, 0.5903), 0.03)
    recheck = PandaRecheck((ball,))
    assert not any(recheck.collides(q) for q in line) and len(recheck.dense(line)) > 20
    verdict = recheck.verdict(_Timed(line), READY, goal=goal)
    assert not verdict.sound and "collision" in verdict.reason
    fast = np.tile(panda.max_velocity * 1.01, (4, 1))
    assert free.verdict(_Timed(line, qd=fast), READY, goal=goal).reason == "velocity limits"
    assert free.verdict(_Timed(line), READY, goal=READY).reason == "goal"
