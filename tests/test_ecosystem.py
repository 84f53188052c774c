"""The robotics ecosystem's words through a real server (conftest): joint names, jerk and the
spline on every trajectory, the client's trajectory_msgs/JointTrajectory dict and its
evaluation between waypoints, fixed-rate output (`dt`), discovery (GET /robots, GET /scenes)
and MoveIt's error codes, planning time and request names."""
from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from scipy.interpolate import BSpline

from flowmp_client import FlowMPClient, PlanStatus, RejectedError
from flowmp_client.ros import duration_msg
from flowmp.models.limits import check_limits
from flowmp.models.robots import get_robot, robot_names
from flowmp.models.scenes import load_scene, scene_names

from .conftest import TINY_MODEL_ID
from .test_service import BODY, GOAL, ROBOT, START, assert_sound, scene_tensors

# trajectory_msgs/JointTrajectory and JointTrajectoryPoint (ROS 2), builtin_interfaces/Duration
JOINT_TRAJECTORY_FIELDS = {"header", "joint_names", "points"}
POINT_FIELDS = {"positions", "velocities", "accelerations", "effort", "time_from_start"}
DURATION_FIELDS = {"sec", "nanosec"}


@pytest.fixture(scope="module")
def http(base_url):
    with httpx.Client(base_url=base_url, timeout=60.0) as client:
        yield client


@pytest.fixture(scope="module")
def client(base_url):
    with FlowMPClient(base_url, timeout=60.0) as c:
        yield c


@pytest.fixture(scope="module")
def planned(client):
    result = client.plan(**{k: v for k, v in BODY.items() if k != "return"}, return_mode="all")
    assert result.trajectories
    return result


def _seconds(stamp: dict) -> float:
    return stamp["sec"] + stamp["nanosec"] * 1e-9


# --- 1. joint names, jerk, the spline ------------------------------------------------------

def test_every_trajectory_names_its_joints_and_carries_its_jerk(http):
    answer = http.post("/plan", json={**BODY, "return": "all"}).json()
    assert answer["trajectories"]
    for t in answer["trajectories"]:
        assert t["joint_names"] == ["x", "y"] == list(ROBOT.joint_names)
        qddd = np.asarray(t["qddd"], dtype=float)
        assert qddd.shape == np.asarray(t["q"]).shape
        spline = t["spline"]
        assert spline["degree"] == 5 and len(spline["knots"]) == len(spline["control_points"]) + 6


def test_at_time_is_the_services_spline(planned):
    for traj in planned.trajectories:
        T = traj.duration
        at_waypoints = traj.at_time(traj.t)
        for mine, theirs in ((at_waypoints.q, traj.q), (at_waypoints.qd, traj.qd), (at_waypoints.qdd, traj.qdd),
                             (at_waypoints.qddd, traj.qddd)):
            scale = max(1.0, float(np.abs(theirs).max()))
            np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-9 * scale)
        # between waypoints: the same curve scipy evaluates from the same knots and control points
        between = 0.5 * (traj.t[1:] + traj.t[:-1])
        curve = BSpline(traj.spline.knots, traj.spline.control_points, traj.spline.degree)
        point = traj.at_time(between)
        np.testing.assert_allclose(point.q, curve(between / T), atol=1e-12)
        np.testing.assert_allclose(point.qd, curve.derivative(1)(between / T) / T, atol=1e-9)
        np.testing.assert_allclose(point.qddd, curve.derivative(3)(between / T) / T**3, atol=1e-6)
    # a scalar time gives one state; outside [0, T] the robot rests at its ends
    best = planned.best
    one = best.at_time(0.3 * best.duration)
    assert one.q.shape == (2,) and np.ndim(one.t) == 0
    after, before = best.at_time(best.duration + 1.0), best.at_time(-1.0)
    np.testing.assert_allclose(after.q, GOAL, atol=1e-12)
    np.testing.assert_allclose(before.q, START, atol=1e-12)
    assert not np.any(after.qd) and not np.any(after.qddd) and not np.any(before.qdd)


