r"""EMHASS itself as a column of the world zoo (issue #29, Goals): a study script outside the wheel.

    # the scratch venv (emhass is NOT a dependency of Chorus; research/worlds/emhass.md says how)
    PYTHONPATH=$PWD /work/wt/emhass-venv/bin/python research/worlds/emhass_column.py time
    PYTHONPATH=$PWD /work/wt/emhass-venv/bin/python research/worlds/emhass_column.py zoo \
        --worlds citylearn2022 --no-mpc

``zoo`` is `clients.sim.zoo.main` with one more column, ``emhass``, so the zoo's homes, split,
cache, bound and table are used unchanged. ``time`` solves the first hours of a world and prints
the cost of one optimisation and the estimate for a whole world. ``diagnose`` (`DIAGNOSES`)
changes one default at a time in ``citylearn2022`` on fold 1's sources over the train split, to
see what EMHASS's score there comes from (never on the targets or the test months); ``halves``
prints the price and emission halves of its ``citylearn2022`` score from the zoo's cache.

**The policy.** Every hour, for every home of the world, EMHASS's own naive MPC
(``emhass.optimization.Optimization.perform_naive_mpc_optim``, emhass 0.18.7: a mixed-integer LP
built once in cvxpy and re-solved with new parameters by HiGHS) plans the next 24 hours, and the
first hour's battery power ``P_batt[0]`` is executed through the simulator's battery as every zoo
policy is: the action (a fraction of the nominal capacity, energy on the grid side of the battery)
is −P_batt[0]·1 h / C. One `Optimization` per home, built at the first hour of a run.

**Configuration**: EMHASS's ``data/config_defaults.json`` as installed, through EMHASS's own
``utils.build_params`` and ``utils.get_yaml_parse``, with only these changes (`config_overrides`):

* ``set_use_battery`` true (the default is false: no battery);
* ``optimization_time_step`` 60 min (the default is 30): the worlds are hourly; with
  ``delta_forecast_daily`` 1 day (default) the horizon is 24 steps = 24 h;
* ``number_of_deferrable_loads`` 0 and every per-deferrable-load list empty (the default has two
  deferrable loads of 3 000 and 750 W that the homes do not have: their load is all non-shiftable);
* the world's battery (`battery_parameters`): ``battery_nominal_energy_capacity`` = C (Wh);
  ``battery_charge_efficiency`` = ``battery_discharge_efficiency`` = √η, η the spec's round-trip
  efficiency (the simulator stores e·√η of a charge e and delivers Δ·√η, so its round trip is η;
  EMHASS's default is 0.95 each); EMHASS bounds the *stored* power (its grid-side charge is at
  most ``battery_charge_power_max``/η_ch and its discharge η_dis·``battery_discharge_power_max``),
  the simulator the grid-side energy by the nominal power P, so ``battery_charge_power_max`` =
  P·√η and ``battery_discharge_power_max`` = P/√η (W): both directions reach P on the grid side.
  The simulator's capacity-power and power-efficiency curves are not mapped (EMHASS's
  ``battery_charge_power_derating`` default is empty, its efficiencies are flat);
* ``num_threads`` 1 (the default 0 takes every core of a machine shared with other work; the LP
  is the same).

Everything else is the default, notably: cost function ``profit``; SoC window
``battery_minimum_state_of_charge`` 0.3 to ``battery_maximum_state_of_charge`` 0.9; the final SoC
``soc_final`` = ``battery_target_state_of_charge`` 0.6 (what EMHASS uses when a call passes
none, `utils.treat_runtimeparams`), a soft target penalised at the horizon's end;
``set_nodischarge_to_grid`` true (grid export bounded by the forecast PV surplus),
``set_nocharge_from_grid`` false,
``inverter_is_hybrid`` false, ``weight_battery_*`` 0, ``maximum_power_from_grid`` /
``maximum_power_to_grid`` 9 000 W, ``lp_solver_mip_rel_gap`` 0.01, ``lp_solver_timeout`` 45 s.

**Runtime inputs** (what a Home Assistant user passes to ``naive-mpc-optim`` each hour):

* ``soc_init``: the SoC observed now (a fraction of the nominal capacity; EMHASS keeps a SoC
  outside its window and plans a recovery, as its runtime parameters do);
* ``load_cost_forecast`` / ``prod_price_forecast``: the world's import price and export credit of
  the 24 rows the plan covers (`clients.sim.zoo.prices_ahead`; 0 without an export credit);
* load and PV forecasts: persistence, the same hour yesterday (`persistence_forecast`), as
  EMHASS's ``naive`` method (``Forecast.get_naive_load_forecast``: for a step t + k, k ≤ 24, the
  observation at t + k − 24 h; before a day has been seen, the nearest observation, i.e. the
  first). The installed defaults are *not* persistence: ``load_forecast_method`` is ``typical``
  (a stored typical household profile) and ``weather_forecast_method`` ``open-meteo`` (a web
  weather forecast through pvlib for a configured array); neither exists for these homes, and the
  issue names persistence for both, so both use it. Load and PV are forecast separately (EMHASS
  takes them separately; its export ceiling is the forecast PV surplus).

EMHASS optimises cost only: where a world also scores emissions (``citylearn2022``) it does not
see them. A solve that does not end ``Optimal`` (or gives a non-finite plan) leaves the battery
idle that hour; the count is printed at the end of each run.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import sys
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bundles.planning import carbon_priced
from clients.sim import zoo
from clients.sim.citylearn_data import BatterySpec
from clients.sim.costs import Costs, ratio_of_sums_score, world_score
from clients.sim.rollout import run_policy
from clients.sim.splits import sources, targets
from clients.sim.vec_env import LOAD_INDEX, PV_INDEX, SOC_INDEX, VecBatteryEnv
from clients.sim.worlds import WorldEnv, persistence_ahead, world

FloatArray = NDArray[np.float64]
HORIZON_HOURS = 24
"""EMHASS's default horizon (``delta_forecast_daily`` 1 day) at 1-hour steps."""
STEP_MINUTES = 60
HOURS_PER_DAY = 24
W_PER_KW = 1000.0
SOLVED = "Optimal"
MAPPING_VERSION = "1"
"""Part of the column's cache key: bump when the mapping or the inputs change."""
_EPOCH = "2022-01-01"
"""Where the UTC hourly index of EMHASS's data frames starts (nothing in the plan reads it)."""
_PRICE_COLUMNS = ("unit_load_cost", "unit_prod_price")


