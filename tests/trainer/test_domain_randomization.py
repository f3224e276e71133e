"""Domain randomisation: the env's per-episode load/PV factors, the configs' ranges and the
trainers' per-pass draws (resumable, and off by default so runs without it are unchanged)."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.sim.citylearn_data import load_building
from clients.sim.costs import hourly_costs
from clients.sim.splits import SPLITS
from clients.sim.vec_env import LOAD_INDEX, PV_INDEX, VecBatteryEnv
from tests import trainer_checks
from tests.trainer_checks import assert_resume_is_bit_exact
from trainer import sac
from trainer.config import DDPGConfig, PPOConfig, SACConfig
from trainer.train_cli import add_config_options, config_kwargs

STEPS = 30


def _rollout(env: VecBatteryEnv, actions: np.ndarray, **factors: np.ndarray) -> list[np.ndarray]:
    out = [env.reset(**factors)]
    for action in actions:
        step = env.step(action)
        out += [step.obs, step.reward_price, step.reward_emission]
    costs = env.costs()
    return [*out, costs.price_cost, costs.noop_price_cost, costs.noop_emission_cost]


def test_factors_of_one_are_the_data_as_recorded_bit_for_bit() -> None:
    env = VecBatteryEnv([2, 7], "train", copies=2)
    actions = np.random.default_rng(0).uniform(-1, 1, (STEPS, env.num_envs))
    plain = _rollout(env, actions)
    ones = np.ones(env.num_envs)
    scaled = _rollout(env, actions, load_scale=ones, pv_scale=ones)
    for a, b in zip(plain, scaled, strict=True):
        np.testing.assert_array_equal(a, b)
    assert env.domain_scales is not None
    env.reset()
    assert env.domain_scales is None


def test_factors_scale_observations_and_the_no_battery_costs_per_environment() -> None:
    env = VecBatteryEnv([7], "train", copies=2)
    load_scale, pv_scale = np.array([2.0, 0.5]), np.array([0.0, 3.0])
    obs = [env.reset(load_scale=load_scale, pv_scale=pv_scale)]
    for _ in range(STEPS):
        obs.append(env.step(np.zeros(2)).obs)
    data = load_building(7)
    rows = slice(SPLITS["train"].start, SPLITS["train"].start + STEPS + 1)
    load = data.non_shiftable_load_kwh[rows].astype(np.float64)
    pv = data.solar_generation_kwh[rows].astype(np.float64)
    observed = np.array(obs)  # [T, E, 28]
    for e in range(2):
        np.testing.assert_allclose(observed[:, e, LOAD_INDEX], load * load_scale[e], rtol=1e-6)
        np.testing.assert_allclose(observed[:, e, PV_INDEX], pv * pv_scale[e], rtol=1e-6)
        noop_net = load * load_scale[e] - pv * pv_scale[e]
        price, emission = hourly_costs(
            noop_net, data.electricity_pricing[rows], data.carbon_intensity[rows]
        )
        costs = env.costs()
        assert costs.noop_price_cost[e] == pytest.approx(price.sum(), rel=1e-12)
        assert costs.noop_emission_cost[e] == pytest.approx(emission.sum(), rel=1e-12)
        # With the battery idle the policy pays exactly the no-battery cost of the scaled home.
        assert costs.price_cost[e] == pytest.approx(price.sum(), rel=1e-12)
    # The factors last one episode: a plain reset is the data as recorded again.
    assert np.all(env.reset()[:, LOAD_INDEX] == data.non_shiftable_load_kwh[rows][0])


@pytest.mark.parametrize(
    ("factors", "message"),
    [
        ({"load_scale": np.ones(3)}, r"load_scale must have shape \(2,\)"),
        ({"pv_scale": np.array([1.0, -0.1])}, "pv_scale factors must be finite and >= 0"),
        ({"load_scale": np.array([1.0, np.nan])}, "load_scale factors must be finite"),
    ],
)
def test_bad_factors_are_refused(factors: dict[str, np.ndarray], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        VecBatteryEnv([1], "train", copies=2).reset(**factors)


@pytest.mark.parametrize("config_cls", [SACConfig, DDPGConfig, PPOConfig])
@pytest.mark.parametrize("bad", [(0.0, 1.0), (2.0, 1.0), (1.0, float("inf")), (1.0,)])
def test_configs_refuse_bad_ranges(config_cls: type, bad: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="load_scale_range must be"):
        config_cls(load_scale_range=bad)
    assert not config_cls().randomizes_domain
    assert config_cls(pv_scale_range=(0.5, 2.0)).randomizes_domain


def test_the_cli_takes_a_range_as_two_numbers() -> None:
    parser = argparse.ArgumentParser()
    add_config_options(parser, SACConfig)
    args = parser.parse_args(["--load-scale-range", "0.5", "2", "--pv-scale-range", "0.5", "2"])
    config = SACConfig(**config_kwargs(args, SACConfig))
    assert config.load_scale_range == (0.5, 2.0) and config.pv_scale_range == (0.5, 2.0)
    with pytest.raises(SystemExit):
        parser.parse_args(["--load-scale-range", "0.5"])


TINY_SAC = dataclasses.replace(
    trainer_checks.TINY_SAC, load_scale_range=(0.5, 2.0), pv_scale_range=(0.25, 4.0)
)


def test_each_pass_draws_new_factors_per_environment_within_the_ranges() -> None:
    trainer = sac.SACTrainer(TINY_SAC)
    draws = []
    for _ in range(20):
        trainer.reset_env()
        scales = trainer.env.domain_scales
        assert scales is not None and scales.shape == (2, trainer.env.num_envs)
        draws.append(scales)
    load, pv = np.stack(draws, axis=1)  # [passes, E] each
    assert load.min() >= 0.5 and load.max() <= 2.0 and pv.min() >= 0.25 and pv.max() <= 4.0
    assert len(np.unique(load)) == load.size and len(np.unique(pv)) == pv.size
    # log-uniform: the factors' logs are centred on the range's log-midpoint, i.e. 1 for both.
    assert abs(np.log(load).mean()) < 0.15 and abs(np.log(pv).mean()) < 0.3


def test_default_configs_train_on_the_data_as_recorded() -> None:
    trainer = sac.SACTrainer(
        dataclasses.replace(TINY_SAC, load_scale_range=(1.0, 1.0), pv_scale_range=(1.0, 1.0))
    )
    trainer.reset_env()
    assert trainer.env.domain_scales is None


@pytest.mark.parametrize(
    ("train", "config"),
    [
        (train, dataclasses.replace(config, **ranges))
        for (train, config), ranges in zip(
            trainer_checks.TINY_MEMBER_RUNS,
            (
                {"load_scale_range": (0.5, 2.0), "pv_scale_range": (0.25, 4.0)},
                {"load_scale_range": (0.5, 2.0)},
                {"pv_scale_range": (0.5, 2.0)},
            ),
            strict=True,
        )
    ],
)
def test_every_member_trainer_trains_on_the_drawn_homes_and_resumes(
    train: Callable[..., Any], config: Any, tmp_path: Path
) -> None:
    plain = dataclasses.replace(config, load_scale_range=(1.0, 1.0), pv_scale_range=(1.0, 1.0))
    first_pass = [train(c).history[0]["charts/train_cost"] for c in (config, plain)]
    assert first_pass[0] != first_pass[1]  # the same random actions, in homes of other sizes
    assert_resume_is_bit_exact(config, tmp_path, train, kill_after_pass=2)
