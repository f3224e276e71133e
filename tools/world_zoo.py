"""The world table with the embedded default bundle served in-process (issue #29, item 5).

    PYTHONPATH=. .venv/bin/python tools/world_zoo.py [--worlds A,B] [--fold 1] [--no-mpc]

`clients.sim.zoo` with two more columns. ``price_planner``: `clients.sim.price_planner` alone,
planning with the world's own import and export prices as a day-ahead home knows them
(`clients.sim.worlds.known_ahead`: through today, and tomorrow from 13:00) for the world's
battery, with the deficit chain of the default's planner (`clients.sim.sdp.default_policy`: fold
1's sources and their size copies). In `citylearn2022`, where carbon counts too, it prices carbon
at the world's `carbon_price_per_kg` (fold 1's sources' train split), the intensity ahead by
persistence (`CARBON_AHEAD`); the ``home`` column's readings carry no carbon, so it does not.
``default``: ``service/models/default`` as a client of the
server acts with it (`trainer.evaluation.served_policy`: the members by onnxruntime under the
manifest's strategy, blended with its ``planner.onnx``, JSON-rounded). The default reads the 28
CityLearn observations; in a world they are the home's data with the world's import price in
``electricity_pricing`` and its 6/12/24 h predictions (`clients.sim.vec_env`), and the SoC a
fraction of the world's battery. Its planner was made for the 2022 battery and tariff and its
actions are fractions of whatever battery it drives: this measures the default as it is served
today. ``home``: ``service/models/home`` (the home default) in-process as the bridge serves it
(`home_policy`): each hour every home's required-only reading
(`clients.home.world_home.env_readings`, the prices a day-ahead home knows) and its battery's
profile (`spec_profile`) become the request's context (`clients.home.profile.home_context`), read
as the server reads it (JSON, `service.planning_runtime.parse_context`), and the bundle plans
with it (`trainer.evaluation.served_policy`); tests/clients/home/test_home_worlds_mqtt.py gets the
same actions over MQTT and HTTP. It lives in tools/ because `clients` may not import the trainer or
onnxruntime.

``home`` and ``price_planner`` share the chain and the knobs but not the battery model: the
planner column plans with the world's battery as the simulator has it (its capacity-power and
power-efficiency curves, `BatteryModel.from_spec`), the home bundle with the one a profile can
declare (a flat round-trip efficiency at every power, full power at every SoC,
`bundles.planning.flat_battery`), and serves float32 actions. `--check-home` says, per world,
how far the two columns' actions lie apart, and that ``price_planner`` planned for the profile's
flat battery gives the home column's actions.
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from bundles.manifest import read_manifest
from bundles.planning import HomeBattery, HomeContext, carbon_priced
from clients.home.profile import home_context
from clients.home.world_home import env_readings, spec_profile
from clients.sim import zoo
from clients.sim.baselines import BatchPolicy, clock_hour
from clients.sim.citylearn_data import OBSERVATION_NAMES
from clients.sim.price_planner import HORIZON_HOURS, DeficitChain, PricePlanner
from clients.sim.sdp import BatteryModel, default_policy
from clients.sim.vec_env import VecBatteryEnv
from clients.sim.worlds import WorldEnv, known_ahead, persistence_ahead
from service.planning_runtime import parse_context
from trainer.evaluation import served_policy

_LOAD = OBSERVATION_NAMES.index("non_shiftable_load")
_SOLAR = OBSERVATION_NAMES.index("solar_generation")
_SOC = OBSERVATION_NAMES.index("electrical_storage_soc")
PLANNER_VERSION = "2"
"""Part of the price planner column's cache key: bump when the planner or its inputs change."""

