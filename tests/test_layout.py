"""The house rules of docs/ARCHITECTURE.md §8, checked on the source: rooms under 500 lines,
one direction of dependency (clients -> HTTP -> service -> models), one import namespace,
no pickle, and comments that cite only this repository (and sections of it that exist)."""
from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("models", "service", "bench", "clients")
SOURCES = sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))
TESTS = sorted((ROOT / "tests").glob("*.py"))
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
MAX_LINES = 500
ABOVE_THE_TOP = "<relative import above the top-level package>"


def package_of(path: Path) -> list[str]:
    """The installed package of a file, as name parts: models/field/x.py -> flowmp.models.field,
    clients/flowmp_client/x.py -> flowmp_client, tests/x.py -> tests (an __init__.py is its package)."""
    parts = list(path.relative_to(ROOT).parts[:-1])
    if parts[0] == "clients":
        return parts[1:]
    return parts if parts[0] in ("tests", "examples") else ["flowmp", *parts]


def imported_modules(path: Path, package: list[str] | None = None) -> set[str]:
    """Every module a file imports, relative imports resolved against its package; for
    `from X import y` both X and X.y (y may be a submodule)."""
    package = package_of(path) if package is None else package
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
            elif node.level > len(package):
                names.add(ABOVE_THE_TOP)
                continue
            else:
                base = ".".join(package[:len(package) - node.level + 1] + ([node.module] if node.module else []))
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names if a.name != "*")
    return names


def dependency_offences(path: Path, names: set[str]) -> list[str]:
    rel = path.relative_to(ROOT)
    pkg, offences = rel.parts[0], []
    for name in sorted(names):
        top = name.split(".")[0]
        if name == ABOVE_THE_TOP:
            offences.append(f"{rel}: {name}")
        if top in ("models", "service", "bench"):
            offences.append(f"{rel} imports {name} (use flowmp.{name})")
        if pkg == "models" and name.startswith(("flowmp.service", "flowmp.bench")):
            offences.append(f"{rel}: models must not import {name}")
        if pkg == "service" and name.startswith("flowmp.bench") and path.name != "cli.py":
            offences.append(f"{rel}: the HTTP layer must not import {name}")
        if pkg == "clients" and (top in ("torch", "flowmp") or name.startswith("flowmp.")):
            offences.append(f"{rel}: the client must not import {name}")
    return offences


def code_text(path: Path) -> str:
    """The file's code with comments dropped and string literals emptied, so that a rule
    matches what runs, not what a docstring mentions."""
    out = []
    for tok in tokenize.generate_tokens(io.StringIO(path.read_text()).readline):
        if tok.type == tokenize.COMMENT or tok.type == getattr(tokenize, "FSTRING_MIDDLE", None):
            continue
        out.append('""' if tok.type == tokenize.STRING else tok.string)
    return " ".join(out)


def test_there_are_sources_to_check():
    assert len(SOURCES) > 40 and any(p.name == "planner.py" for p in SOURCES)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_module_is_a_room_of_one_job(path: Path):
    lines = len(path.read_text().splitlines())
    assert lines <= MAX_LINES, f"{path.relative_to(ROOT)} has {lines} lines"


def test_one_direction_of_dependency_and_one_namespace():
    offences = [o for path in SOURCES for o in dependency_offences(path, imported_modules(path))]
    assert not offences, "\n".join(offences)


def test_relative_imports_are_resolved_and_checked(tmp_path):
    assert "flowmp.models.fallback" in imported_modules(ROOT / "models" / "planner.py")
    assert "flowmp.service.schemas" in imported_modules(ROOT / "service" / "routers" / "plan.py")
    assert "flowmp_client.errors" in imported_modules(ROOT / "clients" / "flowmp_client" / "_protocol.py")
    sneaky = tmp_path / "sneaky.py"
    sneaky.write_text("from ..service import app\nfrom .. import bench\nfrom .... import beyond\n")
    assert {"flowmp.models.service", "flowmp.models.bench", ABOVE_THE_TOP} <= imported_modules(
        sneaky, package=["flowmp", "models", "field"])
    names = imported_modules(sneaky, package=["flowmp", "models"])
    assert {"flowmp.service", "flowmp.service.app", "flowmp.bench"} <= names
    offences = dependency_offences(ROOT / "models" / "sneaky.py", names)
    assert any("models must not import flowmp.service" in o for o in offences)
    assert any("models must not import flowmp.bench" in o for o in offences)
    client_names = imported_modules(sneaky, package=["flowmp_client"])
    assert ABOVE_THE_TOP in client_names
    assert dependency_offences(ROOT / "clients" / "flowmp_client" / "sneaky.py", client_names)


