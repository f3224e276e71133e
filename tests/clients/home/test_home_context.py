"""The context a home's reading and profile give the price planner (issue #29, item 3):
`clients.home.profile.home_context` on hand-written readings, then the bridge and the fleet
sending it to a real server of the embedded ``home`` bundle."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from clients.home.features import ReadingError
from clients.home.profile import (
    CONTEXT_HOURS,
    home_context,
    home_observation,
    profile_from_dict,
)
from tests.service_fixtures import serving_embedded

BATTERY: dict[str, Any] = {
    "capacity_kwh": 10,
    "charge_power_kw": "5",
    "discharge_power_kw": 4,
    "reserve_soc": 0.1,
    "efficiency": 0.92,
}
SENT_BATTERY = {
    "capacity_kwh": 10.0,
    "charge_kw": 5.0,
    "discharge_kw": 4.0,
    "reserve_soc": 0.1,
    "efficiency": 0.92,
}
EVENING = {"hours": [17, 21], "weekdays": [1, 2, 3, 4, 5], "import_per_kwh": 0.45}
REQUIRED = {"load_kwh": 0.7, "pv_kwh": 0.0, "soc": 0.5}
MONDAY_16H = "2026-12-21T17:00:00+01:00"
"""The end of Monday 16:00–17:00 in Berlin: the action acts on 17:00–18:00."""


def profile(**fields: Any) -> Any:
    return profile_from_dict({**BATTERY, **fields})


def test_the_day_ahead_prices_sent_are_the_import_prices() -> None:
    reading = {
        **REQUIRED,
        "timestamp": MONDAY_16H,
        "price_per_kwh": 0.2,
        "price_ahead_per_kwh": ["0.31", 0.28, -0.02],
    }
    tariffed = profile(tariff={"import_per_kwh": 0.30})
    assert home_context(reading, tariffed) == {
        "import_prices": [0.31, 0.28, -0.02],
        "battery": SENT_BATTERY,
    }


def test_a_declared_time_of_use_tariff_gives_the_next_48_hours() -> None:
    """Monday 17:00 on: four evening hours at 0.45, twenty at the flat 0.30, and again Tuesday."""
    tariffed = profile(
        timezone="Europe/Berlin",
        tariff={"import_per_kwh": 0.30, "export_per_kwh": 0.08, "time_of_use": [EVENING]},
    )
    context = home_context({**REQUIRED, "timestamp": MONDAY_16H}, tariffed)
    assert CONTEXT_HOURS == 48
    assert context["import_prices"] == ([0.45] * 4 + [0.30] * 20) * 2
    assert context["export_prices"] == [0.08]


def test_one_instant_in_two_zones_gets_each_zones_tariff_hours() -> None:
    """The declared prices are cached per hour for a fleet; the same instant is Monday 16:00 in
    Berlin and 07:00 in Los Angeles, so the evening comes first in Berlin, and a home asking
    again gets its own zone's hours, not the other's."""
    tariff = {"import_per_kwh": 0.30, "time_of_use": [EVENING]}
    berlin = profile(timezone="Europe/Berlin", tariff=tariff)
    pacific = profile(timezone="America/Los_Angeles", tariff=tariff)
    reading = {**REQUIRED, "timestamp": MONDAY_16H}
    for _ in range(2):
        assert home_context(reading, berlin)["import_prices"] == ([0.45] * 4 + [0.30] * 20) * 2
        # 08:00 Monday in LA: nine flat hours, the evening 17–21, then flat to 08:00 Wednesday.
        assert home_context(reading, pacific)["import_prices"] == (
            [0.30] * 9 + [0.45] * 4 + [0.30] * 11 + [0.30] * 9 + [0.45] * 4 + [0.30] * 11
        )


def test_the_tariff_hours_are_real_hours_across_a_clock_change() -> None:
    """Berlin skips 02:00 on 2026-03-29: the hour after 01:00 is 03:00, priced 0.9."""
    tariffed = profile(
        timezone="Europe/Berlin",
        tariff={"import_per_kwh": 0.30, "time_of_use": [{"hours": [3, 4], "import_per_kwh": 0.9}]},
    )
    context = home_context({**REQUIRED, "timestamp": "2026-03-29T01:00:00+01:00"}, tariffed)
    dear = [k for k, price in enumerate(context["import_prices"]) if price == 0.9]
    assert dear == [1, 25]
    assert "export_prices" not in context  # the tariff pays no feed-in


def test_without_prices_ahead_or_a_tariff_the_hours_price_is_held() -> None:
    reading = {
        **REQUIRED,
        "timestamp": MONDAY_16H,
        "price_per_kwh": "0.27",
        "export_price_per_kwh": 0.05,
    }
    assert home_context(reading, profile()) == {
        "import_prices": [0.27],
        "export_prices": [0.05],
        "battery": SENT_BATTERY,
    }
    nothing = home_context({**reading, "export_price_per_kwh": 0}, profile())
    assert nothing["export_prices"] == [0.0]  # as sent: the same plan as none
    reading.pop("export_price_per_kwh")
    assert "export_prices" not in home_context(reading, profile())


def test_export_prices_ahead_win_over_the_tariffs_rate() -> None:
    tariffed = profile(tariff={"import_per_kwh": 0.30, "export_per_kwh": 0.08})
    reading = {**REQUIRED, "timestamp": MONDAY_16H, "export_ahead_per_kwh": [0.1, -0.05]}
    context = home_context(reading, tariffed)
    assert context["export_prices"] == [0.1, -0.05]
    assert context["import_prices"] == [0.30] * 48


@pytest.mark.parametrize(
    ("change", "field", "words"),
    [
        ({"price_ahead_per_kwh": [0.1, "cheap"]}, "price_ahead_per_kwh[1]", "is not a number"),
        ({"price_ahead_per_kwh": [0.1] * 49}, "price_ahead_per_kwh", "1..48 numbers"),
        ({"export_ahead_per_kwh": [0.1, 11]}, "export_ahead_per_kwh", "outside -10..10"),
        ({"price_per_kwh": 12}, "price_per_kwh", "outside ±10"),
        ({"price_per_kwh": None}, "price_per_kwh", "is not a number"),
        ({"soc": None, "price_per_kwh": 0.2}, "soc", "is missing"),
        ({"timestamp": "monday"}, "timestamp", "monday"),
    ],
)
def test_bad_values_are_reading_errors_naming_the_field(
    change: dict[str, Any], field: str, words: str
) -> None:
    reading = {**REQUIRED, "timestamp": MONDAY_16H, "price_per_kwh": 0.2, **change}
    reading = {k: v for k, v in reading.items() if not (k == "soc" and v is None)}
    with pytest.raises(ReadingError, match=words) as caught:
        home_context(reading, profile())
    assert caught.value.field in (field, field.split("[")[0])


# --- the bridge and the fleet send it ------------------------------------------------------------


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with serving_embedded(tmp_path_factory, "home") as base:
        yield base


def served_inputs(url: str) -> Any:
    import httpx

    from clients.home.features import ServedInputs

    return ServedInputs.from_description(httpx.get(f"{url}/v1/models/home").json()["inputs"])


def planned(url: str, observation: list[float], context: dict[str, Any]) -> float:
    import httpx

    answer = httpx.post(
        f"{url}/v1/models/home/act", json={"observation": observation, "context": context}
    )
    assert answer.status_code == 200, answer.text
    return float(answer.json()["action"][0])


@pytest.mark.integration
def test_the_bridge_sends_the_readings_context(url: str) -> None:
    """A home on an evening tariff with an empty battery at 05:00: the bridge's setpoint is the
    server's plan for the reading's context; a bad price ahead is an error and an idle setpoint,
    and without send_context the plan is the bundle's default (self-consumption: no charge)."""
    import dataclasses

    from clients.client import ChorusClient
    from clients.controller import BatteryController, ControllerConfig
    from clients.home.bridge import HomeBridge, HomeConfig, Topics

    cheap_night = [0.1] * 1 + [0.25] * 11 + [0.6] * 5 + [0.25] * 7
    home = profile(soc_unit="percent")
    reading = {
        "timestamp": "2026-12-21T05:00:00+01:00",
        "load_kwh": "0.4",
        "pv_kwh": 0,
        "soc": "0",
        "price_per_kwh": 0.1,
        "price_ahead_per_kwh": cheap_night,
    }
    with ChorusClient(url) as client:
        controller = BatteryController(client, ControllerConfig(model="home", deadline_seconds=5))
        config = HomeConfig(
            "h1",
            Topics.for_home("h1"),
            battery=home.battery(),
            max_clock_skew_seconds=None,
            profile=home,
            inputs=served_inputs(url),
            send_context=True,
        )
        bridge = HomeBridge(config, controller)
        setpoint = json.loads(bridge.handle(json.dumps(reading))[0].payload)
        bad = bridge.handle(
            json.dumps(
                {
                    **reading,
                    "timestamp": "2026-12-21T06:00:00+01:00",
                    "price_ahead_per_kwh": [0.1, None],
                }
            )
        )
        bridge.config = dataclasses.replace(config, send_context=False)
        plain = json.loads(
            bridge.handle(json.dumps({**reading, "timestamp": "2026-12-21T07:00:00+01:00"}))[
                0
            ].payload
        )
    observation = home_observation(reading, home, inputs=served_inputs(url))
    expected = planned(url, observation.tolist(), home_context(reading, home))
    assert setpoint["source"] == "server" and setpoint["action"] == expected > 0.1
    error = json.loads(bad[0].payload)
    assert error["field"] == "price_ahead_per_kwh[1]" or error["field"] == "price_ahead_per_kwh"
    assert json.loads(bad[1].payload)["reason"] == "bad_reading"
    assert json.loads(bad[1].payload)["power_w"] == 0.0
    assert plain["source"] == "server" and plain["action"] == 0.0


