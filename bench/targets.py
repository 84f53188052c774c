"""The service benchmark's rows against the targets of "every solvable request answered":
with the fallback >= 99% success in every scene variant, maze2d >= 95% with the field alone,
p50 <= 100 ms, median duration / time-optimal <= 1.3, and the best trajectories the
smoothest: normalised jerk no higher than OMPL + smoothing's and at most 1.5x Stoch-GPMP's."""
from __future__ import annotations

import math

SUCCESS_WITH_FALLBACK = 0.99
MAZE_FIELD_ALONE = 0.95
P50_MS = 100.0
DURATION_RATIO = 1.3
STOCH_GPMP_FACTOR = 1.5


def _find(rows, prefix: str = "", suffix: str = ""):
    return next((r for r in rows if r.method.startswith(prefix) and r.method.endswith(suffix)), None)


def _fmt(x: float, spec: str = ".0f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def target_lines(rows) -> list[str]:
    """One line per scene variant; `rows` are service_benchmark.Row records. Duration ratio and
    jerk are the + fallback row's (the service default): medians over its valid answers; the
    Stoch-GPMP row runs on the first queries only (service_benchmark.STOCH_GPMP_QUERIES)."""
    out = ["Duration / optimal and the normalised jerk are the `+ fallback` row's medians over its valid answers; "
           "Stoch-GPMP's is over the first 10 queries only.", "",
           "| scene | extra | success with fallback (>= 99%) | field alone | p50 ms field / + fallback (<= 100) | "
           "duration / optimal (<= 1.3) | normalised jerk: FlowMP, OMPL + quintic, OMPL + finish, Stoch-GPMP | "
           "verdict |", "|---|---|---|---|---|---|---|---|"]
    for scene, extra in dict.fromkeys((r.scene, r.extra) for r in rows):
        mine = [r for r in rows if (r.scene, r.extra) == (scene, extra)]
        alone, fallback = _find(mine, "FlowMP", "(recommended)"), _find(mine, "FlowMP", "+ fallback")
        if alone is None or fallback is None:
            continue
        quintic = _find(mine, "OMPL + simplify + quintic")
        finished = _find(mine, "OMPL + simplify + the service's finish")
        stoch = _find(mine, "Stoch-GPMP")
        misses = []
        if fallback.success < SUCCESS_WITH_FALLBACK:
            misses.append(f"success with fallback {100 * (SUCCESS_WITH_FALLBACK - fallback.success):.0f} points short")
        if scene == "maze2d" and alone.success < MAZE_FIELD_ALONE:
            misses.append(f"field alone {100 * (MAZE_FIELD_ALONE - alone.success):.0f} points short")
        worst_p50 = max(alone.p50_ms, fallback.p50_ms)
        if worst_p50 > P50_MS:
            misses.append(f"p50 {worst_p50 - P50_MS:.0f} ms over")
        if not fallback.duration_ratio <= DURATION_RATIO:
            misses.append("duration ratio over 1.3")
        jerk = fallback.normalised_jerk
        if quintic is not None and not jerk <= quintic.normalised_jerk:
            misses.append("jerkier than OMPL + quintic smoothing")
        if stoch is not None and not jerk <= STOCH_GPMP_FACTOR * stoch.normalised_jerk:
            misses.append("over 1.5x Stoch-GPMP's jerk")
        jerks = ", ".join(_fmt(r.normalised_jerk if r is not None else float("nan"))
                          for r in (fallback, quintic, finished, stoch))
        out.append(f"| {scene} | {'yes' if extra else 'no'} | {100 * fallback.success:.0f}% | "
                   f"{100 * alone.success:.0f}% | {alone.p50_ms:.0f} / {fallback.p50_ms:.0f} | "
                   f"{_fmt(fallback.duration_ratio, '.2f')} | {jerks} | {'; '.join(misses) or 'met'} |")
    return out
