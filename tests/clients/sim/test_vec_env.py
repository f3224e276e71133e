"""VecBatteryEnv: step order, observations, rewards, costs, copies and its errors."""

from __future__ import annotations

import numpy as np
import pytest

from clients.sim.battery import BatteryParams, initial_state, step_battery
from clients.sim.citylearn_data import OBSERVATION_NAMES, OBSERVATION_UNITS, load_building
from clients.sim.costs import hourly_costs
from clients.sim.rollout import rollout
from clients.sim.splits import SPLITS
from clients.sim.vec_env import NET_INDEX, SOC_INDEX, VecBatteryEnv


def run(env: VecBatteryEnv, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step through `actions` [steps, E]; return observations, price and emission rewards."""
    obs, price, emission = [env.reset()], [], []
    for action in actions:
        step = env.step(action)
        obs.append(step.obs)
        price.append(step.reward_price)
        emission.append(step.reward_emission)
    return np.array(obs), np.array(price), np.array(emission)


def test_metadata() -> None:
    env = VecBatteryEnv([6, 7], "train", copies=3)
    assert env.num_envs == 6 and env.obs_dim == 28
    assert env.observation_names == OBSERVATION_NAMES
    assert env.observation_units == OBSERVATION_UNITS
    assert env.episode_length == SPLITS["train"].stop - 1
    assert env.buildings == (6, 7)


def test_reset_observes_the_uncontrolled_first_row() -> None:
    env = VecBatteryEnv([6], "test")
    obs = env.reset()
    data = load_building(6)
    row = SPLITS["test"].start
    assert obs.shape == (1, 28) and obs.dtype == np.float32
    for i, name in enumerate(OBSERVATION_NAMES):
        if i not in (SOC_INDEX, NET_INDEX):
            assert obs[0, i] == np.float32(data.series[name][row]), name
    assert obs[0, SOC_INDEX] == 0.0
    expected_net = np.float32(data.non_shiftable_load_kwh[row] - data.solar_generation_kwh[row])
    assert obs[0, NET_INDEX] == pytest.approx(expected_net, abs=1e-6)


def test_first_action_acts_on_the_second_row() -> None:
    env = VecBatteryEnv([2], "full")
    env.reset()
    step = env.step(np.array([0.5]))
    data = load_building(2)
    params = BatteryParams.from_specs([data.battery])
    after, balance = step_battery(initial_state(params), np.array([0.5]), params)
    assert step.obs[0, OBSERVATION_NAMES.index("hour")] == data.series["hour"][1]
    assert step.obs[0, SOC_INDEX] == np.float32(after.soc[0])
    net = data.non_shiftable_load_kwh[1] - np.float64(data.solar_generation_kwh[1]) + balance[0]
    assert env.net_kwh[0] == pytest.approx(net)
    noop_price, _ = hourly_costs(
        np.array([net - balance[0]]), np.array([data.electricity_pricing[1]]), np.array([0.0])
    )
    price, _ = hourly_costs(np.array([net]), np.array([data.electricity_pricing[1]]), np.array([0]))
    assert step.reward_price[0] == pytest.approx(noop_price[0] - price[0])


def test_rewards_sum_to_the_cost_saving() -> None:
    env = VecBatteryEnv([1, 9], "train")
    actions = np.random.default_rng(1).uniform(-1, 1, (env.episode_length, env.num_envs))
    _, price, emission = run(env, actions)
    costs = env.costs()
    np.testing.assert_allclose(price.sum(0), costs.noop_price_cost - costs.price_cost, rtol=1e-9)
    np.testing.assert_allclose(
        emission.sum(0), costs.noop_emission_cost - costs.emission_cost, rtol=1e-9
    )


def test_done_only_at_the_end_and_then_refuses_to_step() -> None:
    env = VecBatteryEnv([4], "train")
    env.reset()
    dones = [env.step(np.zeros(1)).done for _ in range(env.episode_length)]
    assert dones[-1] and not any(dones[:-1])
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1))


def test_step_before_reset_is_refused() -> None:
    with pytest.raises(RuntimeError, match="reset"):
        VecBatteryEnv([4], "train").step(np.zeros(1))


@pytest.mark.parametrize("action", [np.zeros(3), np.zeros((2, 2)), np.array([0.1, np.nan])])
def test_bad_actions_are_refused(action: np.ndarray) -> None:
    env = VecBatteryEnv([4, 5], "train")
    env.reset()
    with pytest.raises(ValueError, match=r"shape|NaN"):
        env.step(action)


@pytest.mark.parametrize(
    ("buildings", "split", "copies", "message"),
    [
        ([], "train", 1, "at least one"),
        ([18], "train", 1, "unknown building"),
        ([1], "dev", 1, "unknown split"),
        ([1], "train", 0, "copies"),
    ],
)
def test_bad_construction_is_refused(
    buildings: list[int], split: str, copies: int, message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        VecBatteryEnv(buildings, split, copies)


def test_copies_step_independently_and_match_single_envs() -> None:
    steps = 500
    rng = np.random.default_rng(7)
    env = VecBatteryEnv([3, 11], "test", copies=2)
    actions = rng.uniform(-1, 1, (steps, env.num_envs))
    obs, price, _ = run(env, actions)
    for e, building in enumerate([3, 3, 11, 11]):
        single = VecBatteryEnv([building], "test")
        single_obs, single_price, _ = run(single, actions[:, e : e + 1])
        np.testing.assert_array_equal(obs[:, e], single_obs[:, 0])
        np.testing.assert_array_equal(price[:, e], single_price[:, 0])
    assert not np.array_equal(obs[:, 0], obs[:, 1])  # different actions, different SoC


def test_rollout_matches_the_vectorised_env() -> None:
    rows = SPLITS["train"]
    actions = np.random.default_rng(3).uniform(-1, 1, rows.stop - rows.start)
    result = rollout(8, "train", actions)
    env = VecBatteryEnv([8], "train")
    obs, _, _ = run(env, actions[1:, None])
    np.testing.assert_array_equal(result.soc.astype(np.float32), obs[:, 0, SOC_INDEX])
    assert result.price_cost == pytest.approx(float(env.costs().price_cost[0]))
    assert result.score == pytest.approx(float(env.costs().score[0]))


def test_observations_stay_within_bounds() -> None:
    env = VecBatteryEnv([10, 12], "full")
    actions = np.random.default_rng(5).choice([-1.0, 1.0], (env.episode_length, env.num_envs))
    obs, _, _ = run(env, actions)
    assert np.all(obs >= env.observation_low) and np.all(obs <= env.observation_high)
