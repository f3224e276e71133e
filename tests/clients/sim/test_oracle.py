"""clients.sim.oracle: the hindsight-optimal LP on a hand-solved day and on real buildings."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from clients.sim.baselines import POLICIES
from clients.sim.citylearn_data import load_building
from clients.sim.costs import Costs, ratio_of_sums_score
from clients.sim.oracle import (
    HourlyData,
    OracleResult,
    OracleUnavailable,
    RelaxedBattery,
    building_bounds,
    replay,
    savings_share,
    set_schedules,
    solve,
)
from clients.sim.rollout import run_policy
from clients.sim.vec_env import VecBatteryEnv
from tests.clients.sim.test_simulate_cli import chorus

BATTERY = RelaxedBattery(
    capacity_kwh=6.4, power_kw=5.0, efficiency=0.9, retention=1.0, initial_kwh=0.0
)


def _day() -> HourlyData:
    """Row 0 uncontrolled, then 24 hours of 1 kWh load: hour 1 costs 0.1 $/kWh, the rest 0.5;
    at hour 12 the PV makes 2 kWh, a 1 kWh surplus."""
    load = np.ones(25)
    pv = np.zeros(25)
    pv[12] = 2.0
    price = np.full(25, 0.5)
    price[1] = 0.1
    return HourlyData(load - pv, price, np.zeros(25), BATTERY)


def test_hand_solved_day() -> None:
    # By hand: charge the full 5 kW in hour 1 (6 kWh at 0.1 $), store the 1 kWh PV surplus at
    # hour 12; √0.9 in, √0.9 out: 0.9·(5 + 1) = 5.4 kWh reach the 22 expensive hours of load.
    # Cost: 0.5·1 (row 0, uncontrolled) + 0.1·6 + 0.5·(22 − 5.4) = 9.4 $ (no battery: 11.6 $).
    day = _day()
    schedule = solve(day, price_weight=1.0, emission_weight=0.0)
    cost = float(np.sum(day.price_per_kwh * np.maximum(schedule.net_kwh, 0.0)))
    assert cost == pytest.approx(9.4, abs=1e-7)
    assert schedule.charge_kwh[1] == pytest.approx(5.0, abs=1e-7)
    assert schedule.charge_kwh[12] == pytest.approx(1.0, abs=1e-7)
    assert schedule.discharge_kwh.sum() == pytest.approx(5.4, abs=1e-7)
    assert schedule.stored_kwh.max() <= 6.4 + 1e-9
    assert schedule.charge_kwh[0] == schedule.discharge_kwh[0] == 0.0  # the uncontrolled row


def test_without_grid_charging_only_the_surplus_is_stored() -> None:
    # By hand: the 0.1 $ hour can no longer fill the battery; only hour 12's 1 kWh surplus is
    # stored and √0.9·√0.9 of it, 0.9 kWh, reaches the expensive load after it.
    # Cost: 0.5·1 (row 0) + 0.1·1 + 0.5·(22 − 0.9) = 11.15 $ (with grid charging 9.4 $).
    day = _day()
    schedule = solve(day, price_weight=1.0, emission_weight=0.0, grid_charging=False)
    cost = float(np.sum(day.price_per_kwh * np.maximum(schedule.net_kwh, 0.0)))
    assert cost == pytest.approx(11.15, abs=1e-7)
    surplus = np.maximum(-day.noop_net_kwh, 0.0)
    assert np.all(schedule.charge_kwh <= surplus + 1e-9)
    assert schedule.charge_kwh[12] == pytest.approx(1.0, abs=1e-7)
    assert schedule.discharge_kwh.sum() == pytest.approx(0.9, abs=1e-7)


def test_schedule_obeys_the_relaxed_physics_it_claims() -> None:
    day = _day()
    s = solve(day, price_weight=1.0, emission_weight=0.0)
    root = np.sqrt(BATTERY.efficiency)
    expected = s.stored_kwh[:-1] + root * s.charge_kwh[1:] - s.discharge_kwh[1:] / root
    np.testing.assert_allclose(s.stored_kwh[1:], expected, atol=1e-7)
    assert np.all(s.charge_kwh <= 5.0 + 1e-9) and np.all(s.discharge_kwh <= 5.0 + 1e-9)
    assert np.all(s.stored_kwh >= -1e-9)
    np.testing.assert_allclose(s.actions, (s.charge_kwh - s.discharge_kwh) / 6.4)


def test_relaxation_of_the_2022_battery_is_its_best_case() -> None:
    relaxed = RelaxedBattery.from_spec(load_building(6).battery)
    assert relaxed == RelaxedBattery(
        capacity_kwh=6.4, power_kw=5.0, efficiency=0.9, retention=1.0, initial_kwh=0.0
    )


@pytest.fixture(scope="module")
def oracle_6_7() -> OracleResult:
    return set_schedules([6, 7], "test")


def test_oracle_beats_every_rule_on_real_buildings(oracle_6_7: OracleResult) -> None:
    env = VecBatteryEnv([6, 7], "test")
    for name in ("noop", "rbc_tou", "rbc_chorus"):
        costs = run_policy(env, POLICIES[name])
        assert oracle_6_7.score < ratio_of_sums_score(costs), name
        assert np.all(oracle_6_7.costs.score < costs.score), name


def test_replayed_schedule_is_feasible_and_no_better_than_the_bound(
    oracle_6_7: OracleResult,
) -> None:
    replayed = replay(oracle_6_7, "test")
    np.testing.assert_allclose(replayed.noop_price_cost, oracle_6_7.costs.noop_price_cost)
    # Real losses are larger than the relaxation's: the replay scores worse, but still far
    # better than no battery (the plan is a real, feasible controller).
    assert ratio_of_sums_score(replayed) >= oracle_6_7.score - 1e-6
    assert np.all(replayed.score >= oracle_6_7.costs.score - 1e-6)
    assert ratio_of_sums_score(replayed) < 0.8


def test_self_consumption_optimum_is_a_tighter_feasible_set(oracle_6_7: OracleResult) -> None:
    pv_only = set_schedules([6, 7], "test", grid_charging=False)
    # A subset of the unrestricted plans, so never better than the full optimum. Ahead of the rule
    # is measured, not implied: the rule means to store only surplus but sizes it by the observed
    # hour's, so it may draw a little from the grid, outside this LP's plans.
    assert pv_only.score >= oracle_6_7.score - 1e-9
    rule = ratio_of_sums_score(run_policy(VecBatteryEnv([6, 7], "test"), POLICIES["rbc_chorus"]))
    assert pv_only.score < rule
    for building, schedule in zip(pv_only.buildings, pv_only.schedules, strict=True):
        surplus = np.maximum(-HourlyData.load(building, "test").noop_net_kwh, 0.0)
        assert np.all(schedule.charge_kwh <= surplus + 1e-9)


def test_set_optimum_uses_the_sets_weights(oracle_6_7: OracleResult) -> None:
    own = [set_schedules([b], "test") for b in (6, 7)]
    # Each building's own optimum is a feasible plan for the set, so the set does at least as well.
    own_as_set = ratio_of_sums_score(Costs.concatenate(o.costs for o in own))
    assert oracle_6_7.score <= own_as_set + 1e-9
    # And no plan beats a building's own optimum on that building's own score.
    bounds = building_bounds([6, 7], "test")
    np.testing.assert_allclose(bounds, [o.score for o in own])
    assert np.all(bounds <= oracle_6_7.costs.score + 1e-9)


def test_savings_share_hand_values() -> None:
    assert savings_share(0.9, 0.6) == pytest.approx(0.25)
    assert savings_share(0.6, 0.6) == pytest.approx(1.0)
    assert savings_share(1.0, 0.6) == 0.0
    assert savings_share(1.2, 0.6) == pytest.approx(-0.5)
    np.testing.assert_allclose(
        savings_share(np.array([0.8, 0.7]), np.array([0.6, 0.5])), [0.5, 0.6]
    )
    assert np.isnan(savings_share(0.9, 1.0))


def test_missing_scipy_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "scipy.optimize", None)  # what `import` sees without scipy
    with pytest.raises(OracleUnavailable, match=r"chorus-ensembles\[train\]"):
        solve(_day(), price_weight=1.0, emission_weight=0.0)


def test_simulate_oracle_and_bound_columns(capsys: pytest.CaptureFixture[str]) -> None:
    assert chorus("--buildings", "7", "--split", "train", "--policy", "oracle", "--json") == 0
    (oracle_row,) = json.loads(capsys.readouterr().out)
    assert oracle_row["score"] == pytest.approx(building_bounds([7], "train")[0], abs=1e-12)
    assert chorus("--buildings", "7", "--split", "train", "--bound", "--json") == 0
    (tou,) = json.loads(capsys.readouterr().out)
    assert tou["hindsight_bound"] == pytest.approx(oracle_row["score"], abs=1e-12)
    expected = (1 - tou["score"]) / (1 - tou["hindsight_bound"])
    assert tou["savings_share"] == pytest.approx(expected)
    assert chorus("--buildings", "7", "--policy", "oracle", "--out", "runs/x") == 2
    assert "--out is not available" in capsys.readouterr().err


def test_simulate_self_consumption_oracle(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ("--buildings", "7", "--split", "train", "--policy", "oracle", "--json")
    assert chorus(*argv, "--no-grid-charging") == 0
    (row,) = json.loads(capsys.readouterr().out)
    pv_only = set_schedules([7], "train", grid_charging=False).score
    assert row["score"] == pytest.approx(pv_only, abs=1e-12)
    assert row["score"] >= building_bounds([7], "train")[0] - 1e-9
    assert chorus("--buildings", "7", "--policy", "oracle", "--no-grid-charging") == 0
    assert "policy oracle (no grid charging)" in capsys.readouterr().out


def test_simulate_refuses_no_grid_charging_for_a_rule(capsys: pytest.CaptureFixture[str]) -> None:
    assert chorus("--buildings", "7", "--policy", "rbc_chorus", "--no-grid-charging") == 2
    assert "--no-grid-charging applies to --policy oracle only" in capsys.readouterr().err
