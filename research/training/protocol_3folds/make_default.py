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
   σ-weighted and min-σ, the lowest mean of the fold means of the final test cost (each fold
   weighed once), with its trial count per fold and the one-sided Mann–Whitney p over every run
   that it is lower than each rival.
2. **Which trial ships**: the default has always been a fold-1 model (trained on buildings 1–5),
   so the candidates are that method's fold-1 bundles; the one with the lowest cost on the
   *sources'* train split under the chosen strategy ships. No target score chooses it.

It then prints the chosen bundle's fold-1 test cost, without and behind the controller's
discharge guard (share 1.0, fixed before).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clients.sim.splits import sources, targets
from trainer.evaluation import bundle_members_fn, evaluate_ensemble
from trainer.significance import p_values
from trainer.zeroshot.runs import method

# assemble.py sits beside this script, whose directory Python puts first on sys.path.
from assemble import gather  # isort: skip

HERE = Path(__file__).parent
ROOT = HERE.parents[3]
STRATEGIES = ("sigma_weighted", "min_sigma")
CANDIDATE_BUNDLES = {
    "randomised": sorted((HERE.parent / "domain_randomization").glob("bundle_trial*")),
}
"""Each method's committed fold-1 bundles (the unrandomised 40-episode diverse bundles of fold 1
were not kept but for two trials of issue #11's table, so that method could not ship one)."""


def choose_method() -> tuple[str, str]:
    """The (method, strategy) with the lowest mean of its fold means, printed with its rivals.

    The mean of the fold means weighs every fold once: until every fold has its five trials, the
    mean over all runs would weigh fold 1 (5 trials) above a fold with one. The p-values pool
    every run, as the paper's tests do (its folds all have five).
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
    pooled: dict[tuple[str, str], np.ndarray] = {}
    by_fold: dict[tuple[str, str], list[float]] = {}
    for name in sorted({r.method for r in results}):
        runs = [r for r in results if r.method == name]
        for strategy in STRATEGIES:
            pooled[name, strategy] = np.array([r.final(strategy) for r in runs])
            by_fold[name, strategy] = [
                float(np.mean([r.final(strategy) for r in runs if r.fold == f])) for f in folds
            ]
    ranked = sorted(by_fold, key=lambda k: float(np.mean(by_fold[k])))
    columns = " | ".join(f"fold {f}" for f in folds)
    print(f"| method | strategy | runs per fold | {columns} | mean of folds | mean of runs |")
    print("|---|---|---|" + "---|" * len(folds) + "---|---|")
    for key in ranked:
        counts = "/".join(
            str(sum(r.method == key[0] and r.fold == f for r in results)) for f in folds
        )
        cells = " | ".join(f"{100 * c:.2f}" for c in by_fold[key])
        print(
            f"| {key[0]} | {key[1]} | {counts} | {cells} | {100 * np.mean(by_fold[key]):.2f} | "
            f"{100 * pooled[key].mean():.2f} |"
        )
    best = ranked[0]
    for other in ranked[1:]:
        p = float(p_values(pooled[best], pooled[other])[0, 0])
        print(f"one-sided Mann-Whitney U over every run, {best} < {other}: p = {p:.4f}")
    return best


def choose_trial(name: str, strategy: str) -> Path:
    """``name``'s fold-1 bundle with the lowest sources' train-split cost under ``strategy``."""
    train = {}
    for bundle in CANDIDATE_BUNDLES[name]:
        evaluation = evaluate_ensemble(bundle_members_fn(bundle), sources(1), "train", [strategy])
        train[bundle] = evaluation.scores[strategy]
        print(f"{bundle.name}: sources' train split, {strategy}: {100 * train[bundle]:.2f} %")
    return min(train, key=lambda b: train[b])


def main() -> None:
    name, strategy = choose_method()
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
