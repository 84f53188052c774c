"""Hostile input against a real server: schemathesis builds request strategies from the
service's own /openapi.json (schema-valid and schema-violating) and Hypothesis draws at least
FUZZ_CASES requests over the operations; none may answer 5xx and every answer must match the
schema (a documented status, its content type and body). The tiny checkpoint keeps plans
cheap. (Schemathesis' pytest plugin is not used: Hypothesis' @given drives its strategies.)"""
from __future__ import annotations

import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (content_type_conformance, response_schema_conformance,
                                               status_code_conformance)

import pytest

from .conftest import run_server, tiny_settings

FUZZ_CASES = 500  # generated requests, over all operations
# POST /plan's share: schema-valid bodies, schema-violating ones, and schema-valid ones whose
# robot, start and goal are made consistent so that the planner runs on the generated options
PLAN_EXAMPLES = {"positive": 160, "negative": 200, "planned": 160}
OTHER_EXAMPLES = 20  # each GET operation: few distinct inputs
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


@pytest.fixture(scope="module")
def api(tiny_checkpoints):
    with run_server(tiny_settings(tiny_checkpoints)) as running:
        yield schemathesis.openapi.from_url(running.base_url + "/openapi.json")


def _planned(case):
    """A generated body with a robot, start and goal that fit each other (the rest as drawn)."""
    if isinstance(case.body, dict):
        case.body.pop("goal_pose", None)
        case.body.pop("model", None)
        case.body.update(robot="point_mass_2d", start=[-0.8, -0.8], goal=[0.8, 0.75])
        if case.body.get("scene") is not None:
            case.body["scene"] = "simple2d"
    return case


def _strategies(label: str, operation) -> dict:
    if label == "POST /plan":
        return {"positive": operation.as_strategy(generation_mode=GenerationMode.POSITIVE),
                "negative": operation.as_strategy(generation_mode=GenerationMode.NEGATIVE),
                "planned": operation.as_strategy(generation_mode=GenerationMode.POSITIVE).map(_planned)}
    return {"positive": operation.as_strategy(generation_mode=GenerationMode.POSITIVE)}


def _fuzz(strategy, examples: int, statuses: dict[int, int]) -> None:
    @settings(max_examples=examples, deadline=None, derandomize=True, database=None,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    @given(case=strategy)
    def run(case) -> None:
        response = case.call_and_validate(checks=CHECKS, timeout=120)
        statuses[response.status_code] = statuses.get(response.status_code, 0) + 1

    run()


def test_generated_requests_never_5xx_and_match_the_schema(api):
    operations = {f"{op.method.upper()} {op.path}": op for op in (r.ok() for r in api.get_all_operations())}
    assert "POST /plan" in operations and "GET /health" in operations
    statuses: dict[tuple[str, str], dict[int, int]] = {}
    for label, operation in sorted(operations.items()):
        for kind, strategy in _strategies(label, operation).items():
            statuses[label, kind] = {}
            _fuzz(strategy, PLAN_EXAMPLES[kind] if label == "POST /plan" else OTHER_EXAMPLES, statuses[label, kind])
    count = lambda key: sum(statuses[key].values())
    for kind, wanted in PLAN_EXAMPLES.items():
        assert count(("POST /plan", kind)) >= 0.95 * wanted, statuses
    assert sum(count(key) for key in statuses) >= FUZZ_CASES, statuses
    # the generated options did reach the planner, and malformed bodies were turned away
    assert statuses["POST /plan", "planned"].get(200, 0) >= 40, statuses
    assert statuses["POST /plan", "negative"].get(422, 0) >= 100, statuses
    print({f"{label} {kind}": s for (label, kind), s in statuses.items()})