def test_joint_trajectory_dict_follows_the_message(planned):
    traj = planned.best
    msg = json.loads(json.dumps(traj.to_joint_trajectory()))  # plain JSON values only
    assert set(msg) == JOINT_TRAJECTORY_FIELDS
    assert msg["joint_names"] == ["x", "y"]
    assert msg["header"] == {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": ""}
    assert len(msg["points"]) == len(traj.t)
    previous = -1.0
    for point, t, q, qd, qdd in zip(msg["points"], traj.t, traj.q, traj.qd, traj.qdd):
        assert set(point) == POINT_FIELDS and point["effort"] == []
        stamp = point["time_from_start"]
        assert set(stamp) == DURATION_FIELDS
        assert all(isinstance(v, int) for v in stamp.values()) and stamp["sec"] >= 0 and 0 <= stamp["nanosec"] < 10**9
        assert abs(_seconds(stamp) - t) <= 0.5e-9 and _seconds(stamp) > previous
        previous = _seconds(stamp)
        assert point["positions"] == q.tolist() and point["velocities"] == qd.tolist()
        assert point["accelerations"] == qdd.tolist()
    assert abs(_seconds(msg["points"][-1]["time_from_start"]) - traj.duration) <= 0.5e-9


def test_joint_trajectory_at_a_rate_is_evaluated_on_the_spline(planned):
    traj = planned.best
    dt = 0.02
    msg = traj.to_joint_trajectory(dt=dt, joint_names=["a", "b"], frame_id="base")
    times = np.array([_seconds(p["time_from_start"]) for p in msg["points"]])
    assert msg["joint_names"] == ["a", "b"] and msg["header"]["frame_id"] == "base"
    assert abs(times[-1] - traj.duration) <= 0.5e-9 and times[0] == 0.0
    np.testing.assert_allclose(np.diff(times)[:-1], dt, atol=1e-9)
    assert 0 < times[-1] - times[-2] <= dt + 1e-9
    np.testing.assert_allclose([p["positions"] for p in msg["points"]], traj.at_time(times).q, atol=1e-9)


def test_duration_message_time_arithmetic():
    assert duration_msg(0.0) == {"sec": 0, "nanosec": 0}
    assert duration_msg(0.5) == {"sec": 0, "nanosec": 500_000_000}
    assert duration_msg(3.000000001) == {"sec": 3, "nanosec": 1}
    assert duration_msg(1.9999999999) == {"sec": 2, "nanosec": 0}  # rounds to the nanosecond, carries
    assert duration_msg(12.25) == {"sec": 12, "nanosec": 250_000_000}
    with pytest.raises(ValueError):
        duration_msg(-0.1)


# --- 2. fixed-rate output --------------------------------------------------------------------

def test_fixed_rate_every_point_on_the_grid_and_rechecked(client):
    dt = 0.01
    result = client.plan(robot="point_mass_2d", scene="simple2d", start=START, goal=GOAL, num_trajectories=8, seed=1,
                         dt=dt, return_mode="all")
    assert result.status is PlanStatus.SUCCESS and result.num_valid >= 1
    lim = ROBOT
    for traj in result.trajectories:
        steps = round(traj.duration / dt)
        assert abs(traj.duration - steps * dt) <= 1e-9 and len(traj.t) == steps + 1 > 64
        np.testing.assert_allclose(np.diff(traj.t), dt, atol=1e-9)
        assert traj.t[0] == 0.0 and traj.t[-1] == pytest.approx(traj.duration, abs=1e-12)
        if not traj.valid:
            continue
        assert_sound(traj, START, GOAL, scene_tensors())
        # Ruckig, independently, over every segment of the returned points at that rate
        report = check_limits(traj.q, traj.qd, traj.qdd, dt, lim.max_velocity, lim.max_acceleration, lim.max_jerk)
        assert report.within_limits.all()
        # the points are the spline's at their times
        np.testing.assert_allclose(traj.at_time(traj.t).q, traj.q, atol=1e-9)


@pytest.mark.parametrize("change, field", [
    ({"dt": 0.01, "length": 32}, "dt"),             # one or the other
    ({"dt": 1e-5}, "dt"),                           # under 10 kHz
    ({"dt": 0.001, "duration": 100.0}, "dt"),       # 25 x 100,001 points: refused before planning
    ({"dt": 1e-4, "num_trajectories": 256}, "dt"),  # too many points once the durations are known
])
def test_fixed_rate_too_fine_for_the_answer_names_dt(http, change, field):
    response = http.post("/plan", json={**BODY, **change})
    assert response.status_code == 422, response.text
    item = response.json()["detail"][0]
    assert item["field"] == field and item["reason"]


# --- 3. discovery ----------------------------------------------------------------------------

def test_robots_describe_what_exists(client, http):
    robots = {r.name: r for r in client.robots()}
    assert sorted(robots) == robot_names()
    for name, info in robots.items():
        robot = get_robot(name)
        assert info.dof == robot.dof and list(info.joint_names) == list(robot.joint_names)
        np.testing.assert_array_equal(info.position_bounds["lower"], robot.lower)
        np.testing.assert_array_equal(info.position_bounds["upper"], robot.upper)
        for key, values in (("velocity", robot.max_velocity), ("acceleration", robot.max_acceleration),
                            ("jerk", robot.max_jerk)):
            np.testing.assert_array_equal(info.default_limits[key], values)
    point, panda = robots["point_mass_2d"], robots["panda"]
    assert point.collision["kind"] == "sphere" and point.collision["radius"] == 0.01 and point.units["position"] == "m"
    assert point.models == [TINY_MODEL_ID] and point.default_model == TINY_MODEL_ID and not point.goal_pose
    assert panda.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8)) and panda.goal_pose
    assert panda.collision["kind"] == "meshes" and panda.collision["self_collision_pairs"] > 0
    assert "panda_hand" in panda.collision["links"] and panda.units["velocity"] == "rad/s"
    assert panda.models == [] and panda.default_model is None and panda.workspace_dimension == 3
    # the request schema names the same robots
    description = http.get("/openapi.json").json()["components"]["schemas"]["PlanRequestIn"]["properties"]["robot"]
    assert all(name in description["description"] for name in robot_names())


