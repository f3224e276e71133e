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
