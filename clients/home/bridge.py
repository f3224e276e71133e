"""The MQTT bridge: a home's readings in, Chorus's setpoint and diversity out (docs/design.md §5.7).

`HomeBridge` is the transport-free half: `handle(payload)` turns one readings message into the
messages to publish. A good reading becomes an observation (`clients.home.features`), goes to the
server through a `BatteryController` (so its deadline, circuit breaker and RBC fallback hold), and
the action becomes a power setpoint (`clients.home.setpoints`). A bad reading (not JSON, larger than
`MAX_PAYLOAD_BYTES`, a missing or non-numeric field, NaN, out of range, a timestamp off the bridge's
clock) is answered with a message on the error topic and the idle fallback (0 W): with no
trustworthy reading there is nothing safe to do but hold the battery. A *stale* reading (older than
the last hour answered, or further behind the clock than the allowed skew: a late redelivery, a
retained old reading) gets the error message only: its hour is over, and the retained setpoint of
the current hour must stand. A repeat of the last hour's timestamp (QoS 1 redelivery, or a home
re-publishing after a reconnect) gets the same answer again without a second decision.

`MqttBridge` is the paho-mqtt half: it connects (MQTT 5, TLS and credentials optional), announces
the entities with Home Assistant's MQTT discovery (retained ``<prefix>/sensor/<id>/config``, again
whenever Home Assistant publishes ``online`` on ``<prefix>/status``), keeps an availability topic
with a last will, and reconnects by itself. Messages are handled on the caller's thread, so a slow
server never stalls the MQTT keepalive, and each under a guard: no message ends the process. So
that no reading is lost across a reconnect, the bridge keeps a persistent session (clean start off,
a session expiry, a stable client id ``chorus-bridge-<home>``) at QoS ≥ 1: the broker queues the
readings that arrive while the bridge is away (across a broker restart too when the broker persists
its state, mosquitto's ``persistence true``), and paho keeps outgoing messages and sends them on
reconnect. Credentials never appear in an error, a log line or a repr (`redact_url`).

Topics, with the default prefix ``chorus`` and home ``ID`` (`Topics.for_home`):

=======================  =========  ================================================================
topic                    direction  payload (JSON)
=======================  =========  ================================================================
chorus/ID/readings       in         a reading (`clients.home.features`)
chorus/ID/setpoint       out, ret.  timestamp, valid_until, power_w (+ charge), action, source,
                                    reason, model
chorus/ID/diversity      out, ret.  timestamp, valid_until, action_std (D^a), sigma_cv (D^σ;
                                    null if none)
chorus/ID/error          out        timestamp (null if unreadable), field, message
chorus/ID/availability   out, ret.  ``online`` / ``offline`` (last will)
=======================  =========  ================================================================

A setpoint acts on the hour that starts at its reading's timestamp, so it is ``valid_until``
the end of that hour; the retained setpoint and diversity carry MQTT 5's message expiry to that
instant (when the clock check is on: replays' hours lie in the past), and Home Assistant's
entities ``expire_after`` an hour, so a device that subscribes late never acts on last hour's
power. One bridge for many homes: `clients.home.fleet`, whose `MqttFleet` shares this paho
wiring (`MqttRunner`).
"""

from __future__ import annotations

import json
import logging
import math
import queue
import ssl
import threading
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field, replace
from datetime import UTC, date, datetime, timedelta, tzinfo
from typing import Any, ClassVar, Generic, NamedTuple, TypeVar
from urllib.parse import unquote, urlsplit

import numpy as np
import paho.mqtt.client as mqtt
from numpy.typing import NDArray
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from clients import __version__
from clients.controller import BatteryController, Decision
from clients.home.features import (
    MAX_SHOWN_CHARS,
    ForecastFill,
    ReadingError,
    ServedInputs,
    build_observation,
    clip,
    parse_timestamp,
    shown,
)
from clients.home.profile import HomeProfile, home_context, home_observation
from clients.home.served import ServedModel
from clients.home.setpoints import HomeBattery, setpoint_w
from clients.home.store import HomeStore, StoredMessage
from clients.sim.citylearn_data import OBSERVATION_NAMES

log = logging.getLogger("chorus.bridge")

DEFAULT_TOPIC_PREFIX = "chorus"
DEFAULT_DISCOVERY_PREFIX = "homeassistant"
DEFAULT_MAX_CLOCK_SKEW_SECONDS = 900.0
"""A reading is for the hour that just ended: its timestamp must be this close to the clock."""
BAD_READING = "bad_reading"
"""`reason` of the idle fallback answered to a bad reading."""
ONLINE, OFFLINE = "online", "offline"
MQTT_PORT, MQTTS_PORT = 1883, 8883
MAX_PAYLOAD_BYTES = 65536
"""Largest readings payload decoded; a full reading with every forecast is about 1 kB."""
DEFAULT_SESSION_EXPIRY_SECONDS = 3600
"""How long the broker keeps the bridge's session (and queues its readings) while it is away."""
MAX_SESSION_EXPIRY_SECONDS = 2**32 - 2
"""MQTT 5's largest finite session expiry (2**32 - 1 means never)."""
CLIENT_ID_PREFIX = "chorus-bridge-"
"""The default MQTT client id is this + the home id: stable, so the session survives restarts."""
_POLL_SECONDS = 0.2
_MAX_LOGGED_CHARS = 300
"""Longest exception text one log line shows about a message the bridge failed on."""


