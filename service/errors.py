"""The one HTTP error type and its handler, rendering every error in its protocol's shape.

Routes raise :class:`ServiceError`; FastAPI's own validation errors, unknown paths (404) and wrong
methods (405) are rendered the same way, and anything unexpected becomes a 500 whose message
points at the request id in the logs (the exception itself is logged, never sent).

Two shapes, chosen by the request's path (:func:`error_response`): ``{"error": {"code",
"message"}}`` everywhere, except under ``/v2``, where the Open Inference Protocol says
``{"error": "<message>"}`` and standard clients read exactly that, and where a client mistake that
is a 422 elsewhere is a 400 (the protocol's status for a bad request). Both carry the
machine-readable code in the ``Chorus-Error-Code`` header.
"""

from __future__ import annotations

import json
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from service.log import request_id_var

# Machine-readable codes (the `code` field); the HTTP status says who is at fault.
INVALID_JSON = "invalid_json"
INVALID_REQUEST = "invalid_request"
UNKNOWN_MODEL = "unknown_model"
UNKNOWN_VERSION = "unknown_version"
UNKNOWN_STRATEGY = "unknown_strategy"
UNSUPPORTED_STRATEGY = "unsupported_strategy"
INVALID_PARAMS = "invalid_params"
NON_FINITE_OUTPUT = "non_finite_output"
BODY_TOO_LARGE = "body_too_large"
BATCH_TOO_LARGE = "batch_too_large"
UNAUTHORIZED = "unauthorized"
FORBIDDEN = "forbidden"
NOT_FOUND = "not_found"
METHOD_NOT_ALLOWED = "method_not_allowed"
BUNDLE_REFUSED = "bundle_refused"
MODEL_ERROR = "model_error"
"""503: the served bundle failed to answer (a graph run failed or gave a wrongly shaped output)."""
INTERNAL_ERROR = "internal_error"
INVALID_HTTP = "invalid_http"
"""A request the HTTP parser could not read (uvicorn answers 400 and closes the connection)."""
UNSUPPORTED_CONTENT_ENCODING = "unsupported_content_encoding"
INVALID_CONTENT_ENCODING = "invalid_content_encoding"
UNSUPPORTED_TRANSFER_CODING = "unsupported_transfer_coding"

_FRAMEWORK_CODES = {404: NOT_FOUND, 405: METHOD_NOT_ALLOWED, 413: BODY_TOO_LARGE}

ERROR_CODE_HEADER = "Chorus-Error-Code"
"""Response header carrying the machine-readable code (the OIP error body has no field for it)."""
OIP_PREFIX = "/v2"
"""Paths of the Open Inference Protocol, whose errors take its shape."""
UNPROCESSABLE = 422
OIP_BAD_REQUEST = 400


class ServiceError(Exception):
    """A request that cannot be served, with the status, code and message to answer it with."""

    def __init__(
        self, status: int, code: str, message: str, *, headers: dict[str, str] | None = None
    ) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.headers = headers or {}

    def response(self, path: str) -> Response:
        """The JSON answer to this error for a request to ``path``."""
        return error_response(self.status, self.code, self.message, self.headers, path=path)


def is_oip(path: str) -> bool:
    """Whether ``path`` is an Open Inference Protocol route (``/v2`` or below it)."""
    return path == OIP_PREFIX or path.startswith(OIP_PREFIX + "/")


def error_response(
    status: int,
    code: str,
    message: str,
    headers: dict[str, str] | None = None,
    *,
    path: str = "",
) -> Response:
    """The JSON error answer to a request for ``path``, in that protocol's shape (module doc)."""
    payload: dict[str, Any]
    if is_oip(path):
        status = OIP_BAD_REQUEST if status == UNPROCESSABLE else status
        payload = {"error": message}
    else:
        payload = {"error": {"code": code, "message": message}}
    body = json.dumps(payload, ensure_ascii=False).encode()
    headers = {**(headers or {}), ERROR_CODE_HEADER: code}
    return Response(body, status_code=status, media_type="application/json", headers=headers)


async def _chorus_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, ServiceError)
    return exc.response(request.url.path)


async def _validation_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    first = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
    where = ".".join(str(p) for p in first.get("loc", ()) if p != "body") or "request"
    message = f"{where}: {first.get('msg', 'invalid')}"
    return error_response(UNPROCESSABLE, INVALID_REQUEST, message, path=request.url.path)


async def _http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    code = _FRAMEWORK_CODES.get(exc.status_code, INVALID_REQUEST)
    if exc.status_code == 404:
        message = f"no route {request.method} {request.url.path}"
    elif exc.status_code == 405:
        message = f"method {request.method} is not allowed on {request.url.path}"
    else:
        message = str(exc.detail)
    headers = dict(exc.headers or {})
    return error_response(exc.status_code, code, message, headers, path=request.url.path)


def internal_error_response(path: str) -> Response:
    """The 500 answer for an unexpected exception (logged by the caller, never sent)."""
    request_id = request_id_var.get() or "unknown"
    message = f"internal error; the server log has details (request id {request_id})"
    return error_response(500, INTERNAL_ERROR, message, path=path)


def install_error_handlers(app: FastAPI) -> None:
    """Answer every error raised while serving ``app`` in the one JSON shape."""
    app.add_exception_handler(ServiceError, _chorus_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    # An unexpected exception inside FastAPI reaches its ServerErrorMiddleware, which sends this
    # answer and re-raises to service.middleware (around FastAPI), which logs it.
    app.add_exception_handler(Exception, _unexpected_error)


async def _unexpected_error(request: Request, exc: Exception) -> Response:
    return internal_error_response(request.url.path)
