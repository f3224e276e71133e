"""`clients.sim.rollout`: the closed-loop `run_policy` and the open-loop `rollout`."""

from __future__ import annotations

import numpy as np
import pytest

from clients.sim.baselines import BatchPolicy, noop, rbc_tou
from clients.sim.costs import Costs
from clients.sim.rollout import rollout, run_policy
from clients.sim.splits import SPLITS
from clients.sim.vec_env import SOC_INDEX, VecBatteryEnv


def _by_hand(
    env: VecBatteryEnv, policy: BatchPolicy, steps: int
) -> tuple[Costs, list[tuple[np.ndarray, np.ndarray]]]:
    """The reference: reset, then `steps` plain `env.step(policy(obs))` calls."""
    obs = env.reset()
    history = []
    for _ in range(steps):
        action = policy(obs)
        obs = env.step(action).obs
        history.append((action, obs))
    return env.costs(), history


def test_run_policy_is_the_plain_step_loop() -> None:
    reference = VecBatteryEnv([6, 11], "test")
    expected, _ = _by_hand(reference, rbc_tou, reference.episode_length)
    costs = run_policy(VecBatteryEnv([6, 11], "test"), rbc_tou)
    np.testing.assert_array_equal(costs.price_cost, expected.price_cost)
    np.testing.assert_array_equal(costs.emission_cost, expected.emission_cost)
    np.testing.assert_array_equal(costs.noop_price_cost, expected.noop_price_cost)
    assert np.all(costs.score < 1.0)  # the time-of-use rule saves on both buildings


def test_run_policy_noop_scores_exactly_one() -> None:
    costs = run_policy(VecBatteryEnv([1, 17], "train"), noop)
    np.testing.assert_array_equal(costs.score, [1.0, 1.0])


def test_run_policy_stops_after_hours_and_resets_first() -> None:
    env = VecBatteryEnv([3], "train")
    run_policy(env, rbc_tou)  # a finished episode must not leak into the next run
    assert env.t == env.episode_length
    short = run_policy(env, rbc_tou, hours=24)
    assert env.t == 24
    expected, _ = _by_hand(VecBatteryEnv([3], "train"), rbc_tou, 24)
    np.testing.assert_array_equal(short.price_cost, expected.price_cost)
    # No decision at all leaves the uncontrolled first row, which costs what no battery costs.
    first_row = run_policy(env, rbc_tou, hours=0)
    np.testing.assert_array_equal(first_row.price_cost, first_row.noop_price_cost)


def test_run_policy_observes_every_row_with_the_action_that_acted_on_it() -> None:
    env = VecBatteryEnv([6], "train")
    seen: list[tuple[int, float, float]] = []

    def observe(current: VecBatteryEnv, obs: np.ndarray, action: np.ndarray) -> None:
        seen.append((current.t, float(action[0]), float(obs[0, SOC_INDEX])))

    run_policy(env, rbc_tou, hours=12, observe=observe)
    assert [t for t, _, _ in seen] == list(range(13))
    assert seen[0][1] == 0.0  # the first row is uncontrolled
    _, history = _by_hand(VecBatteryEnv([6], "train"), rbc_tou, 12)
    for (_, action, soc), (expected_action, obs) in zip(seen[1:], history, strict=True):
        assert action == float(expected_action[0])
        assert soc == float(obs[0, SOC_INDEX])  # the SoC at the end of the row


def test_rollout_noop_costs_equal_noop() -> None:
    rows = SPLITS["test"]
    result = rollout(6, "test", np.zeros(rows.stop - rows.start))
    assert result.soc.shape == result.net_kwh.shape == (rows.stop - rows.start,)
    assert np.all(result.soc == 0.0)
    assert result.price_cost == pytest.approx(result.noop_price_cost)
    assert result.score == pytest.approx(1.0)


def test_rollout_ignores_first_action_and_checks_length() -> None:
    rows = SPLITS["train"]
    actions = np.random.default_rng(0).uniform(-1, 1, rows.stop - rows.start)
    changed = actions.copy()
    changed[0] = -actions[0]
    a, b = rollout(3, "train", actions), rollout(3, "train", changed)
    np.testing.assert_array_equal(a.soc, b.soc)
    assert a.soc[0] == 0.0
    assert a.price_cost != pytest.approx(a.noop_price_cost)
    with pytest.raises(ValueError, match="one entry per row"):
        rollout(3, "train", actions[:-1])


def test_rollout_rejects_a_non_finite_action() -> None:
    rows = SPLITS["train"]
    actions = np.zeros(rows.stop - rows.start)
    actions[5] = np.nan
    with pytest.raises(ValueError, match="NaN or infinite"):
        rollout(3, "train", actions)
