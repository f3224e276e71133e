"""GAIL members (trainer.gail): the discriminator, its reward, the expert, a run that serves."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from bundles.manifest import read_manifest
from clients.sim.sdp import default_policy
from clients.sim.splits import FOLDS
from clients.sim.vec_env import VecBatteryEnv
from service.runtime import EnsembleRuntime
from tests.trainer_checks import assert_resume_is_bit_exact
from trainer.algorithms import ALGORITHMS, export, result_from_checkpoint, train
from trainer.checkpoint import CHECKPOINT_NAME
from trainer.compose import compose
from trainer.config import GAILConfig
from trainer.gail import (
    StackedDiscriminator,
    discriminator_loss,
    expert_pairs,
    imitation_reward,
)

TINY = GAILConfig(
    members=2,
    episodes=8,
    exploration_episodes=2,
    hidden_sizes=(16,),
    value_hidden_sizes=(16,),
    discriminator_hidden_sizes=(16,),
    rollout_hours=24,
    epochs=2,
    minibatch_size=40,
    discriminator_batch_size=40,
    max_pass_steps=48,
)
"""Two members, one exploration pass, 3 learning passes of two 24-hour rollouts."""


def test_the_discriminator_separates_expert_from_policy_pairs() -> None:
    """Expert actions near +0.3, the policy's near −0.3, on the same states: a few dozen steps
    are enough for D to tell them apart, for every member on its own."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    members, batch = 2, 128
    disc = StackedDiscriminator(members, 3, 1, (16,), action_scale=0.5)
    optimizer = torch.optim.Adam(disc.parameters(), lr=1e-2)

    def pairs(centre: float) -> tuple[torch.Tensor, torch.Tensor]:
        obs = torch.randn(members, batch, 3, generator=g)
        return obs, centre + 0.05 * torch.randn(members, batch, 1, generator=g)

    start = discriminator_loss(disc(*pairs(0.3)), disc(*pairs(-0.3)))
    for _ in range(60):
        loss = discriminator_loss(disc(*pairs(0.3)), disc(*pairs(-0.3)))
        optimizer.zero_grad()
        loss.sum().backward()
        optimizer.step()
    with torch.no_grad():
        expert, policy = torch.sigmoid(disc(*pairs(0.3))), torch.sigmoid(disc(*pairs(-0.3)))
        end = discriminator_loss(disc(*pairs(0.3)), disc(*pairs(-0.3)))
    assert torch.all(expert.mean(-1) > 0.9), expert.mean(-1)
    assert torch.all(policy.mean(-1) < 0.1), policy.mean(-1)
    assert torch.all(end < 0.25 * start), (start, end)


def test_discriminator_loss_by_hand() -> None:
    # D = 1/2 everywhere: −log ½ − log ½ = 2 log 2.
    zero = torch.zeros(1, 4)
    torch.testing.assert_close(discriminator_loss(zero, zero), torch.tensor([2 * math.log(2)]))
    # D(expert) = 3/4 (logit log 3), D(policy) = 1/4 (logit −log 3): −2 log ¾.
    e, p = torch.full((1, 2), math.log(3)), torch.full((1, 2), -math.log(3))
    torch.testing.assert_close(discriminator_loss(e, p), torch.tensor([-2 * math.log(0.75)]))


def test_the_reward_is_positive_and_grows_with_d() -> None:
    logits = torch.linspace(-8.0, 8.0, 101)
    reward = imitation_reward(logits)
    assert torch.all(reward > 0)
    assert torch.all(reward[1:] > reward[:-1])
    # −log(1 − D): D = ½ → log 2; D = ¾ (logit log 3) → log 4.
    torch.testing.assert_close(
        imitation_reward(torch.tensor([0.0, math.log(3)])),
        torch.tensor([math.log(2), math.log(4)]),
    )
    d = torch.sigmoid(logits[:60])  # away from D → 1, where 1 − D rounds to 0
    torch.testing.assert_close(reward[:60], -torch.log1p(-d), rtol=1e-5, atol=1e-6)


def test_expert_pairs_are_the_dps_closed_loop_actions_clipped() -> None:
    buildings, hours = FOLDS[0][:2], 30
    pairs = expert_pairs(buildings, "train", 0.5, hours=hours)
    assert pairs.obs.shape == (2 * hours, 28) and pairs.action.shape == (2 * hours, 1)
    env = VecBatteryEnv(list(buildings), "train")
    obs, policy = env.reset(), default_policy()
    np.testing.assert_array_equal(pairs.obs[:2], obs)
    raw = []
    for _ in range(hours):
        action = policy(obs)
        raw.append(action)
        obs = env.step(action).obs
    raw_actions = np.concatenate(raw)
    np.testing.assert_allclose(pairs.action[:, 0], np.clip(raw_actions, -0.5, 0.5), atol=1e-7)
    assert np.abs(pairs.action).max() <= 0.5


def test_gail_is_registered_and_trains_on_its_reward() -> None:
    assert ALGORITHMS["gail"].config is GAILConfig
    result = train(TINY)
    learning = result.history[1:]
    assert [r["updates"] for r in result.history] == [
        0,
        12,
        24,
        36,
    ]  # 2 rollouts × 2 epochs × 3 steps
    for record in learning:
        assert np.isfinite(record["losses/discriminator"])
        assert np.isfinite(record["charts/test_cost/sigma_weighted"])


def test_gail_export_composes_and_serves(tmp_path: Path) -> None:
    result = train(dataclasses.replace(TINY, episodes=4))
    bundle = export(result, tmp_path / "models" / "gail", name="gail", version="t.1")
    manifest = read_manifest(bundle)
    assert [m.algorithm for m in manifest.members] == ["gail", "gail"]
    assert manifest.training["algorithm"] == "gail"
    spec = tmp_path / "spec.json"
    spec.write_text(
        json.dumps({"name": "mixed", "version": "t.1", "sources": [{"bundle": str(bundle)}]})
    )
    composed = compose(spec, tmp_path / "models" / "mixed")
    obs = VecBatteryEnv([1, 2, 3], "test").reset()
    answers = []
    for path in (bundle, composed):
        runtime = EnsembleRuntime(path)
        runtime.load()
        answer = runtime.predict(obs, "mean", None).aggregate.action
        assert answer.shape == (3, 1) and np.all(np.abs(answer) <= 0.5)
        answers.append(answer)
    np.testing.assert_allclose(answers[0], answers[1], atol=1e-6)


def test_gail_checkpoint_exports_and_resumes(tmp_path: Path) -> None:
    assert_resume_is_bit_exact(TINY, tmp_path, train)
    again = result_from_checkpoint(tmp_path / CHECKPOINT_NAME)
    assert again.config == TINY


def test_config_rejects_bad_discriminator_settings() -> None:
    with pytest.raises(ValueError, match="discriminator_epochs"):
        dataclasses.replace(TINY, discriminator_epochs=0)
    with pytest.raises(ValueError, match="buildings"):
        dataclasses.replace(TINY, buildings=(6,))
