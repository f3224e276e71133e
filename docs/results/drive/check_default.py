"""Does ``chorus drive`` over HTTP reproduce the default bundle's in-process score bit for bit?

    PYTHONPATH=. .venv/bin/python docs/results/drive/check_default.py DRIVE.json [SHARE]

``DRIVE.json`` is ``chorus drive --json`` of the embedded default over fold 1's 10 targets, test
split, under its default strategy (``--discharge-guard SHARE`` if given). The in-process reference
is ``exporter.evaluation.served_policy``: the same bundle by onnxruntime and
``service.aggregation``, each action rounded as the server writes it into JSON, ``clients.guard``
applied as the controller does; ``exporter.evaluation.evaluate_ensemble`` (no JSON rounding) is
printed beside it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from clients.sim.costs import ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.splits import targets
from clients.sim.vec_env import VecBatteryEnv
from exporter.evaluation import bundle_members_fn, evaluate_ensemble, served_policy

DEFAULT = Path("service/models/default")

rows = json.loads(Path(sys.argv[1]).read_text())
share = float(sys.argv[2]) if len(sys.argv) > 2 else None
strategy, served = served_policy(DEFAULT, share)

buildings = list(targets(1))
assert [r["building"] for r in rows] == buildings, "drive the fold-1 targets in order"
costs = run_policy(VecBatteryEnv(buildings, "test"), served)
http = np.array([r["score"] for r in rows])
exact = evaluate_ensemble(
    bundle_members_fn(DEFAULT), buildings, "test", [strategy], discharge_guard=share
)
print(f"strategy {strategy}, guard share {share}")
same = bool((http == costs.score).all())
print(f"per-building scores over HTTP == in-process (JSON-rounded): {same}")
print(f"ratio of sums: in-process {ratio_of_sums_score(costs)!r}")
print(
    f"exporter.evaluation (unrounded): {exact.scores[strategy]!r}, per-building max |diff| "
    f"{np.abs(http - np.array(exact.building_scores[strategy])).max():.1e}"
)