def check_topic(what: str, value: str, *, levels: bool = True) -> str:
    """`value` if it can be (part of) an MQTT topic name; ValueError naming `what` otherwise.

    A topic name must not be empty nor hold the wildcards ``+`` and ``#`` or NUL (MQTT 5 §4.7),
    and one starting with ``$`` is the broker's (``$SYS``). With ``levels=False`` `value` is one
    level inside a topic (no ``/``; ``$`` allowed), as the home id is.
    """
    forbidden = "+#\0" + ("" if levels else "/")
    bad = [repr(c) for c in dict.fromkeys(value) if c in forbidden]
    if not value:
        raise ValueError(f"{what} must not be empty")
    if bad:
        wildcard = " (MQTT wildcards are not topic names)" if {"'+'", "'#'"} & set(bad) else ""
        raise ValueError(f"{what} {shown(value)} must not contain {', '.join(bad)}{wildcard}")
    if levels and value.startswith("$"):
        raise ValueError(f"{what} {shown(value)} must not start with '$' (the broker's topics)")
    return value


@dataclass(frozen=True)
class Topics:
    """The MQTT topics of one home."""

    readings: str
    setpoint: str
    diversity: str
    error: str
    availability: str

    @classmethod
    def for_home(
        cls, home: str, prefix: str = DEFAULT_TOPIC_PREFIX, readings: str | None = None
    ) -> Topics:
        """``<prefix>/<home>/<name>`` for each topic; `readings` overrides the input topic.

        Raises:
            ValueError: for an empty home id or prefix, or one with a wildcard (`check_topic`).
        """
        check_topic("home id", home, levels=False)
        check_topic("topic prefix", prefix)
        if readings is not None:
            check_topic("readings topic", readings)
        base = f"{prefix}/{home}"
        return cls(
            readings=readings or f"{base}/readings",
            setpoint=f"{base}/setpoint",
            diversity=f"{base}/diversity",
            error=f"{base}/error",
            availability=f"{base}/availability",
        )


@dataclass(frozen=True)
class Message:
    """One MQTT message to publish.

    `expires_at`: when the message stops being true; the publisher sets MQTT 5's message expiry
    to the seconds left, so the broker drops a retained setpoint at the end of its hour and a late
    subscriber never receives last hour's power. An empty retained payload clears the topic.
    """

    topic: str
    payload: str
    retain: bool = False
    expires_at: datetime | None = None

    def stored(self) -> StoredMessage:
        return StoredMessage(self.topic, self.payload, self.retain, self.expires_at)

    @classmethod
    def from_stored(cls, message: StoredMessage) -> Message:
        return cls(message.topic, message.payload, message.retain, message.expires_at)


def expiry_seconds(message: Message, now: datetime) -> int | None:
    """MQTT 5 message expiry interval for `message` at `now` (None: it never expires; at least 1 s:
    0 would mean "never" to some brokers)."""
    if message.expires_at is None:
        return None
    return max(1, math.ceil((message.expires_at - now).total_seconds()))


def publish_properties(message: Message, now: datetime) -> Properties | None:
    """The PUBLISH properties carrying `message`'s expiry (None when it has none)."""
    seconds = expiry_seconds(message, now)
    if seconds is None:
        return None
    properties = Properties(PacketTypes.PUBLISH)
    properties.MessageExpiryInterval = seconds
    return properties


@dataclass(frozen=True)
class HomeConfig:
    """What the bridge knows about the home.

    Attributes:
        home: the home's id (topics, entity ids).
        topics: its topics.
        battery: its battery, for the setpoint.
        timezone: its zone for the calendar; None keeps each timestamp's offset.
        holidays: local dates with day_type 8.
        forecasts: how missing forecasts are filled (`clients.home.features`).
        max_clock_skew_seconds: largest |timestamp − now| accepted; None: no clock check (for
            replays and simulations, which run faster than the clock).
        max_payload_bytes: a larger readings payload is refused before it is decoded.
        profile: the home's profile: readings follow the home contract (design §5.8); None: the
            28-observation reading format.
        inputs: what the served bundle reads (``GET /v1/models/{name}``'s ``inputs``); None: all
            28 observations, so every reading field is needed.
        send_context: with a profile, send each reading's prices and the profile's battery as
            the request's ``context`` (`clients.home.profile.home_context`): for a served bundle
            with a price planner (``chorus bridge mqtt`` sets it from the model's manifest).
    """

    home: str
    topics: Topics
    battery: HomeBattery = field(default_factory=HomeBattery)
    timezone: tzinfo | None = None
    holidays: Collection[date] = ()
    forecasts: ForecastFill = "persistence"
    max_clock_skew_seconds: float | None = DEFAULT_MAX_CLOCK_SKEW_SECONDS
    max_payload_bytes: int = MAX_PAYLOAD_BYTES
    profile: HomeProfile | None = None
    inputs: ServedInputs | None = None
    send_context: bool = False


class StaleReading(ReadingError):
    """A reading for an hour that is over: answered with an error only, never a setpoint."""


