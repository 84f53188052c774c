"""The flowmp-client distribution against a real server: typed results, the exception tree,
the async twin, its public names, and that it stays light (no torch, nothing of the service)."""
from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys

import httpx
import numpy as np
import pytest

import flowmp_client
from flowmp_client import (APIError, AsyncFlowMPClient, Box, Cylinder, FlowMPClient, FlowMPError, FlowMPTimeout,
                           NotFoundError, PayloadTooLargeError, PlanResult, PlanStatus, ProtocolError, RejectedError,
                           Rejection, RetryPolicy, ServerError, ServiceUnavailableError, Sphere, Trajectory,
                           TransportError, UnauthorizedError, build_plan_body, obstacles_from_planning_scene)
from flowmp.service.app import create_app

from .conftest import ROOT, TINY_MODEL_ID, tiny_settings

START, GOAL = [-0.9, -0.9], [0.9, 0.9]
PLAN = {"robot": "point_mass_2d", "scene": "simple2d", "start": START, "goal": GOAL, "num_trajectories": 8, "seed": 1}


@pytest.fixture(scope="module")
def client(base_url):
    with FlowMPClient(base_url) as c:
        yield c


def test_public_names():
    assert set(flowmp_client.__all__) == {
        "__version__", "DEFAULT_BASE_URL", "FlowMPClient", "AsyncFlowMPClient", "RetryPolicy", "build_plan_body",
        "obstacles_from_planning_scene", "WireObstacle", "Sphere", "Box", "Cylinder", "GoalPose", "PlanResult", "PlanStatus", "Rejection", "Trajectory", "ModelInfo", "Timing", "Health", "ModelCard",
        "Spline", "TrajectoryPoint", "ErrorCode", "RobotInfo", "SceneInfo",
        "FlowMPError", "TransportError", "FlowMPTimeout", "ProtocolError", "APIError", "RejectedError",
        "UnauthorizedError", "NotFoundError", "PayloadTooLargeError", "ServerError", "ServiceUnavailableError"}
    for name in flowmp_client.__all__:
        assert hasattr(flowmp_client, name), name


def test_exception_tree():
    for cls in (TransportError, ProtocolError, APIError):
        assert issubclass(cls, FlowMPError)
    assert issubclass(FlowMPTimeout, TransportError) and issubclass(FlowMPTimeout, TimeoutError)
    for cls in (RejectedError, UnauthorizedError, NotFoundError, PayloadTooLargeError, ServerError):
        assert issubclass(cls, APIError)
    assert issubclass(ServiceUnavailableError, ServerError)


def test_import_does_not_pull_torch_or_the_service():
    code = ("import json, sys, flowmp_client; "
            "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'models', 'service'))))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT / "clients", capture_output=True, text=True,
                         check=True, env={"PYTHONPATH": str(ROOT / "clients"), "PATH": ""})
    assert json.loads(out.stdout) == []


def test_plan_returns_typed_result(client):
    result = client.plan(**PLAN)
    assert isinstance(result, PlanResult) and result.status is PlanStatus.SUCCESS and result.succeeded
    assert result.best_index == 0 and result.best is result.trajectories[0]
    best = result.best
    assert isinstance(best.q, np.ndarray) and best.q.shape == (64, 2) and best.q.dtype == np.float64
    assert best.qd.shape == best.qdd.shape == (64, 2) and best.t.shape == (64,) and best.dof == 2
    assert best.t[-1] == pytest.approx(best.duration)
    # the jerk channel is the timed spline's third derivative: the acceleration's rate of change
    assert best.qddd is not None and best.qddd.shape == (64, 2)
    rate = np.diff(best.qdd, axis=0) / np.diff(best.t)[:, None]
    mid = 0.5 * (best.qddd[1:] + best.qddd[:-1])
    assert np.corrcoef(rate.ravel(), mid.ravel())[0, 1] > 0.95
    assert result.num_valid == len(result.valid_trajectories) == len(result.trajectories)
    assert result.model.id == TINY_MODEL_ID and result.timing_ms.total > 0 and result.request_id


