"""The v1 API (design §3): act on one observation or a batch, list and describe models, reload.

The act routes are thin: key check, model lookup, the v1 codec (`service.protocols.v1`) and the
data plane (`service.dataplane`).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from bundles.manifest import BundleError
from service.auth import require_admin_key, require_inference_key
from service.deps import DataPlaneDep, RegistryDep, authorised
from service.errors import BUNDLE_REFUSED, UNKNOWN_MODEL, ServiceError
from service.openapi import request_body, responses
from service.protocols import v1
from service.registry import UnknownModelError
from service.routing import DirectRoute
from service.runtime import EnsembleRuntime

inference = APIRouter(prefix="/v1", tags=["v1"], route_class=DirectRoute)
"""The hot routes: they check the key and validate the body themselves (see `DirectRoute`)."""
router = APIRouter(prefix="/v1", tags=["v1"])
# Per-route dependencies rather than nested routers: nested routers lose their prefix in the
# route template that labels the request metrics.
INFERENCE = [Depends(require_inference_key)]
ADMIN = [Depends(require_admin_key)]

ACT = "/v1/models/{name}/act"
ACT_BATCH = "/v1/models/{name}/act/batch"
JSON = "application/json"


@inference.post(
    "/models/{name}/act",
    openapi_extra=request_body(v1.ActRequest),
    responses=responses(v1.ActResponse),
    response_class=Response,
)
async def act(request: Request, name: str) -> Response:
    """One observation → the ensemble action, its diversity and the member weights."""
    return await _act(request, name, batch=False)


@inference.post(
    "/models/{name}/act/batch",
    openapi_extra=request_body(v1.ActBatchRequest),
    responses=responses(v1.ActBatchResponse),
    response_class=Response,
)
async def act_batch(request: Request, name: str) -> Response:
    """A batch of observations → one action, diversity and weight row per observation."""
    return await _act(request, name, batch=True)


async def _act(request: Request, name: str, *, batch: bool) -> Response:
    """Both act routes: key check, lookup, the v1 codec and the data plane."""
    serving = authorised(request)
    runtime = serving.dataplane.model(name)
    request.state.model = name
    settings = serving.settings
    call = v1.parse_act(
        await request.body(),
        runtime.manifest,
        settings.default_strategy,
        batch=batch,
        max_batch=settings.max_batch if batch else 1,
    )
    request.state.strategy = call.strategy
    prediction = await serving.dataplane.infer(runtime, call, endpoint=ACT_BATCH if batch else ACT)
    render = v1.render_batch if batch else v1.render_act
    return Response(render(prediction, runtime.manifest, call.members), media_type=JSON)


@router.get("/models", dependencies=INFERENCE, response_model=v1.ModelList)
async def list_models(registry: RegistryDep) -> dict[str, Any]:
    """Every loaded bundle, with its version, members and strategies."""
    return {"models": [_summary(runtime) for runtime in registry.runtimes()]}


@router.get("/models/{name}", dependencies=INFERENCE, response_model=v1.ModelDescription)
async def describe_model(name: str, request: Request, dataplane: DataPlaneDep) -> dict[str, Any]:
    """One bundle's manifest and the strategies it supports."""
    runtime = dataplane.model(name)
    request.state.model = name
    manifest = runtime.manifest
    return {
        **_summary(runtime),
        "manifest": manifest.model_dump(mode="json"),
        "inputs": manifest.inputs.model_dump(mode="json"),
    }


@router.post("/models/{name}/reload", dependencies=ADMIN, response_model=v1.ReloadResponse)
async def reload_model(name: str, request: Request, registry: RegistryDep) -> dict[str, Any]:
    """Load the bundle afresh from disk and swap it in; a refused bundle leaves the old serving."""
    request.state.model = name if name in registry.names() else ""
    try:
        manifest = await run_in_threadpool(registry.reload, name)
    except UnknownModelError as exc:
        raise ServiceError(404, UNKNOWN_MODEL, f"no bundle directory named {name!r}") from exc
    except BundleError as exc:
        serving = registry.names()
        kept = "the previous version keeps serving" if name in serving else "nothing is serving it"
        raise ServiceError(422, BUNDLE_REFUSED, f"bundle {name!r} refused: {exc}; {kept}") from exc
    request.state.model = name
    return {"model": {"name": manifest.name, "version": manifest.version}, "reloaded": True}


def _summary(runtime: EnsembleRuntime) -> dict[str, Any]:
    manifest = runtime.manifest
    return {
        "name": manifest.name,
        "version": manifest.version,
        "members": manifest.n_members,
        "stochastic": manifest.stochastic,
        "obs_dim": manifest.obs_dim,
        "action_dim": manifest.action_dim,
        "default_strategy": manifest.default_strategy,
        "strategies": list(manifest.strategies),
        "ready": runtime.ready,
    }
