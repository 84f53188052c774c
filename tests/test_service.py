"""The HTTP service against a real uvicorn server (conftest): the contract of ARCHITECTURE.md §7, every
returned trajectory re-checked here, errors with field and reason, no 5xx for any input (a 500 only for a failure of the service)."""
from __future__ import annotations

import asyncio
import json
import random
import threading
import time

import httpx
import numpy as np
import pytest
import torch

from flowmp_client import FlowMPClient, PlanStatus
from flowmp.models.robots import get_robot
from flowmp.models.scenes import ObstacleTensors, Sphere, load_scene, signed_distance
from flowmp.service.app import create_app

from . import prom
from .conftest import TINY_MODEL_ID, run_server, shipped_cards, tiny_settings, write_tiny_checkpoint

ROBOT = get_robot("point_mass_2d")
SCENE = load_scene("simple2d")
START, GOAL = [-0.9, -0.9], [0.9, 0.9]
BODY = {"robot": "point_mass_2d", "scene": "simple2d", "start": START, "goal": GOAL, "num_trajectories": 8, "seed": 1}
LIMIT_TOLERANCE = 1e-6  # relative


@pytest.fixture(scope="module")
def http(base_url):
    with httpx.Client(base_url=base_url, timeout=30.0) as client:
        yield client


def assert_sound(traj, start, goal, obstacles: ObstacleTensors, robot=ROBOT) -> None:
    """Re-check one valid trajectory independently of the service's own verdict."""
    t, q, qd, qdd = (np.asarray(a, dtype=float) for a in (traj.t, traj.q, traj.qd, traj.qdd))
    assert traj.valid and traj.collision_free and traj.within_limits
    assert q.ndim == 2 and q.shape[1] == robot.dof and t.shape == (q.shape[0],) == (qd.shape[0],) == (qdd.shape[0],)
    np.testing.assert_allclose(q[0], start, atol=1e-6)
    np.testing.assert_allclose(q[-1], goal, atol=1e-6)
    assert t[0] == 0.0 and np.all(np.diff(t) > 0) and t[-1] == pytest.approx(traj.duration, rel=1e-9)
    assert np.all(q >= robot.lower - 1e-9) and np.all(q <= robot.upper + 1e-9)
    if obstacles.count:
        clearance = signed_distance(torch.as_tensor(q, dtype=torch.float64), obstacles)
        assert float(clearance.min()) > robot.collision_radius
        assert traj.min_clearance <= float(clearance.min()) - robot.collision_radius + 1e-9
    assert np.all(np.abs(qd) <= robot.max_velocity * (1 + LIMIT_TOLERANCE))
    assert np.all(np.abs(qdd) <= robot.max_acceleration * (1 + LIMIT_TOLERANCE))


def scene_tensors(scene=SCENE, extra=()) -> ObstacleTensors:
    return ObstacleTensors.from_obstacles(tuple(scene.obstacles) + tuple(extra), scene.dim, dtype=torch.float64)


def post(http, body) -> httpx.Response:
    return http.post("/plan", json=body)


# --- service endpoints -------------------------------------------------------------------

def test_ready_once_the_models_are_loaded(http):
    response = http.get("/ready")
    assert response.status_code == 200 and response.json() == {"ready": True, "models": [TINY_MODEL_ID]}


def test_health(http):
    health = http.get("/health").json()
    assert health == {"status": "ok", "device": "cpu", "models": [TINY_MODEL_ID], "version": health["version"],
                      "ready": True, "errors": []}
    assert health["version"]


def test_models_lists_cards_without_training_history(http):
    models = http.get("/models").json()["models"]
    assert [m["id"] for m in models] == [TINY_MODEL_ID]
    card = models[0]
    assert card["robot"] == "point_mass_2d" and card["scene"] == "simple2d" and len(card["sha256"]) == 64
    assert card["recommended"]["solver"] == "euler"
    assert "history" not in card["training"]


