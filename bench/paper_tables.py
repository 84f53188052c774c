"""The paper's tables (issue 3): every planner under the one sampler interface, on the same
held-out queries, in-process, on this machine. Writes bench/tables.md, bench/tables.csv,
bench/nfe.csv, bench/lengths.csv and the plots tables_success_time.png, latency_vs_length.png.

Methods per scene (each present only where its checkpoint exists):
  FlowMP <path> guided / prior only, each with the card's polish and without polish;
  MPD-style diffusion (prior DP, prior then guide DG, full), with and without polish;
  Stoch-GPMP at 700 and at fewer iterations (no polish: its own output);
  bent lines + polish (the no-network control); OMPL RRT-Connect + simplify + quintic smoothing.
Baseline and study checkpoints (ddpm, quadratic/cubic paths, horizon-L models) live in
bench/checkpoints; the FlowMP defaults are the shipped ones.
"""
from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from flowmp.models.baselines.diffusion import DiffusionMode, DiffusionSampler
from flowmp.models.baselines.flowmp import FlowMPSampler, recommended_weights
from flowmp.models.baselines.interface import (BaselineQuery, BentLines, TrajectorySampler, finish_channels,
                                               sample_checked, with_sampling)
from flowmp.models.baselines.ompl_rrt import path_length as polyline_length
from flowmp.models.baselines.ompl_rrt import plan_rrt_connect, resample_path
from flowmp.models.baselines.stoch_gpmp import StochGPMP
from flowmp.models.collision import CollisionChecker
from flowmp.models.field.checkpoint import LoadedModel, load_checkpoint
from flowmp.models.metrics import homotopy_classes, integration_error, mean_squared_jerk, path_length, smoothness, waypoint_variance
from flowmp.models.card import DDPM, FLOW_MATCHING, UNCALIBRATED
from flowmp.models.planner import Verified
from flowmp.models.queries import sample_queries
from flowmp.models.registry import ModelRegistry
from flowmp.models.requests import Limits, Solver, StageTimings
from flowmp.models.resolve import resolve_limits
from flowmp.models.robots import get_robot
from flowmp.models.sampler import EVALUATIONS_PER_STEP
from flowmp.models.scenes import load_scene

# narrow_passage2d last: it holds the path and horizon studies, whose checkpoints are loaded
# when its turn comes (study_checkpoints is read per scene)
TABLE_SCENES = [("point_mass_2d", "simple2d"), ("point_mass_2d", "dense2d"), ("point_mass_2d", "maze2d"),
                ("point_mass_3d", "spheres3d"), ("point_mass_2d", "narrow_passage2d")]
# the study checkpoints of the source checkout (flowmp bench runs from its root); not in the wheel
STUDY_DIR = Path("bench") / "checkpoints"
BATCH = 25


@dataclass
class TableRow:
    scene: str
    method: str
    length: int
    queries: int
    success: float
    fraction_valid: float
    time_mean_ms: float
    time_std_ms: float
    sampling_ms: float
    path_length: float
    smoothness: float
    mean_squared_jerk: float
    integration_error_raw: list[float] = field(default_factory=list)
    integration_error_final: list[float] = field(default_factory=list)
    waypoint_variance: float = float("nan")
    homotopy_classes: float = float("nan")
    evaluations: int = 0
    note: str = ""


