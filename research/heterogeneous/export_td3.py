"""Export the TD3 run's latest checkpoint (stopped early for time) as a format 1 bundle."""

import json
from pathlib import Path

from trainer import deterministic
from trainer.checkpoint import load_checkpoint
from trainer.config import TD3Config, config_from_dict

run_dir = Path("/tmp/het-runs/td3")
state = load_checkpoint(run_dir / "checkpoint.pt", required=("config", "learner"))
trainer = deterministic.DeterministicTrainer(config_from_dict(TD3Config, state["config"]))
trainer.load_state_dict(state)
result = trainer.result()
(run_dir / "history.json").write_text(json.dumps(result.history) + "\n")
deterministic.export(
    result,
    run_dir / "bundle",
    name="td3",
    version="fold1-short",
    training={"passes_done": trainer.passes_done, "episodes_completed": trainer.passes_done * 4},
)
print("td3 exported after", trainer.passes_done, "passes")
