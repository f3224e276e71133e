"""The world table with the embedded default bundle served in-process (issue #29, item 5).

    PYTHONPATH=. .venv/bin/python tools/world_zoo.py [--worlds A,B] [--fold 1] [--no-mpc]

`clients.sim.zoo` with two more columns. ``price_planner``: `clients.sim.price_planner` alone,
planning with the world's own import and export prices as a day-ahead home knows them
(`clients.sim.worlds.known_ahead`: through today, and tomorrow from 13:00) for the world's
battery, with the deficit chain of the default's planner (`clients.sim.sdp.default_policy`: fold
1's sources and their size copies). In `citylearn2022`, where carbon counts too, it prices carbon
at the world's `carbon_price_per_kg` (fold 1's sources' train split), the intensity ahead by
persistence (`CARBON_AHEAD`). ``default``: ``service/models/default`` as a client of the
server acts with it (`trainer.evaluation.served_policy`: the members by onnxruntime under the
manifest's strategy, blended with its ``planner.onnx``, JSON-rounded). The default reads the 28
CityLearn observations; in a world they are the home's data with the world's import price in
``electricity_pricing`` and its 6/12/24 h predictions (`clients.sim.vec_env`), and the SoC a
fraction of the world's battery. Its planner was made for the 2022 battery and tariff and its
actions are fractions of whatever battery it drives: this measures the default as it is served
today. It lives in tools/ because `clients` may not import the trainer or onnxruntime.
"""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from bundles.planning import carbon_priced
from clients.sim import zoo
from clients.sim.baselines import BatchPolicy, clock_hour
from clients.sim.citylearn_data import OBSERVATION_NAMES
from clients.sim.price_planner import HORIZON_HOURS, DeficitChain, PricePlanner
from clients.sim.sdp import BatteryModel, default_policy
from clients.sim.vec_env import VecBatteryEnv
from clients.sim.worlds import WorldEnv, known_ahead, persistence_ahead
from trainer.evaluation import served_policy

_LOAD = OBSERVATION_NAMES.index("non_shiftable_load")
_SOLAR = OBSERVATION_NAMES.index("solar_generation")
_SOC = OBSERVATION_NAMES.index("electrical_storage_soc")
PLANNER_VERSION = "2"
"""Part of the price planner column's cache key: bump when the planner or its inputs change."""

DEFAULT = Path("service/models/default")


def _default(env: VecBatteryEnv) -> BatchPolicy:
    return served_policy(DEFAULT)[1]


CARBON_AHEAD = ("persistence", "known_ahead", "none")
"""How the price planner knows the carbon intensity ahead where the world scores emissions:
``persistence`` (the column's: CityLearn observes the intensity of the hour just past and
publishes no forecast of it, `clients.sim.worlds.persistence_ahead`), ``known_ahead`` (as if the
grid published it like a day-ahead tariff, for comparison), ``none`` (carbon ignored)."""


def price_planner_factory(
    carbon_ahead: str = "persistence",
    chain: DeficitChain | None = None,
    planner_type: type[PricePlanner] = PricePlanner,
) -> Callable[[VecBatteryEnv], BatchPolicy]:
    """The price planner for an env's battery (a world gives every home one) and tariff; where
    the world scores emissions (`World.carbon_price_per_kg` > 0) it prices carbon too
    (`bundles.planning.carbon_priced`, the service's code), known as ``carbon_ahead`` says.
    ``chain``: another deficit chain than the default's (None); ``planner_type``: a candidate
    planner (`benchmarks/planner.py worlds-train`)."""
    if carbon_ahead not in CARBON_AHEAD:
        raise ValueError(f"carbon_ahead must be one of {CARBON_AHEAD}, got {carbon_ahead!r}")

    def factory(env: VecBatteryEnv) -> BatchPolicy:
        if len({(b.capacity_kwh, b.nominal_power_kw) for b in env.batteries}) != 1:
            raise ValueError("the price planner column needs one battery for every home")
        planner = planner_type(
            DeficitChain.from_policy(default_policy()) if chain is None else chain,
            BatteryModel.from_spec(env.batteries[0]),
        )
        imports, exports = env.import_per_kwh, env.export_per_kwh
        carbon_price = env.world.carbon_price_per_kg() if isinstance(env, WorldEnv) else 0.0
        carbon = None
        if carbon_ahead != "none" and carbon_price > 0.0:
            assert isinstance(env, WorldEnv)  # carbon_price > 0 only for a world's env
            carbon = env.world.carbon_per_kwh()[env.data_rows]

        def policy(obs: NDArray[np.floating]) -> NDArray[np.float64]:
            hour = clock_hour(obs)
            row = env.t + 1  # the row the action acts on
            ahead = [
                np.stack(
                    [
                        known_ahead(p[:, e], row, int(hour[e]), HORIZON_HOURS)
                        for e in range(len(obs))
                    ]
                )
                for p in (imports, exports)
            ]
            if carbon is not None:
                intensity = (
                    persistence_ahead(carbon, row, HORIZON_HOURS)
                    if carbon_ahead == "persistence"
                    else known_ahead(carbon, row, int(hour[0]), HORIZON_HOURS)
                )
                ahead[0] = carbon_priced(
                    ahead[0], np.broadcast_to(intensity, ahead[0].shape), carbon_price
                )
            deficit = obs[:, _LOAD].astype(np.float64) - obs[:, _SOLAR].astype(np.float64)
            capacity = planner.battery.capacity_kwh
            stored = np.clip(obs[:, _SOC].astype(np.float64), 0.0, 1.0) * capacity
            return planner.act(hour, deficit, stored, ahead[0], ahead[1])

        return policy

    return factory


def main() -> int:
    manifest = (DEFAULT / "manifest.json").read_bytes()
    version = hashlib.sha256(manifest).hexdigest()[:16]
    return zoo.main(
        sys.argv[1:],
        extra={
            "default": (_default, version),
            "price_planner": (price_planner_factory(), PLANNER_VERSION),
        },
    )


if __name__ == "__main__":
    sys.exit(main())
