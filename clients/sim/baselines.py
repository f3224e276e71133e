"""Rule-based battery controllers: ``policy(obs [E, 28]) -> action [E]`` (fractions of capacity).

Hour convention. The observation describes the row just simulated; CityLearn's ``hour`` of a row
is 1..24 and a row of hour h covers the clock hour (h − 1):00–h:00 (hour 24 closes the day: the day
type changes between hour 24 and hour 1). The action chosen on observing hour h acts on the next
row, i.e. on the clock hour h:00–(h + 1):00. So "charge from 9:00 to 12:00" means: charge when the
observed hour is 9, 10 or 11.

* `noop` — never uses the battery (the normalising baseline, score 1.0).
* `rbc_tou` — the paper's RBC_ToU (§5): charge at 2 kW from 9:00 to 12:00 (observed hour 9..11);
  discharge at 2 kW from 18:00 to 09:00 (observed hour 18..24 or 1..8) while SoC ≥ 25 %; idle
  otherwise. 2 kW is 2/6.4 = 31.25 % of the capacity per hour.
* `rbc_chorus` — our hand-crafted rule, see `rbc_chorus`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from bundles.planning import next_clock_hour
from clients.sim.citylearn_data import OBSERVATION_NAMES

BatchPolicy = Callable[[NDArray[np.floating]], NDArray[np.float64]]
"""A rule over many environments at once: ``policy(obs [E, 28]) -> action [E]``."""

CAPACITY_KWH = 6.4
"""Battery capacity of every 2022 building (schema.json), to turn kWh into action fractions."""
TOU_POWER_FRACTION = 2.0 / CAPACITY_KWH
TOU_MIN_DISCHARGE_SOC = 0.25

PEAK_START_HOUR = 15
"""rbc_chorus: first clock hour at which the stored energy is spent."""
MORNING_HOUR = 7
"""rbc_chorus: clock hour from which the remaining charge is held for the next peak."""
DISCHARGE_SHARE = 0.9
"""rbc_chorus: fraction of the forecast deficit to discharge."""

_HOUR = OBSERVATION_NAMES.index("hour")
_SOC = OBSERVATION_NAMES.index("electrical_storage_soc")
_LOAD = OBSERVATION_NAMES.index("non_shiftable_load")
_SOLAR = OBSERVATION_NAMES.index("solar_generation")


def clock_hour(obs: NDArray[np.floating]) -> NDArray[np.int64]:
    """The clock hour (0..23) at which the next row starts: observed hour 24 is midnight, 0.

    That is the hour the action chosen on ``obs`` (``[..., 28]``) acts on.
    """
    return next_clock_hour(obs[..., _HOUR])


def noop(obs: NDArray[np.floating]) -> NDArray[np.float64]:
    """Never charge or discharge."""
    return np.zeros(obs.shape[0])


def rbc_tou(obs: NDArray[np.floating]) -> NDArray[np.float64]:
    """The paper's time-of-use rule (see the module docstring for the hour convention)."""
    hour = clock_hour(obs)
    charge = (hour >= 9) & (hour < 12)
    discharge = ((hour >= 18) | (hour < 9)) & (obs[:, _SOC] >= TOU_MIN_DISCHARGE_SOC)
    return np.where(charge, TOU_POWER_FRACTION, np.where(discharge, -TOU_POWER_FRACTION, 0.0))


def rbc_chorus(
    obs: NDArray[np.floating],
    peak_start_hour: int = PEAK_START_HOUR,
    morning_hour: int = MORNING_HOUR,
    discharge_share: float = DISCHARGE_SHARE,
) -> NDArray[np.float64]:
    """Store the PV surplus, spend it on the evening peak first, then on the night load.

    Using the observed row's load d and PV generation g as the forecast of the next row:

    1. PV surplus (g > d): charge exactly the surplus, g − d, so nothing is exported for free.
    2. Otherwise, from the afternoon peak on (clock 15:00; the 2022 tariff is 0.40–0.54 $/kWh for
       the rows of hours 16–20 against 0.21–0.22 otherwise) through the night until 7:00, discharge
       90 % of the deficit d − g: the house imports little, and since the next hour's load is
       unknown, holding back 10 % avoids exporting stored energy for nothing.
    3. Between 7:00 and 15:00, when PV does not cover the load, hold the charge for the peak.

    The three constants (the keyword arguments' defaults: 15:00, 7:00, 90 %) were chosen on the
    train split (Aug–Dec) only; grid charging at night (cheap and low-carbon) made the score worse
    there and is not used. Re-chosen from a grid on each fold's sources' train split alone, other
    constants win by ≤ 0.1 points there and change the fold's test cost by ≤ 0.05 points
    (``research/training/rule_blend/rule_constants.py``).
    """
    hour = clock_hour(obs)
    surplus_kwh = obs[:, _SOLAR].astype(np.float64) - obs[:, _LOAD].astype(np.float64)
    spend = (hour >= peak_start_hour) | (hour < morning_hour)
    discharge_kwh = np.where(spend, discharge_share * surplus_kwh, 0.0)
    action = np.where(surplus_kwh > 0.0, surplus_kwh, discharge_kwh)
    result: NDArray[np.float64] = action / CAPACITY_KWH
    return result


