"""Property tests of request validation (Hypothesis), in process: the wire schema
(service.schemas.PlanRequestIn) and the one check against robot, scene and model
(models.resolve) either accept a body, giving a request whose every option is in range, or
reject it with a typed error that names one of the body's fields; nothing else escapes."""
from __future__ import annotations

import math

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from pydantic import ValidationError

from flowmp.models.registry import ModelRegistry, NoModelError, UnknownModelError
from flowmp.models.resolve import PlanInputError, ResolvedRequest, resolve_request
from flowmp.models.robots import UnknownRobotError
from flowmp.models.scenes import SceneFormatError, UnknownSceneError
from flowmp.service.schemas import PlanRequestIn, to_plan_request, validation_items

BASE = {"robot": "point_mass_2d", "scene": "simple2d", "start": [-0.8, -0.8], "goal": [0.8, 0.75]}
FIELDS = set(PlanRequestIn.model_fields) | {"return"}
TYPED = (PlanInputError, SceneFormatError, UnknownRobotError, UnknownSceneError, UnknownModelError, NoModelError)
PROPERTY = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12)


@pytest.fixture(scope="module")
def registry(tiny_checkpoints) -> ModelRegistry:
    return ModelRegistry.from_directory(tiny_checkpoints, "cpu")


def outcome(registry: ModelRegistry, body: dict) -> tuple[str, object]:
    """("accepted", ResolvedRequest) or ("rejected", [field names]); anything else raises."""
    try:
        wire = PlanRequestIn.model_validate(body)
    except ValidationError as exc:
        items = validation_items(list(exc.errors()))
        return "rejected", [i["field"] for i in items]
    request = to_plan_request(wire)
    try:
        model = registry.select(request.robot, request.scene, request.model)
        return "accepted", resolve_request(request, model)
    except PlanInputError as exc:
        return "rejected", [exc.field]
    except (UnknownRobotError, NoModelError):
        return "rejected", ["robot"]
    except UnknownSceneError:
        return "rejected", ["scene"]
    except UnknownModelError:
        return "rejected", ["model"]
    except SceneFormatError:
        return "rejected", ["obstacles"]


def assert_names_a_field(fields: list, body: dict) -> None:
    """Every name is the body's own key (known or not), or a field the schema requires."""
    assert fields, "a rejection names at least one field"
    for name in fields:
        top = str(name).split(".")[0].split("[")[0]
        assert top in body or top in FIELDS, (name, body)


def assert_in_range(resolved: ResolvedRequest) -> None:
    dof = resolved.robot.dof
    assert resolved.start.shape == (dof,) and np.isfinite(resolved.start).all()
    assert resolved.goal.shape == (dof,) and np.isfinite(resolved.goal).all()
    assert 1 <= resolved.num_trajectories <= 256 and 8 <= resolved.length <= 1024
    assert 1 <= resolved.steps <= 200 and 0 <= resolved.polish_iterations <= 500
    for limit in (resolved.limits.velocity, resolved.limits.acceleration, resolved.limits.jerk):
        assert limit.shape == (dof,) and np.isfinite(limit).all() and (limit > 0).all()
    assert resolved.duration is None or (math.isfinite(resolved.duration) and resolved.duration > 0)
    assert resolved.seed >= 0


@PROPERTY
@given(field=st.sampled_from(sorted(FIELDS - {"robot", "start", "goal"}) + ["start", "goal", "robot", "extra"]),
       value=json_values)
def test_any_value_in_any_field_is_accepted_in_range_or_rejected_by_name(registry, field, value):
    body = {**BASE, field: value}
    verdict, detail = outcome(registry, body)
    if verdict == "rejected":
        assert_names_a_field(detail, body)
        if field != "extra":  # an unknown key is named itself; a known one by its own name
            assert any(str(name).split(".")[0].split("[")[0] in (field, "goal", "goal_pose") for name in detail), \
                (field, value, detail)
    else:
        assert field != "extra" and isinstance(detail, ResolvedRequest)
        assert_in_range(detail)


INT_RANGES = {"num_trajectories": (1, 256), "length": (8, 1024), "steps": (1, 200), "polish_iterations": (0, 500),
              "min_valid": (0, 256)}


@PROPERTY
@given(field=st.sampled_from(sorted(INT_RANGES)), value=st.integers(-10, 2000))
def test_integer_options_accepted_exactly_in_their_range(registry, field, value):
    low, high = INT_RANGES[field]
    verdict, detail = outcome(registry, {**BASE, field: value})
    if low <= value <= high:
        assert verdict == "accepted", detail
        assert getattr(detail, field) == value
    else:
        assert verdict == "rejected" and detail == [field]


@PROPERTY
@given(which=st.sampled_from(["start", "goal"]),
       value=st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64, min_value=-10, max_value=10),
                      max_size=4))
def test_configurations_need_the_robots_dimension(registry, which, value):
    verdict, detail = outcome(registry, {**BASE, which: value})
    if len(value) == 2:
        assert verdict == "accepted"
        assert np.array_equal(getattr(detail, which), np.asarray(value, dtype=float))
    else:
        assert verdict == "rejected" and all(str(name).startswith(which) for name in detail), detail


@PROPERTY
@given(name=st.sampled_from(["velocity_scale", "acceleration_scale", "jerk_scale"]),
       value=st.floats(allow_nan=False, allow_infinity=False, min_value=-2, max_value=2) | st.sampled_from(
           [0.0, 5e-324, 1e-300, 1.0, 1.0000001]))
def test_limit_scales_in_the_unit_interval(registry, name, value):
    verdict, detail = outcome(registry, {**BASE, "limits": {name: value}})
    if not 0 < value <= 1:
        assert verdict == "rejected" and all(str(f).startswith("limits") for f in detail), detail
    elif verdict == "accepted":
        assert_in_range(detail)
    else:  # a scale so small that the limits underflow: refused by name, not planned
        assert all(str(f).startswith("limits") for f in detail), detail
