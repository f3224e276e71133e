"""Does ``chorus drive`` over HTTP reproduce the default bundle's in-process score bit for bit?

    PYTHONPATH=. .venv/bin/python research/drive/check_default.py DRIVE.json \
        [--guard SHARE] [--blend ALPHA] [--blend-rule NAME] [--strategy NAME] [--bundle DIR]

``DRIVE.json`` is ``chorus drive --json`` of the embedded default (or of the bundle at
``--bundle DIR``, driven with ``--model`` its name) over fold 1's 10 targets, test split, under
its default strategy (or ``--strategy NAME``), with ``--discharge-guard SHARE`` and
``--rule-blend ALPHA`` (and ``--blend-rule NAME``) if given. The in-process reference is
``trainer.evaluation.served_policy``: the same bundle by onnxruntime and
``bundles.aggregation``, each action rounded as the server writes it into JSON, blended with the
rule (``--blend-rule``: ``rbc_chorus`` by default, or ``sdp``) and guarded as the controller
does; ``trainer.evaluation.evaluate_ensemble`` (no JSON rounding) is printed beside it when
there is no blend, neither the controller's nor a planner's (``served_policy`` applies a bundle's
``planner.onnx``; ``evaluate_ensemble`` scores the members alone).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from bundles.manifest import read_manifest
from clients.sim.costs import ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.splits import targets
from clients.sim.vec_env import VecBatteryEnv
from trainer.evaluation import bundle_members_fn, evaluate_ensemble, served_policy

DEFAULT = Path("service/models/default")

parser = argparse.ArgumentParser()
parser.add_argument("drive_json", type=Path)
parser.add_argument("--guard", type=float, default=None)
parser.add_argument("--blend", type=float, default=None)
parser.add_argument("--blend-rule", default="rbc_chorus")
parser.add_argument("--strategy", default=None)
parser.add_argument("--bundle", type=Path, default=DEFAULT)
args = parser.parse_args()
rows = json.loads(args.drive_json.read_text())
share = args.guard
strategy, served = served_policy(
    args.bundle, share, args.blend, args.strategy, blend_rule=args.blend_rule
)

buildings = list(targets(1))
assert [r["building"] for r in rows] == buildings, "drive the fold-1 targets in order"
costs = run_policy(VecBatteryEnv(buildings, "test"), served)
http = np.array([r["score"] for r in rows])
rule = "" if args.blend is None else f" ({args.blend_rule})"
print(f"strategy {strategy}, guard share {share}, rule blend {args.blend}{rule}")
same = bool((http == costs.score).all())
print(f"per-building scores over HTTP == in-process (JSON-rounded): {same}")
print(f"ratio of sums: in-process {ratio_of_sums_score(costs)!r}")
if args.blend is None and read_manifest(args.bundle).planner is None:
    exact = evaluate_ensemble(
        bundle_members_fn(args.bundle), buildings, "test", [strategy], discharge_guard=share
    )
    print(
        f"trainer.evaluation (unrounded): {exact.scores[strategy]!r}, per-building max |diff| "
        f"{np.abs(http - np.array(exact.building_scores[strategy])).max():.1e}"
    )
