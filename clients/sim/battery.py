r"""Battery physics of CityLearn 2.1.2 for the 2022 schema, as pure vectorised numpy.

Everything here works on arrays over E environments at once; `clients.sim.vec_env.VecBatteryEnv` and
`clients.sim.env.BatteryEnv` both step through `step_battery`, so they compute the same numbers.

Reproduced from `citylearn.building.Building.update_electrical_storage` and
`citylearn.energy_model.Battery.charge` / `StorageDevice.charge` (CityLearn 2.1.2). Per hour,
with nominal capacity C, degraded capacity C_deg, nominal power P, stored SoC s (a fraction of C),
the previous hour's technical efficiency η_prev and the action a (fraction of C to charge; < 0
discharges):

    E₀      = max(0, s·C·(1 − loss))                          energy at the start of the hour [kWh]
    request = a·C                                             (no power outages: flexibility is ∞)
    P_max   = P·f_cap(E₀ / C)                                 capacity-power curve
    e       = min(P_max, P, C_deg − E₀, request)              if request ≥ 0
            = max(−P_max, −max(s − (1 − dod), 0)·C·√η_prev, request)   otherwise
    η       = f_eff(|e| / P)                                  power-efficiency curve
    E₁      = min(E₀ + e·√η, C)  if e ≥ 0,   max(0, E₀ + e/√η)  if e < 0
    s'      = E₁ / C                                          stored as float32, as CityLearn does
    b       = (E₁ − E₀)/√η  if E₁ ≥ E₀,   (E₁ − E₀)·√η  otherwise     energy balance [kWh], float32
    C_deg'  = max(C_deg − κ·C·|b| / (2·C_deg), 0)             capacity degradation
    net     = d − g + b                                       net electricity consumption [kWh]

f_cap and f_eff are piecewise linear over their knots, with CityLearn's segment choice
``idx = max(0, argmax(x <= xs) − 1)`` (a value beyond the last knot extrapolates the first
segment). A zero action on a battery whose energy exceeds the freshly degraded capacity gives a
small discharge (C_deg − E₀ < 0), exactly as in CityLearn. PV generation is
g = nominal_power·(W/kW)/1000 (`clients.sim.citylearn_data`). The 2022 schema sets C = 6.4 kWh,
P = 5 kW, η₀ = 0.9, κ = 1e-5, loss = 0, and leaves dod = 1 and the initial SoC = 1 − dod = 0 at
CityLearn's defaults.

The reference is CityLearn 2.1.2 running on numpy 1.x, the numpy of its time (it pins
pandas==1.3.5): against it, `tools/citylearn_parity.py` finds identical SoC trajectories. Under
numpy ≥ 2 (NEP 50) CityLearn's own scalar arithmetic silently drops to float32 in places and its SoC
drifts by up to ~1e-3 from its numpy-1 self over a year; we do not reproduce that artefact.

`clients.sim.rollout` runs these physics over the data, closed or open loop (docs/design.md §4).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from bundles.planning import PiecewiseLinear
from clients.sim.citylearn_data import BatterySpec

FloatArray = NDArray[np.float64]

ZERO_DIVISION_PLACEHOLDER = 1e-6
"""CityLearn's guard against division by a zero capacity or power (`citylearn.data`)."""