@pytest.mark.integration
def test_the_fleet_sends_each_contract_homes_context(url: str) -> None:
    """Three contract homes in one batch, two batteries (one call each: a controller per
    battery), two price series: each setpoint is what the server plans for that home."""
    from clients.client import ChorusClient
    from clients.controller import ControllerConfig
    from clients.home.fleet import Fleet

    dear_evening = [0.1] + [0.25] * 11 + [0.6] * 5 + [0.25] * 7
    flat = [0.3]
    small = {"capacity_kwh": 3.3, "charge_power_kw": 1.6, "discharge_power_kw": 1.6}
    with ChorusClient(url) as client:
        fleet = Fleet(
            client,
            ControllerConfig(model="home", deadline_seconds=5),
            default_skew_seconds=None,
        )
        fleet.add("a", {"contract": {**BATTERY, "soc_unit": "percent"}})
        fleet.add("b", {"contract": small})
        fleet.served(served_inputs(url), True)
        fleet.add("c", {"contract": small, "holidays": []})
        readings = {
            home: {
                "timestamp": "2026-12-21T05:00:00+01:00",
                "load_kwh": 0.4,
                "pv_kwh": 0.0,
                "soc": soc,
                "price_per_kwh": 0.1,
                "price_ahead_per_kwh": prices,
            }
            for home, soc, prices in (
                ("a", "20", dear_evening),
                ("b", 0.0, dear_evening),
                ("c", 0.5, flat),
            )
        }
        messages = fleet.handle_batch([(h, json.dumps(r)) for h, r in readings.items()])
    assert fleet.batch_sizes == {1: 1, 2: 1}
    setpoints = {
        m.topic.split("/")[1]: json.loads(m.payload)
        for m in messages
        if m.topic.endswith("setpoint")
    }
    for home, reading in readings.items():
        bridge = fleet.homes[home]
        assert bridge.config.profile is not None
        observation = home_observation(reading, bridge.config.profile, inputs=served_inputs(url))
        context = home_context(reading, bridge.config.profile)
        expected = planned(url, observation.tolist(), context)
        assert setpoints[home]["source"] == "server"
        assert setpoints[home]["action"] == expected, home
    assert setpoints["a"]["action"] > 0.0 and setpoints["b"]["action"] > 0.0  # the cheap hour
    assert setpoints["b"]["action"] != setpoints["c"]["action"]  # same battery, other prices


