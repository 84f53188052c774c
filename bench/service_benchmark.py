"""`flowmp bench`: the point-robot benchmark of the first slice, run end to end on this
machine. The learned planner is measured through the HTTP service (a real uvicorn server
on 127.0.0.1, the project's client); OMPL RRT-Connect + simplification and the no-network
control (bent lines + the same polish) run in-process on the same queries in the same run.

Writes bench/RESULTS.md, bench/results.csv, bench/results-stages.csv (where the time goes,
bench/stage_table.py) and bench/success_latency.png; the motion time and smoothness
columns are bench/motion_quality.py.
"""
from __future__ import annotations

import os
import platform
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from flowmp.models.baselines.ompl_rrt import plan_rrt_connect, resample_path
from flowmp.models.baselines.interface import BaselineQuery, BentLines, run_sampler
from flowmp.models.baselines.stoch_gpmp import StochGPMP
from flowmp.models.collision import CollisionChecker
from flowmp.models.card import UNCALIBRATED
from flowmp.models.fallback import FallbackSettings, path_channels
from flowmp.models.finish import FinishInputs, finish, fit_for_horizon
from flowmp.models.polish import PolishConfig
from flowmp.models.queries import sample_queries
from flowmp.models.registry import ModelRegistry
from flowmp.models.requests import Limits
from flowmp.models.resolve import DynamicLimits, resolve_limits
from flowmp.models.robots import get_robot
from flowmp.models.scenes import ObstacleTensors, load_scene

from .csv_rows import merge_previous, write_rows
from .motion_quality import MotionStats, smooth_timed
from .targets import target_lines
from .stage_table import StageRecorder, StageRow, stage_table_lines

VARIANTS = [("point_mass_2d", s, extra) for s in ("simple2d", "dense2d", "narrow_passage2d", "maze2d")
            for extra in (False, True)] + [("point_mass_3d", "spheres3d", False), ("point_mass_3d", "spheres3d", True)]
BATCH = 25
LENGTH = 64
FALLBACK = FallbackSettings()  # how the service's fallback finishes an RRT-Connect path
STOCH_GPMP_QUERIES = 10  # ~1.5-3 s a query: the first queries of each variant


@dataclass
class Row:
    robot: str
    scene: str
    extra: bool
    method: str
    queries: int
    success: float
    fraction_valid: float
    p50_ms: float
    p95_ms: float
    mean_jerk: float
    note: str = ""
    fallback_share: float = float("nan")  # answers in which the fallback stage ran (FlowMP + fallback rows)
    # medians over the queries with a valid best trajectory (bench/motion_quality.py)
    duration_s: float = float("nan")
    duration_ratio: float = float("nan")  # / toppra's time-optimal velocity + acceleration timing of its path
    normalised_jerk: float = float("nan")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """`flowmp serve` in a subprocess on a free loopback port."""

    def __init__(self, checkpoints: Path | None = None, env: dict[str, str] | None = None):
        self.port = _free_port()
        args = [sys.executable, "-m", "flowmp.service.cli", "serve", "--port", str(self.port), "--log-level", "warning"]
        if checkpoints:
            args += ["--checkpoints", str(checkpoints)]
        self.proc = subprocess.Popen(args, env={**os.environ, **(env or {})})
        self.url = f"http://127.0.0.1:{self.port}"

    def __enter__(self):
        import httpx

        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                health = httpx.get(self.url + "/health", timeout=2)
                if health.status_code == 200 and health.json().get("ready", True):
                    return self
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None:
                raise RuntimeError("the benchmark server exited during start-up")
            time.sleep(0.5)
        raise RuntimeError("the benchmark server did not become healthy in 120 s")

    def __exit__(self, *exc):
        self.proc.terminate()
        self.proc.wait(timeout=30)


def rms_jerk(t: np.ndarray, qdd: np.ndarray) -> float:
    """Root-mean-square jerk magnitude of a timed trajectory (finite difference of qdd)."""
    jerk = np.diff(qdd, axis=0) / np.diff(t)[:, None]
    return float(np.sqrt((jerk**2).sum(axis=1).mean()))


