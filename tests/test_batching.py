"""Micro-batching of the sampler (service.batching, models.sampler.sample_flow_batch): a merged
call gives every request the samples it gets alone, bit for bit; the batcher merges what it
may, isolates a failing call and stops cleanly; through a real server, concurrent seeded
requests answer exactly as an unbatched server does."""
from __future__ import annotations

import json
import threading
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
import torch

from flowmp.models.field.checkpoint import load_checkpoint
from flowmp.models.planner import plan_resolved
from flowmp.models.registry import shipped_checkpoint_dir
from flowmp.models.requests import FallbackMode, GuidanceWeights, PlanRequest, Solver
from flowmp.models.resolve import resolve_request
from flowmp.models.robots import get_robot
from flowmp.models.sampler import SamplingTask, sample_flow, sample_flow_batch
from flowmp.models.scenes import ObstacleTensors, Sphere, load_scene
from flowmp.service.batching import BatcherClosed, ComputeSlots, PlanRunner, SamplerBatcher
from flowmp.service.routers.metrics import Metrics

from . import prom
from .conftest import run_server, tiny_settings, write_tiny_checkpoint

ROBOT = get_robot("point_mass_2d")
DENSE = shipped_checkpoint_dir() / "point_mass_2d-dense2d.json"


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """One intra-op thread, as each planner worker of the service has: on a busy 2-core machine
    two threads per call slow these small convolutions down many times over."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    return load_checkpoint(write_tiny_checkpoint(tmp_path_factory.mktemp("batching")))


@pytest.fixture(scope="module")
def dense_model():
    if not DENSE.exists():
        pytest.skip("the dense2d checkpoint is not shipped")
    return load_checkpoint(DENSE)


def tasks(model, n: int) -> list[SamplingTask]:
    """n different requests' tasks: starts, batch sizes, obstacles and guidance all differ."""
    scene = load_scene(model.scene).obstacles
    out = []
    for i in range(n):
        extra = (Sphere((0.1 * i - 0.3, 0.2), 0.05 + 0.01 * i),) if i % 2 else ()
        obstacles = ObstacleTensors.from_obstacles(tuple(scene) + extra, 2, model.device)
        weights = GuidanceWeights(collision=[0.05, 1.0, 0.0, 0.5][i % 4], start_fraction=0.25 if i % 3 else 0.0,
                                  smoothness=0.1 * (i % 2))
        batch = 3 + 5 * i
        goal = np.array([0.8, 0.7 - 0.05 * i])
        if i == 2:  # a goal per row, as a pose goal's IK solutions share a batch
            goal = goal + np.linspace(0.0, -0.2, batch)[:, None]
        out.append(SamplingTask(np.array([-0.8 + 0.05 * i, -0.8]), goal, batch,
                                obstacles, ROBOT.collision_radius, weights, torch.Generator().manual_seed(100 + i)))
    return out


def fresh(task: SamplingTask, seed: int) -> SamplingTask:
    return SamplingTask(task.start, task.goal, task.batch, task.obstacles, task.collision_radius, task.weights,
                        torch.Generator().manual_seed(seed))


def assert_same_samples(a, b) -> None:
    for x, y in zip((a.channels.q, a.channels.qd, a.channels.qdd), (b.channels.q, b.channels.qd, b.channels.qdd)):
        assert torch.equal(x, y)
    assert a.evaluations == b.evaluations


@pytest.mark.parametrize("which, solver, steps", [("dense", Solver.RK4, 1), ("tiny", Solver.EULER, 3),
                                                  ("tiny", Solver.MIDPOINT, 2)])
def test_merged_sampling_gives_each_task_its_own_samples_bit_for_bit(request, which, solver, steps):
    """dense2d's shipped model at the teacher's setting (RK4 x 1, the most stages), the tiny network for
    the other solvers;
    the tasks' batch sizes (3 to 28) put them across and inside the network's 32-row chunks."""
    model = request.getfixturevalue(f"{which}_model")
    batch = tasks(model, 6)
    merged = sample_flow_batch(model, batch, steps, solver)
    assert [m.channels.q.shape[0] for m in merged] == [t.batch for t in batch]
    for i, (task, got) in enumerate(zip(batch, merged)):
        alone = sample_flow(model, task.start, task.goal, task.batch, task.obstacles, task.collision_radius,
                            task.weights, steps, solver, torch.Generator().manual_seed(100 + i))
        assert_same_samples(got, alone)
        assert got.evaluations == steps * {Solver.EULER: 1, Solver.MIDPOINT: 2, Solver.RK4: 4}[solver]
    # the guidance is each task's own: the same noise under other weights gives other samples
    other = sample_flow_batch(model, [fresh(batch[1], 101)], steps, solver)[0]
    changed = SamplingTask(batch[1].start, batch[1].goal, batch[1].batch, batch[1].obstacles, ROBOT.collision_radius,
                           GuidanceWeights(collision=5.0, start_fraction=0.0), torch.Generator().manual_seed(101))
    assert not torch.equal(sample_flow_batch(model, [changed], steps, solver)[0].channels.q, other.channels.q)


