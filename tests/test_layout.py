"""The house rules of docs/ARCHITECTURE.md §8, checked on the source: rooms under 500 lines,
one direction of dependency (clients -> HTTP -> service -> models), one import namespace,
no pickle, and comments that cite only this repository."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("models", "service", "bench", "clients")
SOURCES = sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))
MAX_LINES = 500


def imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def test_there_are_sources_to_check():
    assert len(SOURCES) > 40 and any(p.name == "planner.py" for p in SOURCES)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_module_is_a_room_of_one_job(path: Path):
    lines = len(path.read_text().splitlines())
    assert lines <= MAX_LINES, f"{path.relative_to(ROOT)} has {lines} lines"


def test_one_direction_of_dependency_and_one_namespace():
    offences = []
    for path in SOURCES:
        pkg = path.relative_to(ROOT).parts[0]
        for name in imported_modules(path):
            top = name.split(".")[0]
            if top in ("models", "service", "bench"):
                offences.append(f"{path.relative_to(ROOT)} imports {name} (use flowmp.{name})")
            if pkg == "models" and name.startswith(("flowmp.service", "flowmp.bench")):
                offences.append(f"{path.relative_to(ROOT)}: models must not import {name}")
            if pkg == "service" and name.startswith("flowmp.bench") and path.name != "cli.py":
                offences.append(f"{path.relative_to(ROOT)}: the HTTP layer must not import {name}")
            if pkg == "clients" and (top in ("torch", "flowmp") or name.startswith("flowmp.")):
                offences.append(f"{path.relative_to(ROOT)}: the client must not import {name}")
    assert not offences, "\n".join(offences)


def test_no_pickle_anywhere():
    users = [str(p.relative_to(ROOT)) for p in SOURCES + sorted((ROOT / "tests").glob("*.py"))
             if {"pickle", "cPickle", "dill", "cloudpickle"} & {n.split(".")[0] for n in imported_modules(p)}]
    assert not users, users


def test_comments_cite_only_this_repository():
    outside = [f"{p.relative_to(ROOT)}:{i}" for p in SOURCES for i, line in enumerate(p.read_text().splitlines(), 1)
               if "DESIGN" in line or "shared/" in line]
    assert not outside, outside
    assert (ROOT / "docs" / "ARCHITECTURE.md").is_file()
