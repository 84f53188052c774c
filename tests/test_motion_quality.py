"""The benchmark's motion time, smoothness and stage measures (bench/motion_quality.py,
bench/stage_table.py, bench/csv_rows.py), without a server: the toppra duration ratio, the
normalised jerk, the /metrics parsing, and the rows' CSV round trip (old files included)."""
import csv
import math

import numpy as np
import pytest
import toppra
import toppra.algorithm
import toppra.constraint

from flowmp.bench import stage_table
from flowmp.bench.csv_rows import merge_previous, read_rows, write_rows
from flowmp.bench.motion_quality import MotionStats, duration_ratio, jerk_of, smooth_timed, toppra_duration
from flowmp.bench.service_benchmark import Row, _merge_previous
from flowmp.bench.stage_table import StageRecorder, StageRow, planner_stages, service_counters, stage_table_lines
from flowmp.models.requests import StageTimings
from flowmp.models.resolve import DynamicLimits
from flowmp.service.routers.metrics import Metrics
from flowmp_client.records import Timing

LIMITS = DynamicLimits(np.ones(2), 2.0 * np.ones(2), 10.0 * np.ones(2))


def bent_path(n: int = 50) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    return np.stack([1.4 * s - 0.7, 0.3 * np.sin(np.pi * s)], 1)