# Unpickling runs code: nothing may load pickles or hand objects to multiprocessing's pickling
# Pool / Queue (the forked workers send plain bytes over pipes, models.experts.generation).
PICKLING_MODULES = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib"}
_MP_PICKLERS = r"(?:Pool|Queue|SimpleQueue|JoinableQueue)"
PICKLING = [
    (re.compile(r"\ballow_pickle\s*=\s*True\b"), "allow_pickle=True"),
    (re.compile(r"\btorch\s*\.\s*load\s*\("), "torch.load("),
    (re.compile(r"\bfrom\s+multiprocessing(?:\s*\.\s*\w+)*\s+import\s+[^\n]*?\b" + _MP_PICKLERS + r"\b"),
     "a multiprocessing Pool / Queue import"),
    (re.compile(r"(?:\b(?!queue\b|asyncio\b)\w+|\))\s*\.\s*" + _MP_PICKLERS + r"\s*\("),
     "a multiprocessing Pool / Queue"),
]


@pytest.mark.parametrize("text, caught", [
    ("np.load(f, allow_pickle = True)", True), ("np.load(f, allow_pickle=False)", False),
    ("state = torch.load(path)", True), ("torch.load_state_dict(x)", False),
    ("with mp.get_context('fork').Pool(2) as p: pass", True), ("q = multiprocessing.Queue()", True),
    ("q = ctx.SimpleQueue()", True), ("from multiprocessing import Pool", True),
    ("from multiprocessing.pool import ThreadPool, Pool", True),
    ("q = queue.Queue()", False), ("q = asyncio.Queue()", False), ("a, b = fork.Pipe()", False),
    ('"""a multiprocessing.Pool pickles every task"""', False), ("x = 1  # torch.load(", False),
])
def test_the_pickle_rules_catch_what_they_name(tmp_path, text, caught):
    probe = tmp_path / "probe.py"
    probe.write_text(text + "\n")
    assert any(rx.search(code_text(probe)) for rx, _ in PICKLING) == caught


def test_no_pickle_anywhere():
    users = []
    for path in SOURCES + TESTS + EXAMPLES:
        rel = path.relative_to(ROOT)
        if PICKLING_MODULES & {n.split(".")[0] for n in imported_modules(path)}:
            users.append(f"{rel}: imports a pickling module")
        text = code_text(path)
        users += [f"{rel}: {what}" for rx, what in PICKLING if rx.search(text)]
    assert not users, users


def test_comments_cite_only_this_repository():
    outside = [f"{p.relative_to(ROOT)}:{i}" for p in SOURCES for i, line in enumerate(p.read_text().splitlines(), 1)
               if "DESIGN" in line or "shared/" in line]
    assert not outside, outside
    assert (ROOT / "docs" / "ARCHITECTURE.md").is_file()


def test_architecture_citations_name_sections_that_exist():
    headings = re.findall(r"^## (\d+)\.", (ROOT / "docs" / "ARCHITECTURE.md").read_text(), flags=re.M)
    assert len(headings) >= 8, headings
    cited, missing = 0, []
    for path in SOURCES + TESTS + EXAMPLES:
        for i, line in enumerate(path.read_text().splitlines(), 1):
            for n in re.findall(r"ARCHITECTURE\.md\s*§\s*(\d+)", line):
                cited += 1
                if n not in headings:
                    missing.append(f"{path.relative_to(ROOT)}:{i} cites §{n}")
    assert cited > 10 and not missing, missing
