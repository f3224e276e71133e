"""One bridge for many homes: readings of a whole fleet answered in batches (issue #31).

`Fleet` is the transport-free half. It holds one `clients.home.bridge.HomeBridge` per home (so
every check, refusal, repeat and stale rule of the single-home bridge holds per home) and answers
a batch of ``(home, payload)`` at once: every reading is checked by its home's bridge, the good
ones go to the server in one ``/act/batch`` call per battery (`BatteryController.decide_batch`:
the deadline, circuit breaker and per-row fallback of one controller; homes with another battery
get their own controller, since the fallback rule and any blend are made for a capacity), and
each home's answer goes back through its own bridge. A failed call falls back row by row, each
home on its own observation. Two readings of one home in the same batch are decided one after
the other, never together, so an hour is never decided twice.

Homes come from a profile file (`load_profiles`, a JSON list) and/or a retained config topic per
home, ``<prefix>/<home>/config`` (`MqttFleet`), added and removed without a restart; a removed
home's retained setpoint, diversity and discovery configs are cleared (`HomeBridge.clear`).

A home's *profile* here is a minimal JSON object of the `HomeConfig` fields (`parse_profile`);
with a ``contract`` key (a home-contract profile, `clients.home.profile`, design §5.8) the home's
readings follow the home contract and its battery and zone are the contract's; with
`Fleet.send_context` on (a served bundle with a price planner), each such home's request carries
the context its reading and profile give (`clients.home.profile.home_context`).

Flooding: each home has a token bucket (`TokenBucket`), checked on the network thread before a
message is queued: a home over its rate gets one error message per burst and its readings are
dropped (acknowledged, not queued), so it cannot slow the others.

Per-home state (last hour answered, history) lives in `clients.home.store.HomeStore`; a batch's
rows are one transaction, committed before any answer is published.

`MqttFleet` is the paho half: it subscribes ``<prefix>/+/readings`` (or, with a share group, the
MQTT 5 shared subscription ``$share/<group>/<prefix>/+/readings``, so several bridges split the
homes: the broker hands each reading to one of them) and ``<prefix>/+/config``, gathers readings
into batches of at most `max_batch` rows or `batch_wait_seconds`, and acknowledges each reading
only after its answer is stored and published (manual QoS 1 acks): a bridge killed mid-batch
leaves its readings unacknowledged, and the broker delivers them again to the restarted bridge
(or, in a share group, to another member). Its paho wiring is the single-home bridge's
(`clients.home.bridge.MqttRunner`).
"""

from __future__ import annotations

import json
import logging
import queue
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from datetime import UTC, date, datetime
from functools import partial
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np
import paho.mqtt.client as mqtt
from paho.mqtt.properties import Properties

from clients.client import ChorusClient
from clients.controller import BatteryController, ControllerConfig, Decision
from clients.home.bridge import (
    CLIENT_ID_PREFIX,
    DEFAULT_DISCOVERY_PREFIX,
    DEFAULT_MAX_CLOCK_SKEW_SECONDS,
    MAX_PAYLOAD_BYTES,
    ONLINE,
    BrokerConfig,
    HomeBridge,
    HomeConfig,
    Message,
    MqttRunner,
    Pending,
    Topics,
    check_topic,
)
from clients.home.features import MAX_SHOWN_CHARS, ReadingError, ServedInputs, clip, shown
from clients.home.profile import ProfileError as HomeProfileError
from clients.home.profile import profile_from_dict
from clients.home.served import ServedModel
from clients.home.setpoints import HomeBattery, setpoint_w
from clients.home.store import HomeStore
from clients.wire import Contexts

log = logging.getLogger("chorus.bridge.fleet")

