"""Worlds (clients.sim.worlds): tariffs by hand, the 2022 world unchanged, the world oracle and
rules on hand-solved days, the zoo's names."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from clients.sim import oracle, worlds, zoo
from clients.sim.baselines import POLICIES, price_rank_rule
from clients.sim.costs import Costs, hourly_bill, ratio_of_sums_score, world_score
from clients.sim.mpc import MpcPersistence
from clients.sim.oracle import HourlyData, RelaxedBattery, solve
from clients.sim.rollout import run_policy
from clients.sim.vec_env import LOAD_INDEX, PV_INDEX, VecBatteryEnv
from tests.clients.sim.test_simulate_cli import chorus

ROOT = np.sqrt(0.9)


def _day_calendar(weekend: bool = False) -> worlds.Calendar:
    hours = np.arange(24)
    return worlds.Calendar(
        hours, np.full(24, weekend), np.ones(24, np.int64), np.zeros(24, np.int64)
    )


def test_time_of_use_prices_by_hand() -> None:
    tariff = worlds.Tariff(
        "t",
        worlds.TimeOfUse.of_periods(0.2, [(17, 21, 0.45), (23, 2, 0.1)], [(17, 21, 0.3)]),
        worlds.Flat(0.08),
    )
    weekday = tariff.import_per_kwh(_day_calendar())
    expected = [0.1, 0.1] + [0.2] * 15 + [0.45] * 4 + [0.2, 0.2, 0.1]
    np.testing.assert_array_equal(weekday, expected)
    weekend = tariff.import_per_kwh(_day_calendar(weekend=True))
    np.testing.assert_array_equal(weekend, [0.2] * 17 + [0.3] * 4 + [0.2] * 3)
    np.testing.assert_array_equal(tariff.export_per_kwh(_day_calendar()), np.full(24, 0.08))
    with pytest.raises(ValueError, match="24 weekday"):
        worlds.TimeOfUse((0.1,) * 23, (0.1,) * 24)


def test_export_is_credited_at_most_at_the_import_price() -> None:
    series = np.full(8760, 0.3)
    series[5] = -0.05
    feed_in = worlds.Tariff("x", worlds.Hourly("s", series), worlds.Flat(0.08))
    export = feed_in.export_per_kwh()
    assert export[0] == 0.08 and export[5] == -0.05  # a negative hour charges exports too
    assert worlds.Tariff("y", worlds.Hourly("s", series)).export_per_kwh()[5] == -0.05
    # The bill by hand: 2 kWh in at 0.3, 1 kWh out credited at 0.08, 1 kWh out at −0.05.
    bill = hourly_bill(np.array([2.0, -1.0, -1.0]), np.array([0.3, 0.3, -0.05]), export[[0, 0, 5]])
    np.testing.assert_allclose(bill, [0.6, -0.08, 0.05])


def test_the_2022_world_is_todays_simulator_bit_for_bit() -> None:
    the_world = worlds.CITYLEARN_2022
    costs = run_policy(the_world.env("test", [6, 7]), POLICIES["rbc_chorus"])
    today = run_policy(VecBatteryEnv([6, 7], "test"), POLICIES["rbc_chorus"])
    for name in ("price_cost", "emission_cost", "noop_price_cost", "noop_emission_cost"):
        np.testing.assert_array_equal(getattr(costs, name), getattr(today, name))
    assert world_score(costs, the_world.emissions) == ratio_of_sums_score(today)
    assert oracle.world_bounds(the_world, [7], "test").set_score == pytest.approx(0.5136, abs=5e-5)


def test_the_2022_tariff_as_a_world_bills_what_2022_prices() -> None:
    tou = worlds.world("tou2022_noexp_6.4kwh")
    env = tou.env("test", [6])
    assert env.batteries == VecBatteryEnv([6], "test").batteries
    costs = run_policy(env, POLICIES["rbc_chorus"])
    today = run_policy(VecBatteryEnv([6], "test"), POLICIES["rbc_chorus"])
    np.testing.assert_allclose(costs.price_cost, today.price_cost, rtol=1e-12)
    assert world_score(costs, tou.emissions) == pytest.approx(
        float(today.price_cost[0] / today.noop_price_cost[0]), rel=1e-12
    )


def test_a_world_env_bills_exports_and_sees_its_prices() -> None:
    the_world = worlds.world("dynamic_fit_10kwh")
    env = the_world.env("train", [6])
    assert env.batteries[0].capacity_kwh == 10.0 and env.batteries[0].nominal_power_kw == 5.0
    seen: list[np.ndarray] = []
    nets: list[float] = []

    def record(current: VecBatteryEnv, obs: np.ndarray, action: np.ndarray) -> None:
        seen.append(obs[0].copy())
        nets.append(float(current.net_kwh[0]))

    costs = run_policy(env, POLICIES["rbc_chorus"], hours=47, observe=record)
    obs = np.stack(seen)
    np.testing.assert_array_equal(obs[:, 24], the_world.import_per_kwh()[:48].astype(np.float32))
    np.testing.assert_array_equal(obs[:, 27], the_world.import_per_kwh()[24:72].astype(np.float32))
    bill = hourly_bill(
        np.array(nets), the_world.import_per_kwh()[:48], the_world.export_per_kwh()[:48]
    )
    assert costs.price_cost[0] == pytest.approx(float(bill.sum()), rel=1e-12)
    assert np.any(np.array(nets) < 0.0)  # there are exports to credit


def _two_hours(export: float) -> HourlyData:
    """Row 0 uncontrolled; hour 1: 2 kWh PV surplus, price 0.5; hour 2: 1 kWh load, price 0.5."""
    battery = RelaxedBattery(6.4, 5.0, 0.9, 1.0, 0.0)
    net = np.array([0.0, -2.0, 1.0])
    price = np.full(3, 0.5)
    return HourlyData(net, price, np.zeros(3), battery, np.full(3, export))


def test_an_export_credit_changes_the_optimum() -> None:
    # No credit: store 1/0.9 kWh of the surplus so that 1 kWh reaches hour 2: bill 0.
    stored = solve(_two_hours(0.0), 1.0, 0.0)
    assert stored.charge_kwh[1] == pytest.approx(1 / 0.9, abs=1e-7)
    assert float(np.sum(0.5 * np.maximum(stored.net_kwh, 0.0))) == pytest.approx(0.0, abs=1e-7)
    # Credit 0.48: a stored kWh saves 0.9 · 0.5 = 0.45 < 0.48: export everything, import at hour
    # 2. Bill 0.5 − 2 · 0.48 = −0.46.
    exported = solve(_two_hours(0.48), 1.0, 0.0)
    assert exported.charge_kwh[1] == pytest.approx(0.0, abs=1e-7)
    hours = _two_hours(0.48)
    bill = hourly_bill(exported.net_kwh, hours.price_per_kwh, hours.export_per_kwh)[1:]
    assert float(bill.sum()) == pytest.approx(-0.46, abs=1e-7)


def _cheap_hour(capacity_kwh: float) -> HourlyData:
    """Hour 1 costs 0.1, the next 23 hours of 1 kWh load 0.5; a 10 kW battery."""
    net = np.ones(25)
    price = np.full(25, 0.5)
    price[1] = 0.1
    battery = RelaxedBattery(capacity_kwh, 10.0, 0.9, 1.0, 0.0)
    return HourlyData(net, price, np.zeros(25), battery, np.zeros(25))


def test_cheap_hours_charge_and_a_bigger_battery_stores_more() -> None:
    small, big = solve(_cheap_hour(3.3), 1.0, 0.0), solve(_cheap_hour(13.5), 1.0, 0.0)
    # By hand: the cheap hour fills the battery, 3.3/√0.9 kWh (small) and the 10 kW limit (big).
    assert small.charge_kwh[1] == pytest.approx(3.3 / ROOT, abs=1e-6)
    assert big.charge_kwh[1] == pytest.approx(10.0, abs=1e-6)
    assert small.stored_kwh.max() == pytest.approx(3.3, abs=1e-6)
    assert big.stored_kwh.max() == pytest.approx(10.0 * ROOT, abs=1e-6)
    cost_small = float(np.sum(_cheap_hour(3.3).price_per_kwh * np.maximum(small.net_kwh, 0.0)))
    cost_big = float(np.sum(_cheap_hour(13.5).price_per_kwh * np.maximum(big.net_kwh, 0.0)))
    # 0.5 (row 0) + 0.1·(1 + charge) + 0.5·(23 − 0.9·charge) with charge the energy drawn.
    assert cost_small == pytest.approx(
        0.5 + 0.1 * (1 + 3.3 / ROOT) + 0.5 * (23 - 3.3 * ROOT), abs=1e-6
    )
    assert cost_big == pytest.approx(0.5 + 0.1 * 11 + 0.5 * (23 - 9.0), abs=1e-6)


def test_a_negative_price_is_bounded_and_charges() -> None:
    hours = _cheap_hour(6.4)
    price = hours.price_per_kwh.copy()
    price[1] = -0.2
    negative = HourlyData(hours.noop_net_kwh, price, hours.carbon_kg_per_kwh, hours.battery, price)
    schedule = solve(negative, 1.0, 0.0)
    # Paid to import, the relaxation draws the full 10 kW (it may charge and discharge at once,
    # burning what does not fit: a bound, not a plan), and the LP stays bounded.
    assert schedule.charge_kwh[1] == pytest.approx(10.0, abs=1e-6)
    assert schedule.net_kwh[1] == pytest.approx(1.0 + 10.0 - schedule.discharge_kwh[1], abs=1e-9)
    assert schedule.stored_kwh.max() <= 6.4 + 1e-9


def test_a_feed_in_above_the_import_price_is_refused() -> None:
    hours = _two_hours(0.6)
    with pytest.raises(ValueError, match="not convex"):
        solve(hours, 1.0, 0.0)


def test_price_rank_rule_by_hand() -> None:
    # Three homes, 6.4 kWh / 5 kW; obs: load, PV of the observed row.
    obs = np.zeros((3, 28))
    obs[:, LOAD_INDEX] = [1.0, 0.5, 2.0]
    obs[:, PV_INDEX] = [0.0, 1.5, 0.5]
    ahead = np.array(
        [
            [0.1, 0.5, 0.5, 0.5],  # the next hour is the cheapest: grid charge 5 kWh
            [0.3, 0.1, 0.5, 0.5],  # PV surplus 1 kWh: store it
            [0.5, 0.1, 0.1, 0.3],  # the dearest hour, deficit 1.5 kWh: cover it
        ]
    )
    capacity, power = np.full(3, 6.4), np.full(3, 5.0)
    action = price_rank_rule(obs, ahead, capacity, power, charge_hours=1, discharge_hours=1)
    np.testing.assert_allclose(action, [5.0 / 6.4, 1.0 / 6.4, -1.5 / 6.4])
    # Never from the grid; the first home holds (two hours ahead are dearer than... none lower).
    idle = price_rank_rule(obs, ahead, capacity, power, charge_hours=0, discharge_hours=1)
    np.testing.assert_allclose(idle, [0.0, 1.0 / 6.4, -1.5 / 6.4])
    # A time-of-use day: three off-peak hours at 0.2, then the peak. k = 1 charges only in the
    # last off-peak hour before it, k = 3 in all three.
    tou = np.array([[0.2, 0.2, 0.2, 0.45, 0.45], [0.2, 0.45, 0.45, 0.2, 0.2]])
    two = obs[:2]
    late = price_rank_rule(two, tou, capacity[:2], power[:2], charge_hours=1, discharge_hours=1)
    np.testing.assert_allclose(late, [0.0, 5.0 / 6.4])
    early = price_rank_rule(two, tou, capacity[:2], power[:2], charge_hours=3, discharge_hours=1)
    np.testing.assert_allclose(early, [5.0 / 6.4, 5.0 / 6.4])
    # Self-consumption discharges the first home's deficit even in its cheapest hour.
    own = price_rank_rule(obs, ahead, capacity, power, charge_hours=0, discharge_hours=24)
    np.testing.assert_allclose(own, [-1.0 / 6.4, 1.0 / 6.4, -1.5 / 6.4])


def test_mpc_forecasts_yesterday_and_beats_no_battery() -> None:
    the_world = worlds.world("tou_evening_noexp_6.4kwh")
    env = the_world.env("test", [7])
    policy = MpcPersistence(env)
    costs = run_policy(env, policy, hours=72)
    deficits = np.stack(policy._deficits)[:, 0]
    np.testing.assert_allclose(policy.forecast_kwh(env.t, 3)[0], deficits[env.t - 23 : env.t - 20])
    assert costs.price_cost[0] < costs.noop_price_cost[0]


def test_zoo_names_are_stable() -> None:
    names = worlds.world_names()
    assert len(names) == 41 and len(set(names)) == 41
    assert names[:3] == ["citylearn2022", "flat_noexp_3.3kwh", "flat_noexp_6.4kwh"]
    for name in ("tou2022_fit_10kwh", "tou_evening_noexp_13.5kwh", "tou_twopeak_fit_3.3kwh"):
        assert name in names
    assert names[-1] == "dynamic_fit_13.5kwh"
    with pytest.raises(ValueError, match="--list-worlds"):
        worlds.world("nowhere")


def test_day_ahead_generator_is_seeded_and_has_negative_hours() -> None:
    stats = worlds.DayAhead().statistics()
    assert stats == worlds.DayAhead().statistics()
    assert 20 <= stats["import_negative_hours"] <= 200
    assert worlds.DayAhead(seed=1).statistics() != stats


def test_simulate_lists_and_runs_worlds(capsys: pytest.CaptureFixture[str]) -> None:
    assert chorus("--list-worlds") == 0
    assert capsys.readouterr().out.split() == worlds.world_names()
    argv = ("--buildings", "7", "--split", "train", "--world", "flat_fit_10kwh", "--json")
    assert chorus(*argv, "--policy", "cheap0_dear24") == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["score"] == pytest.approx(row["price_cost"] / row["noop_price_cost"])
    assert chorus(*argv[:-1], "--policy", "oracle", "--bound") == 0
    assert "share of achievable savings: 100.0%" in capsys.readouterr().out
    assert chorus("--world", "nowhere") == 2
    assert "unknown world 'nowhere'" in capsys.readouterr().err


def test_zoo_table_shows_score_share_and_worst_home(tmp_path: Path) -> None:
    the_world = worlds.world("flat_fit_6.4kwh")
    bounds = oracle.Bounds(np.array([0.5, 0.8]), 0.6)
    results: dict[str, zoo.Result | None] = {
        "no battery": zoo.Result(1.0, np.array([1.0, 1.0])),
        "best rule": zoo.Result(0.8, np.array([0.7, 0.9])),
        "mpc_persistence": None,
    }
    choice = zoo.Choice("cheap0_dear24", {"cheap0_dear24": 0.75, "rbc_tou": 0.9})
    row = zoo.WorldRow(the_world, (6, 7), choice, results, bounds)
    other = zoo.WorldRow(
        the_world, (6, 7), choice, {**results, "default": results["best rule"]}, bounds
    )
    header = [cell.strip() for cell in zoo.table([other, other]).splitlines()[0].split("|")]
    assert header.count("default") == 1
    text = zoo.table([row])
    # (1 − 0.8) / (1 − 0.6) = 50 %; the worst home is 7 at 90 %, (1 − 0.9)/(1 − 0.8) = 50 %.
    assert "| flat_fit_6.4kwh | 60.00% | 80.00% (50%) | not run | cheap0_dear24 (75.00%) |" in text
    assert "90.0% (b7, 50%)" in text
    assert "best rule: mean share 50.0% over 1 worlds" in zoo.summary([row])
    # The homes' own shares: (1 − 0.7)/(1 − 0.5) = 60 % and (1 − 0.9)/(1 − 0.8) = 50 %.
    assert "the homes' mean share 55.0% (min 55.0%, below 50% in 0 worlds)" in zoo.summary([row])
    assert "mpc_persistence: not run" in zoo.summary([row])
    assert "**75.00%** | 90.00%" in zoo.choices_table([row])


def test_zoo_cache_round_trip(tmp_path: Path) -> None:
    cache = zoo.Cache(tmp_path)
    costs = Costs(np.array([1.0]), np.array([2.0]), np.array([3.0]), np.array([4.0]))
    calls: list[int] = []

    def compute() -> Costs:
        calls.append(1)
        return costs

    first = cache.costs({"a": 1}, compute)
    again = cache.costs({"a": 1}, compute)
    assert calls == [1] and first == costs
    np.testing.assert_array_equal(again.noop_emission_cost, [4.0])


def test_prices_ahead_repeats_the_last_row() -> None:
    env = worlds.world("flat_noexp_6.4kwh").env("train", [6])
    env.reset()
    prices = np.arange(env.episode_length + 1, dtype=np.float64)[:, None]
    np.testing.assert_array_equal(zoo.prices_ahead(env, prices, 3), [[1.0, 2.0, 3.0]])
    for _ in range(env.episode_length - 1):
        env.step(np.zeros(1))
    last = float(env.episode_length)
    np.testing.assert_array_equal(zoo.prices_ahead(env, prices, 3), [[last, last, last]])
