"""Action ↔ battery power setpoint in W, with the limits the simulator applies.

Chorus answers an action a: the fraction of the battery's nominal capacity C to charge (a > 0) or
discharge (a < 0) during the coming hour. An inverter wants a power. Sign convention here, as in
the action: **positive W charges the battery (the house draws power into it), negative W
discharges it** (many inverters count discharge as positive: negate for those).

`setpoint_w` runs the request through `clients.sim.battery.step_battery` for one hour, the same
physics as the simulator the ensemble was trained in: the nominal power, the capacity-power curve
(less power above 80 % SoC), the room left in the battery, the depth of discharge and the energy
left above it. The setpoint is the energy balance the house sees over that hour, b [kWh] / 1 h,
in W: what the simulator would add to the home's net consumption. `action_from_power_w` is the
inverse of the request, a = P·1 h / C, before those limits.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from clients.sim.battery import BatteryParams, BatteryState, step_battery
from clients.sim.citylearn_data import (
    DEFAULT_CAPACITY_POWER_CURVE,
    DEFAULT_POWER_EFFICIENCY_CURVE,
    BatterySpec,
)

W_PER_KW = 1000.0
HOUR_H = 1.0
"""A decision lasts one hour, so an energy in kWh over it is a power in kW."""
FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class HomeBattery:
    """A home's battery in the simulator's terms (defaults: the CityLearn 2022 battery).

    Attributes:
        capacity_kwh: nominal capacity C (the action is a fraction of it).
        nominal_power_kw: the inverter's maximum charge/discharge power P.
        depth_of_discharge: fraction of C that may be discharged (SoC floor = 1 − this).
        efficiency: round-trip technical efficiency assumed for the last hour (the discharge limit
            uses it before the power-efficiency curve takes over).
    """

    capacity_kwh: float = 6.4
    nominal_power_kw: float = 5.0
    depth_of_discharge: float = 1.0
    efficiency: float = 0.9

    def __post_init__(self) -> None:
        if not (self.capacity_kwh > 0 and self.nominal_power_kw > 0):
            raise ValueError(
                f"battery capacity_kwh and nominal_power_kw must be > 0, got {self.capacity_kwh} "
                f"and {self.nominal_power_kw}"
            )
        if not 0 < self.depth_of_discharge <= 1 or not 0 < self.efficiency <= 1:
            raise ValueError("battery depth_of_discharge and efficiency must be in (0, 1]")

    @functools.cached_property
    def params(self) -> BatteryParams:
        """The simulator's parameters for this battery (CityLearn defaults for the rest); made
        once per battery (a fleet bridge asks for every home's every hour)."""
        spec = BatterySpec(
            capacity_kwh=self.capacity_kwh,
            nominal_power_kw=self.nominal_power_kw,
            efficiency=self.efficiency,
            capacity_loss_coefficient=0.0,  # one hour ahead, degradation changes nothing
            loss_coefficient=0.0,
            depth_of_discharge=self.depth_of_discharge,
            initial_soc=1.0 - self.depth_of_discharge,
            power_efficiency_curve=DEFAULT_POWER_EFFICIENCY_CURVE,
            capacity_power_curve=DEFAULT_CAPACITY_POWER_CURVE,
        )
        return BatteryParams.from_specs([spec])


def setpoint_w(action: ArrayLike, soc: ArrayLike, battery: HomeBattery) -> FloatArray:
    """Power in W (+ charge, − discharge) that carries out `action` at `soc` for one hour.

    Args:
        action: fraction(s) of capacity to charge; any shape, finite.
        soc: state(s) of charge in [0, 1], broadcastable against `action`.
        battery: the home's battery.

    Raises:
        ValueError: for a non-finite action or an SoC outside [0, 1].
    """
    action_array, soc_array = np.broadcast_arrays(
        np.asarray(action, dtype=np.float64), np.asarray(soc, dtype=np.float64)
    )
    if not np.all(np.isfinite(action_array)):
        raise ValueError("action must be finite")
    if not np.all((soc_array >= 0.0) & (soc_array <= 1.0)):
        raise ValueError("soc must be in [0, 1]")
    params = battery.params
    flat_soc = soc_array.reshape(-1)
    state = BatteryState(
        soc=flat_soc,
        capacity_kwh=np.full_like(flat_soc, battery.capacity_kwh),
        efficiency=np.full_like(flat_soc, battery.efficiency),
    )
    _, balance_kwh = step_battery(state, action_array.reshape(-1), params)
    power_w: FloatArray = (balance_kwh / HOUR_H * W_PER_KW).reshape(action_array.shape)
    return power_w


def action_from_power_w(power_w: ArrayLike, battery: HomeBattery) -> FloatArray:
    """The action that requests `power_w` (+ charge) for one hour: P·1 h / C, before any limit."""
    action: FloatArray = (
        np.asarray(power_w, dtype=np.float64) / W_PER_KW * HOUR_H / battery.capacity_kwh
    )
    return action
