r"""The price planner adapted to each home from its own past, causally (issue #29, item 4).

    PYTHONPATH=. python research/worlds/adaptation.py choose > runs/adaptation_choose.md
    PYTHONPATH=. python research/worlds/adaptation.py report --worlds A,B > runs/adaptation.md

The planner of `tools/world_zoo.py`'s ``price_planner`` column (the world's prices as a day-ahead
home knows them, `clients.sim.worlds.known_ahead`; the world's battery) in three modes:

* ``zero``: the chain as served (zero-shot; for fold 1's targets `clients.sim.sdp.default_policy`,
  the served chain);
* ``scale``: each home's deficit scale s (`clients.home.adaptation.fit_scale`) refitted at the
  first hour of every month from the home's own rows so far (the newest ``window`` days), the
  planner run for the battery (C/s, P/s) on the deficit and stored energy divided by s
  (`clients.home.adaptation.scaled_model`): what the bridge can send without server state;
* ``refit`` (a reference, not servable without per-home state on the server): a whole chain
  fitted on the same window of the home's own pairs at the same refits (`clients.sim.sdp.fit`,
  no size copies; the served chain while the window has fewer than 20 pairs per clock hour).

Causality: a row enters a home's history when its observation arrives, i.e. after the action on
it was taken; a refit at a month's first row reads only rows before it.

``choose`` compares knob settings on fold 1's SOURCES over the train split only: each source is
planned with the chain of the other four (their train split and size copies, leave one out),
its history starts empty on 1 Aug, and the score counted is Oct–Dec (so the first refit scored,
1 Oct, reads Aug–Sep). ``report`` runs fold 1's 10 targets over the test split (Jan–Jul) with
the chosen knobs, each home's history seeded with its own train split (Aug–Dec, its own past),
and prints per world and home zero / scale / refit, the shares of achievable savings and an
exact two-sided Wilcoxon signed-rank test over the homes (`trainer.significance`), Holm-adjusted
over the worlds.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from bundles.planning import BatteryModel, DeficitChain, PricePlanner
from clients.home.adaptation import (
    MIN_HISTORY_DAYS,
    SCALES_PER_OCTAVE,
    WINDOW_DAYS,
    fit_scale,
    scale_grid,
    scaled_model,
)
from clients.sim import oracle, zoo
from clients.sim.baselines import clock_hour
from clients.sim.citylearn_data import OBSERVATION_NAMES, load_building
from clients.sim.costs import Costs, world_score, world_scores
from clients.sim.price_planner import HORIZON_HOURS
from clients.sim.rollout import run_policy
from clients.sim.sdp import default_policy, fit, fit_on, history_pairs, observation_pairs
from clients.sim.splits import sources, targets
from clients.sim.vec_env import LOAD_INDEX as _LOAD
from clients.sim.vec_env import PV_INDEX as _SOLAR
from clients.sim.vec_env import SOC_INDEX as _SOC
from clients.sim.vec_env import VecBatteryEnv
from clients.sim.worlds import known_ahead, world
from trainer.significance import holm, wilcoxon_signed_rank

FloatArray = NDArray[np.float64]
_MONTH = OBSERVATION_NAMES.index("month")
VERSION = "1"
"""Part of the cache key of the report's runs: bump when the modes change."""
OCTOBER_ROW = 61 * 24
"""Row of the train split at which Oct–Dec begins (Aug and Sep are 61 days from 1 Aug 00:00)."""


@dataclass(frozen=True)
class Knobs:
    mode: str
    """zero, scale or refit."""
    window_days: int = WINDOW_DAYS
    min_history_days: int = MIN_HISTORY_DAYS
    per_octave: int = SCALES_PER_OCTAVE
    """Scales per doubling; the grid spans ½ … 2 whatever the step."""

    @property
    def name(self) -> str:
        if self.mode == "zero":
            return "zero"
        return f"{self.mode}_w{self.window_days}_m{self.min_history_days}_q{self.per_octave}"


