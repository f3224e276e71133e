"""The home bundle's blend, chosen on fold 1's sources over the train split only (issue #29.1).

    PYTHONPATH=. .venv/bin/python tools/home_blend.py [--worlds A,B] [--out runs/home_blend]

The home bundle blends its price planner's plan with the ``sdp`` member (the stationary DP of the
2022 tariff and battery) as (1 − β)·member + β·plan. This runs β = 1.0 and β = 0.9 in-process as
the bridge serves them (`tools/world_zoo.home_policy`: the contexts of the required-only readings)
on fold 1's source buildings over the train split (Aug–Dec), in a few worlds of the zoo, and prints
each world's score (bill / bill without battery; ½(price + emission) in citylearn2022). Nothing of
the target buildings or the test months is looked at.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from bundles.manifest import PRICE_PLANNER_FILE, read_manifest
from bundles.planning import PlannerFile
from clients.sim.costs import world_score
from clients.sim.rollout import run_policy
from clients.sim.splits import sources
from clients.sim.worlds import world
from tools.world_zoo import HOME, home_policy
from trainer.price_planner_export import add_price_planner

WORLDS = "dynamic_fit_10kwh,tou_evening_noexp_6.4kwh,flat_fit_3.3kwh,tou2022_noexp_6.4kwh"
SDP = HOME.parent / "sdp"


def bundle_with_blend(blend: float, out: Path) -> Path:
    """The home bundle itself at 1.0; else a copy of it at `blend` under `out`."""
    if blend == read_manifest(HOME).planner_blend:
        return HOME
    path = out / f"home_blend_{blend:g}"
    if not path.exists():
        planner = PlannerFile.from_bytes((HOME / PRICE_PLANNER_FILE).read_bytes())
        add_price_planner(SDP, path, planner, blend, price_observation=False)
    return path


def main() -> int:
    parser = argparse.ArgumentParser(prog="tools/home_blend.py")
    parser.add_argument("--worlds", default=WORLDS)
    parser.add_argument("--blends", default="1.0,0.9")
    parser.add_argument("--out", type=Path, default=Path("runs/home_blend"))
    args = parser.parse_args()
    blends = [float(b) for b in args.blends.split(",")]
    homes = list(sources(1))
    print(f"fold 1 sources {homes}, train split; score per world (lower is better)")
    print("world | " + " | ".join(f"blend {b:g}" for b in blends))
    for name in args.worlds.split(","):
        the_world = world(name)
        cells = []
        for blend in blends:
            started = time.perf_counter()
            env = the_world.env("train", homes)
            costs = run_policy(env, home_policy(env, bundle_with_blend(blend, args.out)))
            score = world_score(costs, the_world.emissions)
            cells.append(f"{score:.4%}")
            print(
                f"  {name} blend {blend:g}: {score:.4%} ({time.perf_counter() - started:.0f} s)",
                file=sys.stderr,
            )
        print(f"{name} | " + " | ".join(cells), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
