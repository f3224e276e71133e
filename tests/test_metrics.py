"""/metrics values change as requests are served (names of design §5.5)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from prometheus_client import REGISTRY

from service.settings import Settings
from tests.service_fixtures import build_test_bundle, running_server

pytest_plugins = ["tests.service_fixtures"]

ACT = "/v1/models/{name}/act"
BATCH = "/v1/models/{name}/act/batch"


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Own bundle names, so counts are not shared with other test modules in this process.
    repo = tmp_path_factory.mktemp("metrics_models")
    build_test_bundle(repo, "metered", members=4, seed=3, version="m.1")
    build_test_bundle(repo, "metered_det", members=2, stochastic=False, seed=4)
    return repo


@pytest.fixture(scope="module")
def client(repo: Path) -> Iterator[httpx.Client]:
    settings = Settings(model_dir=repo, admin_keys="metrics-admin")
    with running_server(settings) as url, httpx.Client(base_url=url, timeout=10.0) as http:
        yield http


def _value(name: str, **labels: str) -> float:
    return REGISTRY.get_sample_value(name, labels) or 0.0


def test_requests_are_counted_by_model_strategy_endpoint_status(client: httpx.Client) -> None:
    ok = {"model": "metered", "strategy": "mean", "endpoint": ACT, "status": "200"}
    bad = {"model": "metered", "strategy": "", "endpoint": ACT, "status": "422"}
    before_ok, before_bad = (
        _value("chorus_requests_total", **ok),
        _value("chorus_requests_total", **bad),
    )
    duration_before = _value("chorus_request_duration_seconds_count", endpoint=ACT)
    for _ in range(3):
        client.post("/v1/models/metered/act", json={"observation": [0.1] * 28, "strategy": "mean"})
    client.post("/v1/models/metered/act", json={"observation": [0.1] * 27})
    assert _value("chorus_requests_total", **ok) == before_ok + 3
    assert _value("chorus_requests_total", **bad) == before_bad + 1
    assert _value("chorus_request_duration_seconds_count", endpoint=ACT) == duration_before + 4


def test_inference_batch_and_diversity_histograms(client: httpx.Client) -> None:
    inference = _value("chorus_inference_duration_seconds_count", model="metered")
    batch_sum = _value("chorus_batch_size_sum", endpoint=BATCH)
    std_count = _value("chorus_action_std_count", model="metered")
    cv_count = _value("chorus_sigma_cv_count", model="metered")
    std_sum = _value("chorus_action_std_sum", model="metered")
    response = client.post("/v1/models/metered/act/batch", json={"observations": [[0.2] * 28] * 5})
    assert response.status_code == 200
    assert _value("chorus_inference_duration_seconds_count", model="metered") == inference + 1
    assert _value("chorus_batch_size_sum", endpoint=BATCH) == batch_sum + 5
    assert _value("chorus_action_std_count", model="metered") == std_count + 1
    assert _value("chorus_sigma_cv_count", model="metered") == cv_count + 1
    added = _value("chorus_action_std_sum", model="metered") - std_sum
    assert added == pytest.approx(response.json()["diversity"]["action_std"][0][0], rel=1e-6)


def test_deterministic_bundles_report_no_sigma_cv(client: httpx.Client) -> None:
    before = _value("chorus_action_std_count", model="metered_det")
    client.post("/v1/models/metered_det/act", json={"observation": [0.0] * 28})
    assert _value("chorus_action_std_count", model="metered_det") == before + 1
    assert _value("chorus_sigma_cv_count", model="metered_det") == 0.0


def test_model_info_and_reload_outcomes(client: httpx.Client, repo: Path) -> None:
    assert _value("chorus_model_info", model="metered", version="m.1", members="4") == 1.0
    # Both outcomes exist from the first load, so the first refusal is a step from 0 to 1
    # (a series born at 1 never makes `increase()` and the ChorusReloadFailed alert move).
    for outcome in ("success", "failure"):
        labels = {"model": "metered_det", "outcome": outcome}
        assert REGISTRY.get_sample_value("chorus_reloads_total", labels) == 0.0
    headers = {"Authorization": "Bearer metrics-admin"}
    success = _value("chorus_reloads_total", model="metered", outcome="success")
    build_test_bundle(repo, "metered", members=4, seed=3, version="m.2")
    assert client.post("/v1/models/metered/reload", headers=headers).status_code == 200
    assert _value("chorus_reloads_total", model="metered", outcome="success") == success + 1
    assert _value("chorus_model_info", model="metered", version="m.2", members="4") == 1.0
    assert _value("chorus_model_info", model="metered", version="m.1", members="4") == 0.0

    failure = _value("chorus_reloads_total", model="metered", outcome="failure")
    (repo / "metered" / "ensemble.onnx").write_bytes(b"corrupt")
    refused = client.post("/v1/models/metered/reload", headers=headers)
    assert refused.status_code == 422 and refused.json()["error"]["code"] == "bundle_refused"
    assert _value("chorus_reloads_total", model="metered", outcome="failure") == failure + 1
    assert _value("chorus_model_info", model="metered", version="m.2", members="4") == 1.0


def test_metrics_endpoint_exposes_the_contract_names(client: httpx.Client) -> None:
    before = _value(
        "chorus_requests_total", model="", strategy="", endpoint="/healthz", status="200"
    )
    client.get("/healthz")
    client.get("/readyz")
    text = client.get("/metrics").text
    for name in (
        "chorus_requests_total",
        "chorus_request_duration_seconds_bucket",
        "chorus_inference_duration_seconds_bucket",
        "chorus_batch_size_bucket",
        "chorus_action_std_bucket",
        "chorus_sigma_cv_bucket",
        "chorus_model_info",
        "chorus_reloads_total",
    ):
        assert name in text, name
    assert 'le="5e-05"' in text and 'le="1.0"' in text  # duration buckets span 50 µs … 1 s
    # Probes are not metered.
    after = _value(
        "chorus_requests_total", model="", strategy="", endpoint="/healthz", status="200"
    )
    assert after == before == 0.0
