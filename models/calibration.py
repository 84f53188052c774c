"""Choose a checkpoint's recommended solver, step count and polish iterations by
measurement (ARCHITECTURE.md §4, §5, §7): the cheapest setting whose success on held-out queries is
within one point of 30 RK4 steps, compared at equal numbers of network evaluations."""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .card import UNCALIBRATED, ModelCard, Recommendation, read_card, write_card
from .field.checkpoint import load_weights
from .planner import plan
from .queries import sample_queries
from .requests import FallbackMode, Guidance, PlanRequest, Solver
from .robots import get_robot
from .sampler import EVALUATIONS_PER_STEP, GUIDANCE_START, guidance_start
from .scenes import load_scene, random_scene

# equal numbers of network evaluations across solvers: 4, 8, 16; and the few-step end (1, 2)
SOLVER_GRID = {Solver.EULER: (1, 2, 4, 8, 16), Solver.MIDPOINT: (1, 2, 4, 8), Solver.RK4: (1, 2, 4)}
POLISH_GRID = (0, 15, 30, 45, 60)
GUIDANCE_GRID = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0)  # lambda 1 pushes a waypoint ~0.75 normalised units
# the Panda's plan costs ~10-20x a point's (the covering spheres, Coal on meshes): its grids keep
# the few-step end, where its latency target lies, against a reference of 4 RK4 steps (16
# evaluations, where every point card's choice was within a point of 30)
ARM_REFERENCE = (Solver.RK4, 4)
ARM_SOLVER_GRID = {Solver.EULER: (1, 2), Solver.MIDPOINT: (1,)}
# at the arm's own polish learning rate (models.planner.ARM_POLISH_LEARNING_RATE) 15 steps did what 30
# did at the point robots' rate (0.01): the grid reaches below 15
ARM_POLISH_GRID = (10, 15, 20, 30)
ARM_GUIDANCE_GRID = (0.0, 0.5)
# the paper's setting is the reference; the solver and guidance sweeps run with its polish
REFERENCE = (UNCALIBRATED.solver, UNCALIBRATED.steps)
SWEEP_POLISH = UNCALIBRATED.polish_iterations


EXTRA_EVERY = 2  # every second calibration query also has obstacles the model never saw


def unseen_obstacles(dim: int, rng: np.random.Generator) -> tuple:
    """Two to four spheres and boxes (as `random_scene` draws them): the obstacles a user adds
    to a scene. A solver or weight chosen on the scene alone can be one that finds a single
    path (too little diversity to go around something new)."""
    return random_scene(dim, rng, n_min=2, n_max=4).obstacles


def calibration_requests(card: ModelCard, queries: int, seed: int, extra_every: int = EXTRA_EVERY) -> list[PlanRequest]:
    """Held-out queries in the card's scene, every `extra_every`-th with unseen obstacles added
    (0: none); for the scene-agnostic prior, each query in its own random obstacle field (passed
    as request obstacles)."""
    robot = get_robot(card.robot)
    if not robot.is_point:
        return _arm_requests(card, queries, seed)
    rng = np.random.default_rng(seed)
    requests = []
    if card.scene in (None, "random"):
        for i in range(queries):
            scene = random_scene(robot.dof, rng)
            (query,) = sample_queries(robot, scene.obstacles, 1, seed=seed + i)
            requests.append(PlanRequest(robot=robot.name, start=tuple(query.start), goal=tuple(query.goal),
                                        obstacles=scene.obstacles))
    else:
        scene = load_scene(card.scene)
        for i in range(queries):
            extra = unseen_obstacles(robot.dof, rng) if extra_every and i % extra_every == extra_every - 1 else ()
            (query,) = sample_queries(robot, tuple(scene.obstacles) + tuple(extra), 1, seed=seed + i)
            requests.append(PlanRequest(robot=robot.name, start=tuple(query.start), goal=tuple(query.goal),
                                        scene=scene.name, obstacles=tuple(extra)))
    return requests


def _arm_requests(card: ModelCard, queries: int, seed: int) -> list[PlanRequest]:
    """The Panda's held-out queries (`models.panda_queries`, seeds from CALIBRATION_SEEDS + seed):
    in a shipped scene its own; for the scene-agnostic prior the families in turn, their objects
    in the request. Every EXTRA_EVERY-th has unseen objects added. Joint goals: the calibration
    measures the field, not the IK."""
    from .panda_queries import CALIBRATION_SEEDS, panda_queries
    from .panda_scenes import FAMILIES

    requests = []
    for i in range(queries):
        family = FAMILIES[i % len(FAMILIES)] if card.scene in (None, "random") else card.scene
        (q,) = panda_queries(family, 1, CALIBRATION_SEEDS + seed + i, extra=i % EXTRA_EVERY == EXTRA_EVERY - 1)
        requests.append(PlanRequest(robot=card.robot, start=tuple(q.start), goal=tuple(q.goal), scene=q.scene,
                                    obstacles=q.request_obstacles))
    return requests


def measure(model, requests: list[PlanRequest], **options) -> dict:
    successes, fractions, latencies = [], [], []
    for i, request in enumerate(requests):
        # the field alone: the fallback stage would lend the field its successes
        request = replace(request, seed=1000 + i, fallback=FallbackMode.NEVER, **options)
        t = time.perf_counter()
        result = plan(model, request)
        latencies.append((time.perf_counter() - t) * 1e3)
        successes.append(result.num_valid > 0)
        fractions.append(result.num_valid / max(result.num_sampled, 1))
    return {"success": float(np.mean(successes)), "fraction_valid": float(np.mean(fractions)),
            "latency_ms_p50": float(np.median(latencies)), "latency_ms_mean": float(np.mean(latencies))}


