"""Retrain one of issue #11's fold-1 40-episode runs into a fresh runs directory, to recover its
bundle for the embedded heterogeneous model (same config and seed; run from a worktree of 68588b6).

    OMP_NUM_THREADS=1 PYTHONPATH=/tmp/wt-s4 python retrain_member.py td3 5   # method, trial
"""

import dataclasses
import sys

from trainer.config import SACConfig
from trainer.zeroshot.runs import RunSpec, config_keys, default_bases, method, run_one

name, trial = sys.argv[1], int(sys.argv[2])
spec = RunSpec(method(name), 1, trial)
configs = default_bases(SACConfig(episodes=40), config_keys([spec]))
bases = {k: dataclasses.asdict(v) for k, v in configs.items()}
print(run_one(spec, bases, "/work/main/runs/s6_het"), flush=True)