@dataclass
class _Acc:
    """Per-query measurements of one method, summarised into a TableRow."""

    success: list = field(default_factory=list)
    fraction: list = field(default_factory=list)
    total_ms: list = field(default_factory=list)
    sampling_ms: list = field(default_factory=list)
    length: list = field(default_factory=list)
    smooth: list = field(default_factory=list)
    jerk: list = field(default_factory=list)
    err_raw: list = field(default_factory=list)
    err_final: list = field(default_factory=list)
    variance: list = field(default_factory=list)
    classes: list = field(default_factory=list)

    def add_verified(self, verified: Verified, timing: StageTimings, centres: np.ndarray):
        valid = [t for t in verified.trajectories if t.valid]
        self.success.append(bool(valid))
        self.fraction.append(len(valid) / len(verified.trajectories))
        self.total_ms.append(timing.total)
        self.sampling_ms.append(timing.sampling)
        chosen = valid or list(verified.trajectories)
        q = np.stack([t.q for t in chosen])
        qd = np.stack([t.qd for t in chosen])
        ts = np.stack([t.t for t in chosen])
        qdd = np.stack([t.qdd for t in chosen])
        if valid:  # quality of what a user gets: the valid trajectories
            self.length.append(path_length(q).mean())
            self.smooth.append(smoothness(qd).mean())
            self.jerk.append(mean_squared_jerk(ts, qdd).mean())
            self.variance.append(waypoint_variance(q))
            if q.shape[-1] == 2:  # winding numbers are planar
                self.classes.append(homotopy_classes(q, centres))
        self.err_final.append(integration_error(ts, q, qd).mean(axis=0))

    def row(self, scene: str, method: str, length: int, evaluations: int = 0, note: str = "") -> TableRow:
        mean = lambda v: float(np.mean(v)) if len(v) else float("nan")
        vec = lambda v: [float(x) for x in np.mean(v, axis=0)] if len(v) else []
        return TableRow(scene, method, length, len(self.success), mean(self.success), mean(self.fraction),
                        mean(self.total_ms), float(np.std(self.total_ms)) if self.total_ms else float("nan"),
                        mean(self.sampling_ms), mean(self.length), mean(self.smooth), mean(self.jerk),
                        vec(self.err_raw), vec(self.err_final), mean(self.variance), mean(self.classes), evaluations, note)


def obstacle_centres(obstacles) -> np.ndarray:
    return np.array([o.center for o in obstacles], dtype=float).reshape(-1, len(obstacles[0].center) if obstacles else 2)


def study_checkpoints(directory: Path = STUDY_DIR) -> list[LoadedModel]:
    return [load_checkpoint(p) for p in sorted(Path(directory).glob("*.json"))] if Path(directory).exists() else []


@dataclass(frozen=True)
class Method:
    label: str
    sampler: TrajectorySampler
    polishes: tuple[int, ...]  # polish iterations to finish the same samples with
    max_queries: int | None = None  # the slowest baselines run on the first queries only


def methods_for(robot_name: str, scene: str, default: LoadedModel, studies: list[LoadedModel], quick: bool,
                horizon: int = 64) -> list[Method]:
    """The methods for one scene at one horizon. FlowMP rows of every path use the default
    model's calibrated solver, steps and polish; "guided" is the card's collision weight, or
    the paper's 1.0 where calibration chose 0 (then the guided row shows what guidance does)."""
    rec = default.card.recommended
    polish, solver, steps = rec.polish_iterations, rec.solver, rec.steps
    weight = recommended_weights(default).collision or 1.0
    mine = [m for m in studies if m.robot == robot_name and m.scene == scene and m.horizon == horizon]
    out: list[Method] = []
    flows = ([default] if default.horizon == horizon else []) + [m for m in mine if m.card.objective == FLOW_MATCHING]
    for model in flows:
        tag = f"FlowMP {model.path}, {training_steps(model)} steps" + (f", H={model.horizon}" if horizon != 64 else "")
        guided = FlowMPSampler(model, solver, steps, recommended_weights(default, weight), f"{tag} guided")
        prior = FlowMPSampler(model, solver, steps, recommended_weights(default, 0.0), f"{tag} prior only")
        card_guided = recommended_weights(default).collision > 0
        rec_mark = " [recommended]" if model is default else ""
        out += [Method(f"{tag} guided (lambda {weight:g})" + (rec_mark if card_guided else ""), guided, (polish, 0)),
                Method(f"{tag} prior only" + ("" if card_guided else rec_mark), prior, (polish, 0))]
    for model in (m for m in mine if m.card.objective == DDPM):
        for mode, short in ((DiffusionMode.PRIOR, "DP"), (DiffusionMode.PRIOR_THEN_GUIDE, "DG"), (DiffusionMode.FULL, "full")):
            out.append(Method(f"MPD {short}, {training_steps(model)} steps" + (f", H={model.horizon}" if horizon != 64 else ""),
                              DiffusionSampler(model, mode), (polish, 0)))
    if horizon == 64:
        out.append(Method("Stoch-GPMP 100 it", StochGPMP(iterations=100), (0,)))
        if not quick:
            out.append(Method("Stoch-GPMP 700 it", StochGPMP(iterations=700), (0,)))  # 9-64 s a query
        # the control gets at least the paper's polish
        out.append(Method("bent lines (control)", BentLines(bend=0.3), (max(UNCALIBRATED.polish_iterations, polish),)))
    return out


