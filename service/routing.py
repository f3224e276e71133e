"""`DirectRoute`: a FastAPI route for the inference hot path, documented but not resolved per call.

FastAPI resolves dependencies, parses parameters and validates the return value on every request;
for a sub-millisecond inference call that machinery costs more than the model (measured in
``benchmarks/serve.py``). A ``DirectRoute`` endpoint instead receives the :class:`Request` and its
path parameters and returns a finished :class:`Response`: the route is still an ``APIRoute``, so
FastAPI matches it, applies the app's exception handlers and documents it in OpenAPI from its
signature, ``openapi_extra`` and ``responses``, while the request itself goes straight to the code.
This is FastAPI's documented extension point for custom route classes (``route_class``).

:class:`DirectRoutes` goes one step further for the request middleware: it matches a request
against the same routes (their own compiled path patterns and methods) and serves it without the
router and per-route wrappers, which together cost about as much again as the endpoint on a
single-observation call. Requests it does not match go through FastAPI as usual.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Coroutine, Iterable, MutableMapping
from typing import Any

from fastapi import Request
from fastapi.routing import APIRoute
from starlette.responses import Response
from starlette.routing import BaseRoute, get_route_path

from service.errors import ChorusError

Scope = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[MutableMapping[str, Any]]]
Send = Callable[[MutableMapping[str, Any]], Awaitable[None]]

DirectEndpoint = Callable[..., Coroutine[Any, Any, Response]]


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

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        """The per-request handler: the endpoint itself, given the path parameters."""
        endpoint = self.endpoint

        async def handler(request: Request) -> Response:
            response: Response = await endpoint(request, **request.path_params)
            return response

        return handler

    async def serve(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Answer a request this route matched (see :meth:`DirectRoutes.match`).

        :class:`ChorusError` becomes its JSON answer here, as the app's exception handler would
        render it; anything else propagates to the request middleware (a logged JSON 500).
        """
        request = Request(scope, receive, send)
        try:
            response = await self.endpoint(request, **scope["path_params"])
        except ChorusError as exc:
            response = exc.response()
        await response(scope, receive, send)


class DirectRoutes:
    """The :class:`DirectRoute` s among some routes, matched without the FastAPI router."""

    def __init__(self, routes: Iterable[BaseRoute]) -> None:
        self._routes = tuple(route for route in routes if isinstance(route, DirectRoute))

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
