"""Open Inference Protocol conformance of ``/v2``, through a real uvicorn server on 127.0.0.1.

Two checks. Every route and body of the specification's REST API (its OpenAPI file, vendored
unmodified in ``tests/data/open_inference_protocol/`` with its licence and provenance) is requested
and what comes back is validated against the file's schemas, plus the rules its prose
(``inference_rest.md``) adds, quoted where they are used. And an unmodified standard client,
Triton's ``tritonclient.http``, drives the same routes: metadata, readiness, JSON and binary
inference, and an error it must report readably.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import httpx
import jsonschema
import numpy as np
import pytest
import tritonclient.http as triton
import yaml
from tritonclient.utils import InferenceServerException

from bundles.aggregation import aggregate, diversity
from bundles.stacked import numpy_forward
from clients import ChorusClient
from clients.errors import BadRequestError
from service.version import version
from tests import REPO_ROOT
from tests.service_fixtures import random_weights

SPEC_FILE = REPO_ROOT / "tests" / "data" / "open_inference_protocol" / "open_inference_rest.yaml"
SPEC: dict[str, Any] = yaml.safe_load(SPEC_FILE.read_text())
MODEL, VERSION = "default", "test.1"
"""The model of the ``model_repo`` fixture used throughout (4 stochastic members, seed 0)."""
OBS = np.random.default_rng(7).standard_normal((3, 28)).astype(np.float32)
HEADER_LENGTH = "Inference-Header-Content-Length"

# inference_rest.md, "Parameters": `$parameter = $string : $string | $number | $boolean`. The
# OpenAPI file only says `type: object`.
PARAMETER_VALUES = {
    "type": "object",
    "additionalProperties": {"type": ["string", "number", "boolean"]},
}
# inference_rest.md, "Server Live", "Model Ready": the bodies the OpenAPI file leaves undescribed.
LIVE_SERVER_RESPONSE = {
    "type": "object",
    "properties": {"live": {"type": "boolean"}},
    "required": ["live"],
}
READY_MODEL_RESPONSE = {
    "type": "object",
    "properties": {"name": {"type": "string"}, "ready": {"type": "boolean"}},
    "required": ["name", "ready"],
}


def _validator(schema: dict[str, Any]) -> jsonschema.Draft4Validator:
    """A validator for ``schema``, whose ``$ref`` s resolve in the OpenAPI file's components.

    OpenAPI 3.0 schema objects are a subset of JSON Schema draft 4 (with ``nullable`` etc., which
    the file does not use).
    """
    return jsonschema.Draft4Validator({**schema, "components": SPEC["components"]})


def _component(name: str) -> jsonschema.Draft4Validator:
    return _validator({"$ref": f"#/components/schemas/{name}"})


def _binary_extension(name: str) -> jsonschema.Draft4Validator:
    """A component as the binary tensor data extension changes it: a tensor sent as raw bytes
    after the JSON header has ``parameters.binary_data_size`` in place of ``data``."""
    schema = dict(SPEC["components"]["schemas"][name])
    schema["required"] = [field for field in schema["required"] if field != "data"]
    return _validator(schema)


def _response_schema(path: str, method: str, status: str) -> dict[str, Any] | None:
    answer = SPEC["paths"][path][method]["responses"].get(status, {})
    content = answer.get("content", {}).get("application/json")
    return content["schema"] if content else None


def _concrete(spec_path: str, *, versioned: bool) -> str:
    """A spec path with our model's name and version, or without the optional version part.

    inference_rest.md: "The versions portion of the `Path` URLs (in `[]`) is shown as
    **optional**"; its table writes server metadata as ``GET v2``, the OpenAPI file as ``/v2/``.
    """
    path = spec_path.replace("${MODEL_NAME}", MODEL)
    if versioned:
        return path.replace("${MODEL_VERSION}", VERSION)
    return path.replace("/versions/${MODEL_VERSION}", "").removesuffix("/") or "/"


HTTP_METHODS = frozenset({"get", "put", "post", "delete", "options", "head", "patch", "trace"})
SPEC_ROUTES = [
    (path, method)
    for path, item in SPEC["paths"].items()
    for method in item
    if method in HTTP_METHODS  # a path item also holds its `parameters`
]
GET_ROUTES = [
    pytest.param(path, versioned, id=_concrete(path, versioned=versioned))
    for path, method in SPEC_ROUTES
    if method == "get"
    for versioned in (True, False)
    if versioned or "${MODEL_VERSION}" in path or path == "/v2/"
]


@pytest.fixture(scope="module")
def http(server_url: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server_url, timeout=10.0) as client:
        yield client


@pytest.fixture(scope="module")
def standard_client(server_url: str) -> Iterator[triton.InferenceServerClient]:
    client = triton.InferenceServerClient(url=server_url.removeprefix("http://"))
    yield client
    client.close()


def _infer_body(obs: np.ndarray, **extra: Any) -> dict[str, Any]:
    tensor = {"name": "observation", "shape": list(obs.shape), "datatype": "FP32"}
    return {"inputs": [{**tensor, "data": obs.ravel().tolist()}], **extra}


def _expected(strategy: str = "sigma_weighted", **params: Any) -> dict[str, np.ndarray]:
    """Every output, computed in-process from the bundle's weights."""
    actions, sigma = numpy_forward(random_weights(members=4, seed=0), OBS)
    combined = aggregate(strategy, actions, sigma, params)
    spread = diversity(actions, sigma)
    assert spread.sigma_cv is not None and combined.weights is not None
    return {
        "action": combined.action,
        "action_std": spread.action_std,
        "sigma_cv": spread.sigma_cv,
        "weights": combined.weights,
    }


