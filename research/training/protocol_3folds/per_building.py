"""The best method per target building, fold by fold, against the hindsight bound (issue #14).

    PYTHONPATH=. .venv/bin/python research/training/protocol_3folds/per_building.py [METHOD]

``METHOD`` (default ``randomised``, the method ``make_default.py`` chose) is read from every
committed run's ``history.json`` (``assemble.py`` names where they are): each run's last test,
``charts/test_building_cost/<strategy>``, in the order of ``clients.sim.splits.targets(fold)``.
Beside it, on the same buildings and test split: our hand rule ``rbc_chorus``, each building's own
hindsight-optimal score (``clients.sim.oracle.building_bounds``, its own normalisation, as the
per-building costs are) and the share of the achievable savings (1 − cost)/(1 − bound).
Writes ``per_building.md`` here. Nothing is chosen here.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from clients.sim.baselines import POLICIES
from clients.sim.oracle import hindsight_bounds, savings_share
from clients.sim.splits import targets
from trainer.evaluation import evaluate_policy
from trainer.zeroshot.results import run_result

HERE = Path(__file__).parent
TRAINING = HERE.parent
STRATEGIES = {"sigma_weighted": "σ-weighted", "min_sigma": "min-σ"}
KEY = "charts/test_building_cost/"


def histories(method: str) -> list[dict]:
    """Every committed history of ``method`` (the randomised ones as ``assemble.py`` finds them)."""
    if method == "randomised":
        paths = sorted((TRAINING / "domain_randomization/runs/diverse_0.4").glob("fold*/trial*"))
    else:
        paths = sorted((TRAINING / "protocol_40ep_5trials/runs" / method).glob("fold*/trial*"))
    payloads = [json.loads((p / "history.json").read_text()) for p in paths]
    for payload in payloads:  # each run's last ratio-of-sums test cost, as the report reads it
        payload["final_test_cost"] = {s: run_result(payload).final(s) for s in STRATEGIES}
    return payloads


def final_building_costs(payload: dict, strategy: str) -> np.ndarray:
    """The run's last per-building test cost under ``strategy``, ``[10]``."""
    tested = [r for r in payload["history"] if KEY + strategy in r]
    costs = np.array(tested[-1][KEY + strategy], dtype=np.float64)
    if costs.shape != (len(targets(payload["fold"])),):
        raise ValueError(f"fold {payload['fold']} trial {payload['trial']}: {costs.shape}")
    return costs


def fold_table(method: str, fold: int, runs: list[dict]) -> tuple[list[str], dict[str, float]]:
    """Markdown rows of one fold and each column's mean over its buildings."""
    buildings = targets(fold)
    bounds = hindsight_bounds(buildings, "test")
    bound = bounds.per_building
    rule_set, rule_buildings = evaluate_policy(POLICIES["rbc_chorus"], buildings, "test")
    rule = np.array(rule_buildings)
    costs = {s: np.stack([final_building_costs(r, s) for r in runs]) for s in STRATEGIES}
    head = " | ".join(f"{method} {name}" for name in STRATEGIES.values())
    lines = [
        f"### Fold {fold} targets ({len(runs)} trials of {method})",
        "",
        f"| building | {head} | rbc_chorus | bound | share {STRATEGIES['sigma_weighted']} "
        "| share rbc_chorus |",
        "|---|" + "---|" * (len(STRATEGIES) + 4),
    ]
    for i, building in enumerate(buildings):
        cells = []
        for s in STRATEGIES:
            column = 100 * costs[s][:, i]
            se = column.std(ddof=1) / np.sqrt(len(column)) if len(column) > 1 else float("nan")
            cells.append(f"{column.mean():.2f} ± {se:.2f}")
        share = savings_share(float(costs["sigma_weighted"][:, i].mean()), float(bound[i]))
        lines.append(
            f"| {building} | {' | '.join(cells)} | {100 * rule[i]:.2f} | {100 * bound[i]:.2f} "
            f"| {100 * share:.1f} | {100 * savings_share(float(rule[i]), float(bound[i])):.1f} |"
        )
    # The fold's own score is the ratio of sums over its buildings (the runs' charts/test_cost).
    sets = {s: 100 * np.array([r["final_test_cost"][s] for r in runs]) for s in STRATEGIES}
    cells = [f"{v.mean():.2f} ± {v.std(ddof=1) / np.sqrt(len(v)):.2f}" for v in sets.values()]
    share = savings_share(float(sets["sigma_weighted"].mean()) / 100, bounds.set_score)
    lines.append(
        f"| fold (ratio of sums) | {' | '.join(cells)} | {100 * rule_set:.2f} "
        f"| {100 * bounds.set_score:.2f} | {100 * share:.1f} "
        f"| {100 * savings_share(rule_set, bounds.set_score):.1f} |"
    )
    means = {s: float(v.mean()) for s, v in sets.items()}
    means |= {"rbc_chorus": 100 * rule_set, "bound": 100 * bounds.set_score}
    lines.append("")
    return lines, means


def main() -> None:
    method = sys.argv[1] if len(sys.argv) > 1 else "randomised"
    runs = histories(method)
    lines = [
        f"# `{method}` per target building (test cost %, 1.0 = no battery; `per_building.py`)",
        "",
        "Mean ± s.e. over the fold's trials of each run's last per-building test cost (each "
        "building normalised by its own no-battery cost, so these are not the fold's ratio of "
        "sums); `bound`: the building's own hindsight optimum; `share`: (1 − cost)/(1 − bound).",
        "",
    ]
    for fold in (1, 2, 3):
        rows, means = fold_table(method, fold, [r for r in runs if r["fold"] == fold])
        lines += rows
        print(f"fold {fold} (ratio of sums):", {k: round(v, 2) for k, v in means.items()})
    (HERE / "per_building.md").write_text("\n".join(lines))
    print(HERE / "per_building.md")


if __name__ == "__main__":
    main()
