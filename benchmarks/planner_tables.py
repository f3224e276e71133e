"""The price planner's cold tables: CPU time per battery, and bytes, against another tree's code.

    PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python benchmarks/planner_tables.py \
        --baseline-tree /path/to/a/worktree/of/main [--batteries 200] [--points 33]

`bundles.planning.build_tables` of every battery of `benchmarks.fleet.draw_batteries` (the fleet's
mix, same seed) with the default chain (`clients.sim.sdp.default_policy`), built by this tree's
``bundles/planning.py`` and by the baseline tree's (loaded from its file, so both run in this one
process, interleaved battery by battery: a burst of other load hits both alike). Prints the CPU
time (``time.process_time``) per build, median and p99, and checks that every table of every
battery is the baseline's byte for byte (exit 1 naming the first that is not), a baseline from
before issue #29.3's faster plan put in this tree's layouts first (`in_this_layout`).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np

from benchmarks.fleet import SEED, draw_batteries
from clients.sim.sdp import default_policy

TABLES = ("stored_kwh", "balance_kwh", "unreachable", "expected_import_kwh")
TABLES_OF_CHAIN = ("mean_deficit_kwh", "transition")


def planning_of(tree: Path) -> ModuleType:
    """``tree``'s ``bundles/planning.py`` as a module of its own (numpy only, no package)."""
    spec = importlib.util.spec_from_file_location("baseline_planning", tree / "bundles/planning.py")
    if spec is None or spec.loader is None:
        raise SystemExit(f"no bundles/planning.py in {tree}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def in_this_layout(tables: object) -> dict[str, np.ndarray]:
    """A tree's tables by name, those of a tree before issue #29.3's faster plan (b and +inf/0
    [S_j, S_i, 1], G [24, S_j, S_i, bins]) put in this tree's layouts (`bundles.planning.
    PlannerTables`: [S_j, 1, S_i], reach as booleans, G [24, S_j, bins, S_i] +inf out of reach)."""
    arrays = {name: getattr(tables, name) for name in (*TABLES, *TABLES_OF_CHAIN)}
    balance, unreachable = arrays["balance_kwh"], arrays["unreachable"]
    if balance.shape[1] == 1:  # this tree's layouts already
        return arrays
    out_of_reach = unreachable[:, :, 0] == np.inf  # [j, i]
    expected = np.where(out_of_reach[None, :, :, None], np.inf, arrays["expected_import_kwh"])
    arrays["balance_kwh"] = np.ascontiguousarray(balance[:, :, 0][:, None, :])
    arrays["unreachable"] = np.ascontiguousarray(out_of_reach[:, None, :])
    arrays["expected_import_kwh"] = np.ascontiguousarray(expected.transpose(0, 1, 3, 2))
    return arrays


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--baseline-tree", type=Path, required=True)
    parser.add_argument("--batteries", type=int, default=200)
    parser.add_argument("--points", type=int, default=33, help="stored-energy grid points")
    args = parser.parse_args()
    import bundles.planning as this

    trees = {"baseline": planning_of(args.baseline_tree.resolve()), "this tree": this}
    policy = default_policy()
    chains = {label: module.DeficitChain.from_policy(policy) for label, module in trees.items()}
    batteries = draw_batteries(np.random.default_rng(SEED), args.batteries)
    print(f"load average before: {os.getloadavg()[0]:.2f} (a shared machine: CPU, not wall)")
    times: dict[str, list[float]] = {label: [] for label in trees}
    nbytes = 0
    for index, drawn in enumerate(batteries):
        built = {}
        for label, module in trees.items():
            model = module.HomeBattery(
                drawn["capacity_kwh"],
                drawn["charge_kw"],
                drawn.get("discharge_kw"),
                drawn["reserve_soc"],
                drawn["efficiency"],
            ).model()
            started = time.process_time()
            built[label] = module.build_tables(chains[label], model, args.points)
            times[label].append(1000.0 * (time.process_time() - started))
        baseline = in_this_layout(built["baseline"])
        for name in (*TABLES, *TABLES_OF_CHAIN):
            if baseline[name].tobytes() != getattr(built["this tree"], name).tobytes():
                raise SystemExit(f"battery {index} {drawn}: {name} differs from the baseline's")
        nbytes = max(nbytes, sum(getattr(built["this tree"], n).nbytes for n in TABLES))
    print(f"\n{len(batteries)} batteries, {args.points} points: build_tables CPU ms")
    print("| tree | median | p99 |")
    print("|---|---|---|")
    for label, spent in times.items():
        print(f"| {label} | {np.median(spent):.2f} | {np.percentile(spent, 99):.2f} |")
    print(
        f"\nevery table of every battery byte for byte the baseline's; at most {nbytes} bytes each"
    )
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