# --- the routes of the OpenAPI file --------------------------------------------------------------


def test_the_vendored_file_has_the_routes_we_claim(http: httpx.Client) -> None:
    assert sorted(SPEC_ROUTES) == [
        ("/v2/", "get"),
        ("/v2/health/live", "get"),
        ("/v2/health/ready", "get"),
        ("/v2/models/${MODEL_NAME}/versions/${MODEL_VERSION}", "get"),
        ("/v2/models/${MODEL_NAME}/versions/${MODEL_VERSION}/infer", "post"),
        ("/v2/models/${MODEL_NAME}/versions/${MODEL_VERSION}/ready", "get"),
    ]
    # Each, versioned and not, is in our own OpenAPI document with the same method.
    ours = http.get("/openapi.json").json()["paths"]
    for path, method in SPEC_ROUTES:
        for versioned in (True, False):
            template = path.replace("${MODEL_NAME}", "{name}").replace(
                "${MODEL_VERSION}", "{version}"
            )
            if not versioned:
                template = template.replace("/versions/{version}", "")
            template = template.removesuffix("/")
            assert method in ours[template], (template, method)


@pytest.mark.parametrize(("spec_path", "versioned"), GET_ROUTES)
def test_every_get_route_answers_what_the_file_says(
    http: httpx.Client, spec_path: str, versioned: bool
) -> None:
    path = _concrete(spec_path, versioned=versioned)
    response = http.get(path)
    assert response.status_code == 200, (path, response.text)
    body = response.json()
    schema = _response_schema(spec_path, "get", "200")
    if schema is not None:
        _validator(schema).validate(body)
    elif spec_path == "/v2/health/live":
        _validator(LIVE_SERVER_RESPONSE).validate(body)
    elif spec_path.endswith("/ready") and "MODEL_NAME" in spec_path:
        _validator(READY_MODEL_RESPONSE).validate(body)
        assert body == {"name": MODEL, "ready": True}
    else:
        # /v2/health/ready: the prose's `$ready_server_response` says `"live"`, a typo KServe
        # and MLServer answer as `"ready"`; standard clients read the status alone.
        assert spec_path == "/v2/health/ready" and body == {"ready": True}


def test_server_metadata(http: httpx.Client) -> None:
    assert http.get("/v2").json() == {
        "name": "chorus",
        "version": version(),
        "extensions": ["binary_tensor_data"],
    }
    assert http.get("/v2/").json() == http.get("/v2").json()


def test_model_metadata_lists_every_output_and_the_version_it_serves(http: httpx.Client) -> None:
    metadata = http.get(f"/v2/models/{MODEL}").json()
    assert metadata == http.get(f"/v2/models/{MODEL}/versions/{VERSION}").json()
    assert metadata["versions"] == [VERSION]
    assert [(t["name"], t["shape"]) for t in metadata["outputs"]] == [
        ("action", [-1, 1]),
        ("action_std", [-1, 1]),
        ("sigma_cv", [-1, 1]),
        ("weights", [-1, 4]),
    ]


INFER_PATH = "/v2/models/${MODEL_NAME}/versions/${MODEL_VERSION}/infer"


@pytest.mark.parametrize("versioned", [True, False], ids=["versioned", "unversioned"])
def test_infer_answers_what_the_file_says(http: httpx.Client, versioned: bool) -> None:
    body = _infer_body(OBS, id="42", parameters={"strategy": "mean"})
    _component("inference_request").validate(body)  # the request is the file's, too
    response = http.post(_concrete(INFER_PATH, versioned=versioned), json=body)
    assert response.status_code == 200, response.text
    answer = response.json()
    schema = _response_schema(INFER_PATH, "post", "200")
    assert schema is not None
    _validator(schema).validate(answer)
    _validator(PARAMETER_VALUES).validate(answer["parameters"])
    assert answer["id"] == "42" and answer["model_name"] == MODEL
    assert answer["model_version"] == VERSION
    # inference_rest.md: "if not specified all outputs produced by the model will be returned".
    metadata = http.get(f"/v2/models/{MODEL}").json()
    assert [o["name"] for o in answer["outputs"]] == [t["name"] for t in metadata["outputs"]]
    for output, expected in zip(answer["outputs"], _expected("mean").values(), strict=True):
        assert output["shape"] == list(expected.shape)
        np.testing.assert_allclose(np.reshape(output["data"], output["shape"]), expected, atol=2e-6)


