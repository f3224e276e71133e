r"""A stochastic dynamic-programming controller: the value of stored energy, learned from data.

Our rule (`clients.sim.baselines.rbc_chorus`) and the learned ensembles both size the next hour's
charge from the observed hour, and the next hour's load is what they get wrong
(``research/diagnosis/``). This controller keeps the rule's information — the observed row
only, no memory — but acts on the *distribution* of the next hour instead of one guess, and on
what a kWh left in the battery is worth later.

**Model**, fitted on observations of some buildings over one split (the protocol fits each fold's
sources on their train split, never the targets or the test months):

* state at an observation: the clock hour h (0–23) the action acts on, the observed deficit
  Dₜ = dₜ − gₜ (load minus PV, kWh) in one of ``len(DEFICIT_EDGES_KWH) + 1`` bins (by
  default), and the stored energy s (kWh);
* the next row's deficit y given (h, bin) is a Markov chain: ``QUANTILES`` equally weighted
  mid-quantiles of the y seen after that (hour, bin) (pooled over hours for a bin with fewer
  than ``MIN_SAMPLES`` rows, then over bins), whose own bin is the next state's;
* the cost of a row is wₕ·max(y + b, 0), with b the battery's energy balance and wₕ the mean over
  the fitted rows of clock hour h of ½(p/ΣC^noop_price + c/ΣC^noop_em) (the score's weight of an
  imported kWh, `clients.sim.costs`), scaled to mean 1: exports are worth nothing;
* the battery is `clients.sim.battery`'s without degradation and float32 rounding
  (`BatteryModel`): a grid-side request e, within ±P·f_cap(s/C), the room C − s when charging
  and the floor −s·√η₀ when discharging, stores e·√η (charging) or e/√η (discharging), η the
  power-efficiency curve at |e|/P.

**Policy**: V_h(bin, s), the expected cost to go, comes from backward value iteration over
``DAYS`` days on a stored-energy grid (renormalised once a day; the daily cycle makes it
converge); the action minimises the expected cost of the next row plus V at the next state, over
``ACTION_GRID_POINTS`` requests from −P to P and −y for each quantile y of the next deficit (the
kinks of the expected import), the smallest of equally good ones; it is returned as the energy
the battery accepts, a fraction of the capacity.
So it discharges less than a deficit that may not recur, more when the battery will refill
before the energy is needed, and charges from the grid when that pays.

**Size copies**: `fit_on` fits on the buildings' pairs with load and PV scaled by every pair of
``SIZE_SCALES`` (`scaled_pairs`), so the chain is not only that of the few homes it saw.

Pure numpy; `fit_on` rolls the vendored data out through `clients.sim.vec_env` to collect the
observations, `SdpPolicy.save` / `load` keep a fitted policy as ``.npz``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from bundles.planning import (
    ACTION_GRID_POINTS,
    TIE_TOLERANCE,
    BatteryModel,
    interp_on_grid,
)
from clients.sim.baselines import clock_hour
from clients.sim.citylearn_data import OBSERVATION_NAMES, BatterySpec, load_building
from clients.sim.rollout import run_policy
from clients.sim.vec_env import VecBatteryEnv

FloatArray = NDArray[np.float64]

DEFICIT_EDGES_KWH = np.array(
    [-3.0, -2.0, -1.5, -1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0]
)
"""Bin edges of the observed deficit d − g; bin i holds edges[i−1] ≤ D < edges[i]."""
QUANTILES = 24
"""Equally weighted mid-quantiles (levels (k + ½)/24) describing each cell's next deficit."""
MIN_SAMPLES = 20
"""Fewest rows a cell's quantiles are taken from before it falls back to a wider pool."""
STORED_GRID_POINTS = 33
"""Points of the stored-energy grid, 0 … C (0.2 kWh apart for 6.4 kWh)."""
DAYS = 30
"""Days of backward value iteration (the policy no longer changes after 10 on the 2022 data)."""
SIZE_SCALES = (0.75, 1.0, 4.0 / 3.0)
"""`fit_on`'s copies of the fitted homes: every load factor × every PV factor (9 copies), so the
chain also knows homes a third larger or a quarter smaller in each (the trainers' domain
randomisation, for the chain). Chosen by cross-validation over the sources' train split
(``research/training/sdp/variants.md``)."""
DEFAULT_FIT_BUILDINGS = (1, 2, 3, 4, 5)
"""`default_policy`'s buildings: fold 1's sources, the data of the embedded default bundle."""

