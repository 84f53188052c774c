"""Settings (service.settings): every FLOWMP_* variable reaches `flowmp serve` when no flag is
given, and a flag given on the command line wins over it; a real `flowmp serve` started with the
environment alone listens where FLOWMP_PORT says and serves what FLOWMP_CHECKPOINT_DIR holds."""
from __future__ import annotations

import httpx
import pytest

from flowmp.service.cli import SERVE_FLAGS, build_parser, serve_settings
from flowmp.service.settings import Settings

from .conftest import TINY_MODEL_ID
from .served import free_port, serve_process, wait_ready

# field -> (FLOWMP_* value, the value it parses to, a flag's value where `flowmp serve` has the flag)
SAMPLES = {
    "host": ("0.0.0.0", "0.0.0.0", "127.0.0.2"),
    "port": ("9123", 9123, "9124"),
    "checkpoint_dir": ("/srv/flowmp/models", "/srv/flowmp/models", "/elsewhere"),
    "device": ("cpu", "cpu", "cuda"),
    "max_body_bytes": ("2048", 2048, None),
    "max_concurrency": ("3", 3, "5"),
    "torch_threads": ("4", 4, None),
    "coal_threads": ("2", 2, None),
    "warmup": ("false", False, None),
    "log_level": ("warning", "warning", "debug"),
    "max_sampling_cost": ("1000", 1000, None),
    "max_polish_cost": ("2000", 2000, None),
    "max_obstacles": ("7", 7, None),
    "default_timeout_s": ("2.5", 2.5, None),
    "max_timeout_s": ("30", 30.0, None),
    "max_queue": ("0", 0, None),
    "api_key": ("k3y", "k3y", None),
    "metrics_need_key": ("false", False, None),
    "docs_need_key": ("true", True, None),
    "shutdown_grace_s": ("3", 3.0, None),
    "max_batch": ("16", 16, None),
    "batch_wait_ms": ("5", 5.0, None),
    "log_format": ("text", "text", None),
}
FLAG_OF = {field: flag for flag, field in SERVE_FLAGS.items()}


def _value(settings: Settings, field: str):
    value = getattr(settings, field)
    if field == "api_key":
        return value if value is None else value.get_secret_value()
    return str(value) if field == "checkpoint_dir" else value


def test_every_setting_has_a_sample_and_every_flag_a_setting():
    assert set(SAMPLES) == set(Settings.model_fields)
    assert set(FLAG_OF) <= set(SAMPLES)
    assert {f for f, (_, _, flag) in SAMPLES.items() if flag is not None} == set(FLAG_OF)


@pytest.mark.parametrize("field", sorted(SAMPLES))
def test_each_variable_reaches_serve_without_flags(monkeypatch, field):
    raw, parsed, _ = SAMPLES[field]
    monkeypatch.setenv(f"FLOWMP_{field.upper()}", raw)
    settings = serve_settings(build_parser().parse_args(["serve"]))
    assert _value(settings, field) == parsed
    monkeypatch.delenv(f"FLOWMP_{field.upper()}")
    assert _value(serve_settings(build_parser().parse_args(["serve"])), field) != parsed  # the sample is no default


@pytest.mark.parametrize("field", sorted(FLAG_OF))
def test_a_flag_wins_over_its_variable(monkeypatch, field):
    raw, _, flag_value = SAMPLES[field]
    monkeypatch.setenv(f"FLOWMP_{field.upper()}", raw)
    flag = "--" + FLAG_OF[field].replace("_", "-")
    settings = serve_settings(build_parser().parse_args(["serve", flag, flag_value]))
    expected = int(flag_value) if field in ("port", "max_concurrency") else flag_value
    assert _value(settings, field) == expected


def test_an_invalid_variable_is_refused_by_name(monkeypatch, capsys):
    from flowmp.service.cli import main

    monkeypatch.setenv("FLOWMP_PORT", "eighty")
    assert main(["serve"]) == 2
    assert "port" in capsys.readouterr().err


def test_flowmp_serve_reads_its_environment(tiny_checkpoints):
    port = free_port()
    env = {"FLOWMP_PORT": str(port), "FLOWMP_CHECKPOINT_DIR": str(tiny_checkpoints), "FLOWMP_DEVICE": "cpu",
           "FLOWMP_TORCH_THREADS": "1", "FLOWMP_API_KEY": "k3y", "FLOWMP_MAX_BODY_BYTES": "5000",
           "FLOWMP_LOG_LEVEL": "warning"}
    with serve_process([], env) as process:
        base_url = f"http://127.0.0.1:{port}"
        health = wait_ready(base_url, process)
        assert health["device"] == "cpu" and health["models"] == [TINY_MODEL_ID]
        assert httpx.get(f"{base_url}/models").status_code == 401
        keyed = {"x-api-key": "k3y"}
        assert httpx.get(f"{base_url}/models", headers=keyed).status_code == 200
        big = httpx.post(f"{base_url}/plan", headers={**keyed, "content-type": "application/json"}, content=b" " * 6000)
        assert big.status_code == 413


def test_a_port_flag_wins_over_flowmp_port(tiny_checkpoints):
    env_port, flag_port = free_port(), free_port()
    env = {"FLOWMP_PORT": str(env_port), "FLOWMP_CHECKPOINT_DIR": str(tiny_checkpoints), "FLOWMP_DEVICE": "cpu",
           "FLOWMP_TORCH_THREADS": "1", "FLOWMP_WARMUP": "false", "FLOWMP_LOG_LEVEL": "warning"}
    with serve_process(["--port", str(flag_port)], env) as process:
        wait_ready(f"http://127.0.0.1:{flag_port}", process)
        with pytest.raises(httpx.TransportError):
            httpx.get(f"http://127.0.0.1:{env_port}/health", timeout=2)
