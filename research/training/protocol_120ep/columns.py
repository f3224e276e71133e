"""Paper 000's 8+N / 40 / 80 / 120 columns from the 120-episode runs (issue #14.2).

    PYTHONPATH=. .venv/bin/python research/training/protocol_120ep/columns.py > columns.md

Every committed 120-episode run under ``runs/<method>/fold<F>/trial<T>/history.json`` (trained by
``../protocol_40ep_5trials/rest_driver.py``: ``SACConfig(episodes=120)``, the paper's budget),
with its test cost (fold's 10 targets, Jan–Jul, ratio of sums) at each of the paper's columns
(``trainer.zeroshot.report.columns_for``: 8+N is the first learning pass) under σ-weighted,
min-σ and the mean, and its share of the fold's achievable savings at 120 episodes. Fold 1's run
is the previous default's (2026-12-13.3, the same config and seed 0); its history was not kept,
only the final costs in its manifest (``../histories/bundle_2026-12-13.3/manifest.json``), and
``../README.md`` has its σ-weighted costs at 24 / 40 / 80 / 120 episodes. Session 11 trained
fold 1 trial 0 again (``runs/diverse_0.4/fold1/trial0``, the training code of 31e435e) for its
full row, and trial 1 of the folds it reached.
"""

from __future__ import annotations

import json
from pathlib import Path

from clients.sim.oracle import savings_share, set_schedules
from clients.sim.splits import targets
from trainer.zeroshot.report import column_values, columns_for
from trainer.zeroshot.results import run_result

HERE = Path(__file__).parent
STRATEGIES = ("sigma_weighted", "min_sigma", "mean")
FOLD1 = HERE.parent / "histories" / "bundle_2026-12-13.3" / "manifest.json"


def main() -> None:
    print("# 120-episode runs (`columns.py`)\n")
    print("Test cost %, the fold's 10 targets over Jan–Jul (ratio of sums), one trial a cell.\n")
    print("| method | fold | trial | strategy | 8+N | 40 | 80 | 120 | share at 120 |")
    print("|---|---|---|---|---|---|---|---|---|")
    bounds = {fold: set_schedules(targets(fold), "test").score for fold in (1, 2, 3)}
    training = json.loads(FOLD1.read_text())["training"]
    for strategy in STRATEGIES:
        cost = 100 * training[f"charts/test_cost/{strategy}"]
        share = 100 * savings_share(cost / 100, bounds[1])
        print(
            f"| diverse_0.4 | 1 | 0, the 2026-12-13.3 bundle | {strategy} | | | | {cost:.2f} | "
            f"{share:.1f} |"
        )
    for path in sorted(HERE.glob("runs/*/fold*/trial*/history.json")):
        run = run_result(json.loads(path.read_text()))
        columns = columns_for([run])
        for strategy in STRATEGIES:
            costs = {name: column_values([run], episode, strategy)[0] for name, episode in columns}
            cells = [f"{costs[c]:.2f}" if c in costs else "" for c in ("8+N", "40", "80", "120")]
            share = (
                f"{100 * savings_share(costs['120'] / 100, bounds[run.fold]):.1f}"
                if "120" in costs
                else ""
            )
            print(
                f"| {run.method} | {run.fold} | {run.trial} | {strategy} | "
                + " | ".join(cells)
                + f" | {share} |"
            )


if __name__ == "__main__":
    main()