def _summary(robot, scene, extra, method, successes, fractions, latencies, jerks, motion: MotionStats, note="",
             fallback_runs: list[bool] | None = None) -> Row:
    lat = np.asarray(latencies)
    return Row(robot, scene, extra, method, len(successes), float(np.mean(successes)), float(np.mean(fractions)),
               float(np.percentile(lat, 50)), float(np.percentile(lat, 95)),
               float(np.nanmean(jerks)) if np.isfinite(jerks).any() else float("nan"), motion.note(note),
               float(np.mean(fallback_runs)) if fallback_runs else float("nan"), **motion.fields())


def run_flowmp(client, robot, scene, extra_obstacles, queries, options: dict, label: str,
               stages: list[StageRow] | None = None) -> Row:
    """One FlowMP row through HTTP; with `stages`, its "where the time goes" row is appended."""
    successes, fractions, latencies, jerks, fallback_runs = [], [], [], [], []
    motion = MotionStats(resolve_limits(robot, Limits()))
    recorder = StageRecorder(client.base_url) if stages is not None else None
    for i, q in enumerate(tqdm(queries, desc=f"{scene}{'+extra' if extra_obstacles else ''} {label}", leave=False)):
        t = time.perf_counter()
        result = client.plan(robot=robot.name, start=q.start.tolist(), goal=q.goal.tolist(), scene=scene,
                             obstacles=[o.to_dict() for o in extra_obstacles] or None, num_trajectories=BATCH,
                             length=LENGTH, seed=i, return_mode="best", **options)
        latencies.append((time.perf_counter() - t) * 1e3)
        if recorder is not None:
            recorder.add(result.timing_ms, latencies[-1])
        successes.append(result.num_valid > 0)
        # fraction valid of the field's batch: the fallback runs only when the field gave fewer
        # than min_valid (1) valid, i.e. none, so its trajectories must not count
        fractions.append(0.0 if result.timing_ms.fallback > 0 else result.num_valid / BATCH)
        fallback_runs.append(result.timing_ms.fallback > 0)
        best = result.best
        jerks.append(rms_jerk(np.asarray(best.t), np.asarray(best.qdd)) if best is not None else np.nan)
        if best is not None and best.valid:
            motion.add(best.t, best.q, best.qddd)
    if recorder is not None:
        stages.append(recorder.row(robot.name, scene, bool(extra_obstacles), label))
    return _summary(robot.name, scene, bool(extra_obstacles), label, successes, fractions, latencies, jerks, motion,
                    note="through HTTP, client wall time",
                    fallback_runs=fallback_runs if options.get("fallback") != "never" else None)


def run_control(robot, obstacles, queries, polish_iterations: int, bend: float) -> Row:
    """25 bent straight lines + the same polish, in-process (no network at all)."""
    return run_baseline(robot, obstacles, queries, BentLines(bend=bend), polish_iterations,
                        f"bent lines (bend {bend}) + polish {polish_iterations}")


def run_baseline(robot, obstacles, queries, sampler, polish_iterations: int, label: str) -> Row:
    """A baseline sampler's batch through the service's finish (fit, polish, smoothing,
    retiming, checks, ranking), in-process."""
    successes, fractions, latencies, jerks = [], [], [], []
    motion = MotionStats(resolve_limits(robot, Limits()))
    for i, q in enumerate(queries):
        query = BaselineQuery(robot, q.start, q.goal, tuple(obstacles), batch=BATCH, horizon=64, seed=i)
        verified, timing = run_sampler(sampler, query, polish_iterations, LENGTH)
        latencies.append(timing.total)
        valid = [tr for tr in verified.trajectories if tr.valid]
        successes.append(bool(valid))
        fractions.append(len(valid) / BATCH)
        best = verified.trajectories[verified.order[0]]
        jerks.append(rms_jerk(best.t, best.qdd) if best.valid else np.nan)
        if best.valid:
            motion.add(best.t, best.q, best.qddd)
    return _summary(robot.name, "", False, label, successes, fractions, latencies, jerks, motion,
                    note="in-process, no network")


def smooth_path(robot, path: np.ndarray, limits: DynamicLimits, n_via: int = 12):
    """Rest-to-rest quintic through the simplified path resampled by arc length, timed with
    the same rule as ours: the smoothing an engineer would put after OMPL -> t, q, qdd
    (motion_quality.smooth_timed also gives its jerk)."""
    return smooth_timed(path, limits, n_via)[:3]


