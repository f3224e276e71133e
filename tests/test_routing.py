"""`service.routing` and `service.schemas`: inference routes served from the request middleware
answer exactly as through the FastAPI router, stay documented, and refuse what they cannot
honour."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi import APIRouter, Depends, FastAPI, Request
from starlette.responses import Response

from service.app import ChorusApp, create_app
from service.middleware import RequestMiddleware
from service.routing import DirectRoute, DirectRoutes
from service.schemas import ActBatchResponse, ActResponse, InferResponse
from service.settings import Settings

pytest_plugins = ["tests.service_fixtures"]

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


def _without_direct_routes(app: ChorusApp) -> ChorusApp:
    """The same app with every request left to FastAPI (its middleware stack and router)."""
    assert isinstance(app.request_middleware, RequestMiddleware)
    app.request_middleware.direct = DirectRoutes(())
    return app


async def _answers(app: FastAPI) -> list[httpx.Response]:
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            return [await http.request(method.upper(), path, **kw) for path, method, kw in CALLS]


def test_direct_dispatch_answers_exactly_as_the_router(model_repo: Path) -> None:
    settings = Settings(model_dir=model_repo, access_log=False)
    direct = asyncio.run(_answers(create_app(settings)))
    routed = asyncio.run(_answers(_without_direct_routes(create_app(settings))))
    for (path, method, _), fast, slow in zip(CALLS, direct, routed, strict=True):
        assert (fast.status_code, fast.content) == (slow.status_code, slow.content), (method, path)
        assert fast.headers["content-type"] == slow.headers["content-type"]
        assert len(fast.headers["x-request-id"]) == 32
    assert [r.status_code for r in direct] == [200, 200, 200, 200, 404, 400, 405]


def test_responses_match_their_documented_schemas(model_repo: Path) -> None:
    answers = asyncio.run(_answers(create_app(Settings(model_dir=model_repo, access_log=False))))
    ActResponse.model_validate(answers[0].json())
    ActResponse.model_validate(answers[1].json())
    ActBatchResponse.model_validate(answers[2].json())
    InferResponse.model_validate(answers[3].json())


def test_openapi_documents_the_inference_bodies(model_repo: Path) -> None:
    document = create_app(Settings(model_dir=model_repo)).openapi()
    schemas = document["components"]["schemas"]
    for model in ("ActRequest", "ActBatchRequest", "InferRequest", "InferInput", "ActResponse"):
        assert model in schemas, model
    expected = {
        "/v1/models/{name}/act": "ActRequest",
        "/v1/models/{name}/act/batch": "ActBatchRequest",
        "/v2/models/{name}/infer": "InferRequest",
    }
    for path, model in expected.items():
        operation = document["paths"][path]["post"]
        body = operation["requestBody"]["content"]["application/json"]["schema"]
        assert body == {"$ref": f"#/components/schemas/{model}"}
        assert [p["name"] for p in operation["parameters"]] == ["name"]
        assert "200" in operation["responses"] and "4XX" in operation["responses"]
    infer_body = document["paths"]["/v2/models/{name}/infer"]["post"]["requestBody"]["content"]
    assert "application/octet-stream" in infer_body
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


def test_direct_routes_match_method_and_path_and_fill_the_scope() -> None:
    router = APIRouter(prefix="/v9", route_class=DirectRoute)

    @router.post("/things/{name}/go")
    async def go(request: Request, name: str) -> Response:
        return Response(name)

    routes = DirectRoutes([*router.routes, *APIRouter().routes])
    scope: dict[str, Any] = {"type": "http", "method": "POST", "path": "/v9/things/a b/go"}
    route = routes.match(scope)
    assert route is router.routes[0]
    assert scope["path_params"] == {"name": "a b"} and scope["route"] is route
    assert routes.match({"type": "http", "method": "GET", "path": "/v9/things/a/go"}) is None
    assert routes.match({"type": "http", "method": "POST", "path": "/v9/things/a"}) is None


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
