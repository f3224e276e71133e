"""Battery physics against hand-computed CityLearn 2.1.2 steps, plus invariants."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clients.sim.battery import (
    BatteryParams,
    BatteryState,
    PiecewiseLinear,
    initial_state,
    step_battery,
)
from clients.sim.citylearn_data import load_building

CAPACITY = 6.4
POWER = 5.0
LOSS_COEFFICIENT = 1e-5


@pytest.fixture(scope="module")
def params() -> BatteryParams:
    """The 2022 battery (all buildings share it), for one environment."""
    return BatteryParams.from_specs([load_building(1).battery])


def efficiency_curve(x: float) -> float:
    """CityLearn's default power-efficiency curve, by hand."""
    knots = [(0.0, 0.83), (0.3, 0.83), (0.7, 0.9), (0.8, 0.9), (1.0, 0.85)]
    for (x0, y0), (x1, y1) in itertools.pairwise(knots):
        if x <= x1:
            return y0 + (x - x0) * (y1 - y0) / (x1 - x0)
    raise AssertionError("beyond the curve")


def state(soc: float, capacity: float = CAPACITY, efficiency: float = 0.9) -> BatteryState:
    return BatteryState(np.array([soc]), np.array([capacity]), np.array([efficiency]))


def one_step(params: BatteryParams, start: BatteryState, action: float) -> tuple[float, ...]:
    after, balance = step_battery(start, np.array([action]), params)
    return (
        float(after.soc[0]),
        float(balance[0]),
        float(after.capacity_kwh[0]),
        float(after.efficiency[0]),
    )


def test_spec_of_the_2022_schema(params: BatteryParams) -> None:
    assert params.capacity_kwh.tolist() == [CAPACITY]
    assert params.nominal_power_kw.tolist() == [POWER]
    assert params.initial_soc.tolist() == [0.0]
    assert params.initial_efficiency.tolist() == [0.9]
    assert params.loss_coefficient.tolist() == [0.0]
    assert initial_state(params).capacity_kwh.tolist() == [CAPACITY]


def test_charge_from_empty(params: BatteryParams) -> None:
    # request 0.5 · 6.4 = 3.2 kWh < 5 kW; efficiency at 3.2/5 = 0.64 of nominal power.
    soc, balance, capacity, efficiency = one_step(params, state(0.0), 0.5)
    eta = 0.83 + (0.64 - 0.3) * 0.07 / 0.4
    assert efficiency == pytest.approx(eta, abs=1e-12)
    assert soc == pytest.approx(3.2 * math.sqrt(eta) / CAPACITY, abs=1e-7)
    assert balance == pytest.approx(3.2, abs=1e-6)  # grid-side energy is the request
    assert capacity == pytest.approx(CAPACITY - LOSS_COEFFICIENT * CAPACITY * 3.2 / (2 * CAPACITY))


def test_charge_limited_by_nominal_power(params: BatteryParams) -> None:
    # SoC 0.1: request 6.4 kWh, but at most 5 kW; efficiency at full power is 0.85.
    soc, balance, _, efficiency = one_step(params, state(0.1), 1.0)
    assert efficiency == pytest.approx(0.85)
    assert balance == pytest.approx(5.0, abs=1e-6)
    assert soc == pytest.approx((0.64 + 5.0 * math.sqrt(0.85)) / CAPACITY, abs=1e-7)


def test_charge_limited_by_room_left(params: BatteryParams) -> None:
    # SoC 0.9: the curve allows 5 · (1 − 0.8 · 0.1/0.2) = 3 kW, room is 6.4 − 5.76 = 0.64 kWh.
    soc, balance, _, efficiency = one_step(params, state(0.9), 1.0)
    assert efficiency == pytest.approx(0.83)  # 0.64 / 5 = 0.128 of nominal power
    assert balance == pytest.approx(0.64, abs=1e-6)
    assert soc == pytest.approx((5.76 + 0.64 * math.sqrt(0.83)) / CAPACITY, abs=1e-7)


def test_charge_power_curve_binds_above_80_percent(params: BatteryParams) -> None:
    # SoC 0.82 of a (pretend) 40 kWh battery: 7.2 kWh of room, but the curve allows only 4.6 kW.
    big = dataclasses.replace(params, capacity_kwh=np.array([40.0]))
    soc, balance, _, _ = one_step(big, state(0.82, capacity=40.0), 1.0)
    max_power = POWER * (1.0 - 0.8 * (0.82 - 0.8) / 0.2)
    eta = efficiency_curve(max_power / POWER)
    assert balance == pytest.approx(max_power, abs=1e-5)
    assert soc == pytest.approx((0.82 * 40.0 + max_power * math.sqrt(eta)) / 40.0, abs=1e-7)


