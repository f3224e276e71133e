"""Short TD3 and PPO ensembles on fold 1 for the heterogeneous bundle (resumable: rerun)."""

import json
import time
from pathlib import Path

from trainer import deterministic, ppo
from trainer.config import PPOConfig, TD3Config

ROOT = Path("/tmp/het-runs")
RUNS = [
    ("td3", TD3Config(members=4, fold=1, seed=0, episodes=20), deterministic),
    ("ppo", PPOConfig(members=4, fold=1, seed=0, episodes=16, exploration_episodes=4), ppo),
]
for name, config, module in RUNS:
    run_dir = ROOT / name
    run_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    def on_pass(record, name=name):
        keep = {k: v for k, v in record.items() if not isinstance(v, list)}
        print(name, json.dumps(keep), flush=True)

    result = module.train(config, run_dir, on_pass=on_pass)
    (run_dir / "history.json").write_text(json.dumps(result.history) + "\n")
    module.export(result, run_dir / "bundle", name=name, version="fold1-short")
    print(name, "done_s", round(time.perf_counter() - start, 1), flush=True)
