"""KServe's own Python client (``kserve.InferenceRESTClient``) against a real server.

KServe's ``InferRequest.to_rest()`` always adds ``model_name`` to the body (and its binary form
the JSON header plus raw float32). The client itself is not a dev dependency: ``kserve`` 0.21.0
requires ``kubernetes``, ``pandas``, ``grpcio-tools`` and more (about 216 MB installed), and pins
``protobuf<7`` and ``python-dateutil<3`` below what this environment holds. So the bytes its
``to_rest()`` produced (kserve 0.21.0, captured with the request built as each test's docstring
says) are replayed here exactly, with the headers its ``infer()`` adds; where ``kserve`` is
importable, the unmodified client runs too.
"""

from __future__ import annotations

import asyncio
import importlib.util
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

OBS = np.full((1, 28), 0.25, dtype=np.float32)

KSERVE_JSON_BODY = (
    b'{"id":"kserve-json","model_name":"default","inputs":[{"name":"observation","shape":[1,28],'
    b'"datatype":"FP32","data":['
    + b",".join([b"0.25"] * 28)
    + b']}],"parameters":{"strategy":"mean"}}'
)
"""``orjson.dumps(InferRequest(model_name="default", infer_inputs=[observation],
request_id="kserve-json", parameters={"strategy": "mean"}).to_rest()[0])`` where ``observation``
is ``InferInput("observation", [1, 28], "FP32")`` with ``set_data_from_numpy(OBS,
binary_data=False)``."""

KSERVE_BINARY_HEADER = (
    b'{"id":"kserve-binary","model_name":"default","inputs":[{"name":"observation","shape":[1,28],'
    b'"datatype":"FP32","parameters":{"binary_data_size":112}}],'
    b'"outputs":[{"name":"action","parameters":{"binary_data":true}}]}'
)
"""The first 214 bytes (to_rest()'s ``json_length``) of ``InferRequest(model_name="default",
infer_inputs=[observation], request_id="kserve-binary", request_outputs=[RequestedOutput("action",
{"binary_data": True})]).to_rest()``, ``observation`` set with ``binary_data=True``; the raw
float32 of OBS follow."""


@pytest.fixture(scope="module")
def http(server_url: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server_url, timeout=10.0) as client:
        yield client


def _plain_answer(http: httpx.Client, strategy: str) -> dict[str, Any]:
    tensor = {"name": "observation", "shape": [1, 28], "datatype": "FP32", "data": OBS.tolist()}
    body = {"inputs": [tensor], "parameters": {"strategy": strategy}}
    response = http.post("/v2/models/default/infer", json=body)
    assert response.status_code == 200, response.text
    answer: dict[str, Any] = response.json()
    return answer


def test_kserves_json_body_is_answered(http: httpx.Client) -> None:
    response = http.post(
        "/v2/models/default/infer",
        content=KSERVE_JSON_BODY,
        headers={"content-type": "application/json"},
    )
    assert response.status_code == 200, response.text
    answer = response.json()
    assert answer["id"] == "kserve-json"
    expected = _plain_answer(http, "mean")
    assert answer["outputs"] == expected["outputs"]


def test_kserves_binary_body_is_answered(http: httpx.Client) -> None:
    assert len(KSERVE_BINARY_HEADER) == 214
    response = http.post(
        "/v2/models/default/infer",
        content=KSERVE_BINARY_HEADER + OBS.tobytes(),
        headers={
            "inference-header-content-length": "214",
            "content-type": "application/octet-stream",
        },
    )
    assert response.status_code == 200, response.text
    length = int(response.headers["inference-header-content-length"])
    header = httpx.Response(200, content=response.content[:length]).json()
    (output,) = header["outputs"]
    assert output["name"] == "action" and output["parameters"] == {"binary_data_size": 4}
    action = np.frombuffer(response.content[length:], dtype="<f4")
    plain = _plain_answer(http, header["parameters"]["strategy"])
    plain_action = next(o for o in plain["outputs"] if o["name"] == "action")
    np.testing.assert_allclose(action, plain_action["data"], atol=1e-6)


def test_a_body_naming_another_model_is_a_400_naming_it(http: httpx.Client) -> None:
    response = http.post(
        "/v2/models/det/infer",
        content=KSERVE_JSON_BODY,
        headers={"content-type": "application/json"},
    )
    assert response.status_code == 400
    assert response.json() == {
        "error": "model_name is 'default' but this path serves 'det'; send the path's name or "
        "leave model_name out"
    }


@pytest.mark.skipif(
    importlib.util.find_spec("kserve") is None,
    reason="kserve not installed (not a dev dependency: see the module docstring)",
)
@pytest.mark.parametrize("binary", [False, True], ids=["json", "binary"])
def test_kserves_own_rest_client_infers(http: httpx.Client, server_url: str, binary: bool) -> None:
    from kserve import InferenceRESTClient, InferInput, InferRequest, RESTConfig

    observation = InferInput(name="observation", shape=[1, 28], datatype="FP32")
    observation.set_data_from_numpy(OBS, binary_data=binary)
    request = InferRequest(
        model_name="default",
        infer_inputs=[observation],
        request_id="kserve-client",
        parameters={"strategy": "mean"},
    )

    async def infer() -> object:
        client = InferenceRESTClient(RESTConfig(protocol="v2", timeout=10, retries=0))
        try:
            return await client.infer(server_url, request, model_name="default")
        finally:
            await client.close()

    result = asyncio.run(infer())
    outputs = {o.name: o.as_numpy() for o in result.outputs}  # type: ignore[attr-defined]
    expected = _plain_answer(http, "mean")
    for output in expected["outputs"]:
        np.testing.assert_allclose(outputs[output["name"]].ravel(), output["data"], atol=1e-6)
