"""Paper 000's protocol at 40 episodes over every fold run so far, from the committed runs (#14).

    PYTHONPATH=. .venv/bin/python research/training/protocol_3folds/assemble.py

Gathers every finished 40-episode run the sessions committed and writes two reports with
``trainer.zeroshot.report.write_results`` (the report of ``chorus evaluate --report-only``):

- ``results.md`` here: Tables 1–2 (marks and p-values), the per-fold table, the shares of the
  achievable savings against each fold's hindsight bound, the baselines, the figures; methods
  ``single``, ``non_diverse``, ``diverse_0.4`` and ``randomised``, every fold and trial there is.
- ``fold1_sweeps/results.md``: fold 1 alone with the λ sweep (Figure 7) and the N sweep.

Where the runs are: fold 1 trials 0–1 of the three paper methods in
``../protocol_40ep_buffer1m/results.json`` (their histories were not kept, the report's per-run
costs were); every later run's ``history.json`` under ``../protocol_40ep_5trials/runs/`` and, for
the randomised runs (trained as ``diverse_0.4`` with ``--load-scale-range 0.5 2
--pv-scale-range 0.5 2`` before ``randomised`` was a method), ``../domain_randomization/runs/``.
Nothing is chosen here; a cell's n says how many trials it has.
"""

from __future__ import annotations

import json
from pathlib import Path

from trainer.zeroshot.report import write_results
from trainer.zeroshot.results import RunResult, run_from_report, run_result
from trainer.zeroshot.runs import RANDOMISED_RANGES

HERE = Path(__file__).parent
TRAINING = HERE.parent
PAPER_METHODS = ("single", "non_diverse", "diverse_0.4", "randomised")
EPISODES = 40


def _randomised(payload: dict) -> dict:
    """A randomised run's payload under the method it is now (its ranges checked)."""
    config = payload["config"]
    ranges = {k: tuple(config[k]) for k, _ in RANDOMISED_RANGES}
    if payload["method"] != "diverse_0.4" or ranges != dict(RANDOMISED_RANGES):
        raise ValueError(f"not a randomised diverse_0.4 run: {payload['method']}, {ranges}")
    return {**payload, "method": "randomised"}


def gather() -> list[RunResult]:
    """Every committed 40-episode run (one per method, fold and trial)."""
    earlier = json.loads((TRAINING / "protocol_40ep_buffer1m" / "results.json").read_text())
    results = [run_from_report(entry) for entry in earlier["runs"]]
    for path in sorted((TRAINING / "protocol_40ep_5trials" / "runs").glob("*/fold*/trial*")):
        results.append(run_result(json.loads((path / "history.json").read_text())))
    for path in sorted((TRAINING / "domain_randomization" / "runs").glob("*/fold*/trial*")):
        payload = json.loads((path / "history.json").read_text())
        results.append(run_result(_randomised(payload)))
    keys = [(r.method, r.fold, r.trial) for r in results]
    if len(set(keys)) != len(keys):
        raise ValueError("a run is committed twice")
    budgets = {int(r.episodes.max()) for r in results}
    if budgets != {EPISODES}:
        raise ValueError(f"expected {EPISODES}-episode runs only, got budgets {sorted(budgets)}")
    return results


def main() -> None:
    results = gather()
    paper = [r for r in results if r.method in PAPER_METHODS]
    print(write_results(paper, HERE, folds=(1, 2, 3), bound=True))
    fold1 = [r for r in results if r.fold == 1 and r.method != "randomised"]
    print(write_results(fold1, HERE / "fold1_sweeps", folds=(1,), bound=True))
    for name in PAPER_METHODS:
        counts = {f: sum(r.method == name and r.fold == f for r in results) for f in (1, 2, 3)}
        print(name, "trials per fold:", counts)


if __name__ == "__main__":
    main()
