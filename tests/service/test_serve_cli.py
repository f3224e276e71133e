"""`chorus serve`: its options, and a real process serving a repository (or reporting it empty)."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from service import cli
from service.settings import Settings, embedded_model_dir
from tests.server_process import SERVE
from tests.service_fixtures import build_test_bundle, free_port

_START_TIMEOUT_S = 60.0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="chorus")
    cli.register(parser.add_subparsers())
    return parser


def test_serve_options_and_defaults() -> None:
    args = _parser().parse_args(["serve"])
    assert (args.host, args.port, args.model_dir, args.workers) == ("127.0.0.1", 8000, None, 1)
    assert args.watch is False and args.func is cli.run
    args = _parser().parse_args(
        ["serve", "--host", "0.0.0.0", "--port", "9", "--model-dir", "/m", "--workers", "2",
         "--log-level", "debug", "--watch"]
    )  # fmt: skip
    assert (args.host, args.port, str(args.model_dir), args.workers) == ("0.0.0.0", 9, "/m", 2)
    assert args.log_level == "debug" and args.watch


def test_every_option_has_help() -> None:
    sub = _parser()._subparsers._group_actions[0].choices["serve"]  # type: ignore[union-attr]
    for action in sub._actions:
        if action.option_strings and action.dest != "help":
            assert action.help, action.option_strings


def test_settings_default_to_the_embedded_repository(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CHORUS_MODEL_DIR", raising=False)
    assert Settings().model_dir == embedded_model_dir()
    assert embedded_model_dir() == Path(cli.__file__).parent / "models"
    monkeypatch.setenv("CHORUS_MODEL_DIR", "/tmp/elsewhere")
    monkeypatch.setenv("CHORUS_MAX_BATCH", "7")
    monkeypatch.setenv("CHORUS_API_KEYS", "k1,k2")
    settings = Settings()
    assert settings.model_dir == Path("/tmp/elsewhere") and settings.max_batch == 7
    assert len(settings.api_keys) == 2


def test_zero_workers_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.run(_parser().parse_args(["serve", "--workers", "0"])) == 2
    assert "--workers" in capsys.readouterr().err


def _serve(*args: str, env: dict[str, str] | None = None) -> tuple[subprocess.Popen[str], str]:
    port = free_port()
    process = subprocess.Popen(
        [sys.executable, "-c", SERVE, "--port", str(port), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**(os.environ if env is None else env), "OMP_NUM_THREADS": "1"},
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + _START_TIMEOUT_S
    while time.monotonic() < deadline and process.poll() is None:
        try:
            httpx.get(f"{url}/healthz", timeout=1.0)
            return process, url
        except httpx.TransportError:
            time.sleep(0.1)
    process.kill()
    raise AssertionError(f"server did not start: {process.communicate()[1]}")


def _stop(process: subprocess.Popen[str]) -> str:
    process.terminate()
    try:
        _, stderr = process.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        _, stderr = process.communicate()
    return stderr


def test_serve_a_model_directory_with_json_logs(tmp_path: Path) -> None:
    build_test_bundle(tmp_path, "default", members=2)
    process, url = _serve("--model-dir", str(tmp_path), "--log-level", "info")
    try:
        assert httpx.get(f"{url}/readyz").status_code == 200
        response = httpx.post(
            f"{url}/v1/models/default/act",
            json={"observation": [0.0] * 28},
            headers={"X-Request-ID": "cli-test-42"},
        )
        assert response.status_code == 200
    finally:
        stderr = _stop(process)
    lines = _json_lines(stderr)
    access = [line for line in lines if line["logger"] == "service.access"]
    assert {"method": "POST", "status": 200, "request_id": "cli-test-42"}.items() <= access[
        -1
    ].items()
    assert any(line["msg"] == "bundle loaded" for line in lines)


def test_missing_default_is_reported_not_fatal(tmp_path: Path) -> None:
    # An empty repository stands in for the embedded one before training has produced `default`.
    process, url = _serve(env={**os.environ, "CHORUS_MODEL_DIR": str(tmp_path)})
    try:
        ready = httpx.get(f"{url}/readyz")
        assert ready.status_code == 503
        assert "no bundles in" in ready.json()["problems"][0]
        assert httpx.get(f"{url}/v2/health/ready").status_code == 503
        assert httpx.get(f"{url}/healthz").status_code == 200
    finally:
        stderr = _stop(process)
    assert any(line["msg"] == "not ready" for line in _json_lines(stderr))


def _json_lines(stderr: str) -> list[dict[str, object]]:
    """The JSON log lines of a server's stderr (every line must be one)."""
    return [json.loads(line) for line in stderr.splitlines() if line.strip()]


def test_no_arguments_serves_the_embedded_repository() -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CHORUS_")}
    has_default = (embedded_model_dir() / "default" / "manifest.json").exists()
    process, url = _serve(env=env)
    try:
        assert httpx.get(f"{url}/healthz").status_code == 200
        ready = httpx.get(f"{url}/readyz")
        assert ready.status_code == (200 if has_default else 503)
    finally:
        stderr = _stop(process)
    if (
        not has_default
    ):  # until training ships `default`, say so plainly — never serve random weights
        assert "has no 'default' bundle yet" in stderr
