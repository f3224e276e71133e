"""The world table: every world of `clients.sim.worlds.zoo()` with its baselines and its bound.

    python -m clients.sim.zoo --list                         # the world names
    python -m clients.sim.zoo --worlds citylearn2022,flat_fit_10kwh --fold 1
    PYTHONPATH=. python tools/world_zoo.py                   # + the default bundle, in-process

Per world, on the test split (Jan–Jul) of the homes (fold 1's 10 targets by default): no battery
(100 %), the best tariff-aware simple rule, `mpc_persistence` (`clients.sim.mpc`), any policies
the caller adds (``extra``: the default bundle, a planner), the world's hindsight bound
(`clients.sim.oracle.world_bounds`), each one's share of the achievable savings and its worst
home (the highest per-home score, and its share of that home's own bound).

**The best simple rule** of a world is chosen on the fold's *sources* over the *train* split
(Aug–Dec): every candidate of `clients.sim.baselines` (`rbc_tou`, `rbc_chorus` and the
`price_rank_rule` grid, `price_rule_names()`) runs on the sources under the world's tariff and
battery, and the lowest world score there wins. Nothing about the targets or the test months is
looked at; the table prints what was chosen.

A policy is built per run by a `PolicyFactory` from the environment (it may read the env's prices
and batteries: the rules and the MPC know the world's tariff). Results are cached under
``--cache-dir`` in ``.npz`` files keyed by a hash of the world, the homes, the split and the
policy's name (and a caller's ``version`` for extra policies), so a second run is seconds.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from clients.sim import oracle
from clients.sim.baselines import (
    POLICIES,
    BatchPolicy,
    for_capacity,
    price_rank_rule,
    price_rule_names,
)
from clients.sim.costs import Costs, world_score, world_scores
from clients.sim.mpc import HORIZON_HOURS, MpcPersistence
from clients.sim.rollout import run_policy
from clients.sim.splits import parse_buildings, sources, targets
from clients.sim.vec_env import VecBatteryEnv
from clients.sim.worlds import World, world, world_names, zoo

FloatArray = NDArray[np.float64]
PolicyFactory = Callable[[VecBatteryEnv], BatchPolicy]
"""Builds a fresh policy for one run of an environment (it may read its prices and batteries)."""
CACHE_VERSION = 1
"""Bump when a policy or the physics changes what a cached result would be."""
DEFAULT_CACHE_DIR = Path("runs/world_cache")
TEST_SPLIT = "test"
CHOICE_SPLIT = "train"


def prices_ahead(env: VecBatteryEnv, prices: FloatArray, hours: int = HORIZON_HOURS) -> FloatArray:
    """[E, hours] the prices of the rows the next `hours` actions act on (the last row repeats
    past the episode's end)."""
    rows = np.minimum(np.arange(env.t + 1, env.t + 1 + hours), env.episode_length)
    result: FloatArray = prices[rows].T
    return result


def price_rule_factory(charge_hours: int, discharge_hours: int) -> PolicyFactory:
    """`clients.sim.baselines.price_rank_rule` bound to an environment's tariff and batteries."""

    def factory(env: VecBatteryEnv) -> BatchPolicy:
        prices = env.import_per_kwh
        capacity = np.array([b.capacity_kwh for b in env.batteries])
        power = np.array([b.nominal_power_kw for b in env.batteries])

        def policy(obs: NDArray[np.floating]) -> FloatArray:
            ahead = prices_ahead(env, prices)
            return price_rank_rule(obs, ahead, capacity, power, charge_hours, discharge_hours)

        return policy

    return factory


def _capacity_rule(name: str) -> PolicyFactory:
    def factory(env: VecBatteryEnv) -> BatchPolicy:
        (capacity,) = {b.capacity_kwh for b in env.batteries}
        return for_capacity(POLICIES[name], capacity)

    return factory


def rule_candidates() -> dict[str, PolicyFactory]:
    """Every simple rule a world's best rule is chosen from."""
    candidates = {name: _capacity_rule(name) for name in ("rbc_tou", "rbc_chorus")}
    for name in price_rule_names():
        cheap, dear = name.split("_")
        charge, discharge = int(cheap.removeprefix("cheap")), int(dear.removeprefix("dear"))
        candidates[name] = price_rule_factory(charge, discharge)
    return candidates


def _mpc(env: VecBatteryEnv) -> BatchPolicy:
    return MpcPersistence(env)


def _noop(env: VecBatteryEnv) -> BatchPolicy:
    return POLICIES["noop"]


@dataclass(frozen=True)
class Cache:
    """Costs of (world, homes, split, policy) runs as ``.npz`` files under `root`."""

    root: Path | None

    def costs(self, key: Mapping[str, object], compute: Callable[[], Costs]) -> Costs:
        if self.root is None:
            return compute()
        digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:24]
        path = self.root / f"{digest}.npz"
        if path.exists():
            with np.load(path) as data:
                return Costs(*(np.array(data[f]) for f in _COST_FIELDS))
        costs = compute()
        self.root.mkdir(parents=True, exist_ok=True)
        np.savez(path, **{f: getattr(costs, f) for f in _COST_FIELDS})
        return costs


