"""The fleet bridge's parts without a broker or a server (issue #31): the token bucket, the SQLite
store (restart, bounds, a corrupt row), home profiles, setpoint validity and the Home Assistant
discovery payloads checked against the keys HA's MQTT sensor documents."""

from __future__ import annotations

import json
import logging
import sqlite3
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest

from clients.client import ChorusClient
from clients.controller import BatteryController, Decision, Source
from clients.home.bridge import (
    MAX_STATE_CHARS,
    SOURCES,
    HomeBridge,
    HomeConfig,
    Message,
    Topics,
    expiry_seconds,
)
from clients.home.fleet import ProfileError, TokenBucket, load_profiles, parse_profile
from clients.home.store import HomeStore, StoredMessage
from tests.clients.home.test_bridge_mqtt import _reading_at

NOW = datetime(2023, 1, 1, 13, tzinfo=UTC)
HOME = "h1"

# ---- token bucket -------------------------------------------------------------------------------


def test_the_token_bucket_allows_a_burst_then_the_rate() -> None:
    now = [100.0]
    bucket = TokenBucket(capacity=2, rate_per_second=0.5, clock=lambda: now[0])
    assert [bucket.take(), bucket.take(), bucket.take()] == [True, True, False]
    assert bucket.limited
    now[0] += 1.0  # half a token: still empty
    assert not bucket.take()
    now[0] += 1.0  # 0.5 + 0.5 = one token
    assert bucket.take() and not bucket.limited and not bucket.take()
    now[0] += 100.0  # refills to the capacity, never beyond
    assert [bucket.take(), bucket.take(), bucket.take()] == [True, True, False]
    with pytest.raises(ValueError, match="token bucket"):
        TokenBucket(0, 1.0)


# ---- the SQLite store ---------------------------------------------------------------------------


def _messages(hour: int) -> tuple[StoredMessage, ...]:
    until = NOW + timedelta(hours=hour + 1)
    return (StoredMessage("chorus/h1/setpoint", json.dumps({"hour": hour}), True, until),)


def test_the_store_keeps_the_last_hour_across_a_reopen_and_bounds_the_history(
    tmp_path: Path,
) -> None:
    path = tmp_path / "state.db"
    store = HomeStore(path, max_rows_per_home=3)
    for hour in range(5):
        assert store.put(HOME, NOW + timedelta(hours=hour), {"hour": hour}, _messages(hour))
    assert not store.put(HOME, NOW + timedelta(hours=4), {"again": True}, _messages(99))
    store.put("other", NOW, {}, _messages(0))
    store.close()
    again = HomeStore(path, max_rows_per_home=3)
    last = again.last(HOME)
    assert last is not None and last.stamp == NOW + timedelta(hours=4)
    assert last.messages == _messages(4)  # the first answer stood
    assert [r["hour"] for _, r in again.history(HOME)] == [2, 3, 4]  # bounded to 3 rows
    assert len(again.hours()) == 4 and again.hours("other") == [("other", int(NOW.timestamp()))]
    mode = sqlite3.connect(path).execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"
    again.remove(HOME)
    assert again.last(HOME) is None and again.hours(HOME) == []


def test_a_corrupt_row_is_skipped_and_logged(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "state.db"
    store = HomeStore(path)
    store.put(HOME, NOW, {"hour": 0}, _messages(0))
    store.put(HOME, NOW + timedelta(hours=1), {"hour": 1}, _messages(1))
    with sqlite3.connect(path) as db:  # a disk fault or a hand edit in the newest row
        db.execute("UPDATE hours SET answer = '{not json', reading = 'x' WHERE hour_utc = ?",
                   (int((NOW + timedelta(hours=1)).timestamp()),))  # fmt: skip
    with caplog.at_level(logging.ERROR, logger="chorus.bridge.store"):
        last = HomeStore(path).last(HOME)
        history = HomeStore(path).history(HOME)
    assert last is not None and last.stamp == NOW  # the readable hour before it
    assert [r for _, r in history] == [{"hour": 0}]
    assert "skipping an unreadable stored hour" in caplog.text


def test_a_file_that_is_not_a_database_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "state.db"
    path.write_bytes(b"this is not SQLite" * 100)
    with pytest.raises(ValueError, match="cannot open the state database"):
        HomeStore(path)


def test_a_bridge_on_a_store_answers_a_repeat_after_a_restart_without_deciding(
    tmp_path: Path,
) -> None:
    """The stored answer is the one HomeBridge republishes: no controller call at all (the
    client points at a closed port, so a decision would be a fallback, not this answer)."""
    store = HomeStore(tmp_path / "state.db")
    stored = (
        StoredMessage("chorus/h1/setpoint", '{"power_w": 123.0}', True, None),
        StoredMessage("chorus/h1/diversity", '{"action_std": 0.1}', True, None),
    )
    store.put(HOME, NOW, {}, stored)
    with ChorusClient("http://127.0.0.1:9") as client:
        bridge = HomeBridge(
            HomeConfig(HOME, Topics.for_home(HOME)),
            BatteryController(client),
            clock=lambda: NOW,
            store=store,
        )
        assert [m.stored() for m in bridge.handle(_reading_at(NOW))] == list(stored)
        (error,) = bridge.handle(_reading_at(NOW - timedelta(hours=1)))  # stale after restart
        assert "older than the last hour answered" in error.payload
    assert bridge.decisions == 0


# ---- profiles -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "field", "text"),
    [
        ({"capacity_kwh": "ten"}, "capacity_kwh", "is not a number"),
        ({"capacity_kwh": -1}, "capacity_kwh", "must be > 0"),
        ({"timezone": "Mars/Olympus"}, "timezone", "unknown timezone"),
        ({"holidays": ["12/25"]}, "holidays", "YYYY-MM-DD"),
        ({"forecasts": "guess"}, "forecasts", "persistence or require"),
        ({"colour": "red"}, "colour", "unknown profile key"),
        ({"home": "h2"}, "home", "profile of 'h2'"),
        ([1, 2], None, "a home profile is a JSON object"),
    ],
)
def test_a_bad_profile_names_its_key(body: Any, field: str | None, text: str) -> None:
    with pytest.raises(ProfileError, match=text) as caught:
        parse_profile(HOME, body, "chorus")
    assert caught.value.field == field