def _number(value: Any) -> float | None:
    return None if value is None else float(np.mean(value))


SETPOINT_VALIDITY = timedelta(hours=1)
"""A setpoint acts on the hour that starts at its reading's timestamp, and is valid to its end."""


@dataclass(frozen=True)
class Pending:
    """A reading that passed every check and waits for its hour's decision (`HomeBridge.check`)."""

    stamp: datetime
    observation: NDArray[np.float32]
    reading: Mapping[str, Any]
    context: Mapping[str, Any] | None = None
    """The request's ``context`` (`HomeConfig.send_context`); None: none is sent."""


class HomeBridge:
    """Readings → setpoint, diversity and error messages for one home (no transport).

    `handle(payload)` is `check` (decode, validate, build the observation, or answer a repeat or a
    bad reading at once), then one decision and `answer`. A fleet (`clients.home.fleet`) runs the
    two halves itself so that many homes' checked readings share one batch decision.

    Args:
        config: the home.
        controller: asks the server; its fallback covers server trouble.
        clock: aware "now" for the timestamp check and the setpoints' expiry.
        store: where the home's answered hours persist (None: memory only, lost on restart);
            the last answered hour is read from it here.
    """

    def __init__(
        self,
        config: HomeConfig,
        controller: BatteryController,
        *,
        clock: Callable[[], datetime] = lambda: datetime.now(UTC),
        store: HomeStore | None = None,
    ) -> None:
        self.config = config
        self.controller = controller
        self.clock = clock
        self.store = store
        self._last: tuple[datetime, list[Message]] | None = None
        if store is not None and (answered := store.last(config.home)) is not None:
            self._last = (answered.stamp, [Message.from_stored(m) for m in answered.messages])
        self.decisions = 0
        """Readings that reached the controller (each at most once per hour)."""
        self.errors = 0
        self.served_model: ServedModel | None = None
        """Asked before each reading until it learns what the served model reads (a bridge
        started before its server, `clients.home.served`); None: known, or not asked."""

    def handle(self, payload: bytes | str) -> list[Message]:
        """The messages that answer one readings payload; never raises for a bad payload."""
        checked = self.check(payload)
        if isinstance(checked, list):
            return checked
        return self.answer(checked, self.controller.decide(checked.observation, checked.context))

    def check(self, payload: bytes | str) -> Pending | list[Message]:
        """The reading to decide on, or the messages that answer it without a decision (a bad or
        stale reading, a repeat of the last hour answered); never raises for a bad payload."""
        stamp: datetime | None = None
        if self.served_model is not None and (served := self.served_model.poll()) is not None:
            self.served_model = None
            self.config = replace(
                self.config,
                inputs=served.inputs or self.config.inputs,
                send_context=served.plans,
            )
            log.info("home %s: the server now says what model %r reads", self.config.home,
                     served.info.name)  # fmt: skip
        try:
            reading = _decode(payload, self.config.max_payload_bytes)
            stamp = parse_timestamp(reading.get("timestamp"))
            if self._last is not None and stamp == self._last[0]:
                return self._last[1]  # the same hour again: the same answer, no second decision
            self._check_time(stamp)
            observation = self._observation(reading)
            context = self._context(reading)
        except StaleReading as error:
            # Its hour is over: an idle setpoint now would replace the current hour's (retained).
            return self._refuse(stamp, error, idle=False)
        except ReadingError as error:
            return self._refuse(stamp, error)
        return Pending(stamp, observation, reading, context)

    def answer(
        self, pending: Pending, decision: Decision, power_w: float | None = None
    ) -> list[Message]:
        """The setpoint and diversity for `pending`'s hour, recorded (and stored) as answered.

        `power_w`: the setpoint of `decision` at `pending`'s SoC when the caller computed it
        already (`setpoint_w` over a whole batch at once); None: computed here."""
        self.decisions += 1
        if power_w is None:
            power_w = float(
                setpoint_w(float(decision.action[0]), self.soc(pending), self.config.battery)
            )
        messages = self._answer(pending.stamp, decision, power_w)
        if self.store is not None:  # committed before anything is published (store docstring)
            stored = tuple(m.stored() for m in messages)
            if not self.store.put(self.config.home, pending.stamp, pending.reading, stored):
                log.warning(  # another bridge on the same database answered it first
                    "home %s: hour %s was already stored; the stored answer stands",
                    self.config.home,
                    pending.stamp.isoformat(),
                )
        self._last = (pending.stamp, messages)
        return messages

    def _observation(self, reading: Mapping[str, Any]) -> np.ndarray:
        """The reading's observation: the home contract with a profile, else the 28-field format."""
        config = self.config
        if config.profile is not None:
            return home_observation(
                reading,
                config.profile,
                inputs=config.inputs,
                holidays=config.holidays,
                forecasts=config.forecasts,
            )
        return build_observation(
            reading,
            holidays=config.holidays,
            timezone=config.timezone,
            forecasts=config.forecasts,
            inputs=config.inputs,
        )

    def _context(self, reading: Mapping[str, Any]) -> dict[str, Any] | None:
        """The request's context of a home-contract reading, when the bridge sends one."""
        config = self.config
        if config.profile is None or not config.send_context:
            return None
        return home_context(reading, config.profile)

    def _check_time(self, stamp: datetime) -> None:
        if self._last is not None and stamp < self._last[0]:
            raise StaleReading(
                "timestamp",
                f"timestamp {stamp.isoformat()} is older than the last hour answered "
                f"({self._last[0].isoformat()}), whose setpoint stands",
            )
        skew = self.config.max_clock_skew_seconds
        if skew is not None:
            now = self.clock()
            off_seconds = (stamp - now).total_seconds()
            if abs(off_seconds) > skew:
                late = off_seconds < 0
                message = (
                    f"timestamp {stamp.isoformat()} is {off_seconds / 3600:+.2f} h off the "
                    f"bridge's clock ({now.isoformat()}); allowed ±{skew:g} s"
                )
                if late:  # a late redelivery or a retained old reading: its hour is over
                    raise StaleReading("timestamp", f"{message}; no setpoint for a past hour")
                raise ReadingError("timestamp", message)

    def _expires_at(self, valid_until: datetime) -> datetime | None:
        """When the broker should drop a retained answer: at `valid_until` when timestamps follow
        the clock; never for replays (no clock check), whose hours lie in the past."""
        return None if self.config.max_clock_skew_seconds is None else valid_until

    @staticmethod
    def soc(pending: Pending) -> float:
        """The battery's SoC at the end of `pending`'s hour (the setpoint's starting point)."""
        return float(pending.observation[_SOC_INDEX])

    def _answer(self, stamp: datetime, decision: Decision, power: float) -> list[Message]:
        action = float(decision.action[0])
        topics = self.config.topics
        valid_until = stamp + SETPOINT_VALIDITY
        setpoint = {
            "timestamp": stamp.isoformat(),
            "valid_until": valid_until.isoformat(),
            "power_w": power,
            "action": action,
            "source": decision.source.value,
            "reason": None if decision.reason is None else decision.reason.value,
            "model": self.controller.config.model,
        }
        diversity = {
            "timestamp": stamp.isoformat(),
            "valid_until": valid_until.isoformat(),
            "action_std": _number(decision.action_std),
            "sigma_cv": _number(decision.sigma_cv),
        }
        expires = self._expires_at(valid_until)
        return [
            Message(topics.setpoint, json.dumps(setpoint), retain=True, expires_at=expires),
            Message(topics.diversity, json.dumps(diversity), retain=True, expires_at=expires),
        ]

    def _refuse(
        self, stamp: datetime | None, error: ReadingError, *, idle: bool = True, logged: bool = True
    ) -> list[Message]:
        """The error message, and with `idle` the idle setpoint, for a refused reading."""
        self.errors += 1
        when = None if stamp is None else stamp.isoformat()
        if logged:
            log.warning(
                "home %s: bad reading: %s", self.config.home, error
            )  # bounded: ReadingError
        topics = self.config.topics
        problem = {"timestamp": when, "field": error.field, "message": str(error)}
        messages = [Message(topics.error, json.dumps(problem))]
        if idle:
            # Hold the battery until the end of the clock's current hour: the next good reading
            # replaces it, and no device holds an idle answer of unknown age.
            now = self.clock()
            valid_until = now.replace(minute=0, second=0, microsecond=0) + SETPOINT_VALIDITY
            setpoint = {
                "timestamp": when,
                "valid_until": valid_until.isoformat(),
                "power_w": 0.0,
                "action": 0.0,
                "source": "fallback",
                "reason": BAD_READING,
                "model": self.controller.config.model,
            }
            messages.append(
                Message(
                    topics.setpoint,
                    json.dumps(setpoint),
                    retain=True,
                    expires_at=self._expires_at(valid_until),
                )
            )
        return messages

    def unhandled(self, error: BaseException) -> list[Message]:
        """The error message and idle setpoint for a message the bridge failed on (a bug): what a
        bad reading gets, so the home still hears that its reading was not used. Logs nothing:
        the caller says what failed where."""
        problem = f"{type(error).__name__}: {clip(str(error), _MAX_LOGGED_CHARS)}"
        failed = ReadingError(None, f"the bridge failed on this message ({problem})")
        return self._refuse(None, failed, logged=False)

    def refuse(self, error: ReadingError) -> list[Message]:
        """The error message alone (no setpoint) for a message refused before it was read (a
        home over its rate limit): the current hour's setpoint stands."""
        return self._refuse(None, error, idle=False, logged=False)

    def discovery(self, prefix: str = DEFAULT_DISCOVERY_PREFIX) -> list[Message]:
        """Home Assistant MQTT discovery configs (retained) for this home's entities.

        As HA's MQTT sensor documents them: ``default_entity_id`` (HA 2025.10 deprecated
        ``object_id``, which stops working in 2026.4), ``state_class: measurement`` on the
        numeric sensors (long-term statistics), the diversity and the error as diagnostics, the
        source as an ``enum`` sensor with its options, an ``origin``, and on every entity the
        availability of the bridge and, with ``availability_mode: all``, of the value itself:
        a null renders as unavailable, not as the string "None". The hourly sensors expire
        after an hour (``expire_after``); the error text is cut to HA's 255-character state.
        """
        home, topics = self.config.home, self.config.topics
        device = {
            "identifiers": [f"chorus_{home}"],
            "name": f"Chorus {home}",
            "manufacturer": "Chorus",
            "model": self.controller.config.model,
        }
        origin = {"name": "Chorus", "sw_version": __version__}
        messages = []
        for entity in _ENTITIES:
            entity_id = f"chorus_{home}_{entity.key}"
            state_topic = getattr(topics, entity.topic)
            availability: list[dict[str, str]] = [
                {
                    "topic": topics.availability,
                    "payload_available": ONLINE,
                    "payload_not_available": OFFLINE,
                }
            ]
            if entity.nullable:
                availability.append(
                    {
                        "topic": state_topic,
                        "value_template": (
                            f"{{{{ '{ONLINE}' if value_json.{entity.field} is not none "
                            f"else '{OFFLINE}' }}}}"
                        ),
                    }
                )
            config: dict[str, Any] = {
                "name": entity.name,
                "unique_id": entity_id,
                "default_entity_id": f"sensor.{entity_id}",
                "state_topic": state_topic,
                "value_template": entity.template,
                "availability": availability,
                "availability_mode": "all",
                "device": device,
                "origin": origin,
                **entity.extra,
            }
            if entity.hourly:
                config["expire_after"] = int(SETPOINT_VALIDITY.total_seconds())
            messages.append(
                Message(self._discovery_topic(prefix, entity.key), json.dumps(config), retain=True)
            )
        return messages

    def _discovery_topic(self, prefix: str, key: str) -> str:
        return f"{prefix}/sensor/chorus_{self.config.home}_{key}/config"

    def clear(self, discovery_prefix: str | None = DEFAULT_DISCOVERY_PREFIX) -> list[Message]:
        """Empty retained messages that delete this home's setpoint, diversity and (with a
        prefix) its Home Assistant entities: what a home removed from the fleet leaves behind."""
        topics = self.config.topics
        cleared = [topics.setpoint, topics.diversity]
        if discovery_prefix is not None:
            cleared += [self._discovery_topic(discovery_prefix, e.key) for e in _ENTITIES]
        return [Message(topic, "", retain=True) for topic in cleared]


