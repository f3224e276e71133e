"""What the served model reads, and whether it plans with a context, as a bridge learns it.

A bridge asks the server once at start (``GET /v1/models/{name}``): the observations the bundle
reads (`clients.home.features.ServedInputs`: a home-contract home then needs only those readings)
and whether its manifest has a price planner (the bridge then sends each reading's prices and the
profile's battery, `clients.home.profile.home_context`). A bridge started before its server — a
compose file starting both at once — cannot know yet; `ServedModel.poll` keeps asking, at most
every `retry_seconds` and each ask bounded, so that it plans with the prices once the server
answers instead of serving without them until a restart.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from clients.client import ChorusClient
from clients.errors import ChorusError
from clients.home.features import ServedInputs
from clients.results import ModelInfo

log = logging.getLogger("chorus.bridge")

RETRY_SECONDS = 30.0
"""How often a bridge that could not learn the served model asks again."""
ASK_DEADLINE_SECONDS = 1.0
"""The most one ask may take (readings wait while the bridge asks)."""


@dataclass(frozen=True)
class Served:
    """The served model as the bridge needs it."""

    info: ModelInfo
    """``GET /v1/models/{name}``'s answer."""
    inputs: ServedInputs | None
    """What it reads; None: the description names no usable inputs (every field is needed)."""
    plans: bool
    """Whether it plans with a context (its manifest has a ``price_planner``)."""


def describe(info: ModelInfo) -> Served:
    """`Served` of a model description (unusable ``inputs`` are logged and read as None)."""
    inputs = None
    if info.inputs is not None:
        try:
            inputs = ServedInputs.from_description(info.inputs)
        except ValueError as error:
            log.warning("%s; every reading field is needed", error)
    return Served(info, inputs, isinstance(info.manifest.get("price_planner"), Mapping))


@dataclass
class ServedModel:
    """Asks the server what `model` is until it has an answer (module docstring).

    Args:
        client: the bridge's client.
        model: the bundle's name.
        retry_seconds: the least time between two asks.
        deadline_seconds: the most one ask may take.
        monotonic: the clock the retries are timed by.
    """

    client: ChorusClient
    model: str
    retry_seconds: float = RETRY_SECONDS
    deadline_seconds: float = ASK_DEADLINE_SECONDS
    monotonic: Callable[[], float] = time.monotonic
    _next_ask: float = field(default=float("-inf"), init=False)
    _known: bool = field(default=False, init=False)

    def ask(self) -> Served | None:
        """Ask now: the description, or None when the server cannot say (down, not ready)."""
        self._next_ask = self.monotonic() + self.retry_seconds
        try:
            info = self.client.model(self.model, deadline_seconds=self.deadline_seconds)
        except ChorusError:
            return None
        self._known = True
        return describe(info)

    def poll(self) -> Served | None:
        """The description the first time it is learned — asked only when `retry_seconds` have
        passed since the last ask — and None before and after that."""
        if self._known or self.monotonic() < self._next_ask:
            return None
        return self.ask()