_HOUR = OBSERVATION_NAMES.index("hour")
_LOAD = OBSERVATION_NAMES.index("non_shiftable_load")
_SOLAR = OBSERVATION_NAMES.index("solar_generation")
_SOC = OBSERVATION_NAMES.index("electrical_storage_soc")
_PRICE = OBSERVATION_NAMES.index("electricity_pricing")
_CARBON = OBSERVATION_NAMES.index("carbon_intensity")


def _deficit_kwh(obs: NDArray[np.floating]) -> FloatArray:
    result: FloatArray = obs[..., _LOAD].astype(np.float64) - obs[..., _SOLAR].astype(np.float64)
    return result


def _bin(deficit_kwh: NDArray[np.floating], edges_kwh: FloatArray) -> NDArray[np.int64]:
    result: NDArray[np.int64] = np.digitize(deficit_kwh, edges_kwh)
    return result


@dataclass(frozen=True)
class SdpPolicy:
    """A fitted controller: ``policy(obs [E, 28]) -> action [E]`` (fractions of capacity)."""

    next_deficit_kwh: FloatArray
    """[24, bins, M]: the next row's deficit quantiles per (clock hour, observed bin)."""
    hour_weight: FloatArray
    """[24]: the weight of an imported kWh in the row of each clock hour (mean 1)."""
    value: FloatArray
    """[24, bins, STORED_GRID_POINTS]: the expected cost to go, V_h(bin, s)."""
    battery: BatteryModel
    deficit_edges_kwh: FloatArray
    """[bins − 1]: the bin edges of the observed deficit (`DEFICIT_EDGES_KWH` by default)."""

    @property
    def stored_grid_kwh(self) -> FloatArray:
        return np.linspace(0.0, self.battery.capacity_kwh, self.value.shape[-1])

    @property
    def action_grid_kwh(self) -> FloatArray:
        return np.linspace(-self.battery.power_kw, self.battery.power_kw, ACTION_GRID_POINTS)

    def candidates_kwh(self, following_kwh: FloatArray) -> FloatArray:
        """[E, actions]: the requests weighed for each row: the grid, and −y for each of the next
        deficit's quantiles y — the kinks of the expected import, where a newsvendor's optimum
        lies, which the grid alone would round."""
        power = self.battery.power_kw
        grid = np.broadcast_to(self.action_grid_kwh, (len(following_kwh), ACTION_GRID_POINTS))
        return np.concatenate([grid, np.clip(-following_kwh, -power, power)], axis=1)

    def expected_costs(
        self,
        hour: NDArray[np.int64],
        deficit_bin: NDArray[np.int64],
        stored_kwh: FloatArray,
        request_kwh: FloatArray,
    ) -> FloatArray:
        """[E, A]: each request's expected weighted import in the next row plus V at the next
        state (``request_kwh [E, A]``)."""
        after, balance = self.battery.step(stored_kwh[:, None], request_kwh)
        following = self.next_deficit_kwh[hour, deficit_bin]  # [E, M]
        imported = np.maximum(following[:, :, None] + balance[:, None, :], 0.0).mean(axis=1)
        next_value = self.value[(hour + 1) % 24][  # [E, M, S], averaged over the M outcomes
            np.arange(len(hour))[:, None], _bin(following, self.deficit_edges_kwh)
        ].mean(axis=1)
        step_kwh = self.battery.capacity_kwh / (self.value.shape[-1] - 1)
        result: FloatArray = self.hour_weight[hour][:, None] * imported + interp_on_grid(
            next_value, after, step_kwh
        )
        return result

    def __call__(self, obs: NDArray[np.floating]) -> FloatArray:
        """Actions for ``obs [E, 28]``; a row whose hour, load, PV or SoC is not finite gets 0."""
        readable = np.isfinite(obs[:, [_HOUR, _LOAD, _SOLAR, _SOC]]).all(axis=1)
        obs = np.where(readable[:, None], obs, 0.0)
        stored_kwh = np.clip(obs[:, _SOC].astype(np.float64), 0.0, 1.0) * self.battery.capacity_kwh
        hour, deficit_bin = clock_hour(obs), _bin(_deficit_kwh(obs), self.deficit_edges_kwh)
        requests = self.candidates_kwh(self.next_deficit_kwh[hour, deficit_bin])
        costs = self.expected_costs(hour, deficit_bin, stored_kwh, requests)
        # Of the requests as good as the best (an empty battery answers every discharge alike),
        # the smallest: a blend or a log should not read "discharge 5 kWh" from an empty battery.
        best = costs.min(axis=1, keepdims=True)
        tied = costs <= best + TIE_TOLERANCE * (1.0 + np.abs(best))
        smallest = np.argmin(np.where(tied, np.abs(requests), np.inf), axis=1)
        chosen = requests[np.arange(len(requests)), smallest]
        action: FloatArray = np.where(
            readable, self.battery.deliverable(stored_kwh, chosen) / self.battery.capacity_kwh, 0.0
        )
        return action

    def save(self, path: Path) -> None:
        """Write the policy as ``.npz`` (arrays only; `load` reads it back)."""
        np.savez(
            path,
            next_deficit_kwh=self.next_deficit_kwh,
            hour_weight=self.hour_weight,
            value=self.value,
            battery_capacity_kwh=self.battery.capacity_kwh,
            battery_power_kw=self.battery.power_kw,
            battery_efficiency=self.battery.efficiency,
            battery_efficiency_knots=self.battery.efficiency_knots,
            battery_power_knots=self.battery.power_knots,
            deficit_edges_kwh=self.deficit_edges_kwh,
        )

    @classmethod
    def load(cls, path: Path) -> SdpPolicy:
        with np.load(path) as data:
            battery = BatteryModel(
                float(data["battery_capacity_kwh"]),
                float(data["battery_power_kw"]),
                float(data["battery_efficiency"]),
                np.array(data["battery_efficiency_knots"]),
                np.array(data["battery_power_knots"]),
            )
            return cls(
                np.array(data["next_deficit_kwh"]),
                np.array(data["hour_weight"]),
                np.array(data["value"]),
                battery,
                np.array(data["deficit_edges_kwh"]),
            )


