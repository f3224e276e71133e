"""Does ``chorus drive`` over HTTP reproduce the default bundle's in-process score bit for bit?

    PYTHONPATH=. .venv/bin/python docs/results/drive/check_default.py DRIVE.json [SHARE]

``DRIVE.json`` is ``chorus drive --json`` of the embedded default over fold 1's 10 targets, test
split, under its default strategy (``--discharge-guard SHARE`` if given). The in-process reference
runs the same bundle by onnxruntime and ``service.aggregation``, rounds each action as the server
writes it into JSON (``service.payloads.to_json_numbers``) and applies ``clients.guard`` as the
controller does; ``exporter.evaluation`` (no JSON rounding) is printed beside it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from clients.guard import discharge_guard
from clients.sim.costs import ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.splits import targets
from clients.sim.vec_env import VecBatteryEnv
from exporter.evaluation import bundle_members_fn, evaluate_ensemble
from service.aggregation import aggregate
from service.bundle import read_manifest
from service.payloads import to_json_numbers

DEFAULT = Path("service/models/default")

rows = json.loads(Path(sys.argv[1]).read_text())
share = float(sys.argv[2]) if len(sys.argv) > 2 else np.inf
strategy = read_manifest(DEFAULT).default_strategy
members = bundle_members_fn(DEFAULT)


def served(obs: np.ndarray) -> np.ndarray:
    actions, sigma = members(obs)
    action = np.asarray(to_json_numbers(aggregate(strategy, actions, sigma).action))
    return discharge_guard(action[:, 0], obs, share)


buildings = list(targets(1))
assert [r["building"] for r in rows] == buildings, "drive the fold-1 targets in order"
costs = run_policy(VecBatteryEnv(buildings, "test"), served)
http = np.array([r["score"] for r in rows])
exact = evaluate_ensemble(
    members, buildings, "test", [strategy], discharge_guard=None if np.isinf(share) else share
)
print(f"strategy {strategy}, guard share {share}")
same = bool((http == costs.score).all())
print(f"per-building scores over HTTP == in-process (JSON-rounded): {same}")
print(f"ratio of sums: in-process {ratio_of_sums_score(costs)!r}")
print(
    f"exporter.evaluation (unrounded): {exact.scores[strategy]!r}, per-building max |diff| "
    f"{np.abs(http - np.array(exact.building_scores[strategy])).max():.1e}"
)
