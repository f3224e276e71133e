"""The learned ensemble the protocol's statistics choose (issue #14.3).

    PYTHONPATH=. .venv/bin/python research/training/protocol_3folds/make_default.py

Until 2026-12-24 this script also wrote the embedded default (``--write``: version 2026-12-18.2,
the chosen ``randomised`` fold-1 bundle under σ-weighted). Since then the default is the
protocol's best method, that method's five fold-1 bundles pooled, min-σ, blended with the
stochastic DP as the bundle's planner (``chorus compose research/training/sdp/
default_bundle.json --out service/models/default``; ``../sdp/README.md``), so this script only
reports the choice among the learned ensembles, on which that bundle's members rest.

1. **Method and strategy**: among the protocol's SAC ensembles (``assemble.gather()``: every
   committed 40-episode run of every fold) that have runs on every fold reached so far, under
   σ-weighted and min-σ, the lowest mean of the fold means of the *sources' train-split* cost
   (each run's last noise-free cost on its own five training buildings over Aug–Dec,
   ``RunResult.source_cost``), over the folds where every candidate has that cost logged (runs
   logged before it was have NaN; fold 1 of ``single``, ``non_diverse`` and ``diverse_0.4``), by
   ``trainer.selection.choose_lowest``, which refuses any test-split score. Until 2026-12-24 this
   step ranked by the mean *test* cost on the targets (issue #30.3). The test costs are printed
   beside the choice, with the two-sided Mann–Whitney p over every run (the runs of two methods
   are not paired: different seeds and members) and Holm's correction over the rivals; they
   choose nothing.
2. **Which trial ships**: the default has always been a fold-1 model (trained on buildings 1–5),
   so the candidates are that method's fold-1 bundles; the one with the lowest cost on the
   *sources'* train split under the chosen strategy ships. No target score chooses it.

It then prints the chosen bundle's fold-1 test cost, without and behind the controller's
discharge guard (share 1.0, fixed before).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.stats import mannwhitneyu

from clients.sim.splits import sources, targets
from trainer.evaluation import bundle_members_fn, evaluate_ensemble
from trainer.selection import Score, choose_lowest, mean_of_group_means
from trainer.significance import holm
from trainer.zeroshot.results import last_finite
from trainer.zeroshot.runs import method

# assemble.py sits beside this script, whose directory Python puts first on sys.path.
from assemble import gather  # isort: skip

HERE = Path(__file__).parent
ROOT = HERE.parents[2]  # the repository (research/training/protocol_3folds)
STRATEGIES = ("sigma_weighted", "min_sigma")
CANDIDATE_BUNDLES = {
    "randomised": sorted((HERE.parent / "domain_randomization").glob("bundle_trial*")),
}
"""Each method's committed fold-1 bundles (the unrandomised 40-episode diverse bundles of fold 1
were not kept but for two trials of issue #11's table, so that method could not ship one)."""


def choose_method() -> list[tuple[str, str]]:
    """The (method, strategy) pairs by sources' train cost, lowest first, printed with the tests.

    The mean of the fold means weighs every fold once. Only the folds where every candidate has
    a logged sources' cost count, so that no candidate is judged on a fold the others lack.
    """
    gathered = gather()
    folds = sorted({r.fold for r in gathered})
    # Candidates run on every fold the protocol has reached: the λ sweep's other λ (fold 1, one
    # trial each) cannot be chosen by statistics that have none of the other folds.
    covering = {
        m
        for m in {r.method for r in gathered}
        if sorted({r.fold for r in gathered if r.method == m}) == folds
    }
    results = [r for r in gathered if r.method in covering and method(r.method).members > 1]
    train_rows: list[Score] = []
    pooled_test: dict[tuple[str, str], np.ndarray] = {}
    test_by_fold: dict[tuple[str, str], list[float]] = {}
    for name in sorted({r.method for r in results}):
        runs = [r for r in results if r.method == name]
        for strategy in STRATEGIES:
            for r in runs:
                cost = last_finite(r.source_cost.get(strategy))
                if np.isfinite(cost):
                    train_rows.append(Score((name, strategy), "train", cost, group=r.fold))
            pooled_test[name, strategy] = np.array([r.final(strategy) for r in runs])
            test_by_fold[name, strategy] = [
                float(np.mean([r.final(strategy) for r in runs if r.fold == f])) for f in folds
            ]
    best = choose_lowest(train_rows)
    assert isinstance(best, tuple)
    train = mean_of_group_means(train_rows)
    shared = sorted(
        set.intersection(*({r.group for r in train_rows if r.candidate == k} for k in pooled_test))
    )
    ranked = sorted(train, key=lambda k: train[k])
    columns = " | ".join(f"fold {f} test" for f in folds)
    print(f"Chosen on the sources' train split, folds {shared} (the folds every candidate has).\n")
    print(
        f"| method | strategy | runs per fold | sources' train | {columns} | mean of folds, test |"
    )
    print("|---|---|---|---|" + "---|" * len(folds) + "---|")
    for key in ranked:
        counts = "/".join(
            str(sum(r.method == key[0] and r.fold == f for r in results)) for f in folds
        )
        cells = " | ".join(f"{100 * c:.2f}" for c in test_by_fold[key])
        mark = " ← chosen" if key == best else ""
        print(
            f"| {key[0]} | {key[1]} | {counts} | {100 * train[key]:.2f}{mark} | {cells} | "
            f"{100 * np.mean(test_by_fold[key]):.2f} |"
        )
    rivals = [k for k in ranked if k != best]
    p = [
        float(mannwhitneyu(pooled_test[best], pooled_test[k], alternative="two-sided").pvalue)
        for k in rivals
    ]
    for other, raw, adjusted in zip(rivals, p, holm(p), strict=True):
        print(
            f"two-sided Mann-Whitney U over every run's test cost, {best} vs {other}: "
            f"p = {raw:.4f}, Holm over the {len(rivals)} rivals {adjusted:.4f}"
        )
    return ranked


def choose_trial(name: str, strategy: str) -> Path:
    """``name``'s fold-1 bundle with the lowest sources' train-split cost under ``strategy``."""
    rows = []
    for bundle in CANDIDATE_BUNDLES[name]:
        evaluation = evaluate_ensemble(bundle_members_fn(bundle), sources(1), "train", [strategy])
        rows.append(Score(bundle, "train", evaluation.scores[strategy]))
        print(f"{bundle.name}: sources' train split, {strategy}: {100 * rows[-1].cost:.2f} %")
    chosen = choose_lowest(rows)
    assert isinstance(chosen, Path)
    return chosen


def main() -> None:
    ranked = choose_method()
    # The sources may choose a method whose fold-1 bundles were not kept (CANDIDATE_BUNDLES):
    # then the next method on the same sources' ranking that has bundles is the one shipped.
    name, strategy = next(k for k in ranked if k[0] in CANDIDATE_BUNDLES)
    if (name, strategy) != ranked[0]:
        print(f"{ranked[0]} has no kept fold-1 bundles; next by the sources: {(name, strategy)}")
    chosen = choose_trial(name, strategy)
    print(f"chosen: {name} {strategy}, {chosen.relative_to(ROOT)}")
    for guard in (None, 1.0):
        evaluation = evaluate_ensemble(
            bundle_members_fn(chosen), targets(1), "test", list(STRATEGIES), discharge_guard=guard
        )
        scores = ", ".join(f"{s} {100 * evaluation.scores[s]:.2f} %" for s in STRATEGIES)
        print(f"fold 1 targets, test split, guard {guard}: {scores}")


if __name__ == "__main__":
    main()
