"""The price- and battery-aware planner (`clients.sim.price_planner`): speed, knobs and score.

    PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python benchmarks/planner.py timing [--baseline-tree D]
    PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python benchmarks/planner.py choose
    PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python benchmarks/planner.py test
    PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python benchmarks/planner.py batteries
    PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python benchmarks/planner.py serve [--baseline-tree D]
    PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python benchmarks/planner.py carbon
    PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python benchmarks/planner.py worlds-train

``timing``: p50 / p99 of one decision (a batch of 1) and of batches of 64 and 1024 homes (per batch
and per decision; wall clock, and the process's CPU time, which a shared machine's other load does
not inflate by preemption), on one core, for H = 48 and the default grid, with random
day-ahead-like prices (negative hours included) and export credits, each home its own prices (the
worst case) or all on one tariff (one plan per call); and the cold cost of a new battery's tables.

With ``--baseline-tree D`` (another checkout, e.g. a worktree of main), ``timing`` and ``serve``
measure that tree's code beside this one's and print each number as baseline / this tree (×
ratio): ``timing`` loads both trees' ``bundles/planning.py`` in this one process and times them
call by call on the same inputs; ``serve``, which needs each tree's whole service, runs
``--rounds`` child processes per tree, the trees alternating, and prints the median of the rounds.
In both, a burst of other load on a shared machine hits the two trees alike.

``choose --world W``: every knob (horizon, terminal quantile, then grid points at the best two)
scored on fold 1's *sources* (buildings 1–5) over the *train* split (Aug–Dec), the data the chain
was fitted on, in three worlds: ``2022``, the 2022 prices and carbon folded into the clock-hour
weight as `clients.sim.sdp` does (no export credit; the stationary DP's score on the same rows is
printed beside and chooses nothing); ``day-ahead`` and ``day-ahead-export``, a synthetic dynamic
tariff (`day_ahead_prices`) known as a day-ahead home knows it (`known_ahead`), without and with a
0.05 per kWh export credit, the import price the only cost.

``test``: the chosen defaults against `clients.sim.sdp.default_policy()` on fold 1's targets over
the test split (Jan–Jul) in the 2022 world: run once, after ``choose``.

``batteries``: the planner and chain given a 3.3 kWh / 1.6 kW, the 2022 6.4 / 5 and a 13.5 / 5 kWh
battery (the 2022 curves), on fold 1's sources over the train split, the 2022 import price the
only cost, through `clients.sim.battery.step_battery` for each battery: the energy stored before
the evening's dear hours, the largest hourly charge and the cost against no battery; beside, the
cost when the planner was told the 2022 battery instead (a plan frozen at export).

``serve``: the planner served (issue #29.3): the embedded ``sdp`` bundle given the default chain as
its price planner (`trainer.price_planner_export`, blend 0.9), against the same bundle without it,
per request through `service.runtime.EnsembleRuntime.predict` in this process (wall and CPU time)
and over HTTP to a one-worker uvicorn server (client wall time; the server's CPU time per
request), for one home and for batches of 64 homes, every home its own day-ahead-like prices, two
batteries and two export credits (the batteries' tables cached: a new battery costs the cold
tables of ``timing``).

``carbon``: the zoo's price planner column (`tools.world_zoo.price_planner_factory`) in
``citylearn2022`` on fold 1's targets over the test split, carbon ignored, priced at the world's
λ (`World.carbon_price_per_kg`, fold 1's sources' train split) with the intensity ahead by
persistence, and with it known ahead: measured once, nothing chosen on it.

``worlds-train``: the planner and each candidate (`CANDIDATES`) in every world of the zoo on fold
1's sources over the train split, and the mean world score over the worlds: what a change to the
planner for everyone is chosen on (never the targets or the test months).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import fields, replace
from pathlib import Path
from types import ModuleType

import numpy as np
from numpy.typing import NDArray

from bundles.planning import PlannerFile
from clients.sim.baselines import clock_hour
from clients.sim.battery import BatteryParams, initial_state, step_battery
from clients.sim.citylearn_data import NUM_ROWS, OBSERVATION_NAMES, load_building
from clients.sim.costs import ratio_of_sums_score
from clients.sim.price_planner import (
    HORIZON_HOURS,
    STORED_POINTS,
    DeficitChain,
    PricePlanner,
    flat_battery,
)
from clients.sim.rollout import run_policy
from clients.sim.sdp import BatteryModel, SdpPolicy, default_policy
from clients.sim.splits import sources, split_rows, targets
from clients.sim.vec_env import LOAD_INDEX as _LOAD
from clients.sim.vec_env import PV_INDEX as _SOLAR
from clients.sim.vec_env import SOC_INDEX as _SOC
from clients.sim.vec_env import VecBatteryEnv
from clients.sim.worlds import known_ahead

FloatArray = NDArray[np.float64]
REPO_ROOT = Path(__file__).resolve().parents[1]
_HOUR = OBSERVATION_NAMES.index("hour")


def clock_weight_policy(
    planner: PricePlanner, hour_weight: FloatArray
) -> Callable[[NDArray[np.floating]], FloatArray]:
    """The planner in the CityLearn 2022 world: the import price of each hour ahead is the
    stationary DP's clock-hour weight (price and carbon folded), no export credit."""
    capacity = planner.battery.capacity_kwh

    def policy(obs: NDArray[np.floating]) -> FloatArray:
        hour = clock_hour(obs)
        ahead = (hour[:, None] + np.arange(planner.horizon_hours)) % 24
        prices = hour_weight[ahead]
        deficit = obs[:, _LOAD].astype(np.float64) - obs[:, _SOLAR].astype(np.float64)
        stored = np.clip(obs[:, _SOC].astype(np.float64), 0.0, 1.0) * capacity
        return planner.act(hour, deficit, stored, prices, np.zeros_like(prices))

    return policy


