"""Fold-1 protocol trials 2-4 (the 3rd-5th), diverse first; resumable through the runs dir."""

import dataclasses

from trainer.config import SACConfig
from trainer.zeroshot.runs import RunSpec, method, run_one

base = dataclasses.asdict(SACConfig(episodes=40))
runs_dir = "/work/main/runs/protocol40_5trials"
for trial in (2, 3, 4):
    for name in ("diverse_0.4", "single", "non_diverse"):
        path = run_one(RunSpec(method(name), 1, trial), base, runs_dir)
        print(name, trial, path, flush=True)
