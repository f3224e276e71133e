"""The pure mapping pieces of research/worlds/emhass_column.py (EMHASS as a zoo column).

Runs without emhass; the checks against EMHASS itself are skipped where it is not installed (it
is not a dependency of Chorus: only the scratch venv of research/worlds/emhass.md has it).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from clients.sim.worlds import BATTERY_2022, Battery
from research.worlds.emhass_column import (
    HORIZON_HOURS,
    action_from_plan,
    battery_parameters,
    config_overrides,
    persistence_forecast,
)


def test_persistence_is_the_same_hour_yesterday() -> None:
    history = np.arange(30.0)[:, None] * np.array([[1.0, 10.0]])  # rows 0..29, two homes
    forecast = persistence_forecast(history)
    assert forecast.shape == (2, HORIZON_HOURS)
    # Rows 30..53 are forecast by rows 6..29.
    np.testing.assert_array_equal(forecast[0], np.arange(6.0, 30.0))
    np.testing.assert_array_equal(forecast[1], 10.0 * np.arange(6.0, 30.0))


def test_persistence_before_a_day_is_seen_takes_the_first_row() -> None:
    history = np.array([[5.0], [6.0], [7.0]])  # rows 0..2: rows 3..26 ask for rows -21..2
    forecast = persistence_forecast(history)
    np.testing.assert_array_equal(forecast[0], [5.0] * 22 + [6.0, 7.0])
    np.testing.assert_array_equal(persistence_forecast(history, hours=2)[0], [5.0, 5.0])


@pytest.mark.parametrize("hours", [0, 25])
def test_persistence_refuses_a_horizon_beyond_a_day(hours: int) -> None:
    with pytest.raises(ValueError, match=r"hours must be 1\.\.24"):
        persistence_forecast(np.zeros((3, 1)), hours)


def test_persistence_refuses_an_empty_history() -> None:
    with pytest.raises(ValueError, match="nothing has been observed"):
        persistence_forecast(np.zeros((0, 1)))


def test_the_2022_battery_in_emhass_parameters() -> None:
    spec = BATTERY_2022.spec()  # 6.4 kWh, 5 kW, round trip 0.9
    assert (spec.capacity_kwh, spec.nominal_power_kw, spec.efficiency) == (6.4, 5.0, 0.9)
    params = battery_parameters(spec)
    root = math.sqrt(0.9)  # 0.9486833
    assert params["battery_nominal_energy_capacity"] == pytest.approx(6400.0)
    assert params["battery_charge_efficiency"] == pytest.approx(0.9486833)
    assert params["battery_discharge_efficiency"] == pytest.approx(root)
    assert params["battery_charge_power_max"] == pytest.approx(4743.4165)
    assert params["battery_discharge_power_max"] == pytest.approx(5270.4628)


@pytest.mark.parametrize("battery", [Battery(3.3, 1.6), Battery(13.5, 5.0)])
@pytest.mark.parametrize("efficiency", [0.81, 0.9, 1.0])
def test_emhass_reaches_the_nominal_power_on_the_grid_side(
    battery: Battery, efficiency: float
) -> None:
    # EMHASS bounds stored power: its grid-side charge is max/η_ch, its discharge η_dis·max.
    params = battery_parameters(replace(battery.spec(), efficiency=efficiency))
    grid_charge_w = params["battery_charge_power_max"] / params["battery_charge_efficiency"]
    grid_discharge_w = (
        params["battery_discharge_power_max"] * params["battery_discharge_efficiency"]
    )
    assert grid_charge_w == pytest.approx(battery.power_kw * 1000.0)
    assert grid_discharge_w == pytest.approx(battery.power_kw * 1000.0)
    round_trip = params["battery_charge_efficiency"] * params["battery_discharge_efficiency"]
    assert round_trip == pytest.approx(efficiency)


def test_the_action_is_the_planned_hour_as_a_fraction_of_capacity() -> None:
    assert action_from_plan(3200.0, 6.4) == pytest.approx(-0.5)  # EMHASS: > 0 discharges
    assert action_from_plan(-1600.0, 3.2) == pytest.approx(0.5)
    assert action_from_plan(0.0, 10.0) == 0.0


def test_the_overrides_change_only_the_battery_step_and_loads() -> None:
    overrides = config_overrides(BATTERY_2022.spec())
    assert overrides["set_use_battery"] is True
    assert overrides["optimization_time_step"] == 60
    assert overrides["number_of_deferrable_loads"] == 0
    assert overrides["nominal_power_of_deferrable_loads"] == []
    # Nothing of the defaults the study relies on is overridden.
    for default in (
        "costfun",
        "battery_minimum_state_of_charge",
        "battery_maximum_state_of_charge",
        "battery_target_state_of_charge",
        "set_nodischarge_to_grid",
        "delta_forecast_daily",
    ):
        assert default not in overrides


def _emhass() -> Path:
    emhass = pytest.importorskip("emhass", reason="emhass is only in the study's scratch venv")
    return Path(emhass.__file__).parent


def test_every_override_is_a_key_of_emhass_defaults() -> None:
    defaults = json.loads((_emhass() / "data" / "config_defaults.json").read_text())
    assert set(config_overrides(BATTERY_2022.spec())) <= set(defaults)
    assert defaults["costfun"] == "profit"
    assert defaults["delta_forecast_daily"] == 1  # with 60-min steps: a 24-step horizon


def test_persistence_is_emhass_naive_forecast() -> None:
    _emhass()
    import pandas as pd
    from emhass.forecast import Forecast

    observed = np.random.default_rng(29).uniform(0.0, 3.0, size=40)
    for t in (2, 23, 30, 39):
        history = pd.Series(
            observed[: t + 1], index=pd.date_range("2022-03-01", periods=t + 1, freq="h", tz="UTC")
        )
        dates = pd.date_range(history.index[-1] + pd.Timedelta(hours=1), periods=24, freq="h")
        theirs = Forecast.get_naive_load_forecast(
            history, dates, tolerance=pd.Timedelta(minutes=30)
        )
        ours = persistence_forecast(observed[: t + 1, None])[0]
        np.testing.assert_array_equal(ours, theirs.to_numpy())


def test_emhass_charges_before_a_dear_evening() -> None:
    _emhass()
    import pandas as pd

    from research.worlds.emhass_column import build_optimization

    optimization = build_optimization(BATTERY_2022.spec())
    index = pd.date_range("2022-01-01", periods=HORIZON_HOURS, freq="h", tz="UTC")
    cheap_then_dear = np.where(np.arange(HORIZON_HOURS) < 12, 0.1, 0.5)
    frame = pd.DataFrame({"unit_load_cost": cheap_then_dear, "unit_prod_price": 0.0}, index=index)
    result = optimization.perform_naive_mpc_optim(
        frame,
        pd.Series(0.0, index=index),
        pd.Series(1000.0, index=index),
        HORIZON_HOURS,
        soc_init=0.3,
        soc_final=0.6,
    )
    assert optimization.optim_status == "Optimal"
    # Cheap hours charge (P_batt < 0) and the dear ones discharge into the 1 kW load, never more.
    assert float(result["P_batt"].iloc[:12].sum()) < 0.0
    assert float(result["P_batt"].iloc[12:].max()) <= 1000.0 + 1e-6
    assert float(result["P_batt"].iloc[12:].sum()) > 0.0
