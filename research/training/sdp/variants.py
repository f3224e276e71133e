"""How the stochastic DP's chain was checked: in-sample, cross-validated on the sources, test.

    PYTHONPATH=. .venv/bin/python research/training/sdp/variants.py > variants.md  # 6 min

For each variant of the chain (``clients.sim.sdp.fit_on``'s ``deficit_edges_kwh``,
``quantiles`` and ``size_scales``) and fold, three costs in %, ratio of sums:

* **in-sample**: fitted on the fold's 5 sources' train split, scored on the same rows. A richer
  chain always fits its own data better, so this cannot choose a chain's size;
* **cross-validated**: fitted on 4 sources' train split, scored on the 5th source's train split,
  each source held out once, the five held-out costs joined as one ratio of sums. This uses the
  sources' train split only, so it may choose;
* **test**: fitted on the 5 sources, scored on the fold's 10 targets over the test split
  (chooses nothing; printed so the choice can be read beside what it would have cost).
"""

from __future__ import annotations

import numpy as np

from clients.sim.costs import Costs, ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.sdp import DEFICIT_EDGES_KWH, QUANTILES, SIZE_SCALES, fit_on
from clients.sim.splits import sources, targets
from clients.sim.vec_env import VecBatteryEnv

FINE_EDGES_KWH = np.array(
    [
        -3,
        -2.5,
        -2,
        -1.5,
        -1.25,
        -1,
        -0.75,
        -0.5,
        -0.25,
        -0.1,
        0,
        0.1,
        0.2,
        0.3,
        0.4,
        0.5,
        0.6,
        0.75,
        1,
        1.25,
        1.5,
        2,
        2.5,
        3,
        4,
    ],
    dtype=np.float64,
)
COARSE_EDGES_KWH = np.array([-2, -1, -0.5, 0, 0.5, 1, 2], dtype=np.float64)
VARIANTS: dict[str, tuple[np.ndarray, int, tuple[float, ...]]] = {
    "as committed (15 bins, 24 quantiles, size copies × {0.75, 1, 4/3})": (
        DEFICIT_EDGES_KWH,
        QUANTILES,
        SIZE_SCALES,
    ),
    "no size copies (the chain until session 11)": (DEFICIT_EDGES_KWH, QUANTILES, (1.0,)),
    "size copies × {0.5, 1, 2}": (DEFICIT_EDGES_KWH, QUANTILES, (0.5, 1.0, 2.0)),
    "size copies × {0.5, 0.75, 1, 4/3, 2}": (
        DEFICIT_EDGES_KWH,
        QUANTILES,
        (0.5, 0.75, 1.0, 4.0 / 3.0, 2.0),
    ),
    "12 quantiles": (DEFICIT_EDGES_KWH, 12, SIZE_SCALES),
    "48 quantiles": (DEFICIT_EDGES_KWH, 48, SIZE_SCALES),
    "26 finer bins": (FINE_EDGES_KWH, QUANTILES, SIZE_SCALES),
    "8 coarser bins": (COARSE_EDGES_KWH, QUANTILES, SIZE_SCALES),
}


def costs(fit_buildings: list[int], buildings: list[int], split: str, variant: str) -> Costs:
    edges, quantiles, scales = VARIANTS[variant]
    policy = fit_on(
        fit_buildings, "train", deficit_edges_kwh=edges, quantiles=quantiles, size_scales=scales
    )
    return run_policy(VecBatteryEnv(buildings, split), policy)


def main() -> None:
    print("# The stochastic DP's chain, checked three ways (`variants.py`)\n")
    print("| variant | in-sample (folds 1 / 2 / 3, mean) | cross-validated | test |")
    print("|---|---|---|---|")
    for variant in VARIANTS:
        cells = []
        for kind in ("in-sample", "cross-validated", "test"):
            scores = []
            for fold in (1, 2, 3):
                own = list(sources(fold))
                if kind == "in-sample":
                    scores.append(ratio_of_sums_score(costs(own, own, "train", variant)))
                elif kind == "test":
                    scores.append(
                        ratio_of_sums_score(costs(own, list(targets(fold)), "test", variant))
                    )
                else:
                    held = [costs([b for b in own if b != h], [h], "train", variant) for h in own]
                    scores.append(ratio_of_sums_score(Costs.concatenate(held)))
            parts = " / ".join(f"{100 * s:.2f}" for s in scores)
            cells.append(f"{parts}, **{100 * np.mean(scores):.2f}**")
        print(f"| {variant} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
