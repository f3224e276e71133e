"""Carbon in the home contract (issue #29, item 1): a profile's ``carbon_price_per_kg`` and a
reading's ``carbon_kg_per_kwh`` / ``carbon_ahead_kg_per_kwh`` become the request context's carbon
fields (`clients.home.profile.home_context`), on hand-written readings; then through the bridge,
the fleet and a real `chorus serve` + mosquitto, where the carbon price changes the action."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from clients.home.features import ReadingError
from clients.home.profile import (
    MAX_CARBON_PRICE_PER_KG,
    ProfileError,
    home_context,
    home_observation,
    profile_from_dict,
)
from tests.clients.home.test_home_context import planned, served_inputs
from tests.service_fixtures import serving_embedded

BATTERY: dict[str, Any] = {"capacity_kwh": 10, "charge_power_kw": 5, "discharge_power_kw": 5}
SENT_BATTERY = {
    "capacity_kwh": 10.0,
    "charge_kw": 5.0,
    "discharge_kw": 5.0,
    "reserve_soc": 0.0,
    "efficiency": 0.9,
}
READING: dict[str, Any] = {
    "timestamp": "2026-12-21T05:00:00+01:00",
    "load_kwh": 0.4,
    "pv_kwh": 0.0,
    "soc": 0.0,
    "price_per_kwh": 0.3,
}
CLEAN_THEN_DIRTY = [0.05] * 2 + [0.9] * 22
"""kg/kWh: two clean hours (wind at night), then a coal-heavy day. Filling the 10 kWh battery at
5 kW takes both clean hours, so a home that prices carbon charges at full power now: 0.5."""
FULL_CHARGE = 0.5
"""5 kW for an hour into 10 kWh."""


def profile(**fields: Any) -> Any:
    return profile_from_dict({**BATTERY, **fields})


# --- the profile ---------------------------------------------------------------------------------


def test_the_profile_reads_a_carbon_price_and_none_means_not_priced() -> None:
    assert profile(carbon_price_per_kg="0.1").carbon_price_per_kg == 0.1  # a numeric string
    assert profile(carbon_price_per_kg=0).carbon_price_per_kg == 0.0
    assert profile().carbon_price_per_kg is None
    assert profile(carbon_price_per_kg=None).carbon_price_per_kg is None


@pytest.mark.parametrize(
    ("price", "words"),
    [
        (-0.1, "must be in 0..10"),
        (80, "per tonne / 1000"),  # €80 per tonne sent as per kg
        (math.nan, "must be in 0..10"),
        ("dear", "is not a number"),
        (True, "is not a number"),
    ],
)
def test_a_bad_carbon_price_is_refused_naming_the_field(price: Any, words: str) -> None:
    assert MAX_CARBON_PRICE_PER_KG == 10.0
    with pytest.raises(ProfileError, match=words) as caught:
        profile(carbon_price_per_kg=price)
    assert caught.value.field == "carbon_price_per_kg"


# --- the context ---------------------------------------------------------------------------------


def test_the_hours_intensity_is_held_with_the_profiles_price() -> None:
    context = home_context({**READING, "carbon_kg_per_kwh": "0.42"}, profile(carbon_price_per_kg=1))
    assert context == {
        "import_prices": [0.3],
        "carbon_kg_per_kwh": [0.42],
        "carbon_price_per_kg": 1.0,
        "battery": SENT_BATTERY,
    }


def test_intensities_ahead_win_over_the_hours() -> None:
    reading = {**READING, "carbon_kg_per_kwh": 0.42, "carbon_ahead_kg_per_kwh": [0.05, "0.9"]}
    context = home_context(reading, profile(carbon_price_per_kg=0.25))
    assert context["carbon_kg_per_kwh"] == [0.05, 0.9]
    assert context["carbon_price_per_kg"] == 0.25


@pytest.mark.parametrize(
    ("carbon", "price"),
    [
        ({"carbon_kg_per_kwh": 0.42}, None),  # an intensity, but carbon has no price
        ({"carbon_ahead_kg_per_kwh": [0.05, 0.9]}, None),
        ({}, 0.1),  # a price, but no intensity
    ],
)
def test_one_of_intensity_and_price_alone_plans_without_carbon(
    carbon: dict[str, Any], price: float | None
) -> None:
    context = home_context({**READING, **carbon}, profile(carbon_price_per_kg=price))
    assert context == {"import_prices": [0.3], "battery": SENT_BATTERY}


@pytest.mark.parametrize(
    ("carbon", "field", "words"),
    [
        ({"carbon_kg_per_kwh": 6}, "carbon_kg_per_kwh", "outside 0..5 kg_CO2/kWh"),
        ({"carbon_kg_per_kwh": "-0.1"}, "carbon_kg_per_kwh", "outside 0..5"),
        ({"carbon_kg_per_kwh": "low"}, "carbon_kg_per_kwh", "is not a number"),
        ({"carbon_kg_per_kwh": None}, "carbon_kg_per_kwh", "is not a number"),
        ({"carbon_ahead_kg_per_kwh": [0.1, 420]}, "carbon_ahead_kg_per_kwh", "[1] = 420"),
        ({"carbon_ahead_kg_per_kwh": 0.1}, "carbon_ahead_kg_per_kwh", "must be a list"),
        ({"carbon_ahead_kg_per_kwh": [0.1] * 49}, "carbon_ahead_kg_per_kwh", "1..48 numbers"),
        ({"carbon_ahead_kg_per_kwh": [0.1, "x"]}, "carbon_ahead_kg_per_kwh[1]", "not a number"),
    ],
)
@pytest.mark.parametrize("price", [0.1, None])
def test_a_bad_intensity_is_a_reading_error_priced_or_not(
    carbon: dict[str, Any], field: str, words: str, price: float | None
) -> None:
    with pytest.raises(ReadingError) as caught:
        home_context({**READING, **carbon}, profile(carbon_price_per_kg=price))
    assert caught.value.field == field
    assert words in str(caught.value)


# --- the bridge and the fleet, against a real server ---------------------------------------------


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with serving_embedded(tmp_path_factory, "home") as base:
        yield base


@pytest.mark.integration
def test_the_server_plans_carbon_as_a_dearer_import_price(url: str) -> None:
    """Flat 0.3 per kWh, an empty battery: nothing to gain, no charge. Priced at 1 per kg, the
    clean hours cost 0.35 and the dirty ones 1.2: the battery charges at full power now, exactly
    the action planned for those import prices without carbon (pₖ + λ·cₖ, design §2)."""
    home = profile(carbon_price_per_kg=1)
    reading = {**READING, "carbon_ahead_kg_per_kwh": CLEAN_THEN_DIRTY}
    observation = home_observation(reading, home, inputs=served_inputs(url)).tolist()
    carbon = home_context(reading, home)
    unpriced = home_context(reading, profile())
    as_prices = {**unpriced, "import_prices": [0.3 + 1.0 * c for c in CLEAN_THEN_DIRTY]}
    assert as_prices["import_prices"][:3] == pytest.approx([0.35, 0.35, 1.2])
    assert planned(url, observation, unpriced) == 0.0
    assert planned(url, observation, carbon) == FULL_CHARGE
    assert planned(url, observation, as_prices) == FULL_CHARGE


@pytest.mark.integration
def test_the_fleet_sends_a_contract_homes_carbon(url: str) -> None:
    """Two fleet homes in one batch, the same reading: the one whose contract prices carbon
    charges, the other holds; each is what the server plans for its own context."""
    from clients.client import ChorusClient
    from clients.controller import ControllerConfig
    from clients.home.fleet import Fleet

    with ChorusClient(url) as client:
        fleet = Fleet(
            client, ControllerConfig(model="home", deadline_seconds=5), default_skew_seconds=None
        )
        fleet.add("green", {"contract": {**BATTERY, "carbon_price_per_kg": "1"}})
        fleet.add("plain", {"contract": BATTERY})
        fleet.served(served_inputs(url), True)
        reading = json.dumps({**READING, "carbon_ahead_kg_per_kwh": CLEAN_THEN_DIRTY})
        messages = fleet.handle_batch([("green", reading), ("plain", reading)])
    actions = {
        m.topic.split("/")[1]: json.loads(m.payload)["action"]
        for m in messages
        if m.topic.endswith("setpoint")
    }
    assert (actions["plain"], actions["green"]) == (0.0, FULL_CHARGE)
    home = fleet.homes["green"].config.profile
    assert home is not None and home.carbon_price_per_kg == 1.0
    decoded = json.loads(reading)
    observation = home_observation(decoded, home, inputs=served_inputs(url)).tolist()
    assert actions["green"] == planned(url, observation, home_context(decoded, home))


@pytest.mark.integration
def test_chorus_bridge_plans_with_carbon_over_mqtt(tmp_path: Path) -> None:
    """`chorus serve` (the embedded ``home``), mosquitto and two `chorus bridge mqtt --profile`
    processes, one home pricing carbon at 1 per kg and one not, the same reading with the
    intensities ahead: the carbon home charges in the clean hours, the other holds; a bad
    intensity is answered on ``error``, naming it, with the idle setpoint."""
    import shutil
    import subprocess
    import sys
    import time

    from clients.home.bridge import Topics
    from tests import REPO_ROOT
    from tests.clients.home.test_bridge_mqtt import Probe, running_broker
    from tests.server_process import serve_process
    from tests.service_fixtures import stop_process

    shutil.copytree(REPO_ROOT / "service" / "models" / "home", tmp_path / "models" / "home")
    homes = {"green": {**BATTERY, "carbon_price_per_kg": 1.0}, "plain": BATTERY}
    good = json.dumps({**READING, "carbon_ahead_kg_per_kwh": CLEAN_THEN_DIRTY})
    bad = json.dumps(
        {**READING, "timestamp": "2026-12-21T06:00:00+01:00", "carbon_kg_per_kwh": 420}
    )
    bridges: dict[str, subprocess.Popen[bytes]] = {}
    probes: dict[str, tuple[Probe, Probe]] = {}

    def answered(home: str, payload: str) -> bool:
        setpoints, errors = probes[home]
        if payload == good:
            return any(m["timestamp"] == READING["timestamp"] for m in setpoints.messages)
        return bool(errors.messages) and any(
            m["reason"] == "bad_reading" for m in setpoints.messages
        )  # the bad one: the error and the idle setpoint both

    models = str(tmp_path / "models")
    with (
        running_broker(tmp_path) as broker,
        serve_process(tmp_path / "serve.log", {}, "--model-dir", models) as server,
    ):
        try:
            for home, body in homes.items():
                (tmp_path / f"{home}.json").write_text(json.dumps(body))
                command = [
                    sys.executable, "-m", "chorus.cli", "bridge", "mqtt",
                    "--broker", f"mqtt://127.0.0.1:{broker.port}", "--url", server.url,
                    "--home", home, "--profile", str(tmp_path / f"{home}.json"),
                    "--no-clock-check", "--deadline", "10", "--hours", "2",
                ]  # fmt: skip
                with (tmp_path / f"{home}.log").open("wb") as handle:
                    bridges[home] = subprocess.Popen(
                        command, stdout=handle, stderr=subprocess.STDOUT
                    )
                topics = Topics.for_home(home)
                probes[home] = (
                    Probe(broker.port, topics.setpoint),
                    Probe(broker.port, topics.error),
                )
            for home, (setpoints, _) in probes.items():
                topics, log = Topics.for_home(home), tmp_path / f"{home}.log"
                for payload in (good, bad):
                    deadline = time.monotonic() + 60
                    while not answered(home, payload):  # again (QoS 1; a bridge still starting)
                        assert time.monotonic() < deadline, log.read_text()[-3000:]
                        assert bridges[home].poll() is None, log.read_text()[-3000:]
                        setpoints.publish(topics.readings, payload)
                        time.sleep(0.5)
        finally:
            for process in bridges.values():
                if process.poll() is None:
                    stop_process(process)  # type: ignore[arg-type]
            for pair in probes.values():
                for probe in pair:
                    probe.close()
    actions = {}
    for home, (setpoints, errors) in probes.items():
        setpoint = next(m for m in setpoints.messages if m["reason"] != "bad_reading")
        assert setpoint["timestamp"] == READING["timestamp"] and setpoint["source"] == "server"
        actions[home] = float(setpoint["action"])  # type: ignore[arg-type]
        error = errors.messages[0]
        assert error["field"] == "carbon_kg_per_kwh", error
        assert "outside 0..5 kg_CO2/kWh" in str(error["message"]), error
        idle = next(m for m in setpoints.messages if m["reason"] == "bad_reading")
        assert idle["power_w"] == 0.0, home
    assert (actions["plain"], actions["green"]) == (0.0, FULL_CHARGE)
