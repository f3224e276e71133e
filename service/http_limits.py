"""Bounded request heads and deadlines for slow clients: the HTTP protocol `chorus serve` runs.

uvicorn's httptools protocol, the fast C parser `chorus serve` uses, buffers a request head of any
size (llhttp sets no limit, so a 48 MB header stalls the worker for seconds) and arms no timer until
a first response is sent: a connection that sends nothing, half a request line or half a body
holds its descriptor until the client leaves, and enough of them exhaust the descriptor limit.
`GuardedHttpToolsProtocol` is that protocol with three bounds (settings ``max_header_bytes``,
``max_headers``, ``request_timeout_s``):

- the head (request line and headers) is counted on the raw bytes *before* the parser buffers
  them; a head longer than ``max_header_bytes`` gets 431 and the connection is closed;
- a head with more than ``max_headers`` headers gets 431 (the byte bound already caps its memory);
- each request must arrive whole within ``request_timeout_s`` of the moment the server starts
  waiting for it (the connection opened, or the previous response was sent); otherwise 408 (or a
  plain close if nothing of it arrived). Idle keep-alive connections still close after uvicorn's
  ``timeout_keep_alive``, which the server's processing time never counts against.

Bytes the parser refuses (a malformed request line, header or chunk size) get uvicorn's 400, here
in the service's JSON error shape with ``Chorus-Error-Code: invalid_http`` (uvicorn's own is
text/plain); every answer given here carries that header.

This module reaches into uvicorn's httptools protocol (pinned in pyproject.toml;
tests/service/test_framework_seams.py names what moved if it does): uvicorn has no public hook
for a head bound or a request deadline, and these must act before the ASGI app sees a request.

Per request this adds a length comparison per received chunk and one timer, as uvicorn's own
keep-alive timer does. Select it by import string (``--http service.http_limits:…``), which also
survives the pickling of uvicorn's config into worker processes.
"""

from __future__ import annotations

import asyncio
import json
from dataclasses import dataclass
from functools import cache
from typing import Any

from starlette.types import Receive, Scope, Send
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

from service.errors import ERROR_CODE_HEADER, INVALID_HTTP
from service.settings import Settings

HEADERS_TOO_LARGE = "headers_too_large"
REQUEST_TIMEOUT = "request_timeout"
"""Machine-readable ``error.code`` of the two answers given here, as in :mod:`service.errors`."""


@dataclass(frozen=True)
class ConnectionLimits:
    """The bounds one server applies to every connection (see the module docstring)."""

    max_header_bytes: int
    max_headers: int
    request_timeout_s: float

    @classmethod
    def from_settings(cls, settings: Settings) -> ConnectionLimits:
        return cls(settings.max_header_bytes, settings.max_headers, settings.request_timeout_s)


@cache
def environment_limits() -> ConnectionLimits:
    """This worker's limits, from its ``CHORUS_*`` variables (read at the first connection)."""
    return ConnectionLimits.from_settings(Settings())


def error_body(code: str, message: str) -> bytes:
    """The service's error shape, ``{"error": {"code", "message"}}``."""
    return json.dumps({"error": {"code": code, "message": message}}).encode()


def error_head(code: str, body: bytes) -> list[tuple[bytes, bytes]]:
    """Headers of an error answer that also ends the connection."""
    return [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        (ERROR_CODE_HEADER.lower().encode(), code.encode()),
        (b"connection", b"close"),
    ]


class GuardedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with bounded heads and per-request deadlines."""

    def __init__(self, *args: Any, limits: ConnectionLimits | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.limits = environment_limits() if limits is None else limits
        self.head_bytes = 0
        """Bytes of the current request's head received so far (while ``in_head``)."""
        self.in_head = True
        """Between the end of a request (or the connection's start) and the end of the next head."""
        self.partial = False
        """Part of a request has arrived and the rest has not."""
        self.request_timer: asyncio.TimerHandle | None = None

    # --- deadlines ------------------------------------------------------------------------------

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self.partial = True

    def on_message_complete(self) -> None:
        super().on_message_complete()
        self.partial, self.in_head, self.head_bytes = False, True, 0
        self._disarm()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        # The clock for the next request starts now; unless a deadline still runs for a request
        # whose body had not arrived when the app answered it.
        if self.request_timer is None and not self.transport.is_closing():
            self._arm()

    def _arm(self) -> None:
        self.request_timer = self.loop.call_later(
            self.limits.request_timeout_s, self._request_timed_out
        )

    def _disarm(self) -> None:
        if self.request_timer is not None:
            self.request_timer.cancel()
            self.request_timer = None

    def _request_timed_out(self) -> None:
        self.request_timer = None
        cycle = self.cycle
        if self.transport.is_closing():
            return
        if cycle is not None and not cycle.response_complete and not cycle.more_body:
            # A pipelined request, received whole, is being served: its response re-arms us.
            return
        responding = cycle is not None and cycle.response_started and not cycle.response_complete
        if self.partial and not responding:
            message = f"request not received within {self.limits.request_timeout_s:g} s"
            self._answer_and_close(408, REQUEST_TIMEOUT, message)
        else:
            self.transport.close()

    # --- bounded heads --------------------------------------------------------------------------

    def data_received(self, data: bytes) -> None:
        room = self.limits.max_header_bytes - self.head_bytes
        if not self.in_head or len(data) <= room:
            self.head_bytes += len(data) if self.in_head else 0
            super().data_received(data)
            return
        # Feed only what fits: if the head ends inside it, the rest is body or a next request.
        self.head_bytes += room
        super().data_received(data[:room])
        if self.transport.is_closing():
            return
        if self.in_head:
            message = (
                f"request head exceeds {self.limits.max_header_bytes} bytes "
                "(request line and headers; CHORUS_MAX_HEADER_BYTES)"
            )
            self._answer_and_close(431, HEADERS_TOO_LARGE, message)
            return
        self.data_received(data[room:])

    def on_headers_complete(self) -> None:
        self.in_head = False
        if len(self.headers) <= self.limits.max_headers:
            super().on_headers_complete()
            return
        # uvicorn's own pattern for answers the app must not see (its 503 on limit_concurrency).
        app, self.app = self.app, self._too_many_headers
        try:
            super().on_headers_complete()
        finally:
            self.app = app

    async def _too_many_headers(self, scope: Scope, receive: Receive, send: Send) -> None:
        message = (
            f"request has {len(self.headers)} headers, more than {self.limits.max_headers} "
            "(CHORUS_MAX_HEADERS)"
        )
        body = error_body(HEADERS_TOO_LARGE, message)
        head = error_head(HEADERS_TOO_LARGE, body)
        await send({"type": "http.response.start", "status": 431, "headers": head})
        await send({"type": "http.response.body", "body": body, "more_body": False})

    # --- the parser's own refusals ----------------------------------------------------------------

    def send_400_response(self, msg: str) -> None:
        """uvicorn's answer to bytes the parser refuses, in the service's JSON error shape.

        uvicorn calls this for a malformed request line, header or chunk size, with a fixed
        message, and closes; an app already reading the body sees a disconnect (counted 499 by
        `service.middleware`). The shape is always
        ``{"error": {"code", "message"}}``, even under ``/v2``: the path of an unparsable request
        is not known.
        """
        message = (
            "malformed HTTP request (request line, header or chunked body); uvicorn: "
            + msg.rstrip(".")
        )
        self._answer_and_close(400, INVALID_HTTP, message)

    def _answer_and_close(self, status: int, code: str, message: str) -> None:
        """Write a whole response outside any ASGI cycle, then close (the parser state is lost)."""
        body = error_body(code, message)
        headers = [*self.server_state.default_headers, *error_head(code, body)]
        head = b"".join(name + b": " + value + b"\r\n" for name, value in headers)
        self.transport.write(STATUS_LINE[status] + head + b"\r\n" + body)
        self.transport.close()
