"""SAC ensemble trainer: stacked networks, losses, buffer, a short real training run, and resume."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from bundles.stacked import LOG_STD_MAX, LOG_STD_MIN
from clients.sim.splits import sources
from clients.sim.vec_env import SOC_INDEX
from tests.trainer_checks import (
    assert_resume_is_bit_exact,
    assert_same_weights,
    random_batch,
    untimed,
)
from trainer.algorithms import train
from trainer.checkpoint import CHECKPOINT_NAME, save_checkpoint
from trainer.config import SACConfig, config_from_dict
from trainer.networks import StackedActor, StackedLinear
from trainer.replay import ReplayBuffer
from trainer.sac import (
    SACLearner,
    SACTrainer,
    TwinQCritic,
    actor_from_checkpoint,
    cosine_learning_rate,
    diversity_embeddings,
)

TINY = SACConfig(
    members=2,
    diversity_lambda=0.4,
    episodes=12,
    exploration_episodes=4,
    hidden_sizes=(32, 32),
    critic_hidden_sizes=(32, 32),
    batch_size=32,
    buffer_size=4096,
    updates_per_step=1.0,
    max_pass_steps=60,
)
"""Two members, 2 exploration passes and 4 learning passes of 60 hours: 240 gradient updates."""


def test_stacked_linear_equals_one_linear_per_member() -> None:
    torch.manual_seed(0)
    layer = StackedLinear(3, 5, 4)
    x = torch.randn(3, 7, 5)
    expected = torch.stack([x[n] @ layer.weight[n] + layer.bias[n] for n in range(3)])
    torch.testing.assert_close(layer(x), expected)
    shared = torch.randn(7, 5)  # a 2-D input is seen by every member
    torch.testing.assert_close(layer(shared), layer(shared.expand(3, 7, 5)))


def test_actor_shapes_bounds_and_log_prob() -> None:
    torch.manual_seed(0)
    actor = StackedActor(4, 28, 1, (16, 16), action_scale=0.5)
    obs = torch.randn(4, 9, 28) * 3.0
    mean, log_std = actor(obs)
    assert mean.shape == log_std.shape == (4, 9, 1)
    assert torch.all(log_std >= LOG_STD_MIN) and torch.all(log_std <= LOG_STD_MAX)
    action, log_prob, deterministic = actor.get_action(obs)
    assert action.abs().max() <= 0.5 and deterministic.abs().max() <= 0.5
    assert log_prob.shape == (4, 9, 1)
    # Recover the pre-tanh sample and compare with torch.distributions plus the change of variables.
    x = torch.atanh((action / 0.5).clamp(-1 + 1e-6, 1 - 1e-6))
    reference = torch.distributions.Normal(mean, log_std.exp()).log_prob(x) - torch.log(
        0.5 * (1 - torch.tanh(x) ** 2) + 1e-6
    )
    torch.testing.assert_close(log_prob, reference.sum(-1, keepdim=True), rtol=1e-3, atol=1e-3)
    act, sigma = actor.act(obs)
    torch.testing.assert_close(act, deterministic)
    torch.testing.assert_close(sigma, log_std.exp())


def test_ignored_observations_do_not_reach_the_actor() -> None:
    actor = StackedActor(2, 28, 1, (16,), 0.5)
    actor.normalize.obs_mask[0] = 0.0
    obs = torch.randn(5, 28)
    changed = obs.clone()
    changed[:, 0] += 100.0
    torch.testing.assert_close(actor.act(obs)[0], actor.act(changed)[0])


def test_feasible_only_embeddings_clip_to_what_the_battery_can_do() -> None:
    torch.manual_seed(0)
    actor = StackedActor(3, 28, 1, (16,), 0.5)
    with torch.no_grad():
        actor.fc_mean.bias.fill_(5.0)  # every member charges at the full 0.5
    states = torch.randn(4, 28)
    states[:, SOC_INDEX] = torch.tensor([0.0, 0.3, 0.6, 0.9])
    plain = diversity_embeddings(actor, states)
    clipped = diversity_embeddings(actor, states, feasible_only=True)
    assert torch.all(plain > 0.49)
    # Room left to charge is 1 − SoC: the last two states cannot take 0.5, so members look alike.
    torch.testing.assert_close(clipped[:, 2:], torch.tensor([[0.4, 0.1]] * 3))
    torch.testing.assert_close(clipped[:, :2], plain[:, :2])
    clipped[:, 2:].sum().backward()  # no diversity gradient where the actions have the same effect
    assert actor.fc_mean.weight.grad is not None
    assert torch.count_nonzero(actor.fc_mean.weight.grad) == 0


def test_config_from_old_checkpoints_has_no_clip() -> None:
    values = dataclasses.asdict(TINY)
    del values["dvd_feasible_only"]
    assert config_from_dict(SACConfig, values).dvd_feasible_only is False


def test_critic_returns_twin_q_values() -> None:
    critic = TwinQCritic(28, 1, (16, 16))
    q = critic(torch.randn(10, 28), torch.rand(10, 1))
    assert q.shape == (2, 10)
    assert not torch.equal(q[0], q[1])  # independently initialised twins


def test_updates_change_actors_and_lower_critic_loss_on_a_fixed_batch() -> None:
    torch.manual_seed(0)
    learner = SACLearner(dataclasses.replace(TINY, diversity_lambda=0.4), 28, 1)
    batch = random_batch(2, 64)
    states = torch.randn(20, 28)
    before = [p.detach().clone() for p in learner.actor.parameters()]
    losses = [learner.update(batch, states, 1e-3)["losses/critic"] for _ in range(200)]
    assert np.mean(losses[-20:]) < 0.5 * np.mean(losses[:20])
    assert all(
        not torch.equal(b, a) for b, a in zip(before, learner.actor.parameters(), strict=True)
    )


def test_lambda_zero_ignores_the_diversity_states() -> None:
    def step(lam: float, states_seed: int) -> list[torch.Tensor]:
        torch.manual_seed(0)
        learner = SACLearner(dataclasses.replace(TINY, diversity_lambda=lam), 28, 1)
        torch.manual_seed(1)
        info = learner.update(
            random_batch(2, 16),
            torch.randn(20, 28, generator=torch.Generator().manual_seed(states_seed)),
            1e-3,
        )
        assert (info["losses/diversity"] == 0.0) == (lam == 0.0)
        return [p.detach().clone() for p in learner.actor.parameters()]

    for a, b in zip(step(0.0, 1), step(0.0, 2), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert any(not torch.equal(a, b) for a, b in zip(step(0.4, 1), step(0.4, 2), strict=True))


def test_replay_buffer_wraps_around_and_round_trips() -> None:
    buf = ReplayBuffer(5, 2, 1)
    for i in range(3):
        rows = np.full((2, 2), i, np.float32)
        buf.add(rows, rows[:, :1], np.full(2, i), np.full(2, -i), rows + 1)
    assert buf.size == 5 and buf.pos == 1
    np.testing.assert_array_equal(buf.obs[:, 0], [2, 0, 1, 1, 2])  # rows 4, 0 took the third add
    copy = ReplayBuffer(5, 2, 1)
    copy.load_state_dict(buf.state_dict())
    np.testing.assert_array_equal(copy.reward_emission, buf.reward_emission)
    assert (copy.pos, copy.size) == (buf.pos, buf.size)


def test_cosine_learning_rate_endpoints() -> None:
    assert cosine_learning_rate(0, 100, 3e-4, 3e-5) == pytest.approx(3e-4)
    assert cosine_learning_rate(50, 100, 3e-4, 3e-5) == pytest.approx(0.5 * (3e-4 + 3e-5))
    assert cosine_learning_rate(100, 100, 3e-4, 3e-5) == pytest.approx(3e-5)
    assert cosine_learning_rate(500, 100, 3e-4, 3e-5) == pytest.approx(3e-5)


def test_config_counts_episodes_as_the_paper() -> None:
    assert (SACConfig(members=4).exploration_passes, SACConfig(members=4).total_passes) == (2, 30)
    assert (SACConfig(members=1, diversity_lambda=0.0).total_passes) == 120
    with pytest.raises(ValueError, match="fold"):
        SACConfig(fold=4)
    with pytest.raises(ValueError, match="DvD"):
        SACConfig(members=1, diversity_lambda=0.4)
    assert (
        config_from_dict(SACConfig, dataclasses.asdict(TINY) | {"hidden_sizes": [32, 32]}) == TINY
    )


def test_short_training_run_learns_and_logs_namespaced_keys() -> None:
    result = train(TINY)
    history = result.history
    assert [r["episodes"] for r in history] == [2, 4, 6, 8, 10, 12]
    assert history[-1]["updates"] == 4 * 60  # 4 learning passes of 60 decisions, 1 update each
    assert "charts/test_cost/sigma_weighted" not in history[0]
    for key in (
        "charts/test_cost/sigma_weighted",
        "charts/test_cost/mean",
        "charts/test_cost/min_sigma",
        "charts/train_cost",
        "losses/critic",
        "losses/actor",
        "losses/diversity",
        "charts/action_std",
    ):
        assert math.isfinite(history[-1][key]), key
    assert history[-1]["losses/critic"] < history[2]["losses/critic"]


def test_every_evaluation_also_scores_the_ensemble_on_its_own_training_data(
    tmp_path: Path,
) -> None:
    """Paper 000's Figure 4: the exported ensemble, run noise-free on the 5 source buildings'
    training split, scores what the history logged for that pass."""
    from trainer import algorithms
    from trainer.evaluation import SOURCE_COST_PREFIX, bundle_members_fn, evaluate_ensemble

    result = train(TINY)
    tested = [r for r in result.history if "charts/test_cost/mean" in r]
    assert tested and all(SOURCE_COST_PREFIX + "sigma_weighted" in r for r in tested)
    assert not any(k.startswith(SOURCE_COST_PREFIX) for k in result.history[0])  # exploring
    algorithms.export(result, tmp_path / "bundle", name="tiny", version="1")
    again = evaluate_ensemble(
        bundle_members_fn(tmp_path / "bundle"),
        sources(TINY.fold),
        split="train",
        strategies=("sigma_weighted", "mean", "min_sigma"),
        max_steps=TINY.max_pass_steps,
    )
    for strategy, score in again.scores.items():
        assert result.history[-1][SOURCE_COST_PREFIX + strategy] == pytest.approx(score, abs=1e-6)
    # The training data are not the test: the two costs differ.
    assert (
        result.history[-1][SOURCE_COST_PREFIX + "mean"]
        != result.history[-1]["charts/test_cost/mean"]
    )


def test_resume_from_checkpoint_continues_identically(tmp_path: Path) -> None:
    assert_resume_is_bit_exact(TINY, tmp_path, train, kill_after_pass=3)


OLD_LAYOUT = {
    "config",
    "learner",
    "buffer",
    "rewards",
    "torch_rng",
    "numpy_rng",
    "passes_done",
    "updates",
    "env_steps",
    "update_credit",
    "history",
}
"""The entries of a SAC checkpoint written before ``SACTrainer`` was a ``MemberTrainer``."""


def test_a_checkpoint_of_the_old_layout_resumes_identically(tmp_path: Path) -> None:
    # 0.3 updates an hour leave a fractional update credit in the checkpoint after a pass.
    config = dataclasses.replace(TINY, episodes=8, max_pass_steps=24, updates_per_step=0.3)
    reference = train(config)
    trainer = SACTrainer(config)
    for _ in range(3):  # 2 exploration passes, 1 learning pass
        trainer.run_pass()
    state = trainer.state_dict()
    assert state["algorithm"] == "sac" and 0.0 < state["extra"]["update_credit"] < 1.0
    # Nor had it the domain-randomisation RNG (unused when, as here, the domain is not randomised).
    new_entries = ("algorithm", "extra", "domain_rng")
    old = {k: v for k, v in state.items() if k not in new_entries} | state["extra"]
    assert set(old) == OLD_LAYOUT
    save_checkpoint(old, tmp_path / CHECKPOINT_NAME)

    _, actor, history = actor_from_checkpoint(tmp_path / CHECKPOINT_NAME)  # chorus export
    assert len(history) == 3
    assert_same_weights(actor, trainer.learner.actor)

    resumed = train(config, tmp_path)
    assert untimed(resumed.history) == untimed(reference.history)
    assert resumed.history[-1]["updates"] == reference.history[-1]["updates"] > 0
    assert_same_weights(resumed.actor, reference.actor)