@dataclass(frozen=True)
class BatteryParams:
    """Battery constants for E environments (per-env arrays; the two curves are shared)."""

    capacity_kwh: FloatArray
    nominal_power_kw: FloatArray
    loss_coefficient: FloatArray
    capacity_loss_coefficient: FloatArray
    depth_of_discharge: FloatArray
    initial_soc: FloatArray
    initial_efficiency: FloatArray
    power_efficiency: PiecewiseLinear
    """Efficiency as a function of |energy| / nominal power."""
    capacity_power: PiecewiseLinear
    """Maximum power / nominal power as a function of SoC."""
    # Per-step constants derived once (same evaluation order as CityLearn, so the same numbers).
    retention: FloatArray = field(init=False)
    """1 − loss_coefficient: fraction of the stored energy kept over an hour."""
    soc_floor: FloatArray = field(init=False)
    """1 − depth_of_discharge: the lowest SoC a discharge may reach."""
    capacity_loss_kwh: FloatArray = field(init=False)
    """capacity_loss_coefficient · capacity_kwh."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "retention", 1.0 - self.loss_coefficient)
        object.__setattr__(self, "soc_floor", 1.0 - self.depth_of_discharge)
        object.__setattr__(
            self, "capacity_loss_kwh", self.capacity_loss_coefficient * self.capacity_kwh
        )

    @classmethod
    def from_specs(cls, specs: Sequence[BatterySpec]) -> BatteryParams:
        """Stack one `BatterySpec` per environment.

        Raises:
            ValueError: for a non-positive capacity or power, or if the environments do not share
                both curves.
        """
        if not specs:
            raise ValueError("need at least one battery spec")
        for spec in specs:
            # Positive values make CityLearn's max(x, ZERO_DIVISION_PLACEHOLDER) guards no-ops.
            if min(spec.capacity_kwh, spec.nominal_power_kw) <= ZERO_DIVISION_PLACEHOLDER:
                raise ValueError(f"battery capacity and nominal power must be positive: {spec}")
        curves = {(s.power_efficiency_curve, s.capacity_power_curve) for s in specs}
        if len(curves) != 1:
            raise ValueError("all environments must share the efficiency and capacity-power curves")
        efficiency_curve, power_curve = curves.pop()

        def column(name: str) -> FloatArray:
            return np.array([getattr(s, name) for s in specs], dtype=np.float64)

        return cls(
            capacity_kwh=column("capacity_kwh"),
            nominal_power_kw=column("nominal_power_kw"),
            loss_coefficient=column("loss_coefficient"),
            capacity_loss_coefficient=column("capacity_loss_coefficient"),
            depth_of_discharge=column("depth_of_discharge"),
            initial_soc=column("initial_soc"),
            initial_efficiency=column("efficiency"),
            power_efficiency=PiecewiseLinear.from_knots(efficiency_curve),
            capacity_power=PiecewiseLinear.from_knots(power_curve),
        )


class BatteryState(NamedTuple):
    """What the battery carries from one hour to the next, per environment."""

    soc: FloatArray
    """State of charge as a fraction of the nominal capacity (float32-rounded, like CityLearn)."""
    capacity_kwh: FloatArray
    """Degraded capacity."""
    efficiency: FloatArray
    """Technical efficiency of the last hour (used by the next hour's discharge limit)."""


def initial_state(params: BatteryParams) -> BatteryState:
    """The state at the first (uncontrolled) row of every episode."""
    return BatteryState(
        soc=params.initial_soc.astype(np.float32).astype(np.float64),
        capacity_kwh=params.capacity_kwh.copy(),
        efficiency=params.initial_efficiency.copy(),
    )


def step_battery(
    state: BatteryState, action: FloatArray, params: BatteryParams
) -> tuple[BatteryState, FloatArray]:
    """Charge (action > 0) or discharge (action < 0) every battery for one hour.

    Args:
        state: the state at the end of the previous row.
        action: fraction of the nominal capacity to charge, shape [E], finite.
        params: battery constants.

    Returns:
        The state at the end of this row and the energy balance b [kWh] (float32-rounded values):
        what the battery adds to the building's net consumption (negative when it discharges).
    """
    capacity = params.capacity_kwh
    energy_init = np.maximum(0.0, state.soc * capacity * params.retention)
    request = action * capacity
    max_power = params.nominal_power_kw * params.capacity_power(energy_init / capacity)

    charge_energy = np.minimum(
        np.minimum(max_power, params.nominal_power_kw),
        np.minimum(state.capacity_kwh - energy_init, request),
    )
    soc_above_limit = state.soc - params.soc_floor
    discharge_limit = -np.maximum(soc_above_limit * capacity * np.sqrt(state.efficiency), 0.0)
    discharge_energy = np.maximum(np.maximum(-max_power, discharge_limit), request)
    energy = np.where(request >= 0.0, charge_energy, discharge_energy)

    efficiency = params.power_efficiency(np.abs(energy) / params.nominal_power_kw)
    root_efficiency = np.sqrt(efficiency)
    energy_final = np.where(
        energy >= 0.0,
        np.minimum(energy_init + energy * root_efficiency, capacity),
        np.maximum(0.0, energy_init + energy / root_efficiency),
    )
    soc = (energy_final / capacity).astype(np.float32).astype(np.float64)
    delta = energy_final - energy_init
    balance = np.where(delta >= 0.0, delta / root_efficiency, delta * root_efficiency)
    balance = balance.astype(np.float32).astype(np.float64)

    degradation = (
        params.capacity_loss_kwh
        * np.abs(balance)
        / (2.0 * np.maximum(state.capacity_kwh, ZERO_DIVISION_PLACEHOLDER))
    )
    degraded = np.maximum(state.capacity_kwh - degradation, 0.0)
    return BatteryState(soc=soc, capacity_kwh=degraded, efficiency=efficiency), balance
