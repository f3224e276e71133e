"""One pure-ASGI middleware around every request: request id, body limit, metrics, access log, 500s.

`service.app` adds it with ``app.add_middleware`` before anything else, so it is the innermost of
the user middleware: it sees every route (the inference routes too) and what a deployment adds
afterwards (CORS, GZip, tracing) wraps it.

Pure ASGI rather than ``BaseHTTPMiddleware`` because it sits on the hot path: it adds a header and
a few counters without re-wrapping the request or the response.

* **Request id**: a valid incoming ``X-Request-ID`` is kept, otherwise one is generated; it is
  echoed in the response and tags every log line written while serving the request.
* **Body limit**: a ``Content-Length`` above the limit is answered 413 without reading the body; a
  chunked body is counted as it arrives and cut off at the limit.
* **Metrics**: ``chorus_requests_total`` and ``chorus_request_duration_seconds``, skipping the
  health and metrics endpoints. Routes put the model and strategy they served in ``request.state``.
* **Errors**: an exception no handler answered is logged with its traceback and becomes a JSON 500
  carrying the request id (before FastAPI's outer ``ServerErrorMiddleware`` would see it).
"""

from __future__ import annotations

import logging
import os
import re
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from service import metrics
from service.errors import BODY_TOO_LARGE, ServiceError, error_response, internal_error_response
from service.log import request_id_var

logger = logging.getLogger("service.access")

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

REQUEST_ID_HEADER = b"x-request-id"
_VALID_REQUEST_ID = re.compile(rb"^[A-Za-z0-9._:-]{1,128}$")
UNMETERED_PATHS = frozenset(
    {"/healthz", "/readyz", "/metrics", "/v2/health/live", "/v2/health/ready"}
)
"""Probes and scrapes: not counted in the request metrics (they would drown the real traffic)."""


class RequestMiddleware:
    """See the module docstring."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        max_body_bytes: int,
        access_log: bool,
        metric_buffer: metrics.MetricBuffer,
    ) -> None:
        """Wrap ``app``.

        Args:
            app: The application (the middleware stack below this one).
            max_body_bytes: Largest request body accepted.
            access_log: Log one line per request.
            metric_buffer: Where the request metrics are recorded (the app's).
        """
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.access_log = access_log
        self.metric_buffer = metric_buffer

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        request_id = _request_id(scope)
        token = request_id_var.set(request_id)
        header = (REQUEST_ID_HEADER, request_id.encode())
        status = 0  # of the response once it started; 0 before
        complete = False  # whether the whole response has been sent

        # One wrapper each around send and receive (they run twice per request).
        async def send_with_id(message: Message) -> None:
            nonlocal status, complete
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [*message.get("headers", ()), header]
            else:
                complete = not message.get("more_body", False)
            await send(message)

        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    raise ServiceError(413, BODY_TOO_LARGE, self._too_large())
            return message

        try:
            declared = _content_length(scope)
            if declared is not None and declared > self.max_body_bytes:
                refusal = error_response(413, BODY_TOO_LARGE, self._too_large(), path=scope["path"])
                await _reply(refusal, send_with_id)
                return
            await self.app(scope, limited_receive, send_with_id)
        except Exception:
            logger.exception("unhandled error", extra={"path": scope.get("path")})
            if complete:
                return  # the client has its whole answer; failing afterwards is ours to log
            if status:
                raise  # the client already has a status line; the server will drop the connection
            await _reply(internal_error_response(scope["path"]), send_with_id)
        finally:
            self._record(scope, status or 500, time.perf_counter() - started)
            request_id_var.reset(token)

    def _too_large(self) -> str:
        return (
            f"request body exceeds the limit of {self.max_body_bytes} bytes (CHORUS_MAX_BODY_BYTES)"
        )

    def _record(self, scope: Scope, status: int, duration_s: float) -> None:
        path = scope.get("path", "")
        if path not in UNMETERED_PATHS:
            route = scope.get("route")
            endpoint = getattr(route, "path", "unmatched")
            state = scope.get("state") or {}
            model, strategy = state.get("model", ""), state.get("strategy", "")
            buffer = self.metric_buffer
            buffer.inc(metrics.requests_counter(model, strategy, endpoint, str(status)))
            buffer.observe(metrics.request_duration(endpoint), duration_s)
        if self.access_log and logger.isEnabledFor(logging.INFO):
            logger.info(
                "request",
                extra={
                    "method": scope.get("method"),
                    "path": path,
                    "status": status,
                    "duration_ms": round(duration_s * 1e3, 3),
                },
            )


def _request_id(scope: Scope) -> str:
    for name, value in scope.get("headers", ()):
        if name == REQUEST_ID_HEADER and _VALID_REQUEST_ID.match(value):
            return str(value.decode())
    return os.urandom(16).hex()  # 128 random bits, like uuid4().hex at a third of the cost


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


async def _reply(response: Any, send: Send) -> None:
    """Send a complete Starlette response through the raw ASGI ``send``."""
    await response({"type": "http"}, _no_body, send)


async def _no_body() -> Message:
    return {"type": "http.disconnect"}
