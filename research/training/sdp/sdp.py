"""The stochastic-DP controller alone and blended with the pooled ensemble (issue #14.3).

    PYTHONPATH=. .venv/bin/python research/training/sdp/sdp.py > sdp.md

Per fold, ``clients.sim.sdp.fit_on(sources(fold), "train")`` fits the controller on the fold's
5 sources over the train split (Aug–Dec) — the data the fold's ensembles were trained on — and
it acts on the fold's 10 targets over the test split (Jan–Jul), which it has never seen.

Then it is blended with the fold's pooled ensemble (``../pooled/pooled.py``: every kept
``randomised`` bundle's members as one ensemble): ``a = (1 − α)·ensemble + α·sdp``, clipped to
[−1, 1], the ensemble under σ-weighted, min-σ or the mean. α = 0 is the pooled ensemble, α = 1
the controller alone. The mean blend is the one a plain bundle could serve (the pooled members
and the controller's ONNX actor as members under ``weighted``, (1 − α)/N each and α for the
controller); the σ blends need the controller as the bundle's planner instead
(``service/models/default``, ``default_bundle.json``).

**What chooses**: per fold and strategy, α is the one with the lowest cost on the fold's
*sources'* train split. Every variant's test cost on the targets is printed beside it and chose
nothing. Last, per building, the test cost of the chosen min-σ blend and of the controller alone
beside the rule, the building's own hindsight bound (``clients.sim.oracle.building_bounds``) and
the share of the savings the blend captures.

**Is it significant?** There is one pool per fold, so the last section blends each kept bundle
on its own (14 over the folds), α chosen per fold and strategy by the mean over the fold's
bundles of the sources' train cost, and compares bundle by bundle, paired, on the test split:
the chosen blend against the bundle alone (α = 0) and against the controller alone (α = 1),
with the two-sided exact Wilcoxon signed-rank p-value without the zero pairs (a bundle whose chosen
α is 1 *is* the controller alone) and Holm's correction over the table (one family;
``trainer.significance``, issue #30.4). Until 2026-12-24 this printed scipy's one-sided p, the
normal approximation once zeros are present (0.0216 where the exact one-sided p is 1/32).
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np

from clients.sim.baselines import rbc_chorus
from clients.sim.costs import Costs, ratio_of_sums_score
from clients.sim.oracle import building_bounds, hindsight_bounds, savings_share
from clients.sim.rollout import run_policy
from clients.sim.sdp import SdpPolicy, fit_on
from clients.sim.splits import sources, targets
from clients.sim.vec_env import VecBatteryEnv
from trainer.evaluation import MembersFn, bundle_members_fn, subset_costs
from trainer.selection import Score, choose_lowest

sys.path.insert(0, str(Path(__file__).parent.parent / "protocol_3folds"))
sys.path.insert(0, str(Path(__file__).parent.parent / "pooled"))
sys.path.insert(0, str(Path(__file__).parent.parent / "rule_blend"))
from blend import (
    PAIRED_HEADER,
    paired_table,
    variant_policy,
)  # a sibling results script: the same test, policy
from guard import bundles  # a sibling results script: the same bundle list
from pooled import alpha_table, pooled_members  # a sibling results script: the same pool, table

ALPHAS = (0.0, 0.2, 0.4, 0.6, 0.7, 0.8, 0.9, 1.0)
STRATEGIES = ("sigma_weighted", "min_sigma", "mean")
VARIANTS = list(itertools.product(STRATEGIES, ALPHAS))
"""Env row ``e`` runs variant ``VARIANTS[e % len(VARIANTS)]``."""


def costs_by_variant(
    members: MembersFn, sdp: SdpPolicy, buildings: tuple[int, ...], split: str
) -> list[Costs]:
    """Per-building costs of every variant on ``buildings`` over ``split``, in VARIANTS order."""
    k = len(VARIANTS)
    strategy = np.array([v[0] for v in VARIANTS] * len(buildings))
    alpha = np.array([v[1] for v in VARIANTS] * len(buildings))
    no_guard = np.full(len(strategy), np.inf)
    policy = variant_policy(members, strategy, alpha, no_guard, rule=sdp)
    costs = run_policy(VecBatteryEnv(list(buildings), split, copies=k), policy)
    return [subset_costs(costs, slice(v, None, k)) for v in range(k)]


def scores(costs: list[Costs]) -> list[float]:
    return [ratio_of_sums_score(c) for c in costs]


def bundle_by_bundle(found: list[tuple[int, int, Path]], fits: dict[int, SdpPolicy]) -> None:
    """The last section: each bundle blended on its own, paired tests over the bundles."""
    pairs: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {s: [] for s in STRATEGIES}
    print("\n## Bundle by bundle: the chosen blend against each part alone (test split; paired)")
    for fold in (1, 2, 3):
        mine = [path for f, _, path in found if f == fold]
        train = np.array(
            [
                scores(costs_by_variant(bundle_members_fn(p), fits[fold], sources(fold), "train"))
                for p in mine
            ]
        )
        test = np.array(
            [
                scores(costs_by_variant(bundle_members_fn(p), fits[fold], targets(fold), "test"))
                for p in mine
            ]
        )
        for strategy in STRATEGIES:
            rows = [i for i, v in enumerate(VARIANTS) if v[0] == strategy]
            # The mean over the fold's bundles of each variant's sources' train cost, through
            # trainer.selection, which refuses any test-split score.
            picked = choose_lowest(
                Score(i, "train", float(train[b, i])) for i in rows for b in range(len(train))
            )
            assert isinstance(picked, int)
            chosen = picked
            print(
                f"\nfold {fold}, {strategy}: α = {VARIANTS[chosen][1]:.1f} chosen; test "
                f"{100 * test[:, chosen].mean():.2f} (bundles alone "
                f"{100 * test[:, rows[0]].mean():.2f}, sdp alone {100 * test[0, rows[-1]]:.2f})"
            )
            pairs[strategy].append((test[:, chosen], test[:, rows[0]], test[:, rows[-1]]))
    print(f"\n| blend against | strategy {PAIRED_HEADER}")
    print("|---|---|---|---|---|---|---|")
    rows = []
    for strategy, by_fold in pairs.items():
        blended = np.concatenate([b for b, _, _ in by_fold])
        for label, k in (("the bundle alone", 1), ("sdp alone", 2)):
            other = np.concatenate([part[k] for part in by_fold])
            rows.append((f"{label} | {strategy}", blended, other))
    print("\n".join(paired_table(rows)))


def main() -> None:
    found = [(fold, path) for name, fold, _, path in bundles() if name == "randomised"]
    fits: dict[int, SdpPolicy] = {}
    summary: list[tuple[int, float, float, float, float, float, float]] = []
    print("# The stochastic-DP controller, alone and blended (`sdp.py`)")
    print("\nTest costs in % (1.0 = no battery), each fold's 10 targets over Jan–Jul.")
    for fold in (1, 2, 3):
        sdp = fits[fold] = fit_on(sources(fold), "train")
        members = pooled_members([path for f, path in found if f == fold])
        train_costs = costs_by_variant(members, sdp, sources(fold), "train")
        test_costs = costs_by_variant(members, sdp, targets(fold), "test")
        train = np.array([ratio_of_sums_score(c) for c in train_costs])
        test = np.array([ratio_of_sums_score(c) for c in test_costs])
        print(f"\n## fold {fold}: sdp fitted on sources {sources(fold)}, train split")
        print(f"\n{sum(f == fold for f, _ in found)} randomised bundles pooled.")
        chosen_by = alpha_table(VARIANTS, train, test)
        rule = run_policy(VecBatteryEnv(list(targets(fold)), "test"), rbc_chorus)
        alone = len(ALPHAS) - 1  # sigma_weighted, α = 1: the controller alone
        bounds = building_bounds(targets(fold), "test")
        blend = test_costs[chosen_by["min_sigma"]]
        print(
            "\n| building | min-σ blend, chosen α | sdp alone | rbc_chorus | own bound | "
            "blend's share of savings |"
        )
        print("|---|---|---|---|---|---|")
        for i, building in enumerate(targets(fold)):
            score = float(blend.score[i])
            print(
                f"| {building} | {100 * score:.2f} | {100 * test_costs[alone].score[i]:.2f} | "
                f"{100 * rule.score[i]:.2f} | {100 * bounds[i]:.2f} | "
                f"{100 * savings_share(score, float(bounds[i])):.1f} |"
            )
        summary.append(
            (
                fold,
                test[alone],
                test[chosen_by["sigma_weighted"]],
                test[chosen_by["min_sigma"]],
                test[chosen_by["mean"]],
                ratio_of_sums_score(rule),
                hindsight_bounds(targets(fold), "test").set_score,
            )
        )
    print("\n## Over the folds (test split, targets)")
    print(
        "\n| fold | sdp alone | σ-weighted blend | min-σ blend | mean blend | rbc_chorus | bound | "
        "min-σ blend's share of savings |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for fold, *scores, bound in summary:
        cells = " | ".join(f"{100 * s:.2f}" for s in (*scores, bound))
        print(f"| {fold} | {cells} | {100 * savings_share(scores[2], bound):.1f} |")
    means = np.mean([row[1:] for row in summary], axis=0)
    print("| mean | " + " | ".join(f"{100 * m:.2f}" for m in means) + " | |")
    by_trial = [
        (fold, trial, path) for name, fold, trial, path in bundles() if name == "randomised"
    ]
    bundle_by_bundle(by_trial, fits)


if __name__ == "__main__":
    main()