def run_ompl(robot, obstacles, queries, time_limit: float = 1.0) -> tuple[Row, Row, Row]:
    checker = CollisionChecker(robot, obstacles)
    limits = resolve_limits(robot, Limits())
    raw_ok, smooth_ok, latencies, jerks = [], [], [], []
    motion, finished_motion, finished_ok, finished_ms = MotionStats(limits), MotionStats(limits), [], []
    tensors = ObstacleTensors.from_obstacles(obstacles, robot.dof)
    for i, q in enumerate(queries):
        t = time.perf_counter()
        path = plan_rrt_connect(robot, obstacles, q.start, q.goal, time_limit=time_limit, simplify=True, seed=i)
        latencies.append((time.perf_counter() - t) * 1e3)
        if path is None:
            raw_ok.append(False); smooth_ok.append(False); finished_ok.append(False); jerks.append(np.nan)
            finished_ms.append(latencies[-1])
            continue
        dense = resample_path(path, 512)
        raw_ok.append(bool(checker.check(dense[None]).collision_free[0]))
        t_finish = time.perf_counter()
        finished, _ = finish(path_channels([path], FALLBACK.path_horizon),
                             FinishInputs(robot, checker, fit_for_horizon(FALLBACK.path_horizon, FALLBACK.path_control_points),
                                          tensors, limits, q.start, q.goal, LENGTH,
                                          PolishConfig(iterations=FALLBACK.polish_iterations,
                                                       learning_rate=FALLBACK.polish_learning_rate)))
        finished_ms.append(latencies[-1] + (time.perf_counter() - t_finish) * 1e3)
        best = finished.trajectories[0]
        finished_ok.append(best.valid)
        if best.valid:
            finished_motion.add(best.t, best.q, best.qddd)
        ts, qs, qdds, qddds = smooth_timed(path, limits)
        smooth_ok.append(bool(checker.check(qs[None]).collision_free[0]) and bool(np.all(np.abs(qs) <= 1)))
        jerks.append(rms_jerk(ts, qdds))
        if smooth_ok[-1]:
            motion.add(ts, qs, qddds)
    base = dict(robot=robot.name, scene="", extra=False, queries=len(queries),
                p50_ms=float(np.percentile(latencies, 50)), p95_ms=float(np.percentile(latencies, 95)))
    raw = Row(method="OMPL RRT-Connect + simplify", success=float(np.mean(raw_ok)), fraction_valid=float(np.mean(raw_ok)),
              mean_jerk=float("inf"), note=f"piecewise linear; time limit {time_limit} s",
              normalised_jerk=float("inf") if any(raw_ok) else float("nan"), **base)
    smooth = Row(method="OMPL + simplify + quintic smoothing", success=float(np.mean(smooth_ok)),
                 fraction_valid=float(np.mean(smooth_ok)), mean_jerk=float(np.nanmean(jerks)) if np.isfinite(jerks).any() else float("nan"),
                 note=motion.note("jerk of the smoothed, timed path; success = smoothed path still collision-free"),
                 **motion.fields(), **base)
    finished = Row(method="OMPL + simplify + the service's finish", success=float(np.mean(finished_ok)),
                   fraction_valid=float(np.mean(finished_ok)), mean_jerk=float("nan"),
                   note=finished_motion.note("the fallback's treatment of a path: fit at 64 control points, polish, "
                                             "smoothing, retiming, checks; latency = RRT-Connect + that finish"),
                   **{**finished_motion.fields(), **base, "p50_ms": float(np.percentile(finished_ms, 50)),
                      "p95_ms": float(np.percentile(finished_ms, 95))})
    return raw, smooth, finished


def machine_description() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}, Python {platform.python_version()}"


