"""Fold 1, 40 episodes, the λ sweep of paper 000's Figure 7 (issue #14), trial by trial.

λ ∈ {0.2, 0.6, 0.8} (λ = 0.4 is this directory's diverse_0.4), with the code of 78d69cd and the
SACConfig of the protocol runs; resumable through the runs directory.
"""

import dataclasses

from trainer.config import SACConfig
from trainer.zeroshot.runs import RunSpec, method, run_one

base = dataclasses.asdict(SACConfig(episodes=40))
runs_dir = "/work/main/runs/protocol40_lambda"
for trial in range(5):
    for lam in ("0.2", "0.6", "0.8"):
        path = run_one(RunSpec(method(f"diverse_{lam}"), 1, trial), base, runs_dir)
        print(f"diverse_{lam}", trial, path, flush=True)
