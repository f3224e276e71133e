"""Zero-shot evaluation: strategies share one simulator pass and match single-policy scoring."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from clients.sim.baselines import POLICIES
from clients.sim.vec_env import VecBatteryEnv
from trainer.config import SACConfig
from trainer.evaluation import (
    bundle_members_fn,
    evaluate_ensemble,
    evaluate_policy,
)
from trainer.export import export_bundle
from trainer.networks import StackedActor, ensemble_members_fn


def _copies_of(policy, members: int, sigma: np.ndarray | None = None):  # type: ignore[no-untyped-def]
    """An ensemble whose members all play ``policy`` (with per-member σ if given)."""

    def members_fn(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        action = np.asarray(policy(obs), np.float64).reshape(len(obs), 1, 1)
        actions = np.repeat(action, members, axis=1)
        spread = None if sigma is None else np.broadcast_to(sigma, actions.shape).copy()
        return actions, spread

    return members_fn


def test_identical_members_score_like_the_single_policy_under_every_strategy() -> None:
    buildings = (6, 11)
    sigma = np.array([0.1, 0.5, 0.9]).reshape(1, 3, 1)
    expected, per_building = evaluate_policy(POLICIES["rbc_tou"], buildings)
    result = evaluate_ensemble(_copies_of(POLICIES["rbc_tou"], 3, sigma), buildings)
    for strategy in ("sigma_weighted", "mean", "min_sigma"):
        assert result.scores[strategy] == pytest.approx(expected, rel=1e-12)
        assert result.building_scores[strategy] == pytest.approx(per_building, rel=1e-12)
    assert result.action_std == pytest.approx(0.0, abs=1e-12)
    # σ's coefficient of variation over (0.1, 0.5, 0.9): population std 0.3266 / mean 0.5
    assert result.sigma_cv == pytest.approx(np.std([0.1, 0.5, 0.9]) / 0.5, rel=1e-9)


def test_strategies_differ_when_members_disagree() -> None:
    def disagreeing(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        actions = np.tile(np.array([0.4, -0.4, 0.1]).reshape(1, 3, 1), (len(obs), 1, 1))
        sigma = np.tile(np.array([0.1, 0.2, 0.3]).reshape(1, 3, 1), (len(obs), 1, 1))
        return actions, sigma

    result = evaluate_ensemble(disagreeing, (6,))
    # Hand-computed combined actions: min-σ plays member 0; mean (0.4 − 0.4 + 0.1) / 3; σ-weighted
    # (0.4/0.1 − 0.4/0.2 + 0.1/0.3) / (1/0.1 + 1/0.2 + 1/0.3) = (7/3) / (55/3) = 7/55.
    combined = {"min_sigma": 0.4, "mean": 0.1 / 3, "sigma_weighted": 7 / 55}
    for strategy, action in combined.items():
        expected, _ = evaluate_policy(lambda obs, a=action: np.full(len(obs), a), (6,))
        assert result.scores[strategy] == pytest.approx(expected, rel=1e-9), strategy
    assert result.action_std == pytest.approx(np.std([0.4, -0.4, 0.1]), rel=1e-9)


def test_exported_bundle_evaluates_like_the_torch_actors(tmp_path: Path) -> None:
    torch.manual_seed(0)
    actor = StackedActor(2, 28, 1, (16,), 0.5)
    env = VecBatteryEnv((1,), "train")
    obs = env.reset()
    actor.normalize.load_statistics(obs[0], np.abs(obs[0]) + 1.0, np.ones(28, np.float32))
    out = export_bundle(
        actor,
        tmp_path / "b",
        name="b",
        version="1",
        config=SACConfig(members=2),
        observation_names=env.observation_names,
        observation_units=env.observation_units,
    )
    from_torch = evaluate_ensemble(ensemble_members_fn(actor), (6,), max_steps=300)
    from_onnx = evaluate_ensemble(bundle_members_fn(out), (6,), max_steps=300)
    for strategy, value in from_torch.scores.items():
        assert from_onnx.scores[strategy] == pytest.approx(value, abs=1e-5)
