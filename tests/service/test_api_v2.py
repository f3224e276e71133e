"""The Open Inference Protocol (KServe v2) REST subset through a real uvicorn server."""

from __future__ import annotations

import json
from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from bundles.aggregation import aggregate, diversity
from bundles.stacked import numpy_forward
from tests.service_fixtures import random_weights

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
    assert missing.status_code == 404 and missing.headers["chorus-error-code"] == "unknown_model"
    assert missing.json() == {"error": "no model named 'nope'; loaded models: default, det, gated"}


def test_infer_matches_numpy(client: httpx.Client) -> None:
    body = _infer_body(OBS, id="req-1", parameters={"strategy": "density", "radius": 0.5})
    response = client.post("/v2/models/default/infer", json=body)
    assert response.status_code == 200
    answer = response.json()
    assert answer["model_name"] == "default" and answer["model_version"] == "test.1"
    assert answer["id"] == "req-1" and answer["parameters"] == {"strategy": "density"}
    outputs = {o["name"]: o for o in answer["outputs"]}
    # No `outputs` in the request: every output the model has (the specification's rule).
    assert list(outputs) == ["action", "action_std", "sigma_cv", "weights"]
    actions, sigma = numpy_forward(random_weights(members=4, seed=0), OBS.astype(np.float32))
    combined = aggregate("density", actions, sigma, {"radius": 0.5})
    spread = diversity(actions, sigma)
    for name, expected in [
        ("action", combined.action),
        ("action_std", spread.action_std),
        ("sigma_cv", spread.sigma_cv),
        ("weights", combined.weights),
    ]:
        tensor = outputs[name]
        assert tensor["shape"] == list(expected.shape) and tensor["datatype"] == "FP32"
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


def test_a_body_may_name_the_model_the_path_addresses(client: httpx.Client) -> None:
    """What KServe's and other OIP clients send: the path's model (and version) in the body."""
    named = _infer_body(OBS, model_name="default", model_version="test.1")
    plain = _infer_body(OBS)
    for path in ("/v2/models/default/infer", "/v2/models/default/versions/test.1/infer"):
        response = client.post(path, json=named)
        assert response.status_code == 200, response.text
        assert response.json() == client.post(path, json=plain).json()
    stateless = {"sequence_id": 0, "sequence_start": False, "sequence_end": False}
    response = client.post("/v2/models/default/infer", json=_infer_body(OBS, parameters=stateless))
    assert response.status_code == 200, response.text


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
        # Ragged rows that add up to 3 x 28 values: never reshaped into the wrong columns.
        (
            lambda b: b["inputs"][0].update(data=[[0.0] * 27, [0.0] * 29, [0.0] * 28]),
            "data[0] has 27 values; shape [3, 28] needs 28 in each of its 3 rows",
        ),
        # Python's float() reads "1_0" as 10; a weight is a decimal number.
        (
            lambda b: b.update(parameters={"strategy": "weighted", "weights": "1_0,0,0,1"}),
            "parameters.weights is '1_0,0,0,1'",
        ),
        (
            lambda b: b.update(parameters={"strategy": "weighted", "weights": "inf,0,0,1"}),
            "parameters.weights is 'inf,0,0,1'",
        ),
        (
            lambda b: b.update(parameters={"sequence_id": 0, "sequence_start": True}),
            "parameters.sequence_start is True; Chorus models are stateless",
        ),
        (
            lambda b: b.update(parameters={"sequence_end": "yes"}),
            "parameters.sequence_end is 'yes'",
        ),
        (
            lambda b: b.update(model_name="det"),
            "model_name is 'det' but this path serves 'default'",
        ),
        (
            lambda b: b.update(model_version="test.2"),
            "model_version is 'test.2' but this path serves 'test.1'",
        ),
        (lambda b: b.update(model_name=None), "model_name must be a string"),
    ],
)
def test_bad_infer_requests_are_4xx(client: httpx.Client, mutate: object, fragment: str) -> None:
    body = _infer_body(OBS)
    mutate(body)  # type: ignore[operator]
    response = client.post("/v2/models/default/infer", json=body)
    assert response.status_code == 400, response.text
    assert fragment in response.json()["error"]


# --- binary tensor data extension -------------------------------------------------------------

HEADER_LENGTH = "Inference-Header-Content-Length"


def _binary_request(
    obs: np.ndarray, datatype: str = "FP32", **extra: object
) -> tuple[bytes, dict[str, str]]:
    """A binary-extension body: JSON header, then ``obs`` little-endian in ``datatype``."""
    data = np.ascontiguousarray(obs, dtype="<f4" if datatype == "FP32" else "<f8").tobytes()
    tensor = {
        "name": "observation",
        "shape": list(obs.shape),
        "datatype": datatype,
        "parameters": {"binary_data_size": len(data)},
    }
    header = json.dumps({"inputs": [tensor], **extra}).encode()
    headers = {"Content-Type": "application/octet-stream", HEADER_LENGTH: str(len(header))}
    return header + data, headers


def _binary_outputs(response: httpx.Response) -> tuple[dict[str, object], dict[str, np.ndarray]]:
    """Split a binary-extension answer into its JSON header and the decoded binary outputs."""
    length = int(response.headers[HEADER_LENGTH])
    header = json.loads(response.content[:length])
    blobs, offset = {}, length
    for output in header["outputs"]:
        size = (output.get("parameters") or {}).get("binary_data_size")
        if size is not None:
            chunk = response.content[offset : offset + size]
            blobs[output["name"]] = np.frombuffer(chunk, "<f4").reshape(output["shape"])
            offset += size
    assert offset == len(response.content)
    return header, blobs


