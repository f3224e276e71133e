"""The MQTT bridge: a home's readings in, Chorus's setpoint and diversity out (docs/design.md §5.7).

`HomeBridge` is the transport-free half: `handle(payload)` turns one readings message into the
messages to publish. A good reading becomes an observation (`clients.home.features`), goes to the
server through a `BatteryController` (so its deadline, circuit breaker and RBC fallback hold), and
the action becomes a power setpoint (`clients.home.setpoints`). A bad reading (not JSON, a missing
or non-numeric field, NaN, out of range, a timestamp off the bridge's clock or older than the last
hour answered) is answered with a message on the error topic and the idle fallback (0 W): with no
trustworthy reading there is nothing safe to do but hold the battery. A repeat of the last hour's
timestamp (QoS 1 redelivery, or a home re-publishing after a reconnect) gets the same answer again
without a second decision.

`MqttBridge` is the paho-mqtt half: it connects (TLS and credentials optional), announces the
entities with Home Assistant's MQTT discovery (retained ``<prefix>/sensor/<id>/config``, again
whenever Home Assistant publishes ``online`` on ``<prefix>/status``), keeps an availability topic
with a last will, and reconnects by itself. Messages are handled on the caller's thread, so a slow
server never stalls the MQTT keepalive; with QoS ≥ 1 paho keeps outgoing messages across a broker
loss and sends them on reconnect.

Topics, with the default prefix ``chorus`` and home ``ID`` (`Topics.for_home`):

=======================  =========  ================================================================
topic                    direction  payload (JSON)
=======================  =========  ================================================================
chorus/ID/readings       in         a reading (`clients.home.features`)
chorus/ID/setpoint       out, ret.  timestamp, power_w (+ charge), action, source, reason, model
chorus/ID/diversity      out, ret.  timestamp, action_std (D^a), sigma_cv (D^σ; null if none)
chorus/ID/error          out        timestamp (null if unreadable), field, message
chorus/ID/availability   out, ret.  ``online`` / ``offline`` (last will)
=======================  =========  ================================================================
"""

from __future__ import annotations

import json
import logging
import queue
import ssl
import threading
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from datetime import UTC, date, datetime, tzinfo
from typing import Any
from urllib.parse import unquote, urlsplit

import numpy as np
import paho.mqtt.client as mqtt

