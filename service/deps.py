"""FastAPI dependencies (`Annotated` aliases, so route signatures read as domain words) and the
inference routes' own key check."""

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


def authorised(request: Request) -> Serving:
    """Check the inference key and hand out the serving context.

    Called by the inference endpoints themselves (they are `service.routing.DirectRoute` s, which
    resolve no dependencies): FastAPI's per-request dependency resolution costs more than the model.
    """
    serving: Serving = request.app.state.serving
    if serving.authenticator.inference_needs_key:  # skip parsing the headers when open
        serving.authenticator.check_inference(request.headers.get("authorization"))
    return serving


RegistryDep = Annotated[Registry, Depends(get_registry)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
