"""The OpenAPI document (``/openapi.json``) is one a client generator can use as it stands.

A client is generated from the running server's document with openapi-python-client (the ``dev``
extra) into a temporary directory, imported, and used against that real server: a typed act, a
typed listing, v2 infer, an error body it parses, and the bearer key. The document itself is
checked for what a generator reads: readable operation ids, the security scheme, the error bodies
the server really sends, and typed answers.
"""

from __future__ import annotations

import importlib
import inspect
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import numpy as np
import pytest

from bundles.aggregation import aggregate
from bundles.stacked import numpy_forward
from service.settings import Settings
from tests.service_fixtures import random_weights, running_server

API_KEY = "generated-client-key"
ADMIN_KEY = "generated-admin-key"
PACKAGE = "chorus_generated"
GENERATOR = Path(sys.executable).with_name("openapi-python-client")
_GENERATE_TIMEOUT_S = 120
OBS = np.random.default_rng(3).standard_normal(28).round(4)


@pytest.fixture(scope="module")
def secured_url(model_repo: Path) -> Iterator[str]:
    settings = Settings(model_dir=model_repo, api_keys=API_KEY, admin_keys=ADMIN_KEY)
    with running_server(settings) as url:
        yield url


@pytest.fixture(scope="module")
def document(secured_url: str) -> dict[str, Any]:
    response = httpx.get(f"{secured_url}/openapi.json")
    assert response.status_code == 200
    body: dict[str, Any] = response.json()
    return body


@contextmanager
def _generated_client(url: str, root: Path, package: str) -> Iterator[ModuleType]:
    """The client generated from the document ``url`` serves, imported as ``package``."""
    spec = root / "openapi.json"
    spec.write_bytes(httpx.get(f"{url}/openapi.json").content)
    config = root / "config.yaml"
    # No post hooks: they would run ruff over the generated code, which the test does not need.
    config.write_text(f"post_hooks: []\npackage_name_override: {package}\n")
    command = [str(GENERATOR), "generate", "--path", str(spec), "--meta", "none"]
    command += ["--output-path", str(root / package), "--config", str(config)]
    done = subprocess.run(
        command, capture_output=True, text=True, timeout=_GENERATE_TIMEOUT_S, check=False
    )
    assert done.returncode == 0, done.stdout + done.stderr
    # The generator warns on stdout about every part of a document it cannot turn into code.
    assert "Warning" not in done.stdout and "Error" not in done.stdout, done.stdout
    sys.path.insert(0, str(root))
    try:
        yield importlib.import_module(package)
    finally:
        sys.path.remove(str(root))
        for name in [m for m in sys.modules if m == package or m.startswith(package + ".")]:
            del sys.modules[name]


@pytest.fixture(scope="module")
def generated(secured_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleType]:
    """The client generated from the server's own document, imported as ``chorus_generated``."""
    with _generated_client(secured_url, tmp_path_factory.mktemp("generated"), PACKAGE) as client:
        yield client


def _module(generated: ModuleType, name: str) -> Any:
    return importlib.import_module(f"{generated.__name__}.{name}")


def _client(generated: ModuleType, url: str, token: str = API_KEY) -> Any:
    return generated.AuthenticatedClient(base_url=url, token=token, raise_on_unexpected_status=True)


# --- the document ----------------------------------------------------------------------------