@dataclass(frozen=True)
class _Entity:
    """One Home Assistant sensor of a home."""

    key: str
    name: str
    topic: str
    """The `Topics` field of its state topic."""
    field: str
    """The payload field it shows."""
    extra: Mapping[str, Any]
    nullable: bool = False
    """The field can be null (then the entity is unavailable)."""
    hourly: bool = True
    """It holds one hour's value (it expires after an hour)."""

    @property
    def template(self) -> str:
        return f"{{{{ value_json.{self.field} }}}}"


_SOC_INDEX = OBSERVATION_NAMES.index("electrical_storage_soc")
_MEASUREMENT = {"state_class": "measurement"}
_POWER = {"device_class": "power", "unit_of_measurement": "W", **_MEASUREMENT}
_DIAGNOSTIC = {"entity_category": "diagnostic"}
SOURCES = ("server", "fallback")
"""The values of a setpoint's `source` (`clients.controller.Source`)."""
MAX_STATE_CHARS = 255
"""Home Assistant's longest entity state."""
_ENTITIES: tuple[_Entity, ...] = (
    _Entity("setpoint", "Battery setpoint", "setpoint", "power_w", _POWER),
    _Entity("action", "Battery action", "setpoint", "action", _MEASUREMENT),
    _Entity(
        "source",
        "Decision source",
        "setpoint",
        "source",
        {"device_class": "enum", "options": list(SOURCES)},
    ),
    _Entity(
        "action_std",
        "Ensemble disagreement D^a",
        "diversity",
        "action_std",
        _MEASUREMENT | _DIAGNOSTIC,
        nullable=True,
    ),
    _Entity(
        "sigma_cv",
        "Ensemble uncertainty spread D^σ",
        "diversity",
        "sigma_cv",
        _MEASUREMENT | _DIAGNOSTIC,
        nullable=True,
    ),
    _Entity(
        "error",
        "Last reading error",
        "error",
        f"message[:{MAX_STATE_CHARS}]",
        _DIAGNOSTIC,
        hourly=False,
    ),
)


