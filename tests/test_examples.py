"""The numbered examples run as a user would run them (shipped checkpoints, CPU), and the
example request files are accepted by `flowmp plan`."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from flowmp.models.registry import shipped_checkpoint_dir

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
SCRIPTS = sorted(EXAMPLES.glob("[0-9][0-9]_*.py"))

pytestmark = pytest.mark.skipif(not any(shipped_checkpoint_dir().glob("*.json")), reason="no shipped checkpoint")


def run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FLOWMP_")} | {"OMP_NUM_THREADS": "1"}
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def test_examples_are_numbered_and_there_are_some():
    assert [p.name[:2] for p in SCRIPTS] == [f"{i:02d}" for i in range(1, len(SCRIPTS) + 1)]
    assert len(SCRIPTS) >= 2


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.stem for p in SCRIPTS])
def test_example_runs(script: Path, tmp_path):
    done = run([sys.executable, str(script)], cwd=tmp_path)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    out = done.stdout
    if script.name.startswith("01_"):  # the fallback may add trajectories to the 25 sampled
        counts = re.search(r"SUCCESS: (\d+)/(\d+) valid", out)
        assert counts and 1 <= int(counts[1]) <= int(counts[2]) and int(counts[2]) >= 25, out
        assert "best:" in out and "t =" in out
    elif script.name.startswith("02_"):
        # 16 from the field, and the fallback's paths when the field gave none
        found = re.search(r"SUCCESS with point_mass_2d-dense2d: [1-9]\d*/(16|20) valid", out)
        assert found and len(re.findall(r"^\s+#\s*\d+ ", out, flags=re.M)) == int(found.group(1))
    elif script.name.startswith("03_"):
        valid = dict(re.findall(r"^(FlowMP \(recommended\)|bent_lines)\s+(\d+)/25 valid", out, flags=re.M))
        assert set(valid) == {"FlowMP (recommended)", "bent_lines"}, out
        assert all(0 <= int(n) <= 25 for n in valid.values()), valid
        rrt = re.search(r"^OMPL RRT-Connect\s+a path of (\d+) vertices, (\d+\.\d+) m long", out, flags=re.M)
        assert rrt and int(rrt[1]) >= 2 and float(rrt[2]) > 0, out
    elif script.name.startswith("04_"):
        assert "SUCCESS (MoveIt error_code 1)" in out, out
        message = json.loads((tmp_path / "joint_trajectory.json").read_text())
        points = message["points"]
        found = re.search(r"best: (\d+) points at 100 Hz over (\d+\.\d+) s", out)
        assert found and len(points) == int(found[1]) and message["joint_names"] == ["x", "y"], out
        last = points[-1]["time_from_start"]
        assert abs(last["sec"] + last["nanosec"] * 1e-9 - (len(points) - 1) * 0.01) < 1e-9


@pytest.mark.parametrize("request_file", sorted((EXAMPLES / "requests").glob("*.json")), ids=lambda p: p.stem)
def test_example_requests_plan_locally(request_file: Path, tmp_path):
    flowmp = Path(sys.executable).with_name("flowmp")
    done = run([str(flowmp), "plan", str(request_file)], cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert '"status": "SUCCESS"' in done.stdout
