"""The world table with the embedded default bundle served in-process (issue #29, item 5).

    PYTHONPATH=. .venv/bin/python tools/world_zoo.py [--worlds A,B] [--fold 1] [--no-mpc]

`clients.sim.zoo` with two more columns. ``price_planner``: `clients.sim.price_planner` alone,
planning with the world's own import and export prices as a day-ahead home knows them
(`clients.sim.worlds.known_ahead`: through today, and tomorrow from 13:00) for the world's
battery, with the deficit chain of the default's planner (`clients.sim.sdp.default_policy`: fold
1's sources and their size copies). It plans on prices only; in `citylearn2022`, where carbon
counts too, it ignores carbon. ``default``: ``service/models/default`` as a client of the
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
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from clients.sim import zoo
from clients.sim.baselines import BatchPolicy, clock_hour
from clients.sim.citylearn_data import OBSERVATION_NAMES
from clients.sim.price_planner import HORIZON_HOURS, DeficitChain, PricePlanner
from clients.sim.sdp import BatteryModel, default_policy
from clients.sim.vec_env import VecBatteryEnv
from clients.sim.worlds import known_ahead
from trainer.evaluation import served_policy

_LOAD = OBSERVATION_NAMES.index("non_shiftable_load")
_SOLAR = OBSERVATION_NAMES.index("solar_generation")
_SOC = OBSERVATION_NAMES.index("electrical_storage_soc")
PLANNER_VERSION = "1"
"""Part of the price planner column's cache key: bump when the planner or its inputs change."""

DEFAULT = Path("service/models/default")


def _default(env: VecBatteryEnv) -> BatchPolicy:
    return served_policy(DEFAULT)[1]


def _price_planner(env: VecBatteryEnv) -> BatchPolicy:
    """The price planner for `env`'s battery (a world gives every home one) and tariff."""
    if len({(b.capacity_kwh, b.nominal_power_kw) for b in env.batteries}) != 1:
        raise ValueError("the price planner column needs one battery for every home")
    planner = PricePlanner(
        DeficitChain.from_policy(default_policy()), BatteryModel.from_spec(env.batteries[0])
    )
    imports, exports = env.import_per_kwh, env.export_per_kwh

    def policy(obs: NDArray[np.floating]) -> NDArray[np.float64]:
        hour = clock_hour(obs)
        row = env.t + 1  # the row the action acts on
        ahead = [
            np.stack(
                [known_ahead(p[:, e], row, int(hour[e]), HORIZON_HOURS) for e in range(len(obs))]
            )
            for p in (imports, exports)
        ]
        deficit = obs[:, _LOAD].astype(np.float64) - obs[:, _SOLAR].astype(np.float64)
        stored = np.clip(obs[:, _SOC].astype(np.float64), 0.0, 1.0) * planner.battery.capacity_kwh
        return planner.act(hour, deficit, stored, ahead[0], ahead[1])

    return policy


def main() -> int:
    manifest = (DEFAULT / "manifest.json").read_bytes()
    version = hashlib.sha256(manifest).hexdigest()[:16]
    return zoo.main(
        sys.argv[1:],
        extra={"default": (_default, version), "price_planner": (_price_planner, PLANNER_VERSION)},
    )


if __name__ == "__main__":
    sys.exit(main())