def fit(
    now_obs: NDArray[np.floating],
    next_obs: NDArray[np.floating],
    spec: BatterySpec,
    days: int = DAYS,
    *,
    deficit_edges_kwh: FloatArray = DEFICIT_EDGES_KWH,
    quantiles: int = QUANTILES,
) -> SdpPolicy:
    """Fit the policy on observation pairs (``now_obs[i]`` followed by ``next_obs[i]``, [N, 28]).

    ``deficit_edges_kwh`` and ``quantiles`` describe the chain (module docstring); the defaults
    are the ones `research/training/sdp/` measured.

    Raises:
        ValueError: for pairs that do not cover every clock hour ``MIN_SAMPLES`` times, a set
            with no import to weigh, or a value it reads that is not finite.
    """
    read = [_HOUR, _LOAD, _SOLAR, _PRICE, _CARBON]
    if not (np.isfinite(now_obs[:, read]).all() and np.isfinite(next_obs[:, read]).all()):
        raise ValueError("the observations' hour, load, PV, price and carbon must be finite")
    hour = clock_hour(now_obs)
    edges = np.asarray(deficit_edges_kwh, dtype=np.float64)
    if edges.ndim != 1 or np.any(np.diff(edges) <= 0.0) or quantiles < 1:
        raise ValueError("deficit_edges_kwh must increase strictly and quantiles be >= 1")
    deficit_bin = _bin(_deficit_kwh(now_obs), edges)
    following = _deficit_kwh(next_obs)
    counts = np.bincount(hour, minlength=24)
    if counts.min() < MIN_SAMPLES:
        raise ValueError(
            f"every clock hour needs {MIN_SAMPLES} observation pairs; the fewest is {counts.min()}"
        )
    imported = np.maximum(following, 0.0)
    price = next_obs[:, _PRICE].astype(np.float64)
    carbon = next_obs[:, _CARBON].astype(np.float64)
    price_total, carbon_total = float(np.sum(price * imported)), float(np.sum(carbon * imported))
    if price_total <= 0.0 or carbon_total <= 0.0:
        raise ValueError("the observations import nothing: there is no cost to weigh")
    row_weight = 0.5 * (price / price_total + carbon / carbon_total)
    hour_weight = np.array([row_weight[hour == h].mean() for h in range(24)])
    hour_weight /= hour_weight.mean()

    bins = len(edges) + 1
    levels = (np.arange(quantiles) + 0.5) / quantiles
    next_deficit = np.empty((24, bins, quantiles))
    for h in range(24):
        for b in range(bins):
            for cell in ((hour == h) & (deficit_bin == b), deficit_bin == b, hour == h):
                if np.count_nonzero(cell) >= MIN_SAMPLES:
                    break
            next_deficit[h, b] = np.quantile(following[cell], levels)

    battery = BatteryModel.from_spec(spec)
    unsolved = np.zeros((24, bins, STORED_GRID_POINTS))
    policy = SdpPolicy(next_deficit, hour_weight, unsolved, battery, edges)
    return SdpPolicy(next_deficit, hour_weight, _value_iteration(policy, days), battery, edges)


