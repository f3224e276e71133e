"""A world's home as a home-contract home (issue #29): its profile and the readings it publishes.

`world_reading` is what a home of a `clients.sim.worlds.World` would send on the home contract
(docs/design.md §5.8) and nothing more: the timestamp, load, PV, SoC (a fraction), the hour's import
price and the import prices known then for the hour acted on and after (`known_ahead`: today's,
and tomorrow's from 13:00, the latest known day repeated to 48 h), and, in a world with an export
credit, the same of the export prices. `world_profile` is the profile of the world's battery.
`clients.home.simulated.SimulatedHome` publishes these readings over MQTT; in-process references
(`tools/world_zoo.py`, the tests) build the request's context from the same readings with
`clients.home.profile.home_context`, so both paths plan with the same numbers.

It imports no MQTT client: the data year's timestamps live here (row r of CityLearn 2022 ends at
`FIRST_ROW_END` + r h, a fixed UTC−8 offset; the data are Californian).
"""

from __future__ import annotations

from datetime import datetime, timedelta, timezone
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bundles.planning import next_clock_hour
from clients.home.profile import MAX_AHEAD_HOURS, HomeProfile, profile_from_dict
from clients.sim.citylearn_data import OBSERVATION_NAMES, BatterySpec
from clients.sim.vec_env import VecBatteryEnv
from clients.sim.worlds import World, known_ahead

DATA_TIMEZONE = timezone(timedelta(hours=-8))
FIRST_ROW_END = datetime(2022, 8, 1, tzinfo=DATA_TIMEZONE)
"""End of data row 0 (the hour 2022-07-31 23:00–24:00)."""
_HOUR = OBSERVATION_NAMES.index("hour")
_LOAD = OBSERVATION_NAMES.index("non_shiftable_load")
_PV = OBSERVATION_NAMES.index("solar_generation")
_SOC = OBSERVATION_NAMES.index("electrical_storage_soc")


def row_timestamp(data_row: int) -> datetime:
    """The end of data-year row `data_row` (see the module docstring)."""
    return FIRST_ROW_END + timedelta(hours=int(data_row))


def world_profile(world: World) -> HomeProfile:
    """The home-contract profile of `world`'s battery (`spec_profile`)."""
    return spec_profile(world.battery.spec())


def spec_profile(spec: BatterySpec) -> HomeProfile:
    """The home-contract profile of a simulated battery: its capacity, its power both ways and
    its nominal efficiency (round trip, flat), SoC as a fraction, no tariff (readings send
    prices)."""
    return profile_from_dict(
        {
            "capacity_kwh": spec.capacity_kwh,
            "charge_power_kw": spec.nominal_power_kw,
            "discharge_power_kw": spec.nominal_power_kw,
            "efficiency": spec.efficiency,
        }
    )


def world_reading(
    observation: NDArray[np.floating],
    data_row: int,
    t: int,
    import_per_kwh: NDArray[np.float64],
    export_per_kwh: NDArray[np.float64] | None,
) -> dict[str, Any]:
    """The required-only reading of a world's home for its observation of episode row `t`
    (data row `data_row`), with the episode's prices (`VecBatteryEnv.import_per_kwh[:, e]`;
    `export_per_kwh` None: the world pays no export credit).

    The reading describes row t; the action acts on row t + 1, whose clock hour is the one after
    the observed ``hour``, so ``price_ahead_per_kwh[0]`` is row t + 1's price.
    """
    clock = int(next_clock_hour(np.asarray([observation[_HOUR]], np.float64))[0])
    reading: dict[str, Any] = {
        "timestamp": row_timestamp(data_row).isoformat(),
        "load_kwh": float(observation[_LOAD]),
        "pv_kwh": float(observation[_PV]),
        "soc": float(observation[_SOC]),
        "price_per_kwh": float(import_per_kwh[t]),
        "price_ahead_per_kwh": known_ahead(import_per_kwh, t + 1, clock, MAX_AHEAD_HOURS).tolist(),
    }
    if export_per_kwh is not None:
        reading["export_price_per_kwh"] = float(export_per_kwh[t])
        ahead = known_ahead(export_per_kwh, t + 1, clock, MAX_AHEAD_HOURS)
        reading["export_ahead_per_kwh"] = ahead.tolist()
    return reading


def env_readings(env: VecBatteryEnv, obs: NDArray[np.floating]) -> list[dict[str, Any]]:
    """Each home's `world_reading` for `env`'s latest observations `obs` (row ``env.t``), an
    export credit sent where the env pays one."""
    t, exports = env.t, env.export_per_kwh
    credit = np.any(exports != 0.0, axis=0)
    return [
        world_reading(
            obs[e],
            int(env.data_rows[t]),
            t,
            env.import_per_kwh[:, e],
            exports[:, e] if credit[e] else None,
        )
        for e in range(len(obs))
    ]