def _operations(document: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, item in document["paths"].items():
        for method, operation in item.items():
            yield path, method, operation


def test_operation_ids_are_the_endpoint_names(document: dict[str, Any]) -> None:
    ids = {(method, path): op["operationId"] for path, method, op in _operations(document)}
    assert ids[("post", "/v1/models/{name}/act")] == "act"
    assert ids[("post", "/v1/models/{name}/act/batch")] == "act_batch"
    assert ids[("get", "/v1/models")] == "list_models"
    assert ids[("post", "/v2/models/{name}/infer")] == "infer"
    assert ids[("get", "/v2")] == "server_metadata"
    assert len(set(ids.values())) == len(ids)
    assert all(name.isidentifier() and "__" not in name for name in ids.values())


def test_keys_are_a_bearer_scheme(document: dict[str, Any]) -> None:
    schemes = document["components"]["securitySchemes"]
    assert {k: v for k, v in schemes["bearer"].items() if k != "description"} == {
        "type": "http",
        "scheme": "bearer",
    }
    security = {(m, p): op.get("security") for p, m, op in _operations(document)}
    # This server has API keys, so inference needs one; reloads always need the admin key.
    assert security[("post", "/v1/models/{name}/act")] == [{"bearer": []}]
    assert security[("get", "/v2/models/{name}/versions/{version}")] == [{"bearer": []}]
    assert security[("post", "/v1/models/{name}/reload")] == [{"bearer": []}]
    assert security[("get", "/readyz")] is None and security[("get", "/v2/health/ready")] is None


def test_errors_are_documented_as_they_are_sent(document: dict[str, Any]) -> None:
    schemas = document["components"]["schemas"]
    assert "HTTPValidationError" not in schemas and "ValidationError" not in schemas
    for path, method, operation in _operations(document):
        answers = operation["responses"]
        assert "422" not in answers, (method, path)
        if path in ("/healthz", "/readyz", "/metrics") or path.startswith("/v2/health"):
            continue
        shape = "OipError" if path.startswith("/v2") else "ErrorBody"
        schema = answers["4XX"]["content"]["application/json"]["schema"]
        assert schema == {"$ref": f"#/components/schemas/{shape}"}, (method, path)
    assert schemas["OipError"]["properties"]["error"]["type"] == "string"
    assert set(schemas["ErrorBody"]["properties"]) == {"error"}


def test_every_answer_is_typed(document: dict[str, Any]) -> None:
    for path, method, operation in _operations(document):
        if path == "/metrics":
            continue  # the Prometheus text format
        schema = operation["responses"]["200"]["content"]["application/json"]["schema"]
        assert set(schema) == {"$ref"}, (method, path, schema)
    listing = document["paths"]["/v1/models"]["get"]["responses"]["200"]
    assert listing["content"]["application/json"]["schema"]["$ref"].endswith("/ModelList")


# --- a generated client ------------------------------------------------------------------------


def test_a_generated_client_acts_on_a_real_server(generated: ModuleType, secured_url: str) -> None:
    act = _module(generated, "api.v1.act")
    models = _module(generated, "models")
    body = models.ActRequest(
        observation=OBS.tolist(), strategy=models.ActRequestStrategy.MEAN, members=True
    )
    with _client(generated, secured_url) as client:
        answer = act.sync(name="default", client=client, body=body)
    assert isinstance(answer, models.ActResponse)
    actions, sigma = numpy_forward(random_weights(members=4, seed=0), OBS[None].astype(np.float32))
    expected = aggregate("mean", actions, sigma).action[0]
    np.testing.assert_allclose(answer.action, expected, atol=2e-6)
    assert answer.strategy == "mean" and answer.model.name == "default"
    assert isinstance(answer.diversity, models.ActDiversity) and len(answer.members) == 4


def test_a_generated_client_lists_and_describes_models(
    generated: ModuleType, secured_url: str
) -> None:
    listing = _module(generated, "api.v1.list_models")
    models = _module(generated, "models")
    with _client(generated, secured_url) as client:
        answer = listing.sync(client=client)
    assert isinstance(answer, models.ModelList)
    assert [m.name for m in answer.models] == ["default", "det", "gated"]
    assert isinstance(answer.models[0], models.ModelSummary) and answer.models[0].members == 4


def test_a_generated_client_infers_over_v2(generated: ModuleType, secured_url: str) -> None:
    infer = _module(generated, "api.v2.infer")
    models = _module(generated, "models")
    tensor = models.InferInput(
        name="observation", shape=[1, 28], datatype="FP32", data=OBS.tolist()
    )
    body = models.InferRequest(inputs=[tensor], id="gen-1")
    with _client(generated, secured_url) as client:
        answer = infer.sync(name="default", client=client, body=body)
    assert isinstance(answer, models.InferResponse) and answer.id == "gen-1"
    assert [o.name for o in answer.outputs] == ["action", "action_std", "sigma_cv", "weights"]


def test_a_generated_client_parses_the_error_bodies(
    generated: ModuleType, secured_url: str
) -> None:
    act = _module(generated, "api.v1.act")
    metadata = _module(generated, "api.v2.model_metadata")
    models = _module(generated, "models")
    with _client(generated, secured_url) as client:
        short = act.sync_detailed(
            name="default", client=client, body=models.ActRequest(observation=[1.0, 2.0])
        )
        missing = metadata.sync_detailed(name="nope", client=client)
    with _client(generated, secured_url, token="wrong") as client:
        refused = act.sync_detailed(
            name="default", client=client, body=models.ActRequest(observation=OBS.tolist())
        )
    assert short.status_code == 422 and isinstance(short.parsed, models.ErrorBody)
    assert short.parsed.error.code == "invalid_request"
    assert short.parsed.error.message == "observation has 2 values; expected 28"
    assert missing.status_code == 404 and isinstance(missing.parsed, models.OipError)
    assert missing.parsed.error.startswith("no model named 'nope'")
    assert refused.status_code == 401 and refused.parsed.error.code == "unauthorized"


def test_a_generated_client_reloads_with_the_admin_key(
    generated: ModuleType, secured_url: str
) -> None:
    reload = _module(generated, "api.v1.reload_model")
    models = _module(generated, "models")
    with _client(generated, secured_url, token=ADMIN_KEY) as client:
        answer = reload.sync(name="det", client=client)
    assert isinstance(answer, models.ReloadResponse) and answer.reloaded
    assert answer.model.name == "det"


def test_without_api_keys_a_generated_client_needs_no_key(server_url: str, tmp_path: Path) -> None:
    """Where a key is optional, the generated operations take a plain ``Client`` too."""
    with _generated_client(server_url, tmp_path, "chorus_open") as open_client:
        act = _module(open_client, "api.v1.act")
        reload = _module(open_client, "api.v1.reload_model")
        models = _module(open_client, "models")
        for operation, needs_key in ((act, False), (reload, True)):
            annotation = str(inspect.signature(operation.sync).parameters["client"].annotation)
            assert ("Client" in annotation.replace("AuthenticatedClient", "")) != needs_key
        with open_client.Client(base_url=server_url, raise_on_unexpected_status=True) as client:
            answer = act.sync(
                name="default", client=client, body=models.ActRequest(observation=OBS.tolist())
            )
        assert isinstance(answer, models.ActResponse) and answer.model.name == "default"


def test_headers_are_documented_as_they_are_sent(
    document: dict[str, Any], secured_url: str
) -> None:
    for path, method, operation in _operations(document):
        names = {p["name"] for p in operation.get("parameters", []) if p["in"] == "header"}
        assert "X-Request-ID" in names, (method, path)
        for status, answer in operation["responses"].items():
            assert "X-Request-ID" in answer["headers"], (method, path, status)
            if status in ("4XX", "500"):
                assert "Chorus-Error-Code" in answer["headers"], (method, path, status)
    # The bundle-running operations document their 503 (model_error); a probe has none.
    for path in ("/v1/models/{name}/act", "/v1/models/{name}/act/batch", "/v2/models/{name}/infer"):
        unavailable = document["paths"][path]["post"]["responses"]["503"]
        assert "model_error" in unavailable["description"]
        assert "Chorus-Error-Code" in unavailable["headers"]
    assert "503" not in document["paths"]["/v1/models"]["get"]["responses"]
    infer = document["paths"]["/v2/models/{name}/infer"]["post"]
    length = "Inference-Header-Content-Length"
    assert length in {p["name"] for p in infer["parameters"]}
    assert length in infer["responses"]["200"]["headers"]
    # ... and sent: the id back (the client's own when valid), the error code, the length.
    auth = {"Authorization": f"Bearer {API_KEY}", "X-Request-ID": "trace-7"}
    with httpx.Client(base_url=secured_url, headers=auth, timeout=10) as http:
        missing = http.get("/v2/models/nope")
        tensor = {"name": "observation", "shape": [1, 28], "datatype": "FP32"}
        parameters = {"binary_data_output": True}
        body = {"inputs": [{**tensor, "data": OBS.tolist()}], "parameters": parameters}
        binary = http.post("/v2/models/default/infer", json=body)
    assert missing.headers["X-Request-ID"] == "trace-7"
    assert missing.headers["Chorus-Error-Code"] == "unknown_model"
    assert binary.status_code == 200 and int(binary.headers[length]) < len(binary.content)
