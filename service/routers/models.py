"""The v1 API (design §3): act on one observation or a batch, list and describe models, reload."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from service.auth import require_admin_key, require_inference_key
from service.bundle import BundleError
from service.deps import RegistryDep, authorised
from service.errors import BUNDLE_REFUSED, UNKNOWN_MODEL, ChorusError
from service.payloads import (
    InferenceRequest,
    dumps,
    parse_act,
    parse_json_object,
    render_act,
    render_batch,
)
from service.registry import UnknownModelError
from service.routing import DirectRoute
from service.runtime import EnsembleRuntime, Prediction
from service.schemas import (
    ActBatchRequest,
    ActBatchResponse,
    ActRequest,
    ActResponse,
    request_body,
    responses,
)
from service.serving import lookup, predict

inference = APIRouter(prefix="/v1", tags=["v1"], route_class=DirectRoute)
"""The hot routes: they check the key and validate the body themselves (see `DirectRoute`)."""
router = APIRouter(prefix="/v1", tags=["v1"])
# Per-route dependencies rather than nested routers: nested routers lose their prefix in the
# route template that labels the request metrics.
INFERENCE = [Depends(require_inference_key)]
ADMIN = [Depends(require_admin_key)]

ACT = "/v1/models/{name}/act"
ACT_BATCH = "/v1/models/{name}/act/batch"


@inference.post(
    "/models/{name}/act",
    openapi_extra=request_body(ActRequest),
    responses=responses(ActResponse),
    response_class=Response,
)
async def act(request: Request, name: str) -> Response:
    """One observation → the ensemble action, its diversity and the member weights."""
    runtime, call, prediction = await _predict_v1(request, name, batch=False)
    return _json(render_act(prediction, runtime.manifest, call.members))


@inference.post(
    "/models/{name}/act/batch",
    openapi_extra=request_body(ActBatchRequest),
    responses=responses(ActBatchResponse),
    response_class=Response,
)
async def act_batch(request: Request, name: str) -> Response:
    """A batch of observations → one action, diversity and weight row per observation."""
    runtime, call, prediction = await _predict_v1(request, name, batch=True)
    return _json(render_batch(prediction, runtime.manifest, call.members))


async def _predict_v1(
    request: Request, name: str, *, batch: bool
) -> tuple[EnsembleRuntime, InferenceRequest, Prediction]:
    """Key check, model lookup, body validation and prediction: shared by both v1 act routes."""
    serving = authorised(request)
    runtime = lookup(serving.registry, name, request)
    payload = parse_json_object(await request.body())
    settings = serving.settings
    call = parse_act(
        payload,
        runtime.manifest,
        settings.default_strategy,
        batch=batch,
        max_batch=settings.max_batch if batch else 1,
    )
    prediction = await predict(runtime, call, request, ACT_BATCH if batch else ACT)
    return runtime, call, prediction


@router.get("/models", dependencies=INFERENCE)
async def list_models(registry: RegistryDep) -> dict[str, Any]:
    """Every loaded bundle, with its version, members and strategies."""
    return {"models": [_summary(runtime) for runtime in registry.runtimes()]}


@router.get("/models/{name}", dependencies=INFERENCE)
async def describe_model(name: str, request: Request, registry: RegistryDep) -> dict[str, Any]:
    """One bundle's manifest and the strategies it supports."""
    runtime = lookup(registry, name, request)
    return {**_summary(runtime), "manifest": runtime.manifest.model_dump(mode="json")}


@router.post("/models/{name}/reload", dependencies=ADMIN)
async def reload_model(name: str, request: Request, registry: RegistryDep) -> dict[str, Any]:
    """Load the bundle afresh from disk and swap it in; a refused bundle leaves the old serving."""
    request.state.model = name if name in registry.names() else ""
    try:
        manifest = await run_in_threadpool(registry.reload, name)
    except UnknownModelError as exc:
        raise ChorusError(404, UNKNOWN_MODEL, f"no bundle directory named {name!r}") from exc
    except BundleError as exc:
        serving = registry.names()
        kept = "the previous version keeps serving" if name in serving else "nothing is serving it"
        raise ChorusError(422, BUNDLE_REFUSED, f"bundle {name!r} refused: {exc}; {kept}") from exc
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


def _json(body: dict[str, Any]) -> Response:
    return Response(dumps(body), media_type="application/json")
