"""research.seed001.citylearn_ensemble: seed 001's shared modes on CityLearn, tiny budgets.

Which member acts in which pass (AP), that the aggregate acts (Online), that the one memory holds
every building's transitions and every member samples from all of it, and that the trainer's test
is ``evaluate_ensemble``'s cost for the same actors.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from clients.sim.splits import sources, targets
from research.seed001.citylearn_ensemble import (
    ACTION_BOUNDS,
    DENSITY_RADIUS_SCALED,
    SharedMemoryTrainer,
    member_train_costs,
)
from trainer.action_ensemble import aggregate_actions, shared_action
from trainer.config import DDPGConfig
from trainer.deterministic import DeterministicTrainer
from trainer.evaluation import evaluate_ensemble
from trainer.member_specs import MemberSpec
from trainer.members import run_training

HOURS = 24
"""Hours per pass and per test."""
OBSERVATION_HOURS = 8
"""Random hours at the start of the first pass."""
BUILDINGS = len(sources(1))

FROZEN = MemberSpec(actor_learning_rate=1e-12, batch_size=16, hidden_sizes=(16, 16))
"""An actor that practically does not move, so the actions it took can be recomputed."""

SPECS = [
    FROZEN,
    dataclasses.replace(FROZEN, hidden_sizes=(8, 8), gamma=0.98),
    dataclasses.replace(FROZEN, hidden_sizes=(12, 16), reward_scale=1.0, batch_size=8),
]


def tiny(passes: int = 3) -> DDPGConfig:
    """``passes`` passes of HOURS hours, no exploration noise."""
    return DDPGConfig(
        members=len(SPECS),
        episodes=passes * len(SPECS),
        observation_steps=OBSERVATION_HOURS,
        hidden_sizes=(16, 16),
        critic_hidden_sizes=(16, 16),
        batch_size=16,
        buffer_size=10_000,
        ou_sigma=0.0,
        max_pass_steps=HOURS,
    )


def trained(mode: str, strategy: str = "mean", passes: int = 3) -> SharedMemoryTrainer:
    trainer = SharedMemoryTrainer(tiny(passes), SPECS, mode, strategy)
    run_training(trainer, None, None)
    return trainer


def acted(trainer: SharedMemoryTrainer, pass_index: int) -> tuple[np.ndarray, np.ndarray]:
    """Observations ``[H, 5, F]`` and actions ``[H, 5]`` of one pass after the random hours."""
    first = OBSERVATION_HOURS if pass_index == 0 else 0
    hours = slice((pass_index * HOURS + first) * BUILDINGS, (pass_index + 1) * HOURS * BUILDINGS)
    buf = trainer.buffer
    obs = buf.obs[hours].reshape(-1, BUILDINGS, buf.obs.shape[1])
    return obs, buf.action[hours].reshape(-1, BUILDINGS)


def proposals(trainer: SharedMemoryTrainer, obs: np.ndarray) -> np.ndarray:
    """Every member's action ``[B, N, 1]`` for ``obs [B, F]``."""
    actions, _ = trainer.learner.members_fn()(obs)
    return actions


def test_shared_action_is_member_episode_mod_n_or_the_aggregate() -> None:
    actions = np.arange(12, dtype=np.float64).reshape(2, 3, 2)  # [E, N, D]
    for episode in range(5):
        chosen = shared_action(actions, "alternately_persistent", episode, lambda p: p[:, 0])
        np.testing.assert_array_equal(chosen, actions[:, episode % 3])
    online = shared_action(actions, "online", 7, lambda p: p.mean(1))
    np.testing.assert_array_equal(online, actions.mean(1))
    with pytest.raises(ValueError, match="not a shared-memory mode"):
        shared_action(actions, "independent", 0, lambda p: p[:, 0])


def test_alternately_persistent_acts_with_member_pass_mod_n_in_every_building() -> None:
    trainer = trained("alternately_persistent", passes=4)
    c_a = trainer.config.action_scale
    for pass_index in range(4):
        obs, actions = acted(trainer, pass_index)
        member = pass_index % len(SPECS)
        flat = obs.reshape(-1, obs.shape[-1])
        expected = np.clip(proposals(trainer, flat)[:, member, 0], -c_a, c_a)
        np.testing.assert_allclose(actions.reshape(-1), expected, atol=1e-5)
        others = [m for m in range(len(SPECS)) if m != member]
        for other in others:  # and not another member
            assert not np.allclose(proposals(trainer, flat)[:, other, 0], expected, atol=1e-5)


