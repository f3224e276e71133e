"""Many (building, copy) battery environments stepped at once — the training form of the simulator.

Environment ``e`` runs building ``buildings[e // copies]``; all environments share the split and
the clock, so they start and end together. The physics is `clients.sim.battery.step_battery`,
applied to arrays over all environments; per-building data are precomputed once as
[rows, buildings, ...] arrays and broadcast to the copies with `np.repeat`, so a step costs a few
dozen numpy calls whatever E is.

Step order (CityLearn 2.1.2 `CityLearnEnv.step`): `reset()` returns the observation of the split's
first row, which is uncontrolled (SoC = initial SoC, no battery energy). Each `step(action)`
advances one row and applies the action to that row, so an episode of T rows has T − 1 decisions
(`episode_length`) and the observation after step k describes row k.

Observations are the 28 of `clients.sim.citylearn_data.OBSERVATION_NAMES`, raw (un-normalised),
float32: the row's calendar, weather, carbon, load, PV generation and pricing, plus the SoC and net
electricity consumption at the end of the row.

Domain randomisation: `reset(load_scale=..., pv_scale=...)` multiplies each environment's
non-shiftable load and PV generation by its own factor for that episode, in the observations and in
the physics and costs alike (the no-battery net d − g and its costs are recomputed from the scaled
series). Without factors an episode is the data as recorded, bit for bit.

Worlds (`clients.sim.worlds`): ``import_per_kwh`` / ``export_per_kwh`` replace the data's tariff by
another one ([8760, buildings] over the data year, one column per entry of ``buildings``), in the
observations (``electricity_pricing`` and its 6/12/24 h predictions, which in the 2022 data are the
price that many hours later, wrapping at the year's end) and in the costs: the price cost is then
the bill pₜ·max(net, 0) − rₜ·max(−net, 0) (`clients.sim.costs.hourly_bill`); ``batteries`` gives
each entry its own battery. Without them the environment is the 2022 one, bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from clients.sim.battery import BatteryParams, BatteryState, initial_state, step_battery
from clients.sim.citylearn_data import (
    NUM_BUILDINGS,
    NUM_ROWS,
    OBSERVATION_NAMES,
    OBSERVATION_UNITS,
    STATE_OBSERVATIONS,
    BatterySpec,
    BuildingData,
    load_building,
)
from clients.sim.costs import Costs, export_credit, hourly_costs
from clients.sim.splits import split_rows

FloatArray = NDArray[np.float64]
SOC_INDEX = OBSERVATION_NAMES.index("electrical_storage_soc")
NET_INDEX = OBSERVATION_NAMES.index("net_electricity_consumption")
LOAD_INDEX = OBSERVATION_NAMES.index("non_shiftable_load")
PV_INDEX = OBSERVATION_NAMES.index("solar_generation")
PRICE_OBSERVATIONS = {
    "electricity_pricing": 0,
    "electricity_pricing_predicted_6h": 6,
    "electricity_pricing_predicted_12h": 12,
    "electricity_pricing_predicted_24h": 24,
}
"""The price observations and how many hours ahead each one looks."""

# Per-row inputs that the step needs, stacked so that one np.repeat serves them all.
_NOOP_NET, _PRICE, _CARBON, _NOOP_PRICE, _NOOP_EMISSION = range(5)


@dataclass(frozen=True)
class VecStep:
    """What `VecBatteryEnv.step` returns."""

    obs: NDArray[np.float32]
    """[E, 28] observations of the row just simulated."""
    reward_price: FloatArray
    """[E] C^noop_price(t) − C_price(t), un-normalised [$]."""
    reward_emission: FloatArray
    """[E] C^noop_emission(t) − C_emission(t), un-normalised [kg_CO2]."""
    done: bool
    """True after the last row of the split; all environments end together."""


def _exogenous_observations(
    data: BuildingData, rows: slice, price_per_kwh: FloatArray | None = None
) -> NDArray[np.float32]:
    """[T, 28] data-driven observations of one building (state columns left at 0).

    ``price_per_kwh`` ([8760], the data year): another tariff's prices in the price columns.
    """
    columns = []
    for name in OBSERVATION_NAMES:
        if name in STATE_OBSERVATIONS:
            columns.append(np.zeros(rows.stop - rows.start, np.float32))
        elif price_per_kwh is not None and name in PRICE_OBSERVATIONS:
            ahead = np.roll(price_per_kwh, -PRICE_OBSERVATIONS[name])
            columns.append(ahead[rows].astype(np.float32))
        else:
            columns.append(data.series[name][rows].astype(np.float32))
    return np.stack(columns, axis=1)


def _row_inputs(
    data: BuildingData,
    rows: slice,
    price_per_kwh: FloatArray | None = None,
    export_per_kwh: FloatArray | None = None,
) -> FloatArray:
    """[T, 5] per-row inputs of one building: d − g, price, carbon and the no-battery costs.

    ``price_per_kwh`` / ``export_per_kwh`` ([8760]): another tariff; the no-battery price cost
    is then its bill, exports credited.
    """
    load = data.non_shiftable_load_kwh[rows].astype(np.float64)
    noop_net_kwh = load - data.solar_generation_kwh[rows].astype(np.float64)
    if price_per_kwh is None:
        price = data.electricity_pricing[rows].astype(np.float64)
    else:
        price = np.asarray(price_per_kwh[rows], dtype=np.float64)
    carbon = data.carbon_intensity[rows].astype(np.float64)
    noop_price, noop_emission = hourly_costs(noop_net_kwh, price, carbon)
    if export_per_kwh is not None:
        noop_price = noop_price - export_credit(noop_net_kwh, export_per_kwh[rows])
    return np.stack([noop_net_kwh, price, carbon, noop_price, noop_emission], axis=1)


def _observation_bounds(
    data: BuildingData, power_kw: float, price_per_kwh: FloatArray | None = None
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Low and high of every observation over the whole data year of one building.

    SoC lies in [0, 1]; the battery moves the net consumption by at most its nominal power
    (|b| ≤ |e| ≤ P, see `clients.sim.battery`), so net lies within min/max(d − g) ∓ P.
    """
    year = _exogenous_observations(data, slice(0, NUM_ROWS), price_per_kwh)
    low, high = year.min(axis=0), year.max(axis=0)
    no_battery_kwh = data.non_shiftable_load_kwh.astype(np.float64) - data.solar_generation_kwh
    low[SOC_INDEX], high[SOC_INDEX] = 0.0, 1.0
    low[NET_INDEX] = np.float32(no_battery_kwh.min() - power_kw)
    high[NET_INDEX] = np.float32(no_battery_kwh.max() + power_kw)
    return low, high


