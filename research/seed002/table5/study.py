"""Seed 002's specialised / generalised experiment (its §4.3.3, Table 5) in our domain (issue #34).

    export PYTHONPATH=. ; RUN="nice -n 10 env OMP_NUM_THREADS=1 /work/wt/venv-move/bin/python"
    $RUN research/members/collect.py --draws 4 --out runs/table5/data4 --worlds <SPECIALIST_WORLDS>
    $RUN research/seed002/table5/study.py fit      # 4 specialists + 1 generalist, two bundles
    $RUN research/seed002/table5/study.py choose   # sources, train split: each member and mean
    $RUN research/seed002/table5/study.py gate --members specialists   # PPO gate, resumable
    $RUN research/seed002/table5/study.py gate --members all
    $RUN research/seed002/table5/study.py test     # fold 1's targets, test split, every world
    $RUN research/seed002/table5/study.py report > research/seed002/table5/results.md

**Members** (`fit`): imitation members (`trainer.blend_members`, research/members/'s `track`
design: the hindsight LP's tracking action, planner-in-the-loop episodes of research/members/
collect.py over fold 1's sources and train split, 4 home sizes per source) fitted in one stack of
five: member k < 4 only on the episodes of specialist world k (`SPECIALIST_WORLDS`, one per tariff
family at the 2022 battery, no export credit), member 4 (the generalist) on all of them. Bundle
``specialists`` holds members 0–3, bundle ``all`` members 0–4 (same weights).

**Gates** (`gate`): `trainer.gating` (PPO, softmax head, standardised advantages) over a bundle's
members, trained in the four specialist worlds side by side (`GatingConfig.worlds`) on the sources'
train split; the checkpoint is in runs/table5/gate_<members>/ (rerun to resume); the gated bundle
goes to runs/table5/bundles/.

**Rules** (`RULES`), each run closed loop in one env per world (every home once per rule): each
member alone, the specialists' mean, all five's mean, the gate over the specialists, the gate over
all. `choose` runs the members and means on the sources (train split, specialist worlds); `test`
runs every rule on fold 1's 10 targets over the test split in the specialist worlds and in
`NEW_WORLDS`, recording the gates' weights on those held-out observations. Results go to
runs/table5/{choose,test}/<world>.json (resumable; the committed copies are beside this file).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from bundles.stacked import StackedActorWeights, write_bundle
from clients.sim.citylearn_data import OBSERVATION_NAMES, OBSERVATION_UNITS
from clients.sim.costs import Costs, world_score, world_scores
from clients.sim.rollout import run_policy
from clients.sim.splits import sources, targets
from clients.sim.worlds import World, world
from trainer import gating
from trainer.blend_members import FitConfig, fit_members
from trainer.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from trainer.config import GatingConfig
from trainer.evaluation import Gating, bundle_gating, bundle_members_fn
from trainer.export import ACTION_SPEC, stacked_weights
from trainer.networks import StackedActor
from trainer.significance import holm

HERE = Path(__file__).resolve().parent
RUNS = Path("runs/table5")
SPECIALIST_WORLDS = (
    "flat_noexp_6.4kwh",
    "tou_evening_noexp_6.4kwh",
    "tou_twopeak_noexp_6.4kwh",
    "dynamic_noexp_6.4kwh",
)
"""One world per tariff family the zoo has besides the 2022 one, at the 2022 battery (6.4 kWh / 5
kW) and without export credit: specialist k is made in world k only."""
NEW_WORLDS = (
    "citylearn2022",
    "tou2022_noexp_6.4kwh",
    "flat_fit_13.5kwh",
    "tou_evening_fit_3.3kwh",
    "tou_twopeak_fit_10kwh",
    "dynamic_fit_10kwh",
)
"""Worlds none of the members or gates was made in: the 2022 data as recorded, the fifth tariff
family, and each specialist's tariff with export credit at another battery."""
MEMBER_NAMES = ("flat", "tou_evening", "tou_twopeak", "dynamic", "generalist")
SPECIALISTS = (0, 1, 2, 3)
FIT = FitConfig(members=5, hidden_sizes=(64, 64), steps=10_000, batch_size=512, seed=0)
"""Fixed before any result (members/'s widths; 10 000 steps: a 3 000-step fit took 19 s)."""
GATE = GatingConfig(
    episodes=25,
    normalize_advantage=True,
    learning_rate=1e-3,
    worlds=SPECIALIST_WORLDS,
    fold=1,
)
"""Fixed before any result: 1 exploration + 24 learning passes (time: a learning pass took 22 s
and its two tests ~10 s), standardised advantages
and lr 1e-3 (what made the gate learn on the toy task, research/seed002/README.md), the rest
`GatingConfig`'s defaults (softmax head, 64 × 64, 400-hour rollouts, 10 epochs)."""
MEAN_RULES = {"mean_specialists": SPECIALISTS, "mean_all": (0, 1, 2, 3, 4)}
GATE_RULES = {"gate_specialists": "specialists", "gate_all": "all"}
RULES = (*MEMBER_NAMES, *MEAN_RULES, *GATE_RULES)


