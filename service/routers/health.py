"""Liveness, readiness and the Prometheus scrape endpoint; open to all, never metered."""

from __future__ import annotations

from fastapi import APIRouter
from starlette.responses import JSONResponse, Response

from service import metrics
from service.deps import RegistryDep

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    """The process is up and answering."""
    return {"status": "alive"}


@router.get("/readyz")
async def readyz(registry: RegistryDep) -> JSONResponse:
    """200 when every bundle in the repository is loaded; 503 naming what is missing otherwise."""
    problems = registry.readiness_problems()
    body = {"ready": not problems, "models": registry.names(), "problems": problems}
    return JSONResponse(body, status_code=200 if not problems else 503)


@router.get("/metrics")
async def prometheus_metrics() -> Response:
    """Every metric of the server (all its workers) in the Prometheus text format."""
    body, content_type = metrics.exposition()
    return Response(body, media_type=content_type)