DEFAULT = Path("service/models/default")
HOME = Path(__file__).resolve().parents[1] / "service" / "models" / "home"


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
    battery: Callable[[VecBatteryEnv], BatteryModel] | None = None,
) -> Callable[[VecBatteryEnv], BatchPolicy]:
    """The price planner for an env's battery (a world gives every home one) and tariff; where
    the world scores emissions (`World.carbon_price_per_kg` > 0) it prices carbon too
    (`bundles.planning.carbon_priced`, the service's code), known as ``carbon_ahead`` says.
    ``chain``: another deficit chain than the default's (None); ``planner_type``: a candidate
    planner (`benchmarks/planner.py worlds-train`); ``battery``: the env's battery as another
    model (None: the simulator's, `BatteryModel.from_spec`)."""
    if carbon_ahead not in CARBON_AHEAD:
        raise ValueError(f"carbon_ahead must be one of {CARBON_AHEAD}, got {carbon_ahead!r}")

    def factory(env: VecBatteryEnv) -> BatchPolicy:
        _one_battery(env)
        planner = planner_type(
            DeficitChain.from_policy(default_policy()) if chain is None else chain,
            BatteryModel.from_spec(env.batteries[0]) if battery is None else battery(env),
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


def _one_battery(env: VecBatteryEnv) -> None:
    if len({(b.capacity_kwh, b.nominal_power_kw) for b in env.batteries}) != 1:
        raise ValueError("the planner columns need one battery for every home")


def home_contexts(
    env: VecBatteryEnv, obs: NDArray[np.floating], bundle: Path = HOME
) -> tuple[HomeContext, ...]:
    """The context of each home's latest reading, as the server reads it from the bridge."""
    _one_battery(env)
    profile = spec_profile(env.batteries[0])
    manifest = read_manifest(bundle)
    contexts: list[HomeContext] = []
    for reading in env_readings(env, obs):
        sent = json.loads(json.dumps(home_context(reading, profile)))  # the request's JSON
        parsed = parse_context(sent, manifest, 1, batch=False)
        assert parsed is not None
        contexts.extend(parsed)
    return tuple(contexts)


def home_policy(env: VecBatteryEnv, bundle: Path = HOME) -> BatchPolicy:
    """The home bundle (or another with a price planner) in-process, planning with each hour's
    `home_contexts`."""
    return served_policy(bundle, context=lambda obs: home_contexts(env, obs, bundle))[1]


def _profile_battery(env: VecBatteryEnv) -> BatteryModel:
    """The profile's flat battery (`--check-home`): the battery the home column's contexts carry
    (`home_context`'s five numbers)."""
    _one_battery(env)
    p = spec_profile(env.batteries[0])
    battery = HomeBattery(
        p.capacity_kwh, p.charge_power_kw, p.discharge_power_kw, p.reserve_soc, p.efficiency
    )
    return battery.model()


def check_home(names: Sequence[str], homes: Sequence[int], hours: int) -> int:
    """Per world: the largest gap between the ``home`` and ``price_planner`` actions over
    `hours` of the test split, and between ``home`` and the planner for the flat battery."""
    from clients.sim.worlds import world

    print("world | max |home − price_planner| | max |home − price_planner(flat battery)|")
    for name in names:
        gaps = []
        # Carbon off: the home column's readings carry none (it matters in citylearn2022 only).
        planners = (
            price_planner_factory("none"),
            price_planner_factory("none", battery=_profile_battery),
        )
        for reference in planners:
            env = world(name).env("test", homes)
            home_env = world(name).env("test", homes)
            ours, theirs = home_policy(home_env), reference(env)
            obs, home_obs, gap = env.reset(), home_env.reset(), 0.0
            for _ in range(hours):
                a, b = ours(home_obs), theirs(obs)
                gap = max(gap, float(np.max(np.abs(a - b))))
                home_obs, obs = home_env.step(a).obs, env.step(b).obs
            gaps.append(gap)
        print(f"{name} | {gaps[0]:.3g} | {gaps[1]:.3g}")
    return 0


def main() -> int:
    argv = sys.argv[1:]
    if argv[:1] == ["--check-home"]:
        names = argv[1].split(",") if len(argv) > 1 else ["dynamic_fit_10kwh"]
        return check_home(names, [6, 7], 168)
    manifest = (DEFAULT / "manifest.json").read_bytes()
    version = hashlib.sha256(manifest).hexdigest()[:16]
    home_version = hashlib.sha256((HOME / "manifest.json").read_bytes()).hexdigest()[:16]
    return zoo.main(
        argv,
        extra={
            "default": (_default, version),
            "price_planner": (price_planner_factory(), PLANNER_VERSION),
            "home": (home_policy, f"{home_version}-{PLANNER_VERSION}"),
        },
    )


if __name__ == "__main__":
    sys.exit(main())
