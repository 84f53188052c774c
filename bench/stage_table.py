""""Where the time goes": per FlowMP row measured through HTTP, the mean milliseconds per
request of each planner stage (the responses' `timing_ms`), of the service's own stages
(validation and serialisation, from the GET /metrics counters over the row's requests), and
of what is left of the client's wall time (HTTP and parse). Written to RESULTS.md and
results-stages.csv by bench/service_benchmark.py."""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

# the planner's stages as the table lists them: verification is split into its parts
# (timing, collision, limits and the rest: workspace and endpoint checks, reports, ranking), and `setup` is what
# the planner's total holds beyond its named stages (endpoint checks, set-up)
PLANNER_STAGES = ("sampling", "polish", "smoothing", "timing", "collision", "limits", "ranking_other", "fallback",
                  "setup")
HEADINGS = {"sampling": "sampling", "polish": "polish", "smoothing": "smoothing", "timing": "timing",
            "collision": "collision", "limits": "limits", "ranking_other": "ranking/other", "fallback": "fallback",
            "setup": "set-up", "planner_total": "planner total", "validation": "validation",
            "serialisation": "serialisation", "http_parse": "HTTP and parse", "wall": "client wall"}
_SERIES = re.compile(r"^([A-Za-z_:][A-Za-z0-9_:]*)(?:\{(.*)\})?\s+(\S+)")
_LABEL = re.compile(r'([A-Za-z_][A-Za-z0-9_]*)="((?:[^"\\]|\\.)*)"')
NAN = float("nan")


@dataclass
class StageRow:
    robot: str
    scene: str
    extra: bool
    method: str
    queries: int
    sampling: float = NAN
    polish: float = NAN
    smoothing: float = NAN
    timing: float = NAN
    collision: float = NAN
    limits: float = NAN
    ranking_other: float = NAN
    fallback: float = NAN
    setup: float = NAN
    planner_total: float = NAN
    validation: float = NAN
    serialisation: float = NAN
    http_parse: float = NAN
    wall: float = NAN


def parse_metrics(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """Prometheus text -> {(name, sorted labels): value}; comments and odd lines skipped."""
    out = {}
    for line in text.splitlines():
        m = _SERIES.match(line.strip())
        if not m or line.startswith("#"):
            continue
        try:
            value = float(m.group(3))
        except ValueError:
            continue
        out[(m.group(1), tuple(sorted(_LABEL.findall(m.group(2) or ""))))] = value
    return out


def service_counters(text: str) -> dict[str, float]:
    """The counters behind the service's stages: plans answered (summed over statuses) and the
    milliseconds summed over them in validation and serialisation. The series appear with the
    first plan: before it every counter is 0; after it a stage the server does not count is nan."""
    series = parse_metrics(text)
    plans = float(sum(v for (name, _), v in series.items() if name == "flowmp_plans_total"))
    absent = NAN if plans else 0.0
    stage = lambda s: series.get(("flowmp_plan_stage_milliseconds_total", (("stage", s),)), absent)
    return {"plans": plans, "validation": stage("validation"), "serialisation": stage("serialisation")}


def fetch_counters(base_url: str) -> dict[str, float]:
    """GET /metrics of the server (nan counters where it has none to give)."""
    import httpx

    try:
        response = httpx.get(base_url.rstrip("/") + "/metrics", timeout=10)
        response.raise_for_status()
    except httpx.HTTPError:
        return {"plans": NAN, "validation": NAN, "serialisation": NAN}
    return service_counters(response.text)


def _ms(value) -> float:
    return NAN if value is None else float(value)


def planner_stages(timing) -> dict[str, float]:
    """One response's `timing_ms` (client Timing) -> the table's planner stages and total;
    parts an older server does not report are nan."""
    v = {k: _ms(getattr(timing, k, None)) for k in ("sampling", "polish", "smoothing", "timing", "collision",
                                                     "limits", "fallback", "verification", "total")}
    v["ranking_other"] = v["verification"] - v["timing"] - v["collision"] - v["limits"]
    v["setup"] = v["total"] - v["sampling"] - v["polish"] - v["smoothing"] - v["verification"] - v["fallback"]
    v["planner_total"] = v.pop("total")
    del v["verification"]
    return v


def per_plan(before: dict[str, float], after: dict[str, float], key: str) -> float:
    plans = after["plans"] - before["plans"]
    return (after[key] - before[key]) / plans if plans > 0 else NAN


class StageRecorder:
    """Collects one row's responses: `add` per request, `row` at the end (reads /metrics again)."""

    def __init__(self, base_url: str):
        self.base_url = base_url
        self.before = fetch_counters(base_url)
        self.stages: list[dict[str, float]] = []
        self.walls: list[float] = []

    def add(self, timing, wall_ms: float) -> None:
        self.stages.append(planner_stages(timing))
        self.walls.append(float(wall_ms))

    def row(self, robot: str, scene: str, extra: bool, method: str) -> StageRow:
        after = fetch_counters(self.base_url)
        mean = {k: float(np.mean([s[k] for s in self.stages])) for k in (*PLANNER_STAGES, "planner_total")}
        validation, serialisation = per_plan(self.before, after, "validation"), per_plan(self.before, after, "serialisation")
        wall = float(np.mean(self.walls))
        return StageRow(robot, scene, extra, method, len(self.walls), **mean, validation=validation,
                        serialisation=serialisation, http_parse=wall - mean["planner_total"] - validation - serialisation,
                        wall=wall)


def _cell(v: float) -> str:
    return "n/a" if math.isnan(v) else f"{v:.1f}"


def stage_table_lines(rows: list[StageRow]) -> list[str]:
    """The RESULTS.md section: heading, what the columns are, one line per row."""
    columns = [*PLANNER_STAGES, "planner_total", "validation", "serialisation", "http_parse", "wall"]
    lines = ["## Where the time goes", "",
             "Mean milliseconds per request of the FlowMP rows measured through HTTP. The planner's stages are "
             "the responses' `timing_ms`: the response's `verification` is listed as its parts, timing "
             "(retiming and time scaling), collision (Coal) and limits (Ruckig), and ranking/other (the rest of "
             "verification: the workspace and endpoint checks, the reports, the ranking); set-up is what the planner's total holds beyond its named "
             "stages (endpoint checks, set-up), so sampling to set-up add up to the planner total. Validation "
             "(resolving the request against its model) and serialisation (writing the response's JSON) are the "
             "service's own, from the `flowmp_plan_stage_milliseconds_total` counters of GET /metrics over the "
             "row's requests; HTTP and parse = client wall time - planner total - validation - serialisation "
             "(transport, the body's parse on both sides, the event loop). n/a: the server did not report it.", "",
             "| scene | extra | method | " + " | ".join(HEADINGS[c] for c in columns) + " |",
             "|---|---|---|" + "---|" * len(columns)]
    for r in rows:
        lines.append(f"| {r.scene} | {'yes' if r.extra else 'no'} | {r.method} | "
                     + " | ".join(_cell(getattr(r, c)) for c in columns) + " |")
    return lines