def toppra_timed(q: np.ndarray, length: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """The path timed by toppra itself, sampled at `length` even times -> t, q."""
    v, a = LIMITS.velocity, LIMITS.acceleration
    instance = toppra.algorithm.TOPPRA(
        [toppra.constraint.JointVelocityConstraint(np.stack([-v, v], 1)),
         toppra.constraint.JointAccelerationConstraint(np.stack([-a, a], 1))],
        toppra.SplineInterpolator(np.linspace(0.0, 1.0, len(q)), q), gridpoints=np.linspace(0.0, 1.0, 201),
        parametrizer="ParametrizeConstAccel")
    trajectory = instance.compute_trajectory(0, 0)
    t = np.linspace(0.0, trajectory.duration, length)
    return t, trajectory(t)


def test_duration_ratio_is_one_for_toppra_timing_and_two_when_slowed_twice():
    t, q = toppra_timed(bent_path())
    assert duration_ratio(t[-1], q, LIMITS) == pytest.approx(1.0, rel=0.03)
    assert duration_ratio(2 * t[-1], q, LIMITS) == pytest.approx(2.0, rel=0.03)
    stats = MotionStats(LIMITS)
    stats.add(t, q, None)
    stats.add(2 * t, q, None)
    fields = stats.fields()
    assert fields["duration_s"] == pytest.approx(1.5 * t[-1])
    assert fields["duration_ratio"] == pytest.approx(1.5, rel=0.03)
    assert math.isnan(fields["normalised_jerk"])  # no jerk came with them (old servers)
    assert stats.note("x") == "x"


def test_toppra_failures_are_nan_and_counted():
    q = bent_path()
    q[3, 0] = np.nan
    assert math.isnan(toppra_duration(q, LIMITS))
    stats = MotionStats(LIMITS)
    stats.add(np.linspace(0.0, 2.0, len(q)), q, None)
    assert math.isnan(stats.fields()["duration_ratio"]) and stats.toppra_failed == 1
    assert "toppra failed on 1 of 1" in stats.note("through HTTP")


def test_normalised_jerk_of_a_minimum_jerk_line_and_of_the_ompl_smoothing():
    t = np.linspace(0.0, 2.0, 400)
    tau = t / 2.0
    s, jerk = 10 * tau**3 - 15 * tau**4 + 6 * tau**5, (60 - 360 * tau + 360 * tau**2) / 8.0
    q = np.stack([s, 0.5 * s], 1)
    assert jerk_of(t, q, np.stack([jerk, 0.5 * jerk], 1)) == pytest.approx(math.sqrt(360.0), rel=0.01)
    assert math.isnan(jerk_of(t, q, None))
    # the quintic after OMPL: its jerk is the phase derivative of its acceleration, timed within the limits
    ts, qs, qdds, qddds = smooth_timed(np.array([[-0.8, -0.8], [0.0, 0.3], [0.8, 0.8]]), LIMITS)
    np.testing.assert_allclose(qddds[1:-1], np.gradient(qdds, ts, axis=0)[1:-1], rtol=1e-6, atol=1e-6)
    assert np.abs(qddds).max() <= 10.0 * 1.0001 and jerk_of(ts, qs, qddds) >= 18.0
    assert duration_ratio(ts[-1], qs, LIMITS) >= 0.97


SAMPLE = """# HELP flowmp_plans_total Answered plan requests by plan status.
# TYPE flowmp_plans_total counter
flowmp_plans_total{status="NO_VALID_TRAJECTORY"} 1
flowmp_plans_total{status="SUCCESS"} 3
# TYPE flowmp_plan_stage_milliseconds_total counter
flowmp_plan_stage_milliseconds_total{stage="sampling"} 120.500
flowmp_plan_stage_milliseconds_total{stage="serialisation"} 8.250
flowmp_plan_stage_milliseconds_total{stage="validation"} 2.000
flowmp_http_requests_total{path="/plan",method="POST",status="200"} 4
flowmp_ready 1
"""


def test_metrics_text_gives_the_service_stage_counters():
    assert service_counters(SAMPLE) == {"plans": 4.0, "validation": 2.0, "serialisation": 8.25}
    # before the first plan the series are absent: every counter is 0
    assert service_counters("flowmp_ready 1\n") == {"plans": 0.0, "validation": 0.0, "serialisation": 0.0}
    # a server that answers plans but does not count a stage: nan
    older = service_counters('flowmp_plans_total{status="SUCCESS"} 2\n')
    assert older["plans"] == 2.0 and math.isnan(older["validation"]) and math.isnan(older["serialisation"])
    # the service's own rendering reads back
    metrics = Metrics()
    for status in ("SUCCESS", "SUCCESS", "NO_VALID_TRAJECTORY"):
        metrics.observe_plan(status, StageTimings(sampling=10.0, total=20.0), validation_ms=1.5, serialisation_ms=0.5)
    assert service_counters(metrics.render(models_loaded=1, ready=True)) == {
        "plans": 3.0, "validation": pytest.approx(4.5), "serialisation": pytest.approx(1.5)}


def test_stage_row_adds_up_to_the_wall_time(monkeypatch):
    counters = iter([service_counters(""),  # the first row: no plan answered yet
                     {"plans": 2.0, "validation": 2.0, "serialisation": 2.0}])
    monkeypatch.setattr(stage_table, "fetch_counters", lambda url: next(counters))
    recorder = StageRecorder("http://127.0.0.1:1")
    timing = Timing(sampling=10.0, polish=5.0, smoothing=2.0, verification=8.0, timing=3.0, collision=1.0,
                    limits=2.0, fallback=0.0, total=30.0)
    recorder.add(timing, 40.0)
    recorder.add(timing, 44.0)
    row = recorder.row("point_mass_2d", "simple2d", False, "FlowMP rk4-1 (recommended)")
    assert (row.ranking_other, row.setup, row.validation, row.serialisation) == (2.0, 5.0, 1.0, 1.0)
    assert sum(getattr(row, k) for k in stage_table.PLANNER_STAGES) == pytest.approx(row.planner_total)
    assert row.planner_total + row.validation + row.serialisation + row.http_parse == pytest.approx(row.wall)
    old = planner_stages(Timing(sampling=10.0, verification=8.0, total=30.0))  # a server before the parts
    assert math.isnan(old["timing"]) and math.isnan(old["ranking_other"]) and old["sampling"] == 10.0
    lines = stage_table_lines([row])
    assert lines[0] == "## Where the time goes" and "| simple2d | no | FlowMP rk4-1 (recommended) | 10.0 |" in lines[-1]


OLD_HEADER = "robot,scene,extra,method,queries,success,fraction_valid,p50_ms,p95_ms,mean_jerk,note,fallback_share"


def test_rows_keep_the_new_fields_through_results_csv_and_old_files_read_with_nan(tmp_path):
    row = Row("point_mass_2d", "simple2d", False, "FlowMP rk4-1 (recommended)", 3, 1.0, 0.9, 100.0, 150.0, 2.5,
              "through HTTP, client wall time", float("nan"), duration_s=1.7, duration_ratio=1.15, normalised_jerk=23.0)
    raw = Row("point_mass_2d", "simple2d", False, "OMPL RRT-Connect + simplify", 3, 1.0, 1.0, 5.0, 9.0, float("inf"),
              "piecewise linear", normalised_jerk=float("inf"))
    write_rows(tmp_path / "results.csv", [row, raw], Row)
    back = _merge_previous(tmp_path, [])  # nothing measured: every row is kept
    assert back[0] == Row(**{**row.__dict__, "fallback_share": back[0].fallback_share})
    assert math.isnan(back[0].fallback_share) and back[1].normalised_jerk == math.inf and math.isnan(back[1].duration_s)
    # a results.csv from before the motion columns
    old = tmp_path / "old"
    old.mkdir()
    (old / "results.csv").write_text(OLD_HEADER + "\npoint_mass_2d,maze2d,True,FlowMP rk4-1 + fallback,100,1.0,0.5,"
                                     '90.0,120.0,2.9,"through HTTP, client wall time",0.25\n')
    (kept,) = _merge_previous(old, [])
    assert (kept.scene, kept.extra, kept.fallback_share, kept.note) == ("maze2d", True, 0.25,
                                                                       "through HTTP, client wall time")
    assert all(math.isnan(getattr(kept, k)) for k in ("duration_s", "duration_ratio", "normalised_jerk"))
    assert [r.scene for r in _merge_previous(old, [row])] == ["simple2d", "maze2d"]  # VARIANTS order
    # the stage rows merge the same way: a measured variant replaces its rows
    stage = StageRow("point_mass_2d", "maze2d", True, "FlowMP rk4-1 + fallback", 3, sampling=12.0, wall=50.0)
    write_rows(tmp_path / "results-stages.csv", [stage], StageRow)
    assert read_rows(tmp_path / "results-stages.csv", StageRow)[0].sampling == 12.0
    order = {("point_mass_2d", "simple2d", False): 0, ("point_mass_2d", "maze2d", True): 1}
    assert merge_previous(tmp_path / "results-stages.csv", StageRow, [], {("maze2d", True)}, order) == []
    assert len(merge_previous(tmp_path / "results-stages.csv", StageRow, [], {("maze2d", False)}, order)) == 1
    with open(tmp_path / "results.csv") as f:
        assert {"duration_s", "duration_ratio", "normalised_jerk"} <= set(next(csv.reader(f)))


def test_target_lines_name_each_miss():
    from flowmp.bench.service_benchmark import Row
    from flowmp.bench.targets import target_lines

    def row(method, success=1.0, p50=80.0, ratio=1.2, jerk=30.0):
        return Row("point_mass_2d", "maze2d", False, method, 100, success, 0.5, p50, p50 * 2, 1.0,
                   duration_s=2.0, duration_ratio=ratio, normalised_jerk=jerk)

    good = [row("FlowMP euler-4 (recommended)"), row("FlowMP euler-4 + fallback"),
            row("OMPL + simplify + quintic smoothing", jerk=400.0), row("Stoch-GPMP 100 it + polish 15", jerk=25.0)]
    assert target_lines(good)[-1].endswith("| met |")
    bad = [row("FlowMP euler-4 (recommended)", success=0.9), row("FlowMP euler-4 + fallback", p50=130.0, ratio=1.4,
                                                                           jerk=50.0),
           row("OMPL + simplify + quintic smoothing", jerk=40.0), row("Stoch-GPMP 100 it + polish 15", jerk=25.0)]
    verdict = target_lines(bad)[-1]
    for miss in ("field alone 5 points short", "p50 30 ms over", "duration ratio over 1.3",
                 "jerkier than OMPL + quintic smoothing", "over 1.5x Stoch-GPMP's jerk"):
        assert miss in verdict
