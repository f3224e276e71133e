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

Needs scipy (HiGHS, through `scipy.optimize.linprog`), which is in the `train` extra; it is
imported only when an LP is solved, and its absence is reported with the extra to install.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from clients.sim.citylearn_data import BatterySpec, load_building
from clients.sim.costs import Costs, hourly_costs, ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.splits import split_rows
from clients.sim.vec_env import VecBatteryEnv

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
        price, emission = hourly_costs(
            self.noop_net_kwh, self.price_per_kwh, self.carbon_kg_per_kwh
        )
        return float(price.sum()), float(emission.sum())

    def costs_of(self, net_kwh: FloatArray) -> Costs:
        """One-entry `Costs` of a net-consumption trajectory."""
        price, emission = hourly_costs(net_kwh, self.price_per_kwh, self.carbon_kg_per_kwh)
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
    linprog = _linprog()  # first: it names the extra to install when scipy is missing
    from scipy import sparse

    battery = hours.battery
    n = hours.noop_net_kwh.size - 1  # controllable rows 1..T-1
    root = np.sqrt(battery.efficiency)
    eye = sparse.identity(n, format="csr")
    previous = sparse.eye(n, k=-1, format="csr") * battery.retention
    zero = sparse.csr_matrix((n, n))
    # Variables [c | x | e | m], n each.
    balance = sparse.hstack([-root * eye, eye / root, eye - previous, zero], format="csr")
    balance_rhs = np.zeros(n)
    balance_rhs[0] = battery.retention * battery.initial_kwh
    imports = sparse.hstack([eye, -eye, zero, -eye], format="csr")
    weights = price_weight * hours.price_per_kwh[1:] + emission_weight * hours.carbon_kg_per_kwh[1:]
    # HiGHS's optimality tolerances are absolute (1e-7): hourly weights of ~1e-4 (½/ΣC^noop times
    # a price) would leave the optimum ~1e-6 loose in the score, so the objective is scaled to O(1).
    scale = weights.max() if weights.max() > 0.0 else 1.0  # all-zero weights: any plan is optimal
    objective = np.concatenate([np.zeros(3 * n), weights / scale])
    charge_limit = np.full(n, battery.power_kw)
    if not grid_charging:
        charge_limit = np.minimum(charge_limit, np.maximum(-hours.noop_net_kwh[1:], 0.0))
    bounds = np.array(
        [(0.0, limit) for limit in charge_limit]
        + [(0.0, battery.power_kw)] * n
        + [(0.0, battery.capacity_kwh)] * n
        + [(0.0, None)] * n,
        dtype=object,
    )
    result = linprog(
        objective,
        A_ub=imports,
        b_ub=-hours.noop_net_kwh[1:],
        A_eq=balance,
        b_eq=balance_rhs,
        bounds=bounds,
        method="highs",
    )
    if result.status != 0:
        raise RuntimeError(f"the oracle LP did not solve: {result.message}")
    charge, discharge, stored, _ = np.split(np.asarray(result.x, dtype=np.float64), 4)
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
