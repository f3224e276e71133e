"""One pure-ASGI middleware around every request: request id, body limit and codings, HEAD, metrics,
access log, 500s.

`service.app` adds it with ``app.add_middleware`` before anything else, so it is the innermost of
the user middleware: it sees every route (the inference routes too) and what a deployment adds
afterwards (CORS, GZip, tracing) wraps it.

Pure ASGI rather than ``BaseHTTPMiddleware`` because it sits on the hot path: it adds a header and
a few counters without re-wrapping the request or the response.

* **Request id**: a valid incoming ``X-Request-ID`` is kept, otherwise one is generated; it is
  echoed in the response and tags every log line written while serving the request.
* **Body limit**: a ``Content-Length`` above the limit is answered 413 without reading the body; a
  chunked body is counted as it arrives and cut off at the limit.
* **Body codings**: a ``Content-Encoding`` of gzip or deflate is decoded as the body arrives, the
  decoded body bounded by the same limit (413; `service.content_coding`); another coding is a 415
  naming it, with ``Accept-Encoding``. A ``Transfer-Encoding`` other than ``chunked`` is a 501
  (the parser would pass a compressed body on as if it were plain).
* **HEAD**: served wherever a ``GET`` route matches, as that ``GET`` without its body (FastAPI's
  routes take no ``HEAD`` of their own); elsewhere the router's 405 stands.
* **Metrics**: ``chorus_requests_total`` and ``chorus_request_duration_seconds``, skipping the
  health and metrics endpoints. Routes put the model and strategy they served in ``request.state``.
* **Errors**: an exception no handler answered is logged with its traceback and becomes a JSON 500
  carrying the request id (before FastAPI's outer ``ServerErrorMiddleware`` would see it). A client
  that left before its request was read is no error of ours: counted as 499
  (:data:`CLIENT_CLOSED_REQUEST`), logged at info without a traceback.
"""

from __future__ import annotations

import logging
import os
import re
import time
from collections.abc import Awaitable, Callable, MutableMapping, Sequence
from typing import Any

from starlette.requests import ClientDisconnect
from starlette.responses import Response
from starlette.routing import BaseRoute, Match

from service import content_coding, metrics
from service.errors import (
    BODY_TOO_LARGE,
    INVALID_CONTENT_ENCODING,
    UNSUPPORTED_CONTENT_ENCODING,
    UNSUPPORTED_TRANSFER_CODING,
    ServiceError,
    error_response,
    internal_error_response,
)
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
CLIENT_CLOSED_REQUEST = 499
"""The status recorded (``chorus_requests_total``, the access log) for a request whose client left
before sending all of it: nginx's "client closed request". Nothing is sent; it is the client's
doing, so it counts as a 4xx, never as a server error."""


