"""Members beside the price planner across the world zoo: fit, choose on the sources, test (#30.1).

    PYTHONPATH=. nice -n 10 env OMP_NUM_THREADS=1 .venv/bin/python research/members/study.py fit
    PYTHONPATH=. ... research/members/study.py choose [--worlds A,B]   # sources, train split
    PYTHONPATH=. ... research/members/study.py test [--worlds A,B]     # targets, test split
    PYTHONPATH=. ... research/members/study.py report > research/members/results.md

**fit**: from research/members/collect.py's episodes (fold 1's sources, train split, every world,
home sizes drawn per episode), for each design (`DESIGNS`) an ensemble of `trainer.blend_members`
members on all five sources, and one per left-out source (leave-one-source-out, LOSO) for the
choice.

**choose**: per world, on the sources' train split as recorded (no scaling), every candidate
(design × β × strategy, plus β = 1: the planner alone) closed loop, each source driven by the
members that never saw it (its LOSO ensemble). The candidate with the lowest mean world score over
the worlds is chosen; the table of what it looked at is printed by ``report``.

**test**: fold 1's 10 targets over the test split in each world: the chosen design's members alone
(β = 0) and blended at the chosen β under mean / σ-weighted / min-σ, beside the planner alone read
through `clients.sim.zoo.run` under the key of research/worlds/price_planner.md's column (the
cache, or the same code recomputing it), checked equal to this script's own β = 1 run.

All candidates of a world run in one `VecBatteryEnv` (each home repeated once per candidate; the
homes share the world's tariff, so the planner's plan of an hour is computed once for all).
Results go to runs/members/{choose,test}/<world>.json (resumable).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from bundles.aggregation import aggregate, blend_planner
from clients.sim import zoo as zoo_table
from clients.sim.costs import Costs, world_score, world_scores
from clients.sim.rollout import run_policy
from clients.sim.splits import sources, targets
from clients.sim.worlds import World, world, zoo
from research.members.collect import TRAINING_WORLDS
from tools.world_zoo import PLANNER_VERSION, price_planner_factory
from trainer.blend_members import FitConfig, blend_aware_targets, fit_members
from trainer.networks import StackedActor, ensemble_members_fn
from trainer.significance import holm, wilcoxon_signed_rank

RUNS = Path("runs/members")
DESIGNS = {"track": None, "correct": 0.5}
"""Design → the β₀ its targets are made for (`trainer.blend_members`): ``track`` imitates the
oracle's tracking action itself; ``correct`` learns the member action that, blended at β₀ = 0.5
with the planner, serves it."""
BETAS = (0.7, 0.9)
"""The planner blends tried beside the members alone (β = 0, mean) and the planner alone (β = 1)."""
STRATEGIES = ("mean", "sigma_weighted", "min_sigma")
BOUNDS = (np.array([-1.0]), np.array([1.0]))
FIT = FitConfig()


@dataclass(frozen=True)
class Candidate:
    design: str
    blend: float
    strategy: str

    @property
    def name(self) -> str:
        if self.blend == 1.0:
            return "planner"
        return f"{self.design}/b{self.blend:g}/{self.strategy}"


PLANNER = Candidate("-", 1.0, "mean")


def candidates() -> list[Candidate]:
    """Every candidate the sources choose from."""
    result = [PLANNER]
    for design in DESIGNS:
        result.append(Candidate(design, 0.0, "mean"))
        result += [Candidate(design, b, s) for b in BETAS for s in STRATEGIES]
    return result


def choice_worlds() -> list[World]:
    """Every sixth world of the zoo, `citylearn2022` first (7 worlds, every tariff and battery
    among them): the choice's worlds, fixed before any result was seen (the shared machine had
    no time for all 41 per candidate)."""
    return list(zoo()[::6])


CHOICE_HOURS = 1464
"""The choice runs the sources' first 61 days of the train split (Aug–Sep), for time."""


def test_order() -> list[World]:
    """The zoo in the order the test runs it: the worlds the brief names first (`citylearn2022`,
    the day-ahead worlds, the two-peak ones), then the rest."""
    first = [w for w in zoo() if w.name == "citylearn2022" or w.name.startswith("dynamic_")]
    first += [w for w in zoo() if w.name.startswith("tou_twopeak_")]
    return first + [w for w in zoo() if w not in first]


# --- fit --------------------------------------------------------------------------------------


