"""TD3 members: DDPG's core with twin critics, target smoothing and delayed actor updates."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from tests.trainer.test_ddpg import (
    TINY,
    assert_export_parity,
    assert_updates_learn,
)
from tests.trainer_checks import assert_resume_is_bit_exact, random_batch
from trainer.algorithms import train
from trainer.config import DDPGConfig, TD3Config
from trainer.deterministic import DeterministicActor, DeterministicLearner, target_actions

TD3_CHANGES = frozenset(
    {"twin_critics", "policy_delay", "target_policy_noise", "target_noise_clip"}
)

TD3_TINY = TD3Config(**{k: v for k, v in dataclasses.asdict(TINY).items() if k not in TD3_CHANGES})
"""tests/trainer/test_ddpg.py's tiny run with TD3's defaults for the three changes."""


def test_td3_defaults_differ_from_ddpg_only_in_the_three_changes() -> None:
    td3, ddpg = dataclasses.asdict(TD3Config()), dataclasses.asdict(DDPGConfig())
    assert {k for k in td3 if td3[k] != ddpg[k]} == TD3_CHANGES
    assert (TD3Config.algorithm, DDPGConfig.algorithm) == ("td3", "ddpg")


def test_target_smoothing_noise_is_clipped_and_actions_stay_in_range() -> None:
    actor = DeterministicActor(2, 28, 1, (16,), action_scale=0.5)
    with torch.no_grad():
        actor.fc_mean.bias.fill_(10.0)  # every target action at the upper bound 0.5
    noisy = dataclasses.replace(TD3_TINY, target_policy_noise=10.0, target_noise_clip=0.1)
    actions = target_actions(actor, torch.randn(2, 500, 28), noisy)
    assert actions.max() <= 0.5 and actions.min() >= 0.5 - 0.1 * 0.5 - 1e-6
    assert actions.min() < 0.47  # the noise does act (half of it points down)


def test_td3_twin_critics_and_delayed_actor() -> None:
    torch.manual_seed(0)
    learner = DeterministicLearner(TD3_TINY, 28, 1)
    assert learner.critic(torch.randn(2, 5, 28), torch.rand(2, 5, 1)).shape == (2, 2, 5)
    before = [p.detach().clone() for p in learner.actor.parameters()]
    target_before = [p.detach().clone() for p in learner.critic_target.parameters()]
    info = learner.update(random_batch(2, 8), 1)  # odd update: critic only
    assert "losses/actor" not in info
    assert all(torch.equal(b, a) for b, a in zip(before, learner.actor.parameters(), strict=True))
    target_after = learner.critic_target.parameters()
    assert all(torch.equal(b, a) for b, a in zip(target_before, target_after, strict=True))
    assert "losses/actor" in learner.update(random_batch(2, 8), 2)


def test_td3_updates_lower_critic_loss_and_change_actors() -> None:
    assert_updates_learn(TD3_TINY)


def test_td3_export_matches_onnxruntime(tmp_path: Path) -> None:
    assert_export_parity(train(dataclasses.replace(TD3_TINY, episodes=2)), tmp_path / "t", "td3")


def test_td3_resume_is_bit_exact(tmp_path: Path) -> None:
    assert_resume_is_bit_exact(TD3_TINY, tmp_path, train)