def test_docs_and_openapi(http):
    assert http.get("/docs").status_code == 200
    spec = http.get("/openapi.json").json()
    assert {"/plan", "/health", "/models", "/robots", "/scenes", "/metrics"} <= set(spec["paths"])
    props = spec["components"]["schemas"]["PlanRequestIn"]["properties"]
    assert {"robot", "start", "goal", "goal_pose", "scene", "model", "obstacles", "num_trajectories", "length", "steps",
            "solver", "guidance", "limits", "polish_iterations", "duration", "seed", "return", "timeout_s",
            "min_valid", "fallback", "ranking", "dt", "max_velocity_scaling_factor", "max_acceleration_scaling_factor",
            "allowed_planning_time"} == set(props)


def test_metrics(http):
    http.get("/health")
    post(http, {**BODY, "robot": "nope"})
    response = http.get("/metrics")
    text = response.text
    assert response.headers["content-type"].startswith("text/plain; version=0.0.4")
    assert prom.value(text, "flowmp_http_requests_total", path="/health", method="GET", status="200") >= 1
    assert prom.value(text, "flowmp_http_requests_total", path="/plan", method="POST", status="404") >= 1
    assert prom.value(text, "flowmp_http_request_duration_seconds_bucket", path="/health", le="+Inf") >= 1
    assert prom.types(text)["flowmp_http_request_duration_seconds"] == "histogram"
    assert prom.value(text, "flowmp_models_loaded") == 1 and prom.value(text, "flowmp_ready") == 1


# --- planning ----------------------------------------------------------------------------

def test_plan_through_client_every_trajectory_rechecked(base_url):
    with FlowMPClient(base_url) as client:
        result = client.plan(robot="point_mass_2d", scene="simple2d", start=START, goal=GOAL,
                             num_trajectories=8, seed=1)
    assert result.status is PlanStatus.SUCCESS and result.succeeded
    assert result.num_sampled == 8 and 1 <= result.num_valid == len(result.trajectories) <= 8
    assert result.best_index == 0 and result.best is result.trajectories[0]
    costs = [t.cost for t in result.trajectories]
    assert costs == sorted(costs)
    for traj in result.trajectories:
        assert traj.q.shape == (64, 2)
        assert_sound(traj, START, GOAL, scene_tensors())
    assert result.model.id == TINY_MODEL_ID and result.model.scene == "simple2d"
    assert result.timing_ms.total >= result.timing_ms.sampling > 0
    assert result.request_id


def test_request_obstacles_are_avoided_too(base_url):
    extra = Sphere((0.0, 0.0), 0.15)
    with FlowMPClient(base_url) as client:
        result = client.plan(robot="point_mass_2d", scene="simple2d", start=START, goal=GOAL, num_trajectories=8,
                             seed=2, obstacles=[{"type": "sphere", "center": [0.0, 0.0], "radius": 0.15}], length=32)
    for traj in result.trajectories:
        assert traj.q.shape == (32, 2)
        assert_sound(traj, START, GOAL, scene_tensors(extra=[extra]))


def test_timing_reports_each_stage_once(http):
    timing = post(http, {**BODY, "polish_iterations": 20}).json()["timing_ms"]
    assert set(timing) == {"sampling", "polish", "smoothing", "verification", "timing", "collision", "limits",
                           "fallback", "ik", "total"}
    assert timing["ik"] == 0  # a goal configuration: no inverse kinematics
    assert timing["sampling"] > 0 and timing["polish"] > 0 and timing["verification"] > 0
    assert timing["sampling"] + timing["polish"] + timing["smoothing"] + timing["verification"] <= timing["total"]
    # the parts of verification are inside it
    assert 0 < timing["timing"] and 0 < timing["collision"]
    assert timing["timing"] + timing["collision"] + timing["limits"] <= timing["verification"]
    metrics = http.get("/metrics").text
    for stage in ("sampling", "polish", "smoothing", "verification", "timing", "collision", "limits", "fallback",
                  "total", "validation", "serialisation"):
        assert prom.value(metrics, "flowmp_plan_stage_milliseconds_total", stage=stage) is not None
    assert prom.value(metrics, "flowmp_plan_stage_milliseconds_total", stage="serialisation") > 0
    # and one histogram per stage: each plan observed once in sampling, total, ...
    for stage in ("queue", "sampling", "polish", "verification", "total"):
        assert prom.value(metrics, "flowmp_plan_stage_seconds_count", stage=stage) >= 1


