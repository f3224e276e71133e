"""The protocol's kept bundles behind the controller's discharge guard, per fold (issue #14.3).

    PYTHONPATH=. .venv/bin/python research/training/protocol_3folds/guard.py

Every committed bundle of a 40-episode ``diverse_0.4`` or ``randomised`` run of the protocol's
trials (not every run kept its bundle: those trained before bundles were committed did not) is
scored on its fold's targets, test split, under σ-weighted and min-σ, without and with the guard
at share 1.0 (``clients.guard``, the share fixed on fold 1's sources' train split before any of
these runs; not re-chosen). Prints one row per bundle, then each (method, fold)'s mean with n
(``guard.txt``), and writes ``guard_per_building.md``: the same evaluations per target building,
each (method, fold)'s mean over its bundles.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from clients.sim.splits import targets
from trainer.evaluation import bundle_members_fn, evaluate_ensemble

TRAINING = Path(__file__).parent.parent
STRATEGIES = ("sigma_weighted", "min_sigma")
GUARDS = (None, 1.0)


def bundles() -> list[tuple[str, int, int, Path]]:
    """(method, fold, trial, bundle) of every kept bundle of the protocol's trials 0–4."""
    found = [
        (
            "diverse_0.4",
            1,
            4,
            TRAINING.parent / "heterogeneous/fold1_40ep/bundles/diverse_0.4_trial4",
        )
    ]
    for path in sorted((TRAINING / "protocol_40ep_5trials/runs/diverse_0.4").glob("fold*/trial*")):
        if (path / "bundle").is_dir():
            found.append(
                ("diverse_0.4", int(path.parent.name[4:]), int(path.name[5:]), path / "bundle")
            )
    for path in sorted((TRAINING / "domain_randomization").glob("bundle_trial*")):
        found.append(("randomised", 1, int(re.sub(r"\D", "", path.name)), path))
    for path in sorted((TRAINING / "domain_randomization/runs/diverse_0.4").glob("fold*/trial*")):
        if (path / "bundle").is_dir() and path.parent.name != "fold1":  # fold 1's are above
            found.append(
                ("randomised", int(path.parent.name[4:]), int(path.name[5:]), path / "bundle")
            )
    return found


COLUMNS = ("σ-weighted", "σ-weighted + guard", "min-σ", "min-σ + guard")


def per_building_markdown(buildings: dict[tuple[str, int], list[np.ndarray]]) -> str:
    """One table per (method, fold): each target building's mean cost over the bundles, %."""
    lines = [
        "# Per target building, behind the discharge guard (`guard.py`; test cost %)",
        "",
        "Each (method, fold)'s mean over its kept bundles of each building's own normalised cost "
        "(not the fold's ratio of sums); the guard's share is 1.0.",
        "",
    ]
    for (name, fold), values in sorted(buildings.items()):
        mean = np.mean(values, axis=0)  # [4 columns, buildings]
        lines += [
            f"## {name}, fold {fold} ({len(values)} bundles)",
            "",
            "| building | " + " | ".join(COLUMNS) + " |",
            "|---|" + "---|" * len(COLUMNS),
        ]
        for i, building in enumerate(targets(fold)):
            lines.append(f"| {building} | " + " | ".join(f"{c:.2f}" for c in mean[:, i]) + " |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    rows: dict[tuple[str, int], list[np.ndarray]] = {}
    buildings: dict[tuple[str, int], list[np.ndarray]] = {}
    print("| method | fold | trial | " + " | ".join(COLUMNS) + " |")
    print("|---|---|---|---|---|---|---|")
    for name, fold, trial, bundle in bundles():
        costs, per_building = [], []
        for guard in GUARDS:
            evaluation = evaluate_ensemble(
                bundle_members_fn(bundle), targets(fold), "test", STRATEGIES, discharge_guard=guard
            )
            costs.append([100 * evaluation.scores[s] for s in STRATEGIES])
            per_building.append([100 * np.array(evaluation.building_scores[s]) for s in STRATEGIES])
        cells = np.array(costs).T.reshape(-1)  # σw, σw+guard, min-σ, min-σ+guard
        rows.setdefault((name, fold), []).append(cells)
        # [guard, strategy, building] → [strategy × guard, building], the columns' order
        buildings.setdefault((name, fold), []).append(
            np.array(per_building).transpose(1, 0, 2).reshape(len(COLUMNS), -1)
        )
        print(
            f"| {name} | {fold} | {trial} | " + " | ".join(f"{c:.2f}" for c in cells) + " |",
            flush=True,
        )
    print("\n| method | fold | bundles | " + " | ".join(COLUMNS) + " |")
    print("|---|---|---|---|---|---|---|")
    for (name, fold), values in sorted(rows.items()):
        mean = np.mean(values, axis=0)
        print(f"| {name} | {fold} | {len(values)} | " + " | ".join(f"{c:.2f}" for c in mean) + " |")
    (Path(__file__).parent / "guard_per_building.md").write_text(per_building_markdown(buildings))


if __name__ == "__main__":
    main()