def _decode(payload: bytes | str, max_bytes: int = MAX_PAYLOAD_BYTES) -> dict[str, Any]:
    """The JSON object of a readings payload; ReadingError for anything else.

    JSON integers are read as floats (every reading field is one): an integer of 400 or 5000
    digits is then infinite, which the field's check names, instead of an OverflowError or the
    ValueError of Python's integer-digit limit.
    """
    if len(payload) > max_bytes:
        raise ReadingError(
            None, f"payload has {len(payload)} bytes; a reading has at most {max_bytes}"
        )
    try:
        reading = json.loads(payload, parse_int=float)
    except RecursionError:
        raise ReadingError(None, "payload is not a reading (JSON nested too deeply)") from None
    except ValueError as error:  # JSONDecodeError and UnicodeDecodeError among them
        raise ReadingError(
            None, f"payload is not JSON ({clip(str(error), MAX_SHOWN_CHARS)})"
        ) from None
    if not isinstance(reading, dict):
        raise ReadingError(None, f"payload must be a JSON object, got {type(reading).__name__}")
    return reading


def redact_url(url: str) -> str:
    """`url` with the password of its user info replaced by ``***`` (for errors and logs).

    Works on anything the user typed, well-formed or not: whatever lies between the first ``:``
    after the scheme and the last ``@`` is hidden, so a password holding ``/``, ``?``, ``#`` or
    ``@`` unencoded is hidden too (and an ``@`` in a path hides a little more than needed).
    """
    scheme, sep, rest = url.partition("://")
    if not sep:
        scheme, rest = "", url
    userinfo, at, host = rest.rpartition("@")
    if not at or ":" not in userinfo:
        return url
    user = userinfo.partition(":")[0]
    return f"{scheme}{sep}{user}:***@{host}"


