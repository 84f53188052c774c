"""Bounded work (ARCHITECTURE.md §7): a cost bound per request (422 naming it), a deadline that stops
the work itself (the worker is free again, not just the answer sent), a client that goes away
cancels its plan, a full queue answers 503 with Retry-After, and the client retries it.

The "freed" tests use one planner worker and plans far heavier than the time the test allows:
had the worker kept running them, the small plan after them would time out behind them."""
from __future__ import annotations

import random
import threading
import time

import httpx
import numpy as np
import pytest

from flowmp.models.budget import NO_DEADLINE, CostBoundError, Deadline, PlanInterrupted, WorkLimits, work_cost
from flowmp.models.requests import FallbackMode, Solver
from flowmp_client import FlowMPClient, RetryPolicy, ServiceUnavailableError

from .conftest import run_server, tiny_settings, write_tiny_checkpoint

BODY = {"robot": "point_mass_2d", "scene": "simple2d", "start": [-0.9, -0.9], "goal": [0.9, 0.9],
        "num_trajectories": 4, "steps": 2, "polish_iterations": 5, "seed": 1, "fallback": "never"}
# minutes of work on one worker (256 x RK4-200 x 64 = 13.1 M evaluation-waypoints; ~15 s per 3.3 M here)
HEAVY = {**BODY, "num_trajectories": 256, "steps": 200, "solver": "rk4", "polish_iterations": 500, "length": 256}
UNBOUNDED = {"max_sampling_cost": 10**12, "max_polish_cost": 10**12}
SMALL_TIMEOUT_S = 20.0  # what the small plan after the heavy ones may take; each heavy one takes minutes


@pytest.fixture(scope="module")
def one_worker(tiny_checkpoints):
    with run_server(tiny_settings(tiny_checkpoints, max_concurrency=1, max_queue=4, **UNBOUNDED)) as running:
        yield running.base_url


def _small_plan_is_answered(base_url: str) -> dict:
    with httpx.Client(base_url=base_url, timeout=SMALL_TIMEOUT_S + 30) as http:
        answer = http.post("/plan", json={**BODY, "timeout_s": SMALL_TIMEOUT_S}).json()
    assert answer["status"] != "TIMED_OUT", "the worker is still busy with an earlier plan"
    return answer


# --- the cost bound ------------------------------------------------------------------------

def test_work_cost_is_the_product_of_its_factors():
    cost = work_cost(num_trajectories=25, steps=30, solver=Solver.RK4, horizon=64, polish_iterations=30, obstacles=7)
    assert (cost.sampling, cost.polish, cost.obstacles) == (25 * 120 * 64, 30 * 25 * 128, 7)
    cost.check(WorkLimits(sampling=cost.sampling, polish=cost.polish, obstacles=7))  # at the bound: fine
    with pytest.raises(CostBoundError) as err:
        cost.check(WorkLimits(sampling=cost.sampling - 1, polish=cost.polish, obstacles=7))
    assert err.value.bound == "sampling" and err.value.field == "num_trajectories"


@pytest.mark.parametrize("change, field, setting", [
    ({"num_trajectories": 256, "steps": 200, "solver": "rk4"}, "num_trajectories", "FLOWMP_MAX_SAMPLING_COST"),
    ({"num_trajectories": 256, "polish_iterations": 500}, "polish_iterations", "FLOWMP_MAX_POLISH_COST"),
])
def test_over_the_default_bounds_is_422_naming_the_bound(base_url, change, field, setting):
    with httpx.Client(base_url=base_url, timeout=30.0) as http:
        response = http.post("/plan", json={**BODY, **change})
    assert response.status_code == 422, response.text
    detail = response.json()["detail"][0]
    assert detail["type"] == "cost_bound" and detail["field"] == field and setting in detail["reason"]


def test_the_server_sets_its_bounds(tiny_checkpoints):
    settings = tiny_settings(tiny_checkpoints, max_obstacles=17, max_sampling_cost=4 * 2 * 64, max_timeout_s=5.0,
                             default_timeout_s=5.0)
    sphere = {"type": "sphere", "center": [5.0, 5.0], "radius": 0.1}
    with run_server(settings) as running, httpx.Client(base_url=running.base_url, timeout=30.0) as http:
        assert http.post("/plan", json={**BODY, "solver": "euler"}).status_code == 200  # 4 x 2 x 64: at the bound
        over = http.post("/plan", json={**BODY, "solver": "euler", "num_trajectories": 5}).json()["detail"][0]
        assert over["field"] == "num_trajectories" and "5 x 2 x 64 = 640" in over["reason"]
        # simple2d's 15 obstacles count with the request's
        assert http.post("/plan", json={**BODY, "solver": "euler", "obstacles": [sphere] * 2}).status_code == 200
        crowded = http.post("/plan", json={**BODY, "solver": "euler", "obstacles": [sphere] * 3})
        assert crowded.status_code == 422 and crowded.json()["detail"][0]["field"] == "obstacles"
        late = http.post("/plan", json={**BODY, "solver": "euler", "timeout_s": 6.0})
        assert late.status_code == 422 and late.json()["detail"][0]["field"] == "timeout_s"
        assert "FLOWMP_MAX_TIMEOUT_S" in late.json()["detail"][0]["reason"]


