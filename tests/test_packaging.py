"""The wheel: one import namespace (`flowmp`), the shipped checkpoints and scenes inside,
the benchmark's study checkpoints outside, and a plain (non-editable) install that plans and
serves with no source checkout in reach."""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import sysconfig
import time
import venv
import zipfile
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel built from a copy of the tracked and untracked-but-not-ignored files: an
    in-tree build would reuse a stale build/ folder (modules deleted since would ship)."""
    source, out = tmp_path_factory.mktemp("source"), tmp_path_factory.mktemp("wheel")
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                            check=True, capture_output=True).stdout.decode().split("\0")
    for name in filter(None, listed):
        if (ROOT / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, source / name)
    assert (source / "bench" / "checkpoints").is_dir(), "the copy must hold the study checkpoints it must not ship"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out),
                    str(source)], check=True, capture_output=True, text=True)
    (path,) = out.glob("flowmp-*.whl")
    return path


def test_wheel_has_only_the_flowmp_namespace(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    dist_info = {t for t in top if t.endswith(".dist-info")}
    assert len(dist_info) == 1 and next(iter(dist_info)).startswith("flowmp-")
    assert top - dist_info == {"flowmp"}, f"unexpected top-level entries: {sorted(top - dist_info - {'flowmp'})}"
    second = {n.split("/")[1] for n in names if n.startswith("flowmp/")}
    assert {"models", "service", "bench"} <= second
    assert not any(n.startswith("flowmp/bench/checkpoints") for n in names), "study checkpoints must not ship"
    prefix = "flowmp/models/checkpoints/"
    shipped = {n[len(prefix):] for n in names if n.startswith(prefix)}
    assert any(n.endswith(".safetensors") for n in shipped) and any(n.endswith(".json") for n in shipped)
    checkpoints = ROOT / "models" / "checkpoints"
    files = {p.relative_to(checkpoints).as_posix() for p in checkpoints.rglob("*") if p.is_file()}
    assert files <= shipped and any(f.startswith("teachers/") and f.endswith(".json") for f in files)
    scenes = {Path(n).name for n in names if n.startswith("flowmp/models/data/scenes/")}
    assert "maze2d.json" in scenes and "dense2d.json" in scenes
    assert not any(n.endswith((".pkl", ".pickle", ".pt")) for n in names)


def _installed_venv(tmp: Path, wheel: Path) -> tuple[Path, dict]:
    """A fresh venv holding only the wheel. Its dependencies come from this interpreter's
    site-packages through a .pth of plain paths (that folder and cmeel's prefix, where Coal and
    Pinocchio live), which does not run that folder's own .pth files: the editable install of
    the checkout stays out of reach."""
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel)],
                   check=True, capture_output=True, text=True)
    deps = Path(sysconfig.get_paths()["purelib"])
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    paths = [deps] + sorted((deps / "cmeel.prefix" / "lib").glob("python3*/site-packages"))
    (Path(site) / "flowmp-test-dependencies.pth").write_text("".join(f"{p}\n" for p in paths))
    env = {k: v for k, v in os.environ.items() if not k.startswith(("FLOWMP_", "PYTHON"))}
    return env_dir / "bin", env


def test_plain_install_plans_and_serves_without_the_checkout(wheel, tmp_path):
    bin_dir, env = _installed_venv(tmp_path, wheel)
    work = tmp_path / "elsewhere"
    work.mkdir()
    where = subprocess.run([str(bin_dir / "python"), "-c", "import flowmp.models.planner as p; print(p.__file__)"],
                           cwd=work, env=env, check=True, capture_output=True, text=True).stdout.strip()
    assert str(ROOT) not in where and "site-packages" in where
    body = {"robot": "point_mass_2d", "scene": "simple2d", "start": [-0.8, -0.8], "goal": [0.8, 0.7],
            "num_trajectories": 8, "seed": 0}
    request = work / "request.json"
    request.write_text(json.dumps(body))
    planned = subprocess.run([str(bin_dir / "flowmp"), "plan", str(request)], cwd=work, env=env,
                             capture_output=True, text=True, timeout=300)
    assert planned.returncode == 0, planned.stderr[-2000:]
    answer = json.loads(planned.stdout)
    assert answer["status"] == "SUCCESS" and answer["model"]["id"] == "point_mass_2d-simple2d"

    with socket.socket() as s:  # a port the OS says is free now (the server binds it itself)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([str(bin_dir / "flowmp"), "serve", "--port", str(port), "--log-level", "warning"],
                              cwd=work, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        health = None
        while time.monotonic() < deadline and server.poll() is None:
            try:
                health = httpx.get(f"http://127.0.0.1:{port}/health", timeout=2).json()
                if health["ready"]:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        assert health is not None and health["ready"], f"server never ready: {health}"
        assert "point_mass_2d-maze2d" in health["models"]
        served = httpx.post(f"http://127.0.0.1:{port}/plan", json=body, timeout=120)
        assert served.status_code == 200, served.text
        answer = served.json()
        assert answer["status"] == "SUCCESS" and answer["model"]["id"] == "point_mass_2d-simple2d"
        assert answer["num_valid"] >= 1 and answer["trajectories"][0]["valid"]
    finally:
        server.terminate()
        server.wait(timeout=30)
