"""The optional API key (FLOWMP_API_KEY): `Authorization: Bearer <key>` or `X-API-Key: <key>`, 401
without it; the probes stay open; /metrics and the docs follow their settings; the client's api_key=."""
from __future__ import annotations

import httpx
import pytest

from flowmp_client import FlowMPClient, RetryPolicy, UnauthorizedError

from .conftest import TINY_MODEL_ID, run_server, tiny_settings

KEY = "s3cret-key"
BODY = {"robot": "point_mass_2d", "scene": "simple2d", "start": [-0.9, -0.9], "goal": [0.9, 0.9],
        "num_trajectories": 2, "seed": 1, "fallback": "never"}


@pytest.fixture(scope="module")
def keyed(tiny_checkpoints):
    with run_server(tiny_settings(tiny_checkpoints, api_key=KEY, warmup=False)) as running:
        yield running.base_url


@pytest.mark.parametrize("headers", [{"authorization": f"Bearer {KEY}"}, {"Authorization": f"bearer {KEY}"},
                                     {"x-api-key": KEY}])
def test_the_key_opens_plan_and_models(keyed, headers):
    with httpx.Client(base_url=keyed, timeout=30.0, headers=headers) as http:
        assert http.post("/plan", json=BODY).status_code == 200
        assert http.get("/models").status_code == 200


@pytest.mark.parametrize("headers, reason", [
    ({}, "missing API key"),
    ({"authorization": "Bearer wrong"}, "wrong API key"),
    ({"authorization": f"Basic {KEY}"}, "missing API key"),  # only the Bearer scheme carries it
    ({"x-api-key": KEY[:-1]}, "wrong API key"),
    ({"x-api-key": KEY + "x"}, "wrong API key"),
])
def test_without_the_key_401(keyed, headers, reason):
    with httpx.Client(base_url=keyed, timeout=30.0, headers=headers) as http:
        for response in (http.post("/plan", json=BODY), http.get("/models"), http.get("/metrics")):
            assert response.status_code == 401, response.text
            assert response.headers["www-authenticate"].startswith("Bearer")
            body = response.json()
            assert body["detail"][0]["field"] == "authorization" and reason in body["detail"][0]["reason"]
            assert body["request_id"] == response.headers["x-request-id"]


def test_probes_and_docs_stay_open_by_default(keyed):
    with httpx.Client(base_url=keyed, timeout=30.0) as http:
        assert http.get("/health").status_code == 200 and http.get("/ready").status_code == 200
        assert http.get("/docs").status_code == 200 and http.get("/openapi.json").status_code == 200


def test_metrics_and_docs_follow_their_settings(tiny_checkpoints):
    settings = tiny_settings(tiny_checkpoints, api_key=KEY, warmup=False, metrics_need_key=False, docs_need_key=True)
    with run_server(settings) as running, httpx.Client(base_url=running.base_url, timeout=30.0) as http:
        assert http.get("/metrics").status_code == 200
        for path in ("/docs", "/redoc", "/openapi.json"):
            assert http.get(path).status_code == 401
            assert http.get(path, headers={"x-api-key": KEY}).status_code == 200


def test_no_key_set_means_no_auth(base_url):
    with httpx.Client(base_url=base_url, timeout=30.0) as http:
        assert http.get("/models").status_code == 200 and http.get("/metrics").status_code == 200


def test_the_client_sends_its_api_key(keyed):
    with FlowMPClient(keyed, api_key=KEY) as client:
        assert client.plan(**BODY).model.id == TINY_MODEL_ID
        assert [card.id for card in client.models()] == [TINY_MODEL_ID]
    with FlowMPClient(keyed, retry=RetryPolicy(retries=0)) as client:
        assert client.health().ready  # open
        with pytest.raises(UnauthorizedError) as err:
            client.plan(**BODY)
    assert err.value.status_code == 401 and err.value.field == "authorization"
