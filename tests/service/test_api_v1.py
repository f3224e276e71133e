"""The v1 HTTP API through a real uvicorn server: every endpoint, every strategy, values checked
against the numpy forward pass and aggregation."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from bundles.aggregation import aggregate, diversity
from bundles.stacked import numpy_forward, numpy_gating_forward
from service.dataplane import INLINE_BATCH_MAX
from tests.service_fixtures import observation_names, random_gating, random_weights

OBS = np.random.default_rng(7).standard_normal((5, 28)).round(4)
DEFAULT_WEIGHTS = random_weights(members=4, seed=0)


@pytest.fixture(scope="module")
def client(server_url: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server_url, timeout=10.0) as http:
        yield http


def _expected(obs: np.ndarray, strategy: str, params: dict[str, object] | None = None) -> tuple:
    actions, sigma = numpy_forward(DEFAULT_WEIGHTS, obs.astype(np.float32))
    return aggregate(strategy, actions, sigma, params), diversity(actions, sigma), actions, sigma


def test_health_and_readiness(client: httpx.Client) -> None:
    assert client.get("/healthz").json() == {"status": "alive"}
    ready = client.get("/readyz")
    assert ready.status_code == 200
    assert ready.json() == {"ready": True, "models": ["default", "det", "gated"], "problems": []}


def test_act_returns_the_sigma_weighted_action_by_default(client: httpx.Client) -> None:
    response = client.post("/v1/models/default/act", json={"observation": OBS[0].tolist()})
    assert response.status_code == 200
    body = response.json()
    combined, spread, _, _ = _expected(OBS[:1], "sigma_weighted")
    assert body["strategy"] == "sigma_weighted"
    assert body["model"] == {"name": "default", "version": "test.1"}
    np.testing.assert_allclose(body["action"], combined.action[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(body["weights"], combined.weights[0], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(body["diversity"]["action_std"], spread.action_std[0], rtol=1e-4)
    np.testing.assert_allclose(body["diversity"]["sigma_cv"], spread.sigma_cv[0], rtol=1e-4)
    assert body["members"] is None


@pytest.mark.parametrize(
    ("strategy", "params"),
    [
        ("mean", None),
        ("min_sigma", None),
        ("data_center", None),
        ("density", {"radius": 0.5}),
        ("weighted", {"weights": [1, 0, 2, 1]}),
        ("majority_direction", {"dimension": 0}),
    ],
)
def test_every_strategy_over_http(
    client: httpx.Client, strategy: str, params: dict[str, object] | None
) -> None:
    body = {"observation": OBS[1].tolist(), "strategy": strategy, "params": params}
    answer = client.post("/v1/models/default/act", json=body).json()
    combined, _, _, _ = _expected(OBS[1:2], strategy, params)
    assert answer["strategy"] == strategy
    np.testing.assert_allclose(answer["action"], combined.action[0], rtol=1e-5, atol=1e-6)


def test_gating_strategy_uses_the_gating_graph(client: httpx.Client) -> None:
    obs = OBS[2:3]
    answer = client.post(
        "/v1/models/gated/act", json={"observation": obs[0].tolist(), "strategy": "gating"}
    ).json()
    gating = numpy_gating_forward(random_gating(members=4, obs_dim=28, seed=2), obs)
    actions, _ = numpy_forward(random_weights(members=4, action_dim=2, seed=2), obs)
    np.testing.assert_allclose(answer["weights"], gating[0], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(
        answer["action"], np.einsum("n,nd->d", gating[0], actions[0]), atol=1e-5
    )
    assert len(answer["diversity"]["action_std"]) == 2  # one D^a per action dimension


def test_observation_by_name_equals_the_vector(client: httpx.Client) -> None:
    by_name = dict(zip(observation_names(28), OBS[3].tolist(), strict=True))
    named = client.post("/v1/models/default/act", json={"observation": by_name}).json()
    vector = client.post("/v1/models/default/act", json={"observation": OBS[3].tolist()}).json()
    assert named["action"] == vector["action"]


def test_members_are_reported_on_request(client: httpx.Client) -> None:
    body = {"observation": OBS[0].tolist(), "members": True}
    members = client.post("/v1/models/default/act", json=body).json()["members"]
    _, _, actions, sigma = _expected(OBS[:1], "mean")
    assert len(members) == 4
    np.testing.assert_allclose([m["action"] for m in members], actions[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([m["sigma"] for m in members], sigma[0], rtol=1e-5, atol=1e-6)


def test_deterministic_bundle_reports_no_sigma(client: httpx.Client) -> None:
    body = {"observation": OBS[0].tolist(), "members": True}
    answer = client.post("/v1/models/det/act", json=body).json()
    assert answer["strategy"] == "mean"  # the bundle's default
    assert answer["diversity"]["sigma_cv"] is None
    assert all(m["sigma"] is None for m in answer["members"])


def test_batch_gives_one_row_per_observation(client: httpx.Client) -> None:
    rows = [OBS[0].tolist(), dict(zip(observation_names(28), OBS[1].tolist(), strict=True))]
    rows += OBS[2:].tolist()
    response = client.post(
        "/v1/models/default/act/batch",
        json={"observations": rows, "strategy": "data_center", "members": True},
    )
    assert response.status_code == 200
    body = response.json()
    combined, spread, _, _ = _expected(OBS, "data_center")
    np.testing.assert_allclose(body["actions"], combined.action, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(body["weights"], combined.weights, atol=1e-6)
    np.testing.assert_allclose(body["diversity"]["action_std"], spread.action_std, rtol=1e-4)
    np.testing.assert_allclose(body["diversity"]["sigma_cv"], spread.sigma_cv, rtol=1e-4)
    assert len(body["members"]) == 5 and len(body["members"][0]) == 4


def test_a_batch_above_the_inline_limit_runs_on_the_inference_thread(client: httpx.Client) -> None:
    rows = np.random.default_rng(8).standard_normal((INLINE_BATCH_MAX + 36, 28)).round(4)
    body = client.post("/v1/models/default/act/batch", json={"observations": rows.tolist()}).json()
    actions, sigma = numpy_forward(DEFAULT_WEIGHTS, rows.astype(np.float32))
    combined, spread = aggregate("sigma_weighted", actions, sigma), diversity(actions, sigma)
    np.testing.assert_allclose(body["actions"], combined.action, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(body["diversity"]["action_std"], spread.action_std, rtol=1e-4)


def test_list_and_describe_models(client: httpx.Client) -> None:
    listing = client.get("/v1/models").json()["models"]
    assert [m["name"] for m in listing] == ["default", "det", "gated"]
    det = next(m for m in listing if m["name"] == "det")
    assert det["members"] == 3 and "sigma_weighted" not in det["strategies"]
    described = client.get("/v1/models/gated").json()
    assert "gating" in described["strategies"]
    assert described["manifest"]["observation"]["names"] == observation_names(28)
    assert described["manifest"]["files"].keys() == {"ensemble.onnx", "gating.onnx"}


def test_request_id_is_echoed_or_generated(client: httpx.Client) -> None:
    given = client.get("/healthz", headers={"X-Request-ID": "abc-123"})
    assert given.headers["x-request-id"] == "abc-123"
    generated = client.get("/healthz", headers={"X-Request-ID": "bad id\twith spaces"})
    assert generated.headers["x-request-id"] != "bad id\twith spaces"
    assert len(generated.headers["x-request-id"]) == 32