def bundle_dir(members: str) -> Path:
    return RUNS / "bundles" / members


def gated_dir(members: str) -> Path:
    return RUNS / "bundles" / f"gate_{members}{_SEED['suffix']}"


_SEED = {"suffix": ""}
"""``_seed<S>`` for a gate trained with another seed than GATE's (its runs and results apart)."""


# --- fit ----------------------------------------------------------------------------------------


def _load(data: Path) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.int64], list]:
    """Observations, tracking targets, episode ids and each specialist world's rows."""
    obs, y, ep, rows_of = [], [], [], []
    start = 0
    for w, name in enumerate(SPECIALIST_WORLDS):
        with np.load(data / f"{name}.npz") as d:
            episodes, steps = d["tracking"].shape
            obs.append(d["obs"].reshape(episodes * steps, -1))
            y.append(d["tracking"].ravel())
            ep.append(np.repeat(w * 1000 + np.arange(episodes), steps))
        rows_of.append(np.arange(start, start + episodes * steps))
        start += episodes * steps
    return np.concatenate(obs), np.concatenate(y), np.concatenate(ep), rows_of


def _subset(weights: StackedActorWeights, keep: Sequence[int]) -> StackedActorWeights:
    index = list(keep)
    assert weights.log_std_head is not None
    return dataclasses.replace(
        weights,
        hidden=[(w[index], b[index]) for w, b in weights.hidden],
        mean_head=(weights.mean_head[0][index], weights.mean_head[1][index]),
        log_std_head=(weights.log_std_head[0][index], weights.log_std_head[1][index]),
    )


def fit(args: argparse.Namespace) -> int:
    obs, y, ep, rows_of = _load(args.data)
    saved = RUNS / "members.pt"
    actor = StackedActor(FIT.members, obs.shape[1], 1, FIT.hidden_sizes, 1.0)
    if saved.exists():
        actor.load_state_dict(torch.load(saved))
        actor.eval()
    else:
        started = time.perf_counter()
        actor = fit_members(obs, y, ep, FIT, member_rows=[*rows_of, np.arange(len(y))])
        print(f"fit: {len(y)} rows, {time.perf_counter() - started:.0f} s", flush=True)
        torch.save(actor.state_dict(), saved)
    weights = stacked_weights(actor)
    for name, keep in (("specialists", SPECIALISTS), ("all", tuple(range(5)))):
        members = [
            {
                "algorithm": "imitation",
                "seed": FIT.seed,
                "stochastic": True,
            }
            for k in keep
        ]
        write_bundle(
            bundle_dir(name),
            _subset(weights, keep),
            name=f"table5-{name}",
            version="1",
            observation={"names": list(OBSERVATION_NAMES), "units": list(OBSERVATION_UNITS)},
            action=ACTION_SPEC,
            members=members,
            default_strategy="mean",
            training={
                "buildings": list(sources(1)),
                "split": "train",
                "member_labels": [MEMBER_NAMES[k] for k in keep],
                "member_worlds": [
                    SPECIALIST_WORLDS[k] if k < 4 else list(SPECIALIST_WORLDS) for k in keep
                ],
                "fit": dataclasses.asdict(FIT),
                "rows": len(y),
            },
        )
    return 0


# --- gates --------------------------------------------------------------------------------------


