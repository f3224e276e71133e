"""The Open Inference Protocol (KServe v2) REST subset through a real uvicorn server."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from exporter.bundle import numpy_forward
from service.aggregation import aggregate, diversity
from tests.service_fixtures import random_weights

pytest_plugins = ["tests.service_fixtures"]

OBS = np.random.default_rng(11).standard_normal((3, 28)).round(4)


@pytest.fixture(scope="module")
def client(server_url: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server_url, timeout=10.0) as http:
        yield http


def _infer_body(obs: np.ndarray, **extra: object) -> dict[str, object]:
    tensor = {
        "name": "observation",
        "shape": list(obs.shape),
        "datatype": "FP32",
        "data": obs.ravel().tolist(),
    }
    return {"inputs": [tensor], **extra}


def test_server_health(client: httpx.Client) -> None:
    assert client.get("/v2/health/live").json() == {"live": True}
    ready = client.get("/v2/health/ready")
    assert ready.status_code == 200 and ready.json() == {"ready": True}


def test_model_metadata_follows_the_spec(client: httpx.Client) -> None:
    body = client.get("/v2/models/default").json()
    assert body == {
        "name": "default",
        "versions": ["test.1"],
        "platform": "onnxruntime_onnx",
        "inputs": [{"name": "observation", "datatype": "FP32", "shape": [-1, 28]}],
        "outputs": [
            {"name": "action", "datatype": "FP32", "shape": [-1, 1]},
            {"name": "action_std", "datatype": "FP32", "shape": [-1, 1]},
            {"name": "sigma_cv", "datatype": "FP32", "shape": [-1, 1]},
            {"name": "weights", "datatype": "FP32", "shape": [-1, 4]},
        ],
    }
    det = client.get("/v2/models/det").json()
    assert [o["name"] for o in det["outputs"]] == ["action", "action_std", "weights"]


def test_model_ready(client: httpx.Client) -> None:
    assert client.get("/v2/models/det/ready").json() == {"name": "det", "ready": True}
    missing = client.get("/v2/models/nope/ready")
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "unknown_model"


def test_infer_matches_numpy(client: httpx.Client) -> None:
    body = _infer_body(OBS, id="req-1", parameters={"strategy": "density", "radius": 0.5})
    response = client.post("/v2/models/default/infer", json=body)
    assert response.status_code == 200
    answer = response.json()
    assert answer["model_name"] == "default" and answer["model_version"] == "test.1"
    assert answer["id"] == "req-1" and answer["parameters"] == {"strategy": "density"}
    outputs = {o["name"]: o for o in answer["outputs"]}
    assert list(outputs) == ["action", "action_std", "sigma_cv"]
    actions, sigma = numpy_forward(random_weights(members=4, seed=0), OBS.astype(np.float32))
    combined = aggregate("density", actions, sigma, {"radius": 0.5})
    spread = diversity(actions, sigma)
    for name, expected in [
        ("action", combined.action),
        ("action_std", spread.action_std),
        ("sigma_cv", spread.sigma_cv),
    ]:
        tensor = outputs[name]
        assert tensor["shape"] == [3, 1] and tensor["datatype"] == "FP32"
        np.testing.assert_allclose(
            np.reshape(tensor["data"], tensor["shape"]), expected, rtol=1e-4, atol=1e-6
        )


def test_nested_data_and_requested_outputs(client: httpx.Client) -> None:
    body = _infer_body(OBS[:2], outputs=[{"name": "weights"}, {"name": "action"}])
    body["inputs"][0]["data"] = OBS[:2].tolist()  # type: ignore[index]
    answer = client.post("/v2/models/default/infer", json=body).json()
    assert [o["name"] for o in answer["outputs"]] == ["weights", "action"]
    assert answer["outputs"][0]["shape"] == [2, 4]
    assert "id" not in answer


def test_default_strategy_applies_without_parameters(client: httpx.Client) -> None:
    answer = client.post("/v2/models/det/infer", json=_infer_body(OBS[:1])).json()
    assert answer["parameters"] == {"strategy": "mean"}


@pytest.mark.parametrize(
    ("mutate", "fragment"),
    [
        (lambda b: b["inputs"][0].update(name="x"), "inputs[0].name is 'x'"),
        (lambda b: b["inputs"][0].update(datatype="INT64"), "datatype is 'INT64'"),
        (lambda b: b["inputs"][0].update(shape=[3, 27]), "expected [batch, 28]"),
        (lambda b: b["inputs"][0].update(shape=[2, 28]), "shape [2, 28] needs 56"),
        (lambda b: b["inputs"][0]["data"].__setitem__(4, "x"), "data[4] must be a number"),
        (lambda b: b["inputs"].append(dict(b["inputs"][0])), "one tensor named 'observation'"),
        (lambda b: b.update(outputs=[{"name": "sigma"}]), "output 'sigma' does not exist"),
        (lambda b: b.update(parameters={"strategy": "teleport"}), "strategy 'teleport' is unknown"),
        (lambda b: b.update(extra=1), "unknown field 'extra'"),
    ],
)
def test_bad_infer_requests_are_4xx(client: httpx.Client, mutate: object, fragment: str) -> None:
    body = _infer_body(OBS)
    mutate(body)  # type: ignore[operator]
    response = client.post("/v2/models/default/infer", json=body)
    assert 400 <= response.status_code < 500
    assert fragment in response.json()["error"]["message"]
