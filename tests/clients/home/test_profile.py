"""The home profile (clients.home.profile): what loads, what is refused and why, the tariff's
prices by hand."""

from __future__ import annotations

import json
import subprocess
import sys
from datetime import datetime
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import pytest

from clients.home.features import ReadingError
from clients.home.profile import (
    DEFAULT_EFFICIENCY,
    ProfileError,
    Tariff,
    load_profile,
    profile_from_dict,
)

BERLIN = ZoneInfo("Europe/Berlin")
PROFILE: dict[str, Any] = {
    "capacity_kwh": 10,
    "charge_power_kw": "5",  # a numeric string, as a Home Assistant template gives it
    "discharge_power_kw": 4.6,
    "reserve_soc": 0.1,
    "timezone": "Europe/Berlin",
    "soc_unit": "percent",
    "tariff": {
        "import_per_kwh": 0.30,
        "export_per_kwh": "0.08",
        "time_of_use": [
            {"hours": [17, 21], "weekdays": [1, 2, 3, 4, 5], "import_per_kwh": 0.45},
            {"hours": [0, 6], "import_per_kwh": 0.20},
        ],
    },
}


def test_a_full_profile_loads_with_its_values() -> None:
    profile = profile_from_dict(PROFILE)
    assert (profile.capacity_kwh, profile.charge_power_kw, profile.discharge_power_kw) == (
        10.0,
        5.0,
        4.6,
    )
    assert profile.efficiency == DEFAULT_EFFICIENCY == 0.9
    assert (profile.reserve_soc, profile.soc_unit, profile.zone) == (0.1, "percent", BERLIN)
    battery = profile.battery()
    assert (battery.capacity_kwh, battery.nominal_power_kw) == (10.0, 4.6)
    assert battery.depth_of_discharge == pytest.approx(0.9)
    assert profile.tariff is not None and profile.tariff.export_per_kwh == 0.08


@pytest.mark.parametrize(
    ("start", "price"),
    [
        (datetime(2024, 3, 4, 17, tzinfo=BERLIN), 0.45),  # Monday 17:00: peak
        (datetime(2024, 3, 4, 20, tzinfo=BERLIN), 0.45),  # Monday 20:00: last peak hour
        (datetime(2024, 3, 4, 21, tzinfo=BERLIN), 0.30),  # Monday 21:00: peak over (end excluded)
        (datetime(2024, 3, 9, 18, tzinfo=BERLIN), 0.30),  # Saturday: no peak
        (datetime(2024, 3, 9, 5, tzinfo=BERLIN), 0.20),  # Saturday 05:00: night, every day
        (datetime(2024, 3, 4, 12, tzinfo=BERLIN), 0.30),  # flat
    ],
)
def test_the_tariff_prices_each_hour_by_its_periods(start: datetime, price: float) -> None:
    tariff = profile_from_dict(PROFILE).tariff
    assert isinstance(tariff, Tariff) and tariff.import_price(start) == price


def _with(**changes: Any) -> dict[str, Any]:
    return {**PROFILE, **changes}