def test_binary_input_and_outputs_round_trip(client: httpx.Client) -> None:
    body, headers = _binary_request(OBS, parameters={"binary_data_output": True}, id="bin-1")
    response = client.post("/v2/models/default/infer", content=body, headers=headers)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/octet-stream"
    header, blobs = _binary_outputs(response)
    assert header["id"] == "bin-1" and header["model_name"] == "default"
    names = ["action", "action_std", "sigma_cv", "weights"]
    assert [o["name"] for o in header["outputs"]] == names
    assert all("data" not in o for o in header["outputs"])
    # Exact float32 values, no JSON rounding: the in-process computation cast to float32.
    actions, sigma = numpy_forward(random_weights(members=4, seed=0), OBS.astype(np.float32))
    combined = aggregate("sigma_weighted", actions, sigma)
    expected = {
        "action": combined.action,
        "weights": combined.weights,
        "action_std": diversity(actions, sigma).action_std,
        "sigma_cv": diversity(actions, sigma).sigma_cv,
    }
    for name, values in expected.items():
        np.testing.assert_allclose(blobs[name], values, rtol=1e-4, atol=1e-6)
    # The same request as JSON answers the same numbers, rounded to 7 decimals.
    as_json = client.post("/v2/models/default/infer", json=_infer_body(OBS)).json()
    for output in as_json["outputs"]:
        np.testing.assert_allclose(
            np.reshape(output["data"], output["shape"]), blobs[output["name"]], atol=1e-7
        )


def test_binary_input_with_json_outputs_equals_the_json_request(client: httpx.Client) -> None:
    body, headers = _binary_request(OBS.astype(np.float32))
    binary = client.post("/v2/models/default/infer", content=body, headers=headers)
    assert binary.headers["content-type"] == "application/json"
    as_json = client.post("/v2/models/default/infer", json=_infer_body(OBS.astype(np.float32)))
    assert binary.json() == as_json.json()


def test_binary_fp64_input_and_one_binary_output(client: httpx.Client) -> None:
    body, headers = _binary_request(
        OBS[:2],
        datatype="FP64",
        outputs=[{"name": "weights", "parameters": {"binary_data": True}}, {"name": "action"}],
    )
    response = client.post("/v2/models/default/infer", content=body, headers=headers)
    assert response.status_code == 200, response.text
    header, blobs = _binary_outputs(response)
    weights_meta, action_meta = header["outputs"]
    assert weights_meta["parameters"] == {"binary_data_size": 2 * 4 * 4}
    assert "data" in action_meta and list(blobs) == ["weights"]
    np.testing.assert_allclose(blobs["weights"].sum(axis=1), 1.0, rtol=1e-6)


def _broken_binary(kind: str) -> tuple[bytes, dict[str, str]]:
    body, headers = _binary_request(OBS)
    header_length = int(headers[HEADER_LENGTH])
    if kind == "short":
        return body[:-4], headers
    if kind == "no_header":  # binary_data_size declared, but the body is only JSON
        return body[:header_length], {"Content-Type": "application/json"}
    if kind == "header_too_long":
        return body, {**headers, HEADER_LENGTH: str(len(body) + 1)}
    if kind == "bad_size":
        tensor = json.loads(body[:header_length])
        tensor["inputs"][0]["parameters"]["binary_data_size"] = "many"
        header = json.dumps(tensor).encode()
        return header + body[header_length:], {**headers, HEADER_LENGTH: str(len(header))}
    if kind == "data_too":
        tensor = json.loads(body[:header_length])
        tensor["inputs"][0]["data"] = OBS.ravel().tolist()
        header = json.dumps(tensor).encode()
        return header + body[header_length:], {**headers, HEADER_LENGTH: str(len(header))}
    if kind == "stray_bytes":
        header = json.dumps(_infer_body(OBS)).encode()
        return header + b"\x00" * 8, {**headers, HEADER_LENGTH: str(len(header))}
    if kind == "nan":
        values = OBS.astype("<f4")
        values[1, 2] = np.nan
        return _binary_request(values)
    raise AssertionError(kind)


@pytest.mark.parametrize(
    ("kind", "fragment"),
    [
        ("short", "binary_data_size is 336 but 332 bytes follow"),
        ("no_header", "needs the Inference-Header-Content-Length header"),
        ("header_too_long", "Inference-Header-Content-Length is"),
        ("bad_size", "binary_data_size must be a byte count"),
        ("data_too", "has both data and parameters.binary_data_size"),
        ("stray_bytes", "8 bytes after the JSON header"),
        ("nan", "binary data[30] = nan is not finite"),
    ],
)
def test_bad_binary_requests_are_4xx(client: httpx.Client, kind: str, fragment: str) -> None:
    body, headers = _broken_binary(kind)
    response = client.post("/v2/models/default/infer", content=body, headers=headers)
    assert response.status_code == 400, response.text
    assert response.headers["chorus-error-code"] == "invalid_request"
    assert fragment in response.json()["error"]


# Issue #17, item 7: `str.isdigit` passes '²' and any number of digits, then `int()` raised: a 500.
@pytest.mark.parametrize(
    "value", [b"\xb2", b"9" * 4_301, b"1" * 19, b"12a", b"-5", b"0x10"], ids=repr
)
def test_a_malformed_header_length_is_400_naming_the_header(
    client: httpx.Client, value: bytes
) -> None:
    body, headers = _binary_request(OBS)
    response = client.post(
        "/v2/models/default/infer", content=body, headers={**headers, HEADER_LENGTH: value}
    )
    assert response.status_code == 400, response.text
    message = response.json()["error"]
    assert response.headers["chorus-error-code"] == "invalid_request"
    assert message.startswith(f"{HEADER_LENGTH} is ")
    assert "decimal digits" in message
    assert len(message) < 200  # 4 301 nines are not quoted back whole
