"""/metrics values change as requests are served (names of design §5.5)."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from prometheus_client import REGISTRY, CollectorRegistry, Counter, Histogram

from service.metrics import MetricBuffer, observe_many
from service.settings import Settings
from tests.service_fixtures import build_test_bundle, running_server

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


def _value(client: httpx.Client, name: str, **labels: str) -> float:
    """A metric as the next scrape sees it: the scrape applies the server's buffered request
    metrics (`service.metrics.MetricBuffer`), then the in-process registry is read."""
    assert client.get("/metrics").status_code == 200
    return REGISTRY.get_sample_value(name, labels) or 0.0


def test_requests_are_counted_by_model_strategy_endpoint_status(client: httpx.Client) -> None:
    ok = {"model": "metered", "strategy": "mean", "endpoint": ACT, "code": "200"}
    bad = {"model": "metered", "strategy": "", "endpoint": ACT, "code": "422"}
    before_ok, before_bad = (
        _value(client, "chorus_requests_total", **ok),
        _value(client, "chorus_requests_total", **bad),
    )
    duration_before = _value(client, "chorus_request_duration_seconds_count", endpoint=ACT)
    for _ in range(3):
        client.post("/v1/models/metered/act", json={"observation": [0.1] * 28, "strategy": "mean"})
    client.post("/v1/models/metered/act", json={"observation": [0.1] * 27})
    assert _value(client, "chorus_requests_total", **ok) == before_ok + 3
    assert _value(client, "chorus_requests_total", **bad) == before_bad + 1
    assert (
        _value(client, "chorus_request_duration_seconds_count", endpoint=ACT) == duration_before + 4
    )


def test_inference_batch_and_diversity_histograms(client: httpx.Client) -> None:
    inference = _value(client, "chorus_inference_duration_seconds_count", model="metered")
    batch_sum = _value(client, "chorus_batch_size_sum", endpoint=BATCH)
    std_count = _value(client, "chorus_action_std_count", model="metered")
    cv_count = _value(client, "chorus_sigma_cv_count", model="metered")
    std_sum = _value(client, "chorus_action_std_sum", model="metered")
    response = client.post("/v1/models/metered/act/batch", json={"observations": [[0.2] * 28] * 5})
    assert response.status_code == 200
    assert (
        _value(client, "chorus_inference_duration_seconds_count", model="metered") == inference + 1
    )
    assert _value(client, "chorus_batch_size_sum", endpoint=BATCH) == batch_sum + 5
    assert _value(client, "chorus_action_std_count", model="metered") == std_count + 1
    assert _value(client, "chorus_sigma_cv_count", model="metered") == cv_count + 1
    added = _value(client, "chorus_action_std_sum", model="metered") - std_sum
    assert added == pytest.approx(response.json()["diversity"]["action_std"][0][0], rel=1e-6)


def test_deterministic_bundles_report_no_sigma_cv(client: httpx.Client) -> None:
    before = _value(client, "chorus_action_std_count", model="metered_det")
    client.post("/v1/models/metered_det/act", json={"observation": [0.0] * 28})
    assert _value(client, "chorus_action_std_count", model="metered_det") == before + 1
    assert _value(client, "chorus_sigma_cv_count", model="metered_det") == 0.0


def test_model_info_and_reload_outcomes(client: httpx.Client, repo: Path) -> None:
    assert _value(client, "chorus_model_info", model="metered", version="m.1", members="4") == 1.0
    # Both outcomes exist from the first load, so the first refusal is a step from 0 to 1
    # (a series born at 1 never makes `increase()` and the ChorusReloadFailed alert move).
    for outcome in ("success", "failure"):
        labels = {"model": "metered_det", "outcome": outcome}
        assert REGISTRY.get_sample_value("chorus_reloads_total", labels) == 0.0
    headers = {"Authorization": "Bearer metrics-admin"}
    success = _value(client, "chorus_reloads_total", model="metered", outcome="success")
    build_test_bundle(repo, "metered", members=4, seed=3, version="m.2")
    assert client.post("/v1/models/metered/reload", headers=headers).status_code == 200
    assert _value(client, "chorus_reloads_total", model="metered", outcome="success") == success + 1
    assert _value(client, "chorus_model_info", model="metered", version="m.2", members="4") == 1.0
    assert _value(client, "chorus_model_info", model="metered", version="m.1", members="4") == 0.0

    failure = _value(client, "chorus_reloads_total", model="metered", outcome="failure")
    (repo / "metered" / "ensemble.onnx").write_bytes(b"corrupt")
    refused = client.post("/v1/models/metered/reload", headers=headers)
    assert refused.status_code == 422 and refused.json()["error"]["code"] == "bundle_refused"
    assert _value(client, "chorus_reloads_total", model="metered", outcome="failure") == failure + 1
    assert _value(client, "chorus_model_info", model="metered", version="m.2", members="4") == 1.0


def test_metrics_endpoint_exposes_the_contract_names(client: httpx.Client) -> None:
    before = _value(
        client, "chorus_requests_total", model="", strategy="", endpoint="/healthz", code="200"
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
        client, "chorus_requests_total", model="", strategy="", endpoint="/healthz", code="200"
    )
    assert after == before == 0.0


# --- the request metrics' buffer ------------------------------------------------------------------

BOUNDS = (50e-6, 1e-3, 0.5, 1.0)


def _histograms() -> tuple[Histogram, Histogram, CollectorRegistry, CollectorRegistry]:
    one, many = CollectorRegistry(), CollectorRegistry()
    sequential = Histogram("h_seconds", "h", ["k"], buckets=BOUNDS, registry=one).labels("a")
    bulk = Histogram("h_seconds", "h", ["k"], buckets=BOUNDS, registry=many).labels("a")
    return sequential, bulk, one, many


def _samples(registry: CollectorRegistry) -> dict[tuple[str, str], float]:
    return {
        (sample.name, sample.labels.get("le", "")): sample.value
        for family in registry.collect()
        for sample in family.samples
        if not sample.name.endswith("_created")
    }


values_on_edges = st.lists(
    st.one_of(
        st.sampled_from([*BOUNDS, 0.0, -1.0, 2.0, math.inf, math.nextafter(1e-3, 1.0)]),
        st.floats(min_value=-2.0, max_value=3.0, allow_nan=False),
    ),
    max_size=60,
)


@given(values_on_edges)
@settings(max_examples=60, deadline=None)
def test_observe_many_counts_as_one_observe_per_value(values: list[float]) -> None:
    sequential, bulk, one, many = _histograms()
    for value in values:
        sequential.observe(value)
    observe_many(bulk, values)
    expected, got = _samples(one), _samples(many)
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        if key[0].endswith("_sum"):
            assert got[key] == pytest.approx(value, rel=1e-12, abs=1e-12)
        else:  # the bucket counts and the count are exact
            assert got[key] == value, key


def test_observe_many_counts_nan_as_observe_does() -> None:
    sequential, bulk, one, many = _histograms()
    for value in (0.2, math.nan, 2.0):
        sequential.observe(value)
    observe_many(bulk, [0.2, math.nan, 2.0])
    expected, got = _samples(one), _samples(many)
    assert {k: v for k, v in got.items() if not k[0].endswith("_sum")} == {
        k: v for k, v in expected.items() if not k[0].endswith("_sum")
    }
    assert math.isnan(got[("h_seconds_sum", "")]) and math.isnan(expected[("h_seconds_sum", "")])


def test_buffered_updates_wait_for_the_flush_then_count_exactly() -> None:
    registry = CollectorRegistry()
    counter = Counter("c", "c", registry=registry)
    _, histogram, _, many = _histograms()

    async def scenario() -> tuple[float, float, float, float]:
        buffer = MetricBuffer(interval_s=0.05)
        for value in (1e-4, 2e-4, 0.7):
            buffer.inc(counter)
            buffer.observe(histogram, value)
        pending = (
            registry.get_sample_value("c_total") or 0.0,
            many.get_sample_value("h_seconds_count", {"k": "a"}) or 0.0,
        )
        await asyncio.sleep(0.2)  # the loop's timer flushes
        return (
            *pending,
            registry.get_sample_value("c_total") or 0.0,
            many.get_sample_value("h_seconds_count", {"k": "a"}) or 0.0,
        )

    assert asyncio.run(scenario()) == (0.0, 0.0, 3.0, 3.0)
    assert many.get_sample_value("h_seconds_bucket", {"k": "a", "le": "0.001"}) == 2.0


def test_an_explicit_flush_and_interval_zero_apply_at_once() -> None:
    registry = CollectorRegistry()
    counter = Counter("c", "c", registry=registry)

    async def scenario() -> list[float]:
        seen = []
        buffered, direct = MetricBuffer(interval_s=10.0), MetricBuffer(interval_s=0.0)
        buffered.inc(counter)
        seen.append(registry.get_sample_value("c_total") or 0.0)
        buffered.flush()  # what a scrape and the app's shutdown do
        seen.append(registry.get_sample_value("c_total") or 0.0)
        direct.inc(counter)  # multiprocess mode: every worker's scrape must see it at once
        seen.append(registry.get_sample_value("c_total") or 0.0)
        return seen

    assert asyncio.run(scenario()) == [0.0, 1.0, 2.0]


def test_multiprocess_mode_applies_every_update_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PROMETHEUS_MULTIPROC_DIR", "/nonexistent-only-read-by-the-buffer")
    assert MetricBuffer().interval_s == 0.0
    monkeypatch.delenv("PROMETHEUS_MULTIPROC_DIR")
    assert MetricBuffer().interval_s > 0.0