def battery_parameters(spec: BatterySpec) -> dict[str, float]:
    """EMHASS's battery parameters for the simulator's battery `spec` (see the module docstring)."""
    root_efficiency = math.sqrt(spec.efficiency)
    return {
        "battery_nominal_energy_capacity": spec.capacity_kwh * W_PER_KW,
        "battery_charge_power_max": spec.nominal_power_kw * W_PER_KW * root_efficiency,
        "battery_discharge_power_max": spec.nominal_power_kw * W_PER_KW / root_efficiency,
        "battery_charge_efficiency": root_efficiency,
        "battery_discharge_efficiency": root_efficiency,
    }


_DEFERRABLE_LISTS = (
    "nominal_power_of_deferrable_loads",
    "minimum_power_of_deferrable_loads",
    "cost_forecast_per_deferrable_load",
    "is_electric_load",
    "operating_hours_of_each_deferrable_load",
    "start_timesteps_of_each_deferrable_load",
    "end_timesteps_of_each_deferrable_load",
    "treat_deferrable_load_as_semi_cont",
    "set_deferrable_load_single_constant",
    "set_deferrable_startup_penalty",
    "deferrable_load_max_cost",
    "set_deferrable_max_startups",
    "def_minimum_on_time",
    "def_minimum_off_time",
)
"""The per-deferrable-load lists of ``config_defaults.json``, emptied with no deferrable load."""


def config_overrides(spec: BatterySpec) -> dict[str, Any]:
    """The only changes to EMHASS's ``config_defaults.json`` (see the module docstring)."""
    overrides: dict[str, Any] = {
        "set_use_battery": True,
        "optimization_time_step": STEP_MINUTES,
        "number_of_deferrable_loads": 0,
        "num_threads": 1,
    }
    overrides.update({name: [] for name in _DEFERRABLE_LISTS})
    overrides.update(battery_parameters(spec))
    return overrides


