"""`flowmp bench`: the point-robot benchmark of the first slice, run end to end on this
machine. The learned planner is measured through the HTTP service (a real uvicorn server
on 127.0.0.1, the project's client); OMPL RRT-Connect + simplification and the no-network
control (bent lines + the same polish) run in-process on the same queries in the same run.

Writes bench/RESULTS.md, bench/results.csv and bench/success_latency.png.
"""
from __future__ import annotations

import csv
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
from flowmp.models.collision import CollisionChecker
from flowmp.models.card import UNCALIBRATED
from flowmp.models.queries import sample_queries
from flowmp.models.registry import ModelRegistry
from flowmp.models.requests import Limits
from flowmp.models.resolve import DynamicLimits, resolve_limits
from flowmp.models.robots import get_robot
from flowmp.models.scenes import load_scene
from flowmp.models.splines import minimum_duration, via_point_operators

VARIANTS = [("point_mass_2d", s, extra) for s in ("simple2d", "dense2d", "narrow_passage2d", "maze2d")
            for extra in (False, True)] + [("point_mass_3d", "spheres3d", False), ("point_mass_3d", "spheres3d", True)]
BATCH = 25
LENGTH = 64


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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """`flowmp serve` in a subprocess on a free loopback port."""

    def __init__(self, checkpoints: Path | None = None):
        self.port = _free_port()
        args = [sys.executable, "-m", "flowmp.service.cli", "serve", "--port", str(self.port), "--log-level", "warning"]
        if checkpoints:
            args += ["--checkpoints", str(checkpoints)]
        self.proc = subprocess.Popen(args)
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


def _summary(robot, scene, extra, method, successes, fractions, latencies, jerks, note="",
             fallback_runs: list[bool] | None = None) -> Row:
    lat = np.asarray(latencies)
    return Row(robot, scene, extra, method, len(successes), float(np.mean(successes)), float(np.mean(fractions)),
               float(np.percentile(lat, 50)), float(np.percentile(lat, 95)),
               float(np.nanmean(jerks)) if np.isfinite(jerks).any() else float("nan"), note,
               float(np.mean(fallback_runs)) if fallback_runs else float("nan"))


def run_flowmp(client, robot, scene, extra_obstacles, queries, options: dict, label: str) -> Row:
    successes, fractions, latencies, jerks, fallback_runs = [], [], [], [], []
    for i, q in enumerate(tqdm(queries, desc=f"{scene}{'+extra' if extra_obstacles else ''} {label}", leave=False)):
        t = time.perf_counter()
        result = client.plan(robot=robot.name, start=q.start.tolist(), goal=q.goal.tolist(), scene=scene,
                             obstacles=[o.to_dict() for o in extra_obstacles] or None, num_trajectories=BATCH,
                             length=LENGTH, seed=i, return_mode="best", **options)
        latencies.append((time.perf_counter() - t) * 1e3)
        successes.append(result.num_valid > 0)
        # fraction valid of the field's batch: the fallback runs only when the field gave fewer
        # than min_valid (1) valid, i.e. none, so its trajectories must not count
        fractions.append(0.0 if result.timing_ms.fallback > 0 else result.num_valid / BATCH)
        fallback_runs.append(result.timing_ms.fallback > 0)
        best = result.best
        jerks.append(rms_jerk(np.asarray(best.t), np.asarray(best.qdd)) if best is not None else np.nan)
    return _summary(robot.name, scene, bool(extra_obstacles), label, successes, fractions, latencies, jerks,
                    note="through HTTP, client wall time",
                    fallback_runs=fallback_runs if options.get("fallback") != "never" else None)


def run_control(robot, obstacles, queries, polish_iterations: int, bend: float) -> Row:
    """25 bent straight lines + the same polish, in-process (no network at all)."""
    sampler = BentLines(bend=bend)
    successes, fractions, latencies, jerks = [], [], [], []
    for i, q in enumerate(queries):
        query = BaselineQuery(robot, q.start, q.goal, tuple(obstacles), batch=BATCH, horizon=64, seed=i)
        verified, timing = run_sampler(sampler, query, polish_iterations, LENGTH)
        latencies.append(timing.total)
        valid = [tr for tr in verified.trajectories if tr.valid]
        successes.append(bool(valid))
        fractions.append(len(valid) / BATCH)
        best = verified.trajectories[verified.order[0]]
        jerks.append(rms_jerk(best.t, best.qdd) if best.valid else np.nan)
    return _summary(robot.name, "", False, f"bent lines (bend {bend}) + polish {polish_iterations}", successes,
                    fractions, latencies, jerks, note="in-process, no network")


def smooth_path(robot, path: np.ndarray, limits: DynamicLimits, n_via: int = 12):
    """Rest-to-rest quintic through the simplified path resampled by arc length, timed with
    the same rule as ours: the smoothing an engineer would put after OMPL."""
    via = resample_path(path, n_via + 2)
    d0, d1, d2 = via_point_operators(n_via, 1024)
    ev = lambda m: torch.as_tensor(m @ via)[None]
    s, s1, s2 = ev(d0), ev(d1), ev(d2)
    s3 = torch.as_tensor(np.gradient(s2[0].numpy(), 1.0 / 1023, axis=0))[None]
    as_t = lambda v: torch.as_tensor(v, dtype=torch.float64)
    T = float(minimum_duration(s1, s2, s3, as_t(limits.velocity), as_t(limits.acceleration), as_t(limits.jerk),
                               margin=1.01)[0])
    t = np.linspace(0, T, 1024)
    return t, s[0].numpy(), s2[0].numpy() / T**2