def gate(args: argparse.Namespace) -> int:
    """Train (resuming) and keep, as the gated bundle, the pass whose deterministic gate costs
    least on the sources' train split (``charts/source_cost/gating``, mean over the worlds);
    pass 1 (exploration) is the gate as it starts, at w ≈ 1/N."""
    config = dataclasses.replace(GATE, episodes=args.episodes or GATE.episodes, seed=args.seed)
    run_dir = RUNS / f"gate_{args.members}{_SEED['suffix']}"
    run_dir.mkdir(parents=True, exist_ok=True)
    members = bundle_dir(args.members)
    trainer = gating.GatingTrainer(gating.resolve_config(config, members), members)
    checkpoint, best_path = run_dir / CHECKPOINT_NAME, run_dir / "chosen.json"
    if checkpoint.exists():
        trainer.load_state_dict(load_checkpoint(checkpoint, required=("config", "learner")))
    best = json.loads(best_path.read_text()) if best_path.exists() else {"source_cost": np.inf}
    while trainer.passes_done < config.total_passes:
        record = trainer.run_pass()
        cost = record["charts/source_cost/gating"]
        if cost < best["source_cost"]:
            out = gated_dir(args.members)
            staging = out.with_name(out.name + ".tmp")
            shutil.rmtree(staging, ignore_errors=True)
            name, version = f"table5-{args.members}-gated", f"1.pass{record['pass']}"
            gating.export(trainer.result(), members, staging, name=name, version=version)
            shutil.rmtree(out, ignore_errors=True)
            staging.rename(out)
            best = {"pass": record["pass"], "source_cost": cost}
            best_path.write_text(json.dumps(best) + "\n")
        save_checkpoint(trainer.state_dict(), checkpoint)
        (run_dir / "history.json").write_text(json.dumps(trainer.history) + "\n")
        print(
            f"pass {record['pass']}: train {record['charts/train_cost']:.4f} sources {cost:.4f} "
            f"({record['charts/pass_seconds']:.0f} s; chosen pass {best['pass']})",
            flush=True,
        )
    return 0


# --- closed-loop runs of every rule -------------------------------------------------------------

Policy = Callable[[NDArray[np.floating]], NDArray[np.float64]]


def _evaluate(
    the_world: World, homes: Sequence[int], split: str, rules: Sequence[str]
) -> dict[str, Any]:
    """Per rule [world score, per-home scores…], and each gate's weights on its own rows."""
    n = len(homes)
    env = the_world.env(split, [h for _ in rules for h in homes])
    members = bundle_members_fn(bundle_dir("all"))
    gates: dict[str, Gating] = {
        r: bundle_gating(gated_dir(GATE_RULES[r])) for r in rules if r in GATE_RULES
    }
    seen: dict[str, list[NDArray[np.float64]]] = {r: [] for r in gates}

    def policy(obs: NDArray[np.floating]) -> NDArray[np.float64]:
        actions, sigma = members(obs)  # [E, 5, 1]
        served = np.empty(len(obs))
        for i, rule in enumerate(rules):
            block = slice(i * n, (i + 1) * n)
            if rule in MEMBER_NAMES:
                served[block] = actions[block, MEMBER_NAMES.index(rule), 0]
            elif rule in MEAN_RULES:
                served[block] = actions[block][:, list(MEAN_RULES[rule]), 0].mean(axis=1)
            else:
                keep = list(SPECIALISTS) if GATE_RULES[rule] == "specialists" else list(range(5))
                weights = gates[rule].weights_fn(obs[block])
                seen[rule].append(np.asarray(weights, np.float64))
                part = None if sigma is None else sigma[block][:, keep]
                served[block] = gates[rule].combine(weights, actions[block][:, keep], part)[:, 0]
        return served

    costs = run_policy(env, policy, hours=args_hours(split))
    result: dict[str, Any] = {"homes": list(homes), "scores": {}, "weights": {}}
    for i, rule in enumerate(rules):
        block = slice(i * n, (i + 1) * n)
        part = Costs(*(np.asarray(getattr(costs, f))[block] for f in _COST_FIELDS))
        per_home = [float(x) for x in world_scores(part, the_world.emissions)]
        result["scores"][rule] = [world_score(part, the_world.emissions), *per_home]
    for rule, rows in seen.items():
        w = np.concatenate(rows)  # [hours·homes, members]
        result["weights"][rule] = {"mean": w.mean(axis=0).tolist(), "std": w.std(axis=0).tolist()}
    return result


_COST_FIELDS = ("price_cost", "emission_cost", "noop_price_cost", "noop_emission_cost")
_HOURS: dict[str, int | None] = {"train": None, "test": None}


def args_hours(split: str) -> int | None:
    return _HOURS[split]