class AdaptivePlanner:
    """The price planner for each home of `env`, adapted per `knobs` (module docstring)."""

    def __init__(
        self,
        env: VecBatteryEnv,
        chains: Sequence[DeficitChain],
        knobs: Knobs,
        seeds: Sequence[FloatArray] | None = None,
        idle_before_row: int = 0,
    ) -> None:
        self.env, self.chains, self.knobs = env, list(chains), knobs
        self.idle_before_row = idle_before_row
        """Rows before it are only recorded (action 0): `choose` scores Oct–Dec alone."""
        self.batteries = [BatteryModel.from_spec(b) for b in env.batteries]
        self.specs = env.batteries
        self.rows: list[list[FloatArray]] = [
            [] if seeds is None else list(seeds[e]) for e in range(env.num_envs)
        ]
        self.grid = scale_grid(knobs.per_octave)
        self.scales = np.ones(env.num_envs)
        self.home_chains = list(self.chains)
        self.month: float | None = None
        self._planners: dict[tuple[int, float], PricePlanner] = {}
        self.fits: list[list[float]] = [[] for _ in range(env.num_envs)]
        """Each home's scale at each refit (1.0 for modes zero and refit)."""

    def _planner(self, e: int) -> PricePlanner:
        key = (id(self.home_chains[e]), float(self.scales[e]))
        if key not in self._planners:
            battery = scaled_model(self.batteries[e], self.scales[e])
            self._planners[key] = PricePlanner(self.home_chains[e], battery)
        return self._planners[key]

    def _refit(self) -> None:
        window = self.knobs.window_days * 24
        for e, rows in enumerate(self.rows):
            recent = np.array(rows[-window:]) if rows else np.zeros((0, len(OBSERVATION_NAMES)))
            if self.knobs.mode == "scale" and len(recent):
                deficit = recent[:, _LOAD] - recent[:, _SOLAR]
                follows = np.ones(len(recent) - 1, bool)  # the simulator's rows have no gaps
                self.scales[e] = fit_scale(
                    clock_hour(recent),
                    deficit,
                    follows,
                    self.chains[e],
                    window_days=self.knobs.window_days,
                    min_history_days=self.knobs.min_history_days,
                    scales=self.grid,
                )
            elif self.knobs.mode == "refit" and len(recent) > self.knobs.min_history_days * 24:
                now, following, _ = history_pairs(recent)
                try:
                    own = fit(now, following, load_building(1).battery, days=1)
                    self.home_chains[e] = DeficitChain.from_policy(own)
                except ValueError:  # fewer than 20 pairs of some clock hour: keep the served
                    self.home_chains[e] = self.chains[e]
            self.fits[e].append(float(self.scales[e]))

    def __call__(self, obs: NDArray[np.floating]) -> FloatArray:
        rows = np.asarray(obs, dtype=np.float64)
        for e in range(len(rows)):
            self.rows[e].append(rows[e])  # acted on already: the action for it came before
        if self.env.t < self.idle_before_row:
            return np.zeros(len(rows))
        month = float(rows[0, _MONTH])
        if self.knobs.mode != "zero" and month != self.month:
            self._refit()
        self.month = month
        hour = clock_hour(rows)
        row = self.env.t + 1  # the row the action acts on
        imports, exports = self.env.import_per_kwh, self.env.export_per_kwh
        groups: dict[tuple[int, float], list[int]] = {}
        for e in range(len(rows)):
            groups.setdefault((id(self.home_chains[e]), float(self.scales[e])), []).append(e)
        actions = np.empty(len(rows))
        for members in groups.values():
            planner = self._planner(members[0])
            scale = self.scales[members[0]]
            ahead = [
                np.stack([known_ahead(p[:, e], row, int(hour[e]), HORIZON_HOURS) for e in members])
                for p in (imports, exports)
            ]
            deficit = (rows[members, _LOAD] - rows[members, _SOLAR]) / scale
            capacity = planner.battery.capacity_kwh
            stored = np.clip(rows[members, _SOC], 0.0, 1.0) * capacity
            actions[members] = planner.act(hour[members], deficit, stored, ahead[0], ahead[1])
        return actions


def _seeds(homes: Sequence[int]) -> list[FloatArray]:
    """Each home's own train split rows (Aug–Dec): the past a target's history starts with."""
    result = []
    for home in homes:
        now, following = observation_pairs([home], "train")
        result.append(np.concatenate([now, following[-1:]]))
    return result