from clients.controller import BatteryController, Decision
from clients.home.features import ForecastFill, ReadingError, build_observation, parse_timestamp
from clients.home.setpoints import HomeBattery, setpoint_w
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
_POLL_SECONDS = 0.2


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
        """``<prefix>/<home>/<name>`` for each topic; `readings` overrides the input topic."""
        if not home or any(c in home for c in "/+#"):
            raise ValueError(f"home id {home!r} must be non-empty without '/', '+' or '#'")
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
    """One MQTT message to publish."""

    topic: str
    payload: str
    retain: bool = False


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
    """

    home: str
    topics: Topics
    battery: HomeBattery = field(default_factory=HomeBattery)
    timezone: tzinfo | None = None
    holidays: Collection[date] = ()
    forecasts: ForecastFill = "persistence"
    max_clock_skew_seconds: float | None = DEFAULT_MAX_CLOCK_SKEW_SECONDS


def _number(value: Any) -> float | None:
    return None if value is None else float(np.mean(value))


class HomeBridge:
    """Readings → setpoint, diversity and error messages for one home (no transport).

    Args:
        config: the home.
        controller: asks the server; its fallback covers server trouble.
        clock: aware "now" for the timestamp check.
    """

    def __init__(
        self,
        config: HomeConfig,
        controller: BatteryController,
        *,
        clock: Callable[[], datetime] = lambda: datetime.now(UTC),
    ) -> None:
        self.config = config
        self.controller = controller
        self._clock = clock
        self._last: tuple[datetime, list[Message]] | None = None
        self.decisions = 0
        """Readings that reached the controller (each at most once per hour)."""
        self.errors = 0

    def handle(self, payload: bytes | str) -> list[Message]:
        """The messages that answer one readings payload; never raises for a bad payload."""
        stamp: datetime | None = None
        try:
            reading = _decode(payload)
            stamp = parse_timestamp(reading.get("timestamp"))
            if self._last is not None and stamp == self._last[0]:
                return self._last[1]  # the same hour again: the same answer, no second decision
            self._check_time(stamp)
            observation = build_observation(
                reading,
                holidays=self.config.holidays,
                timezone=self.config.timezone,
                forecasts=self.config.forecasts,
            )
        except ReadingError as error:
            return self._refuse(stamp, error)
        decision = self.controller.decide(observation)
        self.decisions += 1
        soc = float(observation[_SOC_INDEX])
        messages = self._answer(stamp, decision, soc)
        self._last = (stamp, messages)
        return messages

    def _check_time(self, stamp: datetime) -> None:
        if self._last is not None and stamp < self._last[0]:
            raise ReadingError(
                "timestamp",
                f"timestamp {stamp.isoformat()} is older than the last hour answered "
                f"({self._last[0].isoformat()})",
            )
        skew = self.config.max_clock_skew_seconds
        if skew is not None:
            now = self._clock()
            off_seconds = (stamp - now).total_seconds()
            if abs(off_seconds) > skew:
                raise ReadingError(
                    "timestamp",
                    f"timestamp {stamp.isoformat()} is {off_seconds / 3600:+.2f} h off the "
                    f"bridge's clock ({now.isoformat()}); allowed ±{skew:g} s",
                )

    def _answer(self, stamp: datetime, decision: Decision, soc: float) -> list[Message]:
        action = float(decision.action[0])
        power = float(setpoint_w(action, soc, self.config.battery))
        topics = self.config.topics
        setpoint = {
            "timestamp": stamp.isoformat(),
            "power_w": power,
            "action": action,
            "source": decision.source.value,
            "reason": None if decision.reason is None else decision.reason.value,
            "model": self.controller.config.model,
        }
        diversity = {
            "timestamp": stamp.isoformat(),
            "action_std": _number(decision.action_std),
            "sigma_cv": _number(decision.sigma_cv),
        }
        return [
            Message(topics.setpoint, json.dumps(setpoint), retain=True),
            Message(topics.diversity, json.dumps(diversity), retain=True),
        ]

    def _refuse(self, stamp: datetime | None, error: ReadingError) -> list[Message]:
        self.errors += 1
        when = None if stamp is None else stamp.isoformat()
        log.warning("home %s: bad reading: %s", self.config.home, error)
        topics = self.config.topics
        idle = {
            "timestamp": when,
            "power_w": 0.0,
            "action": 0.0,
            "source": "fallback",
            "reason": BAD_READING,
            "model": self.controller.config.model,
        }
        problem = {"timestamp": when, "field": error.field, "message": str(error)}
        return [
            Message(topics.error, json.dumps(problem)),
            Message(topics.setpoint, json.dumps(idle), retain=True),
        ]

    def discovery(self, prefix: str = DEFAULT_DISCOVERY_PREFIX) -> list[Message]:
        """Home Assistant MQTT discovery configs (retained) for this home's entities."""
        home, topics = self.config.home, self.config.topics
        device = {
            "identifiers": [f"chorus_{home}"],
            "name": f"Chorus {home}",
            "manufacturer": "Chorus",
            "model": self.controller.config.model,
        }
        messages = []
        for key, name, topic, template, extra in _ENTITIES:
            object_id = f"chorus_{home}_{key}"
            config = {
                "name": name,
                "unique_id": object_id,
                "object_id": object_id,
                "state_topic": getattr(topics, topic),
                "value_template": template,
                "availability_topic": topics.availability,
                "payload_available": ONLINE,
                "payload_not_available": OFFLINE,
                "device": device,
                **extra,
            }
            messages.append(
                Message(f"{prefix}/sensor/{object_id}/config", json.dumps(config), retain=True)
            )
        return messages


_SOC_INDEX = OBSERVATION_NAMES.index("electrical_storage_soc")
_POWER = {"device_class": "power", "unit_of_measurement": "W", "state_class": "measurement"}
_ENTITIES: tuple[tuple[str, str, str, str, Mapping[str, str]], ...] = (
    # (key, name, topic field, value template, extra config)
    ("setpoint", "Battery setpoint", "setpoint", "{{ value_json.power_w }}", _POWER),
    ("action", "Battery action", "setpoint", "{{ value_json.action }}", {}),
    ("source", "Decision source", "setpoint", "{{ value_json.source }}", {}),
    ("action_std", "Ensemble disagreement D^a", "diversity", "{{ value_json.action_std }}", {}),
    ("sigma_cv", "Ensemble uncertainty spread D^σ", "diversity", "{{ value_json.sigma_cv }}", {}),
    ("error", "Last reading error", "error", "{{ value_json.message }}", {}),
)


def _decode(payload: bytes | str) -> dict[str, Any]:
    try:
        reading = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ReadingError(None, f"payload is not JSON ({error})") from None
    if not isinstance(reading, dict):
        raise ReadingError(None, f"payload must be a JSON object, got {type(reading).__name__}")
    return reading