def choose_polish(polish_rows: list[dict]) -> dict:
    """Fewest polish iterations within 1 point of the best success and 0.05 of the best
    fraction valid (a request wants several valid trajectories, not just one)."""
    best_success = max(r["success"] for r in polish_rows)
    best_fraction = max(r["fraction_valid"] for r in polish_rows)
    return min((r for r in polish_rows if r["success"] >= best_success - 0.01
                and r["fraction_valid"] >= best_fraction - 0.05), key=lambda r: r["polish_iterations"])


def rechoose_polish(card_path: Path) -> dict:
    """Apply `choose_polish` to the polish table a card already holds (no new measurement)."""
    card = read_card(card_path)
    rec = card.recommended
    choice = choose_polish(list(rec.polish_table))
    chosen_by = rec.chosen_by
    if "0.05 of the best fraction valid" not in chosen_by:
        chosen_by += " (polish re-chosen from the same table: also within 0.05 of the best fraction valid)"
    write_card(card_path, replace(card, recommended=replace(rec, polish_iterations=choice["polish_iterations"],
                                                            chosen_by=chosen_by)))
    return choice


def calibrate_card(card_path: Path, queries: int = 30, seed: int = 12345, progress: bool = True) -> dict:
    torch.set_num_threads(max(1, torch.get_num_threads()))
    card = read_card(card_path)
    model = load_weights(card, Path(card_path).parent)
    requests = calibration_requests(card, queries, seed)
    plan(model, requests[0])  # warm-up
    arm = not get_robot(card.robot).is_point
    solver_grid, guidance_grid, polish_grid = ((ARM_SOLVER_GRID, ARM_GUIDANCE_GRID, ARM_POLISH_GRID) if arm else
                                               (SOLVER_GRID, GUIDANCE_GRID, POLISH_GRID))
    reference_setting = ARM_REFERENCE if arm else REFERENCE
    configs = [reference_setting] + [(s, n) for s, steps in solver_grid.items() for n in steps]
    rows = []
    # Solvers are compared on the prior alone (collision guidance 0): guidance at an untuned
    # weight masked them (a prior that needed 4 Euler steps unguided needed 16 at weight 1).
    for solver, steps in tqdm(configs, desc=f"calibrate {model.id}", disable=not progress):
        r = measure(model, requests, solver=solver, steps=steps, polish_iterations=SWEEP_POLISH,
                    guidance=Guidance(collision=0.0))
        rows.append({"solver": solver.value, "steps": steps, "evaluations": steps * EVALUATIONS_PER_STEP[solver], **r})
    reference = rows[0]
    eligible = [r for r in rows[1:] if r["success"] >= reference["success"] - 0.01] or rows[:1]
    chosen = min(eligible, key=lambda r: (r["evaluations"], -r["success"], -r["fraction_valid"]))
    solver, steps = Solver(chosen["solver"]), chosen["steps"]
    # from the default start (0.25), not the card's: a card calibrated before keeps no trace
    start_fraction = guidance_start(solver, steps)
    guidance_note = ("" if start_fraction == GUIDANCE_START else
                     f"; guidance from t = 0, as no evaluation of this setting reaches t = {GUIDANCE_START:g}")
    guidance_rows = []
    for weight in tqdm(guidance_grid, desc="guidance", disable=not progress):
        r = measure(model, requests, solver=solver, steps=steps, polish_iterations=SWEEP_POLISH,
                    guidance=Guidance(collision=weight, start_fraction=start_fraction))
        guidance_rows.append({"collision": weight, "start_fraction": start_fraction, **r})
    best_guidance = max(guidance_rows, key=lambda r: (r["success"], r["fraction_valid"]))
    guidance = Guidance(collision=best_guidance["collision"], start_fraction=start_fraction)
    polish_rows = []
    for iterations in tqdm(polish_grid, desc="polish", disable=not progress):
        r = measure(model, requests, solver=solver, steps=steps, polish_iterations=iterations, guidance=guidance)
        polish_rows.append({"polish_iterations": iterations, **r})
    polish_choice = choose_polish(polish_rows)
    recommended = Recommendation(
        solver=solver, steps=steps, polish_iterations=polish_choice["polish_iterations"],
        guidance=replace(card.recommended.guidance, collision=best_guidance["collision"],  # as measured
                         start_fraction=start_fraction),
        chosen_by=(f"flowmp calibrate on {len(requests)} held-out queries (seed {seed}; in a named scene one in "
                   f"{EXTRA_EVERY} with 2-4 unseen obstacles added): fewest network "
                   f"evaluations within 1 point of the success of {reference_setting[1]} "
                   f"{reference_setting[0].value.upper()} steps "
                   f"(both unguided, polish {SWEEP_POLISH}), then the collision guidance "
                   f"weight with the best success (ties: fraction valid{guidance_note}), then fewest polish "
                   f"iterations within 1 "
                   f"point of the best success and 0.05 of the best fraction valid"),
        solver_table=tuple(rows), guidance_table=tuple(guidance_rows), polish_table=tuple(polish_rows))
    write_card(card_path, replace(card, recommended=recommended))
    return {"solver": solver.value, "steps": steps, "polish_iterations": recommended.polish_iterations,
            "guidance": {"collision": recommended.guidance.collision,
                         "start_fraction": recommended.guidance.start_fraction},
            "chosen_by": recommended.chosen_by,
            "reference_rk4_30": reference, "chosen_row": chosen, "polish_row": polish_choice}