@dataclass(frozen=True)
class BrokerConfig:
    """How to reach the MQTT broker.

    Attributes:
        host: broker host.
        port: broker port.
        tls: connect with TLS.
        ca_file: CA bundle for TLS (None: the system's).
        username: MQTT user (None: anonymous).
        password: MQTT password (never in the repr).
        client_id: MQTT client id; None: ``chorus-bridge-<home>`` (`MqttBridge`). The broker keys
            the persistent session by it, so it must be stable and one bridge's alone.
        qos: QoS of the subscription and of every published message, 1 or 2 (at QoS 0 a reading
            sent while the bridge reconnects is lost).
        session_expiry_seconds: how long the broker keeps the session while the bridge is away.
        keepalive_seconds: MQTT keepalive.
        reconnect_min_seconds: first wait before reconnecting; doubles up to the max.
        reconnect_max_seconds: longest wait between reconnect attempts.
    """

    host: str
    port: int = MQTT_PORT
    tls: bool = False
    ca_file: str | None = None
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    client_id: str | None = None
    qos: int = 1
    session_expiry_seconds: int = DEFAULT_SESSION_EXPIRY_SECONDS
    keepalive_seconds: int = 30
    reconnect_min_seconds: int = 1
    reconnect_max_seconds: int = 30

    def __post_init__(self) -> None:
        if self.qos not in (1, 2):
            raise ValueError(
                f"qos must be 1 or 2, got {self.qos} (at 0 a reading sent while away is lost)"
            )
        if self.client_id == "":
            raise ValueError(
                "client id must not be empty: the broker keys the bridge's session by it"
            )
        if not 0 < self.session_expiry_seconds <= MAX_SESSION_EXPIRY_SECONDS:
            raise ValueError(
                f"session expiry must be 1..{MAX_SESSION_EXPIRY_SECONDS} s, "
                f"got {self.session_expiry_seconds}"
            )

    @classmethod
    def from_url(cls, url: str, **options: Any) -> BrokerConfig:
        """``mqtt://[user:pass@]host[:port]`` (``mqtts://`` for TLS, port 8883 by default).

        Raises:
            ValueError: for another scheme, no host or a bad port; the message shows the URL
                with its password redacted (`redact_url`).
        """
        shown_url = redact_url(url)
        try:
            parts = urlsplit(url)
            hostname = parts.hostname
        except ValueError:  # e.g. an unbalanced IPv6 bracket
            raise ValueError(f"broker URL {shown_url!r} is not a URL") from None
        if parts.scheme not in ("mqtt", "mqtts") or not hostname:
            raise ValueError(
                f"broker URL must be mqtt://HOST[:PORT] or mqtts://..., got {shown_url!r}"
            )
        tls = parts.scheme == "mqtts" or bool(options.pop("tls", False))
        try:
            port = parts.port or (MQTTS_PORT if tls else MQTT_PORT)
        except ValueError:
            raise ValueError(f"broker URL {shown_url!r} has a bad port") from None
        user = options.pop("username", None) or (parts.username and unquote(parts.username))
        secret = options.pop("password", None) or (parts.password and unquote(parts.password))
        return cls(hostname, port, tls, username=user, password=secret, **options)


def publish(client: mqtt.Client, messages: list[Message], qos: int, now: datetime) -> None:
    """Publish `messages` at `qos`, each with its expiry as of `now` (`publish_properties`)."""
    for m in messages:
        client.publish(
            m.topic, m.payload, qos=qos, retain=m.retain, properties=publish_properties(m, now)
        )


def paho_client(
    broker: BrokerConfig, client_id: str, availability: str, *, manual_ack: bool = False
) -> mqtt.Client:
    """A paho MQTT 5 client for `broker`: credentials, TLS, the last will marking `availability`
    offline (retained) and the reconnect delays; the caller sets its callbacks."""
    client = mqtt.Client(
        mqtt.CallbackAPIVersion.VERSION2,
        client_id=client_id,
        protocol=mqtt.MQTTv5,
        manual_ack=manual_ack,
    )
    if broker.username is not None:
        client.username_pw_set(broker.username, broker.password)
    if broker.tls:
        client.tls_set(ca_certs=broker.ca_file, cert_reqs=ssl.CERT_REQUIRED)
    client.will_set(availability, OFFLINE, qos=broker.qos, retain=True)
    client.reconnect_delay_set(broker.reconnect_min_seconds, broker.reconnect_max_seconds)
    return client


def subscriptions_granted(reasons: Any) -> bool:
    """Whether a SUBACK granted every subscription; each refusal is logged."""
    refused = [reason for reason in reasons if reason.is_failure]
    for reason in refused:
        log.error("broker refused a subscription: %s", reason)
    return not refused


