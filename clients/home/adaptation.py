r"""Per-home adaptation of the price planner from the home's own past (issue #29, item 4).

The served price planner (`bundles.planning.PricePlanner`) plans every home with one deficit
chain: the next hour's deficit y = load − PV given the clock hour and the observed deficit's bin,
fitted on fold 1's sources. A home's own past says how big its deficit is. This module fits one
number per home, a **deficit scale** s, and turns it into what the request carries, so the
server keeps no per-home state.

**Why a scale travels as a battery.** The planner's problem for a home whose deficit is s times
the chain's (quantiles s·q, bin edges s·e) with battery (C, P) is the chain's problem with battery
(C/s, P/s) and the deficit observed divided by s: every energy of the plan (grid, requests,
balances, expected import, terminal value) is then divided by s, the costs are prices × energies
so the argmin is the same, and the action is a fraction of the capacity, unchanged. Reserve and
efficiency are fractions and stay; the flat efficiency curve is a function of |e|/P and the
power curve of SoC, both scale-free. So the home's request carries ``battery`` = (C/s, P/s, the
same reserve and efficiency) and an observation whose load and PV are divided by s
(`scaled_battery`, `ScaleFit.observed_kwh`); `tests/clients/home/test_adaptation.py` checks the
equivalence against `bundles.planning` itself. It is exact only up to the planner's tie
tolerance (an absolute 1e-9 beside the relative one) and float rounding: bit for bit when s is a
power of two.

**The fit** (`fit_scale`): of the quantised scales 2^(k / ``SCALES_PER_OCTAVE``) within
``OCTAVES`` of 1 (½ … 2), the one under which the scaled chain predicts the home's own next-hour
deficits best: the lowest mean pinball (quantile) loss of y against s·q[h, bin(D/s)] over the
pairs of consecutive hours in the last ``WINDOW_DAYS`` of history, the one nearest 1 of equal
losses. A home with fewer than ``MIN_HISTORY_DAYS`` × 24 such pairs gets s = 1 exactly: the
zero-shot battery. Quantised, so a fleet of homes with one profile battery sends at most
2·SCALES_PER_OCTAVE·OCTAVES + 1 distinct batteries and the server's per-battery table cache
stays useful.

**When**: `adapted_battery` is what the bridge calls, at each refit of its schedule (monthly in
research/worlds/adaptation.md), on `clients.home.store.HomeStore.history` — the readings it has
answered, so an hour enters the fit only after it was acted on.

Pure numpy, no I/O.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bundles.planning import BatteryModel, DeficitChain, HomeBattery
from clients.home.features import ONE_HOUR, ReadingError, reading_hour
from clients.home.profile import HomeProfile, home_columns

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

SCALES_PER_OCTAVE = 4
"""Quantised scales per doubling: neighbours 2^(1/4) = 19 % apart."""
OCTAVES = 1
"""Doublings on each side of 1: s ∈ {2^(k/4), |k| ≤ 4} = ½ … 2."""
WINDOW_DAYS = 28
"""Days of the newest history a fit reads. Chosen on fold 1's sources' train split, each source
with the chain of the other four, scored Oct–Dec (research/worlds/adaptation.md): 28 days beat
56 in both worlds tried (80.33 against 80.64 % in citylearn2022, 77.23 against 77.38 % in
dynamic_noexp_6.4kwh; zero-shot 80.96 and 77.58 %)."""
MIN_HISTORY_DAYS = 14
"""Days of consecutive-hour pairs below which a home is not adapted (s = 1)."""


def scale_grid(per_octave: int = SCALES_PER_OCTAVE, octaves: int = OCTAVES) -> FloatArray:
    """The quantised scales, ascending: 2^(k / per_octave) for |k| ≤ per_octave × octaves
    (whole octaves are exact powers of two)."""
    if per_octave < 1 or octaves < 0:
        raise ValueError(f"per_octave must be >= 1 and octaves >= 0, got {per_octave}, {octaves}")
    steps = per_octave * octaves
    result: FloatArray = 2.0 ** (np.arange(-steps, steps + 1, dtype=np.float64) / per_octave)
    return result


def pinball_losses(
    hour: IntArray,
    deficit_kwh: FloatArray,
    following_kwh: FloatArray,
    chain: DeficitChain,
    scales: FloatArray,
) -> FloatArray:
    """[K]: the mean pinball loss (kWh) of each scaled chain on the pairs (hour acted on,
    deficit observed, deficit that followed), the chain's quantile levels (m + ½)/M."""
    quantiles = chain.next_deficit_kwh
    levels = (np.arange(quantiles.shape[2]) + 0.5) / quantiles.shape[2]  # [M]
    losses = np.empty(len(scales))
    for k, scale in enumerate(scales):
        predicted = scale * quantiles[hour, chain.bin(deficit_kwh / scale)]  # [P, M]
        error = following_kwh[:, None] - predicted
        losses[k] = float(np.mean(error * (levels - (error < 0.0))))
    return losses