def run_benchmark(quick: bool, out_dir: Path, queries: int | None, seed: int, scenes: list[str] | None,
                  paper_queries: int | None = None) -> int:
    from flowmp_client import FlowMPClient

    n = queries or (10 if quick else 100)
    # 30 RK4 steps cost 120 network evaluations per request (~1-2 s on this CPU): the paper's
    # setting is measured on the first `paper_queries` of the same queries.
    paper_queries = min(n, paper_queries or n)
    stoch_queries = min(n, STOCH_GPMP_QUERIES)
    out_dir.mkdir(parents=True, exist_ok=True)
    registry = ModelRegistry.from_directory(device="cpu")
    variants = [v for v in VARIANTS if not scenes or v[1] in scenes]
    rows: list[Row] = []
    stage_rows: list[StageRow] = []  # "where the time goes": the recommended and + fallback rows
    started = time.perf_counter()
    with Server() as server, FlowMPClient(server.url, timeout=600) as client:
        for robot_name, scene_name, extra in variants:
            robot = get_robot(robot_name)
            scene = load_scene(scene_name)
            extra_obstacles = scene.extra_obstacles if extra else ()
            obstacles = scene.obstacles + tuple(extra_obstacles)
            qs = sample_queries(robot, obstacles, n, seed=seed + (1 if extra else 0))
            model = registry.select(robot_name, scene_name)
            rec = model.card.recommended
            label_rec = f"FlowMP {rec.solver.value}-{rec.steps} (recommended)"
            paper = {"solver": UNCALIBRATED.solver.value, "steps": UNCALIBRATED.steps}
            alone = {"fallback": "never"}  # the learned field alone, as the tables before the fallback stage
            new = [run_flowmp(client, robot, scene_name, extra_obstacles, qs, alone, label_rec, stage_rows),
                   run_flowmp(client, robot, scene_name, extra_obstacles, qs, {"fallback": "auto"},
                              f"FlowMP {rec.solver.value}-{rec.steps} + fallback", stage_rows),
                   run_flowmp(client, robot, scene_name, extra_obstacles, qs[:paper_queries],
                              paper | alone, f"FlowMP {paper['solver']}-{paper['steps']} (paper)"),
                   # the control gets at least the paper's polish
                   *(run_control(robot, obstacles, qs, max(UNCALIBRATED.polish_iterations, rec.polish_iterations),
                                 bend) for bend in (0.1, 0.3)),
                   *run_ompl(robot, obstacles, qs),
                   # the smoothest baseline of the paper tables, on the first queries (~1.5 s each)
                   run_baseline(robot, obstacles, qs[:stoch_queries], StochGPMP(iterations=100), rec.polish_iterations,
                                f"Stoch-GPMP 100 it + polish {rec.polish_iterations}")]
            for r in new:
                r.scene, r.extra = scene_name, bool(extra)
            rows.extend(new)
            _write(out_dir, rows, registry, n, seed, quick, time.perf_counter() - started, paper_queries, scenes,
                   stage_rows)
    _write(out_dir, rows, registry, n, seed, quick, time.perf_counter() - started, paper_queries, scenes, stage_rows)
    _flow_figures(out_dir, registry, [v[1] for v in variants if v[0] == "point_mass_2d"], seed)
    print((out_dir / "RESULTS.md").read_text())
    return 0


_ORDER = {v: i for i, v in enumerate(dict.fromkeys((r, s, e) for r, s, e in VARIANTS))}


def _merge_previous(out_dir: Path, rows: list[Row]) -> list[Row]:
    """Rows of earlier runs (e.g. `--scenes maze2d`) for variants this run did not measure
    (an older results.csv without the motion columns reads with nan there)."""
    return merge_previous(out_dir / "results.csv", Row, rows, {(r.scene, r.extra) for r in rows}, _ORDER)


