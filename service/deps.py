"""What routes get from the app: the serving context, as FastAPI dependencies (`Annotated`
aliases, so route signatures read as domain words) and as the inference routes' own key check."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request

from service.auth import Authenticator
from service.dataplane import DataPlane
from service.registry import Registry
from service.settings import Settings


@dataclass(frozen=True)
class Serving:
    """What a route needs: built in the app's lifespan, handed out per request."""

    dataplane: DataPlane
    settings: Settings
    authenticator: Authenticator


def serving(request: Request) -> Serving:
    """The serving context of the app answering ``request``."""
    found: Serving = request.app.state.serving
    return found


# `async def`: FastAPI runs plain `def` dependencies in a worker thread, a costly hop per request.
async def get_registry(request: Request) -> Registry:
    """The app's model registry (created and loaded in the lifespan)."""
    return serving(request).dataplane.registry


async def get_dataplane(request: Request) -> DataPlane:
    """The app's data plane (created in the lifespan)."""
    return serving(request).dataplane


def authorised(request: Request) -> Serving:
    """Check the inference key and hand out the serving context.

    Called by the inference endpoints themselves (they are `service.routing.DirectRoute` s, which
    resolve no dependencies): FastAPI's per-request dependency resolution costs more than the model.
    """
    context = serving(request)
    if context.authenticator.inference_needs_key:  # skip parsing the headers when open
        context.authenticator.check_inference(request.headers.get("authorization"))
    return context


RegistryDep = Annotated[Registry, Depends(get_registry)]
DataPlaneDep = Annotated[DataPlane, Depends(get_dataplane)]
