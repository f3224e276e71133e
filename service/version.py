"""The name and version of the installed distribution: one place for ``chorus --version``, the
OpenAPI document and the Open Inference Protocol's server metadata."""

from __future__ import annotations

from importlib import metadata

DISTRIBUTION = "chorus-ensembles"
SERVER_NAME = "chorus"
"""The server's name where a protocol asks for one (OIP server metadata)."""
UNKNOWN_VERSION = "0+unknown"
"""Reported when the code runs from a checkout that was never installed (no metadata)."""


def version() -> str:
    """The installed version of :data:`DISTRIBUTION` (``pyproject.toml``'s ``version``)."""
    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        return UNKNOWN_VERSION
