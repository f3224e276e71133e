r"""The hindsight optimum: a linear program that knows the whole split in advance.

No controller, however clever, can beat a schedule chosen with perfect foresight of every hour's
load, PV, price and carbon intensity. This module computes that schedule for a *relaxation* of the
battery of `clients.sim.battery`, so its score is a true lower bound for every controller on the
same data (a learned policy, an RBC, or this very schedule replayed through the real physics).

The LP, per building, over the controllable rows t = 1 … T−1 of the split (kWh, per hour):

    minimise   Σₜ wₜ·mₜ                                    mₜ = imported energy
    subject to eₜ = ρ·eₜ₋₁ + √η̂·cₜ − xₜ/√η̂                 stored energy, e₀ = the initial energy
               mₜ ≥ dₜ − gₜ + cₜ − xₜ,  mₜ ≥ 0              import = max(net, 0)
               0 ≤ cₜ ≤ P̂,  0 ≤ xₜ ≤ P̂,  0 ≤ eₜ ≤ C

with cₜ the energy drawn from the grid to charge, xₜ the energy delivered by discharging, ρ the
standby retention (1 − loss, exact), and the hourly weight wₜ of the import made from the score.

**Relaxations** (each can only enlarge the feasible set or shrink the losses, so the optimum can
only go down):

* efficiency: the best point of the power-efficiency curve (or the initial efficiency, whichever is
  higher), η̂ = 0.9 for the 2022 schema, at every power; the real battery runs at 0.83–0.9;
* power: P̂ = P·max f_cap = 5 kW at every SoC; the real limit falls to 1 kW towards full;
* no capacity degradation: C stays 6.4 kWh; the real capacity shrinks with throughput;
* SoC floor at 0 (the 2022 depth of discharge is 1, so this one is exact there) and no
  discharge limit through the previous hour's efficiency;
* simultaneous charge and discharge in one hour are allowed (never useful with non-negative
  prices, but not excluded);
* continuous energies, no float32 rounding of SoC or balance (the simulator rounds; the bound
  can therefore exceed a replayed score by float32 noise, ~1e-7).

Exact, not relaxed: the first row of the split is uncontrolled (no battery energy, as in
CityLearn), the battery starts at its initial SoC, only imports are charged (exports are free and
unpaid), and every split is its own episode.

**Weights: the score of a set is a ratio of sums** (docs/design.md §4):
½(Σ_b C_price,b / Σ_b C^noop_price,b + Σ_b C_em,b / Σ_b C^noop_em,b). With the denominators fixed
by the data, this is Σ_b Σₜ mₜ,b·½(pₜ/ΣC^noop_price + cₜ/ΣC^noop_em): separable over buildings, so
the set's optimum is one LP per building with the *set's* weights (`set_schedules`). A building's
own best score uses its own denominators instead (`building_bounds`); the two differ because the
set weighs price against emission by the set's totals, not the building's.

**Worlds** (`clients.sim.worlds`): a tariff with a feed-in rate rₜ bills
pₜ·max(net, 0) − rₜ·max(−net, 0). With rₜ ≤ pₜ every hour (the worlds credit exports at most at
the hour's import price, so the bill is convex in net) that is
(pₜ − rₜ)·mₜ + rₜ·(dₜ − gₜ + cₜ − xₜ) with mₜ ≥ max(net, 0) as above: the same LP with weight
wₜ − vₜ on the import and vₜ on the battery's grid energy, which stays bounded when prices go
negative (`HourlyData.export_per_kwh`). Each world's bound is its own (`world_bounds`, cached per
home under a hash of its inputs), and `solve` takes many equal-length windows at once
(`solve_many`: one block-diagonal LP, what the hourly re-planning of `clients.sim.mpc` needs).

Needs scipy (HiGHS, through `scipy.optimize.linprog`), which is in the `train` extra; it is
imported only when an LP is solved, and its absence is reported with the extra to install.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from clients.sim.citylearn_data import BatterySpec, load_building
from clients.sim.costs import Costs, export_credit, hourly_costs, ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.splits import split_rows
from clients.sim.vec_env import VecBatteryEnv

if TYPE_CHECKING:
    from clients.sim.worlds import World

FloatArray = NDArray[np.float64]

INSTALL_HINT = "the oracle needs scipy: pip install 'chorus-ensembles[train]'"
"""What to tell a user who has only the `serve` extra."""


class OracleUnavailable(RuntimeError):
    """scipy is not installed; the message says which extra brings it."""


@dataclass(frozen=True)
class RelaxedBattery:
    """The battery of the LP: the real one's best case (see the module docstring)."""

    capacity_kwh: float
    power_kw: float
    """P̂ = nominal power · max of the capacity-power curve."""
    efficiency: float
    """η̂, the best round-trip-half efficiency the real battery ever has."""
    retention: float
    """1 − standby loss per hour (exact)."""
    initial_kwh: float

    @classmethod
    def from_spec(cls, spec: BatterySpec) -> RelaxedBattery:
        """The relaxation of one building's battery."""
        best_efficiency = max(max(y for _, y in spec.power_efficiency_curve), spec.efficiency)
        best_power_fraction = max(y for _, y in spec.capacity_power_curve)
        retention = 1.0 - spec.loss_coefficient
        return cls(
            capacity_kwh=spec.capacity_kwh,
            power_kw=spec.nominal_power_kw * best_power_fraction,
            efficiency=best_efficiency,
            retention=retention,
            initial_kwh=spec.initial_soc * spec.capacity_kwh * retention,
        )