def test_a_profile_sets_the_home_config(tmp_path: Path) -> None:
    config = parse_profile(
        HOME,
        {"capacity_kwh": 10, "nominal_power_kw": 4, "timezone": "Europe/Berlin",
         "holidays": ["2023-12-25"], "max_clock_skew_seconds": None},
        "fleet", availability="fleet/availability",
    )  # fmt: skip
    assert (config.battery.capacity_kwh, config.battery.nominal_power_kw) == (10.0, 4.0)
    assert str(config.timezone) == "Europe/Berlin" and config.max_clock_skew_seconds is None
    assert config.topics.readings == "fleet/h1/readings"
    assert config.topics.availability == "fleet/availability"
    path = tmp_path / "homes.json"
    path.write_text(json.dumps([{"home": "a"}, {"home": "b", "capacity_kwh": 3.3}]))
    assert [h for h, _ in load_profiles(path)] == ["a", "b"]
    path.write_text(json.dumps([{"home": "a"}, {"home": "a"}]))
    with pytest.raises(ValueError, match="lists home 'a' twice"):
        load_profiles(path)


# ---- setpoints a device can trust ---------------------------------------------------------------


@pytest.fixture
def bridge() -> HomeBridge:
    client = ChorusClient("http://127.0.0.1:9")  # never called: answers are made from decisions
    return HomeBridge(
        HomeConfig(HOME, Topics.for_home(HOME)), BatteryController(client), clock=lambda: NOW
    )


def _answer(bridge: HomeBridge, sigma_cv: Any = None) -> list[Message]:
    import numpy as np

    checked = bridge.check(_reading_at(NOW))
    assert not isinstance(checked, list)
    decision = Decision(
        np.array([0.25]), Source.SERVER, action_std=np.array([0.1]),
        sigma_cv=None if sigma_cv is None else np.array([sigma_cv]),
    )  # fmt: skip
    return bridge.answer(checked, decision)


def test_a_setpoint_is_valid_until_the_end_of_its_hour_and_expires_then(
    bridge: HomeBridge,
) -> None:
    setpoint, diversity = _answer(bridge)
    body = json.loads(setpoint.payload)
    assert body["valid_until"] == "2023-01-01T14:00:00+00:00"
    assert setpoint.expires_at == NOW + timedelta(hours=1) == diversity.expires_at
    assert expiry_seconds(setpoint, NOW + timedelta(minutes=2)) == 58 * 60
    assert expiry_seconds(setpoint, NOW + timedelta(hours=2)) == 1  # never 0 ("never expires")
    # The idle answer of a bad reading holds until the end of the clock's hour.
    _, idle = bridge.handle("{not json")
    assert json.loads(idle.payload)["valid_until"] == "2023-01-01T14:00:00+00:00"
    # Removal clears every retained topic the home had: empty retained payloads.
    cleared = bridge.clear("homeassistant")
    assert all(m.retain and m.payload == "" for m in cleared)
    assert {m.topic for m in cleared} >= {setpoint.topic, diversity.topic}
    assert {m.topic for m in bridge.discovery("homeassistant")} <= {m.topic for m in cleared}


def test_replays_without_a_clock_check_never_expire() -> None:
    client = ChorusClient("http://127.0.0.1:9")
    config = HomeConfig(HOME, Topics.for_home(HOME), max_clock_skew_seconds=None)
    setpoint, _ = _answer(HomeBridge(config, BatteryController(client)))
    assert setpoint.expires_at is None and json.loads(setpoint.payload)["valid_until"]


