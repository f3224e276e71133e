"""Every client mistake is a 4xx naming what is wrong: ``{"error": {"code", "message"}}``, and
under ``/v2`` the Open Inference Protocol's ``{"error": "<message>"}`` (400 for a bad request)."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bundles.aggregation import STRATEGIES
from service.app import create_app
from service.settings import Settings
from tests.service_fixtures import observation_names, running_server

MAX_BODY_BYTES = 4096
MAX_BATCH = 3
GOOD = [0.5] * 28


@pytest.fixture(scope="module")
def client(model_repo: Path) -> Iterator[httpx.Client]:
    limits = Settings(model_dir=model_repo, max_body_bytes=MAX_BODY_BYTES, max_batch=MAX_BATCH)
    with running_server(limits) as url, httpx.Client(base_url=url, timeout=10.0) as http:
        yield http


def _error(response: httpx.Response, status: int, code: str, *fragments: str) -> None:
    """The error answer, in its protocol's shape: under /v2 the OIP's ``{"error": "<message>"}``
    with 400 where v1 says 422; the code is in the ``Chorus-Error-Code`` header for both."""
    body = response.json()
    if response.request.url.path.startswith("/v2/"):
        assert response.status_code == (400 if status == 422 else status), response.text
        assert set(body) == {"error"} and isinstance(body["error"], str), body
        message = body["error"]
    else:
        assert response.status_code == status, response.text
        assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}
        assert body["error"]["code"] == code, body
        message = body["error"]["message"]
    assert response.headers["content-type"].startswith("application/json")
    assert response.headers["chorus-error-code"] == code, response.headers
    for fragment in fragments:
        assert fragment in message, body


def _act(client: httpx.Client, body: object, model: str = "default") -> httpx.Response:
    return client.post(f"/v1/models/{model}/act", json=body)


@pytest.mark.parametrize(
    ("observation", "fragments"),
    [
        ([0.5] * 27, ("observation has 27 values; expected 28",)),
        ([0.5] * 29, ("observation has 29 values",)),
        ([*GOOD[:5], "1.0", *GOOD[6:]], ("observation[5] must be a number", '"1.0"')),
        ([*GOOD[:2], True, *GOOD[3:]], ("observation[2] must be a number, got true",)),
        ([*GOOD[:2], None, *GOOD[3:]], ("observation[2] must be a number, got null",)),
        ([*GOOD[:2], [1.0], *GOOD[3:]], ("observation[2] must be a number, got list",)),
        ([*GOOD[:27], 1e39], ("observation[27] = 1e+39 is outside the float32 range",)),
        ([*GOOD[:27], 10**400], ("too large",)),
        ("zeros", ("observation must be a list of 28 numbers or an object by name",)),
        ({"obs_0": 1.0, "wind": 2.0}, ("unknown name 'wind'", "obs_0, obs_1")),
        ({"obs_0": 1.0}, ("observation is missing 27 names", "obs_1")),
        (
            {**dict.fromkeys(observation_names(28), 0.0), "obs_3": "x"},
            ("observation.obs_3 must be a number",),
        ),
    ],
)
def test_bad_observations(client: httpx.Client, observation: object, fragments: tuple) -> None:
    _error(_act(client, {"observation": observation}), 422, "invalid_request", *fragments)


@pytest.mark.parametrize("literal", [b"NaN", b"Infinity", b"-Infinity", b"1e999"])
def test_non_finite_numbers_are_refused(client: httpx.Client, literal: bytes) -> None:
    body = b'{"observation": [' + literal + b"," + b",".join([b"0.5"] * 27) + b"]}"
    response = client.post("/v1/models/default/act", content=body)
    _error(response, 422, "invalid_request", "observation[0]", "is not finite")


@pytest.mark.parametrize(
    ("body", "status", "code", "fragment"),
    [
        ({"observation": GOOD, "strategy": "teleport"}, 422, "unknown_strategy", "'teleport'"),
        ({"observation": GOOD, "strategy": 3}, 422, "unknown_strategy", "expected one of"),
        (
            {"observation": GOOD, "strategy": "gating"},
            422,
            "unsupported_strategy",
            "needs gating.onnx",
        ),
        (
            {"observation": GOOD, "strategy": "weighted", "params": {"weights": [1, 2]}},
            422,
            "invalid_params",
            "params.weights has 2 entries; this bundle has 4 members",
        ),
        (
            {"observation": GOOD, "strategy": "weighted", "params": {"weights": [1, -1, 1, 1]}},
            422,
            "invalid_params",
            "non-negative",
        ),
        (
            {"observation": GOOD, "strategy": "density", "params": {"radius": -1}},
            422,
            "invalid_params",
            "params.radius must be a finite number > 0",
        ),
        (
            {"observation": GOOD, "strategy": "mean", "params": {"radius": 1}},
            422,
            "invalid_params",
            "does not take params ['radius']",
        ),
        ({"observation": GOOD, "params": [1]}, 422, "invalid_request", "params must be an object"),
        ({"observation": GOOD, "members": "yes"}, 422, "invalid_request", "members must be"),
        (
            {"observation": GOOD, "stratgy": "mean"},
            422,
            "invalid_request",
            "unknown field 'stratgy'",
        ),
        ({"strategy": "mean"}, 422, "invalid_request", "observation is required"),
        ([1, 2], 422, "invalid_request", "must be a JSON object"),
    ],
)
def test_bad_request_fields(
    client: httpx.Client, body: object, status: int, code: str, fragment: str
) -> None:
    _error(_act(client, body), status, code, fragment)


@pytest.mark.parametrize("strategy", ["sigma_weighted", "min_sigma"])
def test_sigma_strategies_on_deterministic_bundle(client: httpx.Client, strategy: str) -> None:
    response = _act(client, {"observation": GOOD, "strategy": strategy}, model="det")
    _error(response, 422, "unsupported_strategy", strategy, "deterministic")


def test_invalid_json(client: httpx.Client) -> None:
    response = client.post("/v1/models/default/act", content=b'{"observation": [1,')
    _error(response, 400, "invalid_json", "not valid JSON")


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("POST", "/v1/models/nope/act"),
        ("POST", "/v1/models/nope/act/batch"),
        ("GET", "/v1/models/nope"),
        ("GET", "/v2/models/nope"),
        ("POST", "/v2/models/nope/infer"),
        ("POST", "/v1/models/%2E%2E/act"),
    ],
)
def test_unknown_model(client: httpx.Client, method: str, path: str) -> None:
    response = client.request(method, path, json={"observation": GOOD})
    _error(response, 404, "unknown_model", "loaded models: default, det, gated")


def test_model_names_cannot_climb_out_of_the_repository(client: httpx.Client) -> None:
    response = client.post("/v1/models/..%2F..%2Fetc/act", json={"observation": GOOD})
    _error(response, 404, "not_found")


def test_unknown_route_and_wrong_method(client: httpx.Client) -> None:
    _error(client.get("/v1/nothing"), 404, "not_found", "no route GET /v1/nothing")
    _error(client.get("/v1/models/default/act"), 405, "method_not_allowed", "GET")


def test_body_over_the_limit_is_413_before_reading(client: httpx.Client) -> None:
    big = {"observation": GOOD, "padding": "x" * MAX_BODY_BYTES}
    _error(_act(client, big), 413, "body_too_large", f"limit of {MAX_BODY_BYTES} bytes")


def test_chunked_body_over_the_limit_is_cut_off(client: httpx.Client) -> None:
    def chunks() -> Iterator[bytes]:
        yield b'{"observation": ['
        for _ in range(MAX_BODY_BYTES // 8):
            yield b"0.12345,"
        yield b"0.1]}"

    response = client.post("/v1/models/default/act", content=chunks())
    _error(response, 413, "body_too_large", "CHORUS_MAX_BODY_BYTES")


def test_batch_over_the_limit(client: httpx.Client) -> None:
    response = client.post("/v1/models/default/act/batch", json={"observations": [GOOD] * 4})
    _error(response, 413, "batch_too_large", "4 observations; the limit is 3")
    tensor = {"name": "observation", "shape": [4, 28], "datatype": "FP32", "data": [0.0] * 112}
    response = client.post("/v2/models/default/infer", json={"inputs": [tensor]})
    _error(response, 413, "batch_too_large", "CHORUS_MAX_BATCH")


@pytest.mark.parametrize(
    ("observations", "fragment"),
    [
        ([], "non-empty list"),
        ("rows", "non-empty list"),
        ([GOOD, [0.5] * 27], "observations[1] has 27 values"),
        ([GOOD, [*GOOD[:3], "a", *GOOD[4:]]], "observations[1][3] must be a number"),
        ([GOOD, 5], "observations[1] must be a list"),
    ],
)
def test_bad_batches(client: httpx.Client, observations: object, fragment: str) -> None:
    response = client.post("/v1/models/default/act/batch", json={"observations": observations})
    _error(response, 422, "invalid_request", fragment)


_json_values = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=30) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=40,
)


# Right-length vectors reach the graph, with any float32 value (±huge, NaN, inf) or integer.
_vectors = st.lists(st.floats(width=32) | st.integers(), min_size=28, max_size=28)
_strategies = st.none() | st.sampled_from(STRATEGIES) | st.text(max_size=12)
_params = (
    st.none()
    | _json_values
    | st.fixed_dictionaries(
        {}, optional={"radius": _json_values, "weights": _json_values, "dimension": _json_values}
    )
)
_FUZZ = settings(
    max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@_FUZZ
@given(observation=_vectors | _json_values, strategy=_strategies, params=_params)
def test_no_input_ever_causes_a_5xx(
    client: httpx.Client, observation: object, strategy: object, params: object
) -> None:
    body = json.dumps({"observation": observation, "strategy": strategy, "params": params})
    response = client.post("/v1/models/default/act", content=body.encode())
    assert response.status_code < 500, response.text
    if response.status_code >= 400:
        assert set(response.json()["error"]) == {"code", "message"}


def test_an_unexpected_exception_is_a_json_500_with_the_request_id(model_repo: Path) -> None:
    # A route added for this test raises; the middleware must answer it like every other error.
    app = create_app(Settings(model_dir=model_repo, access_log=False))

    @app.get("/boom")
    async def boom() -> None:
        raise RuntimeError("secret internal detail")

    async def request() -> httpx.Response:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            return await http.get("/boom", headers={"X-Request-ID": "trace-500"})

    response = asyncio.run(request())
    _error(response, 500, "internal_error", "request id trace-500")
    assert "secret internal detail" not in response.text
    assert response.headers["x-request-id"] == "trace-500"


def test_observations_that_overflow_the_graph_are_422(client: httpx.Client) -> None:
    # Finite float32 values, but z-scoring overflows them to ±inf and the graph to NaN.
    extreme = [3e38, -3e38] * 14
    response = _act(client, {"observation": extreme})
    _error(response, 422, "non_finite_output", "rows [0]", "far outside the range")
    batch = client.post("/v1/models/default/act/batch", json={"observations": [GOOD, extreme]})
    _error(batch, 422, "non_finite_output", "rows [1]")


def test_v2_data_mixing_flat_and_nested_is_400(client: httpx.Client) -> None:
    tensor = {"name": "observation", "shape": [2, 28], "datatype": "FP32", "data": [GOOD, 0.5]}
    response = client.post("/v2/models/default/infer", json={"inputs": [tensor]})
    _error(response, 422, "invalid_request", "flat (row-major) or one list per observation")


def _flatten(rows: object) -> object:
    if isinstance(rows, list) and all(isinstance(r, list) for r in rows):
        return [x for row in rows for x in row]
    return rows


@_FUZZ
@given(
    rows=st.lists(_vectors | _json_values, max_size=4) | _json_values,
    shape=st.lists(st.integers(-2, 60), max_size=3) | _json_values,
    datatype=st.sampled_from(["FP32", "FP64", "INT8"]) | _json_values,
    parameters=st.none() | st.fixed_dictionaries({"strategy": _strategies}) | _json_values,
)
def test_no_batch_or_v2_input_causes_a_5xx(
    client: httpx.Client, rows: object, shape: object, datatype: object, parameters: object
) -> None:
    # json.dumps writes NaN/Infinity literals (httpx's json= refuses them): the server must cope.
    batch_body = json.dumps({"observations": rows}).encode()
    batch = client.post("/v1/models/gated/act/batch", content=batch_body)
    assert batch.status_code < 500, batch.text
    tensor = {"name": "observation", "shape": shape, "datatype": datatype, "data": _flatten(rows)}
    body = json.dumps({"inputs": [tensor], "parameters": parameters})
    infer = client.post("/v2/models/gated/infer", content=body.encode())
    assert infer.status_code < 500, infer.text


# Issue #17, item 3: what orjson refuses goes to `json.loads`, which raised RecursionError on deep
# nesting and ValueError on integers of more than 4300 digits: 500s, wherever the value sat.
TOO_DEEP = b"[" * 100_000 + b"]" * 100_000
"""Far beyond every parser's depth."""
JUST_TOO_DEEP = b"[" * 1_100 + b"]" * 1_100
"""Past orjson's 1024 levels and Python's default recursion limit of 1000."""
HUGE_INTEGER = b"9" * 4_301
"""One digit past `sys.get_int_max_str_digits()`."""
_OBSERVATION = json.dumps(GOOD).encode()
_TENSOR = (
    b'{"name": "observation", "shape": [1, 28], "datatype": "FP32", "data": %s}' % _OBSERVATION
)
_BODIES = {
    "act": (b'{"observation": %s, "junk": JUNK}' % _OBSERVATION, b'{"observation": JUNK}'),
    "act/batch": (
        b'{"observations": [%s], "junk": JUNK}' % _OBSERVATION,
        b'{"observations": [JUNK]}',
    ),
    "infer": (
        b'{"inputs": [%s], "junk": JUNK}' % _TENSOR,
        b'{"inputs": [%s], "parameters": {"radius": JUNK}}' % _TENSOR,
    ),
}
_PATHS = {
    "act": "/v1/models/default/act",
    "act/batch": "/v1/models/default/act/batch",
    "infer": "/v2/models/default/infer",
}


