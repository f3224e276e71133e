"""`chorus simulate`: run a rule-based controller on the simulator and report its costs.

    chorus simulate --buildings 6-10 --split test --policy rbc_tou          # table
    chorus simulate --buildings 6-10 --split test --policy rbc_tou --json   # JSON list
    chorus simulate --buildings 6 --policy rbc_chorus --out runs/sim        # + trajectory.csv
    chorus simulate --buildings 6-10 --split test --policy oracle           # the hindsight bound
    chorus simulate --buildings 6-10 --policy oracle --no-grid-charging     # self-consumption only
    chorus simulate --buildings 6-10 --split test --bound                   # + share of savings
    chorus simulate --buildings 6-17 --policy sdp --fit-buildings 1-5       # the stochastic DP

The table lists each building's costs and normalised score, the totals, then the ratio-of-sums
score of the set (docs/design.md §4). Needs only numpy (the `serve` extra).
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import numpy as np
from numpy.typing import NDArray

from clients.sim import oracle, sdp
from clients.sim.baselines import POLICIES, BatchPolicy, noop
from clients.sim.costs import Costs, ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.splits import DEFAULT_BUILDINGS, SPLITS, parse_buildings
from clients.sim.vec_env import NET_INDEX, SOC_INDEX, VecBatteryEnv

if TYPE_CHECKING:
    from _csv import Writer

ORACLE = "oracle"
"""The `--policy` that solves the hindsight-optimal LP instead of running a controller."""
SDP = "sdp"
"""The `--policy` fitted first: the stochastic-DP controller of `clients.sim.sdp`."""
TRAJECTORY_FILE = "trajectory.csv"
"""What `--out DIR` holds, as `chorus drive --out` names its trajectory."""
TRAJECTORY_COLUMNS = (
    "building",
    "row",
    "month",
    "day_type",
    "hour",
    "action",
    "electrical_storage_soc",
    "net_electricity_consumption_kwh",
    "price_cost",
    "emission_cost",
)
COST_FIELDS = ("price_cost", "emission_cost", "noop_price_cost", "noop_emission_cost")


def _building_list(text: str) -> list[int]:
    try:
        return parse_buildings(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the `simulate` subcommand to the `chorus` parser."""
    parser = sub.add_parser(
        "simulate",
        help="run a rule-based controller on the CityLearn 2022 simulator",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    parser.add_argument(
        "--buildings",
        type=_building_list,
        default=_building_list(DEFAULT_BUILDINGS),
        help=f"buildings as a list of numbers and ranges (default: {DEFAULT_BUILDINGS}, the "
        "held-out set)",
    )
    parser.add_argument(
        "--split", choices=sorted(SPLITS), default="test", help="data split (default: test)"
    )
    parser.add_argument(
        "--policy",
        choices=sorted([*POLICIES, ORACLE, SDP]),
        default="rbc_tou",
        help="controller (default: rbc_tou); 'oracle' is the hindsight-optimal LP, a lower bound "
        "for every controller (clients/sim/oracle.py; needs scipy, the train extra); 'sdp' the "
        "stochastic dynamic program fitted on --fit-buildings (clients/sim/sdp.py)",
    )
    parser.add_argument(
        "--fit-buildings",
        type=_building_list,
        metavar="LIST",
        help="with --policy sdp: the buildings whose train split (Aug-Dec) it is fitted on "
        "(default: 1-5, fold 1's sources, the embedded default's; a few seconds)",
    )
    parser.add_argument(
        "--no-grid-charging",
        action="store_true",
        help="with --policy oracle: the LP may store only each hour's PV surplus, never grid "
        "energy; its optimum is the best self-consumption alone can do, and its distance to the "
        "unrestricted bound what grid arbitrage is worth at most",
    )
    parser.add_argument(
        "--bound",
        action="store_true",
        help="also report the hindsight bound and the share of achievable savings, (1 - score) / "
        "(1 - bound), beside every score (2 LPs per building, seconds each; needs scipy)",
    )
    parser.add_argument(
        "--json", action="store_true", help="print a JSON list of per-building results instead"
    )
    parser.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        help=f"also write the hourly trajectory of every building to DIR/{TRAJECTORY_FILE}",
    )
    parser.set_defaults(func=run)


def simulate(
    buildings: Sequence[int], split: str, policy: BatchPolicy, trajectory: TextIO | None = None
) -> Costs:
    """Run `policy` closed-loop on every building over `split`; optionally write the trajectory.

    Returns:
        Per-building costs, in the order of `buildings`.
    """
    env = VecBatteryEnv(buildings, split)
    if trajectory is None:
        return run_policy(env, policy)
    writer = csv.writer(trajectory)
    writer.writerow(TRAJECTORY_COLUMNS)
    return run_policy(env, policy, observe=functools.partial(_write_rows, writer))


def _write_rows(
    writer: Writer, env: VecBatteryEnv, obs: NDArray[np.float32], action: NDArray[np.float64]
) -> None:
    """One CSV line per building for the row just simulated; `action` is what acted on it."""
    names = env.observation_names
    row = int(env.data_rows[env.t])
    net = env.net_kwh
    price = np.maximum(net, 0.0) * obs[:, names.index("electricity_pricing")]
    emission = np.maximum(net, 0.0) * obs[:, names.index("carbon_intensity")]
    for e, building in enumerate(env.buildings):
        writer.writerow(
            [
                building,
                row,
                int(obs[e, names.index("month")]),
                int(obs[e, names.index("day_type")]),
                int(obs[e, names.index("hour")]),
                f"{action[e]:.6g}",
                f"{obs[e, SOC_INDEX]:.6g}",
                f"{obs[e, NET_INDEX]:.6g}",
                f"{price[e]:.6g}",
                f"{emission[e]:.6g}",
            ]
        )


