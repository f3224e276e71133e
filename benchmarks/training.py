"""Training speed: env steps/s, gradient updates/s, evaluation time, and the full-run projection.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/training.py [--seconds 5] [--json out.json]

For N = 1 and N = 4 it measures, on one thread:

* environment steps/s — one step of all N·5 training environments, with the actors sampling the
  actions and the transitions stored (what a learning pass does besides updating);
* gradient updates/s — ``Learner.update`` on batches drawn from a filled buffer;
* one zero-shot evaluation (10 target buildings × 3 strategies, the whole test split);
* stacked actors (one batched matmul for N members) against N separate ``nn.Linear`` stacks;
* onnxruntime latency of the exported ``ensemble.onnx`` for batch 1 and 256.

It then projects the wall time of a full run (``SACConfig`` defaults) from those rates.

Beside SAC's, one row per member algorithm of ``trainer.config`` (TD3, DDPG, PPO at their
defaults, N = 4): env steps/s of acting (noise or sampling, and PPO's value estimate) + env step +
storing, and gradient updates/s (DDPG/TD3: ``DeterministicLearner.update`` on buffer batches; PPO:
one minibatch step of ``PPOLearner.update``).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch
from torch import nn

from clients.sim.splits import targets
from clients.sim.vec_env import VecBatteryEnv
from trainer.config import DDPGConfig, PPOConfig, SACConfig, TD3Config
from trainer.deterministic import DeterministicTrainer
from trainer.evaluation import evaluate_ensemble
from trainer.export import export_bundle
from trainer.networks import StackedActor, ensemble_members_fn
from trainer.ppo import PPOTrainer
from trainer.sac import SACTrainer


def rate(fn: Callable[[], Any], seconds: float) -> float:
    """Calls of ``fn`` per second, after two warm-up calls, over about ``seconds``."""
    fn()
    fn()
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        calls += 1
    return calls / (time.perf_counter() - start)


def filled_trainer(config: SACConfig) -> SACTrainer:
    """A trainer whose exploration passes are done (buffer filled, normalisation fitted)."""
    trainer = SACTrainer(config)
    for _ in range(config.exploration_passes):
        trainer.run_pass()
    return trainer


def env_step_rate(trainer: SACTrainer, seconds: float) -> float:
    """Steps/s of acting (actor sampling) + env step + buffer insert, as in a learning pass."""
    env, actor = trainer.env, trainer.learner.actor
    state = {"obs": env.reset()}

    def one_step() -> None:
        obs = state["obs"]
        with torch.no_grad():
            sampled, _, _ = actor.get_action(trainer.member_major(obs))
        action = trainer.env_major(sampled)
        step = env.step(action)
        trainer.buffer.add(obs, action, step.reward_price, step.reward_emission, step.obs)
        state["obs"] = env.reset() if step.done else step.obs

    return rate(one_step, seconds)


def update_rate(trainer: SACTrainer, seconds: float) -> float:
    """Gradient updates/s (critic + actors + DvD + Polyak) on buffer batches."""
    return rate(lambda: trainer.gradient_step({}), seconds)


def stacked_vs_loop(members: int, hidden: tuple[int, ...], seconds: float) -> dict[str, float]:
    """Forward+backward ms of the stacked actors vs one nn.Sequential per member (batch 256)."""
    stacked = StackedActor(members, 28, 1, hidden, 0.5)
    sizes = (28, *hidden)
    loop = [
        nn.Sequential(
            *[m for i, o in itertools.pairwise(sizes) for m in (nn.Linear(i, o), nn.ReLU())],
            nn.Linear(sizes[-1], 2),
        )
        for _ in range(members)
    ]
    obs = torch.randn(members, 256, 28)

    def run_stacked() -> None:
        mean, log_std = stacked(obs)
        (mean.sum() + log_std.sum()).backward()

    def run_loop() -> None:
        sum(net(obs[n]).sum() for n, net in enumerate(loop)).backward()

    return {
        "stacked_ms": 1e3 / rate(run_stacked, seconds),
        "separate_ms": 1e3 / rate(run_loop, seconds),
    }


def onnx_latency(trainer: SACTrainer, seconds: float) -> dict[str, float]:
    """Mean latency (µs) of the exported graph, batch 1 and 256, one thread."""
    with tempfile.TemporaryDirectory() as tmp:
        out = export_bundle(
            trainer.learner.actor,
            Path(tmp) / "bench",
            name="bench",
            version="bench.1",
            config=trainer.config,
            observation_names=VecBatteryEnv.observation_names,
            observation_units=VecBatteryEnv.observation_units,
        )
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        session = ort.InferenceSession(
            str(out / "ensemble.onnx"), options, providers=["CPUExecutionProvider"]
        )
        result = {}
        for batch in (1, 256):
            feed = {"observation": np.tile(trainer.buffer.obs[:1], (batch, 1))}

            def infer(feed: dict[str, np.ndarray] = feed) -> None:
                session.run(None, feed)

            per_s = rate(infer, seconds)
            result[f"batch{batch}_us"] = 1e6 / per_s
        return result


def measure(members: int, base: SACConfig, seconds: float) -> dict[str, Any]:
    """Every rate for one ensemble size, and the projected full-run time."""
    lam = base.diversity_lambda if members > 1 else 0.0
    config = dataclasses.replace(base, members=members, diversity_lambda=lam)
    trainer = filled_trainer(config)
    steps_per_s = env_step_rate(trainer, seconds)
    updates_per_s = update_rate(trainer, seconds)
    start = time.perf_counter()
    evaluate_ensemble(ensemble_members_fn(trainer.learner.actor), targets(config.fold))
    eval_s = time.perf_counter() - start
    passes = config.total_passes
    learning = passes - config.exploration_passes
    steps = passes * trainer.steps_per_pass
    updates = learning * trainer.steps_per_pass * config.updates_per_step
    projected_s = steps / steps_per_s + updates / updates_per_s + (learning + 1) * eval_s
    return {
        "members": members,
        "hidden_sizes": list(config.hidden_sizes),
        "updates_per_step": config.updates_per_step,
        "env_steps_per_s": steps_per_s,
        "transitions_per_s": steps_per_s * trainer.env.num_envs,
        "updates_per_s": updates_per_s,
        "evaluation_s": eval_s,
        "full_run_episodes": config.episodes,
        "full_run_updates": int(updates),
        "projected_full_run_min": projected_s / 60.0,
        "stacked_vs_separate": stacked_vs_loop(members, config.hidden_sizes, seconds),
        "onnx_latency": onnx_latency(trainer, seconds),
    }


def deterministic_rates(config: DDPGConfig, seconds: float) -> dict[str, float]:
    """Env steps/s and updates/s of a DDPG/TD3 trainer after its observation steps."""
    trainer = DeterministicTrainer(config)
    state = {"obs": trainer.env.reset()}

    def one_step() -> None:
        obs = state["obs"]
        action = trainer.act(obs)
        step = trainer.env.step(action)
        trainer.buffer.add(obs, action, step.reward_price, step.reward_emission, step.obs)
        state["obs"] = trainer.env.reset() if step.done else step.obs

    for _ in range(config.observation_steps):
        one_step()
    buf = trainer.buffer
    trainer.fit_normalization(
        buf.obs[: buf.size], buf.reward_price[: buf.size], buf.reward_emission[: buf.size]
    )
    return {
        "env_steps_per_s": rate(one_step, seconds),
        "updates_per_s": rate(lambda: trainer.gradient_step({}), seconds),
    }


def ppo_rates(config: PPOConfig, seconds: float) -> dict[str, float]:
    """Env steps/s of collecting and minibatch updates/s of a PPO trainer after exploration."""
    # Exploration only fits the z-scores; short passes make them cheap and change no rate.
    trainer = PPOTrainer(dataclasses.replace(config, max_pass_steps=200, epochs=1))
    for _ in range(trainer.config.exploration_passes):
        trainer.run_pass()
    state = {"obs": trainer.env.reset()}

    def one_step() -> None:
        obs, _, _, done = trainer.collect(state["obs"], 1)
        state["obs"] = trainer.env.reset() if done else obs

    steps_per_s = rate(one_step, seconds)
    obs = trainer.env.reset()
    _, steps, last_value, _ = trainer.collect(obs, trainer.steps_per_pass)
    rollout = trainer.rollout(steps, last_value)
    calls = {"updates": 0}

    def one_update() -> None:
        calls["updates"] += len(trainer.learner.update(rollout, trainer.rng))

    start = time.perf_counter()
    while time.perf_counter() - start < seconds or calls["updates"] == 0:
        one_update()
    return {
        "env_steps_per_s": steps_per_s,
        "updates_per_s": calls["updates"] / (time.perf_counter() - start),
    }


def member_rows(seconds: float) -> list[dict[str, Any]]:
    """One row per member algorithm at its defaults with N = 4."""
    rows = []
    for name, config in (("td3", TD3Config()), ("ddpg", DDPGConfig())):
        rows.append({"algorithm": name} | deterministic_rates(config, seconds))
    rows.append({"algorithm": "ppo"} | ppo_rates(PPOConfig(), seconds))
    return rows


def main() -> None:
    """Print (and optionally save) the measurements for N = 1 and N = 4."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="measuring time per rate")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    base = SACConfig()
    results = [measure(n, base, args.seconds) for n in (1, 4)]
    members = member_rows(args.seconds)
    for r in results:
        print(
            f"N={r['members']}: {r['env_steps_per_s']:.0f} env steps/s "
            f"({r['transitions_per_s']:.0f} transitions/s), {r['updates_per_s']:.1f} updates/s, "
            f"evaluation {r['evaluation_s']:.1f} s, full {r['full_run_episodes']}-episode run "
            f"({r['full_run_updates']} updates) ≈ {r['projected_full_run_min']:.1f} min; "
            f"stacked {r['stacked_vs_separate']['stacked_ms']:.2f} ms vs separate "
            f"{r['stacked_vs_separate']['separate_ms']:.2f} ms; onnx batch 1 "
            f"{r['onnx_latency']['batch1_us']:.0f} µs, "
            f"batch 256 {r['onnx_latency']['batch256_us']:.0f} µs"
        )
    sac4 = next(r for r in results if r["members"] == 4)
    print("algorithm (N=4, defaults) | env steps/s | updates/s")
    print(f"sac  | {sac4['env_steps_per_s']:.0f} | {sac4['updates_per_s']:.1f}")
    for row in members:
        print(f"{row['algorithm']:<4} | {row['env_steps_per_s']:.0f} | {row['updates_per_s']:.1f}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {"config": dataclasses.asdict(base), "results": results, "members": members},
                indent=1,
            )
        )


if __name__ == "__main__":
    main()
