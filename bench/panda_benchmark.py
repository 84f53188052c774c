"""`flowmp bench --panda`: the Panda on held-out picking queries (ARCHITECTURE.md §6).

Per variant (each scene family of `models.panda_scenes` and the shipped spheres3d, with and
without 2-4 unseen objects, `models.panda_queries`, seeds from BENCHMARK_SEEDS: never drawn for
training or calibration):
- FlowMP through HTTP (a real `flowmp serve` with the shipped checkpoints, the project's client):
  the query's hand pose as `goal_pose` (the service solves the IK), 25 trajectories, length 64,
  the recommended settings, `fallback: auto`. The field's success is read from the same answer:
  the fallback runs only when the field gave no valid trajectory (`min_valid` 1).
- OMPL RRT-Connect + simplify to the instance's goal configuration, then the service's own
  finish (fit, polish, smoothing, retiming, Coal and Ruckig), in this process, same queries.
Every trajectory either calls valid is re-checked afterwards by `bench.panda_recheck`
(Pinocchio + Coal directly, 1 cm sub-steps, limits, ends), outside the timed part.

Writes bench/PANDA.md and bench/panda.csv, and the Panda section of bench/RESULTS.md.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from flowmp.models.baselines.ompl_rrt import plan_rrt_connect
from flowmp.models.fallback import FallbackSettings, path_channels
from flowmp.models.finish import FinishInputs, finish, fit_for_horizon
from flowmp.models.panda_queries import BENCHMARK_SEEDS, PandaHeldOutQuery, panda_queries
from flowmp.models.panda_scenes import FAMILIES, SHIPPED
from flowmp.models.planner import ARM_DENSE
from flowmp.models.polish import PolishConfig
from flowmp.models.smooth import SmoothConfig
from flowmp.models.requests import Limits
from flowmp.models.resolve import resolve_limits
from flowmp.models.robots import get_robot
from flowmp.models.worlds import collision_checker, polish_field

from .csv_rows import read_rows, write_rows
from .motion_quality import MotionStats
from .panda_recheck import PandaRecheck
from .service_benchmark import Server, machine_description

VARIANTS = [(scene, extra) for scene in FAMILIES + SHIPPED for extra in (False, True)]
BATCH, LENGTH = 25, 64
POSE_TOLERANCE = (0.005, 0.02)      # m, rad: a picking pre-grasp
RECHECK_PER_ANSWER = 25             # valid trajectories re-checked per answer (all of a batch)
OMPL_TIME_LIMIT = 2.0               # s
FALLBACK = FallbackSettings()
SECTION = ("<!-- panda:start -->", "<!-- panda:end -->")


@dataclass
class PandaRow:
    scene: str
    extra: bool
    method: str
    queries: int
    success_field: float     # the field alone (FlowMP rows; nan for OMPL)
    success: float           # with the fallback (FlowMP), or the finished path valid (OMPL)
    fraction_valid: float    # of the field's batch (FlowMP), nan for OMPL
    p50_ms: float
    p95_ms: float
    ik_ms: float             # means over the queries
    coal_ms: float
    ruckig_ms: float
    fallback_share: float
    rechecked: int           # trajectories called valid and re-checked
    recheck_rejected: int    # ... that the re-check rejected (target 0)
    duration_s: float = float("nan")
    duration_ratio: float = float("nan")
    normalised_jerk: float = float("nan")
    note: str = ""


@dataclass
class _Answers:
    """What a row keeps for its re-check: (query, trajectories called valid, goal or pose)."""
    items: list = field(default_factory=list)

    def recheck(self) -> tuple[int, int, list[str]]:
        checked, rejected, reasons = 0, 0, []
        for query, trajectories, goal, pose in self.items:
            checker = PandaRecheck(query.all_obstacles)
            for traj in trajectories:
                verdict = checker.verdict(traj, query.start, goal=goal, goal_pose=pose)
                checked += 1
                if not verdict.sound:
                    rejected += 1
                    reasons.append(f"seed {query.seed}: {verdict.reason}")
        return checked, rejected, reasons


def _pose(q: PandaHeldOutQuery):
    return (q.goal_position, q.goal_orientation) + POSE_TOLERANCE


def run_flowmp(client, scene: str, extra: bool, queries: list[PandaHeldOutQuery]) -> PandaRow:
    from flowmp_client import GoalPose

    robot = get_robot("panda")
    motion = MotionStats(resolve_limits(robot, Limits()))
    field_ok, ok, fractions, latencies, ik, coal_ms, ruckig, fell_back = [], [], [], [], [], [], [], []
    answers = _Answers()
    for i, q in enumerate(tqdm(queries, desc=f"panda {scene}{'+extra' if extra else ''} FlowMP", leave=False)):
        pose = GoalPose(q.goal_position, q.goal_orientation, *POSE_TOLERANCE)
        t = time.perf_counter()
        result = client.plan(robot="panda", start=q.start, goal_pose=pose, scene=q.scene,
                             obstacles=[o.to_dict() for o in q.request_obstacles] or None, num_trajectories=BATCH,
                             length=LENGTH, seed=i, return_mode="all", fallback="auto")
        latencies.append((time.perf_counter() - t) * 1e3)
        timing = result.timing_ms
        fallback_ran = timing.fallback > 0
        ok.append(result.num_valid > 0)
        field_ok.append(result.num_valid > 0 and not fallback_ran)
        fractions.append(0.0 if fallback_ran else result.num_valid / BATCH)
        fell_back.append(fallback_ran)
        ik.append(timing.ik), coal_ms.append(timing.collision), ruckig.append(timing.limits)
        valid = [tr for tr in result.trajectories if tr.valid]
        answers.items.append((q, valid[:RECHECK_PER_ANSWER], None, _pose(q)))
        best = result.best
        if best is not None and best.valid:
            motion.add(best.t, best.q, best.qddd)
    checked, rejected, reasons = answers.recheck()
    return PandaRow(scene, extra, "FlowMP (pose goal, fallback auto)", len(queries), float(np.mean(field_ok)),
                    float(np.mean(ok)), float(np.mean(fractions)), *_percentiles(latencies), float(np.mean(ik)),
                    float(np.mean(coal_ms)), float(np.mean(ruckig)), float(np.mean(fell_back)), checked, rejected,
                    **motion.fields(), note=motion.note("; ".join(reasons[:3])))


def run_ompl(scene: str, extra: bool, queries: list[PandaHeldOutQuery]) -> PandaRow:
    """RRT-Connect + simplify to the goal configuration, then the service's finish, as its fallback
    finishes a path (the fallback's polish rate)."""
    robot = get_robot("panda")
    limits = resolve_limits(robot, Limits())
    motion = MotionStats(limits)
    ok, latencies, coal_ms, ruckig = [], [], [], []
    answers = _Answers()
    fit = fit_for_horizon(FALLBACK.path_horizon, FALLBACK.path_control_points)
    for i, q in enumerate(tqdm(queries, desc=f"panda {scene}{'+extra' if extra else ''} OMPL", leave=False)):
        t = time.perf_counter()
        path = plan_rrt_connect(robot, q.all_obstacles, q.start, q.goal, time_limit=OMPL_TIME_LIMIT,
                                simplify=True, seed=i, margin=0.0)  # OMPL as it comes: Coal's verdict, no margin
        if path is None:
            latencies.append((time.perf_counter() - t) * 1e3)
            ok.append(False), coal_ms.append(0.0), ruckig.append(0.0)
            continue
        inputs = FinishInputs(robot, collision_checker(robot, q.all_obstacles), fit,
                              polish_field(robot, q.scene_obstacles, q.obstacles + q.extra), limits, q.start, q.goal,
                              LENGTH, PolishConfig(iterations=FALLBACK.polish_iterations, dense=ARM_DENSE,
                                                   learning_rate=FALLBACK.polish_learning_rate),
                              smooth=SmoothConfig(dense=ARM_DENSE))      # as the service's fallback finishes the arm's paths
        finished, timing = finish(path_channels([path], FALLBACK.path_horizon), inputs)
        latencies.append((time.perf_counter() - t) * 1e3)
        coal_ms.append(timing.collision), ruckig.append(timing.limits)
        best = finished.trajectories[finished.order[0]]
        ok.append(bool(best.valid))
        if best.valid:
            motion.add(best.t, best.q, best.qddd)
            answers.items.append((q, [best], q.goal, None))
    checked, rejected, reasons = answers.recheck()
    nan = float("nan")
    return PandaRow(scene, extra, "OMPL RRT-Connect + simplify + the service's finish", len(queries), nan,
                    float(np.mean(ok)), nan, *_percentiles(latencies), 0.0, float(np.mean(coal_ms)),
                    float(np.mean(ruckig)), nan, checked, rejected, **motion.fields(),
                    note=motion.note(f"to the goal configuration; time limit {OMPL_TIME_LIMIT} s; in-process"
                                     + ("; " + "; ".join(reasons[:3]) if reasons else "")))


def _percentiles(latencies: list[float]) -> tuple[float, float]:
    lat = np.asarray(latencies, dtype=float)
    return float(np.percentile(lat, 50)), float(np.percentile(lat, 95))


def run_panda_benchmark(out_dir: Path, queries: int | None, scenes: list[str] | None = None,
                        checkpoints: Path | None = None) -> Path:
    from flowmp_client import FlowMPClient

    n = queries or 100
    variants = [(s, e) for s, e in VARIANTS if not scenes or s in scenes]
    # a run of some variants keeps an earlier run's rows of the others (--scenes)
    previous = [r for r in read_rows(out_dir / "panda.csv", PandaRow) if (r.scene, r.extra) not in set(variants)] \
        if (out_dir / "panda.csv").exists() else []
    rows: list[PandaRow] = []
    started = time.perf_counter()
    with Server(checkpoints) as server, FlowMPClient(server.url, timeout=120.0) as client:
        for scene, extra in variants:
            held_out = panda_queries(scene, n, BENCHMARK_SEEDS, extra)
            rows.append(run_flowmp(client, scene, extra, held_out))
            rows.append(run_ompl(scene, extra, held_out))
            merged = sorted(previous + rows, key=lambda r: VARIANTS.index((r.scene, r.extra)))
            _write(out_dir, merged, time.perf_counter() - started)
    return out_dir / "PANDA.md"


def _cell(v: float, fmt: str = "{:.0f}") -> str:
    return "n/a" if isinstance(v, float) and math.isnan(v) else fmt.format(v)


def table_lines(rows: list[PandaRow]) -> list[str]:
    lines = ["| scene | extra | method | n | field alone | with fallback | fraction valid | p50 ms | p95 ms | "
             "IK ms | Coal ms | Ruckig ms | fallback ran | re-checked (rejected) | duration s | / toppra | "
             "norm. jerk |", "|" + "---|" * 17]
    pct = lambda v: _cell(100 * v, "{:.0f}%") if not math.isnan(v) else "n/a"
    for r in rows:
        lines.append(f"| {r.scene} | {'yes' if r.extra else 'no'} | {r.method} | {r.queries} | {pct(r.success_field)} | "
                     f"{pct(r.success)} | {_cell(r.fraction_valid, '{:.2f}')} | {_cell(r.p50_ms)} | {_cell(r.p95_ms)} | "
                     f"{_cell(r.ik_ms)} | {_cell(r.coal_ms)} | {_cell(r.ruckig_ms)} | {pct(r.fallback_share)} | "
                     f"{r.rechecked} ({r.recheck_rejected}) | {_cell(r.duration_s, '{:.2f}')} | "
                     f"{_cell(r.duration_ratio, '{:.2f}')} | {_cell(r.normalised_jerk, '{:.1f}')} |")
    return lines


def target_lines(rows: list[PandaRow]) -> list[str]:
    ours = [r for r in rows if r.method.startswith("FlowMP")]
    if not ours:
        return []
    miss = lambda cond: "met" if cond else "missed"
    worst_fallback = min(r.success for r in ours)
    worst_field = min(r.success_field for r in ours)
    rejected = sum(r.recheck_rejected for r in ours)
    worst_p50 = max(r.p50_ms for r in ours)
    return ["## Targets", "",
            f"- With the fallback >= 99% in every variant: lowest {100 * worst_fallback:.0f}% ({miss(worst_fallback >= 0.99)}).",
            f"- The field alone >= 90%: lowest {100 * worst_field:.0f}% ({miss(worst_field >= 0.90)}).",
            f"- 0 trajectories called valid that the re-check rejects: {rejected} of "
            f"{sum(r.rechecked for r in ours)} ({miss(rejected == 0)}).",
            f"- p50 <= 300 ms: highest {worst_p50:.0f} ms ({miss(worst_p50 <= 300)}).", ""]


def _write(out_dir: Path, rows: list[PandaRow], elapsed: float) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    write_rows(out_dir / "panda.csv", rows, PandaRow)
    body = [f"Held-out queries per variant: column n (seeds from {BENCHMARK_SEEDS}); batch {BATCH}, length {LENGTH}; "
            f"pose goals within {POSE_TOLERANCE[0] * 1e3:.0f} mm and {POSE_TOLERANCE[1]} rad. "
            f"Machine: {machine_description()}. Last run {elapsed / 60:.1f} min.", "",
            "Field alone: the answer had a valid trajectory without the fallback running. IK, Coal, Ruckig: "
            "the service's `timing_ms` (ik, collision, limits), means. Duration, ratio to toppra's "
            "time-optimal timing of the same path, and normalised jerk: medians over the valid best "
            "trajectories (bench/motion_quality.py). Re-checked: every trajectory called valid, by Pinocchio + "
            "Coal directly (bench/panda_recheck.py).", "", *table_lines(rows), "", *target_lines(rows)]
    (out_dir / "PANDA.md").write_text("\n".join(["# The Panda: `flowmp bench --panda`", "", *body]) + "\n")
    results = out_dir / "RESULTS.md"
    section = "\n".join([SECTION[0], "## The Panda (`flowmp bench --panda`)", "", *body, SECTION[1]])
    text = results.read_text() if results.exists() else ""
    if SECTION[0] in text and SECTION[1] in text:
        head, rest = text.split(SECTION[0], 1)
        text = head + section + rest.split(SECTION[1], 1)[1]
    else:
        text = text.rstrip() + "\n\n" + section + "\n"
    results.write_text(text)
