"""The home-system examples (examples/node-red, examples/home-assistant) publish readings in the
home contract: they parse, have the keys their systems document, and what they publish is read
by `clients.home.profile.home_observation` as the hand-computed hour (the Node-RED function runs
under node when it is installed, the blueprint's template under jinja2)."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
from collections.abc import Mapping
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import pytest
import yaml

from bundles.manifest import read_manifest
from clients.home.bridge import Topics
from clients.home.features import ReadingError, ServedInputs, observation_dict
from clients.home.profile import home_observation, profile_from_dict
from tests import REPO_ROOT

EXAMPLES = REPO_ROOT / "examples"
FLOW = EXAMPLES / "node-red" / "chorus-flow.json"
BLUEPRINT = EXAMPLES / "home-assistant" / "chorus_readings.yaml"
BERLIN = ZoneInfo("Europe/Berlin")
PERCENT_HOME = profile_from_dict(
    {"capacity_kwh": 10, "charge_power_kw": 5, "discharge_power_kw": 5, "soc_unit": "percent"}
    | {"timezone": "Europe/Berlin"}
)
SDP = ServedInputs.from_description(
    read_manifest(REPO_ROOT / "service" / "models" / "sdp").inputs.model_dump()
)
CONTRACT_FIELDS = {"timestamp", "pv_kwh", "net_kwh", "battery_kwh", "soc", "price_per_kwh"}


def _nodes() -> list[dict[str, Any]]:
    nodes = json.loads(FLOW.read_text(encoding="utf-8"))
    assert isinstance(nodes, list) and all(isinstance(n, dict) for n in nodes)
    return nodes


def _one(nodes: list[dict[str, Any]], kind: str) -> dict[str, Any]:
    (node,) = [n for n in nodes if n["type"] == kind]
    return node


def test_the_node_red_flow_is_an_importable_flow_wired_to_the_contract() -> None:
    nodes = _nodes()
    ids = {n["id"] for n in nodes}
    assert len(ids) == len(nodes)
    tab = _one(nodes, "tab")
    for node in nodes:
        if node["type"] not in ("tab", "mqtt-broker"):
            assert node["z"] == tab["id"]
        for output in node.get("wires", []):
            assert set(output) <= ids, node["id"]
        if "broker" in node and node["type"] != "mqtt-broker":
            assert node["broker"] in ids
    function, out, tick = _one(nodes, "function"), _one(nodes, "mqtt out"), _one(nodes, "inject")
    inputs = [n for n in nodes if n["type"] == "mqtt in"]
    assert len(inputs) >= 5 and all(n["wires"] == [[function["id"]]] for n in inputs)
    assert (tick["crontab"], tick["topic"], tick["wires"]) == (
        "0 * * * *",
        "tick",
        [[function["id"]]],
    )
    assert out["id"] in function["wires"][0]
    # The topic comes from msg.topic; a reading is never retained (an old one would be stale).
    assert (out["topic"], out["retain"], out["qos"]) == ("", "false", "1")
    code = function["func"]
    topics = re.findall(r'"([^"]+/state|[^"]+/attributes/[^"]+)": "', code)
    assert sorted(topics) == sorted(n["topic"] for n in inputs)
    # Statically: the payload is the contract's fields, on the bridge's readings topic.
    assert "msg.topic = `${CONFIG.prefix}/${CONFIG.home}/readings`" in code
    assigned = set(re.findall(r"reading\.(\w+) =", code)) | {"timestamp"}
    assert assigned >= CONTRACT_FIELDS


def _hour(h: int, minute: int = 0) -> int:
    """Milliseconds since the epoch of 2024-03-04 h:minute in Berlin."""
    return int(datetime(2024, 3, 4, h, minute, tzinfo=BERLIN).timestamp() * 1000)


HARNESS = """
const fs = require("fs");
const [code, events] = JSON.parse(fs.readFileSync(process.argv[2], "utf8"));
const store = {};
const context = {get: k => store[k], set: (k, v) => { store[k] = v; }};
const warnings = [];
const node = {warn: m => warnings.push(String(m))};
const env = {get: () => undefined};
const fn = new Function("msg", "node", "context", "flow", "global", "env", code);
const outputs = [];
for (const e of events) {
    Date.now = () => e.t;
    const out = fn({topic: e.topic, payload: e.payload}, node, context, {}, {}, env);
    outputs.push(out ? {topic: out.topic, payload: out.payload} : null);
}
console.log(JSON.stringify({outputs, warnings}));
"""


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")
def test_the_node_red_function_integrates_the_hour_into_a_contract_reading(tmp_path: Path) -> None:
    code = _one(_nodes(), "function")["func"]
    state = "homeassistant/statestream/sensor/{}/state"
    events = [
        {"t": _hour(10, 50), "topic": state.format("pv_power"), "payload": "1800"},
        {"t": _hour(11), "topic": "tick", "payload": ""},  # first tick: a partial hour, no reading
        {"t": _hour(11), "topic": state.format("pv_power"), "payload": "2000"},
        {"t": _hour(11), "topic": state.format("grid_power"), "payload": "500"},
        {"t": _hour(11), "topic": state.format("battery_power"), "payload": "1000"},
        {"t": _hour(11), "topic": state.format("electricity_price"), "payload": "0.25"},
        {"t": _hour(11, 30), "topic": state.format("pv_power"), "payload": "1000"},
        {"t": _hour(11, 30), "topic": state.format("grid_power"), "payload": "-500"},
        {"t": _hour(11, 45), "topic": state.format("electricity_price"), "payload": "0.35"},
        {"t": _hour(11, 50), "topic": state.format("battery_soc"), "payload": "55"},
        {"t": _hour(11, 55), "topic": state.format("grid_power"), "payload": "unavailable"},
        {"t": _hour(12), "topic": "tick", "payload": ""},
        {"t": _hour(13), "topic": "tick", "payload": ""},  # nothing changed: the values held
    ]
    script = tmp_path / "harness.js"
    script.write_text(HARNESS)
    data = tmp_path / "events.json"
    data.write_text(json.dumps([code, events]))
    done = subprocess.run(
        ["node", str(script), str(data)],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "TZ": "Europe/Berlin"},
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    outputs = result["outputs"]
    assert outputs[:11] == [None] * 11
    assert any("partial" in w for w in result["warnings"])
    assert any("unavailable is not a number" in w for w in result["warnings"])
    first, second = outputs[11], outputs[12]
    assert first["topic"] == second["topic"] == Topics.for_home("home1").readings
    # By hand: PV 2 kW for 30 min + 1 kW for 30 min; grid +0.5 kW then −0.5 kW; battery 1 kW;
    # price 0.25 for 45 min and 0.35 for 15 min (time-weighted).
    reading = first["payload"]
    assert reading["timestamp"] == "2024-03-04T12:00:00+01:00"
    assert reading["pv_kwh"] == pytest.approx(1.5)
    assert reading["net_kwh"] == pytest.approx(0.0, abs=1e-12)
    assert reading["battery_kwh"] == pytest.approx(1.0)
    assert reading["soc"] == 55
    assert reading["price_per_kwh"] == pytest.approx(0.275)
    obs = observation_dict(home_observation(reading, PERCENT_HOME, inputs=SDP))
    assert obs["non_shiftable_load"] == pytest.approx(0.5)  # net + pv − battery
    assert (obs["hour"], obs["electrical_storage_soc"]) == (12, pytest.approx(0.55))
    later = second["payload"]
    assert later["timestamp"] == "2024-03-04T13:00:00+01:00"
    assert (later["pv_kwh"], later["net_kwh"], later["battery_kwh"]) == pytest.approx(
        (1.0, -0.5, 1.0)
    )


class _BlueprintLoader(yaml.SafeLoader):
    """YAML with Home Assistant's ``!input`` tag (a blueprint input reference)."""


