"""The paper tables on disk: bench/tables.md, tables.csv, lengths.csv, nfe.csv,
tables_runs.json and the plots; and the rows of an earlier run read back, so a run over some
scenes or parts keeps the others."""
from __future__ import annotations

import csv
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from flowmp.models.field.checkpoint import LoadedModel

from .table_rows import BATCH, TABLE_PARTS, TableRow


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


def _fmt_jerk(v: float) -> str:
    return "n/a" if v != v else f"{v:.1f}"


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
             "trajectories, normalised jerk (sqrt(T^5 / (2 D^2) int |q'''|^2 dt), D the path length: free of the "
             "duration and size of the motion, ~19 for a minimum-jerk line) the median over queries of each "
             "query's median (n/a: rows of runs before it was measured); integration error = per axis |romb(velocity) - displacement| (m), on the raw sampler "
             "output (phase units, before the final fit) and on the final timed trajectory; diversity = mean "
             "per-waypoint variance across the valid trajectories (m^2) and, in 2-D, the number of homotopy "
             "classes (winding numbers around every obstacle centre). Stoch-GPMP 700 it (the paper's setting, "
             "tens of seconds a query) runs on every query but only in the full run.", "",
             "Study checkpoints (bench/checkpoints): " + (", ".join(
                 f"{m.id} ({m.card.objective}, path {m.path}, H={m.horizon}, "
                 f"{m.card.training.best_step} steps)" for m in studies) or "none"), "",
             "| scene | method | queries | success | fraction valid | time ms (mean +- std) | NFE | path length | "
             "smoothness | mean sq. jerk | normalised jerk | int. error raw (per axis) | int. error final | waypoint var. | "
             "homotopy classes |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.scene} | {r.method} | {r.queries} | {100 * r.success:.0f}% | {r.fraction_valid:.2f} | "
                     f"{r.time_mean_ms:.0f} +- {r.time_std_ms:.0f} | {r.evaluations or '-'} | {r.path_length:.2f} | "
                     f"{r.smoothness:.2f} | {r.mean_squared_jerk:.3g} | {_fmt_jerk(r.normalised_jerk)} | "
                     f"{_fmt_err(r.integration_error_raw)} | "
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
