"""Issue #11's fold-1 table at 40 episodes: one trial's diverse SAC, TD3, PPO, heterogeneous, DDPG
and specialised runs (resumable: reruns skip finished runs and resume checkpoints).

    python trials.py 4 5   # the trials (seeds) to run, one after the other
    python trials.py 5 --methods td3,ddpg   # only these methods, in this order

Two processes may share a trial: a run the other is training is skipped (its lock), and a composed
run whose members are in training is left to the process that trains them. The specialised run's
members are shared between processes by ``specialised_members.py`` (one lock per building).
"""

import dataclasses
import sys

from trainer.config import SACConfig
from trainer.zeroshot.runs import RunSpec, config_keys, default_bases, method, run_one

RUNS_DIR = "/work/main/runs/s4_fold1"
NAMES = ("diverse_0.4", "td3", "ppo", "heterogeneous", "ddpg", "specialised")

args = sys.argv[1:]
order = list(NAMES)
if "--methods" in args:
    at = args.index("--methods")
    order = args[at + 1].split(",")
    del args[at : at + 2]

for trial in map(int, args):
    specs = [RunSpec(method(n), 1, trial) for n in order]
    configs = default_bases(SACConfig(episodes=40), config_keys(specs))
    bases = {k: dataclasses.asdict(v) for k, v in configs.items()}
    for spec in specs:
        path = run_one(spec, bases, RUNS_DIR)
        print(spec.method.name, trial, path, flush=True)