def test_same_request_and_seed_same_answer(http):
    first, second = post(http, BODY).json(), post(http, BODY).json()
    for answer in (first, second):
        answer.pop("request_id"), answer.pop("timing_ms"), answer.pop("planning_time")
    assert first == second


def test_return_all_and_best(http):
    everything = post(http, {**BODY, "return": "all"}).json()
    assert len(everything["trajectories"]) == everything["num_sampled"] == 8
    assert [t["valid"] for t in everything["trajectories"]] == sorted((t["valid"] for t in everything["trajectories"]),
                                                                       reverse=True)
    best = post(http, {**BODY, "return": "best"}).json()
    assert len(best["trajectories"]) == 1 and best["best"] == 0
    assert best["trajectories"][0] == everything["trajectories"][0]


def test_rejected_by_on_every_trajectory(http):
    """The wire's rejected_by: a list on every trajectory, empty exactly when valid, drawn from
    the four reasons in their fixed order; a fixed duration at a tiny velocity limit makes
    every trajectory say "limits"."""
    order = ["collision", "limits", "workspace", "endpoints"]
    field_alone = {**BODY, "return": "all", "fallback": "never"}  # the fallback would add its own trajectories
    for body, all_rejected in ((field_alone, False),
                               ({**field_alone, "duration": 10.0, "limits": {"max_velocity": [0.01, 0.01]}}, True)):
        answer = post(http, body).json()
        assert len(answer["trajectories"]) == answer["num_sampled"] == 8
        for t in answer["trajectories"]:
            reasons = t["rejected_by"]
            assert isinstance(reasons, list) and (reasons == []) == t["valid"]
            assert reasons == sorted(set(reasons), key=order.index)
            assert ("collision" in reasons) == (not t["collision_free"])
        if all_rejected:
            assert answer["num_valid"] == 0 and all("limits" in t["rejected_by"] for t in answer["trajectories"])
        else:
            assert answer["num_valid"] >= 1


def test_wire_rejections_match_the_core():
    from typing import get_args

    from flowmp.models.verify import Rejection
    from flowmp.service.schemas import RejectionOut
    assert list(get_args(RejectionOut)) == [r.value for r in Rejection]


@pytest.mark.parametrize("change, status", [
    ({"start": [-0.4338, 0.3335]}, "START_IN_COLLISION"),
    ({"goal": [1.5, 0.0]}, "GOAL_OUT_OF_LIMITS"),
    ({"start": [0.0, -1.2]}, "START_OUT_OF_LIMITS"),
    ({"goal": [0.0, 0.0], "obstacles": [{"type": "box", "center": [0.0, 0.0], "size": [0.2, 0.2]}]},
     "GOAL_IN_COLLISION"),
])
def test_endpoint_problems_answered_before_sampling(http, change, status):
    response = post(http, {**BODY, **change})
    assert response.status_code == 200
    answer = response.json()
    assert answer["status"] == status and answer["trajectories"] == [] and answer["best"] is None
    assert answer["num_sampled"] == 0
    assert answer["error_code"] == {"val": {"START_IN_COLLISION": -10, "GOAL_IN_COLLISION": -12, "START_OUT_OF_LIMITS": -26,
                                            "GOAL_OUT_OF_LIMITS": -27}[status]}  # moveit_msgs/MoveItErrorCodes


def test_timeout_answers_timed_out(http):
    answer = post(http, {**BODY, "timeout_s": 1e-4}).json()
    assert answer["status"] == "TIMED_OUT" and answer["trajectories"] == [] and answer["best"] is None


def test_health_stays_responsive_while_planning(http, base_url):
    heavy = {**BODY, "num_trajectories": 64, "length": 128, "steps": 20, "polish_iterations": 60}
    done = threading.Event()

    def plan() -> None:
        with httpx.Client(base_url=base_url, timeout=60) as client:
            client.post("/plan", json=heavy)
        done.set()

    worker = threading.Thread(target=plan)
    worker.start()
    time.sleep(0.05)
    latencies = []
    while not done.is_set() and len(latencies) < 20:
        t0 = time.perf_counter()
        assert http.get("/health").status_code == 200
        latencies.append(time.perf_counter() - t0)
        time.sleep(0.02)
    worker.join()
    assert latencies and max(latencies) < 0.5


# --- bad input -------------------------------------------------------------------------

