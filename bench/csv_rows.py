"""Benchmark rows (dataclasses) to CSV and back, and the merge that keeps an earlier run's
rows of the scene variants a run did not measure (`flowmp bench --scenes ...`). Columns a
file predates read as the field's default (nan for the measures added later)."""
from __future__ import annotations

import csv
import dataclasses
from pathlib import Path
from typing import TypeVar

R = TypeVar("R")

_PARSE = {"str": str, "int": int, "float": float, "bool": lambda v: v == "True"}


def write_rows(path: Path, rows: list, cls: type) -> None:
    names = [f.name for f in dataclasses.fields(cls)]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=names)
        w.writeheader()
        for r in rows:
            w.writerow({k: getattr(r, k) for k in names})


def read_rows(path: Path, cls: type[R]) -> list[R]:
    """The rows of a CSV written by `write_rows` (of this or an older version of `cls`)."""
    fields = dataclasses.fields(cls)
    out = []
    with open(path) as f:
        for d in csv.DictReader(f):
            values = {}
            for fl in fields:
                raw = d.get(fl.name)
                kind = fl.type if isinstance(fl.type, str) else fl.type.__name__
                if raw is None or (raw == "" and kind != "str"):
                    if fl.default is dataclasses.MISSING:
                        raise ValueError(f"{path}: no value for {fl.name}")
                    continue  # the default
                values[fl.name] = _PARSE[kind](raw)
            out.append(cls(**values))
    return out


def merge_previous(path: Path, cls: type[R], rows: list[R], measured: set, order: dict) -> list[R]:
    """Rows of `path` (an earlier run) whose (scene, extra) is not in `measured`, then `rows`,
    sorted by `order` of (robot, scene, extra) (stable: a variant keeps its rows' order)."""
    previous = [r for r in read_rows(path, cls) if (r.scene, r.extra) not in measured] if path.exists() else []
    merged = previous + list(rows)
    merged.sort(key=lambda r: order.get((r.robot, r.scene, r.extra), 99))
    return merged