Item = TypeVar("Item")
"""What the network thread hands the handler (`MqttRunner`'s inbox)."""


class MqttRunner(Generic[Item]):
    """The paho wiring `MqttBridge` (one home) and `clients.home.fleet.MqttFleet` (many) share.

    It makes the client (`paho_client`), subscribes on every connect (the subscriptions a
    subclass names and, with discovery, Home Assistant's ``<prefix>/status``), says ``online``
    on the availability topic (retained; the last will says ``offline``), publishes with each
    message's expiry, and runs: paho's network thread puts what arrives in an inbox
    (`_on_message`, the subclass's), and `run` answers it on the caller's thread (`_serve`), so
    a slow server never stalls the keepalive; at the end it says ``offline`` and disconnects.

    A subclass says what differs: `_filters`, `_on_message`, `_serve`, `_decided`, and where it
    needs to `_announce`, `_idle`, `_connect_properties`, `_describe`.

    Args:
        broker: the broker.
        client_id: MQTT client id (the broker keys the persistent session by it).
        availability: the availability topic.
        discovery_prefix: Home Assistant's discovery prefix; None: no discovery messages.
        clock: aware "now" for the messages' expiry.
        manual_ack: acknowledge each message only when the subclass calls `_ack`.
        inbox_size: most messages waiting for the handler (0: unbounded); beyond it the network
            thread waits (and the broker queues).
    """

    log: ClassVar[logging.Logger] = log

    def __init__(
        self,
        broker: BrokerConfig,
        client_id: str,
        availability: str,
        discovery_prefix: str | None,
        clock: Callable[[], datetime],
        *,
        manual_ack: bool = False,
        inbox_size: int = 0,
    ) -> None:
        self.broker = broker
        self.client_id = client_id
        self.availability = availability
        self.discovery_prefix = discovery_prefix
        self.clock = clock
        self.connected = threading.Event()
        """Set while connected with the subscriptions granted."""
        self.sessions_resumed = 0
        """Connects on which the broker still had the session (and its queued messages)."""
        self._stop = threading.Event()
        self._inbox: queue.Queue[Item] = queue.Queue(maxsize=inbox_size)
        self._said_online_at = 0.0
        self._client = self._make_client(manual_ack)

    @property
    def status_topic(self) -> str | None:
        """Home Assistant's birth topic (``<discovery prefix>/status``); None without discovery."""
        return None if self.discovery_prefix is None else f"{self.discovery_prefix}/status"

    def _make_client(self, manual_ack: bool) -> mqtt.Client:
        client = paho_client(self.broker, self.client_id, self.availability, manual_ack=manual_ack)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        client.on_subscribe = self._on_subscribe
        if manual_ack:
            # No limit on outgoing messages in flight: paho would hold an answer back past the
            # limit while the reading's PUBACK, sent by `_ack`, goes out at once; a bridge killed
            # then had acknowledged a reading whose answer never left. Unlimited, every answer
            # is on the socket before its reading's PUBACK: a broker with the ack has the answer.
            client.max_inflight_messages_set(0)
            client.max_queued_messages_set(0)
        return client

    # --- what a subclass says ---------------------------------------------------------------

    def _filters(self) -> list[str]:
        """The topic filters to subscribe besides Home Assistant's status."""
        raise NotImplementedError

    def _on_message(self, client: mqtt.Client, userdata: Any, message: mqtt.MQTTMessage) -> None:
        """On paho's network thread: put what `message` asks for in the inbox (or drop it)."""
        raise NotImplementedError

    def _serve(self, item: Item) -> None:
        """On the caller's thread: answer `item` (and what may follow it); never raises."""
        raise NotImplementedError

    def _decided(self) -> int:
        """Hours decided so far (for `run`'s `max_decisions`)."""
        raise NotImplementedError

    def _announce(self) -> None:
        """What is published on every connect: ``online``."""
        self._say_online()

    def _idle(self) -> None:
        """Called between messages, at least every `_POLL_SECONDS`."""

    def _connect_properties(self, connect: Properties) -> None:
        """Adds to the CONNECT packet's properties (the session expiry is set already)."""

    def _describe(self) -> str:
        """Appended to the "connected" log line."""
        return ""

    # --- the shared wiring ------------------------------------------------------------------

    def _on_connect(
        self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any, properties: Any
    ) -> None:
        if reason.is_failure:
            self.log.error("broker refused the connection: %s", reason)
            return
        if flags.session_present:
            self.sessions_resumed += 1
        # Subscribing on every connect, session or not: a broker without persistence has
        # forgotten the session after a restart; on a resumed one this changes nothing.
        filters = self._filters()
        if self.status_topic is not None:
            filters.append(self.status_topic)
        client.subscribe([(topic, self.broker.qos) for topic in filters])
        self._announce()
        self.log.info(
            "connected to %s:%d as %s (%s)%s",
            self.broker.host,
            self.broker.port,
            self.client_id,
            "resumed its session" if flags.session_present else "new session",
            self._describe(),
        )

    def _on_subscribe(
        self, client: mqtt.Client, userdata: Any, mid: int, reasons: Any, properties: Any
    ) -> None:
        if subscriptions_granted(reasons):
            self.connected.set()  # from now on no message is lost

    def _on_disconnect(
        self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any, properties: Any
    ) -> None:
        self.connected.clear()
        if not self._stop.is_set():
            self.log.warning("lost the broker (%s); reconnecting", reason)

    def _publish(self, messages: list[Message]) -> None:
        publish(self._client, messages, self.broker.qos, self.clock())

    def _say_online(self) -> None:
        self._said_online_at = time.monotonic()
        self._client.publish(self.availability, ONLINE, qos=self.broker.qos, retain=True)

    def _ack(self, mid: int, qos: int) -> None:
        """Acknowledge message `mid` (with `manual_ack`: once its answer is out)."""
        if qos > 0:
            self._client.ack(mid, qos)

    def run(self, max_decisions: int | None = None) -> None:
        """Connect and answer messages until `stop()` (or `max_decisions` hours decided)."""
        broker = self.broker
        connect = Properties(PacketTypes.CONNECT)
        connect.SessionExpiryInterval = broker.session_expiry_seconds
        self._connect_properties(connect)
        self._client.connect_async(
            broker.host,
            broker.port,
            keepalive=broker.keepalive_seconds,
            clean_start=False,  # resume the session: the messages queued while away arrive
            properties=connect,
        )
        self._client.loop_start()
        try:
            while not self._stop.is_set():
                if max_decisions is not None and self._decided() >= max_decisions:
                    break
                self._idle()
                try:
                    item = self._inbox.get(timeout=_POLL_SECONDS)
                except queue.Empty:
                    continue
                self._serve(item)
        finally:
            self._shut_down()

    def _shut_down(self) -> None:
        if self._client.is_connected():
            info = self._client.publish(
                self.availability, OFFLINE, qos=self.broker.qos, retain=True
            )
            info.wait_for_publish(timeout=2.0)
        self._client.disconnect()
        self._client.loop_stop()

    def stop(self) -> None:
        """Ask `run` to return (thread-safe; also from a signal handler)."""
        self._stop.set()


