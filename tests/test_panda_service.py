"""The Panda through a real uvicorn server (conftest) with a tiny random 7-DOF checkpoint, among
three boxes (ARCHITECTURE.md §7): joint goals and pose goals for the hand, every returned valid
trajectory re-checked here with Pinocchio and Coal directly (every waypoint and 1 cm
sub-steps, self-collision included), the hand's pose by Pinocchio's forward kinematics, the
rejected ones named, NO_IK_SOLUTION with MoveIt's error code, and the 422s of pose goals.

A random network samples little that is valid by itself; the requests ask for `fallback: auto`
and `min_valid` 2, so that RRT-Connect's paths through the same finish give valid ones too."""
from __future__ import annotations

import httpx
import numpy as np
import pinocchio as pin
import pytest

from flowmp_client import Box, FlowMPClient, GoalPose, PlanStatus
from flowmp.bench.panda_recheck import PandaRecheck
from flowmp.models.panda import panda_model
from flowmp.models.panda_ik import pose_errors
from flowmp.models.scenes import Box as SceneBox

from .conftest import TINY_MODEL_ID, TINY_PANDA_ID, run_server, tiny_settings, write_tiny_checkpoint, \
    write_tiny_panda_checkpoint

PANDA = panda_model()
READY = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
GOAL = [1.1, 0.35, 0.0, -1.7, 0.0, 2.0, 0.785]   # the straight joint-space line hits the pillar
BOXES = [((0.45, 0.25, 0.35), (0.08, 0.08, 0.7)),  # a pillar between start and goal
         ((0.55, 0.0, 0.1), (0.3, 0.7, 0.04)),     # a low shelf board in front
         ((-0.4, -0.3, 0.4), (0.2, 0.2, 0.2))]     # a box behind
OBSTACLES = [{"type": "box", "center": list(c), "size": list(s)} for c, s in BOXES]
BODY = {"robot": "panda", "start": READY, "goal": GOAL, "obstacles": OBSTACLES, "num_trajectories": 6, "length": 48,
        "seed": 1, "min_valid": 2, "fallback": "auto", "return": "all"}
REASONS = ["collision", "limits", "workspace", "endpoints"]
COVERAGE = 2e-3     # m: the spheres hold every link vertex, its surface to within 1.5 mm


@pytest.fixture(scope="module")
def panda_server(tmp_path_factory):
    directory = tmp_path_factory.mktemp("panda_checkpoints")
    write_tiny_checkpoint(directory)
    write_tiny_panda_checkpoint(directory)
    with run_server(tiny_settings(directory)) as running:
        yield running


@pytest.fixture(scope="module")
def http(panda_server):
    with httpx.Client(base_url=panda_server.base_url, timeout=120.0) as client:
        yield client


class World(PandaRecheck):
    """The arm and the boxes in one Pinocchio GeometryModel (the benchmark's re-check, built from
    the arm's solid geometry with the SRDF's self pairs and every (arm geometry, box) pair), and
    Coal's distance to the boxes."""

    def __init__(self, boxes):
        super().__init__([SceneBox(tuple(center), tuple(size)) for center, size in boxes])
        arm = PANDA.solid_model.ngeoms
        self.world_pairs = [i for i, p in enumerate(self.geometry.collisionPairs) if p.second >= arm]

    def distance(self, q) -> float:
        """Coal's smallest distance from the arm to a box at configuration q."""
        pin.computeDistances(PANDA.model, self.data, self.geometry, self.geometry_data, q)
        return min(self.geometry_data.distanceResults[i].min_distance for i in self.world_pairs)


WORLD = World(BOXES)