@pytest.mark.parametrize("strategy", ["mean", "data_center", "density"])
def test_online_acts_with_the_aggregate(strategy: str) -> None:
    trainer = trained("online", strategy, passes=2)
    c_a = trainer.config.action_scale
    for pass_index in range(2):
        obs, actions = acted(trainer, pass_index)
        flat = obs.reshape(-1, obs.shape[-1])
        combined = aggregate_actions(
            proposals(trainer, flat).astype(np.float64),
            strategy,
            ACTION_BOUNDS,
            DENSITY_RADIUS_SCALED,
        )
        np.testing.assert_allclose(
            actions.reshape(-1), np.clip(combined[:, 0], -c_a, c_a), atol=1e-5
        )


def test_the_shared_memory_holds_every_building_and_every_member_samples_all_of_it() -> None:
    trainer = trained("alternately_persistent", passes=3)
    buf = trainer.buffer
    assert trainer.env.num_envs == BUILDINGS  # one copy of the buildings, not one per member
    assert buf.size == 3 * HOURS * BUILDINGS  # every pass (every acting member), every building
    # Row hour·5 + b is building b's: each building's own observation at the same hour differs.
    obs = buf.obs[: buf.size].reshape(-1, BUILDINGS, buf.obs.shape[1])
    assert all(not np.array_equal(obs[:, 0], obs[:, b]) for b in range(1, BUILDINGS))
    rows = np.concatenate([trainer.sample_rows() for _ in range(200)], axis=1)
    assert rows.shape[0] == len(SPECS)
    for member_rows in rows:
        assert set(np.unique(member_rows % BUILDINGS)) == set(range(BUILDINGS))
        passes = np.unique(member_rows // (HOURS * BUILDINGS))
        assert set(passes) == {0, 1, 2}  # the transitions of every member's pass


def test_the_test_is_evaluate_ensemble_for_the_same_actors() -> None:
    trainer = trained("alternately_persistent", passes=1)
    expected = evaluate_ensemble(
        trainer.learner.members_fn(),
        targets(1),
        "test",
        ("mean", "data_center", "density"),
        max_steps=HOURS,
    )
    record = trainer.history[-1]
    for strategy, cost in expected.scores.items():
        assert record[f"charts/test_cost/{strategy}"] == pytest.approx(cost, abs=1e-12)
    assert trainer.evaluate().scores == expected.scores


def test_member_train_costs_score_each_member_alone_on_the_source_train_split() -> None:
    trainer = trained("online", "mean", passes=1)
    costs = member_train_costs(trainer, HOURS)
    members = trainer.learner.members_fn()
    for m, cost in enumerate(costs):
        alone = evaluate_ensemble(
            lambda obs, m=m: (members(obs)[0][:, m : m + 1], None),
            sources(1),
            "train",
            ("mean",),
            HOURS,
        )
        assert cost == alone.scores["mean"]
    assert len(set(costs)) == len(SPECS)  # members differ


def test_the_mode_and_strategy_are_checked() -> None:
    with pytest.raises(ValueError, match="mode"):
        SharedMemoryTrainer(tiny(), SPECS, "independent")
    with pytest.raises(ValueError, match="strategy"):
        SharedMemoryTrainer(tiny(), SPECS, "online", "sigma_weighted")


def test_independent_members_with_specs_keep_their_own_copies_and_rows() -> None:
    """The grid's mode: ``DeterministicTrainer`` with specs, one building copy per member."""
    trainer = DeterministicTrainer(tiny(passes=1), SPECS)
    run_training(trainer, None, None)
    assert trainer.env.num_envs == BUILDINGS * len(SPECS)
    assert trainer.batch_size == max(s.batch_size for s in SPECS)
    assert len(trainer.history[-1]["charts/train_cost_members"]) == len(SPECS)
    rows = trainer.sample_rows()
    own = np.broadcast_to(np.arange(len(SPECS))[:, None], rows.shape)
    np.testing.assert_array_equal(rows % len(SPECS), own)  # member n's rows are ≡ n (mod N)
