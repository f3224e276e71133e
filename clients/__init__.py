"""Chorus clients: the HTTP client, the battery controller and the simulator (`clients.sim`).

`from clients import ChorusClient, AsyncChorusClient, BatteryController` is the public entry point
(the `client` extra: httpx and numpy). The names are resolved on first use, so importing the
simulator alone never imports httpx.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from clients.client import AsyncChorusClient, ChorusClient
    from clients.controller import BatteryController, ControllerConfig, Decision
    from clients.errors import (
        AuthError,
        BadRequestError,
        ChorusError,
        ChorusTimeoutError,
        InvalidResponseError,
        NotFoundError,
        UnavailableError,
    )
    from clients.retry import NO_RETRY, RetryPolicy

_EXPORTS = {
    "ChorusClient": "clients.client",
    "AsyncChorusClient": "clients.client",
    "BatteryController": "clients.controller",
    "ControllerConfig": "clients.controller",
    "Decision": "clients.controller",
    "ChorusError": "clients.errors",
    "AuthError": "clients.errors",
    "BadRequestError": "clients.errors",
    "ChorusTimeoutError": "clients.errors",
    "InvalidResponseError": "clients.errors",
    "NotFoundError": "clients.errors",
    "UnavailableError": "clients.errors",
    "NO_RETRY": "clients.retry",
    "RetryPolicy": "clients.retry",
}
__all__ = [
    "NO_RETRY",
    "AsyncChorusClient",
    "AuthError",
    "BadRequestError",
    "BatteryController",
    "ChorusClient",
    "ChorusError",
    "ChorusTimeoutError",
    "ControllerConfig",
    "Decision",
    "InvalidResponseError",
    "NotFoundError",
    "RetryPolicy",
    "UnavailableError",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'clients' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
