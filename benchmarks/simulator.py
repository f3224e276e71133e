"""Throughput of `clients.sim.vec_env.VecBatteryEnv` in building-steps/s, beside CityLearn's.

    OMP_NUM_THREADS=1 python benchmarks/simulator.py                 # 1, 100 and 10 000 copies
    OMP_NUM_THREADS=1 python benchmarks/simulator.py --copies 1,1000 --seconds 5

One building-step is one building simulated for one hour. Each measurement steps the environment
with uniform-random actions for at least `--seconds` (resetting at the end of the split); the median
of `--repeats` measurements is reported, and action generation is outside the timed region.
numpy's elementwise kernels are single-threaded, so this measures one core. When `citylearn` is
importable (it is never a Chorus dependency; see tools/citylearn_parity.py), CityLearn 2.1.2's rate
on the same building and split is measured in the same run and printed beside ours.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(
    0, str(Path(__file__).resolve().parents[1])
)  # run from a checkout, installed or not

from clients.sim.splits import split_rows
from clients.sim.vec_env import VecBatteryEnv

ACTION_BLOCK = 64
"""Distinct random action rows, cycled, so 10 000 copies do not need a year of actions in memory."""


def measure_chorus(building: int, split: str, copies: int, seconds: float) -> float:
    """Building-steps per second of one timed run of `copies` copies of `building`."""
    env = VecBatteryEnv([building], split, copies=copies)
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, (ACTION_BLOCK, env.num_envs))
    env.reset()
    steps, elapsed = 0, 0.0
    while elapsed < seconds:
        start = time.perf_counter()
        for _ in range(ACTION_BLOCK):
            if env.step(actions[steps % ACTION_BLOCK]).done:
                env.reset()
            steps += 1
        elapsed += time.perf_counter() - start
    return steps * env.num_envs / elapsed


def measure_citylearn(building: int, split: str, seconds: float) -> float | None:
    """CityLearn's building-steps per second for one building, or None if it is not installed."""
    try:
        from citylearn.citylearn import CityLearnEnv
    except ImportError:
        return None
    rows = split_rows(split)
    env = CityLearnEnv(
        "citylearn_challenge_2022_phase_all",
        buildings=[f"Building_{building}"],
        simulation_start_time_step=rows.start,
        simulation_end_time_step=rows.stop - 1,
    )
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, ACTION_BLOCK)
    env.reset()
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, done, _ = env.step([[float(actions[steps % ACTION_BLOCK])]])
        steps += 1
        if done:
            env.reset()
    return steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print a table (or JSON)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--copies", default="1,100,10000", help="comma-separated copy counts")
    parser.add_argument("--building", type=int, default=6)
    parser.add_argument("--split", default="train", choices=["train", "test", "full"])
    parser.add_argument("--seconds", type=float, default=2.0, help="minimum time per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args(argv)

    results: dict[str, float | None] = {}
    for copies in (int(c) for c in args.copies.split(",")):
        rates = [
            measure_chorus(args.building, args.split, copies, args.seconds)
            for _ in range(args.repeats)
        ]
        results[f"chorus_{copies}"] = statistics.median(rates)
    results["citylearn_1"] = measure_citylearn(args.building, args.split, args.seconds)

    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print(f"numpy {np.__version__}; building {args.building}, split {args.split}")
    print(f"{'simulator':<10} {'copies':>7} {'building-steps/s':>17}")
    for key, rate in results.items():
        name, count = key.split("_")
        text = "not installed" if rate is None else f"{rate:,.0f}"
        print(f"{name:<10} {count:>7} {text:>17}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