@pytest.mark.integration
def test_homes_of_one_tariff_and_battery_send_one_context_for_their_batch(url: str) -> None:
    """Two homes on one declared tariff and battery (their contexts equal) go in one call that
    carries the context once; each setpoint is still what the server plans for that home."""
    from clients.client import ChorusClient
    from clients.controller import ControllerConfig
    from clients.home.fleet import Fleet, _batch_contexts

    tariff = {"import_per_kwh": 0.30, "time_of_use": [EVENING]}
    contract = {**BATTERY, "timezone": "Europe/Berlin", "tariff": tariff}
    with ChorusClient(url) as client:
        fleet = Fleet(client, ControllerConfig(model="home", deadline_seconds=5))
        fleet.served(served_inputs(url), True)
        readings = {}
        for home, soc in (("a", 0.1), ("b", 0.9)):
            fleet.add(home, {"contract": contract, "max_clock_skew_seconds": None})
            readings[home] = {**REQUIRED, "soc": soc, "timestamp": MONDAY_16H}
        started = fleet.begin([(h, json.dumps(r)) for h, r in readings.items()])
        ((pending, _),) = started.calls
        shared = _batch_contexts(pending)
        assert isinstance(shared, dict) and shared == home_context(
            readings["a"], fleet.homes["a"].config.profile
        )
        messages = fleet.finish(started)
    setpoints = {
        m.topic.split("/")[1]: json.loads(m.payload)
        for m in messages
        if m.topic.endswith("setpoint")
    }
    for home, reading in readings.items():
        profile = fleet.homes[home].config.profile
        assert profile is not None
        observation = home_observation(reading, profile, inputs=served_inputs(url))
        expected = planned(url, observation.tolist(), home_context(reading, profile))
        assert setpoints[home]["source"] == "server" and setpoints[home]["action"] == expected
    assert setpoints["a"]["action"] != setpoints["b"]["action"]  # their own SoC