def _load_data(partial: bool) -> dict[str, NDArray[np.generic]]:
    paths = sorted((RUNS / "data").glob("*.npz"))
    paths = [p for p in paths if not p.name.endswith(".tmp.npz")]
    missing = sorted(set(TRAINING_WORLDS) - {p.stem for p in paths})
    if missing and not partial:
        raise SystemExit(f"study: worlds not collected in {RUNS / 'data'}: {', '.join(missing)}")
    parts: dict[str, list[NDArray[np.generic]]] = {k: [] for k in ("obs", "y", "p", "b", "ep")}
    for w, path in enumerate(paths):
        with np.load(path) as d:
            episodes, steps = d["tracking"].shape
            parts["obs"].append(d["obs"].reshape(episodes * steps, -1))
            parts["y"].append(d["tracking"].ravel())
            parts["p"].append(d["planner"].ravel())
            parts["b"].append(np.repeat(d["building"], steps))
            parts["ep"].append(np.repeat(w * 1000 + np.arange(episodes), steps))
    return {k: np.concatenate(v) for k, v in parts.items()}


def _actor_path(design: str, left_out: int | None) -> Path:
    return RUNS / "members" / design / ("all.pt" if left_out is None else f"without_{left_out}.pt")


def fit(args: argparse.Namespace) -> int:
    data = _load_data(args.partial)
    for design, beta0 in DESIGNS.items():
        if args.design and design != args.design:
            continue
        target = data["y"] if beta0 is None else blend_aware_targets(data["y"], data["p"], beta0)
        order: list[int | None] = [None, *sources(1)]
        for left_out in reversed(order) if args.reverse else order:
            path = _actor_path(design, left_out)
            if path.exists():
                continue
            keep = np.ones(len(target), bool) if left_out is None else data["b"] != left_out
            started = time.perf_counter()
            actor = fit_members(data["obs"][keep], target[keep], data["ep"][keep], FIT)
            path.parent.mkdir(parents=True, exist_ok=True)
            torch.save(actor.state_dict(), path)
            print(f"{design} without {left_out}: {time.perf_counter() - started:.0f} s", flush=True)
            if args.only_all:
                break
    return 0


def _actor(design: str, left_out: int | None) -> StackedActor:
    actor = StackedActor(FIT.members, 28, 1, FIT.hidden_sizes, 1.0)
    actor.load_state_dict(torch.load(_actor_path(design, left_out)))
    actor.eval()
    return actor


# --- closed-loop evaluation of many candidates at once ----------------------------------------


def _evaluate(
    the_world: World, homes: Sequence[int], split: str, loso: bool, chosen: Sequence[Candidate]
) -> dict[str, list[float]]:
    """Per candidate, [world score, per-home scores…] of `homes` (each driven by the members that
    did not see it when `loso`)."""
    env = the_world.env(split, [h for _ in chosen for h in homes])
    planner = price_planner_factory()(env)
    n = len(homes)
    home_of = np.array([h for _ in chosen for h in homes])
    design_of = np.array([c.design for c in chosen for _ in homes])
    groups = {
        (d, h): (
            ensemble_members_fn(_actor(d, h if loso else None)),
            np.flatnonzero((design_of == d) & (home_of == h)),
        )
        for d in {c.design for c in chosen if c.blend < 1.0}
        for h in homes
    }

    # The planner reads env column e's prices for row e of what it is given; every column holds
    # the world's one tariff, so it may be given only the rows that blend it in.
    planned = np.flatnonzero(np.repeat([c.blend > 0.0 for c in chosen], n))
    for prices in (env.import_per_kwh, env.export_per_kwh):
        assert np.all(prices == prices[:, :1]), "one tariff for every home of a world"

    def policy(obs: NDArray[np.floating]) -> NDArray[np.float64]:
        p = np.zeros(len(obs))
        p[planned] = planner(obs[planned])
        actions = np.zeros((len(obs), FIT.members, 1))
        sigma = np.ones_like(actions)
        for members, rows in groups.values():
            actions[rows], sigma[rows] = members(obs[rows])
        served = np.empty(len(obs))
        for c, cand in enumerate(chosen):
            block = slice(c * n, (c + 1) * n)
            if cand.blend == 1.0:  # the planner alone, its action as it planned it
                served[block] = p[block]
                continue
            combined = aggregate(cand.strategy, actions[block], sigma[block])
            blended = blend_planner(combined, p[block, None], cand.blend, BOUNDS)
            served[block] = blended.action[:, 0]
        return served

    costs = run_policy(env, policy, hours=CHOICE_HOURS if split == "train" else None)
    result = {}
    for c, cand in enumerate(chosen):
        block = slice(c * n, (c + 1) * n)
        part = Costs(*(np.asarray(getattr(costs, f))[block] for f in _COST_FIELDS))
        result[cand.name] = _scores(part, the_world)
    return result