def fit_scale(
    hour: IntArray,
    deficit_kwh: FloatArray,
    follows: BoolArray,
    chain: DeficitChain,
    *,
    window_days: int = WINDOW_DAYS,
    min_history_days: int = MIN_HISTORY_DAYS,
    scales: FloatArray | None = None,
) -> float:
    """The home's deficit scale from its hourly history (module docstring, "the fit").

    Args:
        hour: [N] the clock hour (0–23) each row's action acted on (the hour after the row's).
        deficit_kwh: [N] each row's load − PV.
        follows: [N − 1] whether row i + 1 is the hour right after row i (a gap breaks a pair).
        chain: the served planner's chain.
        window_days: only pairs among the newest ``window_days`` × 24 rows count.
        min_history_days: fewer pairs than this × 24: 1.0 (no adaptation).
        scales: the candidates (default `scale_grid()`); must contain 1.

    Raises:
        ValueError: for inputs of mismatched lengths or non-finite deficits.
    """
    grid = scale_grid() if scales is None else np.asarray(scales, dtype=np.float64)
    if not np.any(grid == 1.0):
        raise ValueError("the candidate scales must contain 1 (no adaptation)")
    deficit = np.asarray(deficit_kwh, dtype=np.float64)
    clock = np.asarray(hour, dtype=np.int64)
    linked = np.asarray(follows, dtype=bool)
    if clock.shape != deficit.shape or linked.shape != (max(len(deficit) - 1, 0),):
        raise ValueError("hour and deficit_kwh need N values and follows N − 1")
    if not np.isfinite(deficit).all():
        raise ValueError("a deficit of the history is not finite")
    pairs = window_pairs(linked, window_days)
    if len(pairs) < min_history_days * 24:
        return 1.0
    losses = pinball_losses(clock[pairs], deficit[pairs], deficit[pairs + 1], chain, grid)
    best = losses.min()
    tied = losses <= best + 1e-12 * (1.0 + abs(best))
    return float(grid[np.argmin(np.where(tied, np.abs(np.log(grid)), np.inf))])


def window_pairs(follows: BoolArray, window_days: int = WINDOW_DAYS) -> IntArray:
    """Indices i of the pairs (row i, row i + 1) among the newest ``window_days`` × 24 rows."""
    linked = np.asarray(follows, dtype=bool)
    first = max(len(linked) + 1 - window_days * 24, 0)
    result: IntArray = first + np.flatnonzero(linked[first:])
    return result


def scaled_battery(battery: HomeBattery, scale: float) -> HomeBattery:
    """The battery to plan a home whose deficit is ``scale`` times the chain's with: capacity
    and powers divided by ``scale``; reserve and efficiency (fractions) unchanged."""
    if not (np.isfinite(scale) and scale > 0.0):
        raise ValueError(f"a deficit scale must be finite and > 0, got {scale}")
    if scale == 1.0:
        return battery  # exactly the zero-shot battery (and its cached tables)
    discharge = None if battery.discharge_kw is None else battery.discharge_kw / scale
    return replace(
        battery,
        capacity_kwh=battery.capacity_kwh / scale,
        charge_kw=battery.charge_kw / scale,
        discharge_kw=discharge,
    )