def scale_schedule(
    seeds: Sequence[FloatArray], homes: Sequence[int], chain: DeficitChain, knobs: Knobs
) -> list[list[float]]:
    """Each home's scale at each refit of the test split, as `AdaptivePlanner` fits them (its
    histories are the data, whatever the actions, so this needs no rollout)."""
    result = []
    for seed, home in zip(seeds, homes, strict=True):
        now, following = observation_pairs([home], "test")
        rows = np.concatenate([seed, now, following[-1:]])
        months = rows[len(seed) :, _MONTH]
        starts = len(seed) + np.flatnonzero(np.r_[True, months[1:] != months[:-1]])
        scales = []
        for start in starts:
            recent = rows[max(start + 1 - knobs.window_days * 24, 0) : start + 1]
            scales.append(
                fit_scale(
                    clock_hour(recent),
                    recent[:, _LOAD] - recent[:, _SOLAR],
                    np.ones(len(recent) - 1, bool),
                    chain,
                    window_days=knobs.window_days,
                    min_history_days=knobs.min_history_days,
                    scales=scale_grid(knobs.per_octave),
                )
            )
        result.append(scales)
    return result


def _subtract(after: Costs, before: Costs) -> Costs:
    return Costs(*(getattr(after, f) - getattr(before, f) for f in zoo._COST_FIELDS))


def choose(world_names: Sequence[str], candidates: Sequence[Knobs]) -> str:
    """The knob table on fold 1's sources, train split, scored Oct–Dec (module docstring)."""
    homes = list(sources(1))
    chains = [
        DeficitChain.from_policy(fit_on([b for b in homes if b != home], "train", days=1))
        for home in homes
    ]
    lines = [
        "| world | " + " | ".join(k.name for k in candidates) + " |",
        "|---|" + "---|" * len(candidates),
    ]
    scale_lines = []
    for name in world_names:
        the_world = world(name)
        cells = []
        for knobs in candidates:
            started = time.perf_counter()
            env = the_world.env("train", homes)
            policy = AdaptivePlanner(env, chains, knobs, idle_before_row=OCTOBER_ROW)
            snapshot: list[Costs] = []

            def observe(
                env: VecBatteryEnv, obs: object, action: object, seen: list[Costs] = snapshot
            ) -> None:
                if env.t == OCTOBER_ROW:
                    seen.append(env.costs())

            total = run_policy(env, policy, observe=observe)
            late = _subtract(total, snapshot[0])
            cells.append(f"{world_score(late, the_world.emissions):.2%}")
            if knobs.mode == "scale":
                scale_lines.append(f"- {name}, {knobs.name}: scales per refit {policy.fits}")
            seconds = time.perf_counter() - started
            print(f"{name} {knobs.name}: {cells[-1]} ({seconds:.0f} s)", file=sys.stderr)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join([*lines, "", *scale_lines])


