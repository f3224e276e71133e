r"""The serve-time half of planning: the battery model and the price planner (issue #29.3).

Part of the bundle contract: a bundle's ``price_planner.npz`` holds a `DeficitChain` and the
planner's knobs (docs/design.md §2), and the service (`service.planning_runtime`) plans with it and
the prices and battery each request carries; the simulator (`clients.sim.sdp`,
`clients.sim.price_planner`) imports the same code, so a served plan is the simulated one. It
imports numpy and the standard library only (a layering contract).

**The price planner.**

`clients.sim.sdp.SdpPolicy` plans with one world's clock-hour weights and a battery fixed when it
was fitted. This planner keeps its model of the home — the chain of the next hour's deficit
y = load − PV (kWh), ``next_deficit_kwh[24, bins, M]`` equally weighted quantiles per (clock hour,
observed bin), and `BatteryModel` — but solves, per decision, a finite-horizon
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
* **carbon**, optional: a home that prices carbon at λ per kg and knows the grid's intensity cₖ
  plans with pₖ + λ·cₖ as its import price (`carbon_priced`; exports do not offset carbon), τ
  included; without an intensity the prices are used as given, bit for bit;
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

import io
import math
import threading
from collections import Counter, OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class BatterySpecLike(Protocol):
    """What `BatteryModel.from_spec` reads of a battery's specification
    (`clients.sim.citylearn_data.BatterySpec`)."""

    @property
    def capacity_kwh(self) -> float: ...
    @property
    def nominal_power_kw(self) -> float: ...
    @property
    def efficiency(self) -> float: ...
    @property
    def power_efficiency_curve(self) -> Sequence[tuple[float, float]]: ...
    @property
    def capacity_power_curve(self) -> Sequence[tuple[float, float]]: ...


class ChainLike(Protocol):
    """What `DeficitChain.from_policy` reads of a fitted policy (`clients.sim.sdp.SdpPolicy`)."""

    @property
    def next_deficit_kwh(self) -> FloatArray: ...
    @property
    def deficit_edges_kwh(self) -> FloatArray: ...


@dataclass(frozen=True)
class PiecewiseLinear:
    """A curve through knots ``(xs[i], ys[i])``, evaluated with CityLearn's segment choice.

    Within ``x <= xs[-1]`` CityLearn's rule is ordinary linear interpolation (extrapolating the
    first segment below ``xs[0]``), computed here as a sum of hinges, ~3x faster than a search for
    few knots. Values beyond the last knot take CityLearn's first-segment extrapolation.
    """

    xs: FloatArray
    ys: FloatArray

    @classmethod
    def from_knots(cls, knots: Sequence[tuple[float, float]]) -> PiecewiseLinear:
        """Build from ``[(x0, y0), (x1, y1), ...]``: at least two knots, strictly increasing x."""
        array = np.asarray(knots, dtype=np.float64)
        if array.ndim != 2 or array.shape[1] != 2 or array.shape[0] < 2:
            raise ValueError(f"a curve needs at least two (x, y) knots, got {knots!r}")
        if np.any(np.diff(array[:, 0]) <= 0.0):
            raise ValueError(f"curve knots must have strictly increasing x, got {knots!r}")
        return cls(xs=array[:, 0].copy(), ys=array[:, 1].copy())

    @cached_property
    def slopes(self) -> FloatArray:
        """Slope of each segment (computed once: a curve's knots do not change)."""
        result: FloatArray = np.diff(self.ys) / np.diff(self.xs)
        return result

    @cached_property
    def _hinges(self) -> list[tuple[np.float64, np.float64]]:
        """(knot, change of slope) at each inner knot, numpy scalars as the arrays give them."""
        return list(zip(self.xs[1:-1], np.diff(self.slopes), strict=True))

    def __call__(self, x: FloatArray) -> FloatArray:
        """Evaluate at `x` (any shape)."""
        slopes = self.slopes
        if x.size and x.max() > self.xs[-1]:
            return self._first_segment_beyond(x, slopes)
        if slopes[0] == 0.0:  # both 2022 curves start flat; x is finite, so 0·(x − x0) is 0
            y: FloatArray = np.full_like(x, self.ys[0])
        else:
            y = self.ys[0] + slopes[0] * (x - self.xs[0])
        for knot, bend in self._hinges:
            y += bend * np.maximum(x - knot, 0.0)
        return y

    def _first_segment_beyond(self, x: FloatArray, slopes: FloatArray) -> FloatArray:
        # CityLearn: idx = max(0, argmax(x <= xs) - 1); argmax is 0 when no knot is >= x.
        first_at_or_above = np.searchsorted(self.xs, x, side="left")
        idx = np.where(first_at_or_above >= self.xs.size, 0, np.maximum(first_at_or_above - 1, 0))
        result: FloatArray = self.ys[idx] + (x - self.xs[idx]) * slopes[idx]
        return result


ACTION_GRID_POINTS = 51
"""Grid-side requests considered, −P … P (0.2 kWh apart for 5 kW)."""
TIE_TOLERANCE = 1e-9
"""Relative cost difference below which two requests count as equally good."""


@dataclass(frozen=True)
class BatteryModel:
    """The DP's battery: `clients.sim.battery.step_battery`'s hour from a fresh battery.

    Left out: capacity degradation, float32 rounding, and the discharge limit's dependence on the
    previous hour's efficiency (the initial efficiency stands in for it).
    """

    capacity_kwh: float
    power_kw: float
    efficiency: float
    """The initial efficiency η₀, in the discharge limit s·√η₀."""
    efficiency_knots: FloatArray
    """[K, 2]: the power-efficiency curve, efficiency against |e| / P."""
    power_knots: FloatArray
    """[K, 2]: the capacity-power curve, the power limit / P against s / C."""
    discharge_power_kw: float | None = None
    """The discharge limit before the capacity-power curve (a home's inverter may discharge
    slower or faster than it charges); None: ``power_kw`` both ways, as in CityLearn."""
    reserve_kwh: float = 0.0
    """Energy a discharge leaves in the battery (a home's reserve SoC × C); 0: none."""

    @classmethod
    def from_spec(cls, spec: BatterySpecLike) -> BatteryModel:
        return cls(
            spec.capacity_kwh,
            spec.nominal_power_kw,
            spec.efficiency,
            np.array(spec.power_efficiency_curve, dtype=np.float64),
            np.array(spec.capacity_power_curve, dtype=np.float64),
        )

    @cached_property
    def power_curve(self) -> PiecewiseLinear:
        """The capacity-power curve (``power_knots``)."""
        return PiecewiseLinear(self.power_knots[:, 0], self.power_knots[:, 1])

    @cached_property
    def efficiency_curve(self) -> PiecewiseLinear:
        """The power-efficiency curve (``efficiency_knots``)."""
        return PiecewiseLinear(self.efficiency_knots[:, 0], self.efficiency_knots[:, 1])

    def deliverable(self, stored_kwh: FloatArray, request_kwh: FloatArray) -> FloatArray:
        """The grid-side energy e the battery accepts of a request: within its power limit,
        its room when charging and its floor when discharging (broadcast)."""
        factor = self.power_curve(stored_kwh / self.capacity_kwh)
        limit_kwh = self.power_kw * factor
        charge = np.minimum(np.minimum(limit_kwh, self.capacity_kwh - stored_kwh), request_kwh)
        discharge_kw = self.power_kw if self.discharge_power_kw is None else self.discharge_power_kw
        # s − 0.0 is s and the stored energy is never negative: without a reserve, CityLearn's.
        available_kwh = np.maximum(stored_kwh - self.reserve_kwh, 0.0)
        floor = -np.minimum(discharge_kw * factor, available_kwh * np.sqrt(self.efficiency))
        energy: FloatArray = np.where(request_kwh >= 0.0, charge, np.maximum(floor, request_kwh))
        return energy

    def step(
        self, stored_kwh: FloatArray, request_kwh: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """(stored energy after the hour, grid-side balance b), for requests e (broadcast)."""
        _, after, balance = self.delivered_step(stored_kwh, request_kwh)
        return after, balance

    def delivered_step(
        self, stored_kwh: FloatArray, request_kwh: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(`deliverable`, then `step`'s two) for requests e (broadcast), computed once."""
        energy = self.deliverable(stored_kwh, request_kwh)
        root = np.sqrt(self.efficiency_curve(np.abs(energy) / self.power_kw))
        after = np.where(
            energy >= 0.0,
            np.minimum(stored_kwh + energy * root, self.capacity_kwh),
            np.maximum(stored_kwh + energy / root, 0.0),
        )
        delta = after - stored_kwh
        balance: FloatArray = np.where(delta >= 0.0, delta / root, delta * root)
        return energy, after, balance


def interp_on_grid(values: FloatArray, stored_kwh: FloatArray, step_kwh: float) -> FloatArray:
    """Linear interpolation of ``values[..., S]`` (a uniform grid from 0) at ``stored_kwh``.

    ``values`` and ``stored_kwh`` share their leading axes; ``stored_kwh`` may add one trailing
    axis of points (``values [E, S]``, ``stored_kwh [E, A]`` → ``[E, A]``).
    """
    points = values.shape[-1]
    position = np.clip(stored_kwh / step_kwh, 0.0, points - 1.0)
    low = np.minimum(np.floor(position).astype(np.int64), points - 2)
    frac = position - low
    if values.ndim == 1:  # one row: plain indexing, the same values without the broadcast index
        below, above = values[low], values[low + 1]
    else:
        below = np.take_along_axis(values, low, axis=-1)
        above = np.take_along_axis(values, low + 1, axis=-1)
    result: FloatArray = below * (1.0 - frac) + above * frac
    return result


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
    def from_policy(cls, policy: ChainLike) -> DeficitChain:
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
    """What a plan needs that no price changes, for one chain and one battery.

    The target point j comes first, so the minimum over j is a minimum of whole arrays (several
    times faster in numpy than one along a short last axis), and the point i acted from last, so
    the next hour's value, which depends on (j, bin), is added along contiguous rows of i."""

    stored_kwh: FloatArray
    """[S]: the stored-energy grid, 0 … C."""
    balance_kwh: FloatArray
    """[S, 1, S], indexed [j, 0, i]: the grid-side balance b of the hour that moves point i to
    point j (finite even where j is out of reach: that of the nearest point within reach)."""
    unreachable: NDArray[np.bool_]
    """[S, 1, S], indexed [j, 0, i]: True where the battery cannot move i to j in an hour."""
    expected_import_kwh: FloatArray
    """[24, S, bins, S], indexed [h, j, bin, i]: G_{h,bin}(b_ij) = E[max(y + b_ij, 0)] where j is
    within reach, +inf where it is not (so a positive price times it keeps j out of the minimum
    with no pass of its own)."""
    mean_deficit_kwh: FloatArray
    """[24, bins]: E[y]."""
    transition: FloatArray
    """[24, bins, bins]: the share of the next deficit's quantiles in each bin."""

    @property
    def nbytes(self) -> int:
        """The bytes of its arrays (what a cache of tables holds)."""
        arrays = (self.stored_kwh, self.balance_kwh, self.unreachable, self.expected_import_kwh)
        return sum(a.nbytes for a in (*arrays, self.mean_deficit_kwh, self.transition))


def expected_import_kwh(
    quantiles: FloatArray, balance_kwh: FloatArray, unreachable: NDArray[np.bool_]
) -> FloatArray:
    """``[24, S, bins, S]`` indexed [h, j, bin, i]: G_{h,bin}(b) = E[max(y + b, 0)] at each
    balance ``b = balance_kwh [j, i]`` over the next deficit's ``quantiles [24, bins, M]``, and
    +inf where ``unreachable [j, i]``.

    G depends on b alone, and a battery's hours take few distinct balances (a few S against S²
    cells), so it is summed once per distinct value and gathered. The distinct values are those
    of the bit patterns (a −0.0 stays itself) and each sum runs over the quantiles in their order,
    0 + t₀ + t₁ + …, then is divided by M: bit for bit the sum taken cell by cell."""
    rows, points = balance_kwh.shape
    keys, index = np.unique(np.ascontiguousarray(balance_kwh).view(np.int64), return_inverse=True)
    distinct = keys.view(np.float64)  # [U]
    total = np.zeros((*quantiles.shape[:2], len(distinct)))  # [24, bins, U]
    term = np.empty_like(total)
    for m in range(quantiles.shape[2]):
        np.add(quantiles[:, :, m, None], distinct, out=term)
        np.maximum(term, 0.0, out=term)
        total += term
    total /= quantiles.shape[2]
    # One more value, +inf, gathered where j is out of reach: [24, bins, U + 1] flattened.
    padded = np.concatenate([total, np.full((*total.shape[:2], 1), np.inf)], axis=2)
    cell = np.where(unreachable, len(distinct), index.reshape(rows, points))  # [j, i]
    per_bin = (len(distinct) + 1) * np.arange(quantiles.shape[1])
    flat = cell[:, None, :] + per_bin[None, :, None]  # [j, bin, i]
    result: FloatArray = np.take(padded.reshape(len(padded), -1), flat, axis=1)
    return result


def grid_balance_row(
    stored: FloatArray, after: FloatArray, balance: FloatArray, i: int
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Point i's row of the grid's balances, by the definition: ``after [R]`` and ``balance [R]``
    of requests sampled ascending from point i; → (b_ij of every point j, whether j is in reach).

    Out of reach, the balance of the nearest point within reach; staying put pays 0."""
    # After rises with the request; where a large discharge empties the battery it stays at 0:
    # the last of equal values is the smallest request that gets there.
    last = np.r_[after[1:] > after[:-1], True]
    reached, paid = after[last], balance[last]
    within = (stored >= reached[0]) & (stored <= reached[-1])
    within[i] = True
    reachable = np.flatnonzero(within)
    nearest = np.clip(np.arange(len(stored)), reachable[0], reachable[-1])
    row: FloatArray = np.interp(stored[nearest], reached, paid)
    row[i] = 0.0
    return row, within


def grid_balances(
    stored: FloatArray, after: FloatArray, balance: FloatArray
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """`grid_balance_row` of every point at once (``after``, ``balance`` ``[S, R]``) → ``[S, S]``
    balances and reach, indexed [i, j].

    A row whose ``after`` never falls (every battery of `flat_battery`) is interpolated for all j
    at once with `np.interp`'s own arithmetic — between the last sample at or below x and the
    next that rises, slope (b₁ − b₀) / (a₁ − a₀), then slope·(x − a₀) + b₀, b₀ where x = a₀, the
    end values beyond the ends — so bit for bit the row's; any other row takes the row's code."""
    points, samples = after.shape
    rows = np.arange(points)
    samples_at = np.arange(samples)
    kept = np.ones(after.shape, dtype=bool)  # the last of each run of equal values
    kept[:, :-1] = after[:, 1:] > after[:, :-1]
    next_kept = np.minimum.accumulate(np.where(kept, samples_at, samples)[:, ::-1], axis=1)[:, ::-1]
    first = next_kept[:, 0]
    within = (stored >= after[rows, first, None]) & (stored <= after[:, -1:])
    within[rows, rows] = True
    low = np.argmax(within, axis=1)
    high = points - 1 - np.argmax(within[:, ::-1], axis=1)
    x = stored[np.clip(rows, low[:, None], high[:, None])]  # [i, j] the point interpolated at
    at_or_below = (after[:, None, :] <= x[:, :, None]).sum(axis=2) - 1  # [i, j] a sample index
    start = np.clip(at_or_below, 0, samples - 2)
    stop = next_kept[rows[:, None], start + 1]
    a0, b0 = after[rows[:, None], start], balance[rows[:, None], start]
    a1, b1 = after[rows[:, None], stop], balance[rows[:, None], stop]
    with np.errstate(divide="ignore", invalid="ignore"):  # rows beyond the ends use no slope
        slope = (b1 - b0) / (a1 - a0)
        inner = np.where(x == a0, b0, slope * (x - a0) + b0)
    result: FloatArray = np.where(
        at_or_below < 0,
        balance[rows, first, None],
        np.where(at_or_below >= samples - 1, balance[:, -1:], inner),
    )
    result[rows, rows] = 0.0
    for i in np.flatnonzero(np.any(after[:, 1:] < after[:, :-1], axis=1)):
        result[i], within[i] = grid_balance_row(stored, after[i], balance[i], int(i))
    return result, within


def build_tables(chain: DeficitChain, battery: BatteryModel, stored_points: int) -> PlannerTables:
    """Tabulate the grid transitions and the expected import of every (hour, bin): 1.6 ms of CPU
    for a 10 kWh / 5 kW battery, the 2022 chain and 33 points on a quiet core (18.6 ms cell by
    cell and row by row; research/serving/README.md, `benchmarks/fleet.py`).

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
    balance_kwh, within = grid_balances(stored, after, balance)  # [i, j] while it is built
    balance_kwh, unreachable = balance_kwh.T, ~within.T  # [j, i]
    quantiles = chain.next_deficit_kwh  # [24, bins, M]
    bins = quantiles.shape[1]
    expected = expected_import_kwh(quantiles, balance_kwh, unreachable)
    following = chain.bin(quantiles)  # [24, bins, M]
    transition = (following[..., None] == np.arange(bins)).mean(axis=2)  # [24, bins, bins]
    return PlannerTables(
        stored,
        np.ascontiguousarray(balance_kwh[:, None, :]),
        np.ascontiguousarray(unreachable[:, None, :]),
        expected,
        quantiles.mean(axis=2),
        transition,
    )


def linear_quantile(values: FloatArray, level: float) -> float:
    """``float(np.quantile(values, level))`` (numpy's default, linear method) of a 1-D float64
    array of finite values, bit for bit but without numpy's general machinery (a few µs instead
    of ~50): the sorted values at ⌊(n − 1)·level⌋ and the next, weighted as numpy's ``_lerp``
    weighs them (from the upper one where the weight is at least 0.5)."""
    ordered = sorted(values.tolist())
    position = (len(ordered) - 1) * level
    if position >= len(ordered) - 1:
        return ordered[-1]
    low = math.floor(position)
    weight = position - low
    below, above = ordered[low], ordered[low + 1]
    difference = above - below
    if weight >= 0.5:
        return above - difference * (1.0 - weight)
    return below + difference * weight


def _as_rows(name: str, value: ArrayLike, homes: int) -> FloatArray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim == 0:
        array = np.full(homes, float(array))
    if array.shape != (homes,):
        raise ValueError(f"{name} must have one value per home ({homes}), got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite")
    return array


class PlanCache:
    """A planner's most recent plans (`PricePlanner.values` by clock hour and the prices' bytes):
    an LRU of at most `capacity` entries, safe for concurrent requests.

    A plan is a function of the battery's tables, the hour and the prices alone, so a cached plan
    is the one that would be solved, bit for bit; what it keeps is of tariffs, not of homes.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"a plan cache holds at least one plan, got {capacity}")
        self.capacity = int(capacity)
        self._plans: OrderedDict[tuple[int, bytes, bytes], FloatArray] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        """Plans answered from the cache."""

    def __len__(self) -> int:
        return len(self._plans)

    def get(self, key: tuple[int, bytes, bytes]) -> FloatArray | None:
        """The plan of `key` (the most recently used from now), or None."""
        with self._lock:
            found = self._plans.get(key)
            if found is not None:
                self._plans.move_to_end(key)
                self.hits += 1
            return found

    def put(self, key: tuple[int, bytes, bytes], plan: FloatArray) -> None:
        """Keep `plan` for `key`, dropping the least recently used beyond the capacity."""
        with self._lock:
            self._plans[key] = plan
            self._plans.move_to_end(key)
            while len(self._plans) > self.capacity:
                self._plans.popitem(last=False)


class PricePlanner:
    """``planner.act(hour, deficit_kwh, stored_kwh, import_price, export_price) -> action [E]``
    for homes with one battery and one chain (module docstring).

    Args:
        chain: the next-deficit model.
        battery: the homes' battery.
        horizon_hours: hours planned (H ≥ 1); the prices given must cover them.
        stored_points: points of the stored-energy grid (≥ 2).
        terminal_quantile: the price quantile (in [0, 1]) a kWh left after H hours is worth.
        plan_cache: plans kept across calls (`PlanCache`; 0: none, each call solves its own).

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
        plan_cache: int = 0,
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
        discharge_kw = battery.discharge_power_kw or battery.power_kw
        self._request_grid_kwh = np.linspace(-discharge_kw, battery.power_kw, ACTION_GRID_POINTS)
        self.plans = PlanCache(plan_cache) if plan_cache > 0 else None

    @property
    def nbytes(self) -> int:
        """The bytes its tables hold and its plan cache may hold (what a cache of planners
        counts)."""
        plan = len(self.tables.stored_kwh) * self.tables.transition.shape[1] * 8
        return self.tables.nbytes + (0 if self.plans is None else self.plans.capacity * plan)

    @property
    def request_grid_kwh(self) -> FloatArray:
        """[`ACTION_GRID_POINTS`]: the grid-side requests every decision weighs, −P … P."""
        return self._request_grid_kwh.copy()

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
        # Homes on one tariff at one hour share their plan's values: solve each once per call
        # (and, with a plan cache, once across calls).
        plans: dict[tuple[int, bytes, bytes], FloatArray] = {}
        actions = np.empty(homes)
        for e in range(homes):
            key = (int(clock[e]), imports[e].tobytes(), exports[e].tobytes())
            if key not in plans:
                plans[key] = self._plan(key, imports[e], exports[e])
            following = self.next_deficit_quantiles(key[0], int(bins[e]), float(deficit[e]))
            actions[e] = self._act_one(
                key[0],
                int(bins[e]),
                following,
                float(stored[e]),
                plans[key],
                imports[e],
                exports[e],
            )
        return actions

    def _plan(
        self, key: tuple[int, bytes, bytes], imports: FloatArray, exports: FloatArray
    ) -> FloatArray:
        """`values` of the plan `key` (hour, prices' bytes): from the plan cache or solved now."""
        if self.plans is None:
            return self.values(key[0], imports, exports)
        found = self.plans.get(key)
        if found is None:
            found = self.values(key[0], imports, exports)
            found.setflags(write=False)  # shared by every request that asks for it
            self.plans.put(key, found)
        return found

    def next_deficit_quantiles(self, hour: int, deficit_bin: int, deficit_kwh: float) -> FloatArray:
        """[M]: the next hour's deficit the decision weighs, for a home whose deficit just past
        was ``deficit_kwh`` (in ``deficit_bin``): the chain's quantiles of that bin. (A seam for
        a sharper forecast, `benchmarks/planner.py worlds-train`.)"""
        result: FloatArray = self.chain.next_deficit_kwh[hour, deficit_bin]
        return result

    def terminal_value_per_kwh(self, imports: FloatArray, exports: FloatArray) -> float:
        """τ: what a kWh left after the horizon saves (module docstring), from all prices given."""
        level = self.terminal_quantile
        worth = max(linear_quantile(imports, level), linear_quantile(exports, level))
        return float(np.sqrt(self.battery.efficiency)) * max(worth, 0.0)

    def values(self, hour: int, imports: FloatArray, exports: FloatArray) -> FloatArray:
        """[S, bins]: the expected cost to go from hour 1 of the plan, V₁(s, bin), for a plan
        starting at clock ``hour`` (backward induction from the terminal value).

        An hour is E[cost] + the next hour's value, minimised over j, in as few passes over the
        [S_j, bins, S_i] array as its prices allow (`PlannerTables` layouts): (pₖ − qₖ)·G, G being
        +inf out of reach (where pₖ − qₖ ≤ 0 those cells are set to +inf again); + qₖ·b where
        qₖ ≠ 0 (over every bin once for a credit that recurs); + the next value; the minimum.
        Each cell takes the arithmetic of ``(pₖ − qₖ)·G + (qₖ·b + (0 or +inf)) + V`` in that
        order; where qₖ = 0 the terms qₖ·b and qₖ·E[y], which add only a zero, are left out, so a
        zero may change sign and nothing else (tests/bundles/test_planning_exact.py)."""
        tables = self.tables
        points, bins = len(tables.stored_kwh), tables.transition.shape[1]
        terminal = -self.terminal_value_per_kwh(imports, exports) * tables.stored_kwh
        value = np.broadcast_to(terminal[:, None], (points, bins))
        import_price, export_price = imports.tolist(), exports.tolist()
        cost = np.empty((points, bins, points))  # [S_j, bins, S_i]
        # qₖ·b over every bin, made once for a credit of several hours (a contiguous add then
        # beats a broadcast one); a credit of one hour is added broadcast.
        repeated = Counter(export_price[1 : self.horizon_hours])
        credits: dict[float, FloatArray] = {}
        for k in range(self.horizon_hours - 1, 0, -1):
            h = (hour + k) % 24
            future = value @ tables.transition[h].T  # [S_j, bins]: E over the next bin
            credit = export_price[k]
            spread = import_price[k] - credit
            if spread > 0.0:
                np.multiply(tables.expected_import_kwh[h], spread, out=cost)
            else:  # 0·inf or −inf out of reach: +inf again
                with np.errstate(invalid="ignore"):
                    np.multiply(tables.expected_import_kwh[h], spread, out=cost)
                np.copyto(cost, np.inf, where=tables.unreachable)
            if credit != 0.0:
                credited = credits.get(credit)
                if credited is None and repeated[credit] > 1:
                    credited = credits[credit] = np.multiply(
                        np.broadcast_to(tables.balance_kwh, cost.shape), credit
                    )
                cost += credit * tables.balance_kwh if credited is None else credited
            cost += future[:, :, None]
            value = np.ascontiguousarray(cost.min(axis=0).T)  # [S_i, bins]
            if credit != 0.0:
                value += credit * tables.mean_deficit_kwh[h]
        return value

    def _act_one(
        self,
        hour: int,
        deficit_bin: int,
        following: FloatArray,
        stored: float,
        values: FloatArray,
        imports: FloatArray,
        exports: FloatArray,
    ) -> float:
        """One home's decision, given its plan's `values` and the next deficit's quantiles
        ``following`` [M] (module docstring, "the decision")."""
        tables, battery = self.tables, self.battery
        next_value = values @ tables.transition[hour, deficit_bin]  # [S]
        discharge_kw = battery.discharge_power_kw or battery.power_kw
        requests = np.concatenate(
            [self._request_grid_kwh, np.clip(-following, -discharge_kw, battery.power_kw)]
        )
        energy, after, balance = battery.delivered_step(np.full(len(requests), stored), requests)
        imported = np.maximum(following[:, None] + balance, 0.0).mean(axis=0)
        spread = imports[0] - exports[0]
        future = interp_on_grid(next_value, after, tables.stored_kwh[1])
        costs = spread * imported + exports[0] * balance + future
        best = costs.min()
        tied = costs <= best + TIE_TOLERANCE * (1.0 + abs(best))
        chosen = np.argmin(np.where(tied, np.abs(requests), np.inf))
        # `deliverable` is elementwise: the chosen request's energy is what it alone would get.
        return float(energy[chosen] / battery.capacity_kwh)


PLANNER_ARRAYS = ("next_deficit_kwh", "deficit_edges_kwh")
"""The chain's arrays in a bundle's ``price_planner.npz``."""
PLANNER_KNOBS = ("horizon_hours", "stored_points", "terminal_quantile")
"""The planner's knobs in it, beside the chain (0-d arrays)."""


@dataclass(frozen=True)
class PlannerFile:
    """What a bundle's ``price_planner.npz`` holds: a chain and the knobs it is planned with."""

    chain: DeficitChain
    horizon_hours: int = HORIZON_HOURS
    stored_points: int = STORED_POINTS
    terminal_quantile: float = TERMINAL_QUANTILE

    def to_bytes(self) -> bytes:
        """The ``.npz`` bytes (arrays only, no pickle)."""
        buffer = io.BytesIO()
        np.savez(
            buffer,
            next_deficit_kwh=self.chain.next_deficit_kwh,
            deficit_edges_kwh=self.chain.deficit_edges_kwh,
            horizon_hours=np.int64(self.horizon_hours),
            stored_points=np.int64(self.stored_points),
            terminal_quantile=np.float64(self.terminal_quantile),
        )
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> PlannerFile:
        """Read `to_bytes`' output back.

        Raises:
            ValueError: naming what is missing or malformed (the planner's own checks run when a
                `PricePlanner` is built from it).
        """
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as arrays:
                found = {name: np.array(arrays[name]) for name in arrays.files}
        except (OSError, ValueError, EOFError) as exc:  # not a zip, a pickled array, truncated
            raise ValueError(f"not a readable .npz of arrays: {exc}") from exc
        missing = [n for n in (*PLANNER_ARRAYS, *PLANNER_KNOBS) if n not in found]
        if missing:
            raise ValueError(f"it lacks {missing}")
        knobs = [found[name] for name in PLANNER_KNOBS]
        if any(k.shape != () for k in knobs) or any(
            found[n].dtype.kind != "f" for n in (*PLANNER_ARRAYS, "terminal_quantile")
        ):
            raise ValueError("its knobs must be scalars and its chain and quantile floats")
        if any(found[n].dtype.kind not in "iu" for n in ("horizon_hours", "stored_points")):
            raise ValueError("horizon_hours and stored_points must be integers")
        chain = DeficitChain(
            found["next_deficit_kwh"].astype(np.float64),
            found["deficit_edges_kwh"].astype(np.float64),
        )
        return cls(chain, int(knobs[0]), int(knobs[1]), float(knobs[2]))

    def planner(self, battery: BatteryModel, plan_cache: int = 0) -> PricePlanner:
        """The planner of this chain and these knobs for ``battery`` (builds its tables), with a
        cache of `plan_cache` plans (0: none)."""
        return PricePlanner(
            self.chain,
            battery,
            self.horizon_hours,
            self.stored_points,
            self.terminal_quantile,
            plan_cache,
        )


def next_clock_hour(observed_hour: NDArray[np.floating]) -> NDArray[np.int64]:
    """The clock hour (0..23) the action acts on, from the observed hour (CityLearn's 1–24 or
    0–23): observed hour 24 is midnight, 0."""
    hours: NDArray[np.int64] = np.rint(observed_hour).astype(np.int64) % 24
    return hours


def padded_prices(prices: FloatArray, hours: int) -> FloatArray:
    """``prices`` extended to ``hours`` by repeating the last 24 given (all, if fewer)."""
    missing = hours - len(prices)
    if missing <= 0:
        return prices
    tail = prices[-min(len(prices), 24) :]
    return np.concatenate([prices, np.resize(tail, missing)])


PLAN_CACHE_PLANS = 64
"""Plans a served planner keeps per battery (`PlanCache`): homes on one tariff ask for one plan an
hour, a fleet's homes on a few tariffs for a few (each is [S, bins] floats, 4 KB at 33 points)."""
PLANNER_CACHE_BYTES = 64 * 2**20
"""Bytes of tables a `ServedPlanner` keeps for batteries other than its default: 20 batteries of
the 2022 chain at 33 points (3.2 MB each, ~2 ms to build, `benchmarks/fleet.py`)."""
PLANNED_INPUTS = ("hour", "non_shiftable_load", "solar_generation", "electrical_storage_soc")
"""What the served planner reads of an observation, in this order."""


@dataclass(frozen=True)
class HomeBattery:
    """A home's battery as its profile gives it (`flat_battery`); hashable, a cache key."""

    capacity_kwh: float
    charge_kw: float
    discharge_kw: float | None = None
    """None: ``charge_kw`` both ways."""
    reserve_soc: float = 0.0
    efficiency: float = 0.9
    """Round-trip, at every power."""

    def model(self) -> BatteryModel:
        return flat_battery(
            self.capacity_kwh, self.charge_kw, self.discharge_kw, self.efficiency, self.reserve_soc
        )


def carbon_priced(
    import_price: FloatArray, carbon_kg_per_kwh: FloatArray, carbon_price_per_kg: float
) -> FloatArray:
    """What a kWh imported costs the home when carbon has a price: pₖ + λ·cₖ per hour.

    Only imports are charged carbon (`clients.sim.costs.hourly_costs`: an export does not offset
    the grid's emissions), so the export credit stays as it is, and the planner, linear in the
    import price, then minimises Σ (pₖ + λ·cₖ)·import − qₖ·export exactly.

    Raises:
        ValueError: the shapes differ, or an intensity or λ is negative or not finite.
    """
    if carbon_kg_per_kwh.shape != import_price.shape:
        raise ValueError(
            f"carbon_kg_per_kwh {carbon_kg_per_kwh.shape} must match the import prices "
            f"{import_price.shape}"
        )
    if not (np.isfinite(carbon_kg_per_kwh).all() and np.all(carbon_kg_per_kwh >= 0.0)):
        raise ValueError("carbon_kg_per_kwh must be finite and >= 0")
    if not (np.isfinite(carbon_price_per_kg) and carbon_price_per_kg >= 0.0):
        raise ValueError(f"carbon_price_per_kg must be finite and >= 0, got {carbon_price_per_kg}")
    result: FloatArray = import_price + carbon_price_per_kg * carbon_kg_per_kwh
    return result


@dataclass(frozen=True)
class HomeContext:
    """One home's prices and battery (a request's ``context``, docs/design.md §3)."""

    import_prices: FloatArray
    """[L ≥ 1]: per kWh, from the hour acted on."""
    export_prices: FloatArray | None = None
    """[L' ≥ 1]: the export credit per kWh likewise; None: 0."""
    battery: HomeBattery | None = None
    """None: the bundle's default battery."""
    carbon_kg_per_kwh: FloatArray | None = None
    """[L'' ≥ 1]: the grid's carbon intensity likewise; None: carbon is not priced."""
    carbon_price_per_kg: float = 0.0
    """λ, what the home values a kg of CO₂ at, in the prices' currency (with the intensity)."""

    def import_cost_per_kwh(self, hours: int) -> FloatArray:
        """[hours]: the import price padded (`padded_prices`), plus λ × the padded intensity
        (`carbon_priced`) when an intensity is given; without one, the padded price itself."""
        imports = padded_prices(np.asarray(self.import_prices, np.float64), hours)
        if self.carbon_kg_per_kwh is None:
            return imports
        carbon = padded_prices(np.asarray(self.carbon_kg_per_kwh, np.float64), hours)
        return carbon_priced(imports, carbon, self.carbon_price_per_kg)


class ServedPlanner:
    """A bundle's price planner as served: observations (and each row's context) → actions.

    Nothing of any home is kept: a planner's tables depend only on the chain and the battery, so
    the default battery's are held and the others' cached in an LRU bounded in bytes
    (`planner_for`; a battery not held costs its cold tables, ~2 ms); the prices are the
    request's. Each planner also keeps its last `PLAN_CACHE_PLANS` plans (`PlanCache`: of an
    hour and its prices, no home's), so the homes of one tariff and battery, asking one by one,
    share one plan an hour.
    The server (`service.planning_runtime`) and `trainer.evaluation.served_policy` both call
    `actions`, so they give the same actions bit for bit.

    Args:
        file: the chain and knobs.
        columns: the observation columns of `PLANNED_INPUTS`.
        price_column: the column of the hour's import price, the prices of a row without
            context (repeated); None: a flat price of 1 (plain self-consumption).
        default_battery: the battery of a row whose context names none.
        cache_bytes: the most bytes of tables kept for batteries other than the default (0:
            none; each is built for its rows and dropped).

    Raises:
        ValueError: the planner refuses the chain, the knobs or the default battery.
    """

    def __init__(
        self,
        file: PlannerFile,
        columns: Sequence[int],
        price_column: int | None,
        default_battery: HomeBattery,
        cache_bytes: int = PLANNER_CACHE_BYTES,
    ) -> None:
        self.file = file
        self.default_battery = default_battery
        self._columns = list(columns)
        self._price_column = price_column
        self._default = file.planner(default_battery.model(), PLAN_CACHE_PLANS)
        self._cache: OrderedDict[HomeBattery, PricePlanner] = OrderedDict()
        self._cache_bytes = max(0, int(cache_bytes))
        self._cached_bytes = 0
        self._lock = threading.Lock()  # concurrent requests share the cache

    @property
    def cached_bytes(self) -> int:
        """The bytes of the tables cached now (the default battery's not counted)."""
        return self._cached_bytes

    @property
    def horizon_hours(self) -> int:
        return self.file.horizon_hours

    @property
    def cached_batteries(self) -> tuple[HomeBattery, ...]:
        """The batteries other than the default whose tables are cached now, least recently used
        first."""
        return tuple(self._cache)

    def planner_for(self, battery: HomeBattery) -> PricePlanner:
        """The planner of ``battery``: the default's, from the LRU cache, or built now (and cached,
        the least recently used dropped while the cache holds more than its bytes)."""
        if battery == self.default_battery:
            return self._default
        with self._lock:
            found = self._cache.get(battery)
            if found is not None:
                self._cache.move_to_end(battery)
                return found
            planner = self.file.planner(battery.model(), PLAN_CACHE_PLANS)
            self._cache[battery] = planner
            self._cached_bytes += planner.nbytes
            while self._cached_bytes > self._cache_bytes:
                _, dropped = self._cache.popitem(last=False)
                self._cached_bytes -= dropped.nbytes
            return planner

    def actions(
        self,
        observations: NDArray[np.floating],
        context: Sequence[HomeContext | None] | None = None,
    ) -> NDArray[np.float32]:
        """``[B, 1]`` float32: each row's planned action, a fraction of its battery's capacity.

        A row plans from the hour after its observed ``hour`` (`next_clock_hour`), with its
        deficit load − PV, its SoC (clipped to [0, 1]) × its battery's capacity, and its
        context's prices, each padded (`padded_prices`) to the longest of the horizon and the
        series given; a row without context with the default prices and battery, no export
        credit. Each row is planned alone (`PricePlanner.act`): it does not depend on the batch.
        """
        rows = observations.shape[0]
        obs = np.asarray(observations)[:, self._columns].astype(np.float64)
        hour = next_clock_hour(obs[:, 0])
        deficit = obs[:, 1] - obs[:, 2]
        soc = np.clip(obs[:, 3], 0.0, 1.0)
        groups: dict[tuple[HomeBattery, int], list[int]] = {}
        series: list[tuple[FloatArray, FloatArray]] = []
        for row in range(rows):
            home = None if context is None else context[row]
            imports, exports = self._prices(observations, row, home)
            battery = self.default_battery if home is None or home.battery is None else home.battery
            groups.setdefault((battery, len(imports)), []).append(row)
            series.append((imports, exports))
        result = np.empty((rows, 1), dtype=np.float32)
        for (battery, _), members in groups.items():
            planner = self.planner_for(battery)
            picked = np.array(members)
            result[picked, 0] = planner.act(
                hour[picked],
                deficit[picked],
                soc[picked] * planner.battery.capacity_kwh,
                np.stack([series[r][0] for r in members]),
                np.stack([series[r][1] for r in members]),
            )
        return result

    def _prices(
        self, observations: NDArray[np.floating], row: int, home: HomeContext | None
    ) -> tuple[FloatArray, FloatArray]:
        horizon = self.horizon_hours
        if home is None:
            if self._price_column is None:
                return np.ones(horizon), np.zeros(horizon)
            price = float(observations[row, self._price_column])
            return np.full(horizon, price), np.zeros(horizon)
        given = home.export_prices
        carbon = home.carbon_kg_per_kwh
        hours = max(
            horizon,
            len(home.import_prices),
            0 if given is None else len(given),
            0 if carbon is None else len(carbon),
        )
        imports = home.import_cost_per_kwh(hours)
        exports = np.zeros(hours) if given is None else padded_prices(given, hours)
        return imports, exports
