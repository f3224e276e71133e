"""bundles.planning's serving half: the planner file round trip, the tables' expected import
(hand-computed, and bit for bit the cell-by-cell sum) and the bounded battery cache."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import clients.sim.price_planner
import clients.sim.sdp
from bundles import planning
from bundles.planning import DeficitChain, HomeBattery, HomeContext, PlannerFile, ServedPlanner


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


def test_expected_import_by_hand() -> None:
    """G(b) = mean of max(y + b, 0) over quantiles (−1, 0, 2): b = 0.5 → (0 + 0.5 + 2.5) / 3,
    b = −1 → (0 + 0 + 1) / 3, b = −3 → 0; every hour and bin alike here; +inf out of reach. The
    layout is [h, j, bin, i]."""
    quantiles = np.broadcast_to(np.array([-1.0, 0.0, 2.0]), (24, 2, 3))
    balance = np.array([[0.5, -1.0], [-3.0, 0.5]])  # [j, i]
    unreachable = np.array([[False, True], [False, False]])
    got = planning.expected_import_kwh(quantiles, balance, unreachable)
    assert got.shape == (24, 2, 2, 2)
    np.testing.assert_allclose(got[5, :, 1, :], [[1.0, np.inf], [0.0, 1.0]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(got[7, 1, 0, :], [0.0, 1.0], rtol=0, atol=1e-15)


def cell_by_cell_expected_import(quantiles: np.ndarray, balance: np.ndarray) -> np.ndarray:
    """The definition summed over every (j, i) cell: 0 + t₀ + t₁ + … then / M."""
    expected = np.zeros((24, *balance.shape, quantiles.shape[1]))
    for m in range(quantiles.shape[2]):
        expected += np.maximum(quantiles[:, None, None, :, m] + balance[:, :, None], 0.0)
    expected /= quantiles.shape[2]
    return expected


BATTERIES = st.builds(
    HomeBattery,
    capacity_kwh=st.floats(0.5, 25.0),
    charge_kw=st.floats(0.3, 12.0),
    discharge_kw=st.none() | st.floats(0.3, 12.0),
    reserve_soc=st.floats(0.0, 0.5),
    efficiency=st.floats(0.7, 1.0),
)
"""Home batteries of every size and power a fleet may send (discharge power absent: charge's)."""


@settings(max_examples=25, deadline=None)
@given(battery=BATTERIES, points=st.integers(2, 40))
def test_the_tables_expected_import_is_the_cell_by_cell_sum_bit_for_bit(
    battery: HomeBattery, points: int
) -> None:
    """Summed once per distinct balance and gathered, G is bit for bit the sum over each cell
    within reach (+inf beyond), so every plan is the one the cell-by-cell tables gave."""
    tables = planning.build_tables(chain(), battery.model(), points)
    balance, unreachable = tables.balance_kwh[:, 0, :], tables.unreachable[:, 0, :]  # [j, i]
    reference = cell_by_cell_expected_import(chain().next_deficit_kwh, balance)
    reference = np.where(unreachable[None, :, :, None], np.inf, reference)
    assert tables.expected_import_kwh.dtype == reference.dtype
    assert tables.expected_import_kwh.shape == (24, points, 3, points)
    assert tables.expected_import_kwh.tobytes() == reference.transpose(0, 1, 3, 2).copy().tobytes()
    _, within = planning.grid_balances(*sampled_hour(battery.model(), points))
    np.testing.assert_array_equal(unreachable, ~within.T)


def sampled_hour(
    battery: planning.BatteryModel, points: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stored grid and `build_tables`' sampled requests' (after, balance) from each point."""
    stored = np.linspace(0.0, battery.capacity_kwh, points)
    big = 2.0 * max(battery.power_kw, battery.discharge_power_kw or battery.power_kw)
    low = battery.deliverable(stored, np.full(points, -big))
    high = battery.deliverable(stored, np.full(points, big))
    requests = low[:, None] + (high - low)[:, None] * np.linspace(0.0, 1.0, 257)
    requests[np.arange(points), np.argmin(np.abs(requests), axis=1)] = 0.0
    after, balance = battery.step(np.broadcast_to(stored[:, None], requests.shape), requests)
    return stored, after, balance


def assert_rows_match(stored: np.ndarray, after: np.ndarray, balance: np.ndarray) -> None:
    got, within = planning.grid_balances(stored, after, balance)
    for i in range(len(stored)):
        row, reach = planning.grid_balance_row(stored, after[i], balance[i], i)
        assert got[i].tobytes() == row.tobytes(), i
        np.testing.assert_array_equal(within[i], reach)


@settings(max_examples=40, deadline=None)
@given(battery=BATTERIES, points=st.integers(2, 40))
def test_all_rows_at_once_are_each_rows_balances_bit_for_bit(
    battery: HomeBattery, points: int
) -> None:
    assert_rows_match(*sampled_hour(battery.model(), points))


def test_the_2022_battery_and_a_falling_row_take_the_rows_code_too() -> None:
    """The 2022 battery's curves; and a row whose energy after the hour falls with the request
    (not a battery's: it takes the row's code) among rows that rise, ties included."""
    assert_rows_match(*sampled_hour(clients.sim.sdp.default_policy().battery, 33))
    stored = np.array([0.0, 1.0, 2.0])
    after = np.array(
        [[0.0, 0.0, 0.5, 1.0, 1.5], [0.0, 2.0, 1.0, 1.5, 2.0], [1.0, 1.0, 2.0, 2.0, 2.0]]
    )
    balance = np.array([[0.0, 0.0, 0.6, 1.1, 1.7], [-1.0, 1.1, 0.0, 0.6, 1.1], [-1, -1, 0, 0, 0.0]])
    assert_rows_match(stored, after, balance)
    got, within = planning.grid_balances(stored, after, balance)
    np.testing.assert_array_equal(within[0], [True, True, False])  # 2.0 is out of reach
    assert got[0, 2] == got[0, 1] == 1.1  # out of reach: the nearest point's balance
    assert got[2, 1] == -1.0 and got[2, 2] == 0.0


def test_the_battery_cache_is_an_lru_bounded_in_bytes() -> None:
    """Room for two batteries' tables: a third drops the least recently used, a reused one is not
    rebuilt, and the default battery's are held outside the cache."""
    default = HomeBattery(6.4, 5.0)
    file = PlannerFile(chain(), 24, 9)
    one = planning.build_tables(chain(), default.model(), 9).nbytes
    # G, the balances, the reach (one byte a cell), the grid, E[y] and the transitions
    assert one == 24 * 9 * 3 * 9 * 8 + 9 * 9 * 8 + 9 * 9 + 9 * 8 + 24 * 3 * 8 + 24 * 3 * 3 * 8
    one += planning.PLAN_CACHE_PLANS * 9 * 3 * 8  # and the plans it may keep, [S, bins] each
    served = ServedPlanner(file, [0, 1, 2, 3], None, default, cache_bytes=2 * one + one // 2)
    home = served.planner_for(default)
    big, small, third = HomeBattery(13.5, 5.0), HomeBattery(3.3, 1.6), HomeBattery(10.0, 5.0)
    first = served.planner_for(big)
    served.planner_for(small)
    assert served.planner_for(big) is first  # now the most recently used
    served.planner_for(third)
    assert served.cached_batteries == (big, third)
    assert served.cached_bytes == 2 * one
    assert served.planner_for(big) is first
    assert served.planner_for(default) is home
    assert served.cached_batteries == (third, big)


def test_a_served_plan_is_solved_once_for_every_home_of_its_tariff_and_hour() -> None:
    """Homes asking one by one on one tariff, hour and battery share one plan: the second gets
    the first's (a hit) with its own decision, the same actions as a planner that caches
    nothing; another tariff, hour or battery is a plan of its own; the cache keeps the most
    recent plans up to its capacity."""
    default = HomeBattery(6.4, 5.0)
    served = ServedPlanner(PlannerFile(chain(), 24, 9), [0, 1, 2, 3], None, default)
    plain = PlannerFile(chain(), 24, 9).planner(default.model())
    rng = np.random.default_rng(7)
    tariff = HomeContext(rng.uniform(0.1, 0.4, 24), np.zeros(1), None)
    other = HomeContext(rng.uniform(0.1, 0.4, 24), np.zeros(1), None)
    # the observed hour, load, PV, SoC
    rows = np.array([[8.0, 1.0, 0.2, 0.5], [8.0, 0.1, 1.5, 0.9], [9.0, 1.0, 0.2, 0.5]])
    cache = served.planner_for(default).plans
    assert cache is not None and len(cache) == 0
    got = [served.actions(rows[r : r + 1], [tariff])[0, 0] for r in range(3)]
    assert (len(cache), cache.hits) == (2, 1)  # one hour twice, the next once
    served.actions(rows[:1], [other])
    assert (len(cache), cache.hits) == (3, 1)
    hours = planning.next_clock_hour(rows[:, 0])
    assert hours[0] != hours[2]
    for r in range(3):
        deficit, stored = rows[r, 1] - rows[r, 2], rows[r, 3] * 6.4
        imports = tariff.import_prices[None]
        want = plain.act(hours[r], deficit, stored, imports, np.zeros((1, 24)))
        assert np.float32(want[0]) == got[r]
    small = planning.PlanCache(2)
    for key in ((1, b"a", b""), (2, b"b", b""), (1, b"a", b""), (3, b"c", b"")):
        if small.get(key) is None:
            small.put(key, np.zeros(1))
    assert small.get((2, b"b", b"")) is None and len(small) == 2  # the least recently used went
    with pytest.raises(ValueError, match="at least one plan"):
        planning.PlanCache(0)


def test_a_cache_of_no_bytes_keeps_only_the_default() -> None:
    default, other = HomeBattery(6.4, 5.0), HomeBattery(13.5, 5.0)
    served = ServedPlanner(PlannerFile(chain(), 24, 9), [0, 1, 2, 3], None, default, cache_bytes=0)
    assert served.planner_for(other).battery.capacity_kwh == 13.5
    assert served.cached_batteries == () and served.cached_bytes == 0
    assert served.planner_for(default) is served.planner_for(default)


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