_COST_FIELDS = ("price_cost", "emission_cost", "noop_price_cost", "noop_emission_cost")


def run(
    the_world: World,
    factory: PolicyFactory,
    homes: Sequence[int],
    split: str,
    name: str,
    cache: Cache,
    version: str = "",
) -> Costs:
    """Costs of the policy `factory` builds, closed loop on the world's `homes` over `split`."""
    key = {
        "world": the_world.key(),
        "homes": list(homes),
        "split": split,
        "policy": name,
        "version": f"{CACHE_VERSION}:{version}",
    }

    def compute() -> Costs:
        env = the_world.env(split, homes)
        return run_policy(env, factory(env))

    return cache.costs(key, compute)


@dataclass(frozen=True)
class Choice:
    """A world's best simple rule and what it was chosen on."""

    rule: str
    scores: dict[str, float]
    """Every candidate's world score on the sources' train split."""


def choose_rule(the_world: World, fold_sources: Sequence[int], cache: Cache) -> Choice:
    """The candidate with the lowest world score on `fold_sources` over the train split."""
    scores = {
        name: world_score(
            run(the_world, factory, fold_sources, CHOICE_SPLIT, name, cache), the_world.emissions
        )
        for name, factory in rule_candidates().items()
    }
    return Choice(min(scores, key=scores.__getitem__), scores)


@dataclass(frozen=True)
class Result:
    """One policy's scores in one world."""

    score: float
    per_home: FloatArray


@dataclass(frozen=True)
class WorldRow:
    world: World
    homes: tuple[int, ...]
    choice: Choice
    results: dict[str, Result | None]
    """None: not run in this world (``--mpc-worlds``)."""
    bounds: oracle.Bounds


def world_row(
    the_world: World,
    homes: Sequence[int],
    fold_sources: Sequence[int],
    cache: Cache,
    *,
    mpc: bool | None = True,
    extra: Mapping[str, tuple[PolicyFactory, str]] | None = None,
) -> WorldRow:
    """Everything the table shows of one world (`extra`: name → (factory, cache version));
    ``mpc=None`` leaves the MPC's column empty in this world, ``False`` drops it."""
    choice = choose_rule(the_world, fold_sources, cache)
    policies: dict[str, tuple[PolicyFactory, str, str]] = {
        "no battery": (_noop, "noop", ""),
        "best rule": (rule_candidates()[choice.rule], choice.rule, ""),
    }
    if mpc:
        policies["mpc_persistence"] = (_mpc, "mpc_persistence", "")
    for name, (factory, version) in (extra or {}).items():
        policies[name] = (factory, name, version)
    results: dict[str, Result | None] = {}
    if mpc is None:
        results["mpc_persistence"] = None
    for label, (factory, name, version) in policies.items():
        costs = run(the_world, factory, homes, TEST_SPLIT, name, cache, version)
        results[label] = Result(
            world_score(costs, the_world.emissions), world_scores(costs, the_world.emissions)
        )
    bounds = oracle.world_bounds(the_world, homes, TEST_SPLIT, cache.root)
    return WorldRow(the_world, tuple(homes), choice, results, bounds)


def _cell(result: Result | None, bounds: oracle.Bounds) -> str:
    if result is None:
        return "not run"
    share = oracle.savings_share(result.score, bounds.set_score)
    return f"{result.score:.2%} ({share:.0%})"


def _worst(result: Result | None, bounds: oracle.Bounds, homes: Sequence[int]) -> str:
    if result is None:
        return "not run"
    worst = int(np.argmax(result.per_home))
    share = oracle.savings_share(float(result.per_home[worst]), float(bounds.per_building[worst]))
    return f"{result.per_home[worst]:.1%} (b{homes[worst]}, {share:.0%})"


