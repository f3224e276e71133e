"""clients.home.features: the vendored data rebuilt exactly, calendars by hand, named errors."""

from __future__ import annotations

import math
from datetime import date, datetime, timedelta, timezone
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from clients.home.features import (
    OBSERVATION_FIELDS,
    ReadingError,
    build_observation,
    build_observations,
    calendar,
    observation_dict,
)
from clients.home.simulated import reading_from_observation, row_timestamp
from clients.sim.baselines import rbc_tou
from clients.sim.citylearn_data import OBSERVATION_NAMES, STATE_OBSERVATIONS, load_building
from clients.sim.vec_env import VecBatteryEnv

PACIFIC = timezone(timedelta(hours=-8))


def _full_year_under_rbc(building: int) -> tuple[VecBatteryEnv, np.ndarray]:
    """[8760, 28] simulator observations of the full split, battery moved by RBC_ToU."""
    env = VecBatteryEnv([building], "full")
    rows = [env.reset()[0]]
    for _ in range(env.episode_length):
        rows.append(env.step(rbc_tou(rows[-1][None, :])).obs[0])
    return env, np.stack(rows)


@pytest.mark.parametrize("building", [1, 6, 17])
def test_the_vendored_data_rebuilds_the_simulators_observations_exactly(building: int) -> None:
    env, expected = _full_year_under_rbc(building)
    data = load_building(building)
    readings = {
        field: data.series[name]
        for name, field in OBSERVATION_FIELDS.items()
        if name not in STATE_OBSERVATIONS
    }
    for name in STATE_OBSERVATIONS:  # SoC and net depend on control: read them off the meters
        readings[OBSERVATION_FIELDS[name]] = expected[:, OBSERVATION_NAMES.index(name)]
    timestamps = [row_timestamp(r) for r in env.data_rows]
    rebuilt = build_observations(readings, timestamps, forecasts="require")
    assert rebuilt.dtype == np.float32
    np.testing.assert_array_equal(rebuilt, expected)
    assert np.ptp(expected[:, OBSERVATION_NAMES.index("electrical_storage_soc")]) > 0.5


def test_one_reading_as_json_gives_the_same_observation() -> None:
    env = VecBatteryEnv([6], "test")
    obs = env.reset()
    obs = env.step(np.array([0.3])).obs[0]
    reading = reading_from_observation(obs, int(env.data_rows[1]))
    assert reading["timestamp"] == "2023-01-01T02:00:00-08:00"  # the test split starts at 01:00
    np.testing.assert_array_equal(build_observation(reading), obs)


@pytest.mark.parametrize(
    ("end", "zone", "month_day_type_hour"),
    [
        ("2023-01-01T13:00:00-08:00", None, (1, 7, 13)),  # a Sunday, 12:00–13:00
        ("2023-01-02T00:00:00-08:00", None, (1, 7, 24)),  # hour 24 closes Sunday
        ("2023-02-01T00:00:00-08:00", None, (1, 2, 24)),  # ... and January (a Tuesday)
        ("2023-01-02T01:00:00-08:00", None, (1, 1, 1)),  # Monday's first hour
        ("2023-01-01T21:00:00+00:00", "America/Los_Angeles", (1, 7, 13)),  # UTC in, local out
        ("2023-03-26T03:00:00+02:00", "Europe/Berlin", (3, 7, 2)),  # 01:00 CET → 03:00 CEST
        ("2023-03-26T04:00:00+02:00", "Europe/Berlin", (3, 7, 4)),  # the skipped hour 3
    ],
)
def test_calendar_by_hand(end: str, zone: str | None, month_day_type_hour: tuple) -> None:  # type: ignore[type-arg]
    tz = None if zone is None else ZoneInfo(zone)
    assert tuple(calendar([datetime.fromisoformat(end)], timezone=tz)[0]) == month_day_type_hour


def test_holidays_are_day_type_8() -> None:
    end = datetime(2023, 12, 26, 0, tzinfo=PACIFIC)  # the last hour of Christmas Day
    assert calendar([end], holidays={date(2023, 12, 25)})[0, 1] == 8
    reading = _reading(timestamp=end.isoformat(), holiday=True)
    assert build_observation(reading)[1] == 8


