"""The shipped Panda cards through a real server (conftest's shipped_server, the project's client):
a held-out picking query in spheres3d (the `panda-spheres3d` card) and one of a scene family with
its objects in the request (the scene-agnostic `panda-random`), both to the hand's pose; every
trajectory called valid is re-checked by the benchmark's own Pinocchio + Coal re-check."""
from __future__ import annotations

import numpy as np
import pytest

from flowmp.bench.panda_recheck import PandaRecheck
from flowmp_client import FlowMPClient, GoalPose
from flowmp.models.panda_queries import panda_queries

from .conftest import shipped_cards

PANDA_CARDS = [p for p in shipped_cards() if p.stem.startswith("panda-")]
TOLERANCE = (0.005, 0.02)


def test_both_panda_cards_ship():
    assert sorted(p.stem for p in PANDA_CARDS) == ["panda-random", "panda-spheres3d"]


@pytest.mark.parametrize("scene, model", [("spheres3d", "panda-spheres3d"), ("shelf", "panda-random")])
def test_a_held_out_pick_is_planned_and_every_valid_trajectory_rechecked(shipped_server, scene, model):
    (query,) = panda_queries(scene, 1, 3_000_000, extra=False)
    with FlowMPClient(shipped_server.base_url, timeout=300) as client:
        result = client.plan(robot="panda", start=query.start,
                             goal_pose=GoalPose(query.goal_position, query.goal_orientation, *TOLERANCE),
                             scene=query.scene, obstacles=[o.to_dict() for o in query.request_obstacles] or None,
                             seed=0, return_mode="all")
    assert result.model.id == model
    valid = [t for t in result.trajectories if t.valid]
    assert result.succeeded and valid and result.num_valid == len(valid)
    recheck = PandaRecheck(query.all_obstacles)
    for traj in valid:
        verdict = recheck.verdict(traj, np.asarray(query.start), goal_pose=(query.goal_position, query.goal_orientation)
                                  + TOLERANCE)
        assert verdict.sound, verdict.reason
