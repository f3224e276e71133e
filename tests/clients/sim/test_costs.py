"""Costs, scores and the reward normaliser of `clients.sim.costs`."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from clients.sim.costs import Costs, RewardNormalizer, hourly_costs, ratio_of_sums_score


def test_hourly_costs_charge_imports_only() -> None:
    price, emission = hourly_costs(
        np.array([2.0, -1.0, 0.0]), np.array([0.5, 0.5, 0.5]), np.array([0.1, 0.2, 0.3])
    )
    np.testing.assert_allclose(price, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(emission, [0.2, 0.0, 0.0])


def test_score_per_entry() -> None:
    costs = Costs(np.array([8.0]), np.array([3.0]), np.array([10.0]), np.array([4.0]))
    np.testing.assert_allclose(costs.score, [0.5 * (0.8 + 0.75)])


def test_ratio_of_sums_differs_from_mean_of_scores() -> None:
    # A cheap building that halves its cost weighs little in the ratio of sums.
    costs = Costs(
        price_cost=np.array([1.0, 100.0]),
        emission_cost=np.array([1.0, 100.0]),
        noop_price_cost=np.array([2.0, 100.0]),
        noop_emission_cost=np.array([2.0, 100.0]),
    )
    assert ratio_of_sums_score(costs) == pytest.approx(101.0 / 102.0)
    assert float(np.mean(costs.score)) == pytest.approx(0.75)


def test_concatenate_joins_entries() -> None:
    one = Costs(np.array([1.0]), np.array([2.0]), np.array([3.0]), np.array([4.0]))
    both = Costs.concatenate([one, one])
    np.testing.assert_array_equal(both.noop_emission_cost, [4.0, 4.0])
    np.testing.assert_array_equal(both.subset([1]).price_cost, [1.0])


@given(st.floats(0.1, 10.0), st.floats(0.1, 10.0))
def test_ratio_of_sums_of_one_building_is_its_score(price: float, emission: float) -> None:
    costs = Costs(np.array([price]), np.array([emission]), np.array([2.0]), np.array([3.0]))
    assert ratio_of_sums_score(costs) == pytest.approx(float(costs.score[0]))


def test_reward_normalizer_z_scores_and_scales() -> None:
    price = np.array([1.0, 2.0, 3.0])
    emission = np.array([10.0, 10.0, 40.0])
    normalizer = RewardNormalizer.fit(price, emission, scale=5.0)
    reward = normalizer(price, emission)
    z_price = (price - price.mean()) / price.std()
    z_emission = (emission - emission.mean()) / emission.std()
    np.testing.assert_allclose(reward, 0.5 * 5.0 * (z_price + z_emission))


def test_reward_normalizer_refuses_degenerate_samples() -> None:
    with pytest.raises(ValueError, match="constant"):
        RewardNormalizer.fit([1.0, 1.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="at least one"):
        RewardNormalizer.fit([], [])