class VecBatteryEnv:
    """E = len(buildings) · copies battery environments over one split, stepped together.

    Args:
        buildings: building numbers (1..17); repeats are allowed.
        split: "train", "test" or "full" (`clients.sim.splits.SPLITS`).
        copies: identical environments per building.
        import_per_kwh: [8760, len(buildings)] import prices over the data year, one column per
            entry of `buildings`, instead of the data's tariff (module docstring); None: the
            data's.
        export_per_kwh: [8760, len(buildings)] feed-in rates (needs `import_per_kwh`); None:
            exports earn nothing.
        batteries: one battery per entry of `buildings`; None: the data's.

    Raises:
        ValueError: for an empty building list, an unknown building or split, copies < 1, or a
            tariff or battery list of the wrong shape or with a non-finite price.
    """

    observation_names: tuple[str, ...] = OBSERVATION_NAMES
    observation_units: tuple[str, ...] = OBSERVATION_UNITS
    obs_dim: int = len(OBSERVATION_NAMES)

    def __init__(
        self,
        buildings: Sequence[int],
        split: str,
        copies: int = 1,
        *,
        import_per_kwh: ArrayLike | None = None,
        export_per_kwh: ArrayLike | None = None,
        batteries: Sequence[BatterySpec] | None = None,
    ) -> None:
        if len(buildings) == 0:
            raise ValueError("need at least one building")
        if isinstance(copies, bool) or not isinstance(copies, int) or copies < 1:
            raise ValueError(f"copies must be a positive integer, got {copies!r}")
        rows = split_rows(split)
        for building in buildings:
            if not isinstance(building, int | np.integer) or not 1 <= building <= NUM_BUILDINGS:
                raise ValueError(f"unknown building {building!r}; buildings are 1..{NUM_BUILDINGS}")
        data = [load_building(int(b)) for b in buildings]
        prices = _tariff_columns(import_per_kwh, len(buildings), "import_per_kwh")
        exports = _tariff_columns(export_per_kwh, len(buildings), "export_per_kwh")
        if exports is not None and prices is None:
            raise ValueError("export_per_kwh needs import_per_kwh")
        specs = [d.battery for d in data] if batteries is None else list(batteries)
        if len(specs) != len(buildings):
            raise ValueError(f"need one battery per building, got {len(specs)}")
        price_of = [None if prices is None else prices[:, i] for i in range(len(data))]
        export_of = [None if exports is None else exports[:, i] for i in range(len(data))]
        self.buildings: tuple[int, ...] = tuple(int(b) for b in buildings)
        self.split = split
        self.copies = copies
        self.num_envs = len(buildings) * copies
        self.episode_length = rows.stop - rows.start - 1
        """Decisions per episode: rows of the split minus the uncontrolled first one."""
        self.data_rows = np.arange(rows.start, rows.stop)
        """Data-year row of each episode row (row 0 of the episode is `data_rows[0]`)."""
        bounds = [
            _observation_bounds(d, s.nominal_power_kw, p)
            for d, s, p in zip(data, specs, price_of, strict=True)
        ]
        self.observation_low = np.min([low for low, _ in bounds], axis=0)
        """[28] float32 lower bound of each observation over the data year of these buildings."""
        self.observation_high = np.max([high for _, high in bounds], axis=0)
        """[28] float32 upper bound of each observation."""
        self._exogenous = np.stack(
            [_exogenous_observations(d, rows, p) for d, p in zip(data, price_of, strict=True)],
            axis=1,
        )
        # [T, 5, B]: a row's inputs repeat into contiguous [5, E] lines, fast to compute with.
        self._inputs = np.stack(
            [_row_inputs(d, rows, p, x) for d, p, x in zip(data, price_of, export_of, strict=True)],
            axis=2,
        )
        # [T, B] feed-in rates, None: exports earn nothing (the 2022 tariff).
        self._export = None if exports is None else np.ascontiguousarray(exports[rows])
        # [T, 2, B] load and PV [kWh], to rebuild d − g and its costs under domain randomisation.
        self._load_pv_kwh = np.stack(
            [
                np.stack([d.non_shiftable_load_kwh[rows], d.solar_generation_kwh[rows]], axis=1)
                for d in data
            ],
            axis=2,
        ).astype(np.float64)
        self._scales: FloatArray | None = None  # [2, E] load and PV factors of this episode
        self.batteries: tuple[BatterySpec, ...] = tuple(s for s in specs for _ in range(copies))
        """[E] each environment's battery."""
        self._params = BatteryParams.from_specs(self.batteries)
        self._t = -1  # episode row of the current observation; -1 before the first reset
        self._state = initial_state(self._params)
        self._net_kwh = np.zeros(self.num_envs)
        self._totals = np.zeros((4, self.num_envs))  # price, emission, noop price, noop emission

    @property
    def t(self) -> int:
        """Episode row of the latest observation (0 after `reset`, `episode_length` at the end)."""
        return self._t

    @property
    def soc(self) -> FloatArray:
        """[E] SoC at the end of the current row."""
        return self._state.soc.copy()

    @property
    def domain_scales(self) -> FloatArray | None:
        """[2, E] load and PV factors of the current episode; None: the data as recorded."""
        return None if self._scales is None else self._scales.copy()

    @property
    def capacity_kwh(self) -> FloatArray:
        """[E] degraded battery capacity."""
        return self._state.capacity_kwh.copy()

    @property
    def net_kwh(self) -> FloatArray:
        """[E] net electricity consumption of the current row."""
        return self._net_kwh.copy()

    def _row(self, t: int) -> FloatArray:
        """[5, E] per-row inputs of episode row t, one column per environment."""
        row = np.repeat(self._inputs[t], self.copies, axis=1)
        if self._scales is not None:
            load_kwh, pv_kwh = np.repeat(self._load_pv_kwh[t], self.copies, axis=1) * self._scales
            row[_NOOP_NET] = load_kwh - pv_kwh
            row[_NOOP_PRICE], row[_NOOP_EMISSION] = hourly_costs(
                row[_NOOP_NET], row[_PRICE], row[_CARBON]
            )
            if self._export is not None:
                row[_NOOP_PRICE] -= export_credit(row[_NOOP_NET], self._export_row(t))
        return row

    def _export_row(self, t: int) -> FloatArray:
        assert self._export is not None
        result: FloatArray = np.repeat(self._export[t], self.copies)
        return result

    @property
    def import_per_kwh(self) -> FloatArray:
        """[T, E] the import price of every episode row (the world's tariff, or the data's)."""
        result: FloatArray = np.repeat(self._inputs[:, _PRICE, :], self.copies, axis=1)
        return result

    @property
    def export_per_kwh(self) -> FloatArray:
        """[T, E] the feed-in rate of every episode row (0 without an export credit)."""
        if self._export is None:
            return np.zeros((self.episode_length + 1, self.num_envs))
        result: FloatArray = np.repeat(self._export, self.copies, axis=1)
        return result

    def _observe(self) -> NDArray[np.float32]:
        obs = np.repeat(self._exogenous[self._t], self.copies, axis=0)
        if self._scales is not None:
            obs[:, LOAD_INDEX] *= self._scales[0].astype(np.float32)
            obs[:, PV_INDEX] *= self._scales[1].astype(np.float32)
        obs[:, SOC_INDEX] = self._state.soc
        obs[:, NET_INDEX] = self._net_kwh
        return obs

    def reset(
        self, load_scale: ArrayLike | None = None, pv_scale: ArrayLike | None = None
    ) -> NDArray[np.float32]:
        """Start a new episode at the split's first row; returns the [E, 28] observation.

        Args:
            load_scale: [E] factors (≥ 0) on each environment's non-shiftable load for this
                episode; None: 1.
            pv_scale: [E] factors (≥ 0) on each environment's PV generation; None: 1.

        Raises:
            ValueError: a factor array of the wrong shape, or a factor that is negative or not
                finite.
        """
        if load_scale is None and pv_scale is None:
            self._scales = None
        else:
            self._scales = np.stack(
                [self._factors(load_scale, "load_scale"), self._factors(pv_scale, "pv_scale")]
            )
        self._t = 0
        self._state = initial_state(self._params)
        row = self._row(0)
        # The first row is uncontrolled: no battery energy, so it costs the same as with no battery.
        self._net_kwh = row[_NOOP_NET].copy()
        self._totals = row[[_NOOP_PRICE, _NOOP_EMISSION, _NOOP_PRICE, _NOOP_EMISSION]]
        return self._observe()

    def _factors(self, values: ArrayLike | None, name: str) -> FloatArray:
        if values is None:
            return np.ones(self.num_envs)
        factors = np.asarray(values, dtype=np.float64)
        if factors.shape != (self.num_envs,):
            raise ValueError(f"{name} must have shape ({self.num_envs},), got {factors.shape}")
        if not np.all(np.isfinite(factors)) or np.any(factors < 0):
            raise ValueError(f"{name} factors must be finite and >= 0")
        return factors

    def step(self, action: ArrayLike) -> VecStep:
        """Apply `action` ([E] or [E, 1] fractions of capacity) to the next row.

        Raises:
            RuntimeError: before `reset` or after the episode has ended.
            ValueError: for a wrong shape or a non-finite action.
        """
        if self._t < 0 or self._t >= self.episode_length:
            raise RuntimeError("the episode is over or not started; call reset() first")
        action_array = np.asarray(action, dtype=np.float64)
        if action_array.shape not in ((self.num_envs,), (self.num_envs, 1)):
            raise ValueError(
                f"action must have shape ({self.num_envs},) or ({self.num_envs}, 1), "
                f"got {action_array.shape}"
            )
        action_array = action_array.reshape(self.num_envs)
        if not np.all(np.isfinite(action_array)):
            raise ValueError("action contains NaN or infinite values")

        self._t += 1
        row = self._row(self._t)
        self._state, balance_kwh = step_battery(self._state, action_array, self._params)
        self._net_kwh = row[_NOOP_NET] + balance_kwh
        price_cost, emission_cost = hourly_costs(self._net_kwh, row[_PRICE], row[_CARBON])
        if self._export is not None:
            price_cost = price_cost - export_credit(self._net_kwh, self._export_row(self._t))
        self._totals[0] += price_cost
        self._totals[1] += emission_cost
        self._totals[2:] += row[_NOOP_PRICE : _NOOP_EMISSION + 1]
        return VecStep(
            obs=self._observe(),
            reward_price=row[_NOOP_PRICE] - price_cost,
            reward_emission=row[_NOOP_EMISSION] - emission_cost,
            done=self._t == self.episode_length,
        )

    def costs(self) -> Costs:
        """Per-environment costs of the episode so far (rows 0..t)."""
        price, emission, noop_price, noop_emission = self._totals.copy()
        return Costs(price, emission, noop_price, noop_emission)

    @property
    def battery_state(self) -> BatteryState:
        """The full battery state (copies of the arrays)."""
        return BatteryState(*(a.copy() for a in self._state))


def _tariff_columns(values: ArrayLike | None, entries: int, name: str) -> FloatArray | None:
    """[8760, entries] prices, checked; None stays None."""
    if values is None:
        return None
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (NUM_ROWS, entries):
        raise ValueError(f"{name} must have shape ({NUM_ROWS}, {entries}), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array