@dataclass(frozen=True)
class Schedule:
    """The LP's optimal plan for one building, one entry per row of the split (row 0 is idle)."""

    charge_kwh: FloatArray
    """Energy drawn from the grid into the battery."""
    discharge_kwh: FloatArray
    """Energy the battery delivers to the house."""
    stored_kwh: FloatArray
    """Energy in the battery at the end of each row."""
    net_kwh: FloatArray
    """d − g + charge − discharge."""
    capacity_kwh: float

    @property
    def actions(self) -> FloatArray:
        """The plan as simulator actions (fraction of capacity; `clients.sim.battery.rollout`)."""
        result: FloatArray = (self.charge_kwh - self.discharge_kwh) / self.capacity_kwh
        return result


@dataclass(frozen=True)
class HourlyData:
    """What the LP needs of one building over one split."""

    noop_net_kwh: FloatArray
    """d − g, the net consumption without a battery."""
    price_per_kwh: FloatArray
    carbon_kg_per_kwh: FloatArray
    battery: RelaxedBattery
    export_per_kwh: FloatArray | None = None
    """The feed-in rate rₜ ≤ pₜ of each row; None: exports earn nothing (the 2022 tariff)."""

    @classmethod
    def load(cls, building: int, split: str) -> HourlyData:
        """The vendored CityLearn 2022 data of `building` over `split` (float32 → float64)."""
        data = load_building(building)
        rows = split_rows(split)
        load = data.non_shiftable_load_kwh[rows].astype(np.float64)
        return cls(
            noop_net_kwh=load - data.solar_generation_kwh[rows].astype(np.float64),
            price_per_kwh=data.electricity_pricing[rows].astype(np.float64),
            carbon_kg_per_kwh=data.carbon_intensity[rows].astype(np.float64),
            battery=RelaxedBattery.from_spec(data.battery),
        )

    def noop_costs(self) -> tuple[float, float]:
        """(C^noop_price, C^noop_emission) over the split."""
        price, emission = self._hourly(self.noop_net_kwh)
        return float(price.sum()), float(emission.sum())

    def _hourly(self, net_kwh: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(bill, emission) of every row: `hourly_costs`, exports credited."""
        price, emission = hourly_costs(net_kwh, self.price_per_kwh, self.carbon_kg_per_kwh)
        if self.export_per_kwh is not None:
            price = price - export_credit(net_kwh, self.export_per_kwh)
        return price, emission

    def costs_of(self, net_kwh: FloatArray) -> Costs:
        """One-entry `Costs` of a net-consumption trajectory (price: the bill)."""
        price, emission = self._hourly(net_kwh)
        noop_price, noop_emission = self.noop_costs()
        return Costs(
            np.array([price.sum()]),
            np.array([emission.sum()]),
            np.array([noop_price]),
            np.array([noop_emission]),
        )


def _linprog() -> Any:
    try:
        from scipy.optimize import linprog
    except ImportError as error:
        raise OracleUnavailable(INSTALL_HINT) from error
    return linprog


def solve(
    hours: HourlyData,
    price_weight: float,
    emission_weight: float,
    *,
    grid_charging: bool = True,
) -> Schedule:
    """The schedule minimising Σₜ (price_weight·pₜ + emission_weight·cₜ)·max(netₜ, 0).

    Args:
        hours: one building's data over a split; row 0 is the uncontrolled hour.
        price_weight: weight of a dollar of import cost (e.g. ½ / ΣC^noop_price of the set).
        emission_weight: weight of a kg of CO2 (e.g. ½ / ΣC^noop_em of the set).
        grid_charging: False adds cₜ ≤ max(gₜ − dₜ, 0): the battery stores only the hour's PV
            surplus, never grid energy. The optimum of that LP is the best a controller can do
            by self-consumption alone, so its distance to the unrestricted one is the most that
            charging from the grid in cheap hours to cover dear ones (arbitrage) is worth.

    Raises:
        OracleUnavailable: without scipy.
        RuntimeError: if HiGHS does not report an optimum (it always should: idling is feasible).
    """
    return solve_many([hours], [price_weight], [emission_weight], grid_charging=grid_charging)[0]


def solve_many(
    windows: Sequence[HourlyData],
    price_weights: Sequence[float],
    emission_weights: Sequence[float],
    *,
    grid_charging: bool = True,
) -> list[Schedule]:
    """`solve` for many windows of equal length at once: one block-diagonal LP, one HiGHS call.

    The blocks share no variable, so each block's optimum is `solve`'s for that window; one
    call saves the per-call overhead when hundreds of small LPs are solved every hour
    (`clients.sim.mpc`).

    Raises:
        ValueError: for windows of different lengths, or a feed-in rate above the import price.
        OracleUnavailable, RuntimeError: as `solve`.
    """
    linprog = _linprog()  # first: it names the extra to install when scipy is missing
    from scipy import sparse

    lengths = {w.noop_net_kwh.size for w in windows}
    if len(lengths) != 1:
        raise ValueError(f"the windows must have one length, got {sorted(lengths)}")
    n = lengths.pop() - 1  # controllable rows 1..T-1
    blocks = len(windows)
    size = 4 * n  # variables [c | x | e | m], n each, per block
    root = np.array([np.sqrt(w.battery.efficiency) for w in windows])
    retention = np.array([w.battery.retention for w in windows])
    # Balance: eₜ − ρ·eₜ₋₁ − √η̂·cₜ + xₜ/√η̂ = 0 (ρ·e₀ on the first row), per block.
    row = np.arange(blocks * n).reshape(blocks, n)
    column = (np.arange(blocks) * size)[:, None] + np.arange(n)[None, :]
    ones = np.ones((blocks, n))
    balance_rows = [row, row, row, row[:, 1:]]
    balance_columns = [column, column + n, column + 2 * n, column[:, 1:] + 2 * n - 1]
    balance_values = [-root[:, None] * ones, ones / root[:, None], ones]
    balance_values.append(-retention[:, None] * ones[:, 1:])
    balance = sparse.csr_matrix(
        (
            np.concatenate([v.ravel() for v in balance_values]),
            (
                np.concatenate([r.ravel() for r in balance_rows]),
                np.concatenate([c.ravel() for c in balance_columns]),
            ),
        ),
        shape=(blocks * n, blocks * size),
    )
    balance_rhs = np.zeros((blocks, n))
    balance_rhs[:, 0] = [w.battery.retention * w.battery.initial_kwh for w in windows]
    # Imports: cₜ − xₜ − mₜ ≤ −(dₜ − gₜ), i.e. mₜ ≥ netₜ.
    imports = sparse.csr_matrix(
        (
            np.concatenate([ones.ravel(), -ones.ravel(), -ones.ravel()]),
            (
                np.concatenate([row.ravel()] * 3),
                np.concatenate([column.ravel(), (column + n).ravel(), (column + 3 * n).ravel()]),
            ),
        ),
        shape=(blocks * n, blocks * size),
    )
    objective = np.concatenate(
        [
            _objective(w, price_weight, emission_weight)
            for w, price_weight, emission_weight in zip(
                windows, price_weights, emission_weights, strict=True
            )
        ]
    )
    bounds = np.concatenate([_bounds(w, grid_charging) for w in windows])
    result = linprog(
        objective,
        A_ub=imports,
        b_ub=np.concatenate([-w.noop_net_kwh[1:] for w in windows]),
        A_eq=balance,
        b_eq=balance_rhs.ravel(),
        bounds=bounds,
        method="highs",
    )
    if result.status != 0:
        raise RuntimeError(f"the oracle LP did not solve: {result.message}")
    solution = np.asarray(result.x, dtype=np.float64).reshape(blocks, size)
    return [_schedule(w, x) for w, x in zip(windows, solution, strict=True)]


def _objective(hours: HourlyData, price_weight: float, emission_weight: float) -> FloatArray:
    """One block's objective over [c | x | e | m]: wₜ on the import, and with a feed-in rate
    wₜ − vₜ on it and ±vₜ on the battery's grid energy (module docstring)."""
    n = hours.noop_net_kwh.size - 1
    weights = price_weight * hours.price_per_kwh[1:] + emission_weight * hours.carbon_kg_per_kwh[1:]
    if hours.export_per_kwh is None:
        # HiGHS's optimality tolerances are absolute (1e-7): hourly weights of ~1e-4 (½/ΣC^noop
        # times a price) would leave the optimum ~1e-6 loose in the score, so the objective is
        # scaled to O(1).
        scale = weights.max() if weights.max() > 0.0 else 1.0  # all-zero weights: any plan
        return np.concatenate([np.zeros(3 * n), weights / scale])
    credit = price_weight * hours.export_per_kwh[1:]
    if np.any(weights - credit < 0.0):
        raise ValueError("a feed-in rate exceeds the import price: the bill is not convex")
    largest = max(float(np.abs(weights).max()), float(np.abs(credit).max()))
    scale = largest if largest > 0.0 else 1.0
    return np.concatenate([credit, -credit, np.zeros(n), weights - credit]) / scale


def _bounds(hours: HourlyData, grid_charging: bool) -> FloatArray:
    """[4n, 2] bounds of one block's [c | x | e | m]."""
    battery = hours.battery
    n = hours.noop_net_kwh.size - 1
    charge_limit = np.full(n, battery.power_kw)
    if not grid_charging:
        charge_limit = np.minimum(charge_limit, np.maximum(-hours.noop_net_kwh[1:], 0.0))
    low = np.zeros(4 * n)
    high = np.concatenate(
        [charge_limit, np.full(n, battery.power_kw), np.full(n, battery.capacity_kwh)]
    )
    return np.stack([low, np.concatenate([high, np.full(n, np.inf)])], axis=1)


def _schedule(hours: HourlyData, solution: FloatArray) -> Schedule:
    """One block's solution as a `Schedule` (row 0 idle)."""
    battery = hours.battery
    charge, discharge, stored, _ = np.split(solution, 4)
    # HiGHS may leave ~1e-9 of simultaneous charge and discharge or of negative round-off.
    charge, discharge = np.maximum(charge, 0.0), np.maximum(discharge, 0.0)
    idle = np.zeros(1)
    charge, discharge = np.concatenate([idle, charge]), np.concatenate([idle, discharge])
    return Schedule(
        charge_kwh=charge,
        discharge_kwh=discharge,
        stored_kwh=np.concatenate([[battery.initial_kwh], stored]),
        net_kwh=hours.noop_net_kwh + charge - discharge,
        capacity_kwh=battery.capacity_kwh,
    )


@dataclass(frozen=True)
class OracleResult:
    """The set's hindsight optimum: one schedule per building and the relaxed costs."""

    buildings: tuple[int, ...]
    schedules: tuple[Schedule, ...]
    costs: Costs
    """Per-building costs of the schedules under the relaxed model."""

    @property
    def score(self) -> float:
        """The set's bound: the ratio-of-sums score of the schedules (docs/design.md §4)."""
        return ratio_of_sums_score(self.costs)


def set_schedules(
    buildings: Sequence[int], split: str, *, grid_charging: bool = True
) -> OracleResult:
    """The schedules minimising the ratio-of-sums score of `buildings` together (module doc).

    ``grid_charging=False``: the self-consumption optimum (see `solve`).
    """
    hours = [HourlyData.load(b, split) for b in buildings]
    noop = np.array([h.noop_costs() for h in hours])
    price_weight, emission_weight = 0.5 / noop.sum(axis=0)
    schedules = tuple(
        solve(h, price_weight, emission_weight, grid_charging=grid_charging) for h in hours
    )
    costs = Costs.concatenate(h.costs_of(s.net_kwh) for h, s in zip(hours, schedules, strict=True))
    return OracleResult(tuple(buildings), schedules, costs)


def replay(result: OracleResult, split: str) -> Costs:
    """Run the schedules' actions through the real physics (`clients.sim.rollout.run_policy`).

    The real battery loses more than the relaxed one and cannot always deliver what was planned,
    so the replayed score is at least `result.score` (up to float32 noise): a feasible controller.
    """
    env = VecBatteryEnv(result.buildings, split)
    actions = np.stack([s.actions for s in result.schedules], axis=1)  # [T, E]

    def planned(obs: NDArray[np.floating]) -> FloatArray:
        # The observation of row t is answered with the action planned for row t + 1.
        row: FloatArray = actions[env.t + 1]
        return row

    return run_policy(env, planned)


@dataclass(frozen=True)
class Bounds:
    """The hindsight optima a report compares a controller's scores with."""

    per_building: FloatArray
    """Each building's own optimal score (`building_bounds`), in the buildings' order."""
    set_score: float
    """The set's optimal ratio-of-sums score (`set_schedules`)."""


def hindsight_bounds(buildings: Sequence[int], split: str) -> Bounds:
    """Both bounds of `buildings` over `split`: 2 LPs per building (1 for a single building)."""
    per_building = building_bounds(buildings, split)
    if len(buildings) == 1:  # the set is the building: same weights, same LP
        return Bounds(per_building, float(per_building[0]))
    return Bounds(per_building, set_schedules(buildings, split).score)


def building_bounds(buildings: Sequence[int], split: str) -> FloatArray:
    """Each building's own hindsight-optimal score (its own normalisation), in order."""
    return np.array([set_schedules([b], split).score for b in buildings])


@overload
def savings_share(score: float, bound: float) -> float: ...
@overload
def savings_share(score: FloatArray, bound: ArrayLike) -> FloatArray: ...
def savings_share(score: ArrayLike, bound: ArrayLike) -> float | FloatArray:
    """Share of the achievable savings a controller realised: (1 − score) / (1 − bound).

    1 is the hindsight optimum, 0 is no better than no battery, negative is worse than no battery;
    above 1 is possible only by float32 noise or by a relaxation being tight (never by more).
    Elementwise over arrays; NaN where the bound is 1 (nothing can be saved).

    Args:
        score: a controller's score(s) (1.0 = no battery).
        bound: the hindsight-optimal score(s) on the same buildings and split.
    """
    score_array = np.asarray(score, dtype=np.float64)
    achievable = 1.0 - np.asarray(bound, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.where(achievable > 0.0, (1.0 - score_array) / achievable, np.nan)
    result: FloatArray = share
    return float(result) if result.ndim == 0 else result


ORACLE_CACHE_VERSION = 1
"""Part of every cached bound's key: bump when the LP changes what it would compute."""


def world_hours(world: World, building: int, split: str) -> HourlyData:
    """The LP's data of `building` over `split` in `world`: its tariff, export credit and battery.

    The CityLearn 2022 world is `HourlyData.load` itself.
    """
    data = HourlyData.load(building, split)
    if world.tariff is None and world.battery.spec() == load_building(building).battery:
        return data
    rows = split_rows(split)
    return replace(
        data,
        price_per_kwh=world.import_per_kwh()[rows],
        export_per_kwh=world.export_per_kwh()[rows],
        battery=RelaxedBattery.from_spec(world.battery.spec()),
    )


def world_bounds(
    world: World, buildings: Sequence[int], split: str, cache_dir: Path | None = None
) -> Bounds:
    """The world's hindsight bounds of `buildings` over `split`: per building and of the set.

    A world that counts emissions is the 2022 one (`hindsight_bounds`, 2 LPs per building). One
    that scores the bill alone has the same weights up to a factor for a building and for the set,
    so each building's own optimum is also its part of the set's: one LP per building (all in one
    `solve_many` call), cached per building under ``cache_dir`` by a hash of the world and split.
    """
    if world.emissions:
        if world.tariff is not None:
            raise ValueError("only the CityLearn 2022 world counts emissions")
        return hindsight_bounds(buildings, split)
    costs = {b: _cached_bill(world, b, split, cache_dir) for b in buildings}
    missing = [b for b in buildings if costs[b] is None]
    if missing:
        optimum = world_optimum(world, missing, split)
        for i, building in enumerate(missing):
            bill = (float(optimum.price_cost[i]), float(optimum.noop_price_cost[i]))
            costs[building] = bill
            _store_bill(world, building, split, cache_dir, bill)
    pairs = np.array([costs[b] for b in buildings])
    return Bounds(pairs[:, 0] / pairs[:, 1], float(pairs[:, 0].sum() / pairs[:, 1].sum()))


def world_optimum(world: World, buildings: Sequence[int], split: str) -> Costs:
    """Per-building costs of the world's hindsight optimum (price: the bill, exports credited);
    for the 2022 world the set's optimum (`set_schedules`)."""
    if world.emissions:
        return world_bounds_2022_costs(buildings, split)
    hours = [world_hours(world, b, split) for b in buildings]
    schedules = solve_many(hours, [1.0] * len(hours), [0.0] * len(hours))
    return Costs.concatenate(h.costs_of(s.net_kwh) for h, s in zip(hours, schedules, strict=True))


def world_bounds_2022_costs(buildings: Sequence[int], split: str) -> Costs:
    """The 2022 world's optimum: `set_schedules`' relaxed costs."""
    return set_schedules(buildings, split).costs


def _bill_path(world: World, building: int, split: str, cache_dir: Path) -> Path:
    key = f"{ORACLE_CACHE_VERSION}:{world.key()}:{building}:{split}"
    return cache_dir / f"bound-{hashlib.sha256(key.encode()).hexdigest()[:24]}.json"


def _cached_bill(
    world: World, building: int, split: str, cache_dir: Path | None
) -> tuple[float, float] | None:
    if cache_dir is None:
        return None
    path = _bill_path(world, building, split, cache_dir)
    if not path.exists():
        return None
    bill, noop = json.loads(path.read_text(encoding="utf-8"))
    return float(bill), float(noop)


def _store_bill(
    world: World, building: int, split: str, cache_dir: Path | None, bill: tuple[float, float]
) -> None:
    if cache_dir is None:
        return
    cache_dir.mkdir(parents=True, exist_ok=True)
    _bill_path(world, building, split, cache_dir).write_text(json.dumps(bill), encoding="utf-8")