def _value_iteration(policy: SdpPolicy, days: int) -> FloatArray:
    """V_h(bin, s) after ``days`` days of backward induction from V = 0 (module docstring).

    Each state weighs the requests the policy weighs (`SdpPolicy.candidates_kwh`). The next
    row's expected import does not depend on V, so it is computed once per hour.
    """
    stored = policy.stored_grid_kwh
    step_kwh = stored[1] - stored[0]
    immediate, following_bins, after = [], [], []
    for h in range(24):
        following = policy.next_deficit_kwh[h]  # [bins, M]
        requests = policy.candidates_kwh(following)[:, None, :]  # [bins, 1, A]
        stored_after, balance = policy.battery.step(stored[None, :, None], requests)  # [bins, S, A]
        imported = np.maximum(following[:, :, None, None] + balance[:, None], 0.0).mean(axis=1)
        immediate.append(policy.hour_weight[h] * imported)
        following_bins.append(_bin(following, policy.deficit_edges_kwh))
        after.append(stored_after)
    value = np.zeros_like(policy.value)
    for _ in range(days):
        for h in reversed(range(24)):
            next_value = value[(h + 1) % 24][following_bins[h]].mean(axis=1)  # [bins, S]
            shape = after[h].shape
            future = interp_on_grid(
                np.broadcast_to(next_value[:, None, :], (shape[0], shape[1], len(stored))),
                after[h],
                step_kwh,
            )
            value[h] = (immediate[h] + future).min(axis=-1)
        value -= value[0].min()  # only differences matter; keep the numbers bounded
    return value