def persistence_forecast(history: FloatArray, hours: int = HORIZON_HOURS) -> FloatArray:
    """[E, hours] EMHASS's naive forecast of rows t + 1 … t + hours from `history` [t + 1, E]
    (rows 0 … t observed): row t + k is row t + k − 24 for k ≤ 24 (the same hour yesterday), the
    first row where that lies before it, and k > 24 repeats the latest observed day."""
    if hours < 1 or hours > HOURS_PER_DAY:
        raise ValueError(f"hours must be 1..{HOURS_PER_DAY}, got {hours}")
    t = len(history) - 1
    if t < 0:
        raise ValueError("the history is empty: nothing has been observed yet")
    rows = np.maximum(np.arange(t + 1, t + hours + 1) - HOURS_PER_DAY, 0)
    result: FloatArray = np.asarray(history, dtype=np.float64)[rows].T
    return result


def action_from_plan(battery_power_w: float, capacity_kwh: float) -> float:
    """The simulator's action for one hour at EMHASS's battery power (W, > 0 discharges)."""
    return -battery_power_w / W_PER_KW * (STEP_MINUTES / 60.0) / capacity_kwh


def _quiet_logger() -> logging.Logger:
    logger = logging.getLogger("emhass_column")
    logger.setLevel(logging.ERROR)  # EMHASS warns on every SoC recovery
    if not logger.handlers:
        logger.addHandler(logging.StreamHandler(sys.stderr))
    return logger


def emhass_version() -> str:
    from importlib.metadata import version

    return version("emhass")


def build_optimization(spec: BatterySpec, variant: Mapping[str, Any] | None = None) -> Any:
    """EMHASS's `Optimization` for one home with the world's battery `spec` (`variant`: more
    config changes, for the ``diagnose`` runs only)."""
    import emhass
    from emhass import utils
    from emhass.optimization import Optimization

    root = Path(emhass.__file__).parent
    defaults = root / "data" / "config_defaults.json"
    config = json.loads(defaults.read_text())
    config.update(config_overrides(spec))
    config.update(variant or {})
    emhass_conf = {
        "associations_path": root / "data" / "associations.csv",
        "defaults_path": defaults,
        "root_path": root,
        "data_path": Path("runs"),
    }
    secrets = {"time_zone": "UTC", "lat": 0.0, "lon": 0.0, "alt": 0.0}
    logger = _quiet_logger()
    params = asyncio.run(utils.build_params(emhass_conf, secrets, config, logger))
    retrieve_hass_conf, optim_conf, plant_conf = utils.get_yaml_parse(params, logger)
    return Optimization(
        retrieve_hass_conf,
        optim_conf,
        plant_conf,
        _PRICE_COLUMNS[0],
        _PRICE_COLUMNS[1],
        optim_conf["costfun"],
        emhass_conf,
        logger,
    )