class _Message(NamedTuple):
    """A message for `MqttBridge`'s handler, with what acknowledging it needs."""

    topic: str
    payload: bytes
    mid: int
    qos: int


class MqttBridge(MqttRunner[_Message]):
    """Runs a `HomeBridge` on an MQTT broker until `stop()` (the wiring: `MqttRunner`).

    A reading is acknowledged only once its answer is published, so a bridge that dies while
    deciding leaves it with the broker, which sends it again to the next bridge of the session.

    Args:
        bridge: the home's bridge.
        broker: the broker.
        discovery_prefix: Home Assistant's discovery prefix; None: no discovery messages.
    """

    def __init__(
        self,
        bridge: HomeBridge,
        broker: BrokerConfig,
        discovery_prefix: str | None = DEFAULT_DISCOVERY_PREFIX,
    ) -> None:
        if discovery_prefix is not None:
            check_topic("discovery prefix", discovery_prefix)
        self.bridge = bridge
        super().__init__(
            broker,
            broker.client_id or f"{CLIENT_ID_PREFIX}{bridge.config.home}",
            bridge.config.topics.availability,
            discovery_prefix,
            bridge.clock,
            manual_ack=True,
        )

    def _filters(self) -> list[str]:
        return [self.bridge.config.topics.readings]

    def _announce(self) -> None:
        if self.discovery_prefix is not None:
            self._publish(self.bridge.discovery(self.discovery_prefix))
        self._say_online()

    def _decided(self) -> int:
        return self.bridge.decisions

    def _on_message(self, client: mqtt.Client, userdata: Any, message: mqtt.MQTTMessage) -> None:
        self._inbox.put(_Message(message.topic, bytes(message.payload), message.mid, message.qos))

    def _serve(self, item: _Message) -> None:
        try:
            self._handle(item.topic, item.payload)
        except Exception as error:  # one message must never end the bridge
            self._survive(item.topic, item.payload, error)
        self._ack(item.mid, item.qos)

    def _handle(self, topic: str, payload: bytes) -> None:
        if self.discovery_prefix is not None and topic == self.status_topic:
            if payload == ONLINE.encode():  # Home Assistant restarted: announce again
                self._publish(self.bridge.discovery(self.discovery_prefix))
            return
        if topic != self.bridge.config.topics.readings:
            # A subscription a resumed session kept from a run with other topics.
            log.debug("ignoring a message on %s", clip(topic, MAX_SHOWN_CHARS))
            return
        self._publish(self.bridge.handle(payload))

    def _survive(self, topic: str, payload: bytes, error: Exception) -> None:
        """Log one bounded line about a message `_handle` failed on and answer it as a bad one."""
        log.error(
            "home %s: %s on a %d-byte message on %s: %s; answered with the idle setpoint",
            self.bridge.config.home,
            type(error).__name__,
            len(payload),
            clip(topic, MAX_SHOWN_CHARS),
            clip(str(error), _MAX_LOGGED_CHARS),
        )
        try:
            self._publish(self.bridge.unhandled(error))
        except Exception as again:  # the bridge must outlive this message too
            log.error(
                "home %s: could not answer it either: %s",
                self.bridge.config.home,
                clip(repr(again), _MAX_LOGGED_CHARS),
            )
