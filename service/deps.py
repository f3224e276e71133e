"""FastAPI dependencies, as `Annotated` aliases so route signatures read as domain words."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request

from service.auth import Authenticator
from service.registry import Registry
from service.settings import Settings


@dataclass(frozen=True)
class Serving:
    """What an inference route needs: built once in `create_app`, handed out per request."""

    registry: Registry
    settings: Settings
    authenticator: Authenticator


# `async def`: FastAPI runs plain `def` dependencies in a worker thread, a costly hop per request.
async def get_registry(request: Request) -> Registry:
    """The app's model registry (created in `create_app`, loaded in the lifespan)."""
    registry: Registry = request.app.state.registry
    return registry


async def get_settings(request: Request) -> Settings:
    """The settings the app was created with."""
    settings: Settings = request.app.state.settings
    return settings


async def authorised_serving(request: Request) -> Serving:
    """Check the inference key and hand out the serving context, as one dependency.

    The hot routes take this single dependency instead of three (key check, registry, settings):
    FastAPI's per-dependency resolution is a measurable share of a sub-millisecond request.
    """
    serving: Serving = request.app.state.serving
    serving.authenticator.check_inference(request.headers.get("authorization"))
    return serving


RegistryDep = Annotated[Registry, Depends(get_registry)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
InferenceDep = Annotated[Serving, Depends(authorised_serving)]
