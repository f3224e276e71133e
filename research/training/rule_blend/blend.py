"""The ensemble's action blended with our hand rule's, α chosen on the sources (issue #14.3).

    PYTHONPATH=. .venv/bin/python research/training/rule_blend/blend.py > blend.txt

Every kept bundle of the ``randomised`` method (``../protocol_3folds/guard.py``'s list) acts with
``a = (1 − α)·ensemble + α·rbc_chorus`` (``clients.sim.baselines.rbc_chorus``, the rule of
``chorus simulate --policy rbc_chorus``), the ensemble under σ-weighted or min-σ, then with or
without the discharge guard at share 1.0 (``clients.guard``, the share fixed before). α = 0 is
the ensemble, α = 1 the rule (guarded or not).

**What chooses α**: the mean over a fold's bundles of the cost on that fold's *sources'* train
split (the buildings and months the bundles were trained on), per strategy and guard setting.
Then every α is scored on the fold's targets, test split, and printed, so the chosen α's test
cost can be read beside the others — they choose nothing.

**Is the chosen blend better than the ensemble alone?** The same bundle is scored with and
without the blend, so the comparison is paired: per (strategy, guard) the last table counts the
bundles whose test cost the chosen α lowers, and gives the two-sided exact Wilcoxon signed-rank
p-value without the zero pairs (``trainer.significance.wilcoxon_signed_rank``), per fold and over
every fold's bundles, with Holm's correction over the table's rows (one family; issue #30.4).
Until 2026-12-24 it printed scipy's one-sided p, which is the normal approximation as soon as a
zero or a tie is present.

One rollout per bundle and split: every (strategy, guard, α) variant is a copy of each building
(``VecBatteryEnv(copies=...)``), the members are queried once per hour for all of them.
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np

from bundles.aggregation import aggregate
from clients.guard import discharge_guard
from clients.sim.baselines import BatchPolicy, rbc_chorus
from clients.sim.costs import ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.splits import sources, targets
from clients.sim.vec_env import VecBatteryEnv
from trainer.evaluation import MembersFn, bundle_members_fn, subset_costs
from trainer.selection import Score, choose_lowest
from trainer.significance import holm, wilcoxon_signed_rank

sys.path.insert(0, str(Path(__file__).parent.parent / "protocol_3folds"))
from guard import bundles  # a sibling results script: the same bundle list

ALPHAS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
STRATEGIES = ("sigma_weighted", "min_sigma")
GUARDS = (np.inf, 1.0)
VARIANTS = list(itertools.product(STRATEGIES, GUARDS, ALPHAS))
"""Env row ``e`` runs variant ``VARIANTS[e % len(VARIANTS)]``."""


def variant_policy(
    members: MembersFn,
    strategy: np.ndarray,
    alpha: np.ndarray,
    share: np.ndarray,
    rule: BatchPolicy = rbc_chorus,
) -> BatchPolicy:
    """Env row e: ``members`` under ``strategy[e]``, blended with ``rule`` by ``alpha[e]``,
    clipped to [-1, 1] and guarded with ``share[e]`` (inf: no guard), as the controller does.

    The members are queried once per hour for every row (``../pooled/pooled.py`` and
    ``../sdp/sdp.py`` use it too).
    """

    def policy(obs: np.ndarray) -> np.ndarray:
        actions, sigma = members(obs)
        ensemble = np.empty(len(obs))
        for name in np.unique(strategy):
            rows = strategy == name
            part = None if sigma is None else sigma[rows]
            ensemble[rows] = aggregate(str(name), actions[rows], part).action[:, 0]
        blended = np.clip((1.0 - alpha) * ensemble + alpha * rule(obs), -1.0, 1.0)
        return discharge_guard(blended, obs, share)

    return policy


def costs_by_variant(bundle: Path, buildings: tuple[int, ...], split: str) -> np.ndarray:
    """Ratio-of-sums cost of every variant on ``buildings`` over ``split``, ``[len(VARIANTS)]``."""
    k = len(VARIANTS)
    strategy = np.array([v[0] for v in VARIANTS] * len(buildings))
    share = np.array([v[1] for v in VARIANTS] * len(buildings))
    alpha = np.array([v[2] for v in VARIANTS] * len(buildings))
    policy = variant_policy(bundle_members_fn(bundle), strategy, alpha, share)
    costs = run_policy(VecBatteryEnv(list(buildings), split, copies=k), policy)
    return np.array([ratio_of_sums_score(subset_costs(costs, slice(v, None, k))) for v in range(k)])


PAIRED_HEADER = (
    "| bundles lowered | pairs that differ | mean change (points) | two-sided exact Wilcoxon p "
    "| Holm p (this table) |"
)


def paired_table(rows: list[tuple[str, np.ndarray, np.ndarray]]) -> list[str]:
    """Markdown rows, one per (label, chosen, alone): the paired test and Holm over the rows.

    The rows of one table are one family (the question "does the blend change the cost?" asked
    once per row), so their p-values are Holm-corrected together.
    """
    tests = [wilcoxon_signed_rank(chosen, alone) for _, chosen, alone in rows]
    adjusted = holm([t.p for t in tests])
    lines = []
    for (label, chosen, alone), test, p_holm in zip(rows, tests, adjusted, strict=True):
        change = 100 * (chosen - alone)
        lines.append(
            f"| {label} | {test.lowered} / {len(change)} | {test.pairs} | {change.mean():+.2f} | "
            f"{test.p:.3g} | {p_holm:.3g} |"
        )
    return lines


def main() -> None:
    found = [(fold, trial, path) for name, fold, trial, path in bundles() if name == "randomised"]
    pairs: dict[tuple[str, float], list[tuple[int, np.ndarray, np.ndarray]]] = {}
    for fold in (1, 2, 3):
        mine = [(trial, path) for f, trial, path in found if f == fold]
        train = np.array([costs_by_variant(p, sources(fold), "train") for _, p in mine])
        test = np.array([costs_by_variant(p, targets(fold), "test") for _, p in mine])
        print(f"\n## fold {fold}: {len(mine)} randomised bundles (trials {[t for t, _ in mine]})")
        print("\n| strategy | guard | α | sources' train split | targets' test split |")
        print("|---|---|---|---|---|")
        for strategy, share in itertools.product(STRATEGIES, GUARDS):
            rows = [i for i, v in enumerate(VARIANTS) if v[:2] == (strategy, share)]
            # The mean over the fold's bundles of each variant's sources' train cost, through
            # trainer.selection, which refuses any test-split score.
            picked = choose_lowest(
                Score(i, "train", float(train[b, i])) for i in rows for b in range(len(train))
            )
            assert isinstance(picked, int)
            chosen = picked
            alone = rows[0]  # α = 0
            pairs.setdefault((strategy, share), []).append((fold, test[:, chosen], test[:, alone]))
            for i in rows:
                mark = " ← chosen" if i == chosen else ""
                print(
                    f"| {strategy} | {share} | {VARIANTS[i][2]:.1f} | "
                    f"{100 * train[:, i].mean():.2f} | {100 * test[:, i].mean():.2f}{mark} |",
                    flush=True,
                )
    print("\n## The chosen α against α = 0, bundle by bundle (test split; paired)")
    print(f"\n| strategy, guard, fold {PAIRED_HEADER}")
    print("|---|---|---|---|---|---|")
    rows = []
    for (strategy, share), by_fold in pairs.items():
        for fold, with_blend, without in by_fold:
            rows.append((f"{strategy}, {share}, fold {fold}", with_blend, without))
        blended = np.concatenate([c for _, c, _ in by_fold])
        unblended = np.concatenate([a for _, _, a in by_fold])
        rows.append((f"{strategy}, {share}, every fold", blended, unblended))
    print("\n".join(paired_table(rows)))


if __name__ == "__main__":
    main()