def _run(stage: str, names: Sequence[str], homes: Sequence[int], rules: Sequence[str]) -> int:
    split = "train" if stage == "choose" else "test"
    hours = args_hours(split)
    out = RUNS / (stage if hours is None else f"{stage}_first{hours}h")  # a cut run: elsewhere
    out = out.with_name(out.name + _SEED["suffix"])
    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        path = out / f"{name}.json"
        if path.exists():
            continue
        started = time.perf_counter()
        result = _evaluate(world(name), homes, split, rules)
        path.write_text(json.dumps(result) + "\n")
        print(f"{stage} {name}: {time.perf_counter() - started:.0f} s", flush=True)
    return 0


def choose(args: argparse.Namespace) -> int:
    rules = (*MEMBER_NAMES, *MEAN_RULES)
    return _run("choose", args.worlds or SPECIALIST_WORLDS, sources(1), rules)


def test(args: argparse.Namespace) -> int:
    return _run("test", args.worlds or (*SPECIALIST_WORLDS, *NEW_WORLDS), targets(1), RULES)


# --- report -------------------------------------------------------------------------------------


def exact_wilcoxon(x: Sequence[float], y: Sequence[float]) -> float:
    """Two-sided exact Wilcoxon signed-rank p of paired x, y, zero differences dropped (NaN when
    every pair is equal)."""
    from scipy.stats import wilcoxon

    d = np.asarray(x, np.float64) - np.asarray(y, np.float64)
    d = d[d != 0.0]
    if len(d) == 0:
        return float("nan")
    return float(wilcoxon(d, method="exact").pvalue)


def _pct(v: float) -> str:
    return f"{100 * v:.2f}"