DEFAULT_MAX_BATCH = 256
"""Most readings answered by one ``/act/batch`` call."""
DEFAULT_BATCH_WAIT_SECONDS = 0.05
"""Longest a reading waits for others to share its batch call."""
DEFAULT_BURST = 10
"""Readings a home may send at once (a reconnect, a few re-publishes) before it is limited."""
DEFAULT_RATE_PER_SECOND = 1.0 / 30.0
"""Sustained readings per second a home may send (hourly readings, re-published now and then)."""
UNKNOWN_BURST, UNKNOWN_RATE_PER_SECOND = 1000.0, 10.0
"""The one bucket shared by readings of homes the fleet does not know (yet)."""
MAX_INBOX = 100_000
"""Messages waiting for the handler; beyond it the network thread waits (the broker queues)."""
AVAILABILITY_REPEAT_SECONDS = 30.0
"""How often a fleet bridge says ``online`` again: in a share group one member's last will must
not leave the fleet marked offline while another member serves it."""
PROFILE_FIELDS = frozenset(
    {
        "home",
        "capacity_kwh",
        "nominal_power_kw",
        "depth_of_discharge",
        "efficiency",
        "timezone",
        "holidays",
        "forecasts",
        "max_clock_skew_seconds",
        "contract",
    }
)
"""Keys of a minimal home profile (`parse_profile`)."""
CONTRACT_GIVES = frozenset(
    {"capacity_kwh", "nominal_power_kw", "depth_of_discharge", "efficiency", "timezone"}
)
"""Keys a ``contract`` replaces: its battery and its time zone."""


class ProfileError(ValueError):
    """A home profile is malformed; `field` names the key (None: the whole profile)."""

    def __init__(self, field: str | None, message: str) -> None:
        super().__init__(clip(message, 1000))
        self.field = field


def _profile_number(body: Mapping[str, Any], key: str, default: float) -> float:
    value = body.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProfileError(key, f"profile {key!r} = {shown(value)} is not a number")
    return float(value)


def parse_profile(
    home: str,
    body: Any,
    prefix: str,
    *,
    availability: str | None = None,
    default_skew_seconds: float | None = DEFAULT_MAX_CLOCK_SKEW_SECONDS,
) -> HomeConfig:
    """The `HomeConfig` of a home from its JSON profile (ProfileError naming the bad key).

    Keys (all optional): ``capacity_kwh`` and ``nominal_power_kw`` (the battery, the CityLearn
    6.4 kWh / 5 kW by default), ``depth_of_discharge``, ``efficiency``, ``timezone`` (IANA),
    ``holidays`` (YYYY-MM-DD list), ``forecasts`` (``persistence`` / ``require``),
    ``max_clock_skew_seconds`` (null: no clock check); ``home``, if given, must be `home`;
    ``contract``: a home-contract profile (`clients.home.profile.profile_from_dict`), whose
    battery and zone replace the keys of `CONTRACT_GIVES` (refused beside it).
    """
    if not isinstance(body, Mapping):
        raise ProfileError(None, f"a home profile is a JSON object, got {type(body).__name__}")
    try:
        check_topic("home id", home, levels=False)
    except ValueError as error:
        raise ProfileError("home", str(error)) from None
    unknown = sorted(set(map(str, body)) - PROFILE_FIELDS)
    if unknown:
        known = ", ".join(sorted(PROFILE_FIELDS))
        raise ProfileError(unknown[0], f"unknown profile key {shown(unknown[0])}; known: {known}")
    if body.get("home", home) != home:
        raise ProfileError("home", f"profile of {shown(body['home'])} on home {home!r}'s topic")
    contract = None
    if body.get("contract") is not None:
        given = sorted(CONTRACT_GIVES & set(map(str, body)))
        if given:
            raise ProfileError(
                given[0], f"profile {given[0]!r} is the contract's: give it inside 'contract'"
            )
        try:
            contract = profile_from_dict(body["contract"])
        except HomeProfileError as error:
            where = "contract" if error.field is None else f"contract.{error.field}"
            raise ProfileError(where, f"profile contract: {error}") from None
    defaults = HomeBattery()
    try:
        battery = HomeBattery(
            capacity_kwh=_profile_number(body, "capacity_kwh", defaults.capacity_kwh),
            nominal_power_kw=_profile_number(body, "nominal_power_kw", defaults.nominal_power_kw),
            depth_of_discharge=_profile_number(
                body, "depth_of_discharge", defaults.depth_of_discharge
            ),
            efficiency=_profile_number(body, "efficiency", defaults.efficiency),
        )
    except ProfileError:
        raise
    except ValueError as error:
        raise ProfileError("capacity_kwh", f"profile battery: {error}") from None
    zone_name = body.get("timezone")
    try:
        zone = None if zone_name is None else ZoneInfo(str(zone_name))
    except (ZoneInfoNotFoundError, ValueError):
        raise ProfileError("timezone", f"unknown timezone {shown(zone_name)}") from None
    holidays = body.get("holidays", [])
    try:
        days = frozenset(date.fromisoformat(d) for d in holidays)
    except (TypeError, ValueError):
        raise ProfileError("holidays", f"holidays {shown(holidays)} are not YYYY-MM-DD") from None
    forecasts = body.get("forecasts", "persistence")
    if forecasts not in ("persistence", "require"):
        raise ProfileError("forecasts", f"forecasts {shown(forecasts)}: persistence or require")
    skew: float | None = default_skew_seconds
    if "max_clock_skew_seconds" in body:
        raw = body["max_clock_skew_seconds"]
        skew = None if raw is None else _profile_number(body, "max_clock_skew_seconds", 0.0)
    topics = Topics.for_home(home, prefix)
    if availability is not None:
        topics = replace(topics, availability=availability)
    return HomeConfig(
        home=home,
        topics=topics,
        battery=battery if contract is None else contract.battery(),
        timezone=zone if contract is None else contract.zone,
        holidays=days,
        forecasts=forecasts,
        max_clock_skew_seconds=skew,
        profile=contract,
    )


