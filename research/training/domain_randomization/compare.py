"""Fold 1, 40 episodes: the randomised diverse ensemble's trials against the 5 unrandomised ones.

    PYTHONPATH=. .venv/bin/python research/training/domain_randomization/compare.py

Reads the randomised runs' histories under ``runs/`` here and the unrandomised final costs through
``../protocol_40ep_5trials/combine.py``; prints each trial's final test cost and paper 000's
one-sided Mann-Whitney U p-value (``trainer.significance``) that the randomised one is lower.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import numpy as np

from trainer.significance import p_values

HERE = Path(__file__).parent
STRATEGIES = ("sigma_weighted", "min_sigma", "mean")


def _combine() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "combine", HERE.parent / "protocol_40ep_5trials" / "combine.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def randomised() -> dict[str, dict[int, float]]:
    """strategy -> {trial: final test cost} of the randomised runs."""
    costs: dict[str, dict[int, float]] = {}
    for path in sorted(HERE.glob("runs/diverse_0.4/fold1/trial*/history.json")):
        payload = json.loads(path.read_text())
        last = [r for r in payload["history"] if "charts/test_cost/sigma_weighted" in r][-1]
        for s in STRATEGIES:
            costs.setdefault(s, {})[int(payload["config"]["seed"])] = last[f"charts/test_cost/{s}"]
    return costs


def main() -> None:
    plain = _combine().final_costs()
    ours = randomised()
    print("| strategy | randomised, per trial | unrandomised, per trial | p (randomised lower) |")
    print("|---|---|---|---|")
    for s in STRATEGIES:
        a = np.array([ours[s][t] for t in sorted(ours[s])]) * 100
        b = np.array([plain["diverse_0.4", s][t] for t in sorted(plain["diverse_0.4", s])]) * 100
        p = p_values(a, b)[0, 0]
        cells = [
            f"{v.mean():.2f} ± {v.std(ddof=1) / np.sqrt(len(v)):.2f} (n={len(v)}: "
            + ", ".join(f"{x:.2f}" for x in v)
            + ")"
            for v in (a, b)
        ]
        print(f"| {s} | {cells[0]} | {cells[1]} | {p:.4f} |")


if __name__ == "__main__":
    main()
