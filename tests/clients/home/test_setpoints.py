"""clients.home.setpoints: action ↔ W, hand-computed through CityLearn's limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from clients.home.setpoints import HomeBattery, action_from_power_w, setpoint_w
from clients.sim.vec_env import VecBatteryEnv

BATTERY = HomeBattery()  # 6.4 kWh, 5 kW: the CityLearn 2022 battery


def _efficiency(power_fraction: float) -> float:
    """CityLearn's power-efficiency curve (0, .83) (.3, .83) (.7, .9) (.8, .9) (1, .85)."""
    return float(np.interp(power_fraction, [0, 0.3, 0.7, 0.8, 1.0], [0.83, 0.83, 0.9, 0.9, 0.85]))


def test_charge_within_every_limit_is_the_requested_power() -> None:
    # a = 0.5 at SoC 0.2: request 3.2 kWh < 5 kW and < the 5.12 kWh of room left → +3200 W
    assert setpoint_w(0.5, 0.2, BATTERY) == pytest.approx(3200.0, abs=1e-3)


def test_discharge_is_limited_by_the_energy_left() -> None:
    # a = −1 at SoC 0.3: at most 0.3·6.4·√0.9 kWh leave; the house sees that times √η/√η_prev.
    limit_kwh = 0.3 * 6.4 * math.sqrt(0.9)
    eta = _efficiency(limit_kwh / 5.0)
    expected_w = -0.3 * 6.4 * math.sqrt(eta) * 1000.0  # the battery empties: E₁ = 0
    assert setpoint_w(-1.0, 0.3, BATTERY) == pytest.approx(expected_w, rel=1e-6)


def test_charge_near_full_is_limited_by_the_room_left() -> None:
    # a = 1 at SoC 0.9: P_max = 5·(1 − 0.8·0.1/0.2) = 3 kW, room 0.64 kWh → +640 W
    assert setpoint_w(1.0, 0.9, BATTERY) == pytest.approx(640.0, abs=1e-3)


def test_power_is_capped_at_the_nominal_power_of_a_bigger_battery() -> None:
    big = HomeBattery(capacity_kwh=13.5, nominal_power_kw=3.0)
    assert setpoint_w(0.5, 0.1, big) == pytest.approx(3000.0, abs=1e-3)  # asks 6.75 kW


def test_shapes_broadcast_and_zero_is_zero() -> None:
    power = setpoint_w(np.array([[0.0, 0.1], [-0.1, 0.0]]), 0.5, BATTERY)
    assert power.shape == (2, 2)
    assert power[0, 0] == 0.0 and power[1, 1] == 0.0
    assert power[0, 1] > 0 > power[1, 0]


def test_the_setpoint_is_what_the_simulator_adds_to_the_net_consumption() -> None:
    env = VecBatteryEnv([6], "test")
    obs = env.reset()
    for action in (0.4, 0.3, -0.2, -0.6, 0.0, 0.8):
        soc, last_efficiency = env.soc[0], float(env.battery_state.efficiency[0])
        step = env.step(np.array([action]))
        balance_kwh = env.net_kwh[0] - (float(step.obs[0, 20]) - float(step.obs[0, 21]))
        # The discharge limit uses the last hour's efficiency: give the home the same battery.
        battery = HomeBattery(efficiency=last_efficiency)
        expected = setpoint_w(action, soc, battery) / 1000.0
        assert balance_kwh == pytest.approx(float(expected), abs=1e-5)
        obs = step.obs
    assert obs.shape == (1, 28)


@given(st.floats(-5000.0, 5000.0), st.floats(0.0, 1.0))
def test_inverse_of_the_request(power_w: float, soc: float) -> None:
    action = float(action_from_power_w(power_w, BATTERY))
    assert action == pytest.approx(power_w / 6400.0)
    # Within every limit the setpoint gives the requested power back.
    if 0 <= power_w <= 5000 * 0.2 and soc <= 0.8:
        assert setpoint_w(action, soc, BATTERY) == pytest.approx(power_w, abs=1e-2)


@pytest.mark.parametrize(
    ("action", "soc", "message"),
    [(math.nan, 0.5, "finite"), (0.1, 1.5, r"\[0, 1\]"), (0.1, -0.1, r"\[0, 1\]")],
)
def test_bad_inputs(action: float, soc: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        setpoint_w(action, soc, BATTERY)


def test_bad_battery() -> None:
    with pytest.raises(ValueError, match="must be > 0"):
        HomeBattery(capacity_kwh=0.0)
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        HomeBattery(depth_of_discharge=1.5)
