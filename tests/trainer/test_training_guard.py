"""Training behind the discharge guard (``discharge_guard`` on every member config): the guard is
part of the environment, so the battery gets the guarded action, the replay keeps the members' own,
the per-pass test and source evaluation score the guarded ensemble, and runs resume bit for bit."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bundles.aggregation import aggregate
from clients.guard import discharge_guard
from clients.sim.baselines import CAPACITY_KWH
from clients.sim.vec_env import LOAD_INDEX, PV_INDEX, SOC_INDEX, VecBatteryEnv
from tests.trainer_checks import TINY_MEMBER_RUNS, TINY_SAC, assert_resume_is_bit_exact
from trainer import sac
from trainer.config import DDPGConfig, PPOConfig, SACConfig
from trainer.evaluation import evaluate_ensemble, evaluate_policy
from trainer.members import training_buildings
from trainer.train_cli import add_config_options, config_kwargs

HOURS = 24


@pytest.mark.parametrize("config_cls", [SACConfig, DDPGConfig, PPOConfig])
def test_configs_take_a_finite_share_or_none(config_cls: type) -> None:
    assert config_cls().discharge_guard is None  # off by default: training as before
    assert config_cls(discharge_guard=0.0).discharge_guard == 0.0
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="discharge_guard must be a finite share >= 0"):
            config_cls(discharge_guard=bad)


def test_the_cli_takes_the_share_and_leaves_it_off_when_not_given() -> None:
    parser = argparse.ArgumentParser()
    add_config_options(parser, SACConfig)
    given = config_kwargs(parser.parse_args(["--discharge-guard", "1.0"]), SACConfig)
    assert SACConfig(**given).discharge_guard == 1.0
    assert SACConfig(**config_kwargs(parser.parse_args([]), SACConfig)).discharge_guard is None
    with pytest.raises(SystemExit):
        parser.parse_args(["--discharge-guard", "lots"])


def test_the_battery_gets_the_guarded_action_and_the_replay_the_members_own() -> None:
    config = dataclasses.replace(TINY_SAC, discharge_guard=0.5)
    trainer = sac.SACTrainer(config)
    trainer.run_pass()  # an exploration pass: uniform actions in [-c_a, c_a]
    n = trainer.buffer.size
    assert n == HOURS * trainer.env.num_envs
    obs, action = trainer.buffer.obs[:n], trainer.buffer.action[:n]
    next_obs = trainer.buffer.next_obs[:n]
    assert action.min() < -0.4  # c_a = 0.5: the members' own discharges are kept, unguarded

    # The same hours replayed through a plain env, guarding by hand: the same next observations.
    env = VecBatteryEnv(training_buildings(config), "train", copies=config.members)
    first = env.reset()
    e = env.num_envs
    np.testing.assert_array_equal(first, obs[:e])
    guarded_any = False
    for t in range(HOURS):
        rows = slice(t * e, (t + 1) * e)
        raw = action[rows]
        # Hand-computed bound: at most half the observed shortfall max(d - g, 0), in capacities.
        row_obs = obs[rows].astype(np.float64)
        shortfall = np.maximum(row_obs[:, LOAD_INDEX] - row_obs[:, PV_INDEX], 0.0)
        expected = np.maximum(raw[:, 0], -0.5 * shortfall / CAPACITY_KWH)
        sent = discharge_guard(raw, obs[rows], 0.5)
        np.testing.assert_allclose(sent[:, 0], expected, rtol=1e-12)
        guarded_any |= bool(np.any(sent[:, 0] > raw[:, 0]))
        np.testing.assert_array_equal(env.step(sent).obs, next_obs[rows])
    assert guarded_any


@pytest.mark.parametrize(("train", "config"), TINY_MEMBER_RUNS)
def test_every_member_trainer_trains_behind_the_guard_and_resumes(
    train: Callable[..., Any], config: Any, tmp_path: Path
) -> None:
    guarded = dataclasses.replace(config, discharge_guard=0.0)
    first_pass = [train(c).history[0]["charts/train_cost"] for c in (guarded, config)]
    assert first_pass[0] != first_pass[1]  # the same random actions; no discharge gets through
    assert_resume_is_bit_exact(guarded, tmp_path, train, kill_after_pass=2)


def _charge_then_discharge(obs: np.ndarray) -> tuple[np.ndarray, None]:
    """Two deterministic members: full charge while the battery is below half, else discharge."""
    low = obs[:, SOC_INDEX] < 0.5
    action = np.where(low, 1.0, -1.0)[:, None, None]
    return np.concatenate([action, 0.5 * action], axis=1), None


def test_the_evaluation_scores_the_guarded_ensemble() -> None:
    buildings, share = (2, 7), 1.0

    def guarded_mean(obs: np.ndarray) -> np.ndarray:
        actions, _ = _charge_then_discharge(obs)
        return discharge_guard(aggregate("mean", actions, None).action, obs, share)

    plain = evaluate_ensemble(_charge_then_discharge, buildings, "test", ("mean",))
    behind = evaluate_ensemble(
        _charge_then_discharge, buildings, "test", ("mean",), discharge_guard=share
    )
    score, per_building = evaluate_policy(guarded_mean, buildings, "test")
    assert behind.scores["mean"] == score and behind.building_scores["mean"] == per_building
    assert behind.scores["mean"] != plain.scores["mean"]


def test_the_trainer_tests_and_scores_its_sources_behind_its_guard() -> None:
    trainer = sac.SACTrainer(dataclasses.replace(TINY_SAC, discharge_guard=1.0))
    for split in ("test", "train"):
        expected = evaluate_ensemble(
            trainer.learner.members_fn(),
            trainer.evaluation_buildings(split),
            split,
            trainer.test_strategies,
            max_steps=TINY_SAC.max_pass_steps,
            discharge_guard=1.0,
        )
        assert trainer.evaluate(split).scores == expected.scores