def test_timing_has_polish_and_reads_old_servers(client):
    timing = client.plan(**PLAN).timing_ms
    assert timing.polish is not None and timing.polish > 0
    assert timing.sampling + timing.polish + timing.verification <= timing.total
    old = flowmp_client.Timing.model_validate({"sampling": 3.0, "verification": 1.0, "total": 5.0})
    assert old.polish is None and old.sampling == 3.0


def test_obstacle_helpers_and_return_modes(client):
    obstacles = [Sphere((0.0, 0.0), 0.1), Box(np.array([0.5, -0.2]), (0.1, 0.1)),
                 {"type": "sphere", "center": [-0.2, 0.6], "radius": 0.05}]
    everything = client.plan(**PLAN, obstacles=obstacles, return_="all", length=16)
    assert len(everything.trajectories) == everything.num_sampled == 8
    best = client.plan(**PLAN, obstacles=obstacles, return_mode="best", length=16)
    assert len(best.trajectories) == min(1, best.num_valid)
    if best.best is not None:
        assert best.best == everything.trajectories[0]


# --- MoveIt planning scenes ----------------------------------------------------------------

S8, C8 = float(np.sin(np.pi / 8)), float(np.cos(np.pi / 8))    # 45 degrees about z
S4 = float(np.sin(np.pi / 4))                                   # 90 degrees about x: local z -> world -y
PLANNING_SCENE = {  # a moveit_msgs/PlanningScene as read from YAML
    "name": "table_top", "robot_model_name": "panda", "is_diff": False,
    "world": {"collision_objects": [
        {"id": "table", "header": {"frame_id": "panda_link0"},
         "pose": {"position": {"x": 0.5, "y": 0.0, "z": 0.2}, "orientation": {"x": 0.0, "y": 0.0, "z": S8, "w": C8}},
         "primitives": [{"type": "BOX", "dimensions": [0.8, 0.4, 0.02]}, {"type": 3, "dimensions": [0.2, 0.03]}],
         "primitive_poses": [{"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
                             # a message's default quaternion (all zeros) is the identity
                             {"position": {"x": 0.3, "y": 0.1, "z": -0.1}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 0}}],
         "operation": 0},
        {"id": "ball", "header": {"frame_id": "world"}, "primitives": [{"type": "SPHERE", "dimensions": [0.05]}],
         "primitive_poses": [{"position": {"x": 0.3, "y": -0.3, "z": 0.5}}], "operation": "ADD"},
        {"id": "bottle", "header": {"frame_id": ""}, "primitives": [{"type": "cylinder", "dimensions": [0.3, 0.04]}],
         "primitive_poses": [{"position": {"x": 0.6, "y": 0.3, "z": 0.15},
                              "orientation": {"x": S4, "y": 0.0, "z": 0.0, "w": S4}}]},
        {"id": "gone", "header": {"frame_id": "world"}, "operation": "REMOVE"},
    ]}}


def test_obstacle_helpers_write_their_wire_form():
    assert Box((0.0, 0.0), (0.1, 0.2)).to_dict() == {"type": "box", "center": [0.0, 0.0], "size": [0.1, 0.2]}
    assert Box((0, 0, 0), (1, 2, 3), np.array([0, 0, S4, S4])).to_dict()["orientation"] == [0.0, 0.0, S4, S4]
    assert Cylinder((0, 0, 1), 0.1, 0.5).to_dict() == {"type": "cylinder", "center": [0.0, 0.0, 1.0], "radius": 0.1,
                                                      "length": 0.5}
    body = build_plan_body(robot="point_mass_3d", start=[0, 0, 0], goal=[1, 1, 1],
                           obstacles=[Cylinder((0, 0, 1), 0.1, 0.5, (0, 0, 0, 1))])
    assert body["obstacles"][0]["orientation"] == [0.0, 0.0, 0.0, 1.0]


