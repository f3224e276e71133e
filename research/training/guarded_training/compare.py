"""Fold 1, 40 episodes, randomised diverse_0.4: trained behind the discharge guard, or trained
without it and served behind it (share 1.0 both ways), trial by trial.

    PYTHONPATH=. .venv/bin/python research/training/guarded_training/compare.py

Guard-trained: the final test and source-train costs logged in ``runs/…/history.json`` here (the
trainer scores behind its guard). Served behind it only: the randomised bundles of
``../domain_randomization/bundle_trial<k>/``, rescored here behind the guard on the same buildings
and splits (``tools.diagnose_buildings.guarded_scores``, the controller's guard function). Prints
each trial, the means and paper 000's one-sided Mann-Whitney U p-values (``trainer.significance``)
that training behind the guard is lower, and that it is higher, over the trials both sides have.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from clients.sim.splits import sources, targets
from tools.diagnose_buildings import guarded_scores
from trainer.evaluation import SOURCE_COST_PREFIX, TEST_COST_PREFIX
from trainer.significance import p_values

HERE = Path(__file__).parent
STRATEGIES = ("sigma_weighted", "min_sigma", "mean")
SHARE = np.array([1.0])


def guard_trained() -> dict[int, dict[str, float]]:
    """trial -> {"<split>/<strategy>": final cost} of the guard-trained runs."""
    out: dict[int, dict[str, float]] = {}
    for path in sorted(HERE.glob("runs/diverse_0.4/fold1/trial*/history.json")):
        payload = json.loads(path.read_text())
        assert payload["config"]["discharge_guard"] == 1.0
        last = [r for r in payload["history"] if TEST_COST_PREFIX + "sigma_weighted" in r][-1]
        out[int(payload["trial"])] = {
            f"{split}/{s}": last[prefix + s]
            for s in STRATEGIES
            for split, prefix in (("test", TEST_COST_PREFIX), ("train", SOURCE_COST_PREFIX))
        }
    return out


def served_behind_guard(trial: int) -> dict[str, float]:
    """The same keys for the randomised bundle of ``trial``, trained unguarded."""
    bundle = HERE.parent / "domain_randomization" / f"bundle_trial{trial}"
    out = {}
    for s in STRATEGIES:
        for split, buildings in (("test", targets(1)), ("train", sources(1))):
            out[f"{split}/{s}"] = float(guarded_scores(bundle, buildings, split, SHARE, s)[0][0])
    return out


def main() -> None:
    ours = guard_trained()
    theirs = {t: served_behind_guard(t) for t in ours}
    print(
        "| split / strategy | trained behind the guard | served behind it only "
        "| p (lower) | p (higher) |"
    )
    print("|---|---|---|---|---|")
    for key in (f"{split}/{s}" for split in ("test", "train") for s in STRATEGIES):
        a = np.array([ours[t][key] for t in sorted(ours)]) * 100
        b = np.array([theirs[t][key] for t in sorted(ours)]) * 100
        lower, higher = p_values(a, b)[0, 0], p_values(b, a)[0, 0]
        cells = [
            f"{v.mean():.2f} (n={len(v)}: " + ", ".join(f"{x:.2f}" for x in v) + ")" for v in (a, b)
        ]
        print(f"| {key} | {cells[0]} | {cells[1]} | {lower:.4f} | {higher:.4f} |", flush=True)


if __name__ == "__main__":
    main()
