"""`chorus serve --workers 2`: every scrape shows the whole server, whichever worker answers it.

Before multiprocess mode each worker counted only its own requests, and scrapes alternated between
their shares (12, 8, 12, 8 …).
"""

from __future__ import annotations

import os
from pathlib import Path

import httpx
import pytest
from prometheus_client import Counter, Gauge, Histogram
from prometheus_client.parser import text_string_to_metric_families

from service import metrics
from tests.service.test_slow_clients import OBSERVATION, chorus_serve
from tests.service_fixtures import build_test_bundle

WORKERS = 2
REQUESTS = 20
SCRAPES = 8
ACT = "/v1/models/{name}/act"


def _sample(metrics_text: str, name: str, **labels: str) -> float | None:
    values = [
        sample.value
        for family in text_string_to_metric_families(metrics_text)
        for sample in family.samples
        if sample.name == name and labels.items() <= sample.labels.items()
    ]
    return sum(values) if values else None


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    repo = tmp_path_factory.mktemp("multiworker_models")
    build_test_bundle(repo, "default", members=2)
    return repo


def test_every_scrape_counts_every_workers_requests(repo: Path, tmp_path: Path) -> None:
    metrics_dir = tmp_path / "metrics"
    metrics_dir.mkdir()
    (metrics_dir / "counter_999999.db").write_bytes(b"left by an earlier server")
    env = {"PROMETHEUS_MULTIPROC_DIR": str(metrics_dir)}
    with chorus_serve("--model-dir", str(repo), "--workers", str(WORKERS), env=env) as url:
        # A new connection per request, so the kernel hands them to both workers.
        for _ in range(REQUESTS):
            response = httpx.post(f"{url}/v1/models/default/act", json=OBSERVATION, timeout=10)
            assert response.status_code == 200
        scrapes = [httpx.get(f"{url}/metrics", timeout=10).text for _ in range(SCRAPES)]
        writers = {path.stem.rsplit("_", 1)[1] for path in metrics_dir.glob("counter_*.db")}
    ok = {"model": "default", "endpoint": ACT, "code": "200"}
    counted = [_sample(text, "chorus_requests_total", **ok) for text in scrapes]
    assert counted == [REQUESTS] * SCRAPES
    durations = [_sample(t, "chorus_request_duration_seconds_count", endpoint=ACT) for t in scrapes]
    assert durations == [REQUESTS] * SCRAPES
    assert len(writers) == WORKERS, f"both workers must have written their counters: {writers}"
    assert "999999" not in writers, "an earlier server's files must be removed at start"
    # Each worker loaded the bundle: the info gauge merges to 1, the reload counters start at 0.
    for text in scrapes:
        assert _sample(text, "chorus_model_info", model="default") == 1.0
        assert _sample(text, "chorus_reloads_total", model="default", outcome="failure") == 0.0


def test_one_worker_keeps_the_in_memory_registry(repo: Path) -> None:
    with chorus_serve("--model-dir", str(repo)) as url:
        for _ in range(3):
            assert httpx.post(f"{url}/v1/models/default/act", json=OBSERVATION).status_code == 200
        text = httpx.get(f"{url}/metrics").text
    ok = {"model": "default", "endpoint": ACT, "code": "200"}
    assert _sample(text, "chorus_requests_total", **ok) == 3
    # Only the in-process registry exports the process collector's series.
    assert _sample(text, "process_cpu_seconds_total") is not None


def _families(metrics_text: str) -> dict[str, list[dict[str, str]]]:
    found: dict[str, list[dict[str, str]]] = {}
    for family in text_string_to_metric_families(metrics_text):
        found.setdefault(family.name, []).extend(dict(s.labels) for s in family.samples)
    return found


def test_the_chorus_command_with_workers_exports_process_and_only_server_metrics(
    repo: Path,
) -> None:
    """The whole `chorus` command (which also imports the controller for its drive commands)."""
    entry = ("-m", "chorus.cli", "serve")
    with chorus_serve("--model-dir", str(repo), "--workers", str(WORKERS), entry=entry) as url:
        for _ in range(REQUESTS):
            response = httpx.post(f"{url}/v1/models/default/act", json=OBSERVATION, timeout=10)
            assert response.status_code == 200
        families = _families(httpx.get(f"{url}/metrics", timeout=10).text)
        pids = {labels["pid"] for labels in families.get("process_resident_memory_bytes", [])}
        alive = {pid for pid in pids if Path(f"/proc/{pid}").exists()}
    # The controller's counters belong to `chorus drive`; a server never updates them.
    assert not [name for name in families if name.startswith("chorus_controller_")]
    assert {n for n in families if n.startswith("chorus_")} == metrics.service_family_names()
    # Every worker's process metrics, one series each, by pid (the answering worker's own too).
    assert len(pids) == WORKERS and alive == pids, pids
    for name in ("process_cpu_seconds_total", "process_open_fds", "process_start_time_seconds"):
        assert {labels["pid"] for labels in families[name.removesuffix("_total")]} == pids


def test_every_metric_the_service_declares_is_exported_in_multiprocess_mode() -> None:
    declared = {
        value for value in vars(metrics).values() if isinstance(value, (Counter, Gauge, Histogram))
    }
    assert declared == set(metrics.SERVICE_METRICS)


def test_process_metrics_skip_exited_workers_and_reused_pids(tmp_path: Path) -> None:
    """A pid whose process is gone, or now belongs to another parent, gets no process series."""
    directory = tmp_path / "metrics"
    directory.mkdir()
    me = os.getpid()
    # This process as a "worker" (its parent is the supervisor the collector compares with), pid 1
    # (init: another parent) and a pid no process has.
    for pid in (me, 1, 2**22 + 1):
        (directory / f"counter_{pid}.db").write_bytes(b"")
    collector = metrics.WorkerProcesses(directory)
    families = {family.name: family for family in collector.collect()}
    assert {s.labels["pid"] for s in families["process_resident_memory_bytes"].samples} == {str(me)}