def test_planning_scene_becomes_obstacles():
    import torch

    from flowmp.models.scenes import ObstacleTensors, signed_distance
    from flowmp.service.schemas import PlanRequestIn, to_plan_request

    obstacles = obstacles_from_planning_scene(PLANNING_SCENE)
    assert [type(o) for o in obstacles] == [Box, Cylinder, Sphere, Cylinder]
    top, leg, ball, bottle = obstacles
    np.testing.assert_allclose(top.center, [0.5, 0.0, 0.2])
    np.testing.assert_allclose(top.orientation, [0, 0, S8, C8])
    assert list(top.size) == [0.8, 0.4, 0.02]
    # pose * primitive_pose: the leg's offset turns with the table
    np.testing.assert_allclose(leg.center, [0.5 + 0.2 * S4, 0.4 * S4, 0.1], atol=1e-12)
    assert (leg.radius, leg.length) == (0.03, 0.2)                      # CYLINDER: [height, radius]
    np.testing.assert_allclose(leg.orientation, [0, 0, S8, C8], atol=1e-12)
    assert list(ball.center) == [0.3, -0.3, 0.5] and ball.radius == 0.05
    assert bottle.length == 0.3 and bottle.radius == 0.04
    # the service reads them as MoveIt means them: the lying bottle's axis runs along world y
    body = build_plan_body(robot="point_mass_3d", start=[0, 0, 0], goal=[1, 1, 1], obstacles=obstacles)
    core = to_plan_request(PlanRequestIn.model_validate_json(json.dumps(body))).obstacles
    probes = [[0.6, 0.44, 0.15], [0.6, 0.3, 0.25],      # in the bottle along y; above it (in it, were it upright)
              [0.5 + 0.39 * S4, 0.39 * S4, 0.2], [0.5 - 0.19 * S4, 0.19 * S4, 0.2],  # in the turned top
              [0.5 + 0.25 * S4, -0.25 * S4, 0.2]]         # beside it (in the top were it not turned)
    sdf = signed_distance(torch.tensor(probes, dtype=torch.float64),
                          ObstacleTensors.from_obstacles(core, 3, dtype=torch.float64)).numpy()
    assert (sdf < 0).tolist() == [True, False, True, True, False]

    # the same scene as JSON text, the numeric codes
    text = json.dumps({"world": {"collision_objects": [
        {"id": "crate", "header": {"frame_id": "world"}, "primitives": [{"type": 1, "dimensions": [0.1, 0.2, 0.3]}],
         "primitive_poses": [{"position": {"x": 0.1, "y": 0.2, "z": 0.3}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}],
         "operation": 0},
        {"id": "crate", "header": {"frame_id": "world"}, "operation": 1}]}})
    assert obstacles_from_planning_scene(json.loads(text)) == []  # added, then removed
    kept = json.loads(text)
    kept["world"]["collision_objects"][1]["id"] = "another"
    assert obstacles_from_planning_scene(kept) == [Box([0.1, 0.2, 0.3], [0.1, 0.2, 0.3], None)]
    kept["world"]["collision_objects"][1]["id"] = ""  # an empty id removes everything so far
    assert obstacles_from_planning_scene(kept) == []
    assert obstacles_from_planning_scene({}) == [] and obstacles_from_planning_scene({"world": {}}) == []