def report(args: argparse.Namespace) -> int:
    root = args.runs
    lines = [
        "# Table 5 in our domain: results (written by `study.py report`)",
        "",
        "Scores: the world's cost over no battery, % (lower is better); `citylearn2022` scores "
        "½(price + emission), the others the bill. p: exact two-sided Wilcoxon signed-rank over "
        "the 10 homes (zero pairs dropped), Holm over the worlds within each comparison.",
        "",
    ]
    choose_rows = {
        p.stem: json.loads(p.read_text()) for p in sorted((root / "choose").glob("*.json"))
    }
    if choose_rows:
        lines += [
            "## Sources, train split (what the design looked at)",
            "",
            "| world | " + " | ".join((*MEMBER_NAMES, *MEAN_RULES)) + " |",
            "|---|" + "---|" * (len(MEMBER_NAMES) + len(MEAN_RULES)),
        ]
        for name in (*SPECIALIST_WORLDS, *NEW_WORLDS):
            if name in choose_rows:
                s = choose_rows[name]["scores"]
                cells = [_pct(s[r][0]) for r in (*MEMBER_NAMES, *MEAN_RULES)]
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    tests = root / f"test{_SEED['suffix']}"
    test_rows = {p.stem: json.loads(p.read_text()) for p in sorted(tests.glob("*.json"))}
    order = [n for n in (*SPECIALIST_WORLDS, *NEW_WORLDS) if n in test_rows]
    if not order:
        print("\n".join(lines))
        return 0
    lines += [
        "## Fold 1's targets, test split",
        "",
        "Bold: the lowest of the row's rules. *sources' pick*: the member or mean that costs least "
        "in that world on the sources' train split (a world-aware fixed choice, what a gate that "
        "only recognised the world could at best do), its test score beside it.",
        "",
        "| world | made for | " + " | ".join(RULES) + " | sources' pick |",
        "|---|---|" + "---|" * (len(RULES) + 1),
    ]
    for name in order:
        s = test_rows[name]["scores"]
        best = min(s[r][0] for r in RULES)
        cells = [f"**{_pct(s[r][0])}**" if s[r][0] == best else _pct(s[r][0]) for r in RULES]
        if name in choose_rows:
            fixed = choose_rows[name]["scores"]
            pick = min(fixed, key=lambda r: fixed[r][0])
            cells.append(f"{pick}: {_pct(s[pick][0])}")
        else:
            cells.append("")
        made = (
            "specialist " + MEMBER_NAMES[SPECIALIST_WORLDS.index(name)]
            if name in SPECIALIST_WORLDS
            else "none"
        )
        lines.append(f"| {name} | {made} | " + " | ".join(cells) + " |")
    comparisons = {
        "gate_specialists vs mean_specialists": ("gate_specialists", "mean_specialists"),
        "gate_all vs mean_all": ("gate_all", "mean_all"),
        "gate_all vs generalist": ("gate_all", "generalist"),
        "mean_specialists vs generalist": ("mean_specialists", "generalist"),
    }
    lines += [
        "",
        "## Paired tests (points = second − first: positive when the first costs less)",
        "",
        "| world | " + " | ".join(f"{c}: points / p / Holm p" for c in comparisons) + " |",
        "|---|" + "---|" * len(comparisons),
    ]
    table: dict[str, list[tuple[float, float]]] = {c: [] for c in comparisons}
    for c, (a, b) in comparisons.items():
        for name in order:
            s = test_rows[name]["scores"]
            table[c].append((100 * (s[b][0] - s[a][0]), exact_wilcoxon(s[a][1:], s[b][1:])))
    adjusted = {c: holm([p for _, p in table[c]]) for c in comparisons}
    for i, name in enumerate(order):
        cells = [
            f"{table[c][i][0]:+.2f} / {table[c][i][1]:.3f} / {adjusted[c][i]:.3f}"
            for c in comparisons
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## The gates' weights on the held-out observations (targets, test split, along each "
        "gate's own trajectory): mean / std per member",
        "",
        "| world | gate | " + " | ".join(MEMBER_NAMES) + " |",
        "|---|---|" + "---|" * len(MEMBER_NAMES),
    ]
    for name in order:
        for rule in GATE_RULES:
            w = test_rows[name]["weights"].get(rule)
            if w is None:
                continue
            cells = [f"{m:.3f} / {sd:.3f}" for m, sd in zip(w["mean"], w["std"], strict=True)]
            cells += [""] * (len(MEMBER_NAMES) - len(cells))
            lines.append(f"| {name} | {rule} | " + " | ".join(cells) + " |")
    for members in GATE_RULES.values():
        history = root / f"gate_{members}{_SEED['suffix']}" / "history.json"
        if not history.exists():
            continue
        records = json.loads(history.read_text())
        lines += [
            "",
            f"## Learning curve of the gate over `{members}` (per pass; pass 1 explores)",
            "",
            "| pass | train (sampled), % | sources (gate), % | targets test (gate), % | β | "
            + " | ".join(f"targets test {w}" for w in SPECIALIST_WORLDS)
            + " |",
            "|---|---|---|---|---|" + "---|" * len(SPECIALIST_WORLDS),
        ]
        for r in records:
            worlds_test = r.get("charts/test_cost_worlds", {})
            cells = [_pct(worlds_test[w]) if w in worlds_test else "" for w in SPECIALIST_WORLDS]
            lines.append(
                f"| {r['pass']} | {_pct(r['charts/train_cost'])} | "
                f"{_pct(r.get('charts/source_cost/gating', float('nan')))} | "
                f"{_pct(r.get('charts/test_cost/gating', float('nan')))} | "
                f"{r.get('charts/kl_coeff', float('nan')):.2f} | " + " | ".join(cells) + " |"
            )
    print("\n".join(lines))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--hours", type=int, default=None, help="cut every run (timing only)")
    parser.add_argument("--seed", type=int, default=GATE.seed, help="the gates' seed")
    sub = parser.add_subparsers(dest="stage", required=True)
    p = sub.add_parser("fit")
    p.add_argument("--data", type=Path, default=RUNS / "data4")
    p.set_defaults(func=fit)
    p = sub.add_parser("gate")
    p.add_argument("--members", choices=tuple(GATE_RULES.values()), required=True)
    p.add_argument("--episodes", type=int, default=0, help="0: GATE's")
    p.set_defaults(func=gate)
    for stage, func in (("choose", choose), ("test", test)):
        p = sub.add_parser(stage)
        p.add_argument("--worlds", type=lambda s: s.split(","), default=None)
        p.set_defaults(func=func)
    p = sub.add_parser("report")
    p.add_argument("--runs", type=Path, default=HERE)
    p.set_defaults(func=report)
    args = parser.parse_args(argv)
    _HOURS.update(train=args.hours, test=args.hours)
    _SEED["suffix"] = "" if args.seed == GATE.seed else f"_seed{args.seed}"
    result: int = args.func(args)
    return result


if __name__ == "__main__":
    torch.set_num_threads(1)
    sys.exit(main())