def _reading(**changes: object) -> dict[str, object]:
    """A complete reading without forecasts (a Sunday noon in January)."""
    reading: dict[str, object] = {
        "timestamp": "2023-01-01T13:00:00-08:00",
        "outdoor_temperature_c": 15.6,
        "outdoor_humidity_pct": 72.0,
        "diffuse_solar_w_m2": 320.0,
        "direct_solar_w_m2": 228.0,
        "carbon_kg_per_kwh": 0.1293,
        "load_kwh": 3.8695,
        "pv_kwh": 0.5492,
        "soc": 0.0,
        "net_kwh": 3.3203,
        "price_per_kwh": 0.21,
    }
    reading.update(changes)
    return {k: v for k, v in reading.items() if v is not None}


def test_persistence_fills_the_missing_forecasts_with_the_current_value() -> None:
    by_name = observation_dict(build_observation(_reading(price_per_kwh_6h=0.54)))
    assert by_name["electricity_pricing_predicted_6h"] == pytest.approx(0.54)
    assert by_name["electricity_pricing_predicted_12h"] == pytest.approx(0.21)
    assert by_name["electricity_pricing_predicted_24h"] == pytest.approx(0.21)
    for horizon in (6, 12, 24):
        assert by_name[f"outdoor_dry_bulb_temperature_predicted_{horizon}h"] == pytest.approx(15.6)
    assert list(by_name) == list(OBSERVATION_NAMES)
    with pytest.raises(ReadingError, match="'outdoor_temperature_c_6h' is missing") as error:
        build_observation(_reading(), forecasts="require")
    assert error.value.field == "outdoor_temperature_c_6h"


def test_net_comes_from_the_battery_energy_when_the_meter_is_absent() -> None:
    obs = build_observation(_reading(net_kwh=None, battery_kwh=1.5))
    assert obs[OBSERVATION_NAMES.index("net_electricity_consumption")] == np.float32(
        3.8695 - 0.5492 + 1.5
    )
    with pytest.raises(ReadingError, match=r"'net_kwh' \(or battery_kwh\) is missing"):
        build_observation(_reading(net_kwh=None))


@pytest.mark.parametrize(
    ("changes", "field", "message"),
    [
        ({"load_kwh": None}, "load_kwh", "'load_kwh' is missing"),
        ({"soc": math.nan}, "soc", "'soc' = nan is not a finite number"),
        ({"soc": 1.2}, "soc", "'soc' = 1.2 is outside 0..1"),
        ({"pv_kwh": -0.1}, "pv_kwh", "'pv_kwh' = -0.1 is outside 0..inf kWh"),
        ({"price_per_kwh": "0.21"}, "price_per_kwh", "'price_per_kwh' = '0.21' is not a number"),
        ({"load_kwh": True}, "load_kwh", "is not a number"),
        ({"outdoor_humidity_pct": 130}, "outdoor_humidity_pct", "outside 0..100 %"),
        ({"timestamp": None}, "timestamp", "'timestamp' is missing"),
        ({"timestamp": "2023-01-01T13:00:00"}, "timestamp", "no time zone"),
        ({"timestamp": "2023-01-01T13:30:00-08:00"}, "timestamp", "not on the hour"),
        ({"timestamp": "yesterday"}, "timestamp", "not ISO 8601"),
        ({"holiday": "no"}, "holiday", "not true or false"),
    ],
)
def test_bad_readings_name_the_field(changes: dict, field: str, message: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(ReadingError, match=message) as error:
        build_observation(_reading(**changes))
    assert error.value.field == field


def test_columns_report_the_bad_row() -> None:
    stamps = [datetime(2023, 1, 1, h, tzinfo=PACIFIC) for h in (1, 2, 3)]
    columns = {k: [v] * 3 for k, v in _reading().items() if k != "timestamp"}
    columns["soc"] = [0.1, 0.2, 1.5]
    with pytest.raises(ReadingError, match=r"'soc' = 1.5 \(row 2\)"):
        build_observations(columns, stamps)
