"""`DirectRoute`: a FastAPI route for the inference hot path, documented but not resolved per call.

FastAPI resolves dependencies, parses parameters and validates the return value on every request,
through per-route wrappers; for a sub-millisecond inference call that machinery costs more than
the model (measured in ``benchmarks/serve.py``). A ``DirectRoute`` is still an ``APIRoute``, so
FastAPI documents it in OpenAPI from its signature, ``openapi_extra`` and ``responses``; but it is
served by awaiting ``endpoint(request, **path_params)`` and sending the finished
:class:`Response`, with none of FastAPI's per-route wrappers. :class:`DirectDispatch`, the
innermost user middleware, matches and serves these routes before FastAPI's router, so every
middleware added with ``app.add_middleware`` still applies to them.
"""

from __future__ import annotations

from collections.abc import Coroutine, Iterable
from typing import Any, Protocol

from fastapi import Request
from fastapi.routing import APIRoute
from starlette.exceptions import HTTPException
from starlette.responses import Response
from starlette.routing import BaseRoute, get_route_path
from starlette.types import ASGIApp, Receive, Scope, Send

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

    async def handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        """What the router calls on a match: :meth:`serve`, in place of ``APIRoute.handle``,
        which would run the endpoint through FastAPI's request handler (the route context that
        ``include_router`` records in the scope carries one)."""
        if self.methods and scope["method"] not in self.methods:
            raise HTTPException(status_code=405, headers={"Allow": ", ".join(self.methods)})
        await self.serve(scope, receive, send)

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
            response = exc.response(scope["path"])
        await response(scope, receive, send)


class DirectDispatch:
    """Pure-ASGI middleware serving the :class:`DirectRoute` s among ``routes`` itself.

    `service.app` adds it first, so it is the innermost user middleware: everything a deployment
    adds with ``app.add_middleware`` (and `service.middleware.RequestMiddleware`) wraps it, while
    the requests it matches skip FastAPI's router and its exception middleware, whose per-request
    telemetry bookkeeping (``fastapi.telemetry``: provider lookups on every routed request) cost
    more than the whole endpoint (measured: 145 µs CPU per /act request with it skipped, 243
    without). Requests it does not match continue to FastAPI as usual.
    """

    def __init__(self, app: ASGIApp, *, routes: Iterable[BaseRoute]) -> None:
        self.app = app
        self._routes = tuple(route for route in routes if isinstance(route, DirectRoute))

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        route = self.match(scope) if scope["type"] == "http" else None
        if route is None:
            await self.app(scope, receive, send)
        else:
            await route.serve(scope, receive, send)

    def match(self, scope: Scope) -> DirectRoute | None:
        """The route serving this HTTP request, or ``None`` to leave it to FastAPI.

        On a match the scope gets what the router would have set: ``route``, ``endpoint`` and
        ``path_params``.
        """
        path = get_route_path(scope)
        method = scope["method"]
        for route in self._routes:
            if route.methods is not None and method not in route.methods:
                continue
            matched = route.path_regex.match(path)
            if matched is not None:
                scope["route"] = route
                scope["endpoint"] = route.endpoint
                scope["path_params"] = {
                    key: route.param_convertors[key].convert(value)
                    for key, value in matched.groupdict().items()
                }
                return route
        return None