class RequestMiddleware:
    """See the module docstring."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        max_body_bytes: int,
        access_log: bool,
        metric_buffer: metrics.MetricBuffer,
        get_routes: Callable[[], Sequence[BaseRoute]] = tuple,
    ) -> None:
        """Wrap ``app``.

        Args:
            app: The application (the middleware stack below this one).
            max_body_bytes: Largest request body accepted (encoded, and again decoded).
            access_log: Log one line per request.
            metric_buffer: Where the request metrics are recorded (the app's).
            get_routes: The app's routes (for ``HEAD``: served where a ``GET`` route matches).
        """
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.access_log = access_log
        self.metric_buffer = metric_buffer
        self.get_routes = get_routes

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
        head_only = scope["method"] == "HEAD"

        # One wrapper each around send and receive (they run twice per request).
        async def send_with_id(message: Message) -> None:
            nonlocal status, complete
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [*message.get("headers", ()), header]
            else:
                complete = not message.get("more_body", False)
                if head_only:  # the GET answer's head, Content-Length included, and no body
                    message = {**message, "body": b""}
            await send(message)

        received = 0
        body_complete = False
        disconnected = False  # the client left before its whole body arrived

        async def limited_receive() -> Message:
            nonlocal received, body_complete, disconnected
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                body_complete = not message.get("more_body", False)
                if received > self.max_body_bytes:
                    raise ServiceError(413, BODY_TOO_LARGE, self._too_large())
            elif message["type"] == "http.disconnect":
                disconnected = not body_complete
            return message

        try:
            declared, transfer_codings, content_codings = _body_headers(scope)
            refusal: Response | None = None
            codings: list[str] = []
            if declared is not None and declared > self.max_body_bytes:
                refusal = error_response(413, BODY_TOO_LARGE, self._too_large(), path=scope["path"])
            elif transfer_codings or content_codings:
                refusal, codings = _check_codings(scope["path"], transfer_codings, content_codings)
            if refusal is not None:
                await _reply(refusal, send_with_id)
                return
            inner_scope: Scope = scope
            inner_receive: Receive = limited_receive
            if codings:
                inner_scope, inner_receive = self._decoding(scope, codings, limited_receive)
            if head_only and self._get_matches(scope):
                inner_scope = {**inner_scope, "method": "GET"}
            await self.app(inner_scope, inner_receive, send_with_id)
        except Exception as exc:
            if disconnected or isinstance(exc, ClientDisconnect):
                # The client left before sending its whole request (or sent bytes the parser
                # refused, which uvicorn answered itself): nothing to answer, nothing of ours
                # failed.
                status = status or CLIENT_CLOSED_REQUEST
                logger.info(
                    "client disconnected before its request was read",
                    extra={"path": scope.get("path")},
                )
                return
            logger.exception("unhandled error", extra={"path": scope.get("path")})
            if complete:
                return  # the client has its whole answer; failing afterwards is ours to log
            if status:
                raise  # the client already has a status line; the server will drop the connection
            await _reply(internal_error_response(scope["path"]), send_with_id)
        finally:
            if not status and disconnected:
                status = CLIENT_CLOSED_REQUEST
            self._record(scope, status or 500, time.perf_counter() - started)
            request_id_var.reset(token)

    def _decoding(
        self, scope: Scope, codings: list[str], receive: Receive
    ) -> tuple[Scope, Receive]:
        """The scope and ``receive`` an encoded body is decoded through, bounded like any body."""
        decoder = content_coding.BodyDecoder(codings, self.max_body_bytes)

        async def decoding_receive() -> Message:
            message = await receive()
            if message["type"] == "http.request":
                try:
                    body = decoder.feed(message.get("body", b""))
                    if not message.get("more_body", False):
                        decoder.finish()
                except content_coding.DecodedTooLarge as exc:
                    raise ServiceError(
                        413, BODY_TOO_LARGE, f"{exc} (CHORUS_MAX_BODY_BYTES)"
                    ) from None
                except content_coding.InvalidCoding as exc:
                    raise ServiceError(400, INVALID_CONTENT_ENCODING, str(exc)) from None
                message = {**message, "body": body}
            return message

        # The app sees the decoded body: the encoded one's length and coding no longer apply.
        encoded_only = (b"content-encoding", b"content-length")
        headers = [(n, v) for n, v in scope["headers"] if n not in encoded_only]
        return {**scope, "headers": headers}, decoding_receive

    def _get_matches(self, scope: Scope) -> bool:
        """Whether a ``GET`` route serves this ``HEAD`` request's path (then it is served so)."""
        probe = {**scope, "method": "GET"}
        return any(route.matches(probe)[0] is Match.FULL for route in self.get_routes())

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


_BODY_HEADERS = frozenset({b"content-length", b"transfer-encoding", b"content-encoding"})


def _body_headers(scope: Scope) -> tuple[int | None, list[bytes], list[bytes]]:
    """``Content-Length`` (None if absent or unreadable), and the ``Transfer-Encoding`` and
    ``Content-Encoding`` values: the headers that say how the body is framed and encoded, read in
    one pass over the headers (on the hot path: one set lookup per other header)."""
    length: int | None = None
    transfer: list[bytes] = []
    content: list[bytes] = []
    for name, value in scope.get("headers", ()):
        if name not in _BODY_HEADERS:
            continue
        if name == b"content-length":
            if length is None and value.isdigit():  # the parser refuses other values before us
                length = int(value)
        elif name == b"transfer-encoding":
            transfer.append(value)
        else:
            content.append(value)
    return length, transfer, content


def _check_codings(
    path: str, transfer_codings: list[bytes], content_codings: list[bytes]
) -> tuple[Response | None, list[str]]:
    """The refusal of a body's codings, if any, and else the content codings to undo."""
    for value in transfer_codings:
        if any(coding.strip().lower() != b"chunked" for coding in value.split(b",")):
            # uvicorn's parser reads the chunked framing and leaves the rest to the app; a body
            # still compressed inside it would be read as if it were not.
            message = (
                f"Transfer-Encoding {value.decode('latin-1')!r} is not supported; only chunked is"
            )
            headers = {"Connection": "close"}
            return error_response(501, UNSUPPORTED_TRANSFER_CODING, message, headers, path=path), []
    try:
        return None, content_coding.parse_codings(content_codings)
    except content_coding.UnsupportedCoding as exc:
        headers = {"Accept-Encoding": content_coding.SUPPORTED}
        return error_response(415, UNSUPPORTED_CONTENT_ENCODING, str(exc), headers, path=path), []


async def _reply(response: Any, send: Send) -> None:
    """Send a complete Starlette response through the raw ASGI ``send``."""
    await response({"type": "http"}, _no_body, send)


async def _no_body() -> Message:
    return {"type": "http.disconnect"}
