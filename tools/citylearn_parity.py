"""Check Chorus's simulator against CityLearn 2.1.2, step for step, over whole splits.

For each action sequence (no-op, RBC_ToU closed loop, a fixed uniform-random sequence) it runs the
chosen buildings in one `citylearn.citylearn.CityLearnEnv` and in
`clients.sim.vec_env.VecBatteryEnv`, then compares price and emission costs (with and without the
battery), the SoC and net consumption trajectories and all 28 observations. Exit status 1 if a
tolerance is exceeded.

CityLearn is never a Chorus dependency; run this in a scratch venv. CityLearn 2.1.2 pins
pandas==1.3.5 and so was written for numpy 1.x; under numpy ≥ 2 (NEP 50) its scalar arithmetic
silently drops to float32 (degraded capacity, start-of-hour energy), which moves its SoC by up to
~4e-4 over a year. Use numpy < 2 for the reference::

    python3 -m venv /tmp/cl-venv
    /tmp/cl-venv/bin/pip install --no-deps CityLearn==2.1.2
    /tmp/cl-venv/bin/pip install 'numpy<2' 'pandas<2.3' gym torch pillow matplotlib simplejson
    /tmp/cl-venv/bin/python tools/citylearn_parity.py --buildings 1,6,11,17 --split full
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

# The scratch venv does not have Chorus installed; import it from this checkout.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clients.sim.baselines import rbc_tou
from clients.sim.splits import parse_buildings, split_rows
from clients.sim.vec_env import NET_INDEX, SOC_INDEX, VecBatteryEnv

COST_RTOL = 1e-3
SOC_ATOL = 1e-4
SCHEMA = "citylearn_challenge_2022_phase_all"


def run_citylearn(
    buildings: list[int], split: str, sequence: str, random_actions: np.ndarray
) -> dict[str, Any]:
    """Run CityLearn over `split`; return its trajectories, costs and speed."""
    from citylearn.citylearn import CityLearnEnv

    rows = split_rows(split)
    env = CityLearnEnv(
        SCHEMA,
        buildings=[f"Building_{b}" for b in buildings],
        simulation_start_time_step=rows.start,
        simulation_end_time_step=rows.stop - 1,
    )
    obs = [np.array(env.reset(), dtype=np.float64)]
    actions = [np.zeros(len(buildings))]
    start = time.perf_counter()
    done = False
    while not done:
        action = _sequence_action(sequence, obs[-1], random_actions, len(obs))
        observation, _, done, _ = env.step([[float(a)] for a in action])
        obs.append(np.array(observation, dtype=np.float64))
        actions.append(action)
    seconds = time.perf_counter() - start
    result: dict[str, Any] = {
        "obs": np.stack(obs, axis=1),  # [B, T, 28]
        "actions": np.stack(actions, axis=1),
        "steps_per_second": (len(obs) - 1) * len(buildings) / seconds,
    }
    costs = []
    for b in env.buildings:
        net = np.asarray(b.net_electricity_consumption, dtype=np.float64)
        noop = np.asarray(b.net_electricity_consumption_without_storage, dtype=np.float64)
        price = np.asarray(b.pricing.electricity_pricing, dtype=np.float64)
        carbon = np.asarray(b.carbon_intensity.carbon_intensity, dtype=np.float64)
        costs.append(
            [
                np.sum(price * np.maximum(net, 0.0)),
                np.sum(carbon * np.maximum(net, 0.0)),
                np.sum(price * np.maximum(noop, 0.0)),
                np.sum(carbon * np.maximum(noop, 0.0)),
            ]
        )
    result["costs"] = np.array(costs)  # [B, 4]
    result["soc"] = np.stack([np.asarray(b.electrical_storage.soc) for b in env.buildings])
    result["net"] = np.stack([np.asarray(b.net_electricity_consumption) for b in env.buildings])
    return result


def _sequence_action(
    sequence: str, last_obs: np.ndarray, random_actions: np.ndarray, t: int
) -> np.ndarray:
    """The action of `sequence` at step `t` for every building, the same for both simulators."""
    if sequence == "rbc_tou":
        return rbc_tou(last_obs)
    if sequence == "random":
        return random_actions[:, t]
    return np.zeros(len(last_obs))


def run_chorus(
    buildings: list[int], split: str, sequence: str, random_actions: np.ndarray
) -> dict[str, Any]:
    """Run VecBatteryEnv over `split` with the same sequence."""
    env = VecBatteryEnv(buildings, split)
    obs = [env.reset().astype(np.float64)]
    actions = [np.zeros(len(buildings))]
    soc, net = [env.soc], [env.net_kwh]
    done = False
    while not done:
        action = _sequence_action(sequence, obs[-1], random_actions, len(obs))
        step = env.step(action)
        done = step.done
        obs.append(step.obs.astype(np.float64))
        actions.append(action)
        soc.append(env.soc)
        net.append(env.net_kwh)
    costs = env.costs()
    return {
        "obs": np.stack(obs, axis=1),
        "actions": np.stack(actions, axis=1),
        "costs": np.stack(
            [
                costs.price_cost,
                costs.emission_cost,
                costs.noop_price_cost,
                costs.noop_emission_cost,
            ],
            axis=1,
        ),
        "soc": np.stack(soc, axis=1),
        "net": np.stack(net, axis=1),
    }


def main(argv: list[str] | None = None) -> int:
    """Compare the two simulators; print one line per (building, sequence)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--buildings", default="1,6,11,17", help="e.g. 1,6,11,17 or 1-17")
    parser.add_argument("--split", default="full", choices=["train", "test", "full"])
    parser.add_argument("--sequences", default="noop,rbc_tou,random")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random sequence")
    args = parser.parse_args(argv)
    buildings = parse_buildings(args.buildings)
    rows = split_rows(args.split)
    random_actions = np.random.default_rng(args.seed).uniform(
        -1.0, 1.0, (len(buildings), rows.stop - rows.start)
    )
    print(
        f"numpy {np.__version__}; split {args.split}; tolerances: cost {COST_RTOL}, SoC {SOC_ATOL}"
    )
    if int(np.__version__.split(".")[0]) >= 2:
        print(
            "warning: numpy >= 2 changes CityLearn 2.1.2's arithmetic (see this file's docstring)"
        )
    header = (
        "sequence  building  rel_price  rel_emission  rel_noop  max|dSoC|  max|dNet|  max|dObs|"
    )
    print(header + "  action_mismatch")
    ok = True
    for sequence in args.sequences.split(","):
        reference = run_citylearn(buildings, args.split, sequence, random_actions)
        ours = run_chorus(buildings, args.split, sequence, random_actions)
        rel = np.abs(ours["costs"] - reference["costs"]) / np.abs(reference["costs"])
        other = [i for i in range(reference["obs"].shape[2]) if i not in (SOC_INDEX, NET_INDEX)]
        for i, building in enumerate(buildings):
            soc_error = np.max(np.abs(ours["soc"][i] - reference["soc"][i]))
            net_error = np.max(np.abs(ours["net"][i] - reference["net"][i]))
            obs_error = np.max(np.abs(ours["obs"][i][:, other] - reference["obs"][i][:, other]))
            mismatches = int(np.sum(ours["actions"][i] != reference["actions"][i]))
            print(
                f"{sequence:9} {building:8d}  {rel[i, 0]:9.2e}  {rel[i, 1]:12.2e}  "
                f"{max(rel[i, 2], rel[i, 3]):8.2e}  {soc_error:9.2e}  {net_error:9.2e}  "
                f"{obs_error:9.2e}  {mismatches:15d}"
            )
            ok &= bool(np.all(rel[i] <= COST_RTOL) and soc_error <= SOC_ATOL)
        print(f"# CityLearn ran {reference['steps_per_second']:.0f} building-steps/s")
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
