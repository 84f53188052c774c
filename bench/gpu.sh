#!/usr/bin/env bash
# GPU check: times the guided sampler (batch 25) and the whole planner at L = 64/128/256 on
# CUDA, with the shipped checkpoints, to compare with the paper's GPU table (0.094 s 2-D,
# 0.130 s 3-D on an RTX 4070). Prints one line per setting. Needs a CUDA build of torch.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
"$PY" - <<'PY'
import time
import numpy as np
import torch
from flowmp.models.field.checkpoint import load_checkpoint
from flowmp.models.planner import plan
from flowmp.models.queries import sample_queries
from flowmp.models.registry import shipped_checkpoint_dir
from flowmp.models.requests import FallbackMode, PlanRequest
from flowmp.models.robots import get_robot
from flowmp.models.sampler import sample_flow
from flowmp.models.scenes import load_scene
from flowmp.models.card import UNCALIBRATED

assert torch.cuda.is_available(), "no CUDA device"
print("device:", torch.cuda.get_device_name(0), "torch", torch.__version__)
for robot_name, scene_name in (("point_mass_2d", "dense2d"), ("point_mass_3d", "spheres3d")):
    model = load_checkpoint(shipped_checkpoint_dir() / f"{robot_name}-{scene_name}.json", "cuda")
    robot, scene = get_robot(robot_name), load_scene(scene_name)
    queries = sample_queries(robot, scene.obstacles, 10, seed=2026)
    obstacles = scene.tensors("cuda")
    rec = model.card.recommended
    for solver, steps in ((UNCALIBRATED.solver, UNCALIBRATED.steps), (rec.solver, rec.steps)):
        times = []
        for i, q in enumerate(queries):
            torch.cuda.synchronize(); t = time.perf_counter()
            sample_flow(model, q.start, q.goal, 25, obstacles, robot.collision_radius, rec.guidance, steps, solver,
                        torch.Generator().manual_seed(i))
            torch.cuda.synchronize(); times.append(time.perf_counter() - t)
        print(f"{robot_name} {scene_name} sampler {solver.value}-{steps}: {np.mean(times[1:]):.4f} +- {np.std(times[1:]):.4f} s")
        for length in (64, 128, 256):
            times = []
            for i, q in enumerate(queries):
                t = time.perf_counter()
                plan(model, PlanRequest(robot=robot_name, start=tuple(q.start), goal=tuple(q.goal), scene=scene_name,
                                        solver=solver, steps=steps, length=length, seed=i,
                                        fallback=FallbackMode.NEVER))
                times.append(time.perf_counter() - t)
            print(f"{robot_name} {scene_name} plan {solver.value}-{steps} L={length}: "
                  f"{np.mean(times[1:]):.4f} +- {np.std(times[1:]):.4f} s")
PY