def scaled_model(battery: BatteryModel, scale: float) -> BatteryModel:
    """`scaled_battery` for a planner's `BatteryModel` (a simulated world's battery, with
    CityLearn's curves: their abscissae |e|/P and s/C are fractions, so the knots stay)."""
    if not (np.isfinite(scale) and scale > 0.0):
        raise ValueError(f"a deficit scale must be finite and > 0, got {scale}")
    discharge = battery.discharge_power_kw
    return replace(
        battery,
        capacity_kwh=battery.capacity_kwh / scale,
        power_kw=battery.power_kw / scale,
        discharge_power_kw=None if discharge is None else discharge / scale,
        reserve_kwh=battery.reserve_kwh / scale,
    )


@dataclass(frozen=True)
class ScaleFit:
    """A home's adaptation: its scale and the battery its requests carry."""

    scale: float
    """1.0: not adapted (too little history)."""
    battery: HomeBattery
    """The request's ``context.battery``."""
    pairs: int
    """Consecutive-hour pairs of the window the fit read."""

    def observed_kwh(self, energy_kwh: float) -> float:
        """An energy of the observation (load, PV) as the adapted request sends it."""
        return energy_kwh / self.scale

    def context_battery(self) -> dict[str, float]:
        """The battery as a request's ``context.battery`` object (docs/design.md §3)."""
        battery = self.battery
        discharge = battery.charge_kw if battery.discharge_kw is None else battery.discharge_kw
        return {
            "capacity_kwh": battery.capacity_kwh,
            "charge_kw": battery.charge_kw,
            "discharge_kw": discharge,
            "reserve_soc": battery.reserve_soc,
            "efficiency": battery.efficiency,
        }


def history_series(
    history: Sequence[tuple[datetime, Any]], profile: HomeProfile, now: datetime
) -> tuple[IntArray, FloatArray, BoolArray]:
    """(hour acted on [N], load − PV [N], follows [N − 1]) of the store's readings before
    ``now``, oldest first; a reading that cannot be read (it was answered, so only a hand edit
    or an older contract) is left out, which breaks the pairs across it."""
    ends: list[datetime] = []
    hours: list[int] = []
    deficits: list[float] = []
    for stored_at, reading in history:
        if stored_at >= now or not isinstance(reading, Mapping):
            continue
        try:
            end, _, start = reading_hour(reading, (), profile.zone)
            columns = home_columns(reading, profile, start)
            deficit = float(columns["load_kwh"]) - float(columns["pv_kwh"])
        except (ReadingError, KeyError, TypeError, ValueError):
            continue
        if not np.isfinite(deficit):
            continue
        ends.append(end.astimezone(UTC))
        hours.append((start.hour + 1) % 24)  # the hour the action acted on starts at `end`
        deficits.append(deficit)
    follows = np.array([b - a == ONE_HOUR for a, b in itertools.pairwise(ends)], bool)
    return np.array(hours, np.int64), np.array(deficits, np.float64), follows


def planner_battery(profile: HomeProfile) -> HomeBattery:
    """The profile's battery as the price planner reads it (a request's ``context.battery``
    before adaptation): both power limits, the reserve and the round-trip efficiency."""
    return HomeBattery(
        capacity_kwh=profile.capacity_kwh,
        charge_kw=profile.charge_power_kw,
        discharge_kw=profile.discharge_power_kw,
        reserve_soc=profile.reserve_soc,
        efficiency=profile.efficiency,
    )


def adapted_battery(
    history: Sequence[tuple[datetime, Any]],
    profile_battery: HomeBattery,
    chain: DeficitChain,
    profile: HomeProfile,
    now: datetime,
) -> ScaleFit:
    """What the bridge calls at a refit: the home's scale from its own answered readings
    (`clients.home.store.HomeStore.history`) before ``now`` and the battery its requests carry.

    ``profile_battery`` is the home's battery as the planner reads it (`planner_battery`);
    ``chain`` the served bundle's (`bundles.planning.PlannerFile.chain`).
    """
    hour, deficit, follows = history_series(history, profile, now)
    scale = fit_scale(hour, deficit, follows, chain)
    pairs = len(window_pairs(follows))
    return ScaleFit(scale, scaled_battery(profile_battery, scale), pairs)
