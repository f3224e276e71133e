"""Chorus clients: the HTTP client, the battery controller and the simulator (`clients.sim`).

`from clients import ChorusClient, AsyncChorusClient, BatteryController` is the public entry point
(`chorus-ensembles-client`: httpx and numpy). The names are resolved on first use, so importing the
simulator alone never imports httpx. `clients.__version__` is the installed distribution's:
`chorus-ensembles-client` (packaging/client/), which ships these modules, or where only the main
distribution was installed (before the two were split), `chorus-ensembles`; both have one version.
"""

from __future__ import annotations

import importlib
from importlib import metadata
from typing import TYPE_CHECKING, Any

# Not `service.version`, which the clients may not import (a client install has no service).
_DISTRIBUTIONS = ("chorus-ensembles-client", "chorus-ensembles")


def _installed_version() -> str:
    for distribution in _DISTRIBUTIONS:
        try:
            return metadata.version(distribution)
        except metadata.PackageNotFoundError:
            continue
    return "0+unknown"  # a checkout that was never installed


__version__ = _installed_version()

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
        ResponseTooLargeError,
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
    "ResponseTooLargeError": "clients.errors",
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
    "ResponseTooLargeError",
    "RetryPolicy",
    "UnavailableError",
    "__version__",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'clients' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
