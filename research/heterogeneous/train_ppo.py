"""Short PPO ensemble on fold 1 (resumable: rerun), in parallel with the TD3 run."""

import json
import time
from pathlib import Path

from trainer import algorithms
from trainer.config import PPOConfig

run_dir = Path("/tmp/het-runs/ppo")
run_dir.mkdir(parents=True, exist_ok=True)
config = PPOConfig(members=4, fold=1, seed=0, episodes=12, exploration_episodes=4)
start = time.perf_counter()


def on_pass(record):
    print(
        "ppo", json.dumps({k: v for k, v in record.items() if not isinstance(v, list)}), flush=True
    )


result = algorithms.train(config, run_dir, on_pass=on_pass)
(run_dir / "history.json").write_text(json.dumps(result.history) + "\n")
algorithms.export(result, run_dir / "bundle", name="ppo", version="fold1-short")
print("ppo done_s", round(time.perf_counter() - start, 1), flush=True)
