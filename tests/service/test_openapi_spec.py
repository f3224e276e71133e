"""The live ``/openapi.json`` passes ``openapi-spec-validator`` (the ``dev`` extra), and what it
forbids the server refuses.

openapi-spec-validator checks the document against the OpenAPI 3.1 meta-schema and every schema's
``default`` against that schema (a ``default: null`` beside an enum is an error there). Both
documents are checked: a server with API keys and one without (their security differs).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx
import pytest
from openapi_spec_validator import validate

from service.settings import Settings
from tests.service_fixtures import running_server

_INFER = {
    "inputs": [{"name": "observation", "shape": [1, 28], "datatype": "FP32", "data": [0] * 28}]
}


@pytest.mark.parametrize("keys", [False, True], ids=["open", "with-keys"])
def test_the_live_document_is_valid(model_repo: Path, keys: bool) -> None:
    options: dict[str, Any] = {"api_keys": "k", "admin_keys": "a"} if keys else {}
    with running_server(Settings(model_dir=model_repo, **options)) as url:
        document = httpx.get(f"{url}/openapi.json", timeout=10).json()
    validate(document)  # raises, naming the schema path, when invalid


@pytest.mark.parametrize(
    ("path", "body", "fragment"),
    [
        ("/v1/models/default/act", {"observation": [0.0] * 28, "strategy": None}, "strategy"),
        ("/v2/models/default/infer", {**_INFER, "id": None}, "id"),
        ("/v2/models/default/infer", {**_INFER, "model_name": None}, "model_name"),
        (
            "/v1/models/default/act/batch",
            {"observations": [[0.0] * 28], "strategy": None},
            "strategy",
        ),
    ],
)
def test_a_null_the_schema_forbids_is_refused(
    server_url: str, path: str, body: dict[str, Any], fragment: str
) -> None:
    response = httpx.post(f"{server_url}{path}", json=body, timeout=10)
    if path.startswith("/v2"):
        assert response.status_code == 400, response.text
        assert response.json()["error"] == f"{fragment} must be a string"
    else:
        assert response.status_code == 422, response.text
        assert response.json()["error"]["message"].startswith(f"{fragment} is null")
