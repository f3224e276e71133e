"""Liveness, readiness and the Prometheus scrape endpoint; open to all, never metered."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from pydantic import BaseModel, Field
from starlette.responses import JSONResponse, Response

from service import metrics
from service.deps import RegistryDep
from service.registry import REPOSITORY

router = APIRouter(tags=["health"])


class Liveness(BaseModel):
    """Answer of ``GET /healthz``."""

    status: str = Field(description="Always 'alive'.")


class Readiness(BaseModel):
    """Answer of ``GET /readyz`` (200 when ready, 503 when not; docs/design.md §3).

    Open to all, so it names bundles only: why a bundle was refused (paths, file contents,
    hashes) is in the server log ("bundle refused"), never here; the versions are in ``/v1/models``.
    """

    ready: bool
    models: list[str] = Field(description="The bundles serving now.")
    problems: list[str] = Field(
        description="Why not ready: each bundle directory that serves nothing, by name."
    )


_PROMETHEUS_TEXT: dict[int | str, dict[str, Any]] = {
    200: {"description": "The Prometheus text format.", "content": {"text/plain": {}}}
}
_NOT_READY: dict[int | str, dict[str, Any]] = {
    503: {"model": Readiness, "description": "Some bundle directory serves nothing."}
}


@router.get("/healthz", response_model=Liveness)
async def healthz() -> dict[str, str]:
    """The process is up and answering."""
    return {"status": "alive"}


@router.get("/readyz", response_model=Readiness, responses=_NOT_READY)
async def readyz(registry: RegistryDep) -> JSONResponse:
    """200 when every bundle directory of the repository serves a version; 503 naming those
    that serve nothing otherwise. A refused update of a serving bundle keeps it ready."""
    failures, models = registry.failures(), registry.names()
    if REPOSITORY in failures:
        problems = ["the model repository does not exist; the server log names it"]
    else:
        problems = [f"{name}: refused; the server log has the reason" for name in sorted(failures)]
    if not models and not problems:
        problems = ["no bundles in the model repository; pass --model-dir / CHORUS_MODEL_DIR"]
    body = {"ready": not problems, "models": models, "problems": problems}
    return JSONResponse(body, status_code=200 if not problems else 503)


@router.get("/metrics", response_class=Response, responses=_PROMETHEUS_TEXT)
async def prometheus_metrics(request: Request) -> Response:
    """Every metric of the server (all its workers) in the Prometheus text format."""
    request.app.state.metric_buffer.flush()  # this worker's last requests (`metrics.MetricBuffer`)
    body, content_type = metrics.exposition()
    return Response(body, media_type=content_type)