@pytest.mark.parametrize(
    "junk", [TOO_DEEP, JUST_TOO_DEEP, HUGE_INTEGER], ids=["deep", "1100", "int"]
)
@pytest.mark.parametrize("endpoint", list(_BODIES))
@pytest.mark.parametrize("where", ["unknown field", "known field"])
def test_json_no_parser_can_read_is_400_not_500(
    server_url: str, junk: bytes, endpoint: str, where: str
) -> None:
    body = _BODIES[endpoint][where == "known field"].replace(b"JUNK", junk)
    response = httpx.post(f"{server_url}{_PATHS[endpoint]}", content=body, timeout=10.0)
    _error(response, 400, "invalid_json", "request body is not valid JSON")


@pytest.mark.parametrize("junk", [TOO_DEEP, HUGE_INTEGER], ids=["deep", "int"])
def test_binary_infer_header_no_parser_can_read_is_400(server_url: str, junk: bytes) -> None:
    data = bytes(4 * 28)
    tensor = b'{"name": "observation", "shape": [1, 28], "datatype": "FP32", "parameters": '
    header = tensor + b'{"binary_data_size": %d}}' % len(data)
    header = b'{"inputs": [%s], "junk": %s}' % (header, junk)
    response = httpx.post(
        f"{server_url}/v2/models/default/infer",
        content=header + data,
        headers={"Inference-Header-Content-Length": str(len(header))},
        timeout=10.0,
    )
    _error(response, 400, "invalid_json", "request body is not valid JSON")