def assert_sound(traj, start, goal=None) -> None:
    """Re-check a valid trajectory: ends, joint limits, velocity and acceleration limits, free
    at every waypoint and sub-step, and its min_clearance no more than Coal's distance."""
    q, qd, qdd = (np.asarray(getattr(traj, k), dtype=float) for k in ("q", "qd", "qdd"))
    assert traj.valid and traj.collision_free and traj.within_limits and q.shape[1] == 7
    np.testing.assert_allclose(q[0], start, atol=1e-6)
    if goal is not None:
        np.testing.assert_allclose(q[-1], goal, atol=1e-6)
    assert np.all(q >= PANDA.lower - 1e-9) and np.all(q <= PANDA.upper + 1e-9)
    assert np.all(np.abs(qd) <= PANDA.max_velocity * (1 + 1e-6))
    assert np.all(np.abs(qdd) <= PANDA.max_acceleration * (1 + 1e-6))
    dense = WORLD.dense(q)
    assert len(dense) >= len(q)
    hits = [i for i, c in enumerate(dense) if WORLD.collides(c)]
    assert not hits, f"configuration {hits[0]} of {len(dense)} collides"
    assert traj.min_clearance <= min(WORLD.distance(c) for c in q) + COVERAGE


def assert_rejected_for_a_reason(traj) -> None:
    reasons = [getattr(r, "value", r) for r in traj.rejected_by]
    assert reasons and reasons == sorted(set(reasons), key=REASONS.index)
    assert ("collision" in reasons) == (not traj.collision_free)


def test_models_lists_the_panda(http):
    assert http.get("/health").json()["status"] == "ok"
    cards = {m["id"]: m for m in http.get("/models").json()["models"]}
    assert set(cards) == {TINY_MODEL_ID, TINY_PANDA_ID}
    assert cards[TINY_PANDA_ID]["robot"] == "panda" and cards[TINY_PANDA_ID]["network"]["dof"] == 7


def test_the_recheck_sees_the_boxes_and_the_arm_itself():
    assert not WORLD.collides(np.array(READY)) and not WORLD.collides(np.array(GOAL))
    line = WORLD.dense(np.linspace(READY, GOAL, 48))
    assert any(WORLD.collides(c) for c in line)  # through the pillar
    folded = np.array([0.79, -0.81, -2.66, -3.02, 1.82, 3.42, 0.62])  # within the limits: link 7 and hand on the base
    assert PANDA.self_collisions(folded) and WORLD.collides(folded)


def test_joint_goal_every_valid_trajectory_rechecked(http):
    answer = http.post("/plan", json=BODY).json()
    assert answer["status"] == "SUCCESS" and answer["error_code"] == {"val": 1}
    assert answer["model"]["id"] == TINY_PANDA_ID and answer["timing_ms"]["ik"] == 0
    assert 2 <= answer["num_valid"] and len(answer["trajectories"]) == answer["num_sampled"] >= 6
    assert answer["best"] == 0 and answer["trajectories"][0]["valid"]
    for t in answer["trajectories"]:
        traj = type("Traj", (), t)
        if t["valid"]:
            assert_sound(traj, READY, GOAL)
        else:
            assert_rejected_for_a_reason(traj)
    assert all(len(t["q"]) == 48 for t in answer["trajectories"])
    # the Pinocchio model's own joint names, in q's column order
    assert all(t["joint_names"] == list(PANDA.model.names[1:]) == [f"panda_joint{i}" for i in range(1, 8)]
               for t in answer["trajectories"])


def test_pose_goal_through_the_client_with_numpy(panda_server):
    position, orientation = (np.array(v) for v in _goal_hand())
    obstacles = [Box(np.array(c), np.array(s)) for c, s in BOXES[:2]] + [
        {"type": "box", "center": np.array(BOXES[2][0]), "size": np.array(BOXES[2][1])}]
    with FlowMPClient(panda_server.base_url, timeout=120) as client:
        result = client.plan(robot="panda", start=np.array(READY), obstacles=obstacles, num_trajectories=6,
                             goal_pose=GoalPose(position, orientation, tolerance_position=2e-3,
                                                tolerance_orientation=0.02),
                             length=48, seed=2, min_valid=2, return_="all")
    assert result.status is PlanStatus.SUCCESS and result.error_code.val == 1 and result.num_valid >= 2
    assert result.timing_ms.ik is not None and result.timing_ms.ik > 0
    field_ends = {tuple(np.round(t.q[-1], 6)) for t in result.trajectories if t.source == "field"}
    assert 1 <= len(field_ends) <= 3  # the batch shared between at most three IK solutions
    for traj in result.trajectories:
        if not traj.valid:
            assert_rejected_for_a_reason(traj)
            continue
        assert_sound(traj, READY)
        position_error, orientation_error = pose_errors(traj.q[-1:], position, orientation)
        assert position_error[0] <= 2e-3 + 1e-6 and orientation_error[0] <= 0.02 + 1e-6


