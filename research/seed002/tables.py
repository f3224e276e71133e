"""Seed 002's Tables 1–3 in our domain: base models alone, fixed group weights, majority direction.

Members: the embedded ``heterogeneous`` bundle's groups (SAC, TD3, PPO, the external actor) and,
with ``--gail``, a GAIL bundle's members as a fifth group. A rule is a weight per *group* (shared
equally by its members; seed 002's a = Σ w_i a_i with Σ w_i = 1 over its base models) or the
majority direction (``bundles.aggregation``'s ``majority_direction`` over every member). Every
rule runs closed loop on its own copy of the buildings in one ``VecBatteryEnv`` (one members call
an hour for all rules), scored as ``trainer.evaluation`` scores (ratio of sums, 100 % = no battery).

``--sweep`` (Table 2): the grid of group weights in {0, 1, 2, 3}, deduplicated by ratio, run on
fold 1's sources' train split (buildings 1–5, Aug–Dec); the weights with the lowest train cost are
chosen there and then, with the other rules, reported on fold 1's targets' test split, with
two-sided Wilcoxon signed-rank tests across the 10 target buildings.

    OMP_NUM_THREADS=1 PYTHONPATH=. python research/seed002/tables.py --sweep \
        [--gail research/seed002/bundles/gail] --out research/seed002/results.json
"""

from __future__ import annotations

import argparse
import itertools
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import wilcoxon

from bundles.aggregation import aggregate
from bundles.manifest import read_manifest
from clients.sim.costs import ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.splits import sources, targets
from clients.sim.vec_env import VecBatteryEnv
from trainer.evaluation import bundle_members_fn, subset_costs

HETEROGENEOUS = Path("service/models/heterogeneous")
MAJORITY = "majority_direction"
Rule = tuple[float, ...] | str


def member_groups(bundles: Sequence[Path]) -> tuple[list[str], np.ndarray]:
    """Group names in first-seen order and each member's group index (over all bundles)."""
    names: list[str] = []
    index = []
    for bundle in bundles:
        for member in read_manifest(bundle).members:
            if member.algorithm not in names:
                names.append(member.algorithm)
            index.append(names.index(member.algorithm))
    return names, np.array(index)


def member_weights(group_weights: Sequence[float], group_of: np.ndarray) -> np.ndarray:
    """Per-member weights: each group's normalised weight shared equally by its members."""
    w = np.asarray(group_weights, np.float64) / float(np.sum(group_weights))
    sizes = np.bincount(group_of, minlength=len(w))
    return w[group_of] / sizes[group_of]


def majority_members(rule: str, names: Sequence[str], group_of: np.ndarray) -> np.ndarray:
    """The members voting under ``majority_direction`` or ``majority_direction:g1,g2`` (groups)."""
    _, _, listed = rule.partition(":")
    groups = [names.index(g) for g in listed.split(",")] if listed else list(range(len(names)))
    return np.flatnonzero(np.isin(group_of, groups))


def paper_rules(names: Sequence[str]) -> list[Rule]:
    """Seed 002's Table 2 and 3 rows, where every group they name is in ``names``."""
    rows = [
        {"ppo": 1, "gail": 1},
        {"ppo": 1, "td3": 1},
        {"ppo": 1, "td3": 1, "gail": 1},
        {"td3": 1, "ppo": 1, "sac": 1},
        {"td3": 2, "ppo": 1, "sac": 2},
        {"td3": 2, "ppo": 2, "sac": 1},
        {"td3": 1, "ppo": 2, "sac": 2},
        {"td3": 3, "ppo": 1, "sac": 1},
        {"td3": 1, "ppo": 1, "gail": 8},
        {"td3": 8, "ppo": 1, "gail": 1},
    ]
    rules: list[Rule] = [
        tuple(float(row.get(n, 0)) for n in names) for row in rows if set(row) <= set(names)
    ]
    for voters in (("td3", "ppo", "sac"), ("ppo", "td3", "gail")):
        if set(voters) <= set(names):
            rules.append(f"{MAJORITY}:{','.join(voters)}")
    return rules


