"""The protocol's `gated` method on fold 1 trial 4: a softmax gate over its diverse bundle."""

import dataclasses

from trainer.config import SACConfig
from trainer.zeroshot.runs import RunSpec, config_keys, default_bases, method, run_one

spec = RunSpec(method("gated"), 1, 4)
configs = default_bases(SACConfig(episodes=40), config_keys([spec]))
bases = {k: dataclasses.asdict(v) for k, v in configs.items()}
print(run_one(spec, bases, "/work/main/runs/s4_fold1"), flush=True)
