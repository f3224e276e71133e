"""`create_app(settings)`: the FastAPI application, its routers, middleware and lifespan.

The lifespan loads the model repository (off the event loop) and, with ``settings.watch``, polls it
for changed bundles. Nothing is created at import time, so every test builds its own app.

The app is a :class:`ChorusApp`: a FastAPI whose own request middleware (request id, body limit,
metrics, JSON 500s) runs *outside* FastAPI's middleware stack rather than inside it, so that the
inference routes it serves directly (`service.routing`) skip FastAPI's error, telemetry and
body-limit wrappers, which duplicate what it does (FastAPI 0.168's telemetry middleware looks up the
OpenTelemetry providers on every request). Every other request continues into FastAPI as usual.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from service import metrics
from service.auth import Authenticator
from service.deps import Serving
from service.errors import install_error_handlers
from service.log import configure_logging
from service.middleware import Receive, RequestMiddleware, Scope, Send
from service.registry import Registry, RegistryEvents
from service.routers import health, models, oip
from service.routing import DirectRoutes
from service.schemas import install_request_schemas
from service.settings import Settings

logger = logging.getLogger(__name__)

API_VERSION = "0.1.0"


class ChorusApp(FastAPI):
    """FastAPI with :class:`service.middleware.RequestMiddleware` around its middleware stack."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.request_middleware: RequestMiddleware | None = None

    def wrap_requests(self, **options: Any) -> None:
        """Serve every HTTP request through a ``RequestMiddleware(**options)`` around FastAPI."""
        self.request_middleware = RequestMiddleware(self._fastapi, **options)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        middleware = self.request_middleware
        if middleware is None or scope["type"] != "http":
            await super().__call__(scope, receive, send)
            return
        scope["app"] = self  # what Starlette sets, for the routes served before it runs
        await middleware(scope, receive, send)

    async def _fastapi(self, scope: Scope, receive: Receive, send: Send) -> None:
        await super().__call__(scope, receive, send)


def create_app(settings: Settings) -> ChorusApp:
    """Build the Chorus service for ``settings``."""
    registry = Registry(
        settings.model_dir,
        threads=settings.inference_threads,
        events=RegistryEvents(loaded=metrics.model_loaded, reloaded=metrics.reload_finished),
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await asyncio.to_thread(registry.load_all)
        problems = registry.readiness_problems()
        if problems:
            logger.error("not ready", extra={"problems": problems})
        logger.info(
            "serving",
            extra={"model_dir": str(settings.model_dir), "models": registry.names()},
        )
        watcher = asyncio.create_task(_watch(registry, settings)) if settings.watch else None
        try:
            yield
        finally:
            if watcher is not None:
                watcher.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await watcher

    app = ChorusApp(
        title="Chorus",
        version=API_VERSION,
        summary="Serve ensembles of RL home-battery controllers.",
        lifespan=lifespan,
    )
    authenticator = Authenticator(settings.api_keys, settings.admin_keys)
    app.state.settings = settings
    app.state.registry = registry
    app.state.authenticator = authenticator
    app.state.serving = Serving(registry, settings, authenticator)
    install_error_handlers(app)
    app.wrap_requests(
        max_body_bytes=settings.max_body_bytes,
        access_log=settings.access_log,
        direct=DirectRoutes([*models.inference.routes, *oip.inference.routes]),
    )
    # The inference routes first: the router tries routes in order, and they carry the traffic.
    app.include_router(models.inference)
    app.include_router(oip.inference)
    app.include_router(health.router)
    app.include_router(models.router)
    app.include_router(oip.router)
    install_request_schemas(app)
    return app


def app_from_environment() -> FastAPI:
    """Uvicorn factory (``service.app:app_from_environment``): settings from ``CHORUS_*``.

    ``chorus serve`` writes its options into the environment and points every worker here, so one
    worker or many build the same app.
    """
    settings = Settings()
    configure_logging(settings.log_level)
    return create_app(settings)


async def _watch(registry: Registry, settings: Settings) -> None:
    """Poll the repository every ``watch_interval_s`` and hot-reload changed bundles."""
    while True:
        await asyncio.sleep(settings.watch_interval_s)
        try:
            await asyncio.to_thread(registry.poll)
        except Exception:  # a failed poll must not end watching; the next one may succeed
            logger.exception("watch poll failed")
