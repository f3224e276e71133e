"""The places Chorus reaches into FastAPI's and uvicorn's own code, checked against what is
installed: each test fails naming the module that moved, so an upgrade past the upper bounds in
pyproject.toml says what to rework instead of silently serving slower or unbounded.

- `service.app.ChorusAPI` unlinks FastAPI's exception-telemetry and body-limit layers, found by
  class in FastAPI's private modules (`service.app.FRAMEWORK_LAYERS`).
- `service.http_limits.GuardedHttpToolsProtocol` subclasses uvicorn's httptools protocol and
  overrides its parser callbacks and its 400 answer.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

import pytest
from fastapi.middleware.asyncexitstack import AsyncExitStackMiddleware
from starlette.middleware.errors import ServerErrorMiddleware
from starlette.middleware.exceptions import ExceptionMiddleware

from service.app import FRAMEWORK_LAYERS, create_app
from service.middleware import RequestMiddleware
from service.routing import DirectDispatch
from service.settings import Settings


@pytest.mark.parametrize("key", sorted(FRAMEWORK_LAYERS))
def test_fastapis_private_layers_are_where_service_app_looks(key: str) -> None:
    module_name, class_name = FRAMEWORK_LAYERS[key]
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        pytest.fail(
            f"FastAPI moved {module_name} ({exc}); update service.app.FRAMEWORK_LAYERS and the "
            "fastapi bound in pyproject.toml"
        )
    assert hasattr(module, class_name), f"{module_name} no longer defines {class_name}"


def _stack(app: Any) -> list[type]:
    """The classes of the built middleware stack, outermost first, down to the router."""
    node = app.build_middleware_stack()
    layers = []
    while node is not app.router:
        layers.append(type(node))
        node = node.app
    return layers


def test_the_built_stack_holds_only_the_layers_chorus_needs() -> None:
    # Fails naming any layer a new FastAPI adds, or one `ChorusAPI` no longer unlinks.
    expected = [
        ServerErrorMiddleware,
        RequestMiddleware,
        DirectDispatch,
        ExceptionMiddleware,
        AsyncExitStackMiddleware,
    ]
    layers = _stack(create_app(Settings()))
    assert layers == expected, [f"{c.__module__}.{c.__qualname__}" for c in layers]


def test_native_telemetry_keeps_fastapis_telemetry_layer() -> None:
    module_name, class_name = FRAMEWORK_LAYERS["telemetry"]
    layers = _stack(create_app(Settings(native_telemetry=True)))
    assert any(c.__module__ == module_name and c.__name__ == class_name for c in layers)


UVICORN_MODULE = "uvicorn.protocols.http.httptools_impl"
OVERRIDDEN = (
    "connection_made",
    "connection_lost",
    "data_received",
    "on_message_begin",
    "on_headers_complete",
    "on_message_complete",
    "on_response_complete",
    "send_400_response",
)
"""Methods of uvicorn's `HttpToolsProtocol` that `GuardedHttpToolsProtocol` overrides."""


def test_uvicorns_httptools_protocol_has_what_http_limits_overrides() -> None:
    try:
        module = importlib.import_module(UVICORN_MODULE)
    except ImportError as exc:
        pytest.fail(f"uvicorn moved {UVICORN_MODULE} ({exc}); rework service/http_limits.py")
    base = getattr(module, "HttpToolsProtocol", None)
    assert base is not None, f"{UVICORN_MODULE} no longer defines HttpToolsProtocol"
    assert 408 in module.STATUS_LINE and 431 in module.STATUS_LINE
    from service.http_limits import GuardedHttpToolsProtocol

    for name in OVERRIDDEN:
        ours, theirs = getattr(GuardedHttpToolsProtocol, name), getattr(base, name, None)
        assert theirs is not None, f"{UVICORN_MODULE}.HttpToolsProtocol.{name} is gone"
        assert ours is not theirs, f"service.http_limits no longer overrides {name}"
        assert list(inspect.signature(ours).parameters) == list(
            inspect.signature(theirs).parameters
        ), f"{UVICORN_MODULE}.HttpToolsProtocol.{name} changed its signature"
    # Instance attributes http_limits reads (set in uvicorn's code, so looked up in its source);
    # their behaviour is checked on a real server by test_slow_clients.py and test_http_edges.py.
    source = inspect.getsource(module)
    for attribute in ("cycle", "transport", "headers", "loop", "app", "server_state"):
        assert f"self.{attribute} =" in source, f"{UVICORN_MODULE} no longer sets self.{attribute}"