def run_rules(
    bundles: Sequence[Path], rules: Sequence[Rule], buildings: Sequence[int], split: str
) -> tuple[list[float], list[list[float]]]:
    """Each rule's ratio-of-sums cost and its per-building costs on ``buildings``' ``split``."""
    fns = [bundle_members_fn(b) for b in bundles]
    names, group_of = member_groups(bundles)
    k = len(rules)
    weights = [None if isinstance(r, str) else member_weights(r, group_of) for r in rules]
    voters = [majority_members(r, names, group_of) if isinstance(r, str) else None for r in rules]

    def policy(obs: np.ndarray) -> np.ndarray:
        actions = np.concatenate([fn(obs)[0] for fn in fns], axis=1)  # [E, members, 1]
        out = np.empty(len(obs))
        for i, w in enumerate(weights):
            rows = slice(i, None, k)
            if w is None:
                voting = actions[rows][:, voters[i]]
                out[rows] = aggregate(MAJORITY, voting, None).action[:, 0]
            else:
                out[rows] = np.einsum("n,en->e", w, actions[rows, :, 0])
        return out

    costs = run_policy(VecBatteryEnv(list(buildings), split, copies=k), policy)
    scores = [ratio_of_sums_score(subset_costs(costs, slice(i, None, k))) for i in range(k)]
    return scores, [[float(v) for v in costs.score[i::k]] for i in range(k)]


def weight_grid(groups: int, levels: Sequence[int] = (0, 1, 2, 3)) -> list[tuple[float, ...]]:
    """Every weight vector over ``levels`` but all-zero, one per distinct ratio."""
    seen: dict[tuple[float, ...], tuple[float, ...]] = {}
    for w in itertools.product(levels, repeat=groups):
        if sum(w) == 0:
            continue
        key = tuple(round(x / sum(w), 9) for x in w)
        seen.setdefault(key, tuple(float(x) for x in w))
    return list(seen.values())


def label(rule: Rule, names: Sequence[str]) -> str:
    if isinstance(rule, str):
        return rule
    used = [(n, w) for n, w in zip(names, rule, strict=True) if w]
    return ", ".join(n for n, _ in used) + " " + ":".join(f"{w:g}" for _, w in used)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--heterogeneous", type=Path, default=HETEROGENEOUS)
    parser.add_argument("--gail", type=Path, default=None)
    parser.add_argument("--sweep", action="store_true")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    bundles = [args.heterogeneous] + ([args.gail] if args.gail else [])
    names, group_of = member_groups(bundles)
    g = len(names)
    alone = [tuple(float(i == j) for j in range(g)) for i in range(g)]
    groups_mean = tuple(1.0 for _ in range(g))
    sizes = np.bincount(group_of, minlength=g)
    members_mean = tuple(float(s) for s in sizes)  # the bundle's own mean: every member alike
    rules: list[Rule] = [*alone, groups_mean, members_mean, MAJORITY]
    if not args.sweep:  # Tables 2–3's own rows; the sweep compares against its grid's choice
        rules += paper_rules(names)
    result: dict[str, Any] = {"groups": names, "group_sizes": sizes.tolist()}
    if args.sweep:
        grid = weight_grid(g)
        train_scores, _ = run_rules(bundles, grid, sources(1), "train")
        best = int(np.argmin(train_scores))
        result["sweep_train"] = [
            {"weights": w, "train_cost": s} for w, s in zip(grid, train_scores, strict=True)
        ]
        result["chosen_on_train"] = {"weights": grid[best], "train_cost": train_scores[best]}
        test_grid, _ = run_rules(bundles, grid, targets(1), "test")
        result["sweep_test"] = [
            {"weights": w, "test_cost": s} for w, s in zip(grid, test_grid, strict=True)
        ]
        rules.append(grid[best])
    test, per_building = run_rules(bundles, rules, targets(1), "test")
    train, _ = run_rules(bundles, rules, sources(1), "train")
    rows = []
    for rule, cost, tr, pb in zip(rules, test, train, per_building, strict=True):
        rows.append(
            {
                "rule": label(rule, names),
                "weights": rule,
                "test_cost": cost,
                "train_cost": tr,
                "test_building_costs": pb,
            }
        )
    # Two-sided Wilcoxon signed-rank over the 10 targets against the reference: the grid's choice
    # (--sweep) or the bundle's own mean (every member alike).
    reference = len(rows) - 1 if args.sweep else rules.index(members_mean)
    result["reference"] = rows[reference]["rule"]
    chosen = rows[reference]["test_building_costs"]
    for row in rows:
        if row["test_building_costs"] != chosen:
            row["wilcoxon_p_vs_reference"] = float(
                wilcoxon(chosen, row["test_building_costs"]).pvalue
            )
    result["rows"] = rows
    result["buildings"] = {"train": list(sources(1)), "test": list(targets(1))}
    args.out.write_text(json.dumps(result, indent=1))
    for row in rows:
        p = row.get("wilcoxon_p_vs_reference")
        print(
            f"{row['rule']:40s} test {100 * row['test_cost']:.2f} %  train "
            f"{100 * row['train_cost']:.2f} %  p {'' if p is None else f'{p:.3g}'}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