@pytest.mark.parametrize(
    ("changes", "field", "words"),
    [
        ({"capacity_kwh": 0}, "capacity_kwh", "must be > 0"),
        ({"charge_power_kw": -1}, "charge_power_kw", "must be > 0"),
        ({"discharge_power_kw": "0"}, "discharge_power_kw", "must be > 0"),
        ({"reserve_soc": 1.0}, "reserve_soc", "[0, 1)"),
        ({"reserve_soc": 20}, "reserve_soc", "0.1 = 10 %"),
        ({"efficiency": 0}, "efficiency", "(0, 1]"),
        ({"efficiency": 1.2}, "efficiency", "(0, 1]"),
        ({"capacity_kwh": "ten"}, "capacity_kwh", "is not a number"),
        ({"capacity_kwh": float("nan")}, "capacity_kwh", "must be > 0"),
        ({"capacity_kwh": None}, "capacity_kwh", "is missing"),
        ({"charge_power_kw": True}, "charge_power_kw", "is not a number"),
        ({"timezone": "Mars/Olympus"}, "timezone", "not a known IANA zone"),
        ({"soc_unit": "permille"}, "soc_unit", "fraction, percent"),
        ({"capacity": 10}, "capacity", "unknown field"),
        ({"tariff": {"export_per_kwh": 0.1}}, "tariff.import_per_kwh", "weekday 1 hour 0:00"),
        ({"tariff": {"import_per_kwh": 99}}, "tariff.import_per_kwh", "outside ±10"),
        ({"tariff": {"import_per_kwh": 0.3, "x": 1}}, "tariff.x", "unknown field"),
        (
            {"tariff": {"import_per_kwh": 0.3, "time_of_use": [{"hours": [21, 17]}]}},
            "tariff.time_of_use[0].hours",
            "0 <= start < end <= 24",
        ),
        (
            {"tariff": {"time_of_use": [{"hours": [0, 24], "weekdays": [0], "import_per_kwh": 1}]}},
            "tariff.time_of_use[0].weekdays",
            "ISO weekdays",
        ),
    ],
)
def test_a_bad_or_inconsistent_profile_is_refused_naming_the_field(
    changes: dict[str, Any], field: str, words: str
) -> None:
    with pytest.raises(ProfileError) as caught:
        profile_from_dict(_with(**changes))
    assert caught.value.field == field
    assert words in str(caught.value)
    assert isinstance(caught.value, ReadingError)  # the bridge's error, field and message


def test_a_missing_required_field_is_refused() -> None:
    without = {k: v for k, v in PROFILE.items() if k != "discharge_power_kw"}
    with pytest.raises(ProfileError, match="'discharge_power_kw' is missing"):
        profile_from_dict(without)


def test_a_minimal_profile_takes_the_defaults() -> None:
    profile = profile_from_dict(
        {"capacity_kwh": 6.4, "charge_power_kw": 5, "discharge_power_kw": 5}
    )
    assert (profile.efficiency, profile.reserve_soc, profile.soc_unit) == (0.9, 0.0, "fraction")
    assert (profile.tariff, profile.zone) == (None, None)


def test_a_profile_file_loads_and_a_bad_one_is_named(tmp_path: Path) -> None:
    path = tmp_path / "home.json"
    path.write_text(json.dumps(PROFILE))
    assert load_profile(path) == profile_from_dict(PROFILE)
    path.write_text("{not json")
    with pytest.raises(ProfileError, match="is not JSON"):
        load_profile(path)
    with pytest.raises(ProfileError, match="cannot read profile"):
        load_profile(tmp_path / "absent.json")
    path.write_text("[1, 2]")
    with pytest.raises(ProfileError, match="must be a JSON object, got list"):
        load_profile(path)


def test_a_profile_home_is_answered_through_the_bridge_as_the_full_vector_is(
    tmp_path: Path,
) -> None:
    """HomeBridge → real server serving the embedded ``sdp``: a home sending only load, PV and
    SoC in percent (tariff declared) gets the action of the full 28-observation request."""
    import shutil

    import httpx

    from clients.client import ChorusClient
    from clients.controller import BatteryController, ControllerConfig
    from clients.home.bridge import HomeBridge, HomeConfig, Topics
    from clients.home.features import ServedInputs
    from service.settings import Settings
    from tests import REPO_ROOT
    from tests.service_fixtures import running_server

    shutil.copytree(REPO_ROOT / "service" / "models" / "sdp", tmp_path / "sdp")
    profile = profile_from_dict(PROFILE)
    reading = {"timestamp": "2024-03-04T19:00:00+01:00", "load_kwh": "0.8", "pv_kwh": "0"}
    with running_server(Settings(model_dir=tmp_path)) as url, ChorusClient(url) as client:
        inputs = ServedInputs.from_description(httpx.get(f"{url}/v1/models/sdp").json()["inputs"])
        controller = BatteryController(client, ControllerConfig(model="sdp", strategy="mean"))
        config = HomeConfig(
            "h1",
            Topics.for_home("h1"),
            battery=profile.battery(),
            max_clock_skew_seconds=None,
            profile=profile,
            inputs=inputs,
        )
        bridge = HomeBridge(config, controller)
        for hour, soc in enumerate(("90", "55.5", "12")):
            stamp = f"2024-03-04T{19 + hour}:00:00+01:00"
            messages = bridge.handle(json.dumps({**reading, "timestamp": stamp, "soc": soc}))
            setpoint = json.loads(messages[0].payload)
            assert setpoint["source"] == "server", setpoint
            # What the home means, by hand, in the four names sdp reads: the server fills the rest.
            by_name = {
                "hour": 19 + hour,
                "non_shiftable_load": 0.8,
                "solar_generation": 0.0,
                "electrical_storage_soc": float(soc) / 100,
            }
            direct = httpx.post(
                f"{url}/v1/models/sdp/act", json={"observation": by_name, "strategy": "mean"}
            ).json()
            assert setpoint["action"] == direct["action"][0]