POLICIES: dict[str, BatchPolicy] = {"noop": noop, "rbc_tou": rbc_tou, "rbc_chorus": rbc_chorus}


def for_capacity(policy: BatchPolicy, capacity_kwh: float) -> BatchPolicy:
    """One of `POLICIES`, its actions fractions of a ``capacity_kwh`` battery instead of the
    2022 one's `CAPACITY_KWH`: the same kWh and kW (2 kW stays 2 kW, a 1 kWh surplus 1 kWh)."""
    if capacity_kwh == CAPACITY_KWH:
        return policy
    scale = CAPACITY_KWH / capacity_kwh

    def rescaled(obs: NDArray[np.floating]) -> NDArray[np.float64]:
        result: NDArray[np.float64] = policy(obs) * scale
        return result

    return rescaled


PRICE_RULE_CHARGE_HOURS = (0, 2, 4)
"""`price_rank_rule` candidates k: grid-charge in the last k hours, as cheap as the next one, before
the price rises enough to pay for storing (0: never charge from the grid)."""
PRICE_RULE_DISCHARGE_HOURS = (1, 6, 24)
"""`price_rank_rule` candidates m: discharge to cover the deficit when fewer than m of the next 24
hours are dearer (24: whenever there is a deficit, i.e. plain self-consumption)."""
PRICE_RULE_EFFICIENCY = 0.9
"""Round-trip efficiency a grid charge must beat: a later price p counts as a rise if 0.9·p is
above the next hour's."""


def price_rank_rule(
    obs: NDArray[np.floating],
    prices_ahead: NDArray[np.floating],
    capacity_kwh: NDArray[np.floating],
    power_kw: NDArray[np.floating],
    charge_hours: int,
    discharge_hours: int,
) -> NDArray[np.float64]:
    """A tariff-aware simple rule: charge in the cheap hours before a rise, discharge in the dear.

    ``prices_ahead [E, H]`` are the import prices of the next H rows (column 0: the row the action
    acts on), known from the tariff. With the observed row's load d and PV g as the next row's
    forecast, in order:

    1. grid charge at full power if some later price p has `PRICE_RULE_EFFICIENCY`·p above the
       next one (storing pays) and, before the first such hour, fewer than ``charge_hours`` hours
       are as cheap as the next one — the last cheap hours before the rise, so that a
       time-of-use tariff's long off-peak stretch charges just before its peak, not all night
       and through the PV hours;
    2. otherwise store the PV surplus g − d if there is one;
    3. otherwise cover the deficit d − g if fewer than ``discharge_hours`` of the H prices are
       higher than the next one (the dear hours);
    4. otherwise hold.

    ``charge_hours=0, discharge_hours=24`` is self-consumption. Returns fractions of each
    environment's ``capacity_kwh``.
    """
    prices = np.asarray(prices_ahead, dtype=np.float64)
    upcoming = prices[:, :1]
    later = prices[:, 1:]
    rises = PRICE_RULE_EFFICIENCY * later > upcoming
    first_rise = np.where(rises.any(axis=1), np.argmax(rises, axis=1), later.shape[1])
    before_rise = np.arange(later.shape[1])[None, :] < first_rise[:, None]
    as_cheap = np.sum((later <= upcoming) & before_rise, axis=1)
    grid_charge = rises.any(axis=1) & (as_cheap < charge_hours)
    dearer = np.sum(prices > upcoming, axis=1)
    surplus_kwh = obs[:, _SOLAR].astype(np.float64) - obs[:, _LOAD].astype(np.float64)
    discharge = dearer < discharge_hours
    energy_kwh = np.where(
        grid_charge,
        np.asarray(power_kw, dtype=np.float64),
        np.where(surplus_kwh > 0.0, surplus_kwh, np.where(discharge, surplus_kwh, 0.0)),
    )
    result: NDArray[np.float64] = energy_kwh / np.asarray(capacity_kwh, dtype=np.float64)
    return result


def price_rule_names() -> list[str]:
    """The `price_rank_rule` candidates as ``cheap{k}_dear{m}`` (k charge, m discharge hours)."""
    return [
        f"cheap{k}_dear{m}" for k in PRICE_RULE_CHARGE_HOURS for m in PRICE_RULE_DISCHARGE_HOURS
    ]