def _write(out_dir: Path, rows: list[Row], registry: ModelRegistry, n: int, seed: int, quick: bool, elapsed: float,
           paper_queries: int | None = None, scenes: list[str] | None = None, stage_rows: list[StageRow] = ()):
    measured = sorted({r.scene for r in rows})
    stage_rows = merge_previous(out_dir / "results-stages.csv", StageRow, stage_rows,
                                {(r.scene, r.extra) for r in rows}, _ORDER)
    rows = _merge_previous(out_dir, rows)
    kept = sorted({r.scene for r in rows} - set(measured))
    write_rows(out_dir / "results.csv", rows, Row)
    write_rows(out_dir / "results-stages.csv", stage_rows, StageRow)
    command = ("flowmp bench" + (" --quick" if quick else "") + (f" --queries {n}" if n not in (10, 100) else "")
               + (f" --paper-queries {paper_queries}" if paper_queries and paper_queries < n else "")
               + (f" --scenes {' '.join(scenes)}" if scenes else ""))
    lines = ["# Benchmark results", "",
             f"Machine: {machine_description()}, no GPU. Command: `{command}` (seed {seed}). "
             f"Wall time of the run: {elapsed / 60:.1f} min."
             + (f" The rows of {', '.join(kept)} are kept from the previous run (results.csv)." if kept else ""), "",
             f"{n} start/goal queries per scene, drawn with a fixed seed from free space (at least 1.0 apart), "
             f"never the training seed; {BATCH} trajectories of {LENGTH} waypoints per query. FlowMP rows go "
             "through the HTTP service (latency = client wall time per request); the control and OMPL run "
             "in-process. Success = at least one valid trajectory (Coal collision-free, within limits: "
             "certified by the timing's spline bounds or by Ruckig per segment, exact endpoints); fraction "
             "valid = valid / 25; jerk = RMS jerk of the best trajectory (m/s^3). FlowMP rows are the learned "
             "field alone (`fallback: never`) except `+ fallback` (`fallback: auto`, the service default: "
             "RRT-Connect paths through the same finish when the field gives no valid trajectory); its "
             "fraction valid counts the field's batch only, and `fallback ran` is the share of answers in "
             "which the fallback stage ran.", "",
             "Motion time and smoothness, medians over the queries whose best trajectory is valid (n/a: "
             "none was): `duration s` is the best trajectory's duration. `duration / optimal` divides it by "
             "the time-optimal timing of its own path within the robot's default velocity and acceleration "
             "limits (toppra, no jerk limit), so 1 is the floor and ~1.1-1.2 is what a jerk limit leaves; "
             "paths toppra fails on are left out and counted in the note. `normalised jerk` = "
             "sqrt(T^5 / (2 D^2) * integral of |jerk|^2 dt), T the duration and D the path length: "
             "dimensionless, ~19 for a minimum-jerk straight line, lower is smoother (inf: piecewise linear).", "",
             "| scene | extra obstacles | method | success | mean fraction valid | fallback ran | p50 ms | p95 ms | "
             "RMS jerk | duration s | duration / optimal | normalised jerk |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    num = lambda v, fmt: "n/a" if np.isnan(v) else format(v, fmt)
    for r in rows:
        share = "" if np.isnan(r.fallback_share) else f"{100 * r.fallback_share:.0f}%"
        lines.append(f"| {r.scene} | {'yes' if r.extra else 'no'} | {r.method} | {100 * r.success:.0f}% | "
                     f"{r.fraction_valid:.2f} | {share} | {r.p50_ms:.0f} | {r.p95_ms:.0f} | {r.mean_jerk:.1f} | "
                     f"{num(r.duration_s, '.2f')} | {num(r.duration_ratio, '.2f')} | {num(r.normalised_jerk, '.1f')} |")
    lines += ["", *stage_table_lines(stage_rows)]
    lines += ["", "## Against the targets of \"every solvable request answered\"", "", *target_lines(rows)]
    lines += ["", "## Against the targets of the point-mass slice", "", *target_summary(rows)]
    lines += ["", "## Solver choice (from each card's calibration, `flowmp calibrate`)", ""]
    for m in registry.models.values():
        rec = m.card.recommended
        lines.append(f"**{m.id}**: recommended {rec.solver.value} x {rec.steps} steps, polish "
                     f"{rec.polish_iterations} — {rec.chosen_by}")
        table = rec.solver_table
        if table:
            lines += ["", "| solver | steps | network evaluations | success | fraction valid | p50 ms |", "|---|---|---|---|---|---|"]
            for t in sorted(table, key=lambda t: (t["evaluations"], t["solver"])):
                lines.append(f"| {t['solver']} | {t['steps']} | {t['evaluations']} | {100 * t['success']:.0f}% | "
                             f"{t['fraction_valid']:.2f} | {t['latency_ms_p50']:.0f} |")
        for key, label in (("guidance_table", "collision"), ("polish_table", "polish_iterations")):
            extra = getattr(rec, key)
            if extra:
                lines += ["", f"| {label} | success | fraction valid | p50 ms |", "|---|---|---|---|"]
                lines += [f"| {t[label]} | {100 * t['success']:.0f}% | {t['fraction_valid']:.2f} | "
                          f"{t['latency_ms_p50']:.0f} |" for t in extra]
        lines.append("")
    (out_dir / "RESULTS.md").write_text("\n".join(lines) + "\n")
    _plot(out_dir, rows)


def success_target(scene: str, extra: bool) -> float:
    """Issue targets: >= 99% on simple2d, dense2d and spheres3d, >= 95% on narrow_passage2d,
    maze2d and every scene with extra obstacles."""
    return 0.99 if scene in ("simple2d", "dense2d", "spheres3d") and not extra else 0.95


P50_TARGET_MS = 150.0


def target_summary(rows: list[Row]) -> list[str]:
    """One line per scene variant: the recommended FlowMP row against the success and p50
    targets, and against the better of the two no-network controls."""
    out = ["| scene | extra | FlowMP success (target) | fraction valid | p50 ms (target 150) | best control: success, "
           "fraction valid | verdict |", "|---|---|---|---|---|---|---|"]
    for scene, extra in dict.fromkeys((r.scene, r.extra) for r in rows):
        mine = [r for r in rows if (r.scene, r.extra) == (scene, extra)]
        ours = next((r for r in mine if r.method.endswith("(recommended)")), None)
        controls = [r for r in mine if r.method.startswith("bent lines")]
        if ours is None:
            continue
        target = success_target(scene, extra)
        control = max((r.success for r in controls), default=float("nan"))
        control_fraction = max((r.fraction_valid for r in controls), default=float("nan"))
        misses = []
        if ours.success < target:
            misses.append(f"success {100 * (target - ours.success):.0f} points short")
        if ours.p50_ms > P50_TARGET_MS:
            misses.append(f"p50 {ours.p50_ms - P50_TARGET_MS:.0f} ms over")
        if scene in ("maze2d", "narrow_passage2d"):
            # clearly above: 5 points more success, or half as many valid trajectories again
            if not (ours.success > control + 0.05 or ours.fraction_valid >= 1.5 * control_fraction):
                misses.append("not clearly above the control")
        out.append(f"| {scene} | {'yes' if extra else 'no'} | {100 * ours.success:.0f}% ({100 * target:.0f}%) | "
                   f"{ours.fraction_valid:.2f} | {ours.p50_ms:.0f} | {100 * control:.0f}%, {control_fraction:.2f} | "
                   f"{'; '.join(misses) or 'met'} |")
    return out


def _plot(out_dir: Path, rows: list[Row]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(dict.fromkeys((r.scene, r.extra) for r in rows))
    methods = list(dict.fromkeys(r.method.split(" (")[0] if r.method.startswith("FlowMP") else r.method for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(14, 4.5))
    width = 0.8 / max(len(methods), 1)
    for j, method in enumerate(methods):
        sel = [next((r for r in rows if (r.scene, r.extra) == v and r.method.startswith(method)), None) for v in variants]
        xs = np.arange(len(variants)) + j * width
        axes[0].bar(xs, [100 * r.success if r else 0 for r in sel], width, label=method)
        axes[1].bar(xs, [r.p50_ms if r else 0 for r in sel], width, label=method)
    for ax, title in zip(axes, ("success (%)", "p50 latency (ms)")):
        ax.set_xticks(np.arange(len(variants)) + 0.4 - width / 2)
        ax.set_xticklabels([f"{s}{'+x' if e else ''}" for s, e in variants], rotation=30, ha="right")
        ax.set_title(title)
    axes[1].set_yscale("log")
    axes[0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(out_dir / "success_latency.png", dpi=110)
    plt.close(fig)


def _flow_figures(out_dir: Path, registry: ModelRegistry, scenes: list[str], seed: int) -> None:
    """The paper's Fig. 2/3 for our model: samples over flow time and the final profiles."""
    from .figures import plot_flow

    for scene_name in dict.fromkeys(scenes):
        model = registry.select("point_mass_2d", scene_name)
        scene = load_scene(scene_name)
        (query,) = sample_queries(get_robot("point_mass_2d"), scene.obstacles, 1, seed=seed + 7)
        plot_flow(model, scene, query.start.tolist(), query.goal.tolist(), out_dir / f"flow_{scene_name}.png", seed=seed)
