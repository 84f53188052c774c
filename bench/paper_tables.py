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

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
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
from flowmp.models.card import DDPM, FLOW_MATCHING, UNCALIBRATED
from flowmp.models.queries import sample_queries
from flowmp.models.registry import ModelRegistry
from flowmp.models.metrics import integration_error, mean_squared_jerk, smoothness
from flowmp.models.requests import Limits, Solver
from flowmp.models.resolve import resolve_limits
from flowmp.models.robots import get_robot
from flowmp.models.sampler import EVALUATIONS_PER_STEP
from flowmp.models.scenes import load_scene

from .table_rows import BATCH, TABLE_PARTS, RowAccumulator, TableRow
from .tables_report import previous_rows, write_tables

# narrow_passage2d last: it holds the path and horizon studies, whose checkpoints are loaded
# when its turn comes (study_checkpoints is read per scene)
TABLE_SCENES = [("point_mass_2d", "simple2d"), ("point_mass_2d", "dense2d"), ("point_mass_2d", "maze2d"),
                ("point_mass_3d", "spheres3d"), ("point_mass_2d", "narrow_passage2d")]
# the study checkpoints of the source checkout (flowmp bench runs from its root); not in the wheel
STUDY_DIR = Path("bench") / "checkpoints"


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
        trained = (f"distilled from {model.card.distillation.teacher_solver} x {model.card.distillation.teacher_steps}"
                   if model.card.distillation else f"{training_steps(model)} steps")
        tag = f"FlowMP {model.path}, {trained}" + (f", H={model.horizon}" if horizon != 64 else "")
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
        accs = {p: RowAccumulator() for p in method.polishes}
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


def measure_query(acc: RowAccumulator, sampler: TrajectorySampler, query: BaselineQuery, polish: int, length: int,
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
    acc = RowAccumulator()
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
    fixed_acc = {(j, L): RowAccumulator() for j in range(len(fixed)) for L in lengths}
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
            acc = RowAccumulator()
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
            sampler = FlowMPSampler(model, solver, steps, recommended_weights(model, None, solver, steps))
            acc = RowAccumulator()
            if not out:
                warm_up(sampler, BaselineQuery(robot, queries[0].start, queries[0].goal, obstacles, BATCH, 64, 99), polish)
            for i, q in enumerate(queries):
                measure_query(acc, sampler, BaselineQuery(robot, q.start, q.goal, obstacles, BATCH, 64, seed=i), polish,
                              64, np.zeros((0, 2)))
            out.append({"scene": scene_name, "solver": solver.value, "steps": steps, "evaluations": sampler.evaluations,
                        "success": float(np.mean(acc.success)), "fraction_valid": float(np.mean(acc.fraction)),
                        "time_mean_ms": float(np.mean(acc.total_ms)), "sampling_ms": float(np.mean(acc.sampling_ms))})
    return out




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
