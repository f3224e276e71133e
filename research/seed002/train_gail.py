"""Train and export seed 002's GAIL members on fold 1 (``trainer.gail``), resumably.

    OMP_NUM_THREADS=1 PYTHONPATH=. python research/seed002/train_gail.py \
        --episodes 40 --run-dir runs/seed002/gail --out research/seed002/bundles/gail
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from trainer.algorithms import export, train
from trainer.config import GAILConfig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-dir", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    config = GAILConfig(fold=1, members=4, episodes=args.episodes, seed=args.seed)

    def on_pass(record: dict[str, Any]) -> None:
        keys = (
            "pass",
            "charts/train_cost",
            "losses/discriminator",
            "charts/test_cost/mean",
            "charts/test_cost/sigma_weighted",
            "charts/pass_seconds",
        )
        print(json.dumps({k: record.get(k) for k in keys}), flush=True)

    result = train(config, args.run_dir, on_pass)
    export(result, args.out, name="gail", version="seed002.1")
    (args.out.parent / "history_gail.json").write_text(json.dumps(result.history, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
