"""Issue #11's fold-1 table at 40 episodes: one trial's diverse SAC, TD3, PPO, heterogeneous, DDPG
and specialised runs (resumable: reruns skip finished runs and resume checkpoints).

    python trials.py 4 5   # the trials (seeds) to run, one after the other
"""

import dataclasses
import sys

from exporter.config import SACConfig
from exporter.protocol.runs import RunSpec, config_keys, default_bases, method, run_one

RUNS_DIR = "/work/main/runs/s4_fold1"
NAMES = ("diverse_0.4", "td3", "ppo", "heterogeneous", "ddpg", "specialised")

for trial in map(int, sys.argv[1:]):
    specs = [RunSpec(method(n), 1, trial) for n in NAMES]
    configs = default_bases(SACConfig(episodes=40), config_keys(specs))
    bases = {k: dataclasses.asdict(v) for k, v in configs.items()}
    for spec in specs:
        path = run_one(spec, bases, RUNS_DIR)
        print(spec.method.name, trial, path, flush=True)