def report(
    world_names: Sequence[str],
    knobs: Knobs,
    refit: Knobs,
    cache_dir: Path,
    refit_worlds: set[str] | None,
) -> str:
    """The targets' table with and without history (module docstring)."""
    homes = list(targets(1))
    served = DeficitChain.from_policy(default_policy())
    seeds = _seeds(homes)
    cache = zoo.Cache(cache_dir)
    modes = [Knobs("zero"), knobs, refit]
    out = [
        "| world | home | bound | zero-shot | scale | refit (reference) | scales (Jan..Jul) |",
        "|---|---|---|---|---|---|---|",
    ]
    summary, tests = [], []
    schedule = scale_schedule(seeds, homes, served, knobs)
    for name in world_names:
        the_world = world(name)
        bounds = oracle.world_bounds(the_world, homes, "test", cache_dir)
        per_home, sets = {}, {}
        for mode in modes:
            if mode.mode == "refit" and refit_worlds is not None and name not in refit_worlds:
                per_home["refit"] = np.full(len(homes), np.nan)
                sets["refit"] = float("nan")
                continue
            started = time.perf_counter()

            def factory(env: VecBatteryEnv, mode: Knobs = mode) -> AdaptivePlanner:
                return AdaptivePlanner(env, [served] * len(homes), mode, seeds)

            # Mode zero is `tools/world_zoo.py`'s price_planner column (the same planner, chain,
            # prices and battery; checked equal to it in citylearn2022): its cache is shared.
            label, version = ("price_planner", "1") if mode.mode == "zero" else (mode.name, VERSION)
            costs = zoo.run(the_world, factory, homes, "test", label, cache, version)
            per_home[mode.mode] = world_scores(costs, the_world.emissions)
            sets[mode.mode] = world_score(costs, the_world.emissions)
            print(f"{name} {mode.name}: {time.perf_counter() - started:.0f} s", file=sys.stderr)
        for i, home in enumerate(homes):
            scales = ", ".join(f"{s:.2f}" for s in schedule[i])
            cells = [
                "not run" if np.isnan(per_home[m][i]) else f"{per_home[m][i]:.2%}"
                for m in ("zero", "scale", "refit")
            ]
            bound = f"{bounds.per_building[i]:.2%}"
            out.append(f"| {name} | b{home} | {bound} | " + " | ".join(cells) + f" | {scales} |")
        shares = {
            m: (
                oracle.savings_share(sets[m], bounds.set_score),
                float(np.mean(oracle.savings_share(per_home[m], bounds.per_building))),
            )
            for m in per_home
        }
        test = wilcoxon_signed_rank(per_home["scale"], per_home["zero"])
        tests.append(test)
        lowered = int(np.sum(per_home["scale"] < per_home["zero"]))
        raised = int(np.sum(per_home["scale"] > per_home["zero"]))
        summary.append(
            (
                name,
                bounds.set_score,
                sets,
                shares,
                test,
                lowered,
                raised,
                int(np.sum(per_home["refit"] < per_home["zero"])),
            )
        )
    adjusted = holm([t.p for t in tests]) if tests else []
    head = [
        "| world | bound | zero-shot | scale | refit (reference) | share zero / scale / refit "
        "(set; mean of homes) | scale lower / higher than zero (of 10) | Wilcoxon p (Holm) "
        "| refit lower than zero |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (name, bound, sets, shares, test, lowered, raised, refit_lower), p_holm in zip(
        summary, adjusted, strict=True
    ):
        share_text = " / ".join(
            f"{shares[m][0]:.1%} ({shares[m][1]:.1%})" for m in ("zero", "scale", "refit")
        )
        ran = not np.isnan(sets["refit"])
        refit_text = f"{sets['refit']:.2%}" if ran else "not run"
        if not ran:
            share_text = share_text.rsplit(" / ", 1)[0] + " / not run"
        head.append(
            f"| {name} | {bound:.2%} | {sets['zero']:.2%} | {sets['scale']:.2%} | "
            f"{refit_text} | {share_text} | {lowered} / {raised} | "
            f"{test.p:.3g} ({p_holm:.3g}) | {refit_lower if ran else 'not run'} |"
        )
    return "\n".join([*head, "", *out])


def refit_only(world_names: Sequence[str], knobs: Knobs, cache_dir: Path) -> None:
    """The report's refit runs alone, cached for `report` to read."""
    homes = list(targets(1))
    served = DeficitChain.from_policy(default_policy())
    seeds = _seeds(homes)
    for name in world_names:
        started = time.perf_counter()

        def factory(env: VecBatteryEnv) -> AdaptivePlanner:
            return AdaptivePlanner(env, [served] * len(homes), knobs, seeds)

        zoo.run(world(name), factory, homes, "test", knobs.name, zoo.Cache(cache_dir), VERSION)
        print(f"{name} {knobs.name}: {time.perf_counter() - started:.0f} s", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("command", choices=("choose", "report", "refit"))
    parser.add_argument("--worlds", default="citylearn2022,dynamic_noexp_6.4kwh")
    parser.add_argument("--window", type=int, default=WINDOW_DAYS, help="report: window days")
    parser.add_argument("--refit-window", type=int, default=56, help="the reference's window")
    parser.add_argument("--min-days", type=int, default=MIN_HISTORY_DAYS)
    parser.add_argument("--steps", type=int, default=SCALES_PER_OCTAVE, help="scales per octave")
    parser.add_argument("--refit-worlds", help="report: run the refit reference only in these")
    parser.add_argument("--cache-dir", type=Path, default=zoo.DEFAULT_CACHE_DIR)
    args = parser.parse_args(argv)
    names = [n.strip() for n in args.worlds.split(",")]
    if args.command == "choose":
        candidates = [Knobs("zero")]
        candidates += [Knobs("scale", window, args.min_days) for window in (56, 28)]
        print(choose(names, candidates))
    elif args.command == "refit":  # only fill the cache with the reference (a second process)
        refit_only(names, Knobs("refit", args.refit_window, args.min_days), args.cache_dir)
    else:
        knobs = Knobs("scale", args.window, args.min_days, args.steps)
        refit = None if args.refit_worlds is None else set(args.refit_worlds.split(","))
        reference = Knobs("refit", args.refit_window, args.min_days)
        print(report(names, knobs, reference, args.cache_dir, refit))
    return 0


if __name__ == "__main__":
    sys.exit(main())
