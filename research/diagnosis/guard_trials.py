"""The discharge guard (share 1.0, chosen on fold 1's source train split for the default) applied
without re-choosing to other fold-1 bundles and to min-σ: does its gain hold? (issue #14.3)

    PYTHONPATH=. .venv/bin/python research/diagnosis/guard_trials.py [--fold K] [BUNDLE ...]

Prints each bundle's source-train and target-test cost, σ-weighted and min-σ, without and with the
guard. Nothing is chosen here: the share is the one fixed before (tools/diagnose_buildings.py).
"""

import sys
from pathlib import Path

import numpy as np

from clients.sim.splits import sources, targets
from tools.diagnose_buildings import guarded_scores

SHARES = np.array([np.inf, 1.0])
args = sys.argv[1:]
fold = 1
if "--fold" in args:  # the bundles' fold: its sources' train split and its targets' test split
    at = args.index("--fold")
    fold = int(args[at + 1])
    del args[at : at + 2]
bundles = [Path(p) for p in args] or [Path("service/models/default")]
print("| bundle | strategy | source train, no guard / guard | target test, no guard / guard |")
print("|---|---|---|---|")
for bundle in bundles:
    for strategy in ("sigma_weighted", "min_sigma"):
        train, _ = guarded_scores(bundle, sources(fold), "train", SHARES, strategy)
        test, _ = guarded_scores(bundle, targets(fold), "test", SHARES, strategy)
        print(
            f"| {bundle} | {strategy} | {100 * train[0]:.2f} / {100 * train[1]:.2f} "
            f"| {100 * test[0]:.2f} / {100 * test[1]:.2f} |",
            flush=True,
        )