def test_a_goal_per_row_conditions_and_pins_each_row_to_its_own(tiny_model):
    # the same goal given once or on every row samples the same bits; a row given its own goal is
    # the row that goal gives the whole batch (same noise), and ends there
    start, goal = np.array([-0.8, -0.7]), np.array([0.7, 0.6])
    weights = GuidanceWeights(collision=0.0)
    obstacles = ObstacleTensors.from_obstacles((), 2)

    def sampled(g, seed=4):
        return sample_flow(tiny_model, start, g, 6, obstacles, ROBOT.collision_radius, weights, 2, Solver.EULER,
                           torch.Generator().manual_seed(seed))

    assert_same_samples(sampled(goal), sampled(np.repeat(goal[None], 6, axis=0)))
    goals = np.stack([goal, -goal, goal * 0.5] * 2)
    per_row = sampled(goals)
    np.testing.assert_allclose(per_row.channels.q[:, -1].numpy(), goals, atol=1e-5)
    for k in range(3):
        torch.testing.assert_close(per_row.channels.q[k], sampled(goals[k]).channels.q[k], atol=1e-6, rtol=0)
    assert not torch.allclose(per_row.channels.q[1], sampled(goal).channels.q[1])


def test_merged_tasks_must_share_the_start_time(tiny_model):
    a, b = tasks(tiny_model, 2)
    late = SamplingTask(b.start, b.goal, b.batch, b.obstacles, b.collision_radius, b.weights, b.generator,
                        refine=None, t_start=0.5)
    with pytest.raises(ValueError):
        sample_flow_batch(tiny_model, [a, late], 2, Solver.EULER)


def _call_concurrently(batcher: SamplerBatcher, slots: ComputeSlots, model, batch, steps, solver):
    """Each task from its own thread holding a compute slot, as the planner's workers do."""
    barrier = threading.Barrier(len(batch))

    def one(task):
        barrier.wait()
        with slots.held():
            return batcher(model, task.start, task.goal, task.batch, task.obstacles, task.collision_radius,
                           task.weights, steps, solver, task.generator)

    with ThreadPoolExecutor(len(batch)) as pool:
        return [f.result(timeout=120) for f in [pool.submit(one, t) for t in batch]]


def test_the_batcher_merges_concurrent_calls_and_each_gets_its_own(tiny_model):
    metrics = Metrics()
    slots = ComputeSlots(1)  # fewer slots than callers: waiting for the merged call must free them
    batcher = SamplerBatcher(max_batch=6, wait_s=2.0, slots=slots, metrics=metrics)
    batcher.start()
    try:
        batch = tasks(tiny_model, 6)
        got = _call_concurrently(batcher, slots, tiny_model, batch, 4, Solver.EULER)
    finally:
        batcher.close()
    for i, (task, sample) in enumerate(zip(batch, got)):
        assert_same_samples(sample, sample_flow_batch(tiny_model, [fresh(task, 100 + i)], 4, Solver.EULER)[0])
    text = metrics.render(1, True)
    calls = prom.value(text, "flowmp_sampler_batch_size_count")
    merged = prom.value(text, "flowmp_sampler_batch_size_sum")
    assert merged == 6 and calls < 6  # at least two plans shared a network call
    assert prom.value(text, "flowmp_sampler_batch_trajectories_sum") == sum(t.batch for t in batch)


