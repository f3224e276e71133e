"""PPO members: GAE and KL by hand, learning on a fixed rollout, stochastic export, resume."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from bundles.manifest import read_manifest
from tests.trainer_checks import assert_resume_is_bit_exact
from trainer.algorithms import export, train
from trainer.config import PPOConfig
from trainer.export import PARITY_ATOL, probe_observations, stacked_weights
from trainer.ppo import PPOLearner, Rollout, gae, gaussian_kl, gaussian_log_prob

TINY = PPOConfig(
    members=2,
    episodes=8,
    exploration_episodes=2,
    hidden_sizes=(32, 32),
    value_hidden_sizes=(32, 32),
    rollout_hours=30,
    epochs=4,
    minibatch_size=50,
    max_pass_steps=60,
)
"""Two members, one exploration pass, 3 learning passes of two 30-hour rollouts: 72 updates."""


def test_gae_by_hand() -> None:
    reward = np.array([[1.0], [2.0]])
    value = np.array([[0.5], [1.0]])
    advantage, returns = gae(reward, value, np.array([2.0]), gamma=0.9, lam=0.5)
    delta1 = 2.0 + 0.9 * 2.0 - 1.0  # 2.8
    delta0 = 1.0 + 0.9 * 1.0 - 0.5  # 1.4
    np.testing.assert_allclose(advantage[:, 0], [delta0 + 0.45 * delta1, delta1], rtol=1e-6)
    np.testing.assert_allclose(returns, advantage + value, rtol=1e-6)


def test_gaussian_terms_match_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    m0, s0, m1, s1, x = (torch.randn(3, 4, 1, generator=g) for _ in range(5))
    p, q = torch.distributions.Normal(m0, s0.exp()), torch.distributions.Normal(m1, s1.exp())
    torch.testing.assert_close(gaussian_log_prob(x, m0, s0), p.log_prob(x).sum(-1))
    torch.testing.assert_close(
        gaussian_kl(m0, s0, m1, s1), torch.distributions.kl_divergence(p, q).sum(-1)
    )


def _fixed_rollout(learner: PPOLearner, m: int = 200) -> Rollout:
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(2, m, 28, generator=g)
    with torch.no_grad():
        mean, log_std = learner.actor(obs)
    x = mean + log_std.exp() * torch.randn(mean.shape, generator=g)
    returns = obs[..., 0] * 5.0 + 3.0  # a value target the networks can fit
    return Rollout(
        obs,
        x,
        gaussian_log_prob(x, mean, log_std),
        mean,
        log_std,
        torch.randn(2, m, generator=g),
        returns,
    )


def test_updates_lower_value_loss_and_change_policies() -> None:
    torch.manual_seed(0)
    config = dataclasses.replace(TINY, learning_rate=1e-3, epochs=1)
    learner = PPOLearner(config, 28, 1)
    rollout = _fixed_rollout(learner)
    before = [p.detach().clone() for p in learner.actor.parameters()]
    rng = np.random.default_rng(0)
    logs = [log for _ in range(75) for log in learner.update(rollout, rng)]  # 4 steps each
    assert len(logs) == 300
    values = [log["losses/value"] for log in logs]
    assert np.mean(values[-20:]) < 0.5 * np.mean(values[:20])
    after = list(learner.actor.parameters())
    assert all(not torch.equal(b, a) for b, a in zip(before, after, strict=True))


def test_kl_coefficient_adapts_per_member() -> None:
    learner = PPOLearner(TINY, 28, 1)
    learner.adapt_kl_coeff(torch.tensor([0.05, 0.001], dtype=torch.float64))
    torch.testing.assert_close(learner.kl_coeff, torch.tensor([0.3, 0.1], dtype=torch.float64))


def test_short_ppo_run_logs_stochastic_test_costs() -> None:
    result = train(TINY)
    assert [r["updates"] for r in result.history] == [0, 24, 48, 72]
    last = result.history[-1]
    for key in (
        "charts/test_cost/sigma_weighted",
        "charts/test_cost/min_sigma",
        "losses/value",
        "losses/policy",
        "charts/sigma_cv",
    ):
        assert np.isfinite(last[key]), key


def test_ppo_export_is_stochastic_and_matches_onnxruntime(tmp_path: Path) -> None:
    result = train(dataclasses.replace(TINY, episodes=4))
    bundle = export(result, tmp_path / "p", name="ppo", version="t.1")
    manifest = read_manifest(bundle)
    assert manifest.stochastic and manifest.default_strategy == "sigma_weighted"
    assert [m.algorithm for m in manifest.members] == ["ppo", "ppo"]
    session = ort.InferenceSession(
        str(bundle / "ensemble.onnx"), providers=["CPUExecutionProvider"]
    )
    actor = result.actor
    obs = probe_observations(stacked_weights(actor), rows=37, seed=2)  # type: ignore[arg-type]
    got_action, got_sigma = session.run(["action", "sigma"], {"observation": obs})
    with torch.no_grad():
        action, sigma = actor.act(torch.from_numpy(obs))  # type: ignore[operator]
    assert np.abs(got_action - action.transpose(0, 1).numpy()).max() <= PARITY_ATOL
    # σ is the pre-tanh Gaussian's standard deviation the member samples with.
    assert np.abs(got_sigma - sigma.transpose(0, 1).numpy()).max() <= PARITY_ATOL


def test_ppo_resume_is_bit_exact(tmp_path: Path) -> None:
    assert_resume_is_bit_exact(TINY, tmp_path, train)  # killed in the first learning pass


def test_config_rejects_impossible_budgets() -> None:
    with pytest.raises(ValueError, match="exploration_episodes"):
        PPOConfig(members=4, exploration_episodes=2)
    with pytest.raises(ValueError, match="rollout_hours"):
        PPOConfig(rollout_hours=0)
