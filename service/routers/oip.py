"""The Open Inference Protocol (KServe v2) REST subset, so standard inference clients work.

Implemented: server live/ready, model metadata, model ready and infer, for the un-versioned paths.
What the bodies hold, the binary tensor data extension included, is the v2 codec's
(`service.protocols.v2`); errors use the service-wide ``{"error": {"code", "message"}}`` body.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from starlette.responses import JSONResponse, Response

from service.auth import require_inference_key
from service.deps import DataPlaneDep, RegistryDep, authorised
from service.openapi import request_body, responses
from service.protocols import v2
from service.routing import DirectRoute

inference = APIRouter(prefix="/v2", tags=["v2"], route_class=DirectRoute)
"""The hot route: it checks the key and validates the body itself (see `DirectRoute`)."""
router = APIRouter(prefix="/v2", tags=["v2"])
INFERENCE = [Depends(require_inference_key)]

INFER = "/v2/models/{name}/infer"
BINARY_MEDIA_TYPE = "application/octet-stream"


@router.get("/health/live")
async def server_live() -> dict[str, bool]:
    """The server is up."""
    return {"live": True}


@router.get("/health/ready")
async def server_ready(registry: RegistryDep) -> JSONResponse:
    """Every bundle is loaded (200) or not (503)."""
    return JSONResponse({"ready": registry.ready}, status_code=200 if registry.ready else 503)


@router.get("/models/{name}", dependencies=INFERENCE)
async def model_metadata(name: str, request: Request, dataplane: DataPlaneDep) -> dict[str, Any]:
    """Name, versions, platform and the input/output tensors of one model."""
    manifest = dataplane.model(name).manifest
    request.state.model = name
    return v2.model_metadata(manifest)


@router.get("/models/{name}/ready", dependencies=INFERENCE)
async def model_ready(name: str, request: Request, dataplane: DataPlaneDep) -> dict[str, Any]:
    """200 with ``ready: true`` for a loaded model; unknown models are 404."""
    runtime = dataplane.model(name)
    request.state.model = name
    return {"name": name, "ready": runtime.ready}


@inference.post(
    "/models/{name}/infer",
    openapi_extra=request_body(v2.InferRequest, binary=True),
    responses=responses(v2.InferResponse),
    response_class=Response,
)
async def infer(request: Request, name: str) -> Response:
    """Run the ensemble on an ``observation`` tensor (JSON, or binary tensor data extension)."""
    serving = authorised(request)
    runtime = serving.dataplane.model(name)
    request.state.model = name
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