_SPHERE = {"type": "sphere", "center": [0.5, 0.0], "radius": 0.05}
_BOX = {"type": "box", "center": [0.0, 0.5], "size": [0.1, 0.1]}
_CYLINDER = {"type": "cylinder", "center": [0.0, 0.0, 0.0], "radius": 0.1, "length": 0.2}

BAD_INPUTS = [  # (body change, status, field the answer must name)
    ({"start": [0.0, 0.0, 0.0]}, 422, "start"),
    ({"goal": [0.5]}, 422, "goal"),
    ({"start": ["a", 0.0]}, 422, "start[0]"),
    ({"start": [True, 0.0]}, 422, "start[0]"),
    ({"start": "0,0"}, 422, "start"),
    ({"robot": "unicycle"}, 404, "robot"),
    ({"scene": "atlantis"}, 404, "scene"),
    ({"scene": "./simple2d"}, 404, "scene"),  # scene names are names, never file paths
    ({"scene": "../x"}, 404, "scene"),
    ({"scene": "/etc/passwd"}, 404, "scene"),
    ({"scene": "simple2d.json"}, 404, "scene"),
    ({"model": "no_such_model"}, 404, "model"),
    ({"robot": "point_mass_3d", "scene": None, "start": [0, 0, 0], "goal": [0.5, 0.5, 0.5]}, 404, "robot"),
    ({"scene": "spheres3d"}, 422, "scene"),
    ({"num_trajectories": 0}, 422, "num_trajectories"),
    ({"num_trajectories": 300}, 422, "num_trajectories"),
    ({"num_trajectories": 8.0}, 422, "num_trajectories"),
    ({"length": 5}, 422, "length"),
    ({"length": 2000}, 422, "length"),
    ({"steps": 0}, 422, "steps"),
    ({"steps": 201}, 422, "steps"),
    ({"polish_iterations": 501}, 422, "polish_iterations"),
    ({"polish_iterations": -1}, 422, "polish_iterations"),
    ({"solver": "leapfrog"}, 422, "solver"),
    ({"return": "some"}, 422, "return"),
    ({"guidance": {"collision": -1.0}}, 422, "guidance.collision"),
    ({"guidance": {"smoothness": 1e6}}, 422, "guidance.smoothness"),
    ({"guidance": {"gravity": 1.0}}, 422, "guidance.gravity"),
    ({"limits": {"velocity_scale": 0.0}}, 422, "limits.velocity_scale"),
    ({"limits": {"jerk_scale": 1.5}}, 422, "limits.jerk_scale"),
    ({"limits": {"max_velocity": [1.0, 1.0, 1.0]}}, 422, "limits.max_velocity"),
    ({"limits": {"max_velocity": [1.0, -1.0]}}, 422, "limits.max_velocity[1]"),
    ({"duration": 0.0}, 422, "duration"),
    ({"timeout_s": -1.0}, 422, "timeout_s"),
    ({"seed": -1}, 422, "seed"),
    ({"seed": 2**70}, 422, "seed"),
    ({"bogus": 1}, 422, "bogus"),
    ({"return_mode": "all"}, 422, "return_mode"),
    ({"obstacles": [{"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 0.1}]}, 422, "obstacles[0].center"),
    ({"obstacles": [{"type": "sphere", "center": [0.0, 0.0], "radius": -0.1}]}, 422, "obstacles[0].radius"),
    ({"obstacles": [{"type": "box", "center": [0.0, 0.0], "size": [0.1]}]}, 422, "obstacles[0]"),
    ({"obstacles": [{"type": "cube", "center": [0.0, 0.0], "size": [0.1, 0.1]}]}, 422, "obstacles[0]"),
    ({"obstacles": [{"type": "sphere", "center": [0.0, 0.0]}]}, 422, "obstacles[0].radius"),
    # orientations and cylinders: the wire checks their form, resolve that they are 3-D (the robot's workspace)
    ({"obstacles": [_SPHERE, _BOX, {**_BOX, "orientation": [0.0, 0.0, 0.0, 1.0]}]}, 422, "obstacles[2].orientation"),
    ({"obstacles": [{**_CYLINDER, "center": [0.0, 0.0]}]}, 422, "obstacles[0].type"),
    ({"obstacles": [_CYLINDER]}, 422, "obstacles[0].type"),
    ({"obstacles": [{**_CYLINDER, "radius": -0.1}]}, 422, "obstacles[0].radius"),
    ({"obstacles": [{**_CYLINDER, "length": 0.0}]}, 422, "obstacles[0].length"),
    ({"obstacles": [{k: v for k, v in _CYLINDER.items() if k != "length"}]}, 422, "obstacles[0].length"),
    ({"obstacles": [{**_CYLINDER, "orientation": [0.0, 0.0, 1.0]}]}, 422, "obstacles[0].orientation"),
    ({"obstacles": [{**_BOX, "orientation": [0.0, 0.0, 0.0, 0.0]}]}, 422, "obstacles[0].orientation"),
    ({"obstacles": [{**_BOX, "orientation": [0.0, 0.0, 0.0, 1.01]}]}, 422, "obstacles[0].orientation"),
    ({"obstacles": [{**_BOX, "orientation": [0.0, 0.0, 0.0, "1"]}]}, 422, "obstacles[0].orientation[3]"),
    ({"obstacles": [{**_SPHERE, "orientation": [0.0, 0.0, 0.0, 1.0]}]}, 422, "obstacles[0].orientation"),
]


@pytest.mark.parametrize("change, status, field", BAD_INPUTS, ids=[f"{s}-{f}" for _, s, f in BAD_INPUTS])
def test_bad_input_names_field_and_reason(http, change, status, field):
    body = {k: v for k, v in {**BODY, **change}.items() if v is not None}
    response = post(http, body)
    assert response.status_code == status, response.text
    detail = response.json()["detail"]
    assert detail[0]["field"] == field and detail[0]["reason"]
    assert response.json()["request_id"] == response.headers["x-request-id"]


@pytest.mark.parametrize("change", [
    {"limits": {"velocity_scale": 1e-6, "acceleration_scale": 1e-6, "jerk_scale": 1e-6}},
    {"duration": 1e5},
    {"duration": 1e-6},
    {"guidance": {"collision": 100.0, "smoothness": 100.0, "prior": 100.0, "start_fraction": 1e300}},
    {"guidance": {"collision": 0.0, "smoothness": 0.0, "prior": 0.0, "start_fraction": 0.0}},
    {"obstacles": [{"type": "sphere", "center": [1e6, -1e6], "radius": 1e6}]},
    {"obstacles": [{"type": "box", "center": [0.0, 0.5], "size": [0.1, 0.1], "orientation": None}]},
    {"limits": {"max_velocity": [1e-300, 1e300], "max_acceleration": [1e300, 1e300], "max_jerk": [1e-300, 1.0]}},
    {"start": [0.5, 0.5], "goal": [0.5, 0.5], "scene": None},
    {"seed": 2**64 - 1, "num_trajectories": 1, "length": 8, "steps": 1, "polish_iterations": 0},
])
def test_legal_extremes_never_5xx(http, change):
    body = {**BODY, "fallback": "never", **change}  # the field alone: most extremes leave nothing valid
    response = post(http, {k: v for k, v in body.items() if v is not None})
    assert response.status_code < 500, response.text
    if response.status_code == 200:
        assert response.json()["status"] in {s.value for s in PlanStatus}


def test_oriented_obstacles_map_onto_the_core():
    from flowmp.models.oriented import Cylinder
    from flowmp.models.scenes import Box
    from flowmp.service.schemas import PlanRequestIn, to_plan_request
    turned = [0.0, 0.0, 0.6, 0.8005]  # norm 1.0004: normalised
    body = {"robot": "point_mass_3d", "start": [0.0, 0.0, 0.0], "goal": [0.5, 0.5, 0.5], "obstacles": [
        {"type": "box", "center": [0.1, 0.2, 0.3], "size": [0.1, 0.2, 0.3], "orientation": turned},
        {"type": "box", "center": [0.1, 0.2, 0.3], "size": [0.1, 0.2, 0.3], "orientation": None},
        {"type": "cylinder", "center": [0.0, 0.1, 0.2], "radius": 0.05, "length": 0.4, "orientation": turned},
        {"type": "cylinder", "center": [0.0, 0.1, 0.2], "radius": 0.05, "length": 0.4}]}
    box, plain, cylinder, upright = to_plan_request(PlanRequestIn.model_validate_json(json.dumps(body))).obstacles
    assert isinstance(box, Box) and plain == Box((0.1, 0.2, 0.3), (0.1, 0.2, 0.3)) and plain.axis_aligned
    assert isinstance(cylinder, Cylinder) and upright == Cylinder((0.0, 0.1, 0.2), 0.05, 0.4)
    for o in (box, cylinder):
        np.testing.assert_allclose(o.orientation, np.array(turned) / np.linalg.norm(turned), atol=1e-15)
        assert not o.dimension_errors(3)


def test_missing_required_fields(http):
    response = post(http, {"robot": "point_mass_2d"})
    assert response.status_code == 422
    assert {d["field"] for d in response.json()["detail"]} == {"start", "goal"}


@pytest.mark.parametrize("text, field", [
    (json.dumps(BODY).replace("-0.9", "NaN", 1), "start[0]"),
    (json.dumps(BODY).replace("-0.9", "Infinity", 1), "start[0]"),
    (json.dumps(BODY).replace("-0.9", "1e999", 1), "start[0]"),
    ('{"robot": "point_mass_2d", "start": [0, 0', "body"),
    ("[1, 2, 3]", "body"),
    ("", "body"),
])
def test_raw_json_text(http, text, field):
    response = http.post("/plan", content=text, headers={"content-type": "application/json"})
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["field"] == field


def test_huge_body_413(http):
    huge = {**BODY, "obstacles": [{"type": "sphere", "center": [5.0, 5.0], "radius": 0.1}] * 30_000}
    response = post(http, huge)
    assert response.status_code == 413
    assert response.json()["detail"][0]["field"] == "body"


def test_huge_streamed_body_without_content_length_413(http):
    chunks = (b" " * 100_000 for _ in range(20))  # chunked transfer: no Content-Length
    response = http.post("/plan", content=chunks, headers={"content-type": "application/json"})
    assert response.status_code == 413


def test_unknown_route_and_method_keep_the_error_shape(http):
    missing = http.get("/nowhere")
    assert missing.status_code == 404 and missing.json()["detail"][0]["reason"]
    assert http.get("/plan").status_code == 405


def test_still_healthy_after_bad_inputs(http):
    assert http.get("/health").json()["status"] == "ok"
    text = http.get("/metrics").text
    assert prom.total(text, "flowmp_http_requests_total") > 0
    assert not any(status.startswith("5") for (name, labels) in prom.samples(text)
                   for key, status in labels if name == "flowmp_http_requests_total" and key == "status")


# --- fuzz ------------------------------------------------------------------------------

_WEIRD = [None, True, False, 0, 1, -1, 2, 7, 8, 255, 256, 257, 1024, 2**31, 2**64, 10**30, 0.0, -0.0, 1e-300,
          1e300, -1e300, 0.5, 1.0, "", "x", "rk4", "all", "sphere", [], [0.0], [0.0, 0.0], [0.0, 0.0, 0.0], [[0.0]],
          {}, {"type": "sphere"}, {"collision": 1.0}, {"velocity_scale": 0.5}, ["a", "b"], [None, None]]
_FUZZ_BASE = {**BODY, "num_trajectories": 2, "steps": 2, "polish_iterations": 0, "length": 16, "timeout_s": 2.0,
              "fallback": "never"}  # the field alone (fast); "fallback" is fuzzed like every other field
_FIELDS = list(_FUZZ_BASE) + ["obstacles", "model", "solver", "guidance", "limits", "duration", "return", "extra"]


def _random_json(rng: random.Random, depth: int = 0):
    kind = rng.randrange(7 if depth < 3 else 4)
    if kind == 0:
        return rng.choice(_WEIRD[:25])
    if kind == 1:
        return rng.uniform(-2, 2)
    if kind == 2:
        return rng.randint(-300, 300)
    if kind == 3:
        return rng.choice(["point_mass_2d", "simple2d", "sphere", "box", "NaN", "\u00e9\u4e2d", "valid"])
    if kind in (4, 5):
        return [_random_json(rng, depth + 1) for _ in range(rng.randrange(4))]
    return {rng.choice(_FIELDS): _random_json(rng, depth + 1) for _ in range(rng.randrange(5))}


def _fuzz_bodies(n: int, seed: int = 1234):
    rng = random.Random(seed)
    for i in range(n):
        if i % 4 == 0:
            yield json.dumps(_random_json(rng))
        elif i % 4 == 3:  # raw text damage
            text = json.dumps(_FUZZ_BASE)
            cut = rng.randrange(len(text))
            yield text[:cut] + rng.choice(["NaN", "}", "\x00", "-Infinity", ",,", "\"", ""]) + text[cut + 1:]
        else:
            body = dict(_FUZZ_BASE)
            for _ in range(rng.randint(1, 3)):
                key = rng.choice(_FIELDS)
                if rng.random() < 0.15:
                    body.pop(key, None)
                else:
                    body[key] = rng.choice(_WEIRD) if rng.random() < 0.7 else _random_json(rng, 1)
            yield json.dumps(body)


def test_fuzz_never_5xx(http):
    statuses = {}
    for text in _fuzz_bodies(200):
        response = http.post("/plan", content=text, headers={"content-type": "application/json"})
        assert response.status_code < 500, (text, response.text)
        assert response.headers["content-type"].startswith("application/json")
        statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
    assert statuses.get(422, 0) > 50 and http.get("/health").json()["status"] == "ok"


# --- failures of the service ------------------------------------------------------------

def test_a_failure_of_the_service_is_a_500_with_the_request_id(tiny_checkpoints, monkeypatch):
    """An untyped exception from the planner, or one escaping the app, is the service's fault:
    500 with the request id in the body (never a 4xx or 503), and the client's ServerError;
    running out of memory too (within the cost bound a plan fits: the service's failure)."""
    import flowmp.service.routers.deps as deps
    import flowmp.service.routers.plan as plan_router
    from flowmp_client import FlowMPClient, ServerError, ServiceUnavailableError

    def broken(*args, **kwargs):
        raise RuntimeError("a bug in the planner")

    def out_of_memory(*args, **kwargs):
        raise MemoryError

    body = {**BODY, "fallback": "never"}
    with run_server(tiny_settings(tiny_checkpoints, warmup=False)) as running:
        with httpx.Client(base_url=running.base_url, timeout=30.0) as http, FlowMPClient(running.base_url) as client:
            for where, name in ((deps, "plan_resolved"), (plan_router, "resolve_request")):  # in the pool; escaping
                with monkeypatch.context() as patch:
                    patch.setattr(where, name, broken)
                    response = http.post("/plan", json=body, headers={"x-request-id": f"bug-{name}"})
                    assert response.status_code == 500, response.text
                    assert response.json() == {"detail": [{
                        "field": None, "reason": f"internal error, logged as request bug-{name}; please report it",
                        "type": "internal"}], "request_id": f"bug-{name}"}
                    assert response.headers["x-request-id"] == f"bug-{name}"
                    with pytest.raises(ServerError) as info:
                        client.plan(**{k: v for k, v in body.items() if k != "return"})
                    err = info.value
                    assert err.status_code == 500 and not isinstance(err, ServiceUnavailableError)
                    assert err.request_id and err.request_id in err.reason and err.details[0]["type"] == "internal"
            with monkeypatch.context() as patch:  # a TimeoutError of the planner's own is no TIMED_OUT answer
                def library_timeout(*args, **kwargs):
                    raise TimeoutError("a socket timed out inside the planner")

                patch.setattr(deps, "plan_resolved", library_timeout)
                response = http.post("/plan", json=body, headers={"x-request-id": "timeout-bug"})
                assert response.status_code == 500 and response.json()["detail"][0]["type"] == "internal"
            with monkeypatch.context() as patch:
                patch.setattr(deps, "plan_resolved", out_of_memory)
                response = http.post("/plan", json=body, headers={"x-request-id": "oom"})
                assert response.status_code == 500 and "retry-after" not in response.headers
                detail = response.json()["detail"][0]
                assert detail["type"] == "out_of_memory" and "oom" in detail["reason"]
            assert http.post("/plan", json=body).status_code == 200  # the service itself still serves
            assert prom.value(http.get("/metrics").text, "flowmp_http_requests_total", path="/plan", method="POST",
                              status="500") == 6


# --- start-up states -------------------------------------------------------------------

def test_not_ready_answers_503_and_degraded(tiny_checkpoints):
    """Without its lifespan (httpx.ASGITransport does not run it) the app never loads: the
    state a real server is in while it loads."""
    async def scenario():
        transport = httpx.ASGITransport(app=create_app(tiny_settings(tiny_checkpoints)))
        async with httpx.AsyncClient(transport=transport, base_url="http://flowmp") as client:
            plan = await client.post("/plan", json=BODY)
            health = await client.get("/health")
            models = await client.get("/models")
            ready = await client.get("/ready")
        return plan, health, models, ready

    plan, health, models, ready = asyncio.run(scenario())
    assert ready.status_code == 503 and ready.headers["retry-after"] == "1"
    assert "loading" in ready.json()["detail"][0]["reason"]
    assert plan.status_code == 503 and plan.headers["retry-after"] == "1"
    assert plan.json()["detail"][0]["field"] is None and plan.json()["detail"][0]["reason"]
    assert health.status_code == 200
    assert health.json()["status"] == "degraded" and health.json()["ready"] is False
    assert models.status_code == 503


def test_broken_checkpoint_makes_health_degraded(tmp_path):
    write_tiny_checkpoint(tmp_path)
    broken = write_tiny_checkpoint(tmp_path, "broken_model", seed=1)
    (tmp_path / "broken_model.safetensors").write_bytes(b"not the weights the card describes")
    assert broken.exists()
    with run_server(tiny_settings(tmp_path, warmup=False)) as running:
        with httpx.Client(base_url=running.base_url) as client:
            health = client.get("/health").json()
            assert health["status"] == "degraded" and health["models"] == [TINY_MODEL_ID]
            assert any("broken_model" in e for e in health["errors"])
            assert client.post("/plan", json=BODY).status_code == 200  # the good model still serves


def test_empty_checkpoint_dir_is_degraded_and_plan_404(tmp_path):
    with run_server(tiny_settings(tmp_path)) as running:
        with httpx.Client(base_url=running.base_url) as client:
            health = client.get("/health").json()
            assert health["status"] == "degraded" and health["models"] == []
            assert client.get("/ready").status_code == 503  # nothing to plan with
            response = client.post("/plan", json=BODY)
            assert response.status_code == 404 and response.json()["detail"][0]["field"] == "robot"


# --- shipped checkpoints ---------------------------------------------------------------

def _free_pair(scene_obstacles: ObstacleTensors, dim: int, rng: np.random.Generator):
    for _ in range(10_000):
        pts = rng.uniform(-0.9, 0.9, size=(2, dim))
        if np.linalg.norm(pts[0] - pts[1]) < 1.0:
            continue
        if scene_obstacles.count == 0 or float(signed_distance(torch.as_tensor(pts), scene_obstacles).min()) > 0.05:
            return pts[0].tolist(), pts[1].tolist()
    raise AssertionError("no free start/goal pair found")


@pytest.mark.skipif(not shipped_cards(), reason="no checkpoint card in models/checkpoints yet")
def test_shipped_checkpoint_plan_through_client(shipped_server):
    rng = np.random.default_rng(0)
    with FlowMPClient(shipped_server.base_url, timeout=120) as client:
        assert client.health().ok
        cards = client.models()
        assert cards
        for card in cards:
            try:
                robot = get_robot(card.robot)
            except KeyError:
                continue  # a robot this test does not re-check (e.g. panda)
            if not robot.is_point:
                continue
            scene = None
            obstacles = ObstacleTensors.from_obstacles((), robot.dof, dtype=torch.float64)
            if card.scene and card.scene != "random":
                scene = load_scene(card.scene)
                obstacles = scene_tensors(scene)
            start, goal = _free_pair(obstacles, robot.dof, rng)
            result = client.plan(robot=robot.name, scene=scene.name if scene else None, model=card.id,
                                 start=start, goal=goal, seed=0)
            assert result.succeeded, (card.id, start, goal, result.status, result.num_valid)
            assert result.model.id == card.id
            for traj in result.trajectories:
                assert_sound(traj, start, goal, obstacles, robot)