class EmhassPolicy:
    """The policy ``obs [E, 28] -> action [E]`` of one `VecBatteryEnv`: EMHASS's naive MPC per
    home every hour (build a new one for every run).

    ``variant``, ``soc_final``, ``carbon`` and ``perfect`` are for the ``diagnose`` runs only
    (the column uses none): more config changes, another final SoC than
    ``battery_target_state_of_charge``, the world's carbon priced into the import cost (the
    intensity ahead by persistence, as the price planner column knows it,
    `clients.sim.worlds.persistence_ahead`), and the actual load and PV of the rows ahead instead
    of persistence (a hindsight reference: no home has that forecast)."""

    def __init__(
        self,
        env: VecBatteryEnv,
        variant: Mapping[str, Any] | None = None,
        soc_final: float | None = None,
        carbon: bool = False,
        perfect: bool = False,
    ) -> None:
        self.env = env
        self.perfect = perfect
        self.variant = dict(variant or {})
        self.soc_final = soc_final
        self.carbon: FloatArray | None = None
        self.carbon_price_per_kg = 0.0
        if carbon:
            if not isinstance(env, WorldEnv) or env.world.carbon_price_per_kg() <= 0.0:
                raise ValueError("carbon needs a world that scores emissions")
            self.carbon = env.world.carbon_per_kwh()[env.data_rows]
            self.carbon_price_per_kg = env.world.carbon_price_per_kg()
        self.specs = list(env.batteries)
        self.optimizations: list[Any] = []
        self.history: list[FloatArray] = []  # per observed row: [2, E] load and PV, kWh
        self.statuses: Counter[str] = Counter()
        self.solve_seconds = 0.0

    def __call__(self, obs: NDArray[np.floating]) -> FloatArray:
        import pandas as pd  # the scratch venv's, with emhass: Chorus does not depend on pandas

        t = self.env.t
        if t == 0:
            self.history = []
            self.statuses.clear()
            self.optimizations = [build_optimization(s, self.variant) for s in self.specs]
        self.history.append(np.stack([obs[:, LOAD_INDEX], obs[:, PV_INDEX]]).astype(np.float64))
        seen = np.stack(self.history)  # [t + 1, 2, E]
        load_w = persistence_forecast(seen[:, 0]) * W_PER_KW
        pv_w = persistence_forecast(seen[:, 1]) * W_PER_KW
        if self.perfect:
            # The env's own rows ahead ([T, homes, 28]; copies are 1 in `diagnose`).
            data = self.env._exogenous
            rows = np.minimum(np.arange(t + 1, t + 1 + HORIZON_HOURS), len(data) - 1)
            load_w = data[rows][:, :, LOAD_INDEX].T.astype(np.float64) * W_PER_KW
            pv_w = data[rows][:, :, PV_INDEX].T.astype(np.float64) * W_PER_KW
        imports = zoo.prices_ahead(self.env, self.env.import_per_kwh)
        exports = zoo.prices_ahead(self.env, self.env.export_per_kwh)
        if self.carbon is not None:
            intensity = persistence_ahead(self.carbon, t + 1, HORIZON_HOURS)
            ahead = np.broadcast_to(intensity, imports.shape)
            imports = carbon_priced(imports, ahead, self.carbon_price_per_kg)
        soc = np.clip(obs[:, SOC_INDEX].astype(np.float64), 0.0, 1.0)
        start = pd.Timestamp(_EPOCH, tz="UTC") + pd.Timedelta(hours=t + 1)
        index = pd.date_range(start, periods=HORIZON_HOURS, freq="h")
        actions = np.zeros(len(obs))
        started = time.perf_counter()
        for e, optimization in enumerate(self.optimizations):
            target = optimization.plant_conf["battery_target_state_of_charge"]
            frame = pd.DataFrame(
                {_PRICE_COLUMNS[0]: imports[e], _PRICE_COLUMNS[1]: exports[e]}, index=index
            )
            result = optimization.perform_naive_mpc_optim(
                frame,
                pd.Series(pv_w[e], index=index),
                pd.Series(load_w[e], index=index),
                HORIZON_HOURS,
                soc_init=float(soc[e]),
                soc_final=float(target if self.soc_final is None else self.soc_final),
            )
            status = str(optimization.optim_status)
            power = float(result["P_batt"].iloc[0]) if "P_batt" in result else math.nan
            if status == SOLVED and math.isfinite(power):
                actions[e] = action_from_plan(power, self.specs[e].capacity_kwh)
            else:
                status = f"{status} (idle)"
            self.statuses[status] += 1
        self.solve_seconds += time.perf_counter() - started
        if t == self.env.episode_length - 1:
            print(f"emhass: {dict(self.statuses)}, {self.solve_seconds:.0f} s", file=sys.stderr)
        return actions


def _factory(env: VecBatteryEnv) -> EmhassPolicy:
    return EmhassPolicy(env)


def column() -> Mapping[str, tuple[zoo.PolicyFactory, str]]:
    """The ``extra`` of `clients.sim.zoo.main`: the column and its cache version."""
    return {"emhass": (_factory, f"{emhass_version()}-{MAPPING_VERSION}")}


def time_hours(name: str, hours: int) -> int:
    """Solve the first `hours` of world `name` (fold 1's targets, test split) and print the cost."""
    env = world(name).env(zoo.TEST_SPLIT)
    policy = EmhassPolicy(env)
    obs = env.reset()
    started = time.perf_counter()
    for _ in range(hours):
        obs = env.step(policy(obs)).obs
    wall = time.perf_counter() - started
    solves = sum(policy.statuses.values())
    per_solve = policy.solve_seconds / solves
    print(
        f"{name}: {solves} solves in {wall:.1f} s ({policy.solve_seconds:.1f} s in EMHASS, "
        f"{per_solve * 1e3:.1f} ms per solve, first hour's build included); statuses "
        f"{dict(policy.statuses)}; a whole world ({env.episode_length} h x {env.num_envs} homes)"
        f" at this rate: {per_solve * env.episode_length * env.num_envs / 60:.0f} min"
    )
    return 0