@pytest.mark.integration
@pytest.mark.parametrize("kind", ["fleet", "bridge"])
def test_a_bridge_started_before_its_server_plans_with_prices_once_the_server_answers(
    tmp_path: Path, kind: str
) -> None:
    """The server is not up when the fleet (or a one-home bridge) starts, so it cannot know what
    the model reads: a required-only reading is refused (every field needed, an idle setpoint).
    It asks again on its retry clock and, once the server answers, reads the home contract and
    sends the home's context — the setpoint is then the one the server plans with the home's
    prices (before this, a bridge had to be restarted)."""
    import shutil

    from clients.client import ChorusClient
    from clients.controller import BatteryController, ControllerConfig
    from clients.home.bridge import HomeBridge
    from clients.home.fleet import Fleet, parse_profile
    from clients.home.served import ServedModel
    from service.settings import Settings
    from tests import REPO_ROOT
    from tests.service_fixtures import free_port, running_server

    tariff = {"import_per_kwh": 0.30, "time_of_use": [EVENING]}
    home = {"contract": {**BATTERY, "timezone": "Europe/Berlin", "tariff": tariff}}
    home["max_clock_skew_seconds"] = None
    reading = {**REQUIRED, "soc": 0.1, "timestamp": "2026-12-21T12:00:00+01:00"}
    port, now = free_port(), [0.0]
    with ChorusClient(f"http://127.0.0.1:{port}") as client:
        config = ControllerConfig(model="home", deadline_seconds=2)
        fleet = Fleet(client, config)
        bridge = HomeBridge(
            parse_profile("a", home, "chorus", default_skew_seconds=None),
            BatteryController(client, config),
        )
        fleet.add("a", home)
        served = ServedModel(client, "home", monotonic=lambda: now[0])
        assert served.ask() is None  # what the CLI asks at start: nobody answers
        if kind == "fleet":
            fleet.served_model = served
        else:
            bridge.served_model = served

        def answer(body: dict[str, Any]) -> Any:
            payload = json.dumps(body)
            messages = (
                fleet.handle_batch([("a", payload)]) if kind == "fleet" else bridge.handle(payload)
            )
            return _setpoint(messages)

        def knows() -> bool:
            return fleet.send_context if kind == "fleet" else bridge.config.send_context

        before = answer(reading)
        assert before["reason"] == "bad_reading" and before["power_w"] == 0.0 and not knows()
        shutil.copytree(REPO_ROOT / "service" / "models" / "home", tmp_path / "home")
        with running_server(Settings(model_dir=tmp_path), port=port) as url:
            early = answer({**reading, "timestamp": "2026-12-21T13:00:00+01:00"})
            assert early["reason"] == "bad_reading" and not knows()  # the retry is not due yet
            now[0] += 31.0
            last = {**reading, "timestamp": "2026-12-21T14:00:00+01:00"}
            answered = answer(last)
            assert knows()
            profile = fleet.homes["a"].config.profile
            assert profile is not None
            observation = home_observation(last, profile, inputs=served_inputs(url))
            expected = planned(url, observation.tolist(), home_context(last, profile))
            # 14:00–15:00 at 0.30 before the 0.45 evening: it charges (a plan without the prices
            # would not: self-consumption, no PV)
            assert answered["source"] == "server" and answered["action"] == expected > 0.0


def _setpoint(messages: Any) -> Any:
    (body,) = [json.loads(m.payload) for m in messages if m.topic.endswith("/setpoint")]
    return body


def test_a_contract_and_a_battery_key_together_are_refused() -> None:
    from clients.home.fleet import ProfileError, parse_profile

    with pytest.raises(ProfileError, match="is the contract's") as caught:
        parse_profile("a", {"contract": BATTERY, "capacity_kwh": 5}, "chorus")
    assert caught.value.field == "capacity_kwh"
    with pytest.raises(ProfileError, match="reserve_soc") as bad:
        parse_profile("a", {"contract": {**BATTERY, "reserve_soc": 1.5}}, "chorus")
    assert bad.value.field == "contract.reserve_soc"
