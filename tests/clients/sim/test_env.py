"""The Gymnasium BatteryEnv: env_checker, identity with VecBatteryEnv, episode end, rewards."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from clients.sim.costs import RewardNormalizer
from clients.sim.env import BatteryEnv
from clients.sim.vec_env import VecBatteryEnv


def test_passes_gymnasium_env_checker() -> None:
    env = BatteryEnv(6, "train")
    with warnings.catch_warnings():
        # The checker only warns that it cannot try render modes without a registered spec.
        warnings.filterwarnings("ignore", message=".*render modes.*")
        check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (28,) and env.observation_space.dtype == np.float32
    assert env.action_space.low.tolist() == [-1.0] and env.action_space.high.tolist() == [1.0]


def test_identical_to_the_vectorised_env() -> None:
    steps = 700
    actions = np.random.default_rng(11).uniform(-1, 1, steps).astype(np.float32)
    single = BatteryEnv(13, "test")
    obs, info = single.reset(seed=0)
    vec = VecBatteryEnv([13], "test")
    np.testing.assert_array_equal(obs, vec.reset()[0])
    assert info["row"] == 3673
    for action in actions:
        obs, reward, terminated, truncated, info = single.step(np.array([action]))
        step = vec.step(np.array([action]))
        np.testing.assert_array_equal(obs, step.obs[0])
        assert info["reward_price"] == step.reward_price[0]
        assert reward == pytest.approx(0.5 * (step.reward_price[0] + step.reward_emission[0]))
        assert not terminated and not truncated
    vec_costs = vec.costs()
    assert single.costs()["score"] == pytest.approx(float(vec_costs.score[0]))


def test_episode_is_truncated_at_the_end_of_the_split() -> None:
    env = BatteryEnv(2, "train")
    env.reset()
    for step in range(env.episode_length):
        _, _, terminated, truncated, info = env.step(np.zeros(1, dtype=np.float32))
        assert not terminated
        assert truncated == (step == env.episode_length - 1)
    assert info["row"] == 3672
    assert env.costs()["score"] == pytest.approx(1.0)


def test_reward_normalizer_is_applied() -> None:
    normalizer = RewardNormalizer(0.1, 0.2, 0.05, 0.5, scale=3.0)
    env = BatteryEnv(2, "train", reward_normalizer=normalizer)
    env.reset()
    _, reward, _, _, info = env.step(np.array([0.4], dtype=np.float32))
    expected = normalizer(info["reward_price"], info["reward_emission"])
    assert reward == pytest.approx(float(expected))