def test_discharge(params: BatteryParams) -> None:
    # SoC 0.8: request −3.2 kWh; the SoC limit −0.8·6.4·√0.9 and the 5 kW limit do not bind.
    soc, balance, capacity, efficiency = one_step(params, state(0.8), -0.5)
    eta = efficiency_curve(0.64)
    assert efficiency == pytest.approx(eta)
    assert soc == pytest.approx((5.12 - 3.2 / math.sqrt(eta)) / CAPACITY, abs=1e-7)
    assert balance == pytest.approx(-3.2, abs=1e-6)
    assert capacity == pytest.approx(CAPACITY - LOSS_COEFFICIENT * 3.2 / 2)


def test_discharge_limited_by_stored_energy(params: BatteryParams) -> None:
    # SoC 0.1: CityLearn limits the discharge to SoC·C·√η_prev (η_prev = 0.9) ...
    soc, balance, _, efficiency = one_step(params, state(0.1), -1.0)
    energy = 0.64 * math.sqrt(0.9)
    assert efficiency == pytest.approx(efficiency_curve(energy / POWER))
    # ... then divides by √η = √0.83, which overshoots: the battery ends empty.
    assert soc == 0.0
    assert balance == pytest.approx(-0.64 * math.sqrt(0.83), abs=1e-6)


def test_discharge_limit_uses_previous_efficiency(params: BatteryParams) -> None:
    # With η_prev = 0.83 the limit is 0.64·√0.83, and the battery again ends empty.
    soc, balance, _, _ = one_step(params, state(0.1, efficiency=0.83), -1.0)
    assert soc == pytest.approx(0.0, abs=1e-7)
    assert balance == pytest.approx(-0.64 * math.sqrt(0.83), abs=1e-6)


def test_zero_action_on_a_degraded_full_battery_discharges(params: BatteryParams) -> None:
    # Full battery whose capacity has degraded to 6.39 kWh: "charge" min(…, 6.39 − 6.4, 0) < 0.
    soc, balance, _, _ = one_step(params, state(1.0, capacity=6.39), 0.0)
    eta = 0.83
    assert soc == pytest.approx((6.4 - 0.01 / math.sqrt(eta)) / CAPACITY, abs=1e-7)
    assert balance == pytest.approx(-0.01, abs=1e-6)


def test_zero_action_is_a_no_op(params: BatteryParams) -> None:
    soc, balance, capacity, efficiency = one_step(params, state(0.5, capacity=6.3), 0.0)
    assert (soc, balance, capacity) == (pytest.approx(0.5), 0.0, 6.3)
    assert efficiency == pytest.approx(0.83)


def test_degradation_compounds(params: BatteryParams) -> None:
    start = state(0.0)
    first, balance = step_battery(start, np.array([0.5]), params)
    second, balance_2 = step_battery(first, np.array([-0.5]), params)
    c1 = CAPACITY - LOSS_COEFFICIENT * CAPACITY * abs(balance[0]) / (2 * CAPACITY)
    c2 = c1 - LOSS_COEFFICIENT * CAPACITY * abs(balance_2[0]) / (2 * c1)
    assert second.capacity_kwh[0] == pytest.approx(c2, rel=1e-12)


def test_soc_and_balance_are_float32_values(params: BatteryParams) -> None:
    after, balance = step_battery(state(0.3), np.array([0.37]), params)
    assert after.soc[0] == np.float64(np.float32(after.soc[0]))
    assert balance[0] == np.float64(np.float32(balance[0]))


def test_piecewise_linear_matches_citylearn_rule() -> None:
    curve = PiecewiseLinear.from_knots([(0.0, 1.0), (0.8, 1.0), (1.0, 0.2)])
    x = np.array([-0.5, 0.0, 0.4, 0.8, 0.9, 1.0])
    np.testing.assert_allclose(curve(x), [1.0, 1.0, 1.0, 1.0, 0.6, 0.2], atol=1e-12)
    # Beyond the last knot CityLearn's argmax finds nothing and extrapolates the first segment.
    np.testing.assert_allclose(curve(np.array([1.2, 0.9])), [1.0, 0.6], atol=1e-12)
    with pytest.raises(ValueError, match="increasing"):
        PiecewiseLinear.from_knots([(0.0, 1.0), (0.0, 2.0)])


@settings(max_examples=200, deadline=None)
@given(
    soc=st.floats(0.0, 1.0),
    capacity=st.floats(6.0, 6.4),
    efficiency=st.sampled_from([0.83, 0.85, 0.9]),
    action=st.floats(-2.0, 2.0),
)
def test_step_invariants(
    params: BatteryParams, soc: float, capacity: float, efficiency: float, action: float
) -> None:
    soc = float(np.float32(soc))
    after, balance = step_battery(state(soc, capacity, efficiency), np.array([action]), params)
    assert 0.0 <= after.soc[0] <= 1.0
    assert abs(balance[0]) <= POWER + 1e-6
    assert after.capacity_kwh[0] <= capacity
    if action > 0 and soc * CAPACITY < capacity:
        assert after.soc[0] >= soc - 1e-7  # charging never loses energy
    if action < 0:
        assert after.soc[0] <= soc + 1e-7
