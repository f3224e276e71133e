"""clients.home.features: the vendored data rebuilt exactly, calendars by hand, named errors."""

from __future__ import annotations

import math
from datetime import date, datetime, timedelta, timezone
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bundles.manifest import NEUTRAL_INPUT, read_manifest
from clients.home.features import (
    OBSERVATION_FIELDS,
    ReadingError,
    ServedInputs,
    build_observation,
    build_observations,
    calendar,
    observation_dict,
)
from clients.home.profile import home_observation, profile_from_dict
from clients.home.simulated import reading_from_observation, row_timestamp
from clients.sim.baselines import rbc_tou
from clients.sim.citylearn_data import OBSERVATION_NAMES, STATE_OBSERVATIONS, load_building
from clients.sim.vec_env import VecBatteryEnv
from tests import REPO_ROOT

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


_NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1.0, 100.0, 100.0000001, 1400.0, 5.0, 10.0, -10.0, 60.0, -60.0]),
)


@settings(max_examples=300, deadline=None)
@given(
    values=st.fixed_dictionaries({k: _NUMBERS for k in _reading() if k != "timestamp"}),
    battery_kwh=st.none() | _NUMBERS,
)
def test_one_readings_numbers_take_the_columns_checks(
    values: dict[str, float], battery_kwh: float | None
) -> None:
    """A reading's numbers (the bridge's path, one float per field, checked without numpy) give
    the observation, or the error, that the same values as one-row columns give; with the
    battery flow instead of the grid meter too."""
    if battery_kwh is not None:
        del values["net_kwh"]
        values["battery_kwh"] = battery_kwh
    stamp = [datetime(2023, 1, 1, 13, tzinfo=PACIFIC)]
    outcomes = []
    for columns in (values, {k: [v] for k, v in values.items()}):
        try:
            outcomes.append(build_observations(columns, stamp).tobytes())
        except ReadingError as error:
            outcomes.append((error.field, str(error)))
    assert outcomes[0] == outcomes[1]


# --- the home contract: a profile-driven home (design §5.8) ---------------------------------------

BERLIN = ZoneInfo("Europe/Berlin")
HOME = profile_from_dict(
    {
        "capacity_kwh": 10,
        "charge_power_kw": 5,
        "discharge_power_kw": 5,
        "timezone": "Europe/Berlin",
        "soc_unit": "percent",
        "tariff": {
            "import_per_kwh": 0.30,
            "export_per_kwh": 0.08,
            "time_of_use": [{"hours": [17, 21], "import_per_kwh": 0.45}],
        },
    }
)
# What the embedded home default reads, as the server describes it.
SDP = ServedInputs.from_description(
    read_manifest(REPO_ROOT / "service" / "models" / "sdp").inputs.model_dump()
)
# Monday 2024-03-04, the hour 12:00–13:00 in Berlin: what Home Assistant sends (strings, percent).
MINIMAL = {"timestamp": "2024-03-04T13:00:00+01:00", "load_kwh": "1.25", "pv_kwh": 2.5, "soc": "40"}


def _obs(reading: dict, inputs: ServedInputs = SDP) -> dict[str, float]:
    return observation_dict(home_observation(reading, HOME, inputs=inputs))


def test_a_home_with_only_the_required_readings_is_served_by_the_home_default() -> None:
    obs = _obs(MINIMAL)
    assert (obs["month"], obs["day_type"], obs["hour"]) == (3, 1, 13)
    assert obs["non_shiftable_load"] == 1.25 and obs["solar_generation"] == 2.5
    assert obs["electrical_storage_soc"] == pytest.approx(0.4)  # 40 % → 0.4
    assert obs["electricity_pricing"] == pytest.approx(0.30)  # the declared tariff's hour
    unread = [n for n in OBSERVATION_NAMES if n not in SDP.required]
    assert SDP.neutral == NEUTRAL_INPUT  # the bridge fills what the service would
    weather = [n for n in unread if "irradiance" in n or "outdoor" in n or n == "carbon_intensity"]
    assert weather and all(obs[n] == NEUTRAL_INPUT for n in weather)
    assert obs["net_electricity_consumption"] == NEUTRAL_INPUT  # sdp does not read it either


def test_nothing_is_filled_for_a_bundle_that_reads_it() -> None:
    """Without knowing what the served bundle reads, every observation is needed: a home without
    weather is told which field is missing, never given invented weather."""
    with pytest.raises(ReadingError) as caught:
        home_observation(MINIMAL, HOME)
    assert caught.value.field == "outdoor_temperature_c"
    reads_carbon = ServedInputs(frozenset(SDP.required | {"carbon_intensity"}))
    with pytest.raises(ReadingError) as caught:
        home_observation(MINIMAL, HOME, inputs=reads_carbon)
    assert caught.value.field == "carbon_kg_per_kwh"
    assert "the served model reads carbon_intensity" in str(caught.value)


def test_the_hours_price_is_required_unless_the_profile_declares_a_tariff() -> None:
    """The contract's price is needed whatever the bundle reads (sdp reads no price)."""
    no_tariff = profile_from_dict(
        {"capacity_kwh": 10, "charge_power_kw": 5, "discharge_power_kw": 5}
    )
    reading = {**MINIMAL, "soc": 0.4}
    with pytest.raises(ReadingError, match="or declare a tariff") as caught:
        home_observation(reading, no_tariff, inputs=SDP)
    assert caught.value.field == "price_per_kwh"
    obs = observation_dict(
        home_observation({**reading, "price_per_kwh": "0.3"}, no_tariff, inputs=SDP)
    )
    assert obs["electricity_pricing"] == pytest.approx(0.3)