def observation_pairs(
    buildings: Sequence[int], split: str
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Every (observation, next observation) of ``buildings`` over ``split``, without a battery.

    Load, PV, price and carbon do not depend on the actions, so a no-battery rollout shows them.
    """
    env = VecBatteryEnv(list(buildings), split)
    seen: list[NDArray[np.float64]] = []

    def record(obs: NDArray[np.floating]) -> FloatArray:
        seen.append(np.array(obs, dtype=np.float64))
        return np.zeros(len(obs))

    run_policy(env, record)
    rows = np.stack(seen)  # [T, E, 28]
    return rows[:-1].reshape(-1, rows.shape[-1]), rows[1:].reshape(-1, rows.shape[-1])


HISTORY_FIELDS = (
    "hour",
    "non_shiftable_load",
    "solar_generation",
    "electricity_pricing",
    "carbon_intensity",
)
"""The observations `fit` reads: what a home's own history must record, hour by hour."""


def history_pairs(
    observations: NDArray[np.floating],
) -> tuple[NDArray[np.float64], NDArray[np.float64], int]:
    """The (observation, next observation) pairs of one home's hourly history ``[T, 28]``.

    Row i pairs with row i + 1 only when the latter is the next clock hour (CityLearn's hour
    1–24: ``hour % 24 + 1``) and both rows' :data:`HISTORY_FIELDS` are finite, so a gap in the
    record (a missing hour, a meter outage written as NaN) drops the pairs across it instead of
    teaching the chain a transition that never happened.

    Returns:
        ``now``, ``next`` (``[P, 28]`` float64) and the number of pairs dropped.
    """
    rows = np.asarray(observations, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != len(OBSERVATION_NAMES):
        raise ValueError(f"a history is [hours, {len(OBSERVATION_NAMES)}], got {rows.shape}")
    read = [OBSERVATION_NAMES.index(name) for name in HISTORY_FIELDS]
    finite = np.all(np.isfinite(rows[:, read]), axis=1)
    hour = rows[:, _HOUR]
    with np.errstate(invalid="ignore"):
        follows: NDArray[np.bool_] = np.equal(rows[1:, _HOUR], np.mod(hour[:-1], 24.0) + 1.0)
    keep = follows & finite[:-1] & finite[1:]
    return rows[:-1][keep], rows[1:][keep], int(len(keep) - keep.sum())


def scaled_pairs(
    now_obs: NDArray[np.floating],
    next_obs: NDArray[np.floating],
    scales: Sequence[float] = SIZE_SCALES,
) -> tuple[FloatArray, FloatArray]:
    """The pairs again for every (load factor, PV factor) in ``scales`` × ``scales``: the same
    hours in a home whose load and PV are that many times larger (price, carbon and the clock
    unchanged). ``(1.0,)`` gives the pairs themselves."""
    if not scales or not all(0.0 < s < float("inf") for s in scales):
        raise ValueError(f"scales must be finite and > 0, got {scales!r}")
    now_parts: list[FloatArray] = []
    next_parts: list[FloatArray] = []
    for load_scale in scales:
        for pv_scale in scales:
            for rows, parts in ((now_obs, now_parts), (next_obs, next_parts)):
                copy = np.array(rows, dtype=np.float64)
                copy[:, _LOAD] *= load_scale
                copy[:, _SOLAR] *= pv_scale
                parts.append(copy)
    return np.concatenate(now_parts), np.concatenate(next_parts)


def fit_on(
    buildings: Sequence[int],
    split: str = "train",
    days: int = DAYS,
    *,
    deficit_edges_kwh: FloatArray = DEFICIT_EDGES_KWH,
    quantiles: int = QUANTILES,
    spec: BatterySpec | None = None,
    size_scales: Sequence[float] = SIZE_SCALES,
) -> SdpPolicy:
    """`fit` on the observations of ``buildings`` over ``split`` and their size copies
    (`scaled_pairs`; ``size_scales=(1.0,)`` for none), for ``spec`` (default: their shared 2022
    battery)."""
    now_obs, next_obs = scaled_pairs(*observation_pairs(buildings, split), size_scales)
    spec = spec or load_building(buildings[0]).battery
    return fit(
        now_obs, next_obs, spec, days, deficit_edges_kwh=deficit_edges_kwh, quantiles=quantiles
    )


@functools.cache
def default_policy(capacity_kwh: float | None = None, power_kw: float | None = None) -> SdpPolicy:
    """The policy fitted on ``DEFAULT_FIT_BUILDINGS`` over the train split, once per process and
    battery (seconds): what ``chorus simulate --policy sdp`` and the controller's
    ``blend_rule="sdp"`` use.

    ``capacity_kwh`` / ``power_kw`` plan for another battery than the 2022 one (6.4 kWh, 5 kW;
    its curves are kept): the homes' loads and PV stay those of the fitted buildings.
    """
    spec = load_building(DEFAULT_FIT_BUILDINGS[0]).battery
    spec = replace(
        spec,
        capacity_kwh=spec.capacity_kwh if capacity_kwh is None else capacity_kwh,
        nominal_power_kw=spec.nominal_power_kw if power_kw is None else power_kw,
    )
    return fit_on(DEFAULT_FIT_BUILDINGS, "train", spec=spec)
