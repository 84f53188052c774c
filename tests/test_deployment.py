"""The deployment files, read as text (no Docker engine runs here; tests/test_replicas.py runs
their topology): non-root images with a /ready health check and pinned versions, compose with
several replicas behind nginx, and a constraints file that pins every runtime dependency."""
from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"


def _name(requirement: str) -> str:
    return re.split(r"[<>=!~\[ ;]", requirement, maxsplit=1)[0].strip().lower().replace("_", "-")


def test_images_run_as_a_user_with_a_ready_check_and_pinned_versions():
    for name in ("Dockerfile", "Dockerfile.cuda"):
        text = (DOCKER / name).read_text()
        final = text.split("\nFROM ")[-1]  # the image that runs (the last stage)
        user = re.findall(r"^USER (\S+)", final, flags=re.M)
        assert user and user[-1] not in ("root", "0"), name
        health = re.search(r"^HEALTHCHECK .*?(?=^\S)", final, flags=re.M | re.S)
        assert health and "/ready" in health.group(0) and "/health" not in health.group(0), name
        assert re.search(r"torch==\d+\.\d+\.\d+", text), name
        assert "-c docker/constraints.txt" in text, name
        for base in re.findall(r"^FROM (\S+)", text, flags=re.M):
            assert base.startswith("${") or re.search(r":\d", base), f"{name}: unpinned base image {base}"
        assert not re.search(r"https?://(?!127\.0\.0\.1)", text), f"{name} names a host"
    assert "--device" not in (DOCKER / "Dockerfile.cuda").read_text().split("CMD")[-1]  # cpu when no GPU


def test_constraints_pin_every_runtime_dependency():
    pins = {}
    for line in (DOCKER / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, version = line.partition("==")
            assert version and re.match(r"^\d", version), line
            pins[_name(name)] = version
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    client = tomllib.loads((ROOT / "clients" / "pyproject.toml").read_text())["project"]["dependencies"]
    missing = {_name(r) for r in project + client} - set(pins) - {"torch"}
    assert not missing, missing


def test_compose_runs_replicas_behind_nginx():
    text = (DOCKER / "compose.yaml").read_text()
    replicas = re.search(r"replicas:\s*(\d+)", text)
    assert replicas and int(replicas.group(1)) >= 2
    assert re.search(r"image:\s*nginx:\d", text) and "./nginx.conf:/etc/nginx/nginx.conf" in text
    assert "/ready" in text and "condition: service_healthy" in text
    conf = (DOCKER / "nginx.conf").read_text()
    assert "proxy_pass http://flowmp;" in conf and re.search(r"proxy_next_upstream .*error", conf)