def training_steps(model: LoadedModel) -> int:
    training = model.card.training
    return int(training.config.steps or training.best_step or 0)


def warm_up(sampler: TrajectorySampler, query: BaselineQuery, polish: int) -> None:
    """One untimed run: first-call costs (allocator, autograd, Adam's first step) are not the method's."""
    channels, _ = sample_checked(sampler, query)
    finish_channels(channels, query, polish, query.horizon)


def run_scene(robot_name: str, scene_name: str, default: LoadedModel, studies: list[LoadedModel], n: int, seed: int,
              quick: bool, lengths: tuple[int, ...], parts: tuple[str, ...] = ("main", "lengths")
              ) -> tuple[list[TableRow], list[TableRow]]:
    """Main table rows at L = 64 and the length study rows for one scene (those of `parts`)."""
    robot, scene = get_robot(robot_name), load_scene(scene_name)
    obstacles = tuple(scene.obstacles)
    centres = obstacle_centres(obstacles)
    queries = sample_queries(robot, obstacles, n, seed=seed)
    rows: list[TableRow] = []
    methods = methods_for(robot_name, scene_name, default, studies, quick) if "main" in parts else []
    for method in tqdm(methods, desc=f"tables {scene_name}", leave=False):
        sampler, label = method.sampler, method.label
        accs = {p: _Acc() for p in method.polishes}
        warm_up(sampler, BaselineQuery(robot, queries[0].start, queries[0].goal, obstacles, BATCH, 64, seed=99),
                max(method.polishes))
        for i, q in enumerate(queries[:method.max_queries]):
            query = BaselineQuery(robot, q.start, q.goal, obstacles, batch=BATCH, horizon=64, seed=i)
            channels, sampling_ms = sample_checked(sampler, query)
            raw = integration_error(np.linspace(0.0, 1.0, 64), channels.q.numpy(), channels.qd.numpy()).mean(axis=0)
            for p, acc in accs.items():
                verified, stages = finish_channels(channels, query, p, 64)
                acc.add_verified(verified, with_sampling(stages, sampling_ms), centres)
                acc.err_raw.append(raw)
        evaluations = getattr(sampler, "evaluations", 0)
        for p, acc in accs.items():
            rows.append(acc.row(scene_name, f"{label}" + (f" + polish {p}" if p else ""), 64, evaluations))
    if "main" in parts:
        rows.append(run_ompl_row(robot, scene_name, obstacles, queries, centres))
    length_rows = run_lengths(robot, scene_name, obstacles, queries[: max(2, n // 2)], default, studies, quick, lengths,
                              centres) if "lengths" in parts else []
    return rows, length_rows


def measure_query(acc: "_Acc", sampler: TrajectorySampler, query: BaselineQuery, polish: int, length: int,
                  centres: np.ndarray) -> None:
    """Sample, finish at `length` with `polish` iterations, and record the result in `acc`."""
    channels, sampling_ms = sample_checked(sampler, query)
    verified, stages = finish_channels(channels, query, polish, length)
    acc.add_verified(verified, with_sampling(stages, sampling_ms), centres)


def run_ompl_row(robot, scene_name, obstacles, queries, centres) -> TableRow:
    """OMPL RRT-Connect + simplify, then the quintic smoothing of the point benchmark, timed
    by the same rule; success = the smoothed path is collision-free and in bounds."""
    from .service_benchmark import smooth_path

    checker = CollisionChecker(robot, obstacles)
    limits = resolve_limits(robot, Limits())
    acc = _Acc()
    for i, q in enumerate(queries):
        t0 = time.perf_counter()
        path = plan_rrt_connect(robot, obstacles, q.start, q.goal, time_limit=1.0, simplify=True, seed=i)
        ok = False
        if path is not None:
            ts, qs, qdds = smooth_path(robot, path, limits)
            elapsed = (time.perf_counter() - t0) * 1e3
            ok = bool(checker.check(qs[None]).collision_free[0]) and bool(np.all(np.abs(qs) <= robot.upper))
            qd = np.gradient(qs, ts, axis=0)
            if ok:
                acc.length.append(polyline_length(resample_path(path, 512)))
                acc.smooth.append(smoothness(qd[None])[0])
                acc.jerk.append(mean_squared_jerk(ts[None], qdds[None])[0])
            acc.err_final.append(integration_error(ts, qs[None], qd[None])[0])
        else:
            elapsed = (time.perf_counter() - t0) * 1e3
        acc.success.append(ok)
        acc.fraction.append(float(ok))
        acc.total_ms.append(elapsed)
        acc.sampling_ms.append(elapsed)
    return acc.row(scene_name, "OMPL RRT-Connect + simplify + smoothing", 64, note="one path per query; time limit 1 s")


def run_lengths(robot, scene_name, obstacles, queries, default: LoadedModel, studies, quick, lengths, centres) -> list[TableRow]:
    """Feasibility and latency against L: FlowMP at its H = 64 with the final fit evaluated at
    L, and every model trained at horizon L (FlowMP and MPD) sampled at L."""
    rows = []
    polish = default.card.recommended.polish_iterations
    fixed = [FlowMPSampler.recommended(default, label="FlowMP linear recommended (H=64, fit at L)")]
    # H = 64 study models with the training budget of the trained-at-L ones, so that horizon and
    # training length are told apart where the shipped model trained longer
    for model in studies:
        if (model.robot, model.scene, model.horizon, model.path) == (robot.name, scene_name, 64, "linear") and \
                model.card.objective == FLOW_MATCHING:
            fixed.append(FlowMPSampler(model, fixed[0].solver, fixed[0].steps, fixed[0].weights,
                                       f"FlowMP linear, {training_steps(model)} steps (H=64, fit at L)"))
    # every query at every L back to back: the L / 64 latency ratio is then not at the mercy of
    # the machine drifting between blocks (the same settings measured 150-196 ms in three blocks)
    fixed_acc = {(j, L): _Acc() for j in range(len(fixed)) for L in lengths}
    for j, sampler in enumerate(fixed):
        warm_up(sampler, BaselineQuery(robot, queries[0].start, queries[0].goal, obstacles, BATCH, 64, 99), polish)
        for i, q in enumerate(queries):
            for L in lengths:
                measure_query(fixed_acc[j, L], sampler, BaselineQuery(robot, q.start, q.goal, obstacles, BATCH, 64, seed=i),
                              polish, L, centres)
    for L in lengths:
        for j, sampler in enumerate(fixed):
            rows.append(fixed_acc[j, L].row(scene_name, f"{sampler.label} + polish {polish}", L, sampler.evaluations))
        if L == 64:
            continue
        for method in methods_for(robot.name, scene_name, default, studies, quick, horizon=L):
            acc = _Acc()
            polish_l = method.polishes[0]
            warm_up(method.sampler, BaselineQuery(robot, queries[0].start, queries[0].goal, obstacles, BATCH, L, 99), polish_l)
            for i, q in enumerate(queries):
                measure_query(acc, method.sampler, BaselineQuery(robot, q.start, q.goal, obstacles, BATCH, L, seed=i),
                              polish_l, L, centres)
            rows.append(acc.row(scene_name, f"{method.label} + polish {polish_l}", L,
                                getattr(method.sampler, "evaluations", 0)))
    return rows


def run_nfe(robot_name: str, scene_name: str, model: LoadedModel, n: int, seed: int, budgets: tuple[int, ...]) -> list[dict]:
    """FlowMP success and time against the number of network evaluations per solver (guided,
    the card's polish), on the first n table queries."""
    robot, scene = get_robot(robot_name), load_scene(scene_name)
    obstacles = tuple(scene.obstacles)
    queries = sample_queries(robot, obstacles, n, seed=seed)
    polish = model.card.recommended.polish_iterations
    out = []
    for solver in (Solver.EULER, Solver.MIDPOINT, Solver.RK4):
        for nfe in budgets:
            steps = nfe // EVALUATIONS_PER_STEP[solver]
            if steps < 1:
                continue
            sampler = FlowMPSampler(model, solver, steps, recommended_weights(model))
            acc = _Acc()
            if not out:
                warm_up(sampler, BaselineQuery(robot, queries[0].start, queries[0].goal, obstacles, BATCH, 64, 99), polish)
            for i, q in enumerate(queries):
                measure_query(acc, sampler, BaselineQuery(robot, q.start, q.goal, obstacles, BATCH, 64, seed=i), polish,
                              64, np.zeros((0, 2)))
            out.append({"scene": scene_name, "solver": solver.value, "steps": steps, "evaluations": sampler.evaluations,
                        "success": float(np.mean(acc.success)), "fraction_valid": float(np.mean(acc.fraction)),
                        "time_mean_ms": float(np.mean(acc.total_ms)), "sampling_ms": float(np.mean(acc.sampling_ms))})
    return out


TABLE_PARTS = ("main", "lengths", "nfe")


def run_tables(out_dir: Path, quick: bool, queries: int | None, seed: int, scenes: list[str] | None,
               studies_dir: Path = STUDY_DIR, parts: tuple[str, ...] = TABLE_PARTS) -> Path:
    """Run the tables for `scenes` (default all) and `parts` (main table, length study, NFE
    study); the rows of every other scene and part come from the previous run's CSV files."""
    unknown = set(parts) - set(TABLE_PARTS)
    if unknown:
        raise ValueError(f"unknown table parts {sorted(unknown)}; choose from {TABLE_PARTS}")
    n = queries or (3 if quick else 20)
    lengths = (64, 256) if quick else (64, 128, 256)
    budgets = (4, 16) if quick else (4, 8, 16, 32)
    out_dir.mkdir(parents=True, exist_ok=True)
    registry = ModelRegistry.from_directory(device="cpu")
    started, started_at = time.perf_counter(), time.strftime("%Y-%m-%dT%H:%M:%S")
    # a partial run (--scenes, --table-parts) keeps every other (scene, part) row of the previous run
    rerun = [s for _, s in TABLE_SCENES if not scenes or s in scenes]
    partial = bool(scenes) or set(parts) != set(TABLE_PARTS)
    prev_rows, prev_lengths, prev_nfe = previous_rows(out_dir, {s for _, s in TABLE_SCENES}) if partial else ([], [], [])
    keep = lambda part, scene: scene not in rerun or part not in parts
    rows = [r for r in prev_rows if keep("main", r.scene)]
    length_rows = [r for r in prev_lengths if keep("lengths", r.scene)]
    nfe_rows = [r for r in prev_nfe if keep("nfe", r["scene"])]
    for robot_name, scene_name in TABLE_SCENES:
        if scene_name not in rerun:
            continue
        studies = study_checkpoints(studies_dir)
        default = registry.select(robot_name, scene_name)
        main, by_length = run_scene(robot_name, scene_name, default, studies, n, seed, quick, lengths, parts)
        rows += main
        length_rows += by_length
        if "nfe" in parts:
            nfe_rows += run_nfe(robot_name, scene_name, default, max(2, n // 2), seed, budgets)
        write_tables(out_dir, rows, length_rows, nfe_rows, n, seed, quick, time.perf_counter() - started, studies,
                     scenes, parts, started_at)
    return out_dir / "tables.md"


def _read_rows(path: Path, keep: set[str]) -> list[TableRow]:
    if not path.exists():
        return []
    types = {k: f.type for k, f in TableRow.__dataclass_fields__.items()}
    out = []
    with open(path) as f:
        for d in csv.DictReader(f):
            if d["scene"] not in keep:
                continue
            values = {}
            for k, v in d.items():
                t = str(types[k])
                values[k] = json.loads(v) if "list" in t else int(v) if t in ("int", "<class 'int'>") else (
                    float(v) if t in ("float", "<class 'float'>") else v)
            out.append(TableRow(**values))
    return out


def previous_rows(out_dir: Path, keep: set[str]) -> tuple[list[TableRow], list[TableRow], list[dict]]:
    """The rows of `keep` scenes from the CSV files of an earlier run in out_dir."""
    nfe = []
    if (out_dir / "nfe.csv").exists():
        with open(out_dir / "nfe.csv") as f:
            for d in csv.DictReader(f):
                if d["scene"] in keep:
                    nfe.append({k: (v if k in ("scene", "solver") else float(v) if "." in v or "e" in v else int(v))
                                for k, v in d.items()})
    return _read_rows(out_dir / "tables.csv", keep), _read_rows(out_dir / "lengths.csv", keep), nfe


def _fmt_err(v: list[float]) -> str:
    return " / ".join(f"{x:.1e}" for x in v) if v else "-"


def speed_ratios(rows: list[TableRow]) -> list[str]:
    """FlowMP guided (recommended polish) against each baseline, per scene, same batch and L."""
    lines = []
    for scene in dict.fromkeys(r.scene for r in rows):
        mine = [r for r in rows if r.scene == scene]
        ours = next((r for r in mine if "[recommended] + polish" in r.method), None)  # shipped model, card settings
        if ours is None:
            continue
        for r in mine:
            baseline = r.method.startswith(("Stoch-GPMP", "OMPL", "bent lines")) or (
                r.method.startswith("MPD") and "+ polish" in r.method)  # MPD through the same polish as ours
            if baseline:
                ratio = r.time_mean_ms / ours.time_mean_ms
                lines.append(f"| {scene} | {r.method} | {ratio:.2f}x | {100 * ours.success:.0f}% vs {100 * r.success:.0f}% |")
    return lines


def length_ratios(length_rows: list[TableRow]) -> list[str]:
    lines = []
    for (scene, method) in dict.fromkeys((r.scene, r.method) for r in length_rows):
        sel = {r.length: r for r in length_rows if r.scene == scene and r.method == method}
        if 64 not in sel:
            continue
        for L in sorted(k for k in sel if k != 64):
            lines.append(f"| {scene} | {method} | {L} | {sel[L].time_mean_ms / sel[64].time_mean_ms:.2f}x |")
    return lines


def record_run(out_dir: Path, command: str, elapsed: float, partial: bool, started_at: str) -> list[dict]:
    """The runs whose rows the tables hold (bench/tables_runs.json): a full run starts the list,
    a partial one (--scenes, --table-parts) is added to it; a run writing again after each
    scene replaces its own entry."""
    path = out_dir / "tables_runs.json"
    runs = json.loads(path.read_text()) if partial and path.exists() else []
    entry = {"command": command, "minutes": round(elapsed / 60, 1), "started": started_at}
    runs = [r for r in runs if r.get("started") != started_at] + [entry]
    path.write_text(json.dumps(runs, indent=1) + "\n")
    return runs


def write_tables(out_dir: Path, rows: list[TableRow], length_rows: list[TableRow], nfe_rows: list[dict], n: int,
                 seed: int, quick: bool, elapsed: float, studies: list[LoadedModel], scenes: list[str] | None = None,
                 parts: tuple[str, ...] = TABLE_PARTS, started_at: str = ""):
    from .service_benchmark import machine_description

    fields = [f for f in TableRow.__dataclass_fields__]
    for name, data in (("tables.csv", rows), ("lengths.csv", length_rows)):
        with open(out_dir / name, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            for r in data:
                w.writerow({k: (json.dumps(v) if isinstance(v, list) else v) for k, v in asdict(r).items()})
    if nfe_rows:
        with open(out_dir / "nfe.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(nfe_rows[0]))
            w.writeheader()
            w.writerows(nfe_rows)
    command = "flowmp bench --tables-only" + (" --quick" if quick else "") + (f" --table-queries {n}" if n not in (3, 20) else "")
    if scenes:
        command += " --scenes " + " ".join(scenes)
    if set(parts) != set(TABLE_PARTS):
        command += " --table-parts " + " ".join(parts)
    runs = record_run(out_dir, command, elapsed, bool(scenes) or set(parts) != set(TABLE_PARTS), started_at)
    made_by = "; then ".join(f"`{r['command']}` ({r['minutes']:.1f} min)" for r in runs)
    lines = ["# Paper tables: FlowMP against MPD, Stoch-GPMP, OMPL and the no-network control", "",
             f"Machine: {machine_description()}, no GPU. Made by {made_by} (seed {seed}; a later run replaces the "
             f"rows of the scenes and parts it ran). {n} held-out queries per scene (the seed of `flowmp bench`, "
             f"never a training or calibration seed), batch {BATCH}, L = 64, all in-process "
             f"(torch with {torch.get_num_threads()} threads; the service runs 1 per planner worker).", "",
             "Definitions (models/metrics.py): success = at least one valid trajectory (Coal collision-free, "
             "within limits: certified by the timing's spline bounds or by Ruckig per segment, Ruckig always on the "
             "best; exact endpoints); time = mean +- std wall time per query (sampling + fit + "
             "polish + timing + verification); path length, smoothness (total variation of the velocity, "
             "sum |qd_k+1 - qd_k|, m/s) and mean squared jerk ((1/T) int |q'''|^2 dt) are means over the valid "
             "trajectories; integration error = per axis |romb(velocity) - displacement| (m), on the raw sampler "
             "output (phase units, before the final fit) and on the final timed trajectory; diversity = mean "
             "per-waypoint variance across the valid trajectories (m^2) and, in 2-D, the number of homotopy "
             "classes (winding numbers around every obstacle centre). Stoch-GPMP 700 it (the paper's setting, "
             "tens of seconds a query) runs on every query but only in the full run.", "",
             "Study checkpoints (bench/checkpoints): " + (", ".join(
                 f"{m.id} ({m.card.objective}, path {m.path}, H={m.horizon}, "
                 f"{m.card.training.best_step} steps)" for m in studies) or "none"), "",
             "| scene | method | queries | success | fraction valid | time ms (mean +- std) | NFE | path length | "
             "smoothness | mean sq. jerk | int. error raw (per axis) | int. error final | waypoint var. | homotopy classes |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.scene} | {r.method} | {r.queries} | {100 * r.success:.0f}% | {r.fraction_valid:.2f} | "
                     f"{r.time_mean_ms:.0f} +- {r.time_std_ms:.0f} | {r.evaluations or '-'} | {r.path_length:.2f} | "
                     f"{r.smoothness:.2f} | {r.mean_squared_jerk:.3g} | {_fmt_err(r.integration_error_raw)} | "
                     f"{_fmt_err(r.integration_error_final)} | {r.waypoint_variance:.3f} | {r.homotopy_classes:.1f} |")
    lines += ["", "## Speed ratios (baseline time / time of FlowMP at its card's settings, same queries, batch and L)", "",
              "| scene | baseline | ratio | success FlowMP vs baseline |", "|---|---|---|---|", *speed_ratios(rows)]
    lines += ["", "## Feasibility and latency against L", "",
              "| scene | method | L | success | fraction valid | time ms (mean +- std) |", "|---|---|---|---|---|---|"]
    for r in length_rows:
        lines.append(f"| {r.scene} | {r.method} | {r.length} | {100 * r.success:.0f}% | {r.fraction_valid:.2f} | "
                     f"{r.time_mean_ms:.0f} +- {r.time_std_ms:.0f} |")
    lines += ["", "Latency at L against L = 64, for the models sampled at H = 64 and fit at L (target at L = 256: "
              "within 1.1x):", "", "| scene | method | L | time / time at L = 64 |", "|---|---|---|---|",
              *length_ratios(length_rows)]
    lines += ["", "## FlowMP against the number of network evaluations (guided, the card's polish)", "",
              "| scene | solver | steps | NFE | success | fraction valid | time ms | sampling ms |", "|---|---|---|---|---|---|---|---|"]
    for r in nfe_rows:
        lines.append(f"| {r['scene']} | {r['solver']} | {r['steps']} | {r['evaluations']} | {100 * r['success']:.0f}% | "
                     f"{r['fraction_valid']:.2f} | {r['time_mean_ms']:.0f} | {r['sampling_ms']:.0f} |")
    (out_dir / "tables.md").write_text("\n".join(lines) + "\n")
    _plot_tables(out_dir, rows, length_rows, nfe_rows)


def _plot_tables(out_dir: Path, rows: list[TableRow], length_rows: list[TableRow], nfe_rows: list[dict]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(dict.fromkeys(r.scene for r in rows))
    methods = list(dict.fromkeys(r.method for r in rows))
    fig, axes = plt.subplots(2, 1, figsize=(max(10, 0.6 * len(methods) * len(scenes) / 2), 8))
    width = 0.85 / max(len(methods), 1)
    cmap = plt.get_cmap("tab20")
    for j, method in enumerate(methods):
        sel = [next((r for r in rows if r.scene == s and r.method == method), None) for s in scenes]
        xs = np.arange(len(scenes)) + j * width
        axes[0].bar(xs, [100 * r.success if r else 0 for r in sel], width, label=method, color=cmap(j % 20))
        axes[1].bar(xs, [r.time_mean_ms if r else 0 for r in sel], width, color=cmap(j % 20))
    for ax, title in zip(axes, ("success (%)", "time per query, batch 25 (ms)")):
        ax.set_xticks(np.arange(len(scenes)) + 0.425 - width / 2)
        ax.set_xticklabels(scenes)
        ax.set_title(title)
    axes[1].set_yscale("log")
    axes[0].legend(fontsize=6, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.12))
    fig.tight_layout()
    fig.savefig(out_dir / "tables_success_time.png", dpi=110)
    plt.close(fig)

    if length_rows:
        fig, ax = plt.subplots(figsize=(6, 4))
        for (scene, method) in dict.fromkeys((r.scene, r.method) for r in length_rows):
            sel = sorted((r for r in length_rows if r.scene == scene and r.method == method), key=lambda r: r.length)
            ax.plot([r.length for r in sel], [r.time_mean_ms for r in sel], "o-", label=f"{scene}: {method}")
        ax.set_xlabel("L (waypoints returned)")
        ax.set_ylabel("time per query (ms)")
        ax.set_xscale("log", base=2)
        ax.legend(fontsize=6)
        fig.tight_layout()
        fig.savefig(out_dir / "latency_vs_length.png", dpi=110)
        plt.close(fig)

    if nfe_rows:
        scenes = list(dict.fromkeys(r["scene"] for r in nfe_rows))
        fig, axes = plt.subplots(1, len(scenes), figsize=(3.5 * len(scenes), 3.2), squeeze=False)
        for ax, scene in zip(axes[0], scenes):
            for solver in ("euler", "midpoint", "rk4"):
                sel = [r for r in nfe_rows if r["scene"] == scene and r["solver"] == solver]
                ax.plot([r["evaluations"] for r in sel], [100 * r["fraction_valid"] for r in sel], "o-", label=solver)
            ax.set_title(scene, fontsize=9)
            ax.set_xlabel("network evaluations")
            ax.set_xscale("log", base=2)
        axes[0][0].set_ylabel("fraction valid (%)")
        axes[0][0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out_dir / "nfe.png", dpi=110)
        plt.close(fig)
