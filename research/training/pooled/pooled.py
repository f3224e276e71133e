"""Every trial's members in one ensemble: a fold's randomised bundles pooled (issue #14.3).

    PYTHONPATH=. .venv/bin/python research/training/pooled/pooled.py > pooled.txt

A fold's kept ``randomised`` bundles (``../protocol_3folds/guard.py``'s list; 5 / 4 / 5 on folds
1 / 2 / 3), each 4 members trained by its own trial, act as one ensemble of all their members:
every hour each bundle's ``ensemble.onnx`` is run and the member actions and σ are concatenated
before ``bundles.aggregation.aggregate``. Independent trials differ in seed and so in what their
members learned, which one trial's DvD term can only partly buy. Served with the blend of
``../rule_blend`` (``a = (1 − α)·ensemble + α·rbc_chorus``, α = 0 is the pooled ensemble alone).

**What chooses**: per fold and strategy, α is the one with the lowest cost on the fold's
*sources'* train split (the buildings and months every pooled bundle was trained on). Every
variant's test cost on the fold's targets is printed beside it and chose nothing. Last, per
building, the test cost of min-σ with its chosen α beside the rule and the building's own
hindsight bound (``clients.sim.oracle.building_bounds``) and the share of the savings it allows.
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np

from clients.sim.baselines import rbc_chorus
from clients.sim.costs import Costs, ratio_of_sums_score
from clients.sim.oracle import building_bounds, savings_share
from clients.sim.rollout import run_policy
from clients.sim.splits import sources, targets
from clients.sim.vec_env import VecBatteryEnv
from trainer.evaluation import MembersFn, bundle_members_fn, subset_costs
from trainer.selection import Score, choose_lowest

sys.path.insert(0, str(Path(__file__).parent.parent / "protocol_3folds"))
sys.path.insert(0, str(Path(__file__).parent.parent / "rule_blend"))
from blend import variant_policy  # a sibling results script: the same blended policy
from guard import bundles  # a sibling results script: the same bundle list

ALPHAS = (0.0, 0.2, 0.4, 0.6)
STRATEGIES = ("sigma_weighted", "min_sigma", "mean")
VARIANTS = list(itertools.product(STRATEGIES, ALPHAS))
"""Env row ``e`` runs variant ``VARIANTS[e % len(VARIANTS)]``."""


def pooled_members(paths: list[Path]) -> MembersFn:
    """The members of every bundle in ``paths`` as one :data:`MembersFn` (actions and σ joined)."""
    parts = [bundle_members_fn(path) for path in paths]

    def members(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        outputs = [part(obs) for part in parts]
        sigmas = [sigma for _, sigma in outputs if sigma is not None]
        joined = np.concatenate(sigmas, axis=1) if len(sigmas) == len(outputs) else None
        return np.concatenate([actions for actions, _ in outputs], axis=1), joined

    return members


def costs_by_variant(members: MembersFn, buildings: tuple[int, ...], split: str) -> list[Costs]:
    """Per-building costs of every variant on ``buildings`` over ``split``, in VARIANTS order."""
    k = len(VARIANTS)
    strategy = np.array([v[0] for v in VARIANTS] * len(buildings))
    alpha = np.array([v[1] for v in VARIANTS] * len(buildings))
    no_guard = np.full(len(strategy), np.inf)
    policy = variant_policy(members, strategy, alpha, no_guard)
    costs = run_policy(VecBatteryEnv(list(buildings), split, copies=k), policy)
    return [subset_costs(costs, slice(v, None, k)) for v in range(k)]


def alpha_table(
    variants: list[tuple[str, float]], train: np.ndarray, test: np.ndarray
) -> dict[str, int]:
    """Print each (strategy, α) variant's train and test cost, mark the α with the lowest train
    cost per strategy and return those variants' indices by strategy (``../sdp/sdp.py`` too)."""
    print("\n| strategy | α | sources' train split | targets' test split |")
    print("|---|---|---|---|")
    chosen_by: dict[str, int] = {}
    for strategy in dict.fromkeys(v[0] for v in variants):
        rows = [i for i, v in enumerate(variants) if v[0] == strategy]
        # trainer.selection refuses any test-split score: only the train costs enter the choice.
        picked = choose_lowest(Score(i, "train", float(train[i])) for i in rows)
        assert isinstance(picked, int)
        chosen = chosen_by[strategy] = picked
        for i in rows:
            mark = " ← chosen" if i == chosen else ""
            print(
                f"| {strategy} | {variants[i][1]:.1f} | {100 * train[i]:.2f} | "
                f"{100 * test[i]:.2f}{mark} |",
                flush=True,
            )
    return chosen_by


def per_building(fold: int, costs: Costs, rule: Costs) -> None:
    """Print the chosen variant's per-building test costs beside the rule and the bounds."""
    bounds = building_bounds(targets(fold), "test")
    print("\n| building | pooled min-σ, chosen α | rbc_chorus | own bound | share of savings |")
    print("|---|---|---|---|---|")
    for i, building in enumerate(targets(fold)):
        score = float(costs.score[i])
        share = savings_share(score, float(bounds[i]))
        print(
            f"| {building} | {100 * score:.2f} | {100 * rule.score[i]:.2f} | "
            f"{100 * bounds[i]:.2f} | {100 * share:.1f} |"
        )


def main() -> None:
    found = [(fold, path) for name, fold, _, path in bundles() if name == "randomised"]
    for fold in (1, 2, 3):
        members = pooled_members([path for f, path in found if f == fold])
        train_costs = costs_by_variant(members, sources(fold), "train")
        test_costs = costs_by_variant(members, targets(fold), "test")
        train = np.array([ratio_of_sums_score(c) for c in train_costs])
        test = np.array([ratio_of_sums_score(c) for c in test_costs])
        print(f"\n## fold {fold}: {sum(f == fold for f, _ in found)} randomised bundles pooled")
        chosen_by = alpha_table(VARIANTS, train, test)
        rule = run_policy(VecBatteryEnv(list(targets(fold)), "test"), rbc_chorus)
        per_building(fold, test_costs[chosen_by["min_sigma"]], rule)


if __name__ == "__main__":
    main()
