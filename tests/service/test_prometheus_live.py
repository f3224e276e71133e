"""A real Prometheus scraping a real Chorus server on loopback, queried over its HTTP API.

Proves the pieces fit end to end: the exposition parses in Prometheus, the request counter and the
latency histogram arrive with the values the server itself reports, and PromQL of the kind the
dashboard and alert rules use (rate, histogram_quantile) evaluates over them.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families

from tests.service_fixtures import free_port, stop_process

PROMETHEUS_BINARY = shutil.which("prometheus")
pytestmark = pytest.mark.skipif(
    PROMETHEUS_BINARY is None,
    reason="prometheus binary not installed (Debian package `prometheus`; "
    "run .ci/install-system-deps.sh)",
)

SCRAPE_INTERVAL_S = 1
PROMETHEUS_START_TIMEOUT_S = 30.0
SCRAPE_WAIT_TIMEOUT_S = 30.0
POLL_INTERVAL_S = 0.5
ACT_REQUESTS = 7
OBS_DIM = 28


@pytest.fixture(scope="module")
def prometheus_url(server_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Prometheus on 127.0.0.1 scraping `server_url` every second; always killed afterwards."""
    workdir = tmp_path_factory.mktemp("prometheus")
    config = {
        "global": {"scrape_interval": f"{SCRAPE_INTERVAL_S}s"},
        "scrape_configs": [
            {
                "job_name": "chorus",
                "static_configs": [{"targets": [server_url.removeprefix("http://")]}],
            }
        ],
    }
    (workdir / "prometheus.yml").write_text(yaml.safe_dump(config))
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    log = (workdir / "prometheus.log").open("w")
    proc = subprocess.Popen(
        [
            str(PROMETHEUS_BINARY),
            f"--config.file={workdir / 'prometheus.yml'}",
            f"--storage.tsdb.path={workdir / 'data'}",
            f"--web.listen-address=127.0.0.1:{port}",
            "--log.level=warn",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        _wait_until(
            lambda: _ready(url),
            PROMETHEUS_START_TIMEOUT_S,
            f"Prometheus not ready; log:\n{_tail(workdir / 'prometheus.log')}",
            proc,
        )
        yield url
    finally:
        stop_process(proc)
        log.close()


def _ready(url: str) -> bool:
    try:
        return httpx.get(f"{url}/-/ready", timeout=1.0).status_code == 200
    except httpx.TransportError:
        return False


def _tail(path: Path) -> str:
    return path.read_text()[-3000:] if path.exists() else ""


def _wait_until(
    condition: Callable[[], bool],
    timeout_s: float,
    message: str,
    proc: subprocess.Popen[bytes] | None = None,
) -> None:
    """Poll `condition` until true; fail after `timeout_s` or as soon as `proc` has exited."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process exited with {proc.returncode}. {message}")
        if condition():
            return
        time.sleep(POLL_INTERVAL_S)
    raise AssertionError(f"timed out after {timeout_s} s. {message}")


def _query(prometheus_url: str, promql: str) -> list[dict[str, Any]]:
    """Instant query; the `result` vector (empty when nothing matches yet)."""
    response = httpx.get(f"{prometheus_url}/api/v1/query", params={"query": promql}, timeout=5)
    body = response.json()
    assert body["status"] == "success", body
    result: list[dict[str, Any]] = body["data"]["result"]
    return result


def _scalar(prometheus_url: str, promql: str) -> float | None:
    result = _query(prometheus_url, promql)
    return float(result[0]["value"][1]) if result else None


def _server_sample(metrics_text: str, name: str, **labels: str) -> float:
    """Sum of the server's own samples called `name` whose labels include `labels`."""
    return sum(
        sample.value
        for family in text_string_to_metric_families(metrics_text)
        for sample in family.samples
        if sample.name == name and labels.items() <= sample.labels.items()
    )


def _act_endpoint_label(metrics_text: str) -> str:
    """The `endpoint` label the server gives single-observation `act` calls."""
    endpoints = {
        sample.labels["endpoint"]
        for family in text_string_to_metric_families(metrics_text)
        for sample in family.samples
        if sample.name == "chorus_requests_total" and sample.labels.get("model") == "default"
    }
    (endpoint,) = {e for e in endpoints if "act" in e and "batch" not in e}
    return endpoint


def _act(http: httpx.Client, i: int) -> httpx.Response:
    return http.post("/v1/models/default/act", json={"observation": [0.01 * i] * OBS_DIM})


def test_prometheus_scrapes_request_counter_and_latency_histogram(
    server_url: str, prometheus_url: str
) -> None:
    with httpx.Client(base_url=server_url, timeout=10) as http:
        # One request first, so the labelled series exist, then a scrape of them: rate() later
        # needs a sample from before the measured traffic to see the counters move.
        assert _act(http, 0).status_code == 200
        endpoint = _act_endpoint_label(http.get("/metrics").text)
        _wait_until(
            lambda: (
                _scalar(prometheus_url, f'chorus_requests_total{{endpoint="{endpoint}"}}')
                is not None
            ),
            SCRAPE_WAIT_TIMEOUT_S,
            "Prometheus never scraped the server's request counter",
        )
        before = http.get("/metrics").text
        for i in range(ACT_REQUESTS):
            response = _act(http, i)
            assert response.status_code == 200, response.text
        after = http.get("/metrics").text

    ok = {"model": "default", "endpoint": endpoint, "code": "200"}
    served = _server_sample(after, "chorus_requests_total", **ok)
    assert served - _server_sample(before, "chorus_requests_total", **ok) == ACT_REQUESTS
    observed = _server_sample(after, "chorus_request_duration_seconds_count", endpoint=endpoint)

    selector = ",".join(f'{k}="{v}"' for k, v in ok.items())
    counter_query = f"sum(chorus_requests_total{{{selector}}})"
    count_query = f'sum(chorus_request_duration_seconds_count{{endpoint="{endpoint}"}})'
    # The server's numbers are the truth; wait (bounded) until a scrape after our requests lands.
    _wait_until(
        lambda: (
            _scalar(prometheus_url, counter_query) == served
            and _scalar(prometheus_url, count_query) == observed
        ),
        SCRAPE_WAIT_TIMEOUT_S,
        f"Prometheus never showed {counter_query} == {served} and {count_query} == {observed}",
    )

    buckets = _query(
        prometheus_url, f'chorus_request_duration_seconds_bucket{{endpoint="{endpoint}"}}'
    )
    server_bounds = {
        sample.labels["le"]
        for family in text_string_to_metric_families(after)
        for sample in family.samples
        if sample.name == "chorus_request_duration_seconds_bucket"
        and sample.labels["endpoint"] == endpoint
    }
    assert {b["metric"]["le"] for b in buckets} == server_bounds
    inf_bucket = next(float(b["value"][1]) for b in buckets if b["metric"]["le"] == "+Inf")
    assert inf_bucket == observed

    # The dashboard's latency panel: a quantile over the scraped buckets must be a real duration.
    # The rate window spans several 1 s scrapes, some of them after our requests.
    p99_query = (
        "histogram_quantile(0.99, sum by (le) "
        f'(rate(chorus_request_duration_seconds_bucket{{endpoint="{endpoint}"}}[1m])))'
    )
    _wait_until(
        lambda: (_scalar(prometheus_url, p99_query) or 0.0) > 0.0,
        SCRAPE_WAIT_TIMEOUT_S,
        f"{p99_query} never became positive",
    )
    p99_s = _scalar(prometheus_url, p99_query)
    assert p99_s is not None and 0.0 < p99_s < 10.0
