"""`service.routing`, `service.openapi` and the middleware stack: inference routes stay documented,
refuse what they cannot honour, and sit under every middleware a deployment adds."""

from __future__ import annotations

import asyncio
import gzip
import json
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi import APIRouter, Depends, FastAPI, Request
from starlette.middleware.cors import CORSMiddleware
from starlette.middleware.gzip import GZipMiddleware
from starlette.responses import Response

from service.app import create_app
from service.protocols.v1 import ActBatchResponse, ActResponse
from service.protocols.v2 import InferResponse
from service.routing import DirectRoute
from service.settings import Settings
from tests.service_fixtures import running_app

OBS = np.random.default_rng(5).standard_normal((2, 28)).round(5).tolist()
CALLS: list[tuple[str, str, dict[str, Any]]] = [
    ("/v1/models/default/act", "post", {"json": {"observation": OBS[0], "members": True}}),
    ("/v1/models/gated/act", "post", {"json": {"observation": OBS[0], "strategy": "gating"}}),
    ("/v1/models/default/act/batch", "post", {"json": {"observations": OBS}}),
    (
        "/v2/models/det/infer",
        "post",
        {
            "json": {
                "inputs": [
                    {"name": "observation", "shape": [2, 28], "datatype": "FP32", "data": OBS}
                ]
            }
        },
    ),
    ("/v1/models/nope/act", "post", {"json": {"observation": OBS[0]}}),
    ("/v1/models/default/act", "post", {"content": b"{not json"}),
    ("/v1/models/default/act", "get", {}),
]
ORIGIN = "http://dashboard.test"


async def _answers(app: FastAPI) -> list[httpx.Response]:
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            return [await http.request(method.upper(), path, **kw) for path, method, kw in CALLS]


def test_inference_routes_answer_through_the_router(model_repo: Path) -> None:
    answers = asyncio.run(_answers(create_app(Settings(model_dir=model_repo, access_log=False))))
    assert [r.status_code for r in answers] == [200, 200, 200, 200, 404, 400, 405]
    for answer in answers:
        assert answer.headers["content-type"] == "application/json"
        assert len(answer.headers["x-request-id"]) == 32
    assert answers[6].json()["error"]["code"] == "method_not_allowed"


def test_responses_match_their_documented_schemas(model_repo: Path) -> None:
    answers = asyncio.run(_answers(create_app(Settings(model_dir=model_repo, access_log=False))))
    ActResponse.model_validate(answers[0].json())
    ActResponse.model_validate(answers[1].json())
    ActBatchResponse.model_validate(answers[2].json())
    InferResponse.model_validate(answers[3].json())


def test_user_middleware_applies_to_the_inference_routes(model_repo: Path) -> None:
    app = create_app(Settings(model_dir=model_repo, access_log=False))
    app.add_middleware(CORSMiddleware, allow_origins=[ORIGIN], allow_methods=["*"])
    app.add_middleware(GZipMiddleware, minimum_size=1)
    headers = {"Origin": ORIGIN, "Accept-Encoding": "gzip"}
    with running_app(app) as url, httpx.Client(base_url=url, timeout=10.0) as http:
        for path, method, kw in CALLS[:5]:
            response = http.request(method.upper(), path, headers=headers, **kw)
            assert response.headers["access-control-allow-origin"] == ORIGIN, path
            assert response.headers["content-encoding"] == "gzip", path
            assert len(response.headers["x-request-id"]) == 32, path
            assert response.json()  # httpx decompressed a JSON body
        # The raw bytes really are gzip, and decode to the answer without the middleware.
        with http.stream("POST", CALLS[0][0], headers=headers, **CALLS[0][2]) as streamed:
            raw = b"".join(streamed.iter_raw())
        assert json.loads(gzip.decompress(raw))["model"]["name"] == "default"
        preflight = http.options(
            "/v2/models/det/infer",
            headers={"Origin": ORIGIN, "Access-Control-Request-Method": "POST"},
        )
        assert preflight.status_code == 200
        assert preflight.headers["access-control-allow-origin"] == ORIGIN