# --- deadlines stop the work ----------------------------------------------------------------

def test_a_deadline_record_stops_on_time_or_on_cancel():
    assert not NO_DEADLINE.expired() and NO_DEADLINE.remaining() is None
    cancel = threading.Event()
    deadline = Deadline.after(60.0, cancel)
    deadline.check()
    assert 59.0 < deadline.remaining() <= 60.0
    cancel.set()
    assert deadline.expired() and deadline.remaining() == 0.0
    with pytest.raises(PlanInterrupted) as err:
        deadline.check()
    assert err.value.cancelled
    with pytest.raises(PlanInterrupted) as err:
        Deadline.after(0.0).check()
    assert not err.value.cancelled


def test_timed_out_plans_free_their_worker(one_worker):
    """The issue's scene: three heavy plans with timeout_s 0.5, then a small plan."""
    answers = []

    def heavy() -> None:
        with httpx.Client(base_url=one_worker, timeout=120) as http:
            answers.append(http.post("/plan", json={**HEAVY, "timeout_s": 0.5}).json())

    threads = [threading.Thread(target=heavy) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [a["status"] for a in answers] == ["TIMED_OUT"] * 3
    _small_plan_is_answered(one_worker)


def test_a_client_that_goes_away_cancels_its_running_and_queued_plans(one_worker):
    def abandon() -> None:
        with httpx.Client(base_url=one_worker, timeout=1.0) as http:
            with pytest.raises(httpx.ReadTimeout):
                http.post("/plan", json={**HEAVY, "timeout_s": 60.0})

    threads = [threading.Thread(target=abandon) for _ in range(2)]  # one runs, one waits in the queue
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    _small_plan_is_answered(one_worker)


# --- the queue -----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def no_queue(tiny_checkpoints):
    with run_server(tiny_settings(tiny_checkpoints, max_concurrency=1, max_queue=0, **UNBOUNDED)) as running:
        yield running.base_url


def _occupy(base_url: str, seconds: float) -> threading.Thread:
    """One heavy plan that holds the only worker for `seconds` (its timeout), in the background
    (sent again while a probe of _wait_until_busy holds the worker)."""
    def run() -> None:
        with httpx.Client(base_url=base_url, timeout=seconds + 30) as http:
            while http.post("/plan", json={**HEAVY, "timeout_s": seconds}).status_code == 503:
                pass

    thread = threading.Thread(target=run)
    thread.start()
    return thread


def _wait_until_busy(base_url: str) -> None:
    """Until a probe finds the worker taken: a probe past its deadline holds it only a moment."""
    with httpx.Client(base_url=base_url, timeout=30) as http:
        for _ in range(500):
            if http.post("/plan", json={**BODY, "timeout_s": 1e-9}).status_code == 503:
                return
            time.sleep(0.02)
    raise AssertionError("the worker never got busy")


def test_a_full_queue_answers_503_with_retry_after(no_queue):
    holder = _occupy(no_queue, 3.0)
    _wait_until_busy(no_queue)
    with httpx.Client(base_url=no_queue, timeout=30) as http:
        response = http.post("/plan", json=BODY)
    holder.join()
    assert response.status_code == 503 and float(response.headers["retry-after"]) > 0
    assert response.json()["detail"][0]["type"] == "queue_full"
    with FlowMPClient(no_queue, retry=RetryPolicy(retries=0)) as client:
        assert client.plan(**BODY).status.value != "TIMED_OUT"  # free again


def test_the_client_retries_a_full_queue_until_it_is_served(no_queue):
    holder = _occupy(no_queue, 1.5)
    _wait_until_busy(no_queue)
    with FlowMPClient(no_queue, retry=RetryPolicy(retries=6, backoff_s=0.1)) as client:
        result = client.plan(**BODY)
    holder.join()
    assert result.status.value != "TIMED_OUT"
    holder = _occupy(no_queue, 3.0)
    _wait_until_busy(no_queue)
    with FlowMPClient(no_queue, retry=RetryPolicy(retries=1, backoff_s=0.0)) as client:
        with pytest.raises(ServiceUnavailableError) as err:  # one retry after Retry-After: 1 s is not enough
            client.plan(**BODY)
    holder.join()
    assert err.value.status_code == 503 and err.value.details[0]["type"] == "queue_full"


def test_retry_waits_are_bounded_and_jittered():
    policy = RetryPolicy(retries=3, backoff_s=0.2, max_wait_s=5.0)
    rng = random.Random(0)
    busy = httpx.Response(503, headers={"retry-after": "2"})
    waits = [policy.delay(k, busy, rng) for k in range(3)]
    assert all(2.0 <= w < 2.2 for w in waits) and len(set(waits)) == 3  # Retry-After plus jitter
    assert policy.delay(3, busy, rng) is None  # the retries are spent
    backoffs = [policy.delay(k, None, rng) for k in range(3)]  # no Retry-After: exponential, jittered
    assert all(0.5 * 0.2 * 2**k <= w < 1.5 * 0.2 * 2**k for k, w in enumerate(backoffs))
    assert policy.delay(0, httpx.Response(503, headers={"retry-after": "60"}), rng) is None  # longer than max_wait_s


# --- the deadline inside the verification stages ----------------------------------------------

# in-process: 256 trajectories of 1024 points against maze2d's obstacles, the field's samples
# raw (no polish): smoothing, retiming and Coal are each seconds here in one uninterrupted call
HEAVY_VERIFICATION = dict(robot="point_mass_2d", scene="maze2d", start=(-0.9, -0.9), goal=(0.9, 0.9),
                          num_trajectories=256, length=1024, steps=1, solver=Solver.EULER, polish_iterations=0,
                          seed=1, fallback=FallbackMode.NEVER)


def test_a_heavy_verification_stops_at_the_deadline(tmp_path):
    """Timed against the same plan uncut on this machine: with a deadline at 30 % of its time it
    answers TIMED_OUT well before the uncut plan's end (the stages check it inside, in chunks)."""
    from flowmp.models.field.checkpoint import load_checkpoint
    from flowmp.models.planner import plan
    from flowmp.models.requests import PlanRequest, PlanStatus

    model = load_checkpoint(write_tiny_checkpoint(tmp_path))
    plan(model, PlanRequest(**{**HEAVY_VERIFICATION, "num_trajectories": 8}))  # first-call costs paid here
    started = time.perf_counter()
    uncut = plan(model, PlanRequest(**HEAVY_VERIFICATION))
    full = time.perf_counter() - started
    assert uncut.status is not PlanStatus.TIMED_OUT
    started = time.perf_counter()
    result = plan(model, PlanRequest(**HEAVY_VERIFICATION, timeout_s=0.3 * full))
    elapsed = time.perf_counter() - started
    assert result.status is PlanStatus.TIMED_OUT
    assert elapsed < 0.8 * full, f"stopped after {elapsed:.2f} s of an uncut {full:.2f} s"


@pytest.mark.parametrize("stage", ["smooth", "retime", "coal"])
def test_each_long_stage_stops_once_cancelled(stage):
    """Each stage alone on the heavy batch, its cancel flag already set: it stops at its first
    check instead of finishing (no wall-clock bound: the whole-plan test above has that)."""
    from flowmp.models.baselines.straight_lines import bent_lines
    from flowmp.models.collision import CollisionChecker
    from flowmp.models.finish import certified_duration, fit_for_horizon
    from flowmp.models.requests import Limits
    from flowmp.models.resolve import resolve_limits
    from flowmp.models.retime import retime_controls
    from flowmp.models.robots import get_robot
    from flowmp.models.scenes import ObstacleTensors, load_scene
    from flowmp.models.smooth import ClearanceGuard, smooth_controls
    import torch

    robot, scene = get_robot("point_mass_2d"), load_scene("maze2d")
    fit = fit_for_horizon(64)
    lines = bent_lines(np.array([-0.9, -0.9]), np.array([0.9, 0.9]), 256, generator=np.random.default_rng(0))
    control = fit.fit(lines.q.double(), lines.qd.double(), lines.qdd.double())
    obstacles = ObstacleTensors.from_obstacles(scene.obstacles, 2)
    lower, upper = (torch.as_tensor(b, dtype=torch.float32) for b in (robot.lower, robot.upper))
    limits = resolve_limits(robot, Limits())
    cancel = threading.Event()
    deadline = Deadline(None, cancel)
    if stage == "smooth":
        work = lambda: smooth_controls(control, fit, obstacles, robot.collision_radius, lower, upper, deadline=deadline)
    elif stage == "retime":
        guard = ClearanceGuard(fit, obstacles, robot.collision_radius, lower, upper, deadline=deadline)
        required = guard.requirement(control)
        work = lambda: retime_controls(fit, control, limits, lambda c: certified_duration(fit, c, limits),
                                       acceptable=lambda c: guard.keeps(c, required), deadline=deadline)
    else:
        checker = CollisionChecker(robot, scene.obstacles)
        q = fit.evaluate(control, 1024, (0,))[0].numpy()
        work = lambda: checker.check(q, deadline)
    cancel.set()
    with pytest.raises(PlanInterrupted) as err:
        work()
    assert err.value.cancelled