# ---- discovery as Home Assistant documents it ---------------------------------------------------

SENSOR_KEYS = frozenset(
    {
        "availability", "availability_mode", "availability_template", "availability_topic",
        "default_entity_id", "device", "device_class", "enabled_by_default", "encoding",
        "entity_category", "entity_picture", "expire_after", "force_update", "icon",
        "json_attributes_template", "json_attributes_topic", "last_reset_value_template", "name",
        "object_id", "options", "origin", "payload_available", "payload_not_available",
        "platform", "qos", "state_class", "state_topic", "suggested_display_precision",
        "unique_id", "unit_of_measurement", "value_template",
    }
)  # fmt: skip
"""The MQTT sensor's configuration variables (home-assistant.io/integrations/sensor.mqtt)."""
AVAILABILITY_KEYS = frozenset({"topic", "payload_available", "payload_not_available",
                               "value_template"})  # fmt: skip
DEVICE_KEYS = frozenset(
    {"configuration_url", "connections", "hw_version", "identifiers", "manufacturer", "model",
     "model_id", "name", "serial_number", "suggested_area", "sw_version", "via_device"}
)  # fmt: skip
ORIGIN_KEYS = frozenset({"name", "sw_version", "support_url"})
STATE_CLASSES = frozenset({"measurement", "measurement_angle", "total", "total_increasing"})
ENTITY_CATEGORIES = frozenset({"config", "diagnostic"})
NUMERIC = {"setpoint", "action", "action_std", "sigma_cv"}


def test_every_discovery_payload_uses_only_documented_keys(bridge: HomeBridge) -> None:
    configs = {m.topic: json.loads(m.payload) for m in bridge.discovery("homeassistant")}
    assert len(configs) == 6
    for topic, config in configs.items():
        key = topic.split("/")[2].removeprefix(f"chorus_{HOME}_")
        assert set(config) <= SENSOR_KEYS, (topic, set(config) - SENSOR_KEYS)
        assert "object_id" not in config  # deprecated in HA 2025.10, gone in 2026.4
        assert config["default_entity_id"] == f"sensor.{config['unique_id']}"
        assert isinstance(config["state_topic"], str) and config["state_topic"]
        assert config["availability"] and config["availability_mode"] == "all"
        for entry in config["availability"]:
            assert set(entry) <= AVAILABILITY_KEYS and entry["topic"]
        assert config["availability"][0]["topic"] == bridge.config.topics.availability
        assert set(config["device"]) <= DEVICE_KEYS and config["device"]["identifiers"]
        assert set(config["origin"]) <= ORIGIN_KEYS and config["origin"]["name"] == "Chorus"
        assert config.get("state_class", "measurement") in STATE_CLASSES
        assert config.get("entity_category", "diagnostic") in ENTITY_CATEGORIES
        if key in NUMERIC:
            assert config["state_class"] == "measurement", key
        if key in ("action_std", "sigma_cv", "error"):
            assert config["entity_category"] == "diagnostic", key
        if key != "error":
            assert config["expire_after"] == 3600, key
    source = configs[f"homeassistant/sensor/chorus_{HOME}_source/config"]
    assert source["device_class"] == "enum" and source["options"] == list(SOURCES)
    assert {s.value for s in Source} == set(SOURCES)
    assert "unit_of_measurement" not in source and "state_class" not in source  # HA refuses both


def test_discovery_templates_render_nulls_unavailable_and_states_within_255(
    bridge: HomeBridge,
) -> None:
    jinja2 = pytest.importorskip("jinja2")
    environment = jinja2.Environment()
    configs = {
        m.topic.split("/")[2].removeprefix(f"chorus_{HOME}_"): json.loads(m.payload)
        for m in bridge.discovery("homeassistant")
    }
    setpoint, diversity = _answer(bridge, sigma_cv=None)

    def render(template: str, payload: str) -> str:
        return str(environment.from_string(template).render(value_json=json.loads(payload)))

    sigma = configs["sigma_cv"]
    value_availability = sigma["availability"][1]
    assert render(value_availability["value_template"], diversity.payload) == "offline"
    spread = configs["action_std"]["availability"][1]["value_template"]
    assert render(spread, diversity.payload) == "online"
    assert (
        float(render(configs["setpoint"]["value_template"], setpoint.payload))
        == json.loads(setpoint.payload)["power_w"]
    )
    assert render(configs["source"]["value_template"], setpoint.payload) == "server"
    long_error = json.dumps({"timestamp": None, "field": None, "message": "x" * 1000})
    assert len(render(configs["error"]["value_template"], long_error)) == MAX_STATE_CHARS
    by_topic = {setpoint.topic: setpoint.payload, diversity.topic: diversity.payload}
    for key, config in configs.items():
        if config["state_topic"] in by_topic:
            state = render(config["value_template"], by_topic[config["state_topic"]])
            assert 0 < len(state) <= MAX_STATE_CHARS, key
