"""Fold-1 test cost of a gated heterogeneous bundle: its fixed strategies and its gating.

    OMP_NUM_THREADS=1 .venv/bin/python research/gating/evaluate_heterogeneous.py BUNDLE_DIR

Prints the JSON of ``heterogeneous_results.json``: scores (ratio of sums over fold 1's ten targets,
test split) and per-building scores, per strategy.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from clients.sim.splits import targets
from trainer.evaluation import bundle_gating, bundle_members_fn, evaluate_ensemble

# The heterogeneous bundle has deterministic members, so no σ strategy applies.
FIXED_STRATEGIES = ("mean", "data_center", "density", "majority_direction")


def main() -> None:
    bundle = Path(sys.argv[1])
    result = evaluate_ensemble(
        bundle_members_fn(bundle),
        targets(1),
        "test",
        strategies=(*FIXED_STRATEGIES, "gating"),
        gating=bundle_gating(bundle),
    )
    buildings = {s: [float(v) for v in scores] for s, scores in result.building_scores.items()}
    print(json.dumps({"scores": result.scores, "building_scores": buildings}, default=float))


if __name__ == "__main__":
    main()