def table(rows: Sequence[WorldRow]) -> str:
    """A markdown table: per world, each policy's score (share of achievable savings), the bound,
    the chosen rule, and per policy the worst home."""
    order = ["no battery", "best rule", "mpc_persistence", *(k for r in rows for k in r.results)]
    labels = [label for label in dict.fromkeys(order) if any(label in r.results for r in rows)]
    scored = [label for label in labels if label != "no battery"]
    header = ["world", "bound", *scored, "best rule (chosen on sources' train)"]
    header += [f"worst home: {label}" for label in scored]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [row.world.name, f"{row.bounds.set_score:.2%}"]
        cells += [_cell(row.results.get(label), row.bounds) for label in scored]
        cells.append(f"{row.choice.rule} ({row.choice.scores[row.choice.rule]:.2%})")
        cells += [_worst(row.results.get(label), row.bounds, row.homes) for label in scored]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def choices_table(rows: Sequence[WorldRow]) -> str:
    """What each world's rule choice looked at: every candidate's score on the sources' train
    split (the lowest, chosen, in bold)."""
    names = list(rows[0].choice.scores)
    lines = ["| world | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]
    for row in rows:
        cells = [
            f"**{row.choice.scores[n]:.2%}**"
            if n == row.choice.rule
            else f"{row.choice.scores[n]:.2%}"
            for n in names
        ]
        lines.append(f"| {row.world.name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summary(rows: Sequence[WorldRow]) -> str:
    """Per policy over the worlds: the mean share of achievable savings (of the homes together,
    and the mean over homes of each home's share of its own bound), and how often the policy is
    worse than no battery on some home."""
    labels = list(dict.fromkeys(label for r in rows for label in r.results))
    lines = []
    for label in labels:
        if label == "no battery":
            continue
        ran = [(r, r.results.get(label)) for r in rows]
        done = [(r, result) for r, result in ran if result is not None]
        if not done:
            lines.append(f"- {label}: not run")
            continue
        shares = [oracle.savings_share(res.score, r.bounds.set_score) for r, res in done]
        # The "on average over the target homes": each home's share of its own bound.
        home_shares = [
            float(np.nanmean(oracle.savings_share(res.per_home, r.bounds.per_building)))
            for r, res in done
        ]
        worse = sum(bool(np.any(res.per_home > 1.0)) for _, res in done)
        below = sum(share < 0.5 for share in home_shares)
        lines.append(
            f"- {label}: mean share {np.mean(shares):.1%} over {len(done)} worlds (min "
            f"{np.min(shares):.1%}); the homes' mean share {np.mean(home_shares):.1%} (min "
            f"{np.min(home_shares):.1%}, below 50% in {below} worlds); worlds with a home worse "
            f"than no battery: {worse}"
        )
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    result = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    result.add_argument("--list", action="store_true", help="print the world names and exit")
    result.add_argument("--worlds", help="comma-separated world names (default: the whole zoo)")
    result.add_argument(
        "--fold",
        type=int,
        default=1,
        help="fold whose targets are the homes and whose sources choose the rule (default 1)",
    )
    result.add_argument("--homes", help="homes instead of the fold's targets, e.g. 6-10")
    result.add_argument("--no-mpc", action="store_true", help="leave mpc_persistence out")
    result.add_argument(
        "--mpc-worlds",
        help="run mpc_persistence only in these worlds (comma-"
        "separated; its column says 'not run' elsewhere): it re-plans every hour",
    )
    result.add_argument(
        "--cache-dir",
        type=Path,
        default=DEFAULT_CACHE_DIR,
        help=f"where results are cached (default {DEFAULT_CACHE_DIR})",
    )
    result.add_argument("--no-cache", action="store_true", help="compute everything afresh")
    return result


def main(
    argv: Sequence[str] | None = None,
    extra: Mapping[str, tuple[PolicyFactory, str]] | None = None,
) -> int:
    args = parser().parse_args(argv)
    if args.list:
        print("\n".join(world_names()))
        return 0
    try:
        chosen = [world(n.strip()) for n in args.worlds.split(",")] if args.worlds else zoo()
        fold_sources = sources(args.fold)
        homes = parse_buildings(args.homes) if args.homes else list(targets(args.fold))
    except ValueError as error:
        print(f"world zoo: {error}", file=sys.stderr)
        return 2
    cache = Cache(None if args.no_cache else args.cache_dir)
    mpc_worlds = None if args.mpc_worlds is None else set(args.mpc_worlds.split(","))
    rows = []
    for the_world in chosen:
        started = time.perf_counter()
        mpc: bool | None = not args.no_mpc
        if mpc and mpc_worlds is not None and the_world.name not in mpc_worlds:
            mpc = None
        rows.append(world_row(the_world, homes, fold_sources, cache, mpc=mpc, extra=extra))
        print(f"{the_world.name}: {time.perf_counter() - started:.1f} s", file=sys.stderr)
    print(table(rows))
    print()
    print(summary(rows))
    print()
    print(f"Rule candidates on the sources' train split (fold {args.fold}'s sources, Aug-Dec):")
    print()
    print(choices_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