@pytest.mark.parametrize("change, message", [
    ({"primitives": [{"type": "CONE", "dimensions": [0.1, 0.05]}]}, "'lamp': CONE primitives are not supported"),
    ({"primitives": [{"type": 4, "dimensions": [0.1, 0.05]}]}, "'lamp': CONE"),
    ({"primitives": [{"type": 9, "dimensions": [0.1]}]}, "'lamp': unknown primitive type 9"),
    ({"meshes": [{"triangles": [], "vertices": []}], "mesh_poses": [{}]}, "'lamp': meshes are not supported"),
    ({"header": {"frame_id": "camera_link"}}, "'lamp': frame 'camera_link' is not the planning frame"),
    ({"primitive_poses": []}, "'lamp': 1 primitives but 0 primitive_poses"),
    ({"primitives": [{"type": "CYLINDER", "dimensions": [0.1]}]}, "'lamp': a CYLINDER needs 2 positive dimensions"),
    ({"primitives": [{"type": "BOX", "dimensions": [0.1, -0.2, 0.3]}]}, "'lamp': a BOX needs 3 positive"),
    ({"pose": {"orientation": {"x": 0, "y": 0, "z": 0, "w": 2}}}, "'lamp': orientation"),
    ({"operation": "MOVE"}, "'lamp': MOVE"),
])
def test_planning_scene_refusals_name_the_object(change, message):
    lamp = {"id": "lamp", "header": {"frame_id": "world"}, "primitives": [{"type": "SPHERE", "dimensions": [0.1]}],
            "primitive_poses": [{"position": {"x": 0.1, "y": 0.0, "z": 0.0}}], **change}
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        obstacles_from_planning_scene({"world": {"collision_objects": [lamp]}})


def test_planning_frames_are_an_argument(client):
    scene = {"world": {"collision_objects": [
        {"id": "cup", "header": {"frame_id": "/table"}, "primitives": [{"type": 2, "dimensions": [0.04]}],
         "primitive_poses": [{"position": {"x": 0.0, "y": 0.5}}]}]}}
    with pytest.raises(ValueError, match="'cup'"):
        obstacles_from_planning_scene(scene)
    cup = obstacles_from_planning_scene(scene, accepted_frames=("table",))  # ROS 1's leading slash is dropped
    assert cup == [Sphere([0.0, 0.5, 0.0], 0.04)]
    # a 3-D scene sent to a 2-D robot: the service names the obstacle's field
    with pytest.raises(RejectedError) as info:
        client.plan(**PLAN, obstacles=obstacles_from_planning_scene(PLANNING_SCENE))
    assert info.value.field == "obstacles[0].orientation"


def test_rejected_by_comes_through_with_return_all(client):
    """return="all" brings the rejected trajectories with their reasons, in the fixed order:
    at a fixed duration a velocity limit no path keeps rejects every one for "limits", after
    "collision" where it collides too; valid trajectories say nothing."""
    everything = client.plan(**PLAN, return_="all", duration=10.0, limits={"max_velocity": [0.01, 0.01]},
                             obstacles=[Sphere((0.0, 0.0), 0.3)], polish_iterations=0, fallback="never")
    assert everything.status is PlanStatus.NO_VALID_TRAJECTORY and len(everything.trajectories) == 8
    order = list(Rejection)
    for t in everything.trajectories:
        assert isinstance(t.rejected_by, tuple) and all(isinstance(r, Rejection) for r in t.rejected_by)
        assert list(t.rejected_by) == sorted(set(t.rejected_by), key=order.index)
        assert Rejection.LIMITS in t.rejected_by and not t.within_limits and not t.valid
        assert (Rejection.COLLISION in t.rejected_by) == (not t.collision_free)
    assert any(Rejection.COLLISION in t.rejected_by for t in everything.trajectories)
    valid = client.plan(**PLAN, return_="all")
    assert any(t.valid for t in valid.trajectories)
    for t in valid.trajectories:
        assert (t.rejected_by == ()) == t.valid


def test_trajectory_from_a_server_without_rejected_by():
    wire = {"duration": 1.0, "t": [0.0, 1.0], "q": [[0.0], [1.0]], "qd": [[0.0], [0.0]], "qdd": [[0.0], [0.0]],
            "collision_free": True, "min_clearance": None, "within_limits": True, "limit_ratio": 0.5, "cost": 1.0,
            "valid": True}
    assert Trajectory.model_validate(wire).rejected_by == ()
    rejected = Trajectory.model_validate({**wire, "valid": False, "rejected_by": ["collision", "endpoints"]})
    assert rejected.rejected_by == (Rejection.COLLISION, Rejection.ENDPOINTS)