def _input(loader: yaml.SafeLoader, node: yaml.Node) -> dict[str, str]:
    return {"!input": str(loader.construct_scalar(node))}  # type: ignore[arg-type]


_BlueprintLoader.add_constructor("!input", _input)


def _blueprint() -> dict[str, Any]:
    document = yaml.load(BLUEPRINT.read_text(encoding="utf-8"), Loader=_BlueprintLoader)
    assert isinstance(document, dict)
    return document


def _references(value: Any) -> set[str]:
    if isinstance(value, Mapping):
        if set(value) == {"!input"}:
            return {value["!input"]}
        return set().union(*(_references(v) for v in value.values())) if value else set()
    if isinstance(value, list):
        return set().union(*(_references(v) for v in value)) if value else set()
    return set()


def test_the_blueprint_has_home_assistants_blueprint_keys() -> None:
    document = _blueprint()
    meta = document["blueprint"]
    assert {"name", "description", "domain", "input"} <= set(meta)
    assert meta["domain"] == "automation"
    assert re.fullmatch(r"\d{4}\.\d+\.\d+", meta["homeassistant"]["min_version"])
    for key, spec in meta["input"].items():
        assert {"name", "description", "selector"} <= set(spec), key
        assert len(spec["selector"]) == 1, key
    assert _references(document) == set(meta["input"])  # every input used, none undeclared
    (trigger,) = document["triggers"]
    assert (trigger["trigger"], trigger["minutes"], trigger["seconds"]) == (
        "time_pattern",
        "59",
        "50",
    )
    (action,) = document["actions"]
    assert action["action"] == "mqtt.publish"
    assert action["data"]["topic"] == "{{ topic_prefix }}/{{ home_id }}/readings"
    assert action["data"]["retain"] is False


