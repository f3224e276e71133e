"""One gating run on either toy bundle of ``tests/trainer/test_gating.py``, printed as one line.

``price``: the two price-following members, ``TINY``'s budget (the existing down-weighting test);
``constant``: a constant charger and discharger, ``OBSERVATION_DEPENDENT``'s budget. Prints β after
each pass, the train costs and how the weights split (margin; charger weight, cheap / dear hours).

    OMP_NUM_THREADS=1 PYTHONPATH=. python research/seed002/gate_toys.py price --seed 1 \
        [--normalize-advantage] [--gae-lambda 0.95] [--learning-rate 1e-3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np

from clients.sim.citylearn_data import OBSERVATION_NAMES
from tests.trainer.test_gating import (
    OBSERVATION_DEPENDENT,
    TINY,
    _obs,
    constant_members_bundle,
    price_following_bundle,
)
from trainer import gating


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("toy", choices=("price", "constant"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--normalize-advantage", action="store_true")
    parser.add_argument("--gae-lambda", type=float, default=1.0)
    parser.add_argument("--learning-rate", type=float, default=1e-3)
    args = parser.parse_args(argv)
    base = TINY if args.toy == "price" else OBSERVATION_DEPENDENT
    config = dataclasses.replace(
        base,
        seed=args.seed,
        normalize_advantage=args.normalize_advantage,
        gae_lambda=args.gae_lambda,
        learning_rate=args.learning_rate,
    )
    with tempfile.TemporaryDirectory() as tmp:
        make = price_following_bundle if args.toy == "price" else constant_members_bundle
        result = gating.train(config, make(Path(tmp) / "toy"))
    obs = _obs(config.max_pass_steps)
    weights = gating.policy_weights_fn(result.actor, config)(obs)  # type: ignore[arg-type]
    price = obs[:, OBSERVATION_NAMES.index("electricity_pricing")]
    line = {
        "args": vars(args),
        "kl_coeff": [r.get("charts/kl_coeff", 0.0) for r in result.history],
        "train_cost": [r["charts/train_cost"] for r in result.history],
        "margin": float(np.mean(weights[:, 0] - weights[:, 1])),
        "w0_cheap": float(weights[price < 0.3, 0].mean()),
        "w0_dear": float(weights[price > 0.3, 0].mean()),
        "w0_std": float(weights[:, 0].std()),
    }
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