def _scores(costs: Costs, the_world: World) -> list[float]:
    """[world score, per-home scores…]."""
    per_home = [float(x) for x in world_scores(costs, the_world.emissions)]
    return [world_score(costs, the_world.emissions), *per_home]


_COST_FIELDS = ("price_cost", "emission_cost", "noop_price_cost", "noop_emission_cost")


def tested(picked: Candidate) -> list[Candidate]:
    """What the test runs: the planner alone, the picked design's members alone, and its blend
    at the picked β under every σ strategy."""
    return [
        PLANNER,
        Candidate(picked.design, 0.0, "mean"),
        *(Candidate(picked.design, picked.blend, s) for s in STRATEGIES),
    ]


def _run_worlds(args: argparse.Namespace, stage: str) -> int:
    default = choice_worlds() if stage == "choose" else test_order()
    chosen = [world(n) for n in args.worlds.split(",")] if args.worlds else default
    if stage == "test":
        picked = best_members(_results("choose"))
        print(f"test: {picked.name} (chosen on the sources)", file=sys.stderr)
    out = RUNS / stage
    out.mkdir(parents=True, exist_ok=True)
    for the_world in chosen:
        path = out / f"{the_world.name}.json"
        if path.exists():
            continue
        started = time.perf_counter()
        if stage == "choose":
            result = _evaluate(the_world, sources(1), "train", True, candidates())
        else:
            result = _evaluate(the_world, targets(1), "test", False, tested(picked))
            cached = zoo_table.run(
                the_world,
                price_planner_factory(),
                targets(1),
                "test",
                "price_planner",
                zoo_table.Cache(zoo_table.DEFAULT_CACHE_DIR),
                PLANNER_VERSION,
            )
            # The planner-alone column of research/worlds/price_planner.md, beside this run's own.
            result["planner (zoo column)"] = _scores(cached, the_world)
        path.write_text(json.dumps(result, indent=1), encoding="utf-8")
        print(f"{stage} {the_world.name}: {time.perf_counter() - started:.0f} s", flush=True)
    return 0


# --- report -----------------------------------------------------------------------------------


def _results(stage: str) -> dict[str, dict[str, list[float]]]:
    found = {p.stem: json.loads(p.read_text()) for p in sorted((RUNS / stage).glob("*.json"))}
    return {w.name: found[w.name] for w in zoo() if w.name in found}


def _means(rows: dict[str, dict[str, list[float]]]) -> dict[str, float]:
    names = list(next(iter(rows.values())))
    return {n: float(np.mean([r[n][0] for r in rows.values()])) for n in names}


def choice(rows: dict[str, dict[str, list[float]]]) -> str:
    """The candidate with the lowest mean world score over `rows` (the sources' train split)."""
    means = _means(rows)
    return min(means, key=means.__getitem__)


def best_members(rows: dict[str, dict[str, list[float]]]) -> Candidate:
    """The blended candidate (0 < β < 1) with the lowest mean world score over `rows`: what the
    test runs, whether or not it beat the planner alone on the sources."""
    if not rows:
        raise SystemExit("study: run `choose` first")
    means = _means(rows)
    by_name = {c.name: c for c in candidates() if 0.0 < c.blend < 1.0}
    return by_name[min(by_name, key=means.__getitem__)]