def _render(states: dict[str, str], attributes: dict[str, Any] | None = None) -> dict[str, Any]:
    """The blueprint's payload rendered as Home Assistant would, by jinja2 with HA's helpers."""
    jinja2 = pytest.importorskip("jinja2")
    document = _blueprint()
    inputs = document["blueprint"]["input"]
    chosen = {
        "pv_energy": "sensor.pv_hourly",
        "grid_import_energy": "sensor.import_hourly",
        "grid_export_energy": "sensor.export_hourly",
        "battery_charge_energy": "sensor.charge_hourly",
        "battery_discharge_energy": "sensor.discharge_hourly",
        "battery_soc": "sensor.battery_soc",
        "price_sensor": "sensor.price",
        "price_scale": 0.01,  # the sensor is in ct/kWh
        "price_ahead_attribute": "raw_tomorrow",
    }
    variables = {
        name: chosen.get(ref["!input"], inputs[ref["!input"]].get("default"))
        for name, ref in document["variables"].items()
    }

    def to_float(value: Any, default: Any = None) -> float:
        try:
            return float(value)
        except (TypeError, ValueError):
            if default is None:
                raise
            return float(default)

    def is_number(value: Any) -> bool:
        try:
            return math.isfinite(float(value))
        except (TypeError, ValueError):
            return False

    def as_timestamp(value: Any) -> float:
        stamp = value if isinstance(value, datetime) else datetime.fromisoformat(value)
        return stamp.timestamp()

    env = jinja2.Environment()
    env.filters |= {"float": to_float, "is_number": is_number, "to_json": json.dumps}
    env.globals |= {
        "states": lambda entity: states.get(entity, "unknown"),
        "state_attr": lambda entity, name: (attributes or {}).get(name),
        "now": lambda: datetime(2024, 3, 4, 12, 59, 50, 123000, tzinfo=BERLIN),
        "timedelta": timedelta,
        "as_timestamp": as_timestamp,
    }
    topic = env.from_string(document["actions"][0]["data"]["topic"]).render(variables)
    assert topic == Topics.for_home("home1").readings
    payload = env.from_string(document["actions"][0]["data"]["payload"]).render(variables)
    reading = json.loads(payload)
    assert isinstance(reading, dict)
    return reading


STATES = {
    "sensor.pv_hourly": "1.5",
    "sensor.import_hourly": "0.25",
    "sensor.export_hourly": "0.75",
    "sensor.charge_hourly": "0.25",
    "sensor.discharge_hourly": "0.0",
    "sensor.battery_soc": "62",
    "sensor.price": "31.5",
}


def test_the_blueprint_publishes_a_contract_reading() -> None:
    hour = [
        {"start": datetime(2024, 3, 4, 12, tzinfo=BERLIN).isoformat(), "value": 31.5},
        {"start": datetime(2024, 3, 4, 13, tzinfo=BERLIN).isoformat(), "value": 20.0},
        {"start": datetime(2024, 3, 4, 14, tzinfo=BERLIN).isoformat(), "value": 40.0},
    ]
    reading = _render(STATES, {"raw_tomorrow": hour})
    assert set(reading) == CONTRACT_FIELDS | {"price_ahead_per_kwh"}
    assert reading["timestamp"] == "2024-03-04T13:00:00+01:00"  # the hour ending at 13:00
    assert reading["net_kwh"] == pytest.approx(-0.5) and reading["battery_kwh"] == 0.25
    assert reading["price_per_kwh"] == pytest.approx(0.315)
    assert reading["price_ahead_per_kwh"] == pytest.approx([0.20, 0.40])  # from 13:00 on
    obs = observation_dict(home_observation(reading, PERCENT_HOME, inputs=SDP))
    assert obs["non_shiftable_load"] == pytest.approx(0.75)  # −0.5 + 1.5 − 0.25
    assert (obs["hour"], obs["electrical_storage_soc"]) == (13, pytest.approx(0.62))
    assert obs["electricity_pricing"] == pytest.approx(0.315)


def test_an_unavailable_sensor_reaches_the_bridge_as_a_named_error() -> None:
    reading = _render({**STATES, "sensor.export_hourly": "unavailable"})
    assert "price_ahead_per_kwh" not in reading
    with pytest.raises(ReadingError) as caught:
        home_observation(reading, PERCENT_HOME, inputs=SDP)
    assert caught.value.field == "net_kwh" and "'unavailable' is not a number" in str(caught.value)
