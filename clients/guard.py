"""The discharge guard: never discharge more than the house is short of (issue #14.3).

Why. The default ensemble discharges more than a target house uses, and the grid takes the rest:
on fold 1's building 7 (PV ≥ load over the test split, low and spiky load) 775 kWh of discharged
energy were exported, bought at midday and given away in the evening (research/diagnosis). A
discharge sized for the source buildings' evening loads overshoots a smaller house.

What. For each row, with the observed row's non-shiftable load d and PV generation g (both kWh over
the hour, read from the observation by their CityLearn names, `LOAD_NAME` and `SOLAR_NAME`), the
shortfall max(d − g, 0) kWh is a persistence forecast of the next hour's deficit, the hour the
action acts on. The guard lets a discharge take at most ``share`` of it:

    a' = max(a, −share · max(d − g, 0) / C)

Sign and units as CityLearn's electrical_storage: a is a fraction of the nominal capacity C
(kWh) to charge per hour, a < 0 discharges; a request of a·C kWh. Charging (a ≥ 0) is untouched,
so is a discharge smaller than the allowance. C is the simulator's battery capacity,
`clients.sim.baselines.CAPACITY_KWH` (6.4 kWh, every 2022 building's `BatterySpec.capacity_kwh`;
a test checks it against the schema); a real home passes its own.

``share`` (the allowed fraction of the shortfall) is the guard's one parameter; 1.0 was chosen on
fold 1's source buildings' train split (tools/diagnose_buildings.py). ``share = inf`` means no
guard (so one vectorised run can compare guarded and unguarded copies); 0 forbids discharging. A
row whose load or PV is not finite has no known shortfall and keeps its action (NaN-ignoring
``fmax``): the guard never turns a finite action into a NaN.

`clients.controller.BatteryController` applies it (ControllerConfig.discharge_guard) and the
diagnosis uses the same function, so a served and an in-process guarded run agree bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from clients.sim.baselines import CAPACITY_KWH
from clients.sim.citylearn_data import OBSERVATION_NAMES

FloatArray = NDArray[np.float64]

LOAD_NAME = "non_shiftable_load"
"""Observation field of the house's demand d over the observed hour (kWh)."""
SOLAR_NAME = "solar_generation"
"""Observation field of the PV generation g over the observed hour (kWh)."""


def shortfall_kwh(observations: ArrayLike, names: Sequence[str] = OBSERVATION_NAMES) -> FloatArray:
    """The observed rows' shortfall max(d − g, 0) in kWh ``[E]`` (NaN where d or g is not finite).

    Args:
        observations: ``[E, len(names)]`` observation rows.
        names: the observation's field names (CityLearn's 28 by default).

    Raises:
        ValueError: ``names`` lacks the load or PV field, or the rows are not ``len(names)`` wide.
    """
    rows = np.atleast_2d(np.asarray(observations, dtype=np.float64))
    missing = [n for n in (LOAD_NAME, SOLAR_NAME) if n not in names]
    if missing:
        raise ValueError(f"the discharge guard reads {', '.join(missing)}; not in the observation")
    if rows.ndim != 2 or rows.shape[1] != len(names):
        raise ValueError(
            f"the discharge guard needs observations of {len(names)} values, got shape {rows.shape}"
        )
    net_kwh = rows[:, names.index(LOAD_NAME)] - rows[:, names.index(SOLAR_NAME)]
    result: FloatArray = np.where(np.isfinite(net_kwh), np.maximum(net_kwh, 0.0), np.nan)
    return result


def discharge_guard(
    actions: ArrayLike,
    observations: ArrayLike,
    share: ArrayLike,
    *,
    capacity_kwh: float = CAPACITY_KWH,
    names: Sequence[str] = OBSERVATION_NAMES,
) -> FloatArray:
    """Bound each discharge by ``share`` of its row's shortfall: max(a, −share·max(d − g, 0)/C).

    Args:
        actions: ``[E]`` or ``[E, 1]`` battery actions, fractions of the capacity per hour.
        observations: ``[E, len(names)]`` the rows the actions answer.
        share: allowed fraction of the shortfall, ≥ 0, a scalar or one per row ``[E]``; inf: no
            guard.
        capacity_kwh: the battery's nominal capacity C.
        names: the observation's field names.

    Returns:
        The guarded actions, float64, in the shape of ``actions``.

    Raises:
        ValueError: a negative or NaN share, a capacity ≤ 0, not one action per row, or
            observations the guard cannot read.
    """
    action = np.asarray(actions, dtype=np.float64)
    allowed = np.asarray(share, dtype=np.float64)
    if np.any(np.isnan(allowed)) or np.any(allowed < 0.0):
        raise ValueError(f"discharge guard share must be >= 0 (inf: no guard), got {share!r}")
    if not capacity_kwh > 0.0:
        raise ValueError(f"battery capacity must be > 0 kWh, got {capacity_kwh!r}")
    shortfall = shortfall_kwh(observations, names)
    if action.size != len(shortfall):
        raise ValueError(
            f"the discharge guard bounds one battery action per row: {action.shape} actions "
            f"for {len(shortfall)} rows"
        )
    # inf · 0 would be NaN: an unbounded share is no limit whatever the shortfall.
    unbounded = np.broadcast_to(np.isinf(allowed), shortfall.shape)
    finite_share = np.where(np.isinf(allowed), 0.0, allowed)
    limit = np.where(unbounded, -np.inf, -finite_share * shortfall / capacity_kwh)
    guarded: FloatArray = np.fmax(action.reshape(-1), limit).reshape(action.shape)
    return guarded