@pytest.mark.parametrize(
    ("content", "words"),
    [
        ({**PROFILE, "reserve_soc": 1}, "reserve_soc = 1 must be a fraction in [0, 1)"),
        ({**PROFILE, "charge_power_kw": 0}, "charge_power_kw = 0 must be > 0"),
        ({**PROFILE, "carbon_price_per_kg": 80}, "carbon_price_per_kg = 80 must be in 0..10"),
        ("{", "is not JSON"),
    ],
)
def test_chorus_bridge_refuses_a_bad_profile_with_exit_2(
    tmp_path: Path, content: Any, words: str
) -> None:
    import subprocess
    import sys

    from tests import REPO_ROOT

    path = tmp_path / "home.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    bridge = ["bridge", "mqtt", "--broker", "mqtt://127.0.0.1:9", "--home", "h1"]
    done = subprocess.run(
        [sys.executable, "-m", "chorus", *bridge, "--profile", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("chorus bridge mqtt: --profile ")
    assert words in lines[0]


def test_chorus_bridge_with_a_profile_serves_a_minimal_home_over_mqtt(tmp_path: Path) -> None:
    """`chorus bridge mqtt --profile` between a real mosquitto and a real server serving the
    embedded ``sdp``: a home publishing only load, PV and SoC in percent (its tariff declared) is
    answered with the action the server gives the four names sdp reads, by name."""
    import shutil
    import subprocess
    import sys
    import time

    import httpx

    from clients.home.bridge import Topics
    from service.settings import Settings
    from tests import REPO_ROOT
    from tests.clients.home.test_bridge_mqtt import MOSQUITTO, Broker, Probe
    from tests.service_fixtures import running_server, stop_process

    if MOSQUITTO is None:
        pytest.skip("mosquitto not installed (Debian package `mosquitto`)")
    (tmp_path / "models").mkdir()
    shutil.copytree(REPO_ROOT / "service" / "models" / "sdp", tmp_path / "models" / "sdp")
    (tmp_path / "home.json").write_text(json.dumps(PROFILE))
    broker = Broker(tmp_path)
    broker.start()
    topics = Topics.for_home("h1")
    hours = [("2024-03-04T19:00:00+01:00", "0.8", "0", "90"), ("2024-03-04T20:00:00+01:00", "1.1",
             "0", "61.5"), ("2024-03-04T21:00:00+01:00", "0.4", "0.2", "12")]  # fmt: skip
    log = tmp_path / "bridge.log"
    with running_server(Settings(model_dir=tmp_path / "models")) as url:
        command = [
            sys.executable, "-m", "chorus.cli", "bridge", "mqtt", "--broker",
            f"mqtt://127.0.0.1:{broker.port}", "--url", url, "--home", "h1", "--model", "sdp",
            "--strategy", "mean", "--profile", str(tmp_path / "home.json"), "--no-clock-check",
            "--deadline", "10", "--hours", str(len(hours)),
        ]  # fmt: skip
        with log.open("wb") as handle:
            bridge = subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT)
        probe = Probe(broker.port, topics.setpoint)
        try:
            for stamp, load, pv, soc in hours:
                reading = json.dumps(
                    {"timestamp": stamp, "load_kwh": load, "pv_kwh": pv, "soc": soc}
                )
                deadline = time.monotonic() + 60
                while not any(m["timestamp"] == stamp for m in probe.messages):
                    assert time.monotonic() < deadline, log.read_text()[-3000:]
                    assert bridge.poll() is None, log.read_text()[-3000:]
                    probe.publish(topics.readings, reading)  # again until answered (QoS 1)
                    time.sleep(0.5)
                (setpoint,) = [m for m in probe.messages if m["timestamp"] == stamp][-1:]
                assert setpoint["source"] == "server", setpoint
                start_hour = int(stamp[11:13])
                by_name = {
                    "hour": start_hour,  # the hour ending at 19:00 is hour 19
                    "non_shiftable_load": float(load),
                    "solar_generation": float(pv),
                    "electrical_storage_soc": float(soc) / 100,
                }
                direct = httpx.post(
                    f"{url}/v1/models/sdp/act", json={"observation": by_name, "strategy": "mean"}
                ).json()
                assert setpoint["action"] == direct["action"][0]
            assert bridge.wait(timeout=60) == 0
        finally:
            if bridge.poll() is None:
                stop_process(bridge)  # type: ignore[arg-type]
            probe.close()
            broker.stop()
    text = log.read_text()
    assert "model 'sdp' reads the reading fields load_kwh, pv_kwh, soc" in text, text[-3000:]
    assert "planner made for" not in text


@pytest.mark.parametrize(
    ("options", "model"),
    [
        (["--profile", "home.json"], "home"),  # the home contract: the home default
        (["--profile", "home.json", "--model", "sdp"], "sdp"),
        ([], "default"),  # the 28-observation format: the research default
        (["--model", "pooled"], "pooled"),
    ],
)
def test_the_bridge_serves_a_profile_home_with_the_home_default_unless_told(
    options: list[str], model: str
) -> None:
    from chorus.cli import build_parser

    base = ["bridge", "mqtt", "--broker", "mqtt://127.0.0.1:9", "--home", "h1"]
    assert _served_model(build_parser().parse_args([*base, *options])) == model


def _served_model(args: Any) -> str:
    """The bundle `chorus bridge mqtt` with these arguments asks for."""
    from clients.home.cli import _default_model, _homes

    return str(args.model) if args.model is not None else _default_model(args, _homes(args))


@pytest.mark.parametrize(
    ("homes", "options", "model"),
    [
        ([{"home": "a", "contract": {"capacity_kwh": 10, "charge_power_kw": 5}}], [], "home"),
        (
            [{"home": "a"}, {"home": "b", "contract": {"capacity_kwh": 5, "charge_power_kw": 2}}],
            [],
            "home",
        ),
        ([{"home": "a", "capacity_kwh": 10}], [], "default"),  # 28-observation readings
        (
            [{"home": "a", "contract": {"capacity_kwh": 10, "charge_power_kw": 5}}],
            ["--model", "sdp"],
            "sdp",
        ),
    ],
)
def test_a_fleet_of_contract_homes_is_served_by_the_home_default_unless_told(
    tmp_path: Path, homes: Any, options: list[str], model: str
) -> None:
    from chorus.cli import build_parser

    path = tmp_path / "homes.json"
    path.write_text(json.dumps(homes))
    base = ["bridge", "mqtt", "--broker", "mqtt://127.0.0.1:9", "--homes", str(path)]
    assert _served_model(build_parser().parse_args([*base, *options])) == model


def test_a_homes_file_that_is_not_json_exits_2_naming_it_before_the_model_is_chosen(
    tmp_path: Path,
) -> None:
    path = tmp_path / "homes.json"
    path.write_text("not json")
    run = subprocess.run(
        [sys.executable, "-m", "chorus.cli", "bridge", "mqtt", "--broker", "mqtt://127.0.0.1:9",
         "--homes", str(path)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1
    assert f"--homes {str(path)!r} is not JSON" in run.stderr