def test_openapi_documents_the_inference_bodies(model_repo: Path) -> None:
    document = create_app(Settings(model_dir=model_repo)).openapi()
    schemas = document["components"]["schemas"]
    for model in ("ActRequest", "ActBatchRequest", "InferRequest", "InferInput", "ActResponse"):
        assert model in schemas, model
        if model.endswith("Request") or model == "InferInput":
            assert schemas[model]["additionalProperties"] is False, model
    expected = {
        "/v1/models/{name}/act": "ActRequest",
        "/v1/models/{name}/act/batch": "ActBatchRequest",
        "/v2/models/{name}/infer": "InferRequest",
    }
    for path, model in expected.items():
        operation = document["paths"][path]["post"]
        body = operation["requestBody"]["content"]["application/json"]["schema"]
        assert body == {"$ref": f"#/components/schemas/{model}"}
        assert [p["name"] for p in operation["parameters"] if p["in"] == "path"] == ["name"]
        assert "200" in operation["responses"] and "4XX" in operation["responses"]
    # The binary tensor data extension is described in words, not as a second content type
    # (generated clients break on it; tests/service/test_openapi.py generates one).
    infer_body = document["paths"]["/v2/models/{name}/infer"]["post"]["requestBody"]
    assert list(infer_body["content"]) == ["application/json"]
    assert "Inference-Header-Content-Length" in infer_body["description"]
    # Every $ref resolves: the document is self-contained.
    refs = {r for r in _refs(document)}
    assert {r.rsplit("/", 1)[1] for r in refs} <= set(schemas)


def _refs(node: object) -> list[str]:
    if isinstance(node, dict):
        found = [node["$ref"]] if isinstance(node.get("$ref"), str) else []
        return found + [r for value in node.values() for r in _refs(value)]
    if isinstance(node, list):
        return [r for value in node for r in _refs(value)]
    return []


def test_a_direct_route_refuses_dependencies() -> None:
    async def check() -> None:
        return None

    router = APIRouter(route_class=DirectRoute)
    with pytest.raises(TypeError, match="declares dependencies"):

        @router.post("/x/{name}", dependencies=[Depends(check)])
        async def endpoint(request: Request, name: str) -> Response:
            return Response(name)


def test_orjson_fallback_keeps_nan_literals_a_422(model_repo: Path) -> None:
    body = json.dumps({"observation": [float("nan")] + [0.0] * 27}).encode()
    assert b"NaN" in body

    async def post() -> httpx.Response:
        app = create_app(Settings(model_dir=model_repo, access_log=False))
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
                return await http.post("/v1/models/default/act", content=body)

    response = asyncio.run(post())
    assert response.status_code == 422
    assert "observation[0] = nan is not finite" in response.json()["error"]["message"]


def _layers(app: FastAPI) -> list[str]:
    """The built middleware stack, outermost first, down to the router."""
    names, node = [], app.build_middleware_stack()
    while node is not app.router and hasattr(node, "app"):
        names.append(type(node).__name__)
        node = node.app
    return names


def test_idle_framework_layers_are_unlinked_and_user_middleware_kept(tmp_path: Path) -> None:
    # FastAPI's exception-telemetry and app-wide body-limit layers only forward requests when native
    # telemetry is off and no max_body_size is set (RequestMiddleware enforces the body limit);
    # every request used to pay for both on the inference hot path.
    app = create_app(Settings(model_dir=tmp_path))
    app.add_middleware(GZipMiddleware)
    layers = _layers(app)
    assert "ExceptionTelemetryMiddleware" not in layers
    assert "AppBodyLimitMiddleware" not in layers
    assert layers.index("GZipMiddleware") < layers.index("RequestMiddleware")
    assert layers.index("RequestMiddleware") < layers.index("DirectDispatch")
    # With native telemetry on, its layer stays.
    traced = create_app(Settings(model_dir=tmp_path, native_telemetry=True))
    assert "ExceptionTelemetryMiddleware" in _layers(traced)
