"""`DirectRoute`: a FastAPI route for the inference hot path, documented but not resolved per call.

FastAPI resolves dependencies, parses parameters and validates the return value on every request,
through per-route wrappers; for a sub-millisecond inference call that machinery costs more than
the model (measured in ``benchmarks/serve.py``). A ``DirectRoute`` is still an ``APIRoute``, so
FastAPI documents it in OpenAPI from its signature, ``openapi_extra`` and ``responses``, and the
app's router matches it like any other route, under the whole middleware stack (what a user adds
with ``app.add_middleware`` applies to it). But the ASGI app the router hands a matched request to
is a plain one that awaits ``endpoint(request, **path_params)`` and sends the finished
:class:`Response`: none of FastAPI's per-route wrappers run. This is FastAPI's documented
extension point for custom route classes (``route_class``).
"""

from __future__ import annotations

from collections.abc import Coroutine
from typing import Any, Protocol

from fastapi import Request
from fastapi.routing import APIRoute
from starlette.responses import Response
from starlette.types import Receive, Scope, Send

from service.errors import ServiceError


class DirectEndpoint(Protocol):
    """``async def endpoint(request, **path_params) -> Response``."""

    def __call__(self, request: Request, /, **path_params: Any) -> Coroutine[Any, Any, Response]:
        """Answer one request."""
        ...


class DirectRoute(APIRoute):
    """An ``APIRoute`` whose endpoint is awaited as ``endpoint(request, **path_params)``.

    The endpoint validates its own body and checks its own credentials, and must return a
    :class:`Response`. Declaring dependencies on such a route is refused at startup, because they
    would be documented but never run.
    """

    def __init__(self, path: str, endpoint: DirectEndpoint, **kwargs: Any) -> None:
        super().__init__(path, endpoint, **kwargs)
        if self.dependant.dependencies:
            raise TypeError(
                f"DirectRoute {path} declares dependencies; they would never run. Call the check "
                "from the endpoint instead."
            )
        self.app = self.serve  # in place of APIRoute's request_response(handler) wrapper

    async def serve(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Answer a request the router matched to this route.

        :class:`ServiceError` becomes its JSON answer here, as the app's exception handler would
        render it; anything else propagates to the middleware (`service.middleware`: a logged JSON
        500).
        """
        endpoint: DirectEndpoint = self.endpoint
        try:
            response = await endpoint(Request(scope, receive, send), **scope["path_params"])
        except ServiceError as exc:
            response = exc.response()
        await response(scope, receive, send)
