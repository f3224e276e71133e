"""How well the fitted members predict their target on the source they never saw (LOSO).

    PYTHONPATH=. .venv/bin/python research/members/diagnose.py

Per design and left-out source: R² of the members' mean action against the design's target over
that source's planner-in-the-loop episodes (every training world), the same for the planner's own
action against the tracking target, and the rank correlation of the members' σ (min over
members) with their absolute error. Reads research/members/collect.py's episodes and study.py's
fitted members; nothing of the targets' homes or the test months.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import spearmanr

from clients.sim.splits import sources
from research.members.study import DESIGNS, _actor, _load_data
from trainer.blend_members import blend_aware_targets
from trainer.networks import ensemble_members_fn


def _r2(prediction: np.ndarray, target: np.ndarray) -> float:
    return float(1.0 - np.mean((target - prediction) ** 2) / np.var(target))


def main() -> None:
    data = _load_data(partial=False)
    rng = np.random.default_rng(0)
    print("| design | left-out source | R² members | R² planner vs tracking | ρ(σ, |error|) |")
    print("|---|---|---|---|---|")
    for design, beta0 in DESIGNS.items():
        y = data["y"] if beta0 is None else blend_aware_targets(data["y"], data["p"], beta0)
        for source in sources(1):
            rows = np.flatnonzero(data["b"] == source)
            rows = rng.choice(rows, size=min(20000, len(rows)), replace=False)
            actions, sigma = ensemble_members_fn(_actor(design, source))(data["obs"][rows])
            mean = actions[:, :, 0].mean(axis=1)
            error = np.abs(mean - y[rows])
            rho = spearmanr(sigma[:, :, 0].min(axis=1), error).statistic
            planner = _r2(data["p"][rows], data["y"][rows])
            print(f"| {design} | {source} | {_r2(mean, y[rows]):.3f} | {planner:.3f} | {rho:.3f} |")


if __name__ == "__main__":
    main()