def test_unbounded_scalars_come_back_as_inf(client):
    result = client.plan(robot="point_mass_2d", start=START, goal=GOAL, num_trajectories=2, seed=0)
    assert result.trajectories and all(t.min_clearance == float("inf") for t in result.trajectories)


def test_health_and_models(client):
    health = client.health()
    assert health.ok and health.ready and health.models == [TINY_MODEL_ID] and health.device == "cpu"
    cards = client.models()
    assert [c.id for c in cards] == [TINY_MODEL_ID] and cards[0].recommended["steps"] == 4


def test_422_is_rejected_error_with_field_and_reason(client):
    with pytest.raises(RejectedError) as info:
        client.plan(**{**PLAN, "start": [0.0, 0.0, 0.0]})
    err = info.value
    assert err.status_code == 422 and err.field == "start" and "2 values" in err.reason
    assert err.details[0]["field"] == "start" and err.request_id
    with pytest.raises(RejectedError) as info:
        client.plan(**{**PLAN, "num_trajectories": 0})
    assert info.value.field == "num_trajectories"
    with pytest.raises(RejectedError) as info:
        client.plan(**PLAN, obstacles=[Sphere((0.0, 0.0), -1.0)])
    assert info.value.field == "obstacles[0].radius"
    with pytest.raises(RejectedError) as info:
        client.plan(**PLAN, ranking={"duration": -1.0})
    assert info.value.field == "ranking.duration"


def test_ranking_weights_reach_the_service(client):
    by_duration = client.plan(**PLAN, ranking={"duration": 1.0, "length": 0.0, "jerk": 0.0})
    durations = [t.duration for t in by_duration.trajectories]
    assert len(durations) >= 2 and durations == sorted(durations)
    by_length = client.plan(**PLAN, ranking={"duration": 0.0, "length": 1.0, "jerk": 0.0})
    lengths = [float(np.linalg.norm(np.diff(t.q, axis=0), axis=1).sum()) for t in by_length.trajectories]
    assert lengths == sorted(lengths) and [t.cost for t in by_length.trajectories] == pytest.approx(lengths)


@pytest.mark.parametrize("change, field", [({"robot": "unicycle"}, "robot"), ({"scene": "atlantis"}, "scene"),
                                           ({"model": "nope"}, "model")])
def test_404_is_not_found_error(client, change, field):
    with pytest.raises(NotFoundError) as info:
        client.plan(**{**PLAN, **change})
    assert info.value.status_code == 404 and info.value.field == field


def test_413_is_payload_too_large(client):
    with pytest.raises(PayloadTooLargeError) as info:
        client.plan(**PLAN, obstacles=[Sphere((5.0, 5.0), 0.1)] * 30_000)
    assert info.value.status_code == 413 and info.value.field == "body"


def test_connection_refused_is_transport_error():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again when the block ends: nobody listens there
    with FlowMPClient(f"http://127.0.0.1:{port}", timeout=5, retry=RetryPolicy(retries=0)) as c:
        with pytest.raises(TransportError) as info:
            c.health()
    assert not isinstance(info.value, FlowMPTimeout)


def test_client_timeout_is_flowmp_timeout(base_url):
    with FlowMPClient(base_url, timeout=1e-4) as c:
        with pytest.raises(FlowMPTimeout):
            c.plan(**PLAN)
        with pytest.raises(TimeoutError):  # the builtin catches it too
            c.plan(**PLAN)


def test_server_timeout_is_a_status_not_an_exception(client):
    result = client.plan(**PLAN, timeout_s=1e-4)
    assert result.status is PlanStatus.TIMED_OUT and not result.succeeded and result.best is None


