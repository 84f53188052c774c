"""`flowmp bench --latency-only`: the latency of the FlowMP rows alone (the recommended
settings, field alone and with the fallback) through the HTTP service, on the same held-out
queries as the full benchmark, with the table of where the time goes. For a machine that is
quiet for a few minutes: the full benchmark runs its baselines in-process for half an hour,
and its latency columns read whatever else ran meanwhile. Writes bench/LATENCY.md."""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from flowmp.models.queries import sample_queries
from flowmp.models.registry import ModelRegistry
from flowmp.models.robots import get_robot
from flowmp.models.scenes import load_scene

from .service_benchmark import VARIANTS, Server, machine_description, run_flowmp
from .stage_table import StageRow, stage_table_lines
from .targets import P50_MS


def run_latency(out_dir: Path, queries: int, seed: int, scenes: list[str] | None) -> Path:
    from flowmp_client import FlowMPClient

    registry = ModelRegistry.from_directory(device="cpu")
    variants = [v for v in VARIANTS if not scenes or v[1] in scenes]
    rows, stage_rows = [], []
    started = time.perf_counter()
    load_before = os.getloadavg()[0]
    with Server() as server, FlowMPClient(server.url, timeout=600) as client:
        for robot_name, scene_name, extra in variants:
            robot, scene = get_robot(robot_name), load_scene(scene_name)
            extra_obstacles = scene.extra_obstacles if extra else ()
            qs = sample_queries(robot, scene.obstacles + tuple(extra_obstacles), queries, seed=seed + (1 if extra else 0))
            rec = registry.select(robot_name, scene_name).card.recommended
            label = f"FlowMP {rec.solver.value}-{rec.steps}"
            for options, name in (({"fallback": "never"}, f"{label} (recommended)"), ({"fallback": "auto"},
                                                                                       f"{label} + fallback")):
                row = run_flowmp(client, robot, scene_name, extra_obstacles, qs, options, name, stage_rows)
                row.scene, row.extra = scene_name, bool(extra)
                rows.append(row)
    elapsed = time.perf_counter() - started
    lines = ["# Latency of the recommended settings", "",
             f"Machine: {machine_description()}, no GPU; load average {load_before:.2f} when the run began, "
             f"{os.getloadavg()[0]:.2f} at its end. Command: `flowmp bench --latency-only --queries {queries}"
             + (f" --scenes {' '.join(scenes)}" if scenes else "") + f"` (seed {seed}), {elapsed / 60:.1f} min. "
             f"The first {queries} queries of each variant of bench/RESULTS.md, batch 25, L = 64, through HTTP "
             "(client wall time per request); success and fraction valid as there.", "",
             f"| scene | extra obstacles | method | success | fraction valid | p50 ms (target {P50_MS:.0f}) | p95 ms |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.scene} | {'yes' if r.extra else 'no'} | {r.method} | {100 * r.success:.0f}% | "
                     f"{r.fraction_valid:.2f} | {r.p50_ms:.1f} | {r.p95_ms:.0f} |")  # .1f: 100.4 is over 100
    p50 = np.array([r.p50_ms for r in rows])
    lines += ["", f"p50 at most {P50_MS:.0f} ms in {int((p50 <= P50_MS).sum())} of {len(rows)} rows.", "",
              *stage_table_lines(stage_rows)]
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "LATENCY.md"
    path.write_text("\n".join(lines) + "\n")
    return path
