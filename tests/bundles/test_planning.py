"""bundles.planning's serving half: the planner file round trip and the bounded battery cache."""

from __future__ import annotations

import numpy as np
import pytest

import clients.sim.price_planner
import clients.sim.sdp
from bundles import planning
from bundles.planning import DeficitChain, HomeBattery, PlannerFile, ServedPlanner


def chain() -> DeficitChain:
    rng = np.random.default_rng(0)
    return DeficitChain(np.sort(rng.normal(0.5, 1.0, (24, 3, 4)), axis=2), np.array([0.0, 1.0]))


def test_the_simulator_names_the_same_objects() -> None:
    assert clients.sim.sdp.BatteryModel is planning.BatteryModel
    assert clients.sim.price_planner.PricePlanner is planning.PricePlanner


def test_the_planner_file_round_trips_and_refuses_junk() -> None:
    file = PlannerFile(chain(), 24, 17, 0.5)
    back = PlannerFile.from_bytes(file.to_bytes())
    assert (back.horizon_hours, back.stored_points, back.terminal_quantile) == (24, 17, 0.5)
    np.testing.assert_array_equal(back.chain.next_deficit_kwh, file.chain.next_deficit_kwh)
    with pytest.raises(ValueError, match=r"not a readable \.npz"):
        PlannerFile.from_bytes(b"not a zip")


def test_the_battery_cache_is_a_bounded_lru() -> None:
    """Two batteries kept: a third evicts the least recently used; a reused one is not rebuilt."""
    default = HomeBattery(6.4, 5.0)
    served = ServedPlanner(PlannerFile(chain(), 24, 9), [0, 1, 2, 3], None, default, cache_size=2)
    first = served.planner_for(default)
    big, small = HomeBattery(13.5, 5.0), HomeBattery(3.3, 1.6)
    served.planner_for(big)
    assert served.planner_for(default) is first  # now the most recently used
    served.planner_for(small)
    assert served.cached_batteries == (default, small)
    assert served.planner_for(default) is first


def test_padding_repeats_the_last_day_given() -> None:
    given = np.arange(30.0)
    np.testing.assert_array_equal(planning.padded_prices(given, 33), np.r_[given, 6.0, 7.0, 8.0])
    np.testing.assert_array_equal(planning.padded_prices(np.array([2.0]), 3), [2.0, 2.0, 2.0])


def test_carbon_priced_adds_lambda_times_intensity_to_imports_only() -> None:
    """0.20 + 0.5·0.4 = 0.40 and 0.10 + 0.5·0.1 = 0.15; λ or an intensity below 0 is refused."""
    imports, carbon = np.array([0.20, 0.10]), np.array([0.4, 0.1])
    np.testing.assert_allclose(planning.carbon_priced(imports, carbon, 0.5), [0.40, 0.15])
    with pytest.raises(ValueError, match="carbon_price_per_kg must be finite and >= 0"):
        planning.carbon_priced(imports, carbon, -0.1)
    with pytest.raises(ValueError, match="carbon_kg_per_kwh must be finite and >= 0"):
        planning.carbon_priced(imports, -carbon, 0.5)
    with pytest.raises(ValueError, match="must match the import prices"):
        planning.carbon_priced(imports, carbon[:1], 0.5)


def test_a_context_with_carbon_plans_as_one_with_the_carbon_priced_import() -> None:
    """Served with an intensity (padded like the prices) and λ, a row's action is that of the
    same row given p + λ·c as its import price; without carbon, the import price as given."""
    served = ServedPlanner(PlannerFile(chain(), 24, 9), [0, 1, 2, 3], None, HomeBattery(6.4, 5.0))
    rng = np.random.default_rng(1)
    obs = np.column_stack(
        [rng.integers(1, 25, 6), rng.uniform(0, 3, 6), rng.uniform(0, 2, 6), rng.uniform(0, 1, 6)]
    )
    prices, exports = rng.uniform(0.05, 0.4, 30), np.full(30, 0.03)
    carbon = rng.uniform(0.1, 0.5, 20)  # shorter: padded by its own last day
    with_carbon = planning.HomeContext(prices, exports, None, carbon, 0.3)
    folded = planning.HomeContext(prices + 0.3 * planning.padded_prices(carbon, 30), exports, None)
    np.testing.assert_array_equal(
        served.actions(obs, [with_carbon] * 6), served.actions(obs, [folded] * 6)
    )
    assert not np.array_equal(
        served.actions(obs, [with_carbon] * 6),
        served.actions(obs, [planning.HomeContext(prices, exports)] * 6),
    )
    np.testing.assert_array_equal(
        with_carbon.import_cost_per_kwh(30), prices + 0.3 * planning.padded_prices(carbon, 30)
    )
    np.testing.assert_array_equal(
        planning.HomeContext(prices).import_cost_per_kwh(33), planning.padded_prices(prices, 33)
    )


def test_the_decision_weighs_the_bins_quantiles_and_a_candidate_interpolates() -> None:
    """The served decision weighs its bin's quantiles; `BinInterpolatedPlanner` at a bin's centre
    weighs the same, and halfway between two centres their mean. Edges 0, 1 → centres −0.5, 0.5,
    1.5."""
    from benchmarks.planner import BinInterpolatedPlanner

    table = np.sort(np.random.default_rng(2).normal(0.5, 1.0, (24, 3, 4)), axis=2)
    edges = np.array([0.0, 1.0])
    battery = planning.flat_battery(6.4, 5.0)
    served = planning.PricePlanner(DeficitChain(table, edges), battery, 24, 9)
    np.testing.assert_array_equal(served.next_deficit_quantiles(7, 1, 0.9), table[7, 1])
    candidate = BinInterpolatedPlanner(DeficitChain(table, edges), battery, 24, 9)
    np.testing.assert_allclose(candidate.next_deficit_quantiles(7, 1, 0.5), table[7, 1])
    np.testing.assert_allclose(
        candidate.next_deficit_quantiles(7, 1, 1.0), 0.5 * (table[7, 1] + table[7, 2])
    )
    np.testing.assert_allclose(candidate.next_deficit_quantiles(7, 0, -3.0), table[7, 0])
