r"""A planner that reads the prices a home sends and plans for the battery it has (issue #29.3).

`clients.sim.sdp.SdpPolicy` plans with one world's clock-hour weights and a battery fixed when it
was fitted. This planner keeps its model of the home — the chain of the next hour's deficit
y = load − PV (kWh), ``next_deficit_kwh[24, bins, M]`` equally weighted quantiles per (clock hour,
observed bin), and `clients.sim.sdp.BatteryModel` — but solves, per decision, a finite-horizon
problem over the prices of the next H hours:

* **cost of hour k** (k = 0 the hour acted on): pₖ·max(y + b, 0) − qₖ·max(−(y + b), 0), with pₖ
  the import price, qₖ the export credit (0: none) and b the battery's grid-side balance. Its
  expectation over the chain's quantiles is (pₖ − qₖ)·G(b) + qₖ·(E[y] + b), where
  G_{h,bin}(b) = E[max(y + b, 0)] depends on neither price: `PlannerTables` tabulates it once
  per battery, and an hour of the plan is a few array operations;
* **transitions on the grid**: the stored energy s lives on ``stored_points`` points 0 … C; an
  hour moves it from point i to any point j the battery reaches in an hour (its power limits,
  room, reserve and efficiency curve, from `BatteryModel.step`), with the balance b_ij that
  takes; V_k(s_i, bin) = min_j E[cost_k(b_ij)] + Σ_bin' P_h(bin → bin')·V_{k+1}(s_j, bin'), the
  next bin that of the quantile y drawn;
* **terminal value** of energy left after H hours: −τ·s with τ = √η₀ · max(the
  ``terminal_quantile`` of the import and of the export prices given, 0) — what a stored kWh
  saves at a cheap hour after the horizon, net of the discharge loss; τ ≥ 0 because holding
  energy costs nothing;
* **the prices** ``import_price`` / ``export_price`` ``[E, L]``, L ≥ H, from the hour acted on:
  what a home knows (day-ahead tariffs publish 12–36 h) padded by its caller (a declared tariff,
  or the last known day repeated); hours beyond H count only in τ;
* **the decision** at the home's own stored energy (off the grid) weighs what
  `SdpPolicy.__call__` weighs: ``ACTION_GRID_POINTS`` requests over the battery's limits and −y for
  each quantile y of the next deficit (the kinks of the expected cost), each through
  `BatteryModel.step`, the value of the next hour read by linear interpolation; of the requests
  as good as the best, the smallest; returned as `BatteryModel.deliverable` / C.

In the CityLearn 2022 world, import prices equal to ``SdpPolicy.hour_weight`` repeated and no
export credit ask it the question the stationary DP answers, over H hours instead of for ever.

Pure numpy, no I/O. Each home of a batch is planned by the same code alone, so a batch answers
exactly what each row answers alone; `PricePlanner` holds only tables derived from the chain and
the battery, nothing of any home.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from clients.sim.sdp import (
    ACTION_GRID_POINTS,
    TIE_TOLERANCE,
    BatteryModel,
    SdpPolicy,
    _interp_on_grid,
)

FloatArray = NDArray[np.float64]

HORIZON_HOURS = 48
"""Hours planned ahead by default. Chosen with ``benchmarks/planner.py choose`` on fold 1's
sources (buildings 1–5) over the train split only, in three worlds (the 2022 clock-hour weights;
a synthetic day-ahead tariff known as a day-ahead home knows it, without and with an export
credit): every (H, q) in {24, 36, 48} × {0, 0.25, 0.5} lay within 0.02 points of the others in
each world; H = 48 was the lowest of the day-ahead world (65.52 % against 65.53 %) and tied for
the lowest mean over the three, and covers the 36 h a day-ahead tariff may publish."""
STORED_POINTS = 33
"""Points of the stored-energy grid by default (the stationary DP's). Same choice: 17 points cost
0.05–0.08 points more in every world, 49 gained at most 0.01 for about twice the time."""
TERMINAL_QUANTILE = 0.25
"""By default a kWh left after the horizon is worth the lower quartile of the prices given (×√η₀).
At H = 48 the quantile 0, 0.25 or 0.5 made no difference to two decimals in any of the three
worlds; the lower quartile is the price a battery can expect to refill at."""
REQUEST_SAMPLES = 257
"""Requests sampled per grid point to find, by interpolation, the balance that reaches another."""


@dataclass(frozen=True)
class DeficitChain:
    """The home's model: the next hour's deficit (load − PV, kWh) given the clock hour it covers
    and the bin of the deficit observed now (`clients.sim.sdp`'s chain)."""

    next_deficit_kwh: FloatArray
    """[24, bins, M]: equally weighted quantiles of the next deficit, ascending along M."""
    deficit_edges_kwh: FloatArray
    """[bins − 1]: the bins' edges; bin i holds edges[i − 1] ≤ D < edges[i]."""

    @classmethod
    def from_policy(cls, policy: SdpPolicy) -> DeficitChain:
        return cls(policy.next_deficit_kwh, policy.deficit_edges_kwh)

    def bin(self, deficit_kwh: NDArray[np.float64]) -> NDArray[np.int64]:
        """The bin of each deficit (any shape)."""
        result: NDArray[np.int64] = np.digitize(deficit_kwh, self.deficit_edges_kwh)
        return result


def _check_chain(chain: DeficitChain) -> None:
    table, edges = chain.next_deficit_kwh, chain.deficit_edges_kwh
    if table.ndim != 3 or table.shape[0] != 24 or table.shape[2] < 1:
        raise ValueError(f"next_deficit_kwh must be [24, bins, M], got {table.shape}")
    if edges.shape != (table.shape[1] - 1,) or np.any(np.diff(edges) <= 0.0):
        raise ValueError("deficit_edges_kwh must be bins − 1 strictly increasing edges")
    if not (np.isfinite(table).all() and np.isfinite(edges).all()):
        raise ValueError("the chain's quantiles and edges must be finite")
    if np.any(np.diff(table, axis=2) < 0.0):
        raise ValueError("the chain's quantiles must ascend along their last axis")


def _check_battery(battery: BatteryModel) -> None:
    discharge_kw = (
        battery.power_kw if battery.discharge_power_kw is None else battery.discharge_power_kw
    )
    numbers = {
        "capacity_kwh": battery.capacity_kwh,
        "power_kw": battery.power_kw,
        "discharge_power_kw": discharge_kw,
        "efficiency": battery.efficiency,
    }
    for name, value in numbers.items():
        if not (np.isfinite(value) and value > 0.0):
            raise ValueError(f"the battery's {name} must be finite and > 0, got {value}")
    if battery.efficiency > 1.0:
        raise ValueError(f"the battery's efficiency must be at most 1, got {battery.efficiency}")
    if not (np.isfinite(battery.reserve_kwh) and 0.0 <= battery.reserve_kwh < battery.capacity_kwh):
        raise ValueError(
            f"the battery's reserve_kwh must lie in [0, capacity), got {battery.reserve_kwh}"
        )
    for name in ("efficiency_knots", "power_knots"):
        knots = getattr(battery, name)
        if knots.ndim != 2 or knots.shape[1] != 2 or not np.isfinite(knots).all():
            raise ValueError(f"the battery's {name} must be finite [K, 2] knots")
    if np.any(battery.efficiency_knots[:, 1] <= 0.0) or np.any(
        battery.efficiency_knots[:, 1] > 1.0
    ):
        raise ValueError("the battery's efficiency curve must lie in (0, 1]")


def flat_battery(
    capacity_kwh: float,
    charge_kw: float,
    discharge_kw: float | None = None,
    efficiency: float = 0.9,
    reserve_soc: float = 0.0,
) -> BatteryModel:
    """A home's battery as its profile gives it: round-trip ``efficiency`` at every power (√η
    each way), full power at every SoC, a discharge floor at ``reserve_soc`` (a fraction)."""
    return BatteryModel(
        capacity_kwh,
        charge_kw,
        efficiency,
        np.array([[0.0, efficiency], [1.0, efficiency]]),
        np.array([[0.0, 1.0], [1.0, 1.0]]),
        discharge_power_kw=discharge_kw,
        reserve_kwh=reserve_soc * capacity_kwh,
    )


@dataclass(frozen=True)
class PlannerTables:
    """What a plan needs that no price changes, for one chain and one battery."""

    stored_kwh: FloatArray
    """[S]: the stored-energy grid, 0 … C."""
    balance_kwh: FloatArray
    """[S, S, 1], indexed [j, i]: the grid-side balance b of the hour that moves point i to
    point j (finite even where j is out of reach: that of the nearest point within reach)."""
    unreachable: FloatArray
    """[S, S, 1], indexed [j, i]: +inf where the battery cannot move i to j in an hour, else 0."""
    expected_import_kwh: FloatArray
    """[24, S, S, bins], indexed [h, j, i, bin]: G_{h,bin}(b_ij) = E[max(y + b_ij, 0)]."""
    mean_deficit_kwh: FloatArray
    """[24, bins]: E[y]."""
    transition: FloatArray
    """[24, bins, bins]: the share of the next deficit's quantiles in each bin."""


def build_tables(chain: DeficitChain, battery: BatteryModel, stored_points: int) -> PlannerTables:
    """Tabulate the grid transitions and the expected import of every (hour, bin) (tens of ms).

    The layouts put the target point j first, so the minimum over j is a minimum of whole
    arrays, several times faster in numpy than one along a short last axis."""
    capacity = battery.capacity_kwh
    stored = np.linspace(0.0, capacity, stored_points)
    big = 2.0 * max(battery.power_kw, battery.discharge_power_kw or battery.power_kw)
    low = battery.deliverable(stored, np.full(stored_points, -big))  # [S] the largest discharge
    high = battery.deliverable(stored, np.full(stored_points, big))
    fractions = np.linspace(0.0, 1.0, REQUEST_SAMPLES)
    requests = low[:, None] + (high - low)[:, None] * fractions  # [S, R], ascending
    requests[np.arange(stored_points), np.argmin(np.abs(requests), axis=1)] = 0.0  # staying put
    after, balance = battery.step(np.broadcast_to(stored[:, None], requests.shape), requests)
    balance_kwh = np.empty((stored_points, stored_points))  # [i, j] while it is built
    unreachable = np.zeros((stored_points, stored_points))
    for i in range(stored_points):
        # After rises with the request; where a large discharge empties the battery it stays at
        # 0: the last of equal values is the smallest request that gets there.
        last = np.r_[after[i, 1:] > after[i, :-1], True]
        reached, paid = after[i, last], balance[i, last]
        within = (stored >= reached[0]) & (stored <= reached[-1])
        within[i] = True
        reachable = np.flatnonzero(within)
        nearest = np.clip(np.arange(stored_points), reachable[0], reachable[-1])
        balance_kwh[i] = np.interp(stored[nearest], reached, paid)
        balance_kwh[i, i] = 0.0
        unreachable[i, ~within] = np.inf
    balance_kwh, unreachable = balance_kwh.T[:, :, None], unreachable.T[:, :, None]
    quantiles = chain.next_deficit_kwh  # [24, bins, M]
    bins = quantiles.shape[1]
    expected = np.zeros((24, stored_points, stored_points, bins))
    for m in range(quantiles.shape[2]):
        expected += np.maximum(quantiles[:, None, None, :, m] + balance_kwh, 0.0)
    expected /= quantiles.shape[2]
    following = chain.bin(quantiles)  # [24, bins, M]
    transition = np.stack(
        [(following == b).mean(axis=2) for b in range(bins)], axis=2
    )  # [24, bins, bins]
    return PlannerTables(
        stored,
        np.ascontiguousarray(balance_kwh),
        np.ascontiguousarray(unreachable),
        expected,
        quantiles.mean(axis=2),
        transition,
    )


def _as_rows(name: str, value: ArrayLike, homes: int) -> FloatArray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim == 0:
        array = np.full(homes, float(array))
    if array.shape != (homes,):
        raise ValueError(f"{name} must have one value per home ({homes}), got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite")
    return array


class PricePlanner:
    """``planner.act(hour, deficit_kwh, stored_kwh, import_price, export_price) -> action [E]``
    for homes with one battery and one chain (module docstring).

    Args:
        chain: the next-deficit model.
        battery: the homes' battery.
        horizon_hours: hours planned (H ≥ 1); the prices given must cover them.
        stored_points: points of the stored-energy grid (≥ 2).
        terminal_quantile: the price quantile (in [0, 1]) a kWh left after H hours is worth.

    Raises:
        ValueError: naming the chain's, battery's or knob's problem.
    """

    def __init__(
        self,
        chain: DeficitChain,
        battery: BatteryModel,
        horizon_hours: int = HORIZON_HOURS,
        stored_points: int = STORED_POINTS,
        terminal_quantile: float = TERMINAL_QUANTILE,
    ) -> None:
        _check_chain(chain)
        _check_battery(battery)
        if isinstance(horizon_hours, bool) or not isinstance(horizon_hours, int | np.integer):
            raise ValueError(f"horizon_hours must be an integer, got {horizon_hours!r}")
        if horizon_hours < 1:
            raise ValueError(f"horizon_hours must be at least 1, got {horizon_hours}")
        if isinstance(stored_points, bool) or not isinstance(stored_points, int | np.integer):
            raise ValueError(f"stored_points must be an integer, got {stored_points!r}")
        if stored_points < 2:
            raise ValueError(f"stored_points must be at least 2, got {stored_points}")
        if not 0.0 <= terminal_quantile <= 1.0:
            raise ValueError(f"terminal_quantile must lie in [0, 1], got {terminal_quantile}")
        self.chain = chain
        self.battery = battery
        self.horizon_hours = int(horizon_hours)
        self.terminal_quantile = float(terminal_quantile)
        self.tables = build_tables(chain, battery, int(stored_points))

    @property
    def request_grid_kwh(self) -> FloatArray:
        discharge_kw = self.battery.discharge_power_kw or self.battery.power_kw
        return np.linspace(-discharge_kw, self.battery.power_kw, ACTION_GRID_POINTS)

    def _prices(self, name: str, value: ArrayLike, homes: int) -> FloatArray:
        array = np.asarray(value, dtype=np.float64)
        if array.ndim == 1 and homes == 1:
            array = array[None, :]
        if array.ndim != 2 or array.shape[0] != homes:
            raise ValueError(f"{name} must be [homes ({homes}), hours], got shape {array.shape}")
        if array.shape[1] < self.horizon_hours:
            raise ValueError(
                f"{name} covers {array.shape[1]} hours, fewer than the horizon of "
                f"{self.horizon_hours}: pad it with the declared tariff or the last day repeated"
            )
        if not np.isfinite(array).all():
            raise ValueError(f"{name} must be finite (a NaN or an infinite price)")
        return array

    def act(
        self,
        hour: ArrayLike,
        deficit_kwh: ArrayLike,
        stored_kwh: ArrayLike,
        import_price: ArrayLike,
        export_price: ArrayLike,
    ) -> FloatArray:
        """The action of each home, a fraction of C, within what the battery delivers.

        Args:
            hour: [E] the clock hour (0–23) of the hour acted on.
            deficit_kwh: [E] the deficit (load − PV) observed in the hour just past.
            stored_kwh: [E] the energy stored now, in [0, C].
            import_price: [E, L ≥ H] the import price per kWh of the hour acted on and after.
            export_price: [E, L ≥ H] the export credit per kWh likewise (0: none).

        Raises:
            ValueError: naming the input that is missing, of the wrong shape or not finite.
        """
        deficit = np.asarray(deficit_kwh, dtype=np.float64)
        homes = 1 if deficit.ndim == 0 else len(deficit)
        deficit = _as_rows("deficit_kwh", deficit, homes)
        clock = _as_rows("hour", hour, homes)
        if np.any(clock != np.round(clock)) or np.any((clock < 0) | (clock > 23)):
            raise ValueError("hour must be a whole clock hour in 0..23")
        stored = _as_rows("stored_kwh", stored_kwh, homes)
        if np.any((stored < 0.0) | (stored > self.battery.capacity_kwh)):
            raise ValueError(f"stored_kwh must lie in [0, {self.battery.capacity_kwh}]")
        imports = self._prices("import_price", import_price, homes)
        exports = self._prices("export_price", export_price, homes)
        if imports.shape != exports.shape:
            raise ValueError(
                f"import_price {imports.shape} and export_price {exports.shape} must match"
            )
        bins = self.chain.bin(deficit)
        # Homes on one tariff at one hour share their plan's values: solve each once per call.
        plans: dict[tuple[int, bytes, bytes], FloatArray] = {}
        actions = np.empty(homes)
        for e in range(homes):
            key = (int(clock[e]), imports[e].tobytes(), exports[e].tobytes())
            if key not in plans:
                plans[key] = self.values(key[0], imports[e], exports[e])
            actions[e] = self._act_one(
                key[0], int(bins[e]), float(stored[e]), plans[key], imports[e], exports[e]
            )
        return actions

    def terminal_value_per_kwh(self, imports: FloatArray, exports: FloatArray) -> float:
        """τ: what a kWh left after the horizon saves (module docstring), from all prices given."""
        level = self.terminal_quantile
        worth = max(float(np.quantile(imports, level)), float(np.quantile(exports, level)))
        return float(np.sqrt(self.battery.efficiency)) * max(worth, 0.0)

    def values(self, hour: int, imports: FloatArray, exports: FloatArray) -> FloatArray:
        """[S, bins]: the expected cost to go from hour 1 of the plan, V₁(s, bin), for a plan
        starting at clock ``hour`` (backward induction from the terminal value)."""
        tables = self.tables
        bins = tables.transition.shape[1]
        terminal = -self.terminal_value_per_kwh(imports, exports) * tables.stored_kwh
        value = np.broadcast_to(terminal[:, None], (len(tables.stored_kwh), bins))
        for k in range(self.horizon_hours - 1, 0, -1):
            h = (hour + k) % 24
            future = value @ tables.transition[h].T  # [S_j, bins]: E over the next bin
            cost = (imports[k] - exports[k]) * tables.expected_import_kwh[h]  # [S_j, S_i, bins]
            cost += exports[k] * tables.balance_kwh + tables.unreachable
            cost += future[:, None, :]
            value = cost.min(axis=0) + exports[k] * tables.mean_deficit_kwh[h]
        return value

    def _act_one(
        self,
        hour: int,
        deficit_bin: int,
        stored: float,
        values: FloatArray,
        imports: FloatArray,
        exports: FloatArray,
    ) -> float:
        """One home's decision, given its plan's `values` (module docstring, "the decision")."""
        tables, battery, chain = self.tables, self.battery, self.chain
        following = chain.next_deficit_kwh[hour, deficit_bin]  # [M]
        next_value = values @ tables.transition[hour, deficit_bin]  # [S]
        discharge_kw = battery.discharge_power_kw or battery.power_kw
        requests = np.concatenate(
            [self.request_grid_kwh, np.clip(-following, -discharge_kw, battery.power_kw)]
        )
        after, balance = battery.step(np.full(len(requests), stored), requests)
        imported = np.maximum(following[:, None] + balance, 0.0).mean(axis=0)
        spread = imports[0] - exports[0]
        future = _interp_on_grid(next_value[None, :], after[None, :], tables.stored_kwh[1])[0]
        costs = spread * imported + exports[0] * balance + future
        best = costs.min()
        tied = costs <= best + TIE_TOLERANCE * (1.0 + abs(best))
        chosen = requests[np.argmin(np.where(tied, np.abs(requests), np.inf))]
        delivered = battery.deliverable(np.array([stored]), np.array([chosen]))[0]
        return float(delivered / battery.capacity_kwh)