def _percentiles(samples: Sequence[float]) -> tuple[float, float]:
    ordered = sorted(samples)
    return statistics.median(ordered), ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]


def _random_inputs(
    rng: np.random.Generator, homes: int, capacity_kwh: float, hours: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    hour = rng.integers(0, 24, homes).astype(np.float64)
    deficit = rng.normal(0.4, 1.0, homes)
    stored = rng.uniform(0.0, capacity_kwh, homes)
    clock = (hour[:, None] + np.arange(hours)) % 24
    daily = 0.25 + 0.12 * np.sin(2.0 * np.pi * (clock - 13.0) / 24.0)
    imports = daily + rng.normal(0.0, 0.08, (homes, hours))  # some hours below 0
    exports = np.where(rng.random(homes)[:, None] < 0.5, 0.0, 0.08) * np.ones((1, hours))
    return hour, deficit, stored, imports, exports


Row = dict[str, str | float]
"""One line of a table: its key columns (str) and its measurements (float, ms)."""


def timing(repeats: int, trees: dict[str, ModuleType] | None = None) -> dict[str, list[Row]]:
    """The ``timing`` table's rows (module docstring) of each tree's `bundles.planning` (this
    one's alone by default), the trees interleaved call by call in this one process, so a burst
    of other load on a shared machine hits each alike, on the same inputs."""
    modules: dict[str, ModuleType] = trees or {"this tree": sys.modules[PricePlanner.__module__]}
    policy = default_policy()
    batteries = {
        "2022 6.4 kWh / 5 kW, its curves": policy.battery,
        "13.5 kWh / 5 kW, flat 0.9": flat_battery(13.5, 5.0),
    }
    rng = np.random.default_rng(0)
    rows: dict[str, list[Row]] = {label: [] for label in modules}
    for label, battery in batteries.items():
        planners, cold_ms = {}, {}
        for tree, module in modules.items():
            chain = module.DeficitChain.from_policy(policy)
            model = module.BatteryModel(**{f: getattr(battery, f) for f in BATTERY_FIELDS})
            started = time.process_time()
            planners[tree] = module.PricePlanner(chain, model)
            cold_ms[tree] = 1000.0 * (time.process_time() - started)
        cases = (
            (1, repeats, False),
            (64, 20, False),
            (64, 20, True),
            (1024, 3, False),
            (1024, 5, True),
        )
        for batch, runs, one_tariff in cases:
            seconds: dict[str, list[float]] = {tree: [] for tree in modules}
            cpu_seconds: dict[str, list[float]] = {tree: [] for tree in modules}
            for _ in range(runs):
                hour, deficit, stored, imports, exports = _random_inputs(
                    rng, batch, battery.capacity_kwh, HORIZON_HOURS
                )
                if one_tariff:
                    hour[:], imports[:], exports[:] = hour[0], imports[0], exports[0]
                for tree, planner in planners.items():
                    started, cpu_started = time.perf_counter(), time.process_time()
                    planner.act(hour, deficit, stored, imports, exports)
                    seconds[tree].append(time.perf_counter() - started)
                    cpu_seconds[tree].append(time.process_time() - cpu_started)
            for tree in modules:
                p50, p99 = _percentiles([1000.0 * s for s in seconds[tree]])
                cpu50, cpu99 = _percentiles([1000.0 * s for s in cpu_seconds[tree]])
                rows[tree].append(
                    {
                        "battery": label,
                        "batch": str(batch),
                        "prices": "one tariff" if one_tariff else "own",
                        "tables (cold) CPU": cold_ms[tree],
                        "p50 per batch": p50,
                        "p99 per batch": p99,
                        "p50 per decision": p50 / batch,
                        "p99 per decision": p99 / batch,
                        "CPU p50 per decision": cpu50 / batch,
                        "CPU p99 per decision": cpu99 / batch,
                    }
                )
    return rows


BATTERY_FIELDS = tuple(f.name for f in fields(BatteryModel))


def planning_of(tree: Path) -> ModuleType:
    """``tree``'s ``bundles/planning.py`` as a module of its own (`benchmarks.planner_tables`)."""
    from benchmarks.planner_tables import planning_of as load

    return load(tree)


def print_rows(title: str, trees: dict[str, list[Row]]) -> None:
    """A markdown table of each tree's rows; with a baseline, each measurement as baseline / this
    tree and their ratio (this tree's over the baseline's: below 1 is faster)."""
    print(f"\n{title}, ms")
    first = next(iter(trees.values()))
    keys = [k for k, v in first[0].items() if isinstance(v, str)]
    numbers = [k for k, v in first[0].items() if not isinstance(v, str)]
    print("| " + " | ".join([*keys, *numbers]) + " |")
    print("|" + "---|" * (len(keys) + len(numbers)))
    if len(trees) == 1:
        for row in first:
            cells = [str(row[k]) for k in keys] + [_ms(float(row[n])) for n in numbers]
            print("| " + " | ".join(cells) + " |")
        return
    baseline, this = trees["baseline"], trees["this tree"]
    for old, new in zip(baseline, this, strict=True):
        cells = [str(new[k]) for k in keys]
        for n in numbers:
            before, after = float(old[n]), float(new[n])
            if math.isnan(before) or math.isnan(after):
                cells.append("–")
                continue
            ratio = f"×{after / before:.2f}" if before > 0.0 else "–"
            cells.append(f"{_ms(before)} / {_ms(after)} ({ratio})")
        print("| " + " | ".join(cells) + " |")


def _median_rows(rounds: list[list[Row]]) -> list[Row]:
    """Each measurement's median over rounds of the same rows."""
    result: list[Row] = []
    for lines in zip(*rounds, strict=True):
        row: Row = dict(lines[0])
        for name, value in lines[0].items():
            if not isinstance(value, str):
                row[name] = float(np.median([float(line[name]) for line in lines]))
        result.append(row)
    return result


def _ms(value: float) -> str:
    return "–" if math.isnan(value) else f"{value:.3f}"


def _score(
    policy: Callable[[NDArray[np.floating]], FloatArray], buildings: tuple[int, ...], split: str
) -> float:
    return ratio_of_sums_score(run_policy(VecBatteryEnv(list(buildings), split), policy))


WORLDS = ("2022", "day-ahead", "day-ahead-export")
"""`choose`'s worlds on the sources' train split: the 2022 clock-hour weights (no export); the
synthetic `day_ahead_prices` known as `known_ahead` gives them, without and with a 0.05 per kWh
export credit, the import price the only cost."""
EXPORT_RATE = 0.05


def _train_cost(
    world: str, planner: PricePlanner | SdpPolicy, sdp: SdpPolicy, rows: tuple[int, ...]
) -> float:
    if world == "2022":
        policy = (
            planner
            if isinstance(planner, SdpPolicy)
            else clock_weight_policy(planner, sdp.hour_weight)
        )
        return _score(policy, rows, "train")
    imports = day_ahead_prices(NUM_ROWS)
    export = EXPORT_RATE if world == "day-ahead-export" else 0.0
    cost, noop, _, _ = _closed_loop(
        planner, rows, "train", sdp.battery, imports, export, day_ahead=True
    )
    return float(cost.sum() / noop.sum())


def choose(world: str) -> None:
    sdp = default_policy()
    chain = DeficitChain.from_policy(sdp)
    rows = sources(1)
    print(f"world {world}: fold 1's sources {rows}, train split; cost in % of no battery\n")
    reference = 100 * _train_cost(world, sdp, sdp, rows)
    print(f"stationary DP (default_policy), for reference: {reference:.2f}", flush=True)
    print("\n| horizon h | terminal quantile | stored points | train cost % |")
    print("|---|---|---|---|")
    results: dict[tuple[int, float, int], float] = {}
    for horizon in (24, 36, 48):
        for quantile in (0.0, 0.25, 0.5):
            planner = PricePlanner(chain, sdp.battery, horizon, STORED_POINTS, quantile)
            score = _train_cost(world, planner, sdp, rows)
            results[(horizon, quantile, STORED_POINTS)] = score
            print(f"| {horizon} | {quantile} | {STORED_POINTS} | {100 * score:.2f} |", flush=True)
    horizon, quantile, _ = min(results, key=lambda k: results[k])
    for points in (17, 49):
        planner = PricePlanner(chain, sdp.battery, horizon, points, quantile)
        score = _train_cost(world, planner, sdp, rows)
        results[(horizon, quantile, points)] = score
        print(f"| {horizon} | {quantile} | {points} | {100 * score:.2f} |", flush=True)
    best = min(results, key=lambda k: results[k])
    print(
        f"\nlowest train cost: horizon {best[0]} h, terminal quantile {best[1]}, {best[2]} points"
    )


def test() -> None:
    sdp = default_policy()
    planner = PricePlanner(DeficitChain.from_policy(sdp), sdp.battery)
    rows = targets(1)
    points = len(planner.tables.stored_kwh)
    knobs = f"H = {planner.horizon_hours}, q = {planner.terminal_quantile}, S = {points}"
    score = _score(clock_weight_policy(planner, sdp.hour_weight), rows, "test")
    print(f"fold 1's targets {rows}, test split (Jan–Jul); cost in % of no battery")
    print(f"price planner ({knobs}): {100 * score:.2f}")
    print(f"stationary DP (default_policy): {100 * _score(sdp, rows, 'test'):.2f}")


def day_ahead_prices(rows: int, seed: int = 0) -> FloatArray:
    """[rows] a synthetic dynamic hourly tariff from the data year's first row (31 July 23:00):
    a daily level that wanders (log AR(1), σ 0.25 a day), a midday dip and an evening peak, hourly
    noise, and a few negative midday hours. Used only to choose knobs on the sources' train split;
    the worlds of issue #29 come from ``clients.sim.worlds``."""
    rng = np.random.default_rng(seed)
    days = rows // 24 + 2
    level = np.empty(days)
    level[0] = 0.0
    for d in range(1, days):
        level[d] = 0.7 * level[d - 1] + rng.normal(0.0, 0.25)
    clock = (np.arange(rows) + 23) % 24  # row 0 covers 23:00–24:00
    day = (np.arange(rows) + 23) // 24
    shape = (
        1.0
        + 0.5 * np.exp(-(((clock - 19.0) / 2.5) ** 2))
        - 0.9 * np.exp(-(((clock - 13.0) / 2.5) ** 2))
    )
    prices: FloatArray = 0.25 * np.exp(level[day]) * shape + rng.normal(0.0, 0.03, rows)
    return prices


def _closed_loop(
    planner: PricePlanner | SdpPolicy,
    buildings: tuple[int, ...],
    split: str,
    battery: BatteryModel,
    imports: FloatArray | None = None,
    export_rate: float = 0.0,
    day_ahead: bool = False,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Per building: (cost, no battery's cost, mean stored kWh at 16:00, largest hourly charge kWh)
    of ``planner`` driving ``battery`` (through `step_battery`), the cost the import price
    (``imports [rows]``; None: the building's 2022 price) less ``export_rate`` per kWh
    exported. The planner sees the prices ahead as `known_ahead` gives them when ``day_ahead``,
    else the true ones. It reads the SoC as a fraction of the capacity it was told of, and its
    action, a fraction, acts on ``battery``: a planner told another battery plans for that one."""
    data = [load_building(b) for b in buildings]
    rows = split_rows(split)
    load = np.stack([d.non_shiftable_load_kwh[rows] for d in data], axis=1).astype(np.float64)
    pv = np.stack([d.solar_generation_kwh[rows] for d in data], axis=1).astype(np.float64)
    homes = len(buildings)
    if imports is None:
        price = np.stack([d.electricity_pricing[rows] for d in data], axis=1).astype(np.float64)
    else:
        price = np.repeat(imports[rows, None], homes, axis=1)
    hours = data[0].series["hour"][rows].astype(np.int64) % 24  # the clock hour a row ends at
    spec = replace(
        data[0].battery, capacity_kwh=battery.capacity_kwh, nominal_power_kw=battery.power_kw
    )
    params = BatteryParams.from_specs([spec] * homes)
    state = initial_state(params)
    horizon = planner.horizon_hours if isinstance(planner, PricePlanner) else HORIZON_HOURS
    padded = np.concatenate([price, price[-24:][np.arange(horizon) % 24]])  # last day repeated
    exports = np.full((homes, horizon), export_rate)
    cost, noop, largest = np.zeros(homes), np.zeros(homes), np.zeros(homes)
    before_peak = []
    observed = np.zeros((homes, len(OBSERVATION_NAMES)))  # what the stationary DP reads
    for t in range(1, len(load)):
        clock = int(hours[t - 1])
        if isinstance(planner, SdpPolicy):
            observed[:, _HOUR], observed[:, _LOAD], observed[:, _SOLAR] = (
                clock,
                load[t - 1],
                pv[t - 1],
            )
            observed[:, _SOC] = state.soc
            action = planner(observed)
        else:
            stored = np.clip(state.soc, 0.0, 1.0) * planner.battery.capacity_kwh
            if day_ahead:
                ahead = np.stack(
                    [known_ahead(price[:, e], t, clock, horizon) for e in range(homes)]
                )
            else:
                ahead = padded[t : t + horizon].T
            action = planner.act(
                np.full(homes, clock), load[t - 1] - pv[t - 1], stored, ahead, exports
            )
        state, balance = step_battery(state, action, params)
        for net, total in ((load[t] - pv[t] + balance, cost), (load[t] - pv[t], noop)):
            total += price[t] * np.maximum(net, 0.0) - export_rate * np.maximum(-net, 0.0)
        largest = np.maximum(largest, balance)
        if hours[t] == 16:  # the row ending at 16:00, before the 2022 tariff's dear hours
            before_peak.append(state.soc * battery.capacity_kwh)
    return cost, noop, np.mean(before_peak, axis=0), largest


def batteries() -> None:
    sdp = default_policy()
    chain = DeficitChain.from_policy(sdp)
    told_2022 = PricePlanner(chain, sdp.battery)
    rows = sources(1)
    print(f"fold 1's sources {rows}, train split, the 2022 import price only, the 2022 curves")
    print(
        "\n| battery | building | price cost %, planned for it | mean stored at 16:00, kWh | "
        "largest hourly charge, kWh | price cost %, planned for 6.4 / 5 |"
    )
    print("|---|---|---|---|---|---|")
    for capacity, power in ((3.3, 1.6), (6.4, 5.0), (13.5, 5.0)):
        battery = replace(sdp.battery, capacity_kwh=capacity, power_kw=power)
        cost, noop, stored, largest = _closed_loop(
            PricePlanner(chain, battery), rows, "train", battery
        )
        frozen, _, _, _ = _closed_loop(told_2022, rows, "train", battery)
        ratio, frozen = cost / noop, frozen / noop
        for i, building in enumerate(rows):
            print(
                f"| {capacity} kWh / {power} kW | {building} | {100 * ratio[i]:.2f} | "
                f"{stored[i]:.2f} | {largest[i]:.2f} | {100 * frozen[i]:.2f} |",
                flush=True,
            )


def _request_contexts(rng: np.random.Generator, homes: int) -> list[dict[str, object]]:
    _, _, _, imports, exports = _random_inputs(rng, homes, 6.4, 36)
    batteries = (None, {"capacity_kwh": 13.5, "charge_kw": 5.0})
    contexts: list[dict[str, object]] = []
    for e in range(homes):
        context: dict[str, object] = {"import_prices": imports[e].tolist()}
        if exports[e, 0] > 0.0:
            context["export_prices"] = exports[e].tolist()
        if batteries[e % 2] is not None:
            context["battery"] = batteries[e % 2]
        contexts.append(context)
    return contexts


def _request_rows(rng: np.random.Generator, homes: int) -> NDArray[np.float32]:
    rows = np.zeros((homes, len(OBSERVATION_NAMES)), np.float32)
    rows[:, _HOUR] = rng.integers(1, 25, homes)
    rows[:, _LOAD] = rng.uniform(0.0, 4.0, homes)
    rows[:, _SOLAR] = rng.uniform(0.0, 3.0, homes)
    rows[:, _SOC] = rng.uniform(0.0, 1.0, homes)
    return rows


def serve(repeats: int) -> list[Row]:
    """The ``serve`` table's rows (module docstring)."""
    import shutil
    import tempfile

    import httpx

    from benchmarks.serve import cpu_seconds, uvicorn_process
    from service.planning_runtime import parse_context
    from service.runtime import EnsembleRuntime
    from trainer.price_planner_export import add_price_planner

    repo = Path(tempfile.mkdtemp(prefix="chorus-planner-serve-"))
    sdp_bundle = Path(__file__).resolve().parents[1] / "service" / "models" / "sdp"
    chain = DeficitChain.from_policy(default_policy())
    add_price_planner(sdp_bundle, repo / "priced", PlannerFile(chain), 0.9)
    shutil.copytree(sdp_bundle, repo / "sdp")
    rng = np.random.default_rng(0)
    table: list[Row] = []
    cases = ((1, repeats), (64, max(10, repeats // 20)))
    for name in ("sdp", "priced"):
        runtime = EnsembleRuntime(repo / name)
        runtime.load()
        for homes, runs in cases:
            walls, cpus = [], []
            for _ in range(runs):
                rows = _request_rows(rng, homes)
                started, cpu = time.perf_counter(), time.process_time()
                context = None
                if name == "priced":
                    body = _request_contexts(rng, homes)
                    context = parse_context(body, runtime.manifest, homes, batch=True)
                runtime.predict(rows, "mean", None, context)
                walls.append(1000.0 * (time.perf_counter() - started))
                cpus.append(1000.0 * (time.process_time() - cpu))
            (w50, w99), (c50, c99) = _percentiles(walls), _percentiles(cpus)
            table.append(
                {
                    "path": "in-process",
                    "bundle": name,
                    "homes per request": str(homes),
                    "p50 wall": w50,
                    "p99 wall": w99,
                    "p50 CPU": c50,
                    "p99 CPU": c99,
                    "server CPU mean": float("nan"),
                }
            )
    env = {"CHORUS_MODEL_DIR": str(repo), "CHORUS_LOG_LEVEL": "warning"}
    with (
        uvicorn_process("service.app:app_from_environment", env) as (url, pid),
        httpx.Client(base_url=url) as client,
    ):
        for name in ("sdp", "priced"):
            for homes, runs in cases:
                walls = []
                bodies = []
                for _ in range(runs):
                    rows = _request_rows(rng, homes).tolist()
                    body: dict[str, object] = (
                        {"observation": rows[0]} if homes == 1 else {"observations": rows}
                    )
                    if name == "priced":
                        contexts = _request_contexts(rng, homes)
                        body["context"] = contexts[0] if homes == 1 else contexts
                    bodies.append(body)
                path = f"/v1/models/{name}/act" + ("" if homes == 1 else "/batch")
                client.post(path, json=bodies[0]).raise_for_status()  # warm: tables, sessions
                cpu_before = cpu_seconds(pid)
                for body in bodies:
                    started = time.perf_counter()
                    client.post(path, json=body).raise_for_status()
                    walls.append(1000.0 * (time.perf_counter() - started))
                server_cpu = 1000.0 * (cpu_seconds(pid) - cpu_before) / runs
                w50, w99 = _percentiles(walls)
                table.append(
                    {
                        "path": "HTTP",
                        "bundle": name,
                        "homes per request": str(homes),
                        "p50 wall": w50,
                        "p99 wall": w99,
                        "p50 CPU": float("nan"),
                        "p99 CPU": float("nan"),
                        "server CPU mean": server_cpu,
                    }
                )
    shutil.rmtree(repo, ignore_errors=True)
    return table


def carbon() -> None:
    """The price planner in `citylearn2022` on fold 1's targets over the test split, carbon
    ignored, priced with the intensity by persistence, and priced with it known ahead."""
    from clients.sim.costs import world_score, world_scores
    from clients.sim.oracle import savings_share, world_bounds
    from clients.sim.worlds import CITYLEARN_2022
    from tools.world_zoo import CARBON_AHEAD, price_planner_factory

    homes = list(targets(1))
    price = CITYLEARN_2022.carbon_price_per_kg()
    print(f"carbon price λ = {price:.4f} $/kg (ΣC^noop_price / ΣC^noop_emission, fold 1's sources")
    print("1-5, train split); citylearn2022, fold 1's targets, test split\n")
    bound = world_bounds(CITYLEARN_2022, homes, "test").set_score
    print(
        f"| carbon ahead | score % | share of achievable savings | worst home % | "
        f"(bound {bound:.2%}) |"
    )
    print("|---|---|---|---|---|")
    for mode in CARBON_AHEAD:
        env = CITYLEARN_2022.env("test", homes)
        costs = run_policy(env, price_planner_factory(mode)(env))
        score = world_score(costs, emissions=True)
        worst = float(world_scores(costs, emissions=True).max())
        share = savings_share(score, bound)
        print(f"| {mode} | {100 * score:.2f} | {share:.1%} | {100 * worst:.1f} | |", flush=True)


class BinInterpolatedPlanner(PricePlanner):
    """A candidate: the decision weighs the next deficit's quantiles interpolated linearly
    between the two bins whose centres bracket the deficit just past (a bin's centre: the middle
    of its edges; the outer bins' one half a neighbouring width beyond their edge), instead of
    its own bin's alone. The plan's values are unchanged."""

    def next_deficit_quantiles(self, hour: int, deficit_bin: int, deficit_kwh: float) -> FloatArray:
        edges = self.chain.deficit_edges_kwh
        if len(edges) < 2:
            return super().next_deficit_quantiles(hour, deficit_bin, deficit_kwh)
        centres = np.r_[
            edges[0] - 0.5 * (edges[1] - edges[0]),
            0.5 * (edges[1:] + edges[:-1]),
            edges[-1] + 0.5 * (edges[-1] - edges[-2]),
        ]
        position = float(np.interp(deficit_kwh, centres, np.arange(len(centres), dtype=float)))
        low = min(int(position), len(centres) - 2)
        weight = position - low
        table = self.chain.next_deficit_kwh[hour]
        result: FloatArray = (1.0 - weight) * table[low] + weight * table[low + 1]
        return result


CANDIDATES: dict[str, type[PricePlanner]] = {
    "price_planner": PricePlanner,
    "bin_interpolated": BinInterpolatedPlanner,
}


def worlds_train(only: str | None = None) -> None:
    """Every candidate (or ``only`` that one) in every world of the zoo on fold 1's sources over
    the train split, and the mean over the worlds (results cached under runs/world_cache, so it
    resumes, and one process per candidate can fill the cache side by side)."""
    from clients.sim import zoo
    from clients.sim.costs import world_score
    from clients.sim.worlds import zoo as all_worlds
    from tools.world_zoo import PLANNER_VERSION, price_planner_factory

    cache = zoo.Cache(zoo.DEFAULT_CACHE_DIR)
    rows = list(sources(1))
    print(f"fold 1's sources {rows}, train split; world score % (the bill or ½(price + emission))")
    chosen = {n: t for n, t in CANDIDATES.items() if only is None or n == only}
    print("\n| world | " + " | ".join(chosen) + " |")
    print("|---|" + "---|" * len(chosen))
    scores: dict[str, list[float]] = {name: [] for name in chosen}
    for world in all_worlds():
        cells = []
        for name, planner_type in chosen.items():
            factory = price_planner_factory(planner_type=planner_type)
            costs = zoo.run(world, factory, rows, "train", name, cache, PLANNER_VERSION)
            score = world_score(costs, world.emissions)
            scores[name].append(score)
            cells.append(f"{100 * score:.2f}")
        print(f"| {world.name} | " + " | ".join(cells) + " |", flush=True)
    means = " | ".join(f"**{100 * np.mean(v):.3f}**" for v in scores.values())
    print(f"| mean over {len(all_worlds())} worlds | {means} |")


def _child(tree: Path, args: argparse.Namespace) -> list[Row]:
    """``serve``'s rows measured in a child process importing ``tree``'s code (this file's
    own code runs), as `benchmarks.fleet` measures its trees."""
    from benchmarks.fleet import measured_in

    argv = [args.mode, "--child", "--repeats", str(args.repeats)]
    rows: list[Row] = measured_in(tree, __file__, argv)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument(
        "mode",
        choices=("timing", "choose", "test", "batteries", "serve", "carbon", "worlds-train"),
        nargs="?",
        default="timing",
    )
    parser.add_argument("--world", choices=WORLDS, default="2022", help="choose: the world")
    parser.add_argument("--candidate", choices=tuple(CANDIDATES), help="worlds-train: only this")
    parser.add_argument(
        "--repeats", type=int, default=400, help="timing, serve: single decisions timed"
    )
    parser.add_argument(
        "--baseline-tree", type=Path, help="timing, serve: another checkout measured first"
    )
    parser.add_argument("--rounds", type=int, default=3, help="serve --baseline-tree: rounds")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.mode in ("timing", "serve") and not args.child:
        print(f"H = {HORIZON_HOURS} h, {STORED_POINTS} stored points, OMP_NUM_THREADS=1")
        print(f"load average before: {os.getloadavg()[0]:.2f} (a shared machine)", flush=True)
    if args.mode == "timing":
        modules = None
        if args.baseline_tree is not None:
            import bundles.planning

            modules = {"baseline": planning_of(args.baseline_tree.resolve())}
            modules["this tree"] = bundles.planning
        print_rows("timing: one decision and batches", timing(args.repeats, modules))
        print(f"\nload average after: {os.getloadavg()[0]:.2f}")
    elif args.mode == "serve":
        if args.child:
            print(json.dumps(serve(args.repeats)))
            return
        trees: dict[str, list[Row]] = {}
        if args.baseline_tree is not None:
            # Rounds alternate the trees, so a burst of other load on a shared machine hits both.
            rounds: dict[str, list[list[Row]]] = {"baseline": [], "this tree": []}
            for _ in range(args.rounds):
                rounds["baseline"].append(_child(args.baseline_tree.resolve(), args))
                rounds["this tree"].append(_child(REPO_ROOT, args))
            trees = {label: _median_rows(measured) for label, measured in rounds.items()}
            print(f"{args.rounds} rounds, trees alternating; each number the median of the rounds'")
        else:
            trees["this tree"] = serve(args.repeats)
        print_rows("serve: per request", trees)
        print(f"\nload average after: {os.getloadavg()[0]:.2f}")
    elif args.mode == "choose":
        choose(args.world)
    elif args.mode == "test":
        test()
    elif args.mode == "carbon":
        carbon()
    elif args.mode == "worlds-train":
        worlds_train(args.candidate)
    else:
        batteries()


if __name__ == "__main__":
    main()