@pytest.mark.parametrize(
    ("changes", "field", "words"),
    [
        ({"soc": "140"}, "soc", "outside 0..100 % (percent)"),
        ({"soc": "forty"}, "soc", "is not a number"),
        ({"load_kwh": "nan"}, "load_kwh", "is not a finite number"),
        ({"pv_kwh": -1}, "pv_kwh", "is outside 0..inf"),
        ({"timestamp": "2024-03-04T13:00:00"}, "timestamp", "no time zone"),
        ({"timestamp": None}, "timestamp", "is missing"),
        ({"price_ahead_per_kwh": []}, "price_ahead_per_kwh", "list of 1..48"),
        ({"price_ahead_per_kwh": [0.1, 12]}, "price_ahead_per_kwh", "[1] = 12 is outside"),
        ({"export_price_per_kwh": 11}, "export_price_per_kwh", "outside -10..10"),
        ({"pv_ahead_kwh": [0.5, "x"]}, "pv_ahead_kwh[1]", "is not a number"),
    ],
)
def test_a_bad_home_reading_is_named(changes: dict, field: str, words: str) -> None:
    reading = {k: v for k, v in {**MINIMAL, **changes}.items() if v is not None}
    with pytest.raises(ReadingError) as caught:
        home_observation(reading, HOME, inputs=SDP)
    assert caught.value.field == field
    assert words in str(caught.value)


def test_a_missing_required_reading_is_named() -> None:
    every = ServedInputs(frozenset(OBSERVATION_NAMES))
    for field in ("load_kwh", "pv_kwh", "soc"):
        reading = {k: v for k, v in MINIMAL.items() if k != field}
        for inputs in (SDP, every, ServedInputs(frozenset({"hour"}))):  # whatever the bundle reads
            with pytest.raises(ReadingError) as caught:
                home_observation(reading, HOME, inputs=inputs)
            assert caught.value.field == field and "is missing" in str(caught.value)


def test_percent_is_only_read_where_the_profile_declares_it() -> None:
    fraction = profile_from_dict(
        {"capacity_kwh": 10, "charge_power_kw": 5, "discharge_power_kw": 5}
    )
    with pytest.raises(ReadingError, match=r"'soc' = 40 .*outside 0..1"):
        home_observation({**MINIMAL, "price_per_kwh": 0.3}, fraction, inputs=SDP)
    # The 28-observation format (no profile) stays numbers only.
    with pytest.raises(ReadingError, match=r"'load_kwh' = '1\.25' is not a number"):
        build_observation(MINIMAL)


def test_the_load_follows_from_the_grid_meter_and_the_battery_flow() -> None:
    # net = load − pv + battery: 0.5 kWh imported while PV gave 2.0 and the battery took 1.0.
    metered = {**MINIMAL, "net_kwh": 0.5, "battery_kwh": 1.0, "pv_kwh": 2.0}
    del metered["load_kwh"]
    obs = _obs(metered)
    assert obs["non_shiftable_load"] == pytest.approx(1.5)
    wrong_sign = {**metered, "net_kwh": -2.0}  # −2 + 2 − 1: export counted as import
    with pytest.raises(ReadingError, match="is -1 kWh < 0: check the signs") as caught:
        home_observation(wrong_sign, HOME, inputs=SDP)
    assert caught.value.field == "load_kwh"


def test_known_prices_ahead_and_the_tariff_give_the_price_forecasts() -> None:
    every = ServedInputs(frozenset(OBSERVATION_NAMES))
    weather = {name: 0.0 for name in ("outdoor_temperature_c", "outdoor_humidity_pct")}
    weather |= {"diffuse_solar_w_m2": 0.0, "direct_solar_w_m2": 0.0, "carbon_kg_per_kwh": 0.3}
    reading = {**MINIMAL, **weather, "net_kwh": -1.25, "price_per_kwh": "0.25"}
    # The hour starts 12:00 Berlin: +6 h = 18:00 (peak 0.45), +12 h = 00:00, +24 h = 12:00 (flat).
    obs = _obs(reading, every)
    assert obs["electricity_pricing"] == pytest.approx(0.25)  # the reading's price wins
    assert [obs[f"electricity_pricing_predicted_{h}h"] for h in (6, 12, 24)] == pytest.approx(
        [0.45, 0.30, 0.30]
    )
    ahead = [round(0.01 * k, 2) for k in range(1, 25)]  # the next 24 hours' day-ahead prices
    obs = _obs({**reading, "price_ahead_per_kwh": ahead}, every)
    assert [obs[f"electricity_pricing_predicted_{h}h"] for h in (6, 12, 24)] == pytest.approx(
        [0.06, 0.12, 0.24]
    )
    # Twelve hours known: 6 and 12 from the list, 24 from the tariff.
    obs = _obs({**reading, "price_ahead_per_kwh": ahead[:12]}, every)
    assert [obs[f"electricity_pricing_predicted_{h}h"] for h in (6, 12, 24)] == pytest.approx(
        [0.06, 0.12, 0.30]
    )


def test_the_profiles_zone_sets_the_calendar() -> None:
    # 23:00 UTC on Sunday 2024-03-03 is midnight in Berlin: the hour 23:00–24:00 of Sunday.
    obs = _obs({**MINIMAL, "timestamp": "2024-03-03T23:00:00+00:00"})
    assert (obs["day_type"], obs["hour"]) == (7, 24)


def test_served_inputs_are_read_from_the_description_or_refused() -> None:
    assert ServedInputs.from_description({"required": ["hour"], "neutral": 0}).fields() == []
    assert SDP.fields() == ["load_kwh", "pv_kwh", "soc"]
    for bad in (
        None,
        {"required": "hour"},
        {"required": ["wind"]},
        {"required": [], "neutral": "0"},
    ):
        with pytest.raises(ValueError):
            ServedInputs.from_description(bad)
