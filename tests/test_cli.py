"""The `flowmp` command line against a real server (conftest) and in process: plan a request
file, draw it (the PNG is checked for content), health, models, --version."""
from __future__ import annotations

import json

import numpy as np
import pytest

from flowmp.service.cli import main

from .conftest import TINY_MODEL_ID
from .test_service import GOAL, START

REQUEST = {"robot": "point_mass_2d", "scene": "simple2d", "start": START, "goal": GOAL, "num_trajectories": 8,
           "seed": 1, "return": "all", "fallback": "never",
           "obstacles": [{"type": "box", "center": [0.2, -0.3], "size": [0.2, 0.1]}]}


@pytest.fixture()
def request_file(tmp_path):
    path = tmp_path / "request.json"
    path.write_text(json.dumps(REQUEST))
    return path


def assert_drawn(path, min_colours: int = 4) -> None:
    """A real figure: not blank, several colours, much of it not background."""
    import matplotlib.image as mpimg

    image = mpimg.imread(path)[..., :3]
    assert image.shape[0] >= 400 and image.shape[1] >= 800
    ink = (image < 0.95).any(axis=2)
    assert 0.03 < ink.mean() < 0.9, ink.mean()
    colours = {tuple(c) for c in np.round(image[ink] * 8).astype(int).reshape(-1, 3)}
    assert len(colours) >= min_colours and image.std() > 0.05


def test_plan_against_a_running_server_with_a_plot(base_url, request_file, tmp_path, capsys):
    png = tmp_path / "plan.png"
    code = main(["plan", str(request_file), "--url", base_url, "--plot", str(png)])
    summary = json.loads(capsys.readouterr().out)
    assert code == (0 if summary["num_valid"] else 1)
    assert summary["model"]["id"] == TINY_MODEL_ID and summary["num_sampled"] == 8
    assert summary["error_code"]["val"] == (1 if summary["num_valid"] else -1)
    assert_drawn(png)


def test_plan_in_process_full_answer_and_plot(tiny_checkpoints, request_file, tmp_path, capsys):
    png = tmp_path / "local.png"
    code = main(["plan", str(request_file), "--checkpoints", str(tiny_checkpoints), "--device", "cpu", "--full",
                 "--plot", str(png)])
    answer = json.loads(capsys.readouterr().out)
    assert code == (0 if answer["num_valid"] else 1) and answer["request_id"] == "local"
    assert len(answer["trajectories"]) == 8 and answer["trajectories"][0]["joint_names"] == ["x", "y"]
    assert_drawn(png)


def test_plan_error_answer_is_printed_not_raised(base_url, tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**REQUEST, "start": [0.0, 0.0, 0.0]}))
    assert main(["plan", str(bad), "--url", base_url]) == 2
    err = capsys.readouterr().err
    assert "HTTP 422" in err and '"field":"start"' in err.replace(" ", "")


def test_bad_input_in_process_names_the_field_without_a_traceback(tiny_checkpoints, tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**REQUEST, "start": [0.0, 0.0, 0.0]}))
    assert main(["plan", str(bad), "--checkpoints", str(tiny_checkpoints)]) == 2
    err = capsys.readouterr().err
    assert "start" in err and "Traceback" not in err
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    assert main(["plan", str(broken)]) == 2 and "broken.json" in capsys.readouterr().err


def test_health_models_and_version(base_url, capsys):
    assert main(["health", "--url", base_url]) == 0
    health = json.loads(capsys.readouterr().out)
    assert health["status"] == "ok" and health["models"] == [TINY_MODEL_ID]
    assert main(["models", "--url", base_url]) == 0
    models = json.loads(capsys.readouterr().out)["models"]
    assert [m["id"] for m in models] == [TINY_MODEL_ID] and set(models[0]) == {"id", "robot", "scene", "recommended"}
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0 and capsys.readouterr().out.startswith("flowmp ")


def test_unreachable_server_is_reported(tmp_path, request_file, capsys):
    assert main(["health", "--url", "http://127.0.0.1:9", "--timeout", "2"]) == 2
    assert "cannot reach" in capsys.readouterr().err
