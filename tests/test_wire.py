"""The plan answer's JSON (service.schemas.plan_payload, written by orjson from numpy) is the
JSON of its schema (plan_response's pydantic dump), to the float, and the client reads it."""
import dataclasses
import json

import numpy as np
import pytest

from flowmp.models.field.checkpoint import load_checkpoint
from flowmp.models.planner import plan
from flowmp.models.requests import PlanRequest, ReturnMode, Source
from flowmp.service.schemas import PlanResponse, plan_payload, plan_response, timed_out_result
from flowmp_client._protocol import PlanResult as ClientPlanResult

from .conftest import write_tiny_checkpoint


@pytest.fixture(scope="module")
def answer(tmp_path_factory):
    model = load_checkpoint(write_tiny_checkpoint(tmp_path_factory.mktemp("wire")))
    request = PlanRequest(robot="point_mass_2d", start=(-0.8, -0.8), goal=(0.8, 0.75), scene="simple2d",
                          num_trajectories=6, seed=3, steps=3, return_mode=ReturnMode.ALL)
    result = plan(model, request)
    assert len(result.trajectories) == 6
    return result


def _both(result):
    fast, reference = plan_payload(result, "rid"), plan_response(result, "rid").model_dump_json().encode()
    assert fast == reference  # byte for byte: types, float digits and key order alike
    return json.loads(fast), json.loads(reference)


def test_the_payload_is_the_schemas_json(answer):
    fast, reference = _both(answer)
    assert list(fast) == list(reference)  # the schema's key order too
    assert list(fast["trajectories"][0]) == list(reference["trajectories"][0])
    assert fast["trajectories"][0]["spline"]["control_points"]  # arrays were written, not dropped
    PlanResponse.model_validate(fast)


def test_non_finite_entries_are_null_as_in_the_schemas_json(answer):
    first = answer.trajectories[0]
    q = first.q.copy()
    q[1, 0], q[2, 1] = np.nan, np.inf
    q[3, 0] = 1.2345678901234568e17  # a large exponent, written alike (1.2345678901234568e+17)
    broken = dataclasses.replace(first, q=q, qddd=None, spline=None, cost=float("inf"))
    result = dataclasses.replace(answer, trajectories=(broken,) + answer.trajectories[1:])
    fast, reference = _both(result)
    row = fast["trajectories"][0]
    assert row["q"][1][0] is None and row["q"][2][1] is None and row["cost"] is None
    assert row["qddd"] is None and row["spline"] is None
    assert row["q"][3][0] == 1.2345678901234568e17


def test_float32_transposed_and_fallback_rows_and_empty_answers(answer):
    first = answer.trajectories[0]
    odd = dataclasses.replace(first, q=np.asfortranarray(first.q.astype(np.float32)), qd=first.qd.T.copy().T,
                              source=Source.FALLBACK)
    assert not odd.q.flags.c_contiguous and not odd.qd.flags.c_contiguous
    fast, _ = _both(dataclasses.replace(answer, trajectories=(odd,)))
    assert fast["trajectories"][0]["source"] == "fallback"
    np.testing.assert_array_equal(np.asarray(fast["trajectories"][0]["q"]), first.q.astype(np.float32).astype(float))
    timed_out = timed_out_result(answer.model, 12.5)
    fast, _ = _both(timed_out)
    assert fast["status"] == "TIMED_OUT" and fast["trajectories"] == [] and fast["best"] is None


def test_the_client_reads_the_payload(answer):
    parsed = ClientPlanResult.model_validate_json(plan_payload(answer, "rid"))
    assert parsed.request_id == "rid" and len(parsed.trajectories) == 6
    np.testing.assert_array_equal(np.asarray(parsed.trajectories[2].q), answer.trajectories[2].q)