def run_ompl(robot, obstacles, queries, time_limit: float = 1.0) -> tuple[Row, Row]:
    checker = CollisionChecker(robot, obstacles)
    limits = resolve_limits(robot, Limits())
    raw_ok, smooth_ok, latencies, jerks = [], [], [], []
    for i, q in enumerate(queries):
        t = time.perf_counter()
        path = plan_rrt_connect(robot, obstacles, q.start, q.goal, time_limit=time_limit, simplify=True, seed=i)
        latencies.append((time.perf_counter() - t) * 1e3)
        if path is None:
            raw_ok.append(False); smooth_ok.append(False); jerks.append(np.nan)
            continue
        dense = resample_path(path, 512)
        raw_ok.append(bool(checker.check(dense[None]).collision_free[0]))
        ts, qs, qdds = smooth_path(robot, path, limits)
        smooth_ok.append(bool(checker.check(qs[None]).collision_free[0]) and bool(np.all(np.abs(qs) <= 1)))
        jerks.append(rms_jerk(ts, qdds))
    base = dict(robot=robot.name, scene="", extra=False, queries=len(queries),
                p50_ms=float(np.percentile(latencies, 50)), p95_ms=float(np.percentile(latencies, 95)))
    raw = Row(method="OMPL RRT-Connect + simplify", success=float(np.mean(raw_ok)), fraction_valid=float(np.mean(raw_ok)),
              mean_jerk=float("inf"), note=f"piecewise linear; time limit {time_limit} s", **base)
    smooth = Row(method="OMPL + simplify + quintic smoothing", success=float(np.mean(smooth_ok)),
                 fraction_valid=float(np.mean(smooth_ok)), mean_jerk=float(np.nanmean(jerks)) if np.isfinite(jerks).any() else float("nan"),
                 note="jerk of the smoothed, timed path; success = smoothed path still collision-free", **base)
    return raw, smooth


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
    out_dir.mkdir(parents=True, exist_ok=True)
    registry = ModelRegistry.from_directory(device="cpu")
    variants = [v for v in VARIANTS if not scenes or v[1] in scenes]
    rows: list[Row] = []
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
            new = [run_flowmp(client, robot, scene_name, extra_obstacles, qs, alone, label_rec),
                   run_flowmp(client, robot, scene_name, extra_obstacles, qs, {"fallback": "auto"},
                              f"FlowMP {rec.solver.value}-{rec.steps} + fallback"),
                   run_flowmp(client, robot, scene_name, extra_obstacles, qs[:paper_queries],
                              paper | alone, f"FlowMP {paper['solver']}-{paper['steps']} (paper)"),
                   # the control gets at least the paper's polish
                   *(run_control(robot, obstacles, qs, max(UNCALIBRATED.polish_iterations, rec.polish_iterations),
                                 bend) for bend in (0.1, 0.3)),
                   *run_ompl(robot, obstacles, qs)]
            for r in new:
                r.scene, r.extra = scene_name, bool(extra)
            rows.extend(new)
            _write(out_dir, rows, registry, n, seed, quick, time.perf_counter() - started, paper_queries, scenes)
    _write(out_dir, rows, registry, n, seed, quick, time.perf_counter() - started, paper_queries, scenes)
    _flow_figures(out_dir, registry, [v[1] for v in variants if v[0] == "point_mass_2d"], seed)
    print((out_dir / "RESULTS.md").read_text())
    return 0


def _merge_previous(out_dir: Path, rows: list[Row]) -> list[Row]:
    """Rows of earlier runs (e.g. `--scenes maze2d`) for variants this run did not measure."""
    path = out_dir / "results.csv"
    if not path.exists():
        return rows
    measured = {(r.scene, r.extra) for r in rows}
    previous = []
    with open(path) as f:
        for d in csv.DictReader(f):
            row = Row(d["robot"], d["scene"], d["extra"] == "True", d["method"], int(d["queries"]), float(d["success"]),
                      float(d["fraction_valid"]), float(d["p50_ms"]), float(d["p95_ms"]), float(d["mean_jerk"]), d["note"],
                      float(d.get("fallback_share") or "nan"))
            if (row.scene, row.extra) not in measured:
                previous.append(row)
    order = {v: i for i, v in enumerate(dict.fromkeys((r, s, e) for r, s, e in VARIANTS))}
    merged = previous + rows
    merged.sort(key=lambda r: order.get((r.robot, r.scene, r.extra), 99))
    return merged


def _write(out_dir: Path, rows: list[Row], registry: ModelRegistry, n: int, seed: int, quick: bool, elapsed: float,
           paper_queries: int | None = None, scenes: list[str] | None = None):
    measured = sorted({r.scene for r in rows})
    rows = _merge_previous(out_dir, rows)
    kept = sorted({r.scene for r in rows} - set(measured))
    fields = list(Row.__dataclass_fields__)
    with open(out_dir / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: getattr(r, k) for k in fields})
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
             "| scene | extra obstacles | method | success | mean fraction valid | fallback ran | p50 ms | p95 ms | "
             "RMS jerk |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        share = "" if np.isnan(r.fallback_share) else f"{100 * r.fallback_share:.0f}%"
        lines.append(f"| {r.scene} | {'yes' if r.extra else 'no'} | {r.method} | {100 * r.success:.0f}% | "
                     f"{r.fraction_valid:.2f} | {share} | {r.p50_ms:.0f} | {r.p95_ms:.0f} | {r.mean_jerk:.1f} |")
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