def test_scenes_list_their_obstacles_and_models(client):
    scenes = {s.name: s for s in client.scenes()}
    assert sorted(scenes) == scene_names()
    for name, info in scenes.items():
        scene = load_scene(name)
        assert info.dimension == scene.dim and info.obstacles == [o.to_dict() for o in scene.obstacles]
        assert len(info.extra_obstacles) == len(scene.extra_obstacles)
        assert info.models == ([TINY_MODEL_ID] if name == "simple2d" else [])
        assert ("point_mass_2d" in info.robots) == (scene.dim == 2)
    # what GET /scenes lists is what a request naming the scene plans around
    simple = scenes["simple2d"]
    result = client.plan(robot="point_mass_2d", start=START, goal=GOAL, obstacles=simple.obstacles,
                         num_trajectories=4, seed=3)
    named = client.plan(robot="point_mass_2d", scene="simple2d", start=START, goal=GOAL, num_trajectories=4, seed=3)
    assert result.num_valid == named.num_valid
    if result.best is not None:  # the scene's obstacles are polished against its distance grid: ~1e-6 apart
        np.testing.assert_allclose(result.best.q, named.best.q, atol=1e-4)


# --- 4. MoveIt's words -----------------------------------------------------------------------

def test_error_code_and_planning_time(http, client):
    answer = http.post("/plan", json=BODY).json()
    assert answer["status"] == "SUCCESS" and answer["error_code"] == {"val": 1}
    assert answer["planning_time"] == pytest.approx(answer["timing_ms"]["total"] / 1e3, rel=1e-12)
    assert 0 < answer["planning_time"] < 60
    failed = client.plan(**{**BODY, "start": [0.0, -1.2]})
    assert failed.error_code.val == -26 and failed.status is PlanStatus.START_OUT_OF_LIMITS  # START_STATE_INVALID
    timed_out = http.post("/plan", json={**BODY, "allowed_planning_time": 1e-4}).json()
    assert timed_out["status"] == "TIMED_OUT" and timed_out["error_code"] == {"val": -6}


def test_moveit_scaling_factors_are_the_limits_scales(http):
    ours = http.post("/plan", json={**BODY, "limits": {"velocity_scale": 0.5, "acceleration_scale": 0.25},
                                    "return": "all"}).json()
    theirs = http.post("/plan", json={**BODY, "max_velocity_scaling_factor": 0.5,
                                      "max_acceleration_scaling_factor": 0.25, "return": "all"}).json()
    unscaled = http.post("/plan", json={**BODY, "return": "all"}).json()
    assert [t["q"] for t in ours["trajectories"]] == [t["q"] for t in theirs["trajectories"]]
    assert [t["duration"] for t in ours["trajectories"]] == [t["duration"] for t in theirs["trajectories"]]
    assert min(t["duration"] for t in theirs["trajectories"]) > min(t["duration"] for t in unscaled["trajectories"])
    for t in theirs["trajectories"]:
        if t["valid"]:
            assert np.abs(np.asarray(t["qd"])).max() <= 0.5 * ROBOT.max_velocity[0] * (1 + 1e-6)
            assert np.abs(np.asarray(t["qdd"])).max() <= 0.25 * ROBOT.max_acceleration[0] * (1 + 1e-6)
    # MoveIt's 0 means "not set": the robot's full limits
    zero = http.post("/plan", json={**BODY, "max_velocity_scaling_factor": 0.0, "allowed_planning_time": 0.0,
                                    "return": "all"}).json()
    assert [t["duration"] for t in zero["trajectories"]] == [t["duration"] for t in unscaled["trajectories"]]