def test_different_settings_are_not_merged(tiny_model):
    metrics = Metrics()
    slots = ComputeSlots(2)
    batcher = SamplerBatcher(max_batch=4, wait_s=1.0, slots=slots, metrics=metrics)
    batcher.start()
    barrier = threading.Barrier(4)
    batch = tasks(tiny_model, 4)

    def one(i):
        task = batch[i]
        steps = 2 if i % 2 else 3
        barrier.wait()
        with slots.held():
            return steps, batcher(tiny_model, task.start, task.goal, task.batch, task.obstacles,
                                  task.collision_radius, task.weights, steps, Solver.EULER, task.generator)

    try:
        with ThreadPoolExecutor(4) as pool:
            got = [f.result(timeout=120) for f in [pool.submit(one, i) for i in range(4)]]
    finally:
        batcher.close()
    for i, (steps, sample) in enumerate(got):
        assert sample.evaluations == steps
        assert_same_samples(sample, sample_flow_batch(tiny_model, [fresh(batch[i], 100 + i)], steps, Solver.EULER)[0])
    assert prom.value(metrics.render(1, True), "flowmp_sampler_batch_size_count") >= 2  # two keys, two calls at least


class _BrokenObstacles:
    """An obstacle field whose distance fails: one request's trouble in a merged call."""

    count = 1

    def distance_with_gradient(self, points):
        raise RuntimeError("a broken obstacle field")


def test_a_failing_call_fails_alone(tiny_model):
    metrics = Metrics()
    slots = ComputeSlots(1)
    batcher = SamplerBatcher(max_batch=3, wait_s=2.0, slots=slots, metrics=metrics)
    batcher.start()
    batch = tasks(tiny_model, 3)
    broken = SamplingTask(batch[1].start, batch[1].goal, batch[1].batch, _BrokenObstacles(), ROBOT.collision_radius,
                          GuidanceWeights(collision=1.0, start_fraction=0.0), torch.Generator().manual_seed(1))
    barrier = threading.Barrier(3)

    def one(task):
        barrier.wait()
        with slots.held():
            return batcher(tiny_model, task.start, task.goal, task.batch, task.obstacles, task.collision_radius,
                           task.weights, 2, Solver.EULER, task.generator)

    try:
        with ThreadPoolExecutor(3) as pool:
            futures = [pool.submit(one, t) for t in (batch[0], broken, batch[2])]
            with pytest.raises(RuntimeError, match="broken obstacle field"):
                futures[1].result(timeout=120)
            first, last = futures[0].result(timeout=120), futures[2].result(timeout=120)
    finally:
        batcher.close()
    assert_same_samples(first, sample_flow_batch(tiny_model, [fresh(batch[0], 100)], 2, Solver.EULER)[0])
    assert_same_samples(last, sample_flow_batch(tiny_model, [fresh(batch[2], 102)], 2, Solver.EULER)[0])


def test_closing_fails_waiting_calls_and_refuses_new_ones(tiny_model):
    slots = ComputeSlots(1)
    batcher = SamplerBatcher(max_batch=2, wait_s=0.0, slots=slots, metrics=Metrics())  # never started
    task = tasks(tiny_model, 1)[0]
    result = {}

    def waiting():
        with slots.held():
            try:
                batcher(tiny_model, task.start, task.goal, task.batch, task.obstacles, task.collision_radius,
                        task.weights, 2, Solver.EULER, task.generator)
            except BatcherClosed as exc:
                result["error"] = exc

    thread = threading.Thread(target=waiting)
    thread.start()
    while not batcher._queue:  # the call is queued
        threading.Event().wait(0.01)
    batcher.close()
    thread.join(timeout=10)
    assert isinstance(result.get("error"), BatcherClosed)
    with slots.held(), pytest.raises(BatcherClosed):
        batcher(tiny_model, task.start, task.goal, task.batch, task.obstacles, task.collision_radius, task.weights,
                2, Solver.EULER, task.generator)


def test_whole_plans_are_the_same_merged_or_not(tiny_model):
    """The planner with the batcher as its sampler answers as it does alone (the finish after
    the sampler is each plan's own)."""
    requests = [resolve_request(PlanRequest(robot="point_mass_2d", scene="simple2d", start=(-0.8, -0.8 + 0.1 * i),
                                            goal=(0.8, 0.7), num_trajectories=4 + 3 * i, seed=i,
                                            fallback=FallbackMode.NEVER, timeout_s=120.0),
                                tiny_model) for i in range(4)]
    runner = PlanRunner(max_concurrency=2, max_batch=4, batch_wait_ms=1000.0, metrics=Metrics())
    runner.start()
    try:
        with ThreadPoolExecutor(runner.threads) as pool:
            merged = [f.result(timeout=300) for f in [runner.submit(pool, plan_resolved, r) for r in requests]]
    finally:
        runner.close()
    for request, got in zip(requests, merged):
        alone = plan_resolved(request)
        assert (got.status, got.best, got.num_valid, got.num_sampled) == (alone.status, alone.best, alone.num_valid,
                                                                           alone.num_sampled)
        for a, b in zip(got.trajectories, alone.trajectories):
            assert np.array_equal(a.q, b.q) and np.array_equal(a.qdd, b.qdd) and a.duration == b.duration
    assert prom.value(runner.metrics.render(1, True), "flowmp_sampler_batch_size_count") < 4


