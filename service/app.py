"""`create_app(settings)`: the FastAPI application, its routers, middleware and lifespan.

Three layers (design §1): the routers (`service.routers`) translate HTTP to calls and back, the
protocol codecs (`service.protocols.v1`, `.v2`) turn bodies into validated calls and predictions
into bytes, and the data plane (`service.dataplane.DataPlane`) runs the calls. The lifespan
creates the data plane, loads the model repository (off the event loop) and, with
``settings.watch``, polls it for changed bundles; it closes the data plane on shutdown. Nothing is
created at import time, so every test builds its own app.

`service.middleware.RequestMiddleware` and `service.routing.DirectDispatch` (which serves the
inference routes without FastAPI's router and per-route wrappers) are added as ordinary
middleware, the innermost, so middleware a deployment adds with ``app.add_middleware`` applies to
every route.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from starlette.types import ASGIApp

from service import metrics
from service.auth import Authenticator
from service.dataplane import DataPlane
from service.deps import Serving
from service.errors import install_error_handlers
from service.log import configure_logging
from service.middleware import RequestMiddleware
from service.openapi import install_openapi, operation_id
from service.registry import Registry, RegistryEvents
from service.routers import health, models, oip
from service.routing import DirectDispatch
from service.settings import Settings
from service.version import version

logger = logging.getLogger(__name__)

FRAMEWORK_LAYERS = {
    "telemetry": ("fastapi.telemetry._asgi", "ExceptionTelemetryMiddleware"),
    "body_limit": ("fastapi._body_limit", "AppBodyLimitMiddleware"),
}
"""FastAPI's own per-request layers that `ChorusAPI` unlinks when idle: (module, class) each.

Private modules of the FastAPI pinned in pyproject.toml (``fastapi<0.169``); older versions have
neither. Should one move, the layer just stays in the stack (correct, a little slower) and
tests/service/test_framework_seams.py fails, naming the module."""


def _framework_layer(key: str) -> type[Any] | None:
    module, name = FRAMEWORK_LAYERS[key]
    try:
        layer: type[Any] = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):  # pragma: no cover - depends on the installed FastAPI
        return None
    return layer


TELEMETRY_OFF: Any = {"tracing": False, "metrics": False, "logs": False}
"""FastAPI's native telemetry switched off (``Settings.native_telemetry`` false)."""


class ChorusAPI(FastAPI):
    """FastAPI without the framework layers that only forward requests in Chorus's configuration.

    FastAPI wraps every request in an exception-telemetry layer and an app-wide body-limit layer,
    outside the user middleware. With native telemetry off the first only re-raises, and with no
    ``max_body_size`` the second only forwards (``RequestMiddleware`` enforces
    ``CHORUS_MAX_BODY_BYTES``), yet both cost a call per request on the inference hot path; they
    are unlinked from the built stack. Middleware added with ``app.add_middleware`` is untouched
    and still wraps every route.
    """

    native_telemetry: bool = False

    def build_middleware_stack(self) -> ASGIApp:
        stack = super().build_middleware_stack()
        needed = {"telemetry": self.native_telemetry, "body_limit": self.max_body_size is not None}
        idle = tuple(
            layer
            for key, is_needed in needed.items()
            if not is_needed and (layer := _framework_layer(key)) is not None
        )
        parent: Any = None
        node: Any = stack
        while node is not self.router and hasattr(node, "app"):
            if isinstance(node, idle):
                if parent is None:
                    stack = node.app
                else:
                    parent.app = node.app
            else:
                parent = node
            node = node.app
        return stack


def create_app(settings: Settings) -> FastAPI:
    """Build the Chorus service for ``settings``."""
    authenticator = Authenticator(settings.api_keys, settings.admin_keys)
    # The request metrics of this app, shared by the request middleware and the data plane.
    metric_buffer = metrics.MetricBuffer()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        registry = Registry(
            settings.model_dir,
            threads=settings.inference_threads,
            events=RegistryEvents(loaded=metrics.model_loaded, reloaded=metrics.reload_finished),
        )
        dataplane = DataPlane(registry, metric_buffer)
        app.state.serving = Serving(dataplane, settings, authenticator)
        try:
            await asyncio.to_thread(registry.load_all)
            problems = registry.readiness_problems()
            if problems:
                logger.error("not ready", extra={"problems": problems})
            logger.info(
                "serving",
                extra={"model_dir": str(settings.model_dir), "models": registry.names()},
            )
            async with _watching(registry, settings):
                yield
        finally:
            dataplane.close()

    app = ChorusAPI(
        telemetry=None if settings.native_telemetry else TELEMETRY_OFF,
        title="Chorus",
        version=version(),
        summary="Serve ensembles of RL home-battery controllers.",
        lifespan=lifespan,
        generate_unique_id_function=operation_id,
    )
    app.native_telemetry = settings.native_telemetry
    app.state.authenticator = authenticator
    app.state.metric_buffer = metric_buffer
    install_error_handlers(app)
    # Added first, so they are the innermost user middleware (dispatch inside the request
    # middleware): what a deployment adds later with `app.add_middleware` wraps both.
    app.add_middleware(DirectDispatch, routes=[*models.inference.routes, *oip.inference.routes])
    app.add_middleware(
        RequestMiddleware,
        max_body_bytes=settings.max_body_bytes,
        access_log=settings.access_log,
        metric_buffer=metric_buffer,
        get_routes=lambda: app.router.routes,
    )
    # The inference routes first: the router tries routes in order, and they carry the traffic.
    routers = [models.inference, oip.inference, health.router, models.router, oip.router]
    for router in routers:
        app.include_router(router)
    install_openapi(app, routers, inference_needs_key=authenticator.inference_needs_key)
    return app


def app_from_environment() -> FastAPI:
    """Uvicorn factory (``service.app:app_from_environment``): settings from ``CHORUS_*``.

    ``chorus serve`` writes its options into the environment and points every worker here, so one
    worker or many build the same app.
    """
    settings = Settings()
    configure_logging(settings.log_level)
    return create_app(settings)


@contextlib.asynccontextmanager
async def _watching(registry: Registry, settings: Settings) -> AsyncIterator[None]:
    """With ``settings.watch``, poll the repository in the background while the body runs."""
    if not settings.watch:
        yield
        return
    watcher = asyncio.create_task(_watch(registry, settings))
    try:
        yield
    finally:
        watcher.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await watcher


async def _watch(registry: Registry, settings: Settings) -> None:
    """Poll the repository every ``watch_interval_s`` and hot-reload changed bundles."""
    while True:
        await asyncio.sleep(settings.watch_interval_s)
        try:
            await asyncio.to_thread(registry.poll)
        except Exception:  # a failed poll must not end watching; the next one may succeed
            logger.exception("watch poll failed")
