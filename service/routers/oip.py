"""The Open Inference Protocol (KServe v2) REST API, as its specification and OpenAPI file say.

Every route of the protocol's REST API: server metadata (``GET /v2``, also ``/v2/``), server
live and ready, and model metadata, ready and infer, each by name alone or by name and version
(``/versions/{version}``; a bundle serves one version, its manifest's, and any other is a 404).
What the bodies hold, the binary tensor data extension included, is the v2 codec's
(`service.protocols.v2`). Errors are the protocol's ``{"error": "<message>"}``, with 400 for a bad
request (`service.errors.error_response`); ``tests/service/test_oip_conformance.py`` checks all of
it
against the specification's OpenAPI file and drives it with a standard client.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from starlette.responses import JSONResponse, Response

from service.auth import require_inference_key
from service.dataplane import DataPlane
from service.deps import DataPlaneDep, RegistryDep, authorised
from service.openapi import request_body, responses
from service.protocols import v2
from service.routing import DirectRoute
from service.runtime import EnsembleRuntime

inference = APIRouter(prefix="/v2", tags=["v2"], route_class=DirectRoute)
"""The hot routes: they check the key and validate the body themselves (see `DirectRoute`)."""
router = APIRouter(prefix="/v2", tags=["v2"])
INFERENCE = [Depends(require_inference_key)]

INFER = "/v2/models/{name}/infer"
"""The endpoint label of both infer routes in the request metrics."""
BINARY_MEDIA_TYPE = "application/octet-stream"
_NOT_READY: dict[int | str, dict[str, Any]] = {
    503: {"model": v2.ServerReady, "description": "Some bundle is not serving."}
}


@router.get("", response_model=v2.ServerMetadata)
async def server_metadata() -> dict[str, Any]:
    """The server's name, version and protocol extensions."""
    return v2.server_metadata()


# The specification's OpenAPI file writes the path with a slash; clients use both.
router.add_api_route("/", server_metadata, methods=["GET"], include_in_schema=False)


@router.get("/health/live", response_model=v2.ServerLive)
async def server_live() -> dict[str, bool]:
    """The server is up."""
    return {"live": True}


@router.get("/health/ready", response_model=v2.ServerReady, responses=_NOT_READY)
async def server_ready(registry: RegistryDep) -> JSONResponse:
    """Every bundle in the repository is serving (200) or not (503); see ``GET /readyz``."""
    return JSONResponse({"ready": registry.ready}, status_code=200 if registry.ready else 503)


@router.get(
    "/models/{name}",
    dependencies=INFERENCE,
    response_model=v2.ModelMetadata,
)
async def model_metadata(name: str, request: Request, dataplane: DataPlaneDep) -> dict[str, Any]:
    """Name, versions, platform and the input/output tensors of one model."""
    return v2.model_metadata(_model(request, dataplane, name).manifest)


@router.get(
    "/models/{name}/versions/{version}",
    dependencies=INFERENCE,
    response_model=v2.ModelMetadata,
)
async def model_version_metadata(
    name: str, version: str, request: Request, dataplane: DataPlaneDep
) -> dict[str, Any]:
    """The metadata of one version of a model (404 for a version it does not serve)."""
    return v2.model_metadata(_model(request, dataplane, name, version).manifest)


@router.get(
    "/models/{name}/ready",
    dependencies=INFERENCE,
    response_model=v2.ModelReady,
)
async def model_ready(name: str, request: Request, dataplane: DataPlaneDep) -> dict[str, Any]:
    """200 with ``ready: true`` for a loaded model; unknown models are 404."""
    return {"name": name, "ready": _model(request, dataplane, name).ready}


@router.get(
    "/models/{name}/versions/{version}/ready",
    dependencies=INFERENCE,
    response_model=v2.ModelReady,
)
async def model_version_ready(
    name: str, version: str, request: Request, dataplane: DataPlaneDep
) -> dict[str, Any]:
    """Whether one version of a model is ready (404 for a version it does not serve)."""
    return {"name": name, "ready": _model(request, dataplane, name, version).ready}


def _model(
    request: Request, dataplane: DataPlane, name: str, version: str | None = None
) -> EnsembleRuntime:
    """The runtime serving ``name`` (and ``version``, when the path names one); labels metrics."""
    runtime = dataplane.model(name)
    if version is not None:
        v2.check_version(runtime.manifest, version)
    request.state.model = name
    return runtime


_INFER_DOCS: dict[str, Any] = {
    "openapi_extra": request_body(v2.InferRequest, binary=True),
    "responses": responses(v2.InferResponse, binary=True),
    "response_class": Response,
}


@inference.post("/models/{name}/infer", **_INFER_DOCS)
async def infer(request: Request, name: str) -> Response:
    """Run the ensemble on an ``observation`` tensor (JSON, or binary tensor data extension)."""
    return await _infer(request, name, None)


@inference.post("/models/{name}/versions/{version}/infer", **_INFER_DOCS)
async def model_version_infer(request: Request, name: str, version: str) -> Response:
    """``infer`` on one version of a model (404 for a version it does not serve)."""
    return await _infer(request, name, version)


async def _infer(request: Request, name: str, version: str | None) -> Response:
    """Both infer routes: key check, lookup, the v2 codec and the data plane."""
    serving = authorised(request)
    runtime = _model(request, serving.dataplane, name, version)
    settings = serving.settings
    parsed = v2.parse_infer(
        await request.body(),
        request.headers.get(v2.HEADER_LENGTH),
        runtime.manifest,
        settings.default_strategy,
        settings.max_batch,
    )
    request.state.strategy = parsed.call.strategy
    prediction = await serving.dataplane.infer(runtime, parsed.call, endpoint=INFER)
    answer = v2.render_infer(prediction, runtime.manifest, parsed)
    if answer.header_length is None:
        return Response(answer.body, media_type="application/json")
    return Response(
        answer.body,
        media_type=BINARY_MEDIA_TYPE,
        headers={v2.HEADER_LENGTH: str(answer.header_length)},
    )
