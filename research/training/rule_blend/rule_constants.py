"""Would our hand rule's three constants come out the same if chosen on a fold's sources only?

    PYTHONPATH=. .venv/bin/python research/training/rule_blend/rule_constants.py

``clients.sim.baselines.rbc_chorus`` spends stored energy from ``peak_start_hour`` to
``morning_hour`` and discharges ``discharge_share`` of the observed deficit; its defaults (15, 7,
0.9) were chosen on the train split (Aug–Dec) without a record of which buildings. Here each
fold's sources' train split alone (5 buildings, Aug–Dec; no target building, no test month)
chooses them from a grid, and the chosen rule's and the default rule's test cost on the fold's
targets are printed (the test cost chooses nothing).
"""

from __future__ import annotations

import functools
import itertools

from clients.sim.baselines import DISCHARGE_SHARE, MORNING_HOUR, PEAK_START_HOUR, rbc_chorus
from clients.sim.splits import sources, targets
from trainer.evaluation import evaluate_policy

PEAK_START_HOURS = (13, 14, 15, 16, 17)
MORNING_HOURS = (5, 6, 7, 8, 9)
DISCHARGE_SHARES = (0.7, 0.8, 0.9, 1.0)
DEFAULT = (PEAK_START_HOUR, MORNING_HOUR, DISCHARGE_SHARE)


def cost(constants: tuple[int, int, float], buildings: tuple[int, ...], split: str) -> float:
    """The rule's ratio-of-sums cost with these constants."""
    peak, morning, share = constants
    rule = functools.partial(
        rbc_chorus, peak_start_hour=peak, morning_hour=morning, discharge_share=share
    )
    return evaluate_policy(rule, buildings, split)[0]


def main() -> None:
    grid = list(itertools.product(PEAK_START_HOURS, MORNING_HOURS, DISCHARGE_SHARES))
    print(
        "| fold | chosen on sources' train (peak, morning, share) | its train cost | "
        "default's train cost | chosen's test cost | default's test cost |"
    )
    print("|---|---|---|---|---|---|")
    for fold in (1, 2, 3):
        train = {c: cost(c, sources(fold), "train") for c in grid}
        chosen = min(train, key=train.__getitem__)
        print(
            f"| {fold} | {chosen} | {100 * train[chosen]:.2f} | {100 * train[DEFAULT]:.2f} | "
            f"{100 * cost(chosen, targets(fold), 'test'):.2f} | "
            f"{100 * cost(DEFAULT, targets(fold), 'test'):.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
