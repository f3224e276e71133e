"""Why the learned selection model (trainer.gating) never left the mean: one instrumented run.

Wraps the gating PPO learner's update to log, per rollout, the advantage's scale, the KL(old ‖ new)
each epoch reached, the KL weight β, the policy's σ and the spread of the gate's weights over
held-out observations (the fold's targets' test split). Prints one JSON line per rollout.

    OMP_NUM_THREADS=1 PYTHONPATH=. python research/seed002/gate_diagnosis.py \
        --passes 4 [--normalize-advantage] [--gae-lambda 0.95] \
        > rollouts.jsonl 2> passes.jsonl

Without options it trains with ``GatingConfig``'s defaults (raw advantages, GAE λ = 1).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from clients.sim.splits import targets
from clients.sim.vec_env import VecBatteryEnv
from trainer import gating
from trainer.config import GatingConfig
from trainer.ppo import Rollout


def held_out_observations(fold: int, hours: int) -> np.ndarray:
    """The first ``hours`` test-split observations of the fold's targets under the idle battery."""
    env = VecBatteryEnv(list(targets(fold)), "test")
    obs = [env.reset()]
    for _ in range(hours - 1):
        obs.append(env.step(np.zeros((env.num_envs, 1), np.float32)).obs)
    return np.concatenate(obs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", type=Path, default=Path("service/models/heterogeneous"))
    parser.add_argument("--passes", type=int, default=4, help="episodes (1 exploration + rest)")
    parser.add_argument("--max-pass-steps", type=int, default=0)
    parser.add_argument("--normalize-advantage", action="store_true")
    parser.add_argument("--gae-lambda", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    config = GatingConfig(
        episodes=args.passes,
        max_pass_steps=args.max_pass_steps,
        seed=args.seed,
        normalize_advantage=args.normalize_advantage,
        gae_lambda=args.gae_lambda,
    )
    trainer = gating.GatingTrainer(gating.resolve_config(config, args.bundle), args.bundle)
    probe = held_out_observations(trainer.config.fold, 48)
    weights_fn = gating.policy_weights_fn(trainer.learner.actor, trainer.config)
    learner = trainer.learner
    original = learner.update
    rollouts = 0

    def update(rollout: Rollout, rng: np.random.Generator) -> list[dict[str, float]]:
        nonlocal rollouts
        beta_before = learner.kl_coeff.mean().item()
        logs = original(rollout, rng)
        rollouts += 1
        w = weights_fn(probe)
        per_epoch = len(logs) // learner.config.epochs
        kl_last_epoch = float(np.mean([log["losses/kl"] for log in logs[-per_epoch:]]))
        record: dict[str, Any] = {
            "rollout": rollouts,
            "pass": trainer.passes_done + 1,
            "advantage_std": rollout.advantage.std().item(),
            "advantage_abs_mean": rollout.advantage.abs().mean().item(),
            "returns_abs_mean": rollout.returns.abs().mean().item(),
            "kl_mean": float(np.mean([log["losses/kl"] for log in logs])),
            "kl_last_epoch": kl_last_epoch,
            "kl_coeff_before": beta_before,
            "kl_coeff_after": learner.kl_coeff.mean().item(),
            "policy_loss": float(np.mean([log["losses/policy"] for log in logs])),
            "clip_fraction": float(np.mean([log["charts/clip_fraction"] for log in logs])),
            "sigma_mean": rollout.log_std.exp().mean().item(),
            "weight_std_over_obs": float(w.std(axis=0).mean()),
            "weight_max_minus_min": float((w.max(axis=1) - w.min(axis=1)).mean()),
        }
        print(json.dumps(record), flush=True)
        return logs

    learner.update = update  # type: ignore[method-assign]
    while trainer.passes_done < trainer.config.total_passes:
        record = trainer.run_pass()
        print(
            json.dumps({k: v for k, v in record.items() if isinstance(v, float | int)}),
            file=sys.stderr,
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