def test_a_binary_answer_follows_the_extension(http: httpx.Client) -> None:
    blob = OBS.astype("<f4").tobytes()
    tensor = {"name": "observation", "shape": [3, 28], "datatype": "FP32"}
    header = {
        "inputs": [{**tensor, "parameters": {"binary_data_size": len(blob)}}],
        "parameters": {"binary_data_output": True},
    }
    _binary_extension("request_input").validate(header["inputs"][0])
    encoded = json.dumps(header).encode()
    response = http.post(
        f"/v2/models/{MODEL}/infer",
        content=encoded + blob,
        headers={HEADER_LENGTH: str(len(encoded)), "Content-Type": "application/octet-stream"},
    )
    assert response.status_code == 200, response.text
    length = int(response.headers[HEADER_LENGTH])
    answer = json.loads(response.content[:length])
    _component("inference_response").validate({**answer, "outputs": []})
    offset = length
    for output, expected in zip(answer["outputs"], _expected().values(), strict=True):
        _binary_extension("response_output").validate(output)
        size = output["parameters"]["binary_data_size"]
        values = np.frombuffer(response.content[offset : offset + size], "<f4")
        np.testing.assert_allclose(values.reshape(output["shape"]), expected, rtol=1e-6, atol=1e-7)
        offset += size
    assert offset == len(response.content)


# --- errors ------------------------------------------------------------------------------------


def _assert_spec_error(
    response: httpx.Response, status: int, component: str, fragment: str
) -> None:
    assert response.status_code == status, response.text
    body = response.json()
    _component(component).validate(body)
    assert set(body) == {"error"} and fragment in body["error"], body


@pytest.mark.parametrize("versioned", [True, False], ids=["versioned", "unversioned"])
def test_a_bad_infer_request_is_a_400_in_the_files_error_shape(
    http: httpx.Client, versioned: bool
) -> None:
    body = _infer_body(OBS)
    body["inputs"][0]["shape"] = [3, 27]
    response = http.post(_concrete(INFER_PATH, versioned=versioned), json=body)
    schema = _response_schema(INFER_PATH, "post", "400")
    assert schema == {"$ref": "#/components/schemas/inference_error_response"}
    _assert_spec_error(response, 400, "inference_error_response", "expected [batch, 28]")
    assert response.headers["chorus-error-code"] == "invalid_request"


@pytest.mark.parametrize(
    ("path", "fragment"),
    [
        ("/v2/models/nope", "no model named 'nope'"),
        (
            f"/v2/models/{MODEL}/versions/9",
            f"model 'default' has no version '9'; it serves '{VERSION}'",
        ),
        (f"/v2/models/{MODEL}/versions/9/ready", "has no version '9'"),
        ("/v2/models/nope/ready", "no model named 'nope'"),
        ("/v2/nothing/here", "no route GET /v2/nothing/here"),
    ],
)
def test_metadata_errors_are_the_files_error_shape(
    http: httpx.Client, path: str, fragment: str
) -> None:
    _assert_spec_error(http.get(path), 404, "metadata_model_error_response", fragment)


def test_infer_on_a_version_it_does_not_serve_is_a_404(http: httpx.Client) -> None:
    response = http.post(f"/v2/models/{MODEL}/versions/9/infer", json=_infer_body(OBS))
    _assert_spec_error(response, 404, "inference_error_response", "has no version '9'")


# --- parameters --------------------------------------------------------------------------------


def test_parameters_standard_clients_send_for_themselves_are_accepted(http: httpx.Client) -> None:
    parameters = {
        "strategy": "mean",
        "priority": 1,
        "timeout": 1_000_000,
        "content_type": "np",
        "headers": "",
        "binary_data_output": False,
        "sequence_id": 0,
    }
    response = http.post(f"/v2/models/{MODEL}/infer", json=_infer_body(OBS, parameters=parameters))
    assert response.status_code == 200, response.text
    stateful = {"strategy": "mean", "sequence_id": 5, "sequence_start": True}
    response = http.post(f"/v2/models/{MODEL}/infer", json=_infer_body(OBS, parameters=stateful))
    _assert_spec_error(response, 400, "inference_error_response", "sequences are not supported")