def load_profiles(path: str | Path) -> list[tuple[str, dict[str, Any]]]:
    """(home id, profile) of every home in a JSON list file (ValueError naming the problem)."""
    try:
        body = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as error:
        raise ValueError(f"cannot read --homes {str(path)!r}: {error.strerror}") from None
    except ValueError as error:
        raise ValueError(f"--homes {str(path)!r} is not JSON: {clip(str(error), 200)}") from None
    if not isinstance(body, list):
        raise ValueError(f"--homes {str(path)!r} must hold a JSON list of home profiles")
    profiles: list[tuple[str, dict[str, Any]]] = []
    for index, entry in enumerate(body):
        if not isinstance(entry, dict) or not isinstance(entry.get("home"), str):
            raise ValueError(f"--homes entry {index} must be an object with a string 'home'")
        profiles.append((entry["home"], entry))
    homes = [h for h, _ in profiles]
    if len(set(homes)) != len(homes):
        twice = next(h for h in homes if homes.count(h) > 1)
        raise ValueError(f"--homes lists home {twice!r} twice")
    return profiles


class TokenBucket:
    """`capacity` tokens, refilled at `rate_per_second`; `take` spends one if there is one.

    Args:
        capacity: the burst a home may send at once.
        rate_per_second: the sustained rate.
        clock: monotonic seconds (injectable for tests).
    """

    def __init__(
        self,
        capacity: float,
        rate_per_second: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (capacity >= 1 and rate_per_second > 0):
            raise ValueError("a token bucket needs capacity >= 1 and a rate > 0")
        self.capacity, self.rate_per_second, self._clock = capacity, rate_per_second, clock
        self._tokens, self._at = float(capacity), clock()
        self.limited = False
        """The last `take` found the bucket empty (cleared by the next one that succeeds)."""

    def take(self) -> bool:
        now = self._clock()
        self._tokens = min(self.capacity, self._tokens + (now - self._at) * self.rate_per_second)
        self._at = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            self.limited = False
            return True
        self.limited = True
        return False


@dataclass(frozen=True)
class FleetLimits:
    """How much one home may send: a burst and a sustained rate (`TokenBucket`)."""

    burst: float = DEFAULT_BURST
    rate_per_second: float = DEFAULT_RATE_PER_SECOND


Submit = Callable[[Callable[[], list[Decision]]], Future[list[Decision]]]
"""Runs a batch call elsewhere and returns its future (`Fleet.begin`)."""


@dataclass(frozen=True)
class Round:
    """One reading per home, checked, its batch calls started (`Fleet.begin`, `Fleet.finish`)."""

    homes: frozenset[str]
    """The homes whose readings it holds (none twice)."""
    messages: list[Message]
    """The answers that need no decision (refusals, a repeated hour's answer)."""
    calls: list[tuple[list[tuple[HomeBridge, Pending]], Future[list[Decision]]]]
    """Each batch call's homes and readings, and its decisions to come (one row each)."""


def _batch_contexts(pending: Sequence[tuple[HomeBridge, Pending]]) -> Contexts | None:
    """The ``context`` of one batch call: None without one, one object when every row's is the
    same (homes of one tariff and battery: the request carries and the server reads it once),
    else one per row."""
    contexts = [p.context for _, p in pending if p.context is not None]
    if len(contexts) != len(pending):
        return None
    first = contexts[0]
    return first if all(c == first for c in contexts) else contexts


def _run_here(call: Callable[[], list[Decision]]) -> Future[list[Decision]]:
    """`call` run now, as a finished future (what `Fleet.finish` waits on)."""
    future: Future[list[Decision]] = Future()
    try:
        future.set_result(call())
    except Exception as error:  # re-raised by finish, as a call on another thread would be
        future.set_exception(error)
    return future


class Fleet:
    """Many homes' readings → their messages, a batch at a time (no transport).

    Args:
        client: the HTTP client every home's controller shares.
        controller_config: the controllers' settings; each battery gets a copy with its own
            ``battery_capacity_kwh`` / ``battery_power_kw``.
        prefix: topic prefix (homes' topics are ``<prefix>/<home>/...``).
        store: the state database (None: memory only).
        availability: the availability topic every home's entities use (the bridge's).
        limits: the per-home rate limit.
        default_skew_seconds: clock check of homes whose profile says nothing.
        defaults: profile keys for homes whose profile lacks them (the CLI's home options).
        clock: aware now; monotonic: seconds for the rate limit.

    `served(inputs, send_context)` says what the served model reads and whether it plans with
    a context (`HomeConfig.inputs`, `.send_context`): for every home, now and added later.
    """

    def __init__(
        self,
        client: ChorusClient,
        controller_config: ControllerConfig,
        *,
        prefix: str = "chorus",
        store: HomeStore | None = None,
        availability: str | None = None,
        limits: FleetLimits = FleetLimits(),
        default_skew_seconds: float | None = DEFAULT_MAX_CLOCK_SKEW_SECONDS,
        defaults: Mapping[str, Any] | None = None,
        clock: Callable[[], datetime] = lambda: datetime.now(UTC),
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.defaults = dict(defaults or {})
        self.client, self.controller_config = client, controller_config
        self.prefix = check_topic("topic prefix", prefix)
        self.store, self.limits, self.clock, self._monotonic = store, limits, clock, monotonic
        self.availability = availability or f"{prefix}/availability"
        self.default_skew_seconds = default_skew_seconds
        self.homes: dict[str, HomeBridge] = {}
        self._buckets: dict[str, TokenBucket] = {}
        self._unknown = TokenBucket(UNKNOWN_BURST, UNKNOWN_RATE_PER_SECOND, monotonic)
        self._controllers: dict[HomeBattery, BatteryController] = {}
        self.batch_sizes: Counter[int] = Counter()
        """Batch calls made, by their rows (bounded: at most one key per batch size)."""
        self.dropped = 0
        """Readings dropped by a rate limit or for an unknown home."""
        self.decided = 0
        """Hours decided (each home's each hour at most once)."""
        self.inputs: ServedInputs | None = None
        self.send_context = False
        self.served_model: ServedModel | None = None
        """Asked before each round until it learns what the served model reads (a fleet started
        before its server, `clients.home.served`); None: known, or not asked."""

    def served(self, inputs: ServedInputs | None, send_context: bool) -> None:
        """What the served model reads, and whether contract homes send a context with it."""
        self.inputs, self.send_context = inputs, send_context
        for bridge in self.homes.values():
            bridge.config = replace(bridge.config, inputs=inputs, send_context=send_context)

    def controller_for(self, battery: HomeBattery) -> BatteryController:
        """The controller of every home with this battery (made on first use)."""
        if battery not in self._controllers:
            config = replace(
                self.controller_config,
                battery_capacity_kwh=battery.capacity_kwh,
                battery_power_kw=battery.nominal_power_kw,
            )
            self._controllers[battery] = BatteryController(self.client, config)
        return self._controllers[battery]

    def add(self, home: str, profile: Any) -> HomeBridge:
        """Add `home` (or replace its profile, keeping its state); ProfileError if it is bad."""
        if isinstance(profile, Mapping):
            # A contract gives the battery and zone itself; the CLI's defaults do not apply.
            defaults = self.defaults
            if profile.get("contract") is not None:
                defaults = {k: v for k, v in defaults.items() if k not in CONTRACT_GIVES}
            profile = defaults | dict(profile)
        config = parse_profile(
            home,
            profile,
            self.prefix,
            availability=self.availability,
            default_skew_seconds=self.default_skew_seconds,
        )
        config = replace(config, inputs=self.inputs, send_context=self.send_context)
        previous = self.homes.get(home)
        bridge = HomeBridge(
            config, self.controller_for(config.battery), clock=self.clock, store=self.store
        )
        if previous is not None and self.store is None:
            bridge._last = previous._last  # no store to read it back from: carry it over
        self.homes[home] = bridge
        if home not in self._buckets:
            self._buckets[home] = TokenBucket(
                self.limits.burst, self.limits.rate_per_second, self._monotonic
            )
        return bridge

    def remove(self, home: str, discovery_prefix: str | None) -> list[Message]:
        """Forget `home` and return the messages that clear what it left retained."""
        bridge = self.homes.pop(home, None)
        self._buckets.pop(home, None)
        if bridge is None:
            return []
        if self.store is not None:
            self.store.remove(home)
        return bridge.clear(discovery_prefix)

    def admit(self, home: str) -> tuple[bool, list[Message]]:
        """Whether a reading of `home` may be queued, and the error to send when its rate limit
        starts refusing (once per burst). Called on the network thread: it touches only the
        buckets (a dict read and the home's own bucket)."""
        bucket = self._buckets.get(home)
        bridge = self.homes.get(home)
        if bucket is None or bridge is None:
            # Perhaps a home whose retained config is queued behind it: let it through, but all
            # unknown homes together share one bucket (`handle_batch` skips them if still unknown).
            if self._unknown.take():
                return True, []
            self.dropped += 1
            return False, []
        was_limited = bucket.limited
        if bucket.take():
            return True, []
        self.dropped += 1
        if was_limited:
            return False, []
        limits = self.limits
        error = ReadingError(
            None,
            f"home {home!r} sends more than {limits.burst:g} readings at once or "
            f"{limits.rate_per_second * 3600:g} an hour: readings are dropped until it slows "
            "down (rate limit)",
        )
        return False, bridge.refuse(error)

    def handle_batch(self, items: Sequence[tuple[str, bytes | str]]) -> list[Message]:
        """The messages that answer `items` (home, payload), in one batch call per battery.

        A home with several readings here has them decided in successive rounds, in order.
        Readings of unknown homes are skipped. Never raises for a bad payload.
        """
        messages: list[Message] = []
        rest = list(items)
        while rest:
            round_: list[tuple[str, bytes | str]] = []
            later: list[tuple[str, bytes | str]] = []
            seen: set[str] = set()
            for home, payload in rest:
                (later if home in seen else round_).append((home, payload))
                seen.add(home)
            messages += self.finish(self.begin(round_))
            rest = later
        return messages

    def begin(
        self, items: Iterable[tuple[str, bytes | str]], submit: Submit | None = None
    ) -> Round:
        """Check one reading per home of `items` and start the batch calls of the good ones.

        `submit` runs a call elsewhere (`MqttFleet`: on its call thread, while the next readings
        are checked); None: each call runs here, now. `finish` answers the round. Readings of
        unknown homes are skipped; never raises for a bad payload.
        """
        if self.served_model is not None and (served := self.served_model.poll()) is not None:
            self.served_model = None
            self.served(served.inputs, served.plans)
            log.info("the server now says what model %r reads", served.info.name)
        messages: list[Message] = []
        # One call per controller and per whether its rows carry a context (a batch's context is
        # one object for all rows, one per row, or none at all: `_batch_contexts`).
        groups: dict[
            tuple[int, bool], tuple[BatteryController, list[tuple[HomeBridge, Pending]]]
        ] = {}
        homes: list[str] = []
        for home, payload in items:
            bridge = self.homes.get(home)
            if bridge is None:
                self.dropped += 1
                log.debug("skipped a reading of unknown home %s", clip(home, MAX_SHOWN_CHARS))
                continue
            homes.append(home)
            try:
                checked = bridge.check(payload)
            except Exception as error:  # a bug on one message must not cost the others
                log.error("home %s: %s while checking a reading", home, type(error).__name__)
                messages += bridge.unhandled(error)
                continue
            if isinstance(checked, list):
                messages += checked
            else:
                key = (id(bridge.controller), checked.context is not None)
                group = groups.setdefault(key, (bridge.controller, []))
                group[1].append((bridge, checked))
        calls: list[tuple[list[tuple[HomeBridge, Pending]], Future[list[Decision]]]] = []
        for controller, pending in groups.values():
            observations = np.stack([p.observation for _, p in pending]).astype(np.float64)
            self.batch_sizes[len(pending)] += 1
            call = partial(  # bounded by its deadline
                controller.decide_batch, observations, _batch_contexts(pending)
            )
            calls.append((pending, _run_here(call) if submit is None else submit(call)))
        return Round(frozenset(homes), messages, calls)

    def finish(self, round_: Round) -> list[Message]:
        """The messages that answer `round_`: its refusals and, once its calls have returned,
        each decided home's setpoint (stored first, in one transaction)."""
        messages = list(round_.messages)
        decided: list[tuple[HomeBridge, Pending, Decision, float]] = []
        for pending, call in round_.calls:
            decisions = call.result()
            # Every home of a group has this battery: its setpoints in one vectorised step.
            battery = pending[0][0].config.battery
            actions = np.array([float(d.action[0]) for d in decisions])
            socs = np.array([HomeBridge.soc(p) for _, p in pending])
            powers = setpoint_w(actions, socs, battery).tolist()
            decided += [
                (b, p, d, w) for (b, p), d, w in zip(pending, decisions, powers, strict=True)
            ]
        # One commit for the whole round, after the calls (no lock held over the network).
        with self.store.transaction() if self.store is not None else _nothing():
            for bridge, checked, decision, power_w in decided:
                messages += bridge.answer(checked, decision, power_w)
        self.decided += len(decided)
        return messages

    def discovery(self, prefix: str) -> list[Message]:
        """Every home's Home Assistant discovery configs."""
        return [m for bridge in self.homes.values() for m in bridge.discovery(prefix)]


class _nothing:
    """A context manager that does nothing (no store: no transaction)."""

    def __enter__(self) -> None:
        return None

    def __exit__(self, *_: object) -> None:
        return None


@dataclass(frozen=True)
class _Inbound:
    kind: str  # "readings", "config", "status"
    home: str
    payload: bytes
    mid: int
    qos: int


@dataclass(frozen=True)
class _Flight:
    round: Round
    readings: list[_Inbound]


class MqttFleet(MqttRunner[_Inbound]):
    """Runs a `Fleet` on an MQTT broker until `stop()` (the wiring: `MqttRunner`).

    Args:
        fleet: the homes.
        broker: the broker (its client id keys the persistent session: one per bridge).
        discovery_prefix: Home Assistant's discovery prefix; None: no discovery messages.
        share_group: MQTT 5 shared-subscription group of the readings (None: not shared).
        max_batch: most readings per batch call.
        batch_wait_seconds: longest a reading waits for its batch to fill.
    """

    log = log

    def __init__(
        self,
        fleet: Fleet,
        broker: BrokerConfig,
        *,
        discovery_prefix: str | None = DEFAULT_DISCOVERY_PREFIX,
        share_group: str | None = None,
        max_batch: int = DEFAULT_MAX_BATCH,
        batch_wait_seconds: float = DEFAULT_BATCH_WAIT_SECONDS,
    ) -> None:
        if discovery_prefix is not None:
            check_topic("discovery prefix", discovery_prefix)
        if share_group is not None:
            check_topic("share group", share_group, levels=False)
        if max_batch < 1 or not 0 <= batch_wait_seconds <= 10:
            raise ValueError("need max_batch >= 1 and 0 <= batch_wait_seconds <= 10")
        self.fleet, self.share_group = fleet, share_group
        self.max_batch, self.batch_wait_seconds = max_batch, batch_wait_seconds
        self.decisions = 0
        # One thread makes the batch calls, so the next readings are checked (and the last
        # round answered) while a round's call waits for the server; one round in flight.
        self._calls = ThreadPoolExecutor(1, thread_name_prefix="chorus-fleet-call")
        self._in_flight: _Flight | None = None
        self.overlapped = 0
        """Rounds checked while the round before was still waiting for its calls."""
        # Manual acks: a reading is acknowledged once its answer is stored and sent.
        super().__init__(
            broker,
            broker.client_id or f"{CLIENT_ID_PREFIX}fleet-{fleet.prefix}",
            fleet.availability,
            discovery_prefix,
            fleet.clock,
            manual_ack=True,
            inbox_size=MAX_INBOX,
        )

    @property
    def readings_filter(self) -> str:
        plain = f"{self.fleet.prefix}/+/readings"
        return plain if self.share_group is None else f"$share/{self.share_group}/{plain}"

    def _filters(self) -> list[str]:
        return [self.readings_filter, f"{self.fleet.prefix}/+/config"]

    def _describe(self) -> str:
        return f", {len(self.fleet.homes)} homes"

    def _decided(self) -> int:
        return self.decisions

    def _connect_properties(self, connect: Properties) -> None:
        connect.ReceiveMaximum = min(65535, self.max_batch * 4)  # readings unacked at once

    def _on_message(self, client: mqtt.Client, userdata: Any, message: mqtt.MQTTMessage) -> None:
        topic = message.topic
        if topic == self.status_topic:
            kind, home = "status", ""
        else:
            home, _, kind = topic.removeprefix(f"{self.fleet.prefix}/").partition("/")
        if kind == "readings":
            admitted, errors = self.fleet.admit(home)
            if not admitted:  # flooding or unknown: dropped here, never queued
                self._publish(errors)
                self._ack(message.mid, message.qos)
                return
        elif kind not in ("config", "status"):
            self._ack(message.mid, message.qos)
            return
        self._inbox.put(_Inbound(kind, home, bytes(message.payload), message.mid, message.qos))

    def _serve(self, item: _Inbound) -> None:
        items = self._gather(item)
        others = [i for i in items if i.kind != "readings"]
        if others:
            self._land()  # a config may add or remove a home of the round in flight
            for other in others:
                try:
                    self._handle_other(other)
                except Exception as error:  # one message must never end the bridge
                    self._survive([other], error)
                self._ack(other.mid, other.qos)
        self._pipeline([i for i in items if i.kind == "readings"])

    def _pipeline(self, readings: list[_Inbound]) -> None:
        """Answer `readings` in rounds of one reading per home, each round's calls made while
        the next round is checked; a home's reading waits while its last one is in flight (its
        answer decides whether this one repeats an hour). Returns with a round still in flight
        only when more messages wait (the next `_serve` lands it)."""
        while readings or self._in_flight is not None:
            busy = frozenset() if self._in_flight is None else self._in_flight.round.homes
            now: list[_Inbound] = []
            later: list[_Inbound] = []
            seen: set[str] = set()
            for reading in readings:
                (later if reading.home in busy or reading.home in seen else now).append(reading)
                seen.add(reading.home)
            started = self._take_off(now) if now else None
            if started is not None and self._in_flight is not None:
                self.overlapped += 1
            self._land()
            self._in_flight, readings = started, later
            if not readings and not self._inbox.empty():
                return

    def _take_off(self, readings: list[_Inbound]) -> _Flight | None:
        """`readings` checked and their calls submitted (None: answered already, as a batch
        `Fleet.begin` failed on)."""
        try:
            started = self.fleet.begin([(r.home, r.payload) for r in readings], self._calls.submit)
        except Exception as error:  # one batch must never end the bridge
            self._survive(readings, error)
            for reading in readings:
                self._ack(reading.mid, reading.qos)
            return None
        return _Flight(started, readings)

    def _land(self) -> None:
        """Answer the round in flight, if any, then acknowledge its readings."""
        flight, self._in_flight = self._in_flight, None
        if flight is None:
            return
        try:
            decided = self.fleet.decided
            self._publish(self.fleet.finish(flight.round))
            self.decisions += self.fleet.decided - decided
            log.info(
                "answered %d readings: %d decided in %d batch calls",
                len(flight.readings),
                self.fleet.decided - decided,
                len(flight.round.calls),
            )
        except Exception as error:  # one batch must never end the bridge
            self._survive(flight.readings, error)
        for reading in flight.readings:  # stored and published: the broker may forget it
            self._ack(reading.mid, reading.qos)

    def _idle(self) -> None:
        # No landing here: `run` calls this before every message, and a round is left in flight
        # only when the next message is already waiting (`_pipeline`).
        quiet_s = time.monotonic() - self._said_online_at
        if quiet_s > AVAILABILITY_REPEAT_SECONDS and self.connected.is_set():
            self._say_online()

    def _shut_down(self) -> None:
        self._land()
        self._calls.shutdown(wait=True)
        super()._shut_down()

    def _configure(self, item: _Inbound) -> None:
        home = item.home
        if not item.payload:  # the retained config was cleared: the home leaves the fleet
            if home in self.fleet.homes:
                log.info("home %s removed", clip(home, MAX_SHOWN_CHARS))
                self._publish(self.fleet.remove(home, self.discovery_prefix))
            return
        try:
            if len(item.payload) > MAX_PAYLOAD_BYTES:
                raise ProfileError(None, f"config has {len(item.payload)} bytes; at most "
                                   f"{MAX_PAYLOAD_BYTES}")  # fmt: skip
            profile = json.loads(item.payload)
            bridge = self.fleet.add(home, profile)
        except (ValueError, RecursionError) as error:
            field = error.field if isinstance(error, ProfileError) else None
            text = clip(str(error), 500)
            log.error("home %s: bad config: %s", clip(home, MAX_SHOWN_CHARS), text)
            try:
                topics = Topics.for_home(home, self.fleet.prefix)
            except ValueError:
                return
            problem = {"timestamp": None, "field": field, "message": f"bad config: {text}"}
            self._publish([Message(topics.error, json.dumps(problem))])
            return
        if self.discovery_prefix is not None:
            self._publish(bridge.discovery(self.discovery_prefix))

    def _gather(self, first: _Inbound) -> list[_Inbound]:
        """`first` and what follows it within the batch wait, up to `max_batch` readings."""
        items = [first]
        readings = int(first.kind == "readings")
        until = time.monotonic() + self.batch_wait_seconds
        while readings < self.max_batch:
            left = until - time.monotonic()
            try:
                item = self._inbox.get(timeout=left) if left > 0 else self._inbox.get_nowait()
            except queue.Empty:
                break
            items.append(item)
            readings += item.kind == "readings"
        return items

    def _handle_other(self, item: _Inbound) -> None:
        """A home's config, or Home Assistant's status (announce the homes again)."""
        if item.kind == "config":
            self._configure(item)
        elif item.payload == ONLINE.encode() and self.discovery_prefix is not None:
            self._publish(self.fleet.discovery(self.discovery_prefix))

    def _survive(self, items: list[_Inbound], error: Exception) -> None:
        """Log one line about a batch `_handle` failed on, and answer each of its readings as
        the single-home bridge answers a message it failed on (error and idle setpoint)."""
        log.error(
            "%s on a batch of %d messages: %s",
            type(error).__name__,
            len(items),
            clip(str(error), 300),
        )
        for item in items:
            bridge = self.fleet.homes.get(item.home)
            if item.kind == "readings" and bridge is not None:
                try:
                    self._publish(bridge.unhandled(error))
                except Exception:  # the bridge must outlive this batch too
                    log.exception("could not answer a reading of the failed batch")