def test_bad_arguments_fail_before_sending():
    body = build_plan_body(robot="point_mass_2d", start=np.array([0.1, 0.2]), goal=(np.float32(0.5), 0.5),
                           seed=np.int64(3), return_="all", limits={"velocity_scale": np.float64(0.5)})
    assert body == {"robot": "point_mass_2d", "start": [0.1, 0.2], "goal": [0.5, 0.5], "seed": 3, "return": "all",
                    "limits": {"velocity_scale": 0.5}}
    json.dumps(body)
    with pytest.raises(ValueError, match="start"):
        build_plan_body(robot="point_mass_2d", start=[float("nan"), 0.0], goal=[0.0, 0.0])
    with pytest.raises(ValueError):
        build_plan_body(robot="point_mass_2d", start=[0.0, 0.0], goal=[0.0, 0.0], return_="all", return_mode="best")
    with pytest.raises(TypeError):
        FlowMPClient().plan(robot="point_mass_2d", start=[0, 0], goal=[0, 0], gravity=1.0)


def test_async_client_against_real_server(base_url):
    async def scenario():
        async with AsyncFlowMPClient(base_url) as c:
            health = await c.health()
            cards = await c.models()
            results = await asyncio.gather(c.plan(**PLAN), c.plan(**PLAN))
            with pytest.raises(NotFoundError):
                await c.plan(**{**PLAN, "robot": "unicycle"})
            return health, cards, results

    health, cards, (first, second) = asyncio.run(scenario())
    assert health.ok and [c.id for c in cards] == [TINY_MODEL_ID]
    assert first.succeeded and first.trajectories == second.trajectories  # same seed, same answer


def test_async_client_503_while_not_ready(tiny_checkpoints):
    """The app without its lifespan never loads, like a server still loading its models."""
    async def scenario():
        transport = httpx.ASGITransport(app=create_app(tiny_settings(tiny_checkpoints)))
        async with AsyncFlowMPClient("http://flowmp", transport=transport, retry=RetryPolicy(retries=0)) as c:
            health = await c.health()
            with pytest.raises(ServiceUnavailableError) as info:
                await c.plan(**PLAN)
            return health, info.value

    health, err = asyncio.run(scenario())
    assert not health.ready and health.status == "degraded"
    assert err.status_code == 503 and err.reason


def test_answers_the_service_never_gives():
    """Answers in shapes the service never gives (e.g. from a proxy: a 502 in HTML, a 200 that
    is not JSON, a 500 in FastAPI's plain {"detail": "..."}): httpx's transport seam stands in."""
    def proxy(request: httpx.Request) -> httpx.Response:
        if request.url.path == "/plan":
            return httpx.Response(502, text="<html>Bad Gateway</html>")
        if request.url.path == "/models":
            return httpx.Response(200, text="not json")
        return httpx.Response(500, json={"detail": "boom"})

    with FlowMPClient("http://proxy", transport=httpx.MockTransport(proxy), retry=RetryPolicy(retries=0)) as c:
        with pytest.raises(ServerError) as info:
            c.plan(**PLAN)
        assert info.value.status_code == 502 and "Bad Gateway" in info.value.reason
        with pytest.raises(ProtocolError):
            c.models()
        with pytest.raises(ServerError) as info:
            c.health()
        assert info.value.reason == "boom" and not isinstance(info.value, ServiceUnavailableError)


def test_a_plan_answer_that_is_not_json_or_not_the_contract_is_a_protocol_error():
    """The plan answer is parsed from its bytes (pydantic's JSON parser): both failures say so."""
    answers = iter([httpx.Response(200, text="<html>ok</html>"), httpx.Response(200, json={"status": "SUCCESS"})])
    with FlowMPClient("http://proxy", transport=httpx.MockTransport(lambda request: next(answers)),
                      retry=RetryPolicy(retries=0)) as c:
        with pytest.raises(ProtocolError, match="not JSON"):
            c.plan(**PLAN)
        with pytest.raises(ProtocolError, match="does not follow the contract"):
            c.plan(**PLAN)