@pytest.mark.parametrize(
    "weights", ["1, 0, 0, 3", "[1, 0, 0, 3]", " [1.0,0,0,3e0] ", [1, 0, 0, 3]], ids=repr
)
def test_weights_are_a_string_of_numbers(http: httpx.Client, weights: Any) -> None:
    parameters = {"strategy": "weighted", "weights": weights}
    if isinstance(weights, str):
        _validator(PARAMETER_VALUES).validate(parameters)
    body = _infer_body(OBS, parameters=parameters, outputs=[{"name": "action"}])
    answer = http.post(f"/v2/models/{MODEL}/infer", json=body).json()
    expected = _expected("weighted", weights=[1, 0, 0, 3])["action"]
    np.testing.assert_allclose(
        np.reshape(answer["outputs"][0]["data"], (3, 1)), expected, atol=2e-6
    )


@pytest.mark.parametrize(
    ("weights", "fragment"),
    [
        ("1;2;3;4", "parameters.weights is '1;2;3;4'; expected numbers separated by commas"),
        ("[1, 2, 'x', 4]", "parameters.weights is \"[1, 2, 'x', 4]\"; expected numbers"),
        ("{}", "parameters.weights is '{}'"),
        ("", "parameters.weights is ''"),
        ("[" * 5_000, "parameters.weights is '[[[["),
        ("1e999,1,1,1", "weights must be finite"),  # the strategy's own range check
        ("1,2", "weights has 2 entries; this bundle has 4 members"),
    ],
)
def test_weights_that_are_not_numbers_are_a_400_naming_them(
    http: httpx.Client, weights: str, fragment: str
) -> None:
    body = _infer_body(OBS, parameters={"strategy": "weighted", "weights": weights})
    response = http.post(f"/v2/models/{MODEL}/infer", json=body)
    _assert_spec_error(response, 400, "inference_error_response", fragment)


# --- a standard client -------------------------------------------------------------------------


def test_a_standard_client_reads_metadata_and_readiness(
    standard_client: triton.InferenceServerClient,
) -> None:
    assert standard_client.is_server_live() and standard_client.is_server_ready()
    assert standard_client.get_server_metadata() == {
        "name": "chorus",
        "version": version(),
        "extensions": ["binary_tensor_data"],
    }
    assert standard_client.is_model_ready(MODEL)
    assert standard_client.is_model_ready(MODEL, VERSION)
    assert not standard_client.is_model_ready(MODEL, "9")
    assert not standard_client.is_model_ready("nope")
    metadata = standard_client.get_model_metadata(MODEL, VERSION)
    assert metadata["versions"] == [VERSION] and metadata["inputs"][0]["name"] == "observation"


@pytest.mark.parametrize("binary", [False, True], ids=["json", "binary"])
def test_a_standard_client_infers(
    standard_client: triton.InferenceServerClient, binary: bool
) -> None:
    tensor = triton.InferInput("observation", list(OBS.shape), "FP32")
    tensor.set_data_from_numpy(OBS, binary_data=binary)
    # Without `outputs` the client asks for every output as binary data; with them, as told.
    outputs = (
        None if binary else [triton.InferRequestedOutput(n, binary_data=False) for n in _expected()]
    )
    result = standard_client.infer(
        MODEL,
        [tensor],
        model_version=VERSION,
        outputs=outputs,
        request_id="std-1",
        priority=1,
        timeout=1_000_000,
        parameters={"strategy": "sigma_weighted"},
    )
    assert result.get_response()["id"] == "std-1"
    for name, expected in _expected().items():
        received = result.as_numpy(name)
        assert received is not None and received.shape == expected.shape, name
        np.testing.assert_allclose(received, expected, rtol=1e-6, atol=2e-6 if not binary else 1e-7)


def test_a_standard_client_reports_an_error_readably(
    standard_client: triton.InferenceServerClient,
) -> None:
    tensor = triton.InferInput("observation", [1, 5], "FP32")
    tensor.set_data_from_numpy(np.zeros((1, 5), np.float32), binary_data=True)
    with pytest.raises(InferenceServerException) as raised:
        standard_client.infer(MODEL, [tensor])
    error = raised.value
    assert error.status() == "400"
    assert error.message() == "inputs[observation].shape is [1, 5]; expected [batch, 28]"
    assert str(error) == f"[400] {error.message()}"
    with pytest.raises(InferenceServerException) as raised:
        standard_client.get_model_metadata("nope")
    assert raised.value.status() == "404" and "no model named 'nope'" in str(raised.value)


def test_our_own_client_reads_the_protocols_errors(server_url: str) -> None:
    with ChorusClient(server_url) as client, pytest.raises(BadRequestError) as raised:
        client.infer(MODEL, np.zeros((2, 5)))
    assert raised.value.status == 400 and raised.value.code == "invalid_request"
    assert raised.value.message == "inputs[observation].shape is [2, 5]; expected [batch, 28]"