@pytest.mark.parametrize("change, field", [
    ({"max_velocity_scaling_factor": 0.5, "limits": {"velocity_scale": 0.5}}, "max_velocity_scaling_factor"),
    ({"max_acceleration_scaling_factor": 0.5, "limits": {"acceleration_scale": 0.4}},
     "max_acceleration_scaling_factor"),
    ({"allowed_planning_time": 2.0, "timeout_s": 2.0}, "allowed_planning_time"),
    ({"max_velocity_scaling_factor": 1.5}, "max_velocity_scaling_factor"),
    ({"allowed_planning_time": -1.0}, "allowed_planning_time"),
    # a scale and an explicit list of the same limit: the contract's "or", not a silent choice
    ({"max_velocity_scaling_factor": 0.5, "limits": {"max_velocity": [0.5, 0.5]}}, "max_velocity_scaling_factor"),
    ({"limits": {"acceleration_scale": 0.5, "max_acceleration": [1.0, 1.0]}}, "limits.acceleration_scale"),
    # a factor so small that no motion fits: the 422 names the name the client used
    ({"max_velocity_scaling_factor": 5e-324}, "max_velocity_scaling_factor"),
    ({"limits": {"velocity_scale": 5e-324}}, "limits.velocity_scale"),
])
def test_moveit_names_bad_input_names_the_field(http, change, field):
    response = http.post("/plan", json={**BODY, **change})
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["field"] == field


def test_a_moveit_name_at_zero_is_not_set_so_not_in_conflict(http):
    response = http.post("/plan", json={**BODY, "allowed_planning_time": 0.0, "timeout_s": 30.0,
                                        "max_velocity_scaling_factor": 0.0, "limits": {"velocity_scale": 0.5}})
    assert response.status_code == 200, response.text


def test_planning_failed_is_moveits_minus_one(client):
    """No trajectory can keep a velocity limit at a fixed duration: NO_VALID_TRAJECTORY, MoveIt's -1."""
    result = client.plan(**BODY, duration=10.0, limits={"max_velocity": [0.01, 0.01]}, polish_iterations=0,
                         fallback="never")
    assert result.status is PlanStatus.NO_VALID_TRAJECTORY and result.error_code.val == -1


def test_client_sends_the_moveit_names_and_dt(client):
    result = client.plan(**BODY, max_velocity_scaling_factor=0.5, allowed_planning_time=30.0, dt=0.05)
    assert result.succeeded and result.error_code.val == 1 and result.planning_time > 0
    for traj in result.trajectories:
        np.testing.assert_allclose(np.diff(traj.t), 0.05, atol=1e-9)
        assert np.abs(traj.qd).max() <= 0.5 * (1 + 1e-6)
    with pytest.raises(RejectedError) as info:
        client.plan(**BODY, dt=0.05, length=32)
    assert info.value.field == "dt"


def test_a_coarse_rate_is_judged_on_the_curve_not_its_few_points():
    """dt = 1 s leaves a handful of points, whose straight chords are not the motion: Coal must
    judge the curve itself (at the default length or more), so every trajectory called valid is
    free along its spline at 2000 points (the shipped dense2d card, in process)."""
    from flowmp.models.collision import CollisionChecker
    from flowmp.models.planner import plan
    from flowmp.models.registry import ModelRegistry
    from flowmp.models.requests import FallbackMode, PlanRequest, ReturnMode

    registry = ModelRegistry.from_directory(None, device="cpu")
    model = registry.select("point_mass_2d", "dense2d", None)
    checker = CollisionChecker(ROBOT, load_scene("dense2d").obstacles)
    rng = np.random.default_rng(0)
    valid, coarse = 0, 0
    for i in range(12):
        a, b, c, d = rng.uniform(-0.9, 0.9, 4)
        request = PlanRequest(robot="point_mass_2d", start=(a, b), goal=(c, d), scene="dense2d", num_trajectories=25,
                              dt=1.0, seed=i, return_mode=ReturnMode.ALL, fallback=FallbackMode.NEVER,
                              polish_iterations=0)
        result = plan(model, request)
        for traj in result.trajectories:
            coarse += len(traj.t) < 16
            if traj.valid:
                valid += 1
                s = traj.spline
                curve = BSpline(np.asarray(s.knots), np.asarray(s.control), s.degree)(np.linspace(0.0, 1.0, 2000))
                assert checker.check(curve[None]).collision_free[0]
    assert valid >= 5 and coarse >= 50       # coarse answers, and enough of them valid to mean something