def _goal_hand():
    from flowmp.models.panda_ik import hand_pose
    return hand_pose(np.array(GOAL))


def test_unreachable_pose_answers_no_ik_solution(http, panda_server):
    pose = {"position": [1.5, 0.0, 0.5], "orientation": [1.0, 0.0, 0.0, 0.0]}
    body = {k: v for k, v in BODY.items() if k != "goal"} | {"goal_pose": pose}
    answer = http.post("/plan", json=body).json()
    assert answer["status"] == "NO_IK_SOLUTION" and answer["error_code"] == {"val": -31}
    assert answer["trajectories"] == [] and answer["best"] is None and answer["num_sampled"] == 0
    assert answer["timing_ms"]["ik"] > 0 and answer["timing_ms"]["sampling"] == 0
    with FlowMPClient(panda_server.base_url, timeout=120) as client:
        result = client.plan(robot="panda", start=READY, goal_pose=pose, seed=0)
    assert result.status is PlanStatus.NO_IK_SOLUTION and result.error_code.val == -31 and not result.succeeded


_POSE = {"position": [0.4, 0.1, 0.5], "orientation": [1.0, 0.0, 0.0, 0.0]}
POSE_422 = [  # (body change, field the answer must name)
    ({"robot": "point_mass_2d", "model": TINY_MODEL_ID, "start": [0.0, 0.0], "goal": None, "obstacles": [],
      "goal_pose": _POSE}, "goal_pose"),
    ({"goal_pose": _POSE}, "goal_pose"),
    ({"goal": None}, "goal"),
    ({"goal": None, "goal_pose": {**_POSE, "position": [0.4, 0.1]}}, "goal_pose.position"),
    ({"goal": None, "goal_pose": {**_POSE, "orientation": [1.0, 0.0, 0.0, 0.5]}}, "goal_pose.orientation"),
    ({"goal": None, "goal_pose": {**_POSE, "tolerance": {"position": 0.0}}}, "goal_pose.tolerance.position"),
    ({"goal": None, "goal_pose": {**_POSE, "tolerance": {"orientation": 4.0}}}, "goal_pose.tolerance.orientation"),
    ({"goal": None, "goal_pose": {**_POSE, "frame": "world"}}, "goal_pose.frame"),
    ({"goal": [0.0] * 6}, "goal"),
]


@pytest.mark.parametrize("change, field", POSE_422, ids=[f for _, f in POSE_422])
def test_pose_goal_bad_input_names_the_field(http, change, field):
    body = {k: v for k, v in {**BODY, **change}.items() if v is not None}
    response = http.post("/plan", json=body)
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["field"] == field and response.json()["detail"][0]["reason"]


def test_every_status_has_its_moveit_error_code():
    from typing import get_args

    from flowmp.models.requests import PlanStatus as CoreStatus
    from flowmp.service.moveit import MOVEIT_ERROR_CODES
    from flowmp.service.schemas import PlanStatusOut
    assert list(get_args(PlanStatusOut)) == [s.value for s in CoreStatus] == [s.value for s in PlanStatus]
    assert set(MOVEIT_ERROR_CODES) == set(get_args(PlanStatusOut))
    assert MOVEIT_ERROR_CODES["SUCCESS"] == 1 and MOVEIT_ERROR_CODES["NO_IK_SOLUTION"] == -31