# --- through a real server ---------------------------------------------------------------------

BODY = {"robot": "point_mass_2d", "scene": "simple2d", "start": [-0.8, -0.8], "goal": [0.8, 0.75],
        "num_trajectories": 6, "seed": 11, "return": "all", "fallback": "never", "timeout_s": 60.0}


def _answers(base_url: str, bodies: list[dict]) -> list[dict]:
    """The bodies posted at once; the answers without their request ids and timings."""
    barrier = threading.Barrier(len(bodies))

    def one(body):
        with httpx.Client(base_url=base_url, timeout=120.0) as http:
            barrier.wait()
            response = http.post("/plan", json=body)
        assert response.status_code == 200, response.text
        answer = response.json()
        for key in ("request_id", "timing_ms", "planning_time"):
            answer.pop(key, None)
        return answer

    with ThreadPoolExecutor(len(bodies)) as pool:
        return [f.result(timeout=300) for f in [pool.submit(one, b) for b in bodies]]


def test_concurrent_seeded_requests_answer_as_an_unbatched_server(tiny_checkpoints):
    """8 identical seeded requests at once give 8 identical answers, batched or not, and 4
    different ones each get the answer an unbatched server gives them."""
    different = [{**BODY, "seed": 20 + i, "num_trajectories": 3 + i,
                  "obstacles": [{"type": "sphere", "center": [0.2 * i - 0.3, 0.1], "radius": 0.05}]} for i in range(4)]
    with run_server(tiny_settings(tiny_checkpoints, max_batch=1)) as plain:
        reference = _answers(plain.base_url, [BODY])[0]
        unbatched_identical = _answers(plain.base_url, [BODY] * 8)
        expected = [_answers(plain.base_url, [b])[0] for b in different]
    with run_server(tiny_settings(tiny_checkpoints, max_batch=8, batch_wait_ms=300.0)) as batched:
        identical = _answers(batched.base_url, [BODY] * 8)
        mixed = _answers(batched.base_url, different)
        text = httpx.get(f"{batched.base_url}/metrics").text
    assert reference["status"] == "SUCCESS" and len(reference["trajectories"]) == 6
    canon = json.dumps(reference, sort_keys=True)
    assert [a["status"] for a in identical + unbatched_identical] == ["SUCCESS"] * 16
    assert all(json.dumps(a, sort_keys=True) == canon for a in identical + unbatched_identical)
    assert [json.dumps(a, sort_keys=True) for a in mixed] == [json.dumps(a, sort_keys=True) for a in expected]
    # and they were merged: fewer sampler calls than plans
    plans = prom.value(text, "flowmp_sampler_batch_size_sum")
    assert plans == 12 and prom.value(text, "flowmp_sampler_batch_size_count") < plans


def test_a_call_past_its_deadline_is_not_sampled(tiny_model):
    from flowmp.models.budget import Deadline, PlanInterrupted

    metrics = Metrics()
    slots = ComputeSlots(1)
    batcher = SamplerBatcher(max_batch=2, wait_s=2.0, slots=slots, metrics=metrics)
    batcher.start()
    live, late = tasks(tiny_model, 2)
    barrier = threading.Barrier(2)

    def one(task, deadline):
        barrier.wait()
        with slots.held():
            return batcher(tiny_model, task.start, task.goal, task.batch, task.obstacles, task.collision_radius,
                           task.weights, 2, Solver.EULER, task.generator, deadline=deadline)

    try:
        with ThreadPoolExecutor(2) as pool:
            ok = pool.submit(one, live, Deadline.after(60.0))
            gone = pool.submit(one, late, Deadline(at=0.0))  # long past
            with pytest.raises(PlanInterrupted):
                gone.result(timeout=120)
            sample = ok.result(timeout=120)
    finally:
        batcher.close()
    assert_same_samples(sample, sample_flow_batch(tiny_model, [fresh(live, 100)], 2, Solver.EULER)[0])
    text = metrics.render(1, True)
    assert prom.value(text, "flowmp_sampler_batch_trajectories_sum") == live.batch  # the late one never ran
