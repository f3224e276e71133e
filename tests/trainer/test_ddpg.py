"""DDPG members (trainer.deterministic with DDPGConfig): noise, losses, learning, export, resume.

The helpers here are shared with tests/trainer/test_td3.py, which runs the same core with TD3Config.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from bundles.manifest import read_manifest
from tests.trainer_checks import assert_resume_is_bit_exact, random_batch
from trainer.algorithms import export, train
from trainer.config import DDPGConfig
from trainer.deterministic import (
    DeterministicLearner,
    DeterministicTrainer,
    OrnsteinUhlenbeck,
)
from trainer.export import PARITY_ATOL, probe_observations
from trainer.members import TrainResult

TINY = DDPGConfig(
    members=2,
    episodes=6,
    observation_steps=30,
    hidden_sizes=(32, 32),
    critic_hidden_sizes=(32, 32),
    batch_size=32,
    buffer_size=4096,
    updates_per_step=1.0,
    max_pass_steps=60,
)
"""Two members, 3 passes of 60 hours, 30 random hours first: 150 gradient updates."""


def assert_updates_learn(config: DDPGConfig) -> None:
    """300 updates on a fixed batch halve the critic loss and move every actor parameter."""
    torch.manual_seed(0)
    learner = DeterministicLearner(config, 28, 1)
    batch = random_batch(config.members, 64)
    before = [p.detach().clone() for p in learner.actor.parameters()]
    losses = [learner.update(batch, i)["losses/critic"] for i in range(300)]
    assert np.mean(losses[-20:]) < 0.5 * np.mean(losses[:20])
    after = list(learner.actor.parameters())
    assert all(not torch.equal(b, a) for b, a in zip(before, after, strict=True))


def assert_export_parity(result: TrainResult, out: Path, algorithm: str) -> None:
    """The written bundle, run by onnxruntime, reproduces the torch actors within PARITY_ATOL."""
    bundle = export(result, out, name=algorithm, version="t.1")
    manifest = read_manifest(bundle)
    assert manifest.n_members == result.config.members and not manifest.stochastic
    assert [m.algorithm for m in manifest.members] == [algorithm] * result.config.members
    assert manifest.default_strategy == "mean"
    session = ort.InferenceSession(
        str(bundle / "ensemble.onnx"), providers=["CPUExecutionProvider"]
    )
    actor = result.actor
    obs = probe_observations(actor.weights(), rows=41, seed=3)  # type: ignore[operator]
    (got,) = session.run(None, {"observation": obs})
    with torch.no_grad():
        expected = actor(torch.from_numpy(obs)).transpose(0, 1).numpy()
    assert got.shape == (41, result.config.members, 1)
    assert np.abs(got - expected).max() <= PARITY_ATOL
    assert np.abs(got).max() <= result.config.action_scale


def test_ornstein_uhlenbeck_steps_by_hand() -> None:
    noise = OrnsteinUhlenbeck((2,), theta=0.15, sigma=0.5)
    eps = np.random.default_rng(7).standard_normal((2, 2))
    rng = np.random.default_rng(7)
    first = noise.sample(rng)
    np.testing.assert_allclose(first, 0.5 * eps[0])
    np.testing.assert_allclose(noise.sample(rng), 0.85 * first + 0.5 * eps[1])
    noise.reset()
    np.testing.assert_array_equal(noise.state, 0.0)


def test_ornstein_uhlenbeck_stationary_std() -> None:
    noise = OrnsteinUhlenbeck((4000,), theta=0.15, sigma=0.1)
    rng = np.random.default_rng(0)
    for _ in range(100):  # 100 hours ≫ 1/θ: the start is forgotten
        noise.sample(rng)
    expected = 0.1 / np.sqrt(0.15 * (2 - 0.15))
    assert noise.state.std() == pytest.approx(expected, rel=0.05)


def test_ddpg_has_one_critic_and_updates_the_actor_every_step() -> None:
    learner = DeterministicLearner(TINY, 28, 1)
    assert learner.critic(torch.randn(2, 5, 28), torch.rand(2, 5, 1)).shape == (1, 2, 5)
    assert "losses/actor" in learner.update(random_batch(2, 8), 1)


def test_members_sample_only_their_own_transitions() -> None:
    trainer = DeterministicTrainer(TINY)
    assert trainer.buffer.capacity % trainer.env.num_envs == 0
    trainer.run_pass()  # 60 hours of 10 envs; env e belongs to member e % 2
    marked = trainer.buffer.obs.copy()
    marked[: trainer.buffer.size, 0] = np.arange(trainer.buffer.size) % 2  # the row's member
    trainer.buffer.obs[:] = marked
    batch = trainer.sample_batch()
    np.testing.assert_array_equal(batch.obs[0, :, 0].numpy(), 0.0)
    np.testing.assert_array_equal(batch.obs[1, :, 0].numpy(), 1.0)


def test_ddpg_updates_lower_critic_loss_and_change_actors() -> None:
    assert_updates_learn(TINY)


def test_short_ddpg_run_logs_deterministic_test_costs() -> None:
    result = train(TINY)
    last = result.history[-1]
    assert [r["updates"] for r in result.history] == [30, 90, 150]
    for key in ("charts/test_cost/mean", "charts/test_cost/data_center", "losses/critic"):
        assert np.isfinite(last[key]), key
    assert "charts/test_cost/sigma_weighted" not in last and last["charts/sigma_cv"] is None
    assert last["losses/critic"] < result.history[0]["losses/critic"]


def test_ddpg_export_matches_onnxruntime(tmp_path: Path) -> None:
    assert_export_parity(train(dataclasses.replace(TINY, episodes=2)), tmp_path / "d", "ddpg")


def test_ddpg_resume_is_bit_exact(tmp_path: Path) -> None:
    assert_resume_is_bit_exact(TINY, tmp_path, train)