def report(_: argparse.Namespace) -> int:
    chosen_rows = _results("choose")
    picked = choice(chosen_rows)
    names = list(next(iter(chosen_rows.values())))
    means = {n: float(np.mean([r[n][0] for r in chosen_rows.values()])) for n in names}
    print("# Members beside the price planner: results (issue #30.1; see README.md)\n")
    print(
        "Written by `PYTHONPATH=. .venv/bin/python research/members/study.py --runs "
        "research/members report` from the committed `choose/` and `test/` JSON. Scores: 1.0 = "
        "no battery; Δ in points, positive when the candidate costs less than the planner.\n"
    )
    print(f"## Choice on the sources (LOSO, train split, {len(chosen_rows)} worlds)\n")
    print("| candidate | mean score | Δ vs planner (points) | worlds better than planner |")
    print("|---|---|---|---|")
    for n in sorted(names, key=means.__getitem__):
        better = sum(r[n][0] < r["planner"][0] for r in chosen_rows.values())
        delta = 100 * (means["planner"] - means[n])
        mark = f"**{n}**" if n == picked else n
        print(f"| {mark} | {means[n]:.2%} | {delta:+.2f} | {better} |")
    runner = best_members(chosen_rows)
    shown = [n for n in names if n != "planner"]
    print("\nPer world, Δ = planner − candidate in points (positive: the candidate costs less):\n")
    print("| world | planner | " + " | ".join(shown) + " |\n|" + "---|" * (len(shown) + 2))
    for name, row in chosen_rows.items():
        deltas = [f"{100 * (row['planner'][0] - row[n][0]):+.2f}" for n in shown]
        print(f"| {name} | {row['planner'][0]:.2%} | " + " | ".join(deltas) + " |")
    print(
        f"\nChosen: `{picked}`; the best blend of members, which the test runs: `{runner.name}`.\n"
    )
    test_rows = _results("test")
    if not test_rows:
        return 0
    columns = [c.name for c in tested(runner)[1:]]
    print(
        f"## Targets, test split ({len(test_rows)} worlds): the planner alone vs `{runner.name}`\n"
    )
    header = ["world", "planner", *columns, *(f"Δ {c}" for c in columns[1:])]
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header))
    pvals: dict[str, list[float]] = {c: [] for c in columns[1:]}
    cells = []
    for name, row in test_rows.items():
        plan = row["planner"]
        line = [name, f"{plan[0]:.2%}", *(f"{row[c][0]:.2%}" for c in columns)]
        for c in columns[1:]:
            pvals[c].append(wilcoxon_signed_rank(row[c][1:], plan[1:]).p)
        cells.append(line)
    adjusted = {c: holm(pvals[c]) for c in pvals}
    for i, row in enumerate(test_rows.values()):
        planned = row["planner"][0]
        deltas = [
            f"{100 * (planned - row[c][0]):+.2f} (p={pvals[c][i]:.3g}, Holm {adjusted[c][i]:.2g})"
            for c in columns[1:]
        ]
        print("| " + " | ".join(cells[i] + deltas) + " |")
    print()
    gaps = [abs(r["planner"][0] - r["planner (zoo column)"][0]) for r in test_rows.values()]
    print(
        f"- the planner column is research/worlds/price_planner.md's `price_planner` column "
        f"(`clients.sim.zoo.run`'s cache) in {sum(g == 0.0 for g in gaps)} of {len(gaps)} worlds "
        f"exactly (largest |difference| {max(gaps):.1e})"
    )
    members_alone = [100 * (r["planner"][0] - r[columns[0]][0]) for r in test_rows.values()]
    print(
        f"- `{columns[0]}` (members alone): mean {np.mean(members_alone):+.2f} points against "
        f"the planner, best {np.max(members_alone):+.2f}"
    )
    for c in columns[1:]:
        gains = [100 * (r["planner"][0] - r[c][0]) for r in test_rows.values()]
        significant = adjusted[c] <= 0.05
        better = int(np.sum(significant & (np.array(gains) > 0)))
        worse = int(np.sum(significant & (np.array(gains) < 0)))
        print(
            f"- `{c}`: mean gain {np.mean(gains):+.2f} points, min {np.min(gains):+.2f}, "
            f"max {np.max(gains):+.2f}, worlds ≥ +1.0: {sum(g >= 1.0 for g in gains)} of "
            f"{len(gains)}; Holm-significant (α 0.05) gains {better}, losses {worse}"
        )
    return 0


def _configure(runs: Path, steps: int) -> None:
    """Where results go and how long a fit runs (a smoke run uses another root, fewer steps)."""
    global RUNS, FIT
    RUNS, FIT = runs, replace(FIT, steps=steps)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", required=True)
    fitting = sub.add_parser("fit")
    fitting.add_argument(
        "--partial", action="store_true", help="fit on the worlds collected so far"
    )
    fitting.add_argument("--design", choices=list(DESIGNS), help="fit this design only")
    fitting.add_argument("--reverse", action="store_true", help="fit the ensembles last to first")
    fitting.add_argument("--only-all", action="store_true", help="only the all-sources ensembles")
    for stage in ("choose", "test"):
        sub.add_parser(stage).add_argument("--worlds")
    sub.add_parser("report")
    parser.add_argument("--runs", type=Path, default=RUNS, help=f"results root (default {RUNS})")
    parser.add_argument("--steps", type=int, default=FIT.steps, help="minibatch steps of a fit")
    args = parser.parse_args(argv)
    _configure(args.runs, args.steps)
    if args.command == "fit":
        return fit(args)
    if args.command in ("choose", "test"):
        return _run_worlds(args, args.command)
    return report(args)


if __name__ == "__main__":
    sys.exit(main())
