"""The protocol's kept bundles behind the controller's discharge guard, per fold (issue #14.3).

    PYTHONPATH=. .venv/bin/python docs/results/training/protocol_3folds/guard.py

Every committed bundle of a 40-episode ``diverse_0.4`` or ``randomised`` run of the protocol's
trials (not every run kept its bundle: those trained before bundles were committed did not) is
scored on its fold's targets, test split, under σ-weighted and min-σ, without and with the guard
at share 1.0 (``clients.guard``, the share fixed on fold 1's sources' train split before any of
these runs; not re-chosen). Prints one row per bundle, then each (method, fold)'s mean with n.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from clients.sim.splits import targets
from exporter.evaluation import bundle_members_fn, evaluate_ensemble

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


def main() -> None:
    rows: dict[tuple[str, int], list[np.ndarray]] = {}
    print("| method | fold | trial | σ-weighted | σ-weighted + guard | min-σ | min-σ + guard |")
    print("|---|---|---|---|---|---|---|")
    for name, fold, trial, bundle in bundles():
        costs = []
        for guard in GUARDS:
            scores = evaluate_ensemble(
                bundle_members_fn(bundle), targets(fold), "test", STRATEGIES, discharge_guard=guard
            ).scores
            costs.append([100 * scores[s] for s in STRATEGIES])
        cells = np.array(costs).T.reshape(-1)  # σw, σw+guard, min-σ, min-σ+guard
        rows.setdefault((name, fold), []).append(cells)
        print(
            f"| {name} | {fold} | {trial} | " + " | ".join(f"{c:.2f}" for c in cells) + " |",
            flush=True,
        )
    print("\n| method | fold | bundles | σ-weighted | σ-weighted + guard | min-σ | min-σ + guard |")
    print("|---|---|---|---|---|---|---|")
    for (name, fold), values in sorted(rows.items()):
        mean = np.mean(values, axis=0)
        print(f"| {name} | {fold} | {len(values)} | " + " | ".join(f"{c:.2f}" for c in mean) + " |")


if __name__ == "__main__":
    main()
