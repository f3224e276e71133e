"""The members' training data: the price planner in the loop, the hindsight oracle as the target.

    PYTHONPATH=. nice -n 10 env OMP_NUM_THREADS=1 .venv/bin/python research/members/collect.py \
        [--out runs/members/data] [--draws 1] [--worlds A,B]

Per training world (`TRAINING_WORLDS`, 13 of the zoo's 41: `citylearn2022` and every tariff ×
export credit with one or two batteries, all four batteries among them; the shared 2-core machine
had no time to collect all 41), fold 1's SOURCES (1–5) over the TRAIN split (Aug–Dec) only,
``--draws`` episodes per source, every episode with its own home size: the load and the PV of each
home scaled by factors drawn log-uniformly in [0.5, 2] (seeded by the world's name). In each
episode:

* the price planner alone acts closed loop (`tools.world_zoo.price_planner_factory()`, the code
  path of research/worlds/price_planner.md's column), recording every observation o_t [28] and
  its action p_t (acting on row t + 1);
* the world's hindsight LP (`clients.sim.oracle.solve`) for that scaled home gives the oracle's
  action a*_{t+1} and stored energy e*_{t+1}; the *tracking* action y_t = (e*_{t+1} − e_t)/C
  (`trainer.blend_members.tracking_actions`) is what would bring the battery, where it actually is
  under the planner, to where the oracle has it one hour later.

One ``.npz`` per world under ``--out`` (skipped when present: the run resumes). Nothing of the
targets (6–17) or of the test months is read.
"""

from __future__ import annotations

import argparse
import sys
import time
import zlib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from clients.sim import oracle
from clients.sim.citylearn_data import OBSERVATION_NAMES, load_building
from clients.sim.splits import sources, split_rows
from clients.sim.worlds import World, world
from tools.world_zoo import price_planner_factory
from trainer.blend_members import tracking_actions

SPLIT = "train"
TRAINING_WORLDS = (
    "citylearn2022",
    "flat_noexp_3.3kwh",
    "flat_noexp_6.4kwh",
    "flat_fit_6.4kwh",
    "tou2022_noexp_10kwh",
    "tou2022_fit_13.5kwh",
    "tou_evening_noexp_3.3kwh",
    "tou_evening_fit_6.4kwh",
    "tou_twopeak_noexp_10kwh",
    "tou_twopeak_fit_13.5kwh",
    "dynamic_noexp_3.3kwh",
    "dynamic_fit_10kwh",
    "dynamic_fit_13.5kwh",
)
"""The worlds the members are fitted in (module docstring); every other world is new to them."""
SCALE_RANGE = (0.5, 2.0)
"""Home size factors on load and PV (log-uniform), the range the default's members trained on."""
_SOC = OBSERVATION_NAMES.index("electrical_storage_soc")


def _scales(name: str, draws: int, homes: int) -> NDArray[np.float64]:
    """[2, draws·homes] load and PV factors, seeded by the world's name (stable across runs)."""
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    low, high = np.log(SCALE_RANGE[0]), np.log(SCALE_RANGE[1])
    return np.exp(rng.uniform(low, high, size=(2, draws * homes)))


def _oracle_plan(
    the_world: World, building: int, load_scale: float, pv_scale: float
) -> oracle.Schedule:
    """The world's hindsight schedule for `building` with its load and PV scaled."""
    hours = oracle.world_hours(the_world, building, SPLIT)
    data = load_building(building)
    rows = split_rows(SPLIT)
    load = data.non_shiftable_load_kwh[rows].astype(np.float64) * load_scale
    pv = data.solar_generation_kwh[rows].astype(np.float64) * pv_scale
    hours = replace(hours, noop_net_kwh=load - pv)
    if the_world.emissions:  # the 2022 world: ½(bill + emission), each over its no-battery total
        noop_price, noop_emission = hours.noop_costs()
        return oracle.solve(hours, 0.5 / noop_price, 0.5 / noop_emission)
    return oracle.solve(hours, 1.0, 0.0)


def collect(the_world: World, draws: int) -> dict[str, Any]:
    """One world's episodes (module docstring) as arrays."""
    homes = [b for b in sources(1) for _ in range(draws)]
    env = the_world.env(SPLIT, homes)
    scales = _scales(the_world.name, draws, len(homes) // draws)
    planner = price_planner_factory()(env)  # the price_planner column's code path
    obs_rows: list[NDArray[np.float32]] = []
    planned: list[NDArray[np.float64]] = []
    obs = env.reset(load_scale=scales[0], pv_scale=scales[1])
    while True:
        action = planner(obs)
        obs_rows.append(obs)
        planned.append(action)
        step = env.step(action)
        if step.done:
            break
        obs = step.obs
    observations = np.stack(obs_rows, axis=1)  # [E, T, 28]
    capacity = the_world.battery.capacity_kwh
    oracle_action = np.empty((len(homes), observations.shape[1]))
    tracking = np.empty_like(oracle_action)
    for e, building in enumerate(homes):
        plan = _oracle_plan(the_world, building, float(scales[0, e]), float(scales[1, e]))
        oracle_action[e] = plan.actions[1:]
        stored_now = observations[e, :, _SOC].astype(np.float64) * capacity
        tracking[e] = tracking_actions(stored_now, plan.stored_kwh[1:], capacity)
    return {
        "obs": observations,
        "planner": np.stack(planned, axis=1),
        "oracle": oracle_action,
        "tracking": tracking,
        "building": np.array(homes),
        "scales": scales,
        "capacity_kwh": np.array(capacity),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--out", type=Path, default=Path("runs/members/data"))
    parser.add_argument("--draws", type=int, default=1)
    parser.add_argument("--worlds", help="comma-separated world names (default: TRAINING_WORLDS)")
    args = parser.parse_args(argv)
    names = args.worlds.split(",") if args.worlds else TRAINING_WORLDS
    try:
        chosen = [world(n) for n in names]
    except ValueError as error:
        print(f"collect: {error}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    for the_world in chosen:
        path = args.out / f"{the_world.name}.npz"
        if path.exists():
            continue
        started = time.perf_counter()
        arrays = collect(the_world, args.draws)
        np.savez_compressed(path.with_suffix(".tmp.npz"), **arrays)
        path.with_suffix(".tmp.npz").rename(path)
        print(f"{the_world.name}: {time.perf_counter() - started:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