def results_table(
    buildings: Sequence[int], costs: Costs, bounds: oracle.Bounds | None = None
) -> str:
    """Format per-building costs, scores and the set's ratio-of-sums score as a text table.

    With `bounds`, every score gets the hindsight bound and the share of achievable savings.
    """
    header = f"{'building':>8}  {'price $':>10}  {'emission kg':>11}  "
    header += f"{'noop price $':>12}  {'noop em. kg':>11}  {'score':>6}"
    header += "" if bounds is None else f"  {'bound':>6}  {'share':>6}"
    lines = [header]
    for i, building in enumerate(buildings):
        line = (
            f"{building:>8}  {costs.price_cost[i]:>10.2f}  {costs.emission_cost[i]:>11.2f}  "
            f"{costs.noop_price_cost[i]:>12.2f}  {costs.noop_emission_cost[i]:>11.2f}  "
            f"{costs.score[i]:>6.4f}"
        )
        if bounds is not None:
            share = oracle.savings_share(float(costs.score[i]), float(bounds.per_building[i]))
            line += f"  {bounds.per_building[i]:>6.4f}  {share:>6.1%}"
        lines.append(line)
    totals = [float(np.sum(getattr(costs, name))) for name in COST_FIELDS]
    lines.append(
        f"{'total':>8}  {totals[0]:>10.2f}  {totals[1]:>11.2f}  {totals[2]:>12.2f}  "
        f"{totals[3]:>11.2f}"
    )
    score = ratio_of_sums_score(costs)
    lines.append(f"ratio-of-sums score of the {len(buildings)} buildings: {score:.4f}")
    if bounds is not None:
        share = oracle.savings_share(score, bounds.set_score)
        lines.append(
            f"hindsight bound of the set: {bounds.set_score:.4f}; "
            f"share of achievable savings: {share:.1%}"
        )
    return "\n".join(lines)


def results_json(
    buildings: Sequence[int], costs: Costs, bounds: oracle.Bounds | None = None
) -> list[dict[str, float | int]]:
    """Per-building result objects, as `chorus simulate --json` prints them (design §4).

    With `bounds`, each object also has `hindsight_bound` and `savings_share`.
    """
    rows: list[dict[str, float | int]] = []
    for i, building in enumerate(buildings):
        row: dict[str, float | int] = {"building": building}
        row.update({name: float(getattr(costs, name)[i]) for name in COST_FIELDS})
        row["score"] = float(costs.score[i])
        if bounds is not None:
            row["hindsight_bound"] = float(bounds.per_building[i])
            row["savings_share"] = oracle.savings_share(row["score"], row["hindsight_bound"])
        rows.append(row)
    return rows


def run(args: argparse.Namespace) -> int:
    """Entry point of `chorus simulate`; returns the exit code."""
    if args.no_grid_charging and args.policy != ORACLE:
        print(
            "chorus simulate: --no-grid-charging applies to --policy oracle only", file=sys.stderr
        )
        return 2
    if args.fit_buildings is not None and args.policy != SDP:
        print("chorus simulate: --fit-buildings applies to --policy sdp only", file=sys.stderr)
        return 2
    fit_buildings: Sequence[int] = args.fit_buildings or sdp.DEFAULT_FIT_BUILDINGS
    if args.policy != SDP:
        policy: BatchPolicy = POLICIES.get(args.policy, noop)  # the oracle runs no policy
    elif args.fit_buildings is None:
        policy = sdp.default_policy()
    else:
        policy = sdp.fit_on(fit_buildings, "train")
    if args.policy == ORACLE:
        if args.out is not None:
            print("chorus simulate: --out is not available for --policy oracle", file=sys.stderr)
            return 2
        try:
            grid_charging = not args.no_grid_charging
            costs = oracle.set_schedules(
                args.buildings, args.split, grid_charging=grid_charging
            ).costs
        except oracle.OracleUnavailable as error:  # scipy missing: an install to fix, exit 2
            print(f"chorus simulate: {error}", file=sys.stderr)
            return 2
    elif args.out is None:
        costs = simulate(args.buildings, args.split, policy)
    else:
        path = args.out / TRAJECTORY_FILE
        try:
            args.out.mkdir(parents=True, exist_ok=True)
            with path.open("w", newline="", encoding="utf-8") as trajectory:
                costs = simulate(args.buildings, args.split, policy, trajectory)
        except OSError as error:
            print(f"chorus simulate: cannot write {path}: {error}", file=sys.stderr)
            return 1
    bounds = _bounds(args.buildings, args.split) if args.bound else None
    if args.json:
        print(json.dumps(results_json(args.buildings, costs, bounds), indent=2))
    else:
        storage = " (no grid charging)" if args.no_grid_charging else ""
        if args.policy == SDP:
            storage = f" (fitted on buildings {','.join(map(str, fit_buildings))}, train split)"
        print(f"policy {args.policy}{storage}, split {args.split}")
        print(results_table(args.buildings, costs, bounds))
    return 0


def _bounds(buildings: Sequence[int], split: str) -> oracle.Bounds | None:
    """The hindsight bounds, or None (and a note on stderr) with only the `serve` extra."""
    try:
        return oracle.hindsight_bounds(buildings, split)
    except oracle.OracleUnavailable as error:
        print(f"chorus simulate: no share of achievable savings: {error}", file=sys.stderr)
        return None
