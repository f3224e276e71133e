"""Readiness under ``chorus serve --watch`` (issue #17 item 5), through the real command.

A repository's readiness is about what is on disk now: a broken bundle directory makes the server
unready while it is there and stops mattering once it is gone, and a refused update of a bundle
that is serving leaves the server ready on the version it keeps serving.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest

from tests.service_fixtures import build_test_bundle, free_port, stop_process

_WATCH_INTERVAL_S = 0.1
_WAIT_S = 20.0
"""How long a probe may take to reflect a change on disk (many polls; the machine is shared)."""
_START_TIMEOUT_S = 60.0


@pytest.fixture()
def watched(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """``chorus serve --watch`` (the console script's code) over a repository of ``default``."""
    build_test_bundle(tmp_path, "default", members=2)
    port = free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CHORUS_WATCH_INTERVAL_S": str(_WATCH_INTERVAL_S)}
    command = [sys.executable, "-m", "chorus.cli", "serve", "--watch"]
    command += ["--model-dir", str(tmp_path), "--port", str(port), "--log-level", "warning"]
    process = subprocess.Popen(command, env=env, stderr=subprocess.DEVNULL, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_for(
            lambda: _status(url, "/readyz") == 200, "the server to become ready", _START_TIMEOUT_S
        )
        yield url, tmp_path
    finally:
        stop_process(process)


def _status(url: str, path: str) -> int | None:
    try:
        return httpx.get(url + path, timeout=2.0).status_code
    except httpx.TransportError:
        return None


def _wait_for(condition: Callable[[], bool], what: str, timeout_s: float = _WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _probes(url: str) -> tuple[int | None, int | None]:
    return _status(url, "/readyz"), _status(url, "/v2/health/ready")


def test_a_broken_bundle_that_is_deleted_no_longer_blocks_readiness(
    watched: tuple[str, Path],
) -> None:
    url, repo = watched
    broken = repo / "broken"
    broken.mkdir()
    (broken / "manifest.json").write_text("{not json")
    _wait_for(lambda: _probes(url) == (503, 503), "the broken bundle to make both probes 503")
    problems = httpx.get(f"{url}/readyz").json()["problems"]
    assert len(problems) == 1 and problems[0].startswith("broken: ")

    shutil.rmtree(broken)
    _wait_for(lambda: _probes(url) == (200, 200), "both probes to recover once it is gone")
    assert httpx.get(f"{url}/readyz").json() == {
        "ready": True,
        "models": ["default"],
        "problems": [],
    }
    # Still serving, and a broken directory that comes back is noticed again.
    assert httpx.post(f"{url}/v1/models/default/act", json={"observation": [0.0] * 28}).is_success
    broken.mkdir()
    (broken / "manifest.json").write_text("[]")
    _wait_for(lambda: _probes(url) == (503, 503), "the broken bundle's return to be noticed")


def test_a_refused_update_keeps_the_server_ready_on_the_previous_version(
    watched: tuple[str, Path],
) -> None:
    url, repo = watched
    (repo / "default" / "ensemble.onnx").write_bytes(b"not an onnx graph")
    # The refusal is counted (the watch tried and failed), yet the server stays ready: it serves
    # the version it had, which is what a readiness probe asks.
    _wait_for(
        lambda: (
            'chorus_reloads_total{model="default",outcome="failure"} 1.0'
            in httpx.get(f"{url}/metrics").text
        ),
        "the watch to refuse the corrupted bundle",
    )
    assert _probes(url) == (200, 200)
    answer = httpx.post(f"{url}/v1/models/default/act", json={"observation": [0.0] * 28})
    assert answer.status_code == 200 and answer.json()["model"]["version"] == "test.1"