@dataclass(frozen=True)
class BrokerConfig:
    """How to reach the MQTT broker.

    Attributes:
        host: broker host.
        port: broker port.
        tls: connect with TLS.
        ca_file: CA bundle for TLS (None: the system's).
        username: MQTT user (None: anonymous).
        password: MQTT password.
        client_id: MQTT client id ("" lets the broker choose).
        qos: QoS of the subscription and of every published message.
        keepalive_seconds: MQTT keepalive.
        reconnect_min_seconds: first wait before reconnecting; doubles up to the max.
        reconnect_max_seconds: longest wait between reconnect attempts.
    """

    host: str
    port: int = MQTT_PORT
    tls: bool = False
    ca_file: str | None = None
    username: str | None = None
    password: str | None = None
    client_id: str = ""
    qos: int = 1
    keepalive_seconds: int = 30
    reconnect_min_seconds: int = 1
    reconnect_max_seconds: int = 30

    def __post_init__(self) -> None:
        if self.qos not in (0, 1, 2):
            raise ValueError(f"qos must be 0, 1 or 2, got {self.qos}")

    @classmethod
    def from_url(cls, url: str, **options: Any) -> BrokerConfig:
        """``mqtt://[user:pass@]host[:port]`` (``mqtts://`` for TLS, port 8883 by default)."""
        parts = urlsplit(url)
        if parts.scheme not in ("mqtt", "mqtts") or not parts.hostname:
            raise ValueError(f"broker URL must be mqtt://HOST[:PORT] or mqtts://..., got {url!r}")
        tls = parts.scheme == "mqtts" or bool(options.pop("tls", False))
        try:
            port = parts.port or (MQTTS_PORT if tls else MQTT_PORT)
        except ValueError:
            raise ValueError(f"broker URL {url!r} has a bad port") from None
        user = options.pop("username", None) or (parts.username and unquote(parts.username))
        secret = options.pop("password", None) or (parts.password and unquote(parts.password))
        return cls(parts.hostname, port, tls, username=user, password=secret, **options)


class MqttBridge:
    """Runs a `HomeBridge` on an MQTT broker until `stop()`.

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
        self.bridge = bridge
        self.broker = broker
        self.discovery_prefix = discovery_prefix
        self.connected = threading.Event()
        self._stop = threading.Event()
        self._inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self._client = self._make_client()

    def _make_client(self) -> mqtt.Client:
        broker = self.broker
        client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=broker.client_id)
        if broker.username is not None:
            client.username_pw_set(broker.username, broker.password)
        if broker.tls:
            client.tls_set(ca_certs=broker.ca_file, cert_reqs=ssl.CERT_REQUIRED)
        availability = self.bridge.config.topics.availability
        client.will_set(availability, OFFLINE, qos=broker.qos, retain=True)
        client.reconnect_delay_set(broker.reconnect_min_seconds, broker.reconnect_max_seconds)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        return client

    def _on_connect(
        self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any, properties: Any
    ) -> None:
        if reason.is_failure:
            log.error("broker refused the connection: %s", reason)
            return
        topics, qos = self.bridge.config.topics, self.broker.qos
        # Subscribing again on every connect: a restarted broker has forgotten the session.
        client.subscribe(topics.readings, qos=qos)
        if self.discovery_prefix is not None:
            client.subscribe(f"{self.discovery_prefix}/status", qos=qos)
            self._publish(self.bridge.discovery(self.discovery_prefix))
        client.publish(topics.availability, ONLINE, qos=qos, retain=True)
        log.info("connected to %s:%d", self.broker.host, self.broker.port)
        self.connected.set()

    def _on_disconnect(
        self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any, properties: Any
    ) -> None:
        self.connected.clear()
        if not self._stop.is_set():
            log.warning("lost the broker (%s); reconnecting", reason)

    def _on_message(self, client: mqtt.Client, userdata: Any, message: mqtt.MQTTMessage) -> None:
        self._inbox.put((message.topic, bytes(message.payload)))

    def _publish(self, messages: list[Message]) -> None:
        for m in messages:
            self._client.publish(m.topic, m.payload, qos=self.broker.qos, retain=m.retain)

    def _handle(self, topic: str, payload: bytes) -> None:
        if self.discovery_prefix is not None and topic == f"{self.discovery_prefix}/status":
            if payload == ONLINE.encode():  # Home Assistant restarted: announce again
                self._publish(self.bridge.discovery(self.discovery_prefix))
            return
        self._publish(self.bridge.handle(payload))

    def run(self, max_decisions: int | None = None) -> None:
        """Connect and answer readings until `stop()` (or `max_decisions` hours answered)."""
        broker = self.broker
        self._client.connect_async(broker.host, broker.port, keepalive=broker.keepalive_seconds)
        self._client.loop_start()
        try:
            while not self._stop.is_set():
                if max_decisions is not None and self.bridge.decisions >= max_decisions:
                    break
                try:
                    topic, payload = self._inbox.get(timeout=_POLL_SECONDS)
                except queue.Empty:
                    continue
                self._handle(topic, payload)
        finally:
            self._shut_down()

    def _shut_down(self) -> None:
        if self._client.is_connected():
            info = self._client.publish(
                self.bridge.config.topics.availability, OFFLINE, qos=self.broker.qos, retain=True
            )
            info.wait_for_publish(timeout=2.0)
        self._client.disconnect()
        self._client.loop_stop()

    def stop(self) -> None:
        """Ask `run` to return (thread-safe; also from a signal handler)."""
        self._stop.set()
