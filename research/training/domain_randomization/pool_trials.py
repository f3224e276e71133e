"""The 5 randomised fold-1 bundles pooled into one 20-member ensemble (a seed ensemble), scored on
the sources' train split and the targets' test split, with and without the discharge guard (1.0).

    PYTHONPATH=. .venv/bin/python research/training/domain_randomization/pool_trials.py

A look only: one pooled ensemble is one trial, so nothing here is a protocol statistic.
"""

from pathlib import Path

import numpy as np

from clients.sim.splits import sources, targets
from trainer.evaluation import bundle_members_fn, evaluate_ensemble

HERE = Path(__file__).parent
members = [bundle_members_fn(HERE / f"bundle_trial{t}") for t in range(5)]


def pooled(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every bundle's members side by side: actions and σ ``[B, 20, 1]``."""
    outs = [m(obs) for m in members]
    sigma = [o[1] for o in outs]
    assert all(s is not None for s in sigma)
    return np.concatenate([o[0] for o in outs], axis=1), np.concatenate(sigma, axis=1)


for split, buildings in (("train", sources(1)), ("test", targets(1))):
    for guard in (None, 1.0):
        result = evaluate_ensemble(
            pooled, buildings, split, ("sigma_weighted", "min_sigma", "mean"), discharge_guard=guard
        )
        scores = ", ".join(f"{s} {100 * v:.2f}" for s, v in result.scores.items())
        print(f"{split}, guard {guard}: {scores}", flush=True)