_WHOLE_WINDOW = {"battery_minimum_state_of_charge": 0.0, "battery_maximum_state_of_charge": 1.0}
DIAGNOSES: dict[str, tuple[Mapping[str, Any], float | None, bool, bool]] = {
    "defaults": ({}, None, False, False),
    "soc_window_0_1": (_WHOLE_WINDOW, None, False, False),
    "final_soc_0.3": ({}, 0.3, False, False),
    "carbon_priced": ({}, None, True, False),
    "all_three": (_WHOLE_WINDOW, 0.0, True, False),
    "perfect_forecast": ({}, None, False, True),
    "discharge_to_grid": ({"set_nodischarge_to_grid": False}, None, False, False),
}
"""What each ``diagnose`` run changes: (config changes, final SoC, carbon priced, perfect
forecast). ``all_three``: the whole battery, no final target (0, the window's floor) and carbon
priced; ``perfect_forecast``: the defaults with the actual load and PV ahead."""
DIAGNOSIS_SPLIT = "train"


def diagnose(names: Sequence[str], hours: int, fold: int = 1) -> int:
    """Why EMHASS scores what it scores in ``citylearn2022``: each variant of `DIAGNOSES` on the
    fold's SOURCES over the first `hours` of the train split (never the targets or the test
    months), its score and the score's price and emission halves."""
    the_world = world("citylearn2022")
    homes = list(sources(fold))
    print(f"citylearn2022, fold {fold}'s sources {homes}, first {hours} h of the train split")
    print("variant | score | price C/C0 | emission C/C0 | statuses | s")
    for name in names:
        variant, soc_final, carbon, perfect = DIAGNOSES[name]
        env = the_world.env(DIAGNOSIS_SPLIT, homes)
        policy = EmhassPolicy(env, variant, soc_final, carbon, perfect)
        started = time.perf_counter()
        costs: Costs = run_policy(env, policy, hours=hours)
        price = float(np.sum(costs.price_cost) / np.sum(costs.noop_price_cost))
        emission = float(np.sum(costs.emission_cost) / np.sum(costs.noop_emission_cost))
        score = ratio_of_sums_score(costs)
        assert score == world_score(costs, the_world.emissions)
        print(
            f"{name} | {score:.2%} | {price:.2%} | {emission:.2%} | {dict(policy.statuses)} | "
            f"{time.perf_counter() - started:.0f}"
        )
    return 0


def halves(fold: int = 1) -> int:
    """The price and emission halves of the ``citylearn2022`` score of the ``emhass`` column and
    the world's best rule on the fold's targets over the test split, from the zoo's cache (the
    runs the table reports; computed if absent)."""
    the_world = world("citylearn2022")
    cache = zoo.Cache(zoo.DEFAULT_CACHE_DIR)
    fold_sources, homes = sources(fold), list(targets(fold))
    rule = zoo.choose_rule(the_world, fold_sources, cache).rule
    factory, version = column()["emhass"]
    runs = {"emhass": (factory, version), rule: (zoo.rule_candidates()[rule], "")}
    print("policy | score | price C/C0 | emission C/C0")
    for name, (make, key) in runs.items():
        costs = zoo.run(the_world, make, homes, zoo.TEST_SPLIT, name, cache, key)
        price = float(np.sum(costs.price_cost) / np.sum(costs.noop_price_cost))
        emission = float(np.sum(costs.emission_cost) / np.sum(costs.noop_emission_cost))
        print(f"{name} | {ratio_of_sums_score(costs):.2%} | {price:.2%} | {emission:.2%}")
    return 0


def main(argv: Sequence[str]) -> int:
    if argv[:1] == ["time"]:
        name = argv[1] if len(argv) > 1 else "citylearn2022"
        hours = int(argv[2]) if len(argv) > 2 else 48
        return time_hours(name, hours)
    if argv[:1] == ["diagnose"]:
        names = argv[1].split(",") if len(argv) > 1 else list(DIAGNOSES)
        hours = int(argv[2]) if len(argv) > 2 else 744
        return diagnose(names, hours)
    if argv[:1] == ["halves"]:
        return halves()
    if argv[:1] == ["zoo"]:
        return zoo.main(argv[1:], extra=column())
    print(
        "usage: emhass_column.py time [WORLD [HOURS]] | diagnose [VARIANTS [HOURS]] | halves | "
        "zoo [zoo options]",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
