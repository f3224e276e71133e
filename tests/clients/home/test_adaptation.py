"""Per-home adaptation (`clients.home.adaptation`, issue #29.4): the scale-as-battery claim
checked against `bundles.planning` itself, the fit on hand-computed histories, hypothesis
properties (equivariance, bounds, no history = the zero-shot battery) and the fit read back from
a real SQLite store across a reopen with a corrupt row."""

from __future__ import annotations

import sqlite3
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bundles.planning import BatteryModel, DeficitChain, HomeBattery, PricePlanner
from clients.home.adaptation import (
    MIN_HISTORY_DAYS,
    WINDOW_DAYS,
    adapted_battery,
    fit_scale,
    history_series,
    pinball_losses,
    planner_battery,
    scale_grid,
    scaled_battery,
    scaled_model,
)
from clients.home.profile import profile_from_dict
from clients.home.store import DEFAULT_MAX_ROWS_PER_HOME, HomeStore, StoredMessage

EDGES = np.array([-1.0, -0.25, 0.0, 0.5, 1.5])


def _random_chain(seed: int = 0) -> DeficitChain:
    rng = np.random.default_rng(seed)
    return DeficitChain(np.sort(rng.normal(0.5, 1.0, (24, len(EDGES) + 1, 8)), axis=2), EDGES)


def _flat_chain(quantile_kwh: float = 1.0) -> DeficitChain:
    """Every (hour, bin) predicts the quantiles (q, q): hand-computable losses."""
    return DeficitChain(np.full((24, 2, 2), quantile_kwh), np.array([0.0]))


def _plans(
    planner: PricePlanner, deficit: np.ndarray, soc: np.ndarray, seed: int
) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    homes, hours = len(deficit), planner.horizon_hours
    imports = rng.uniform(-0.05, 0.5, (homes, hours))
    exports = np.minimum(imports, rng.uniform(0.0, 0.1, (homes, hours)))
    clock = rng.integers(0, 24, homes)
    return clock, soc * planner.battery.capacity_kwh, imports, exports


@pytest.mark.parametrize("scale", [2.0, 0.5, 2.0**0.25])
@pytest.mark.parametrize("curves", ["flat", "citylearn"])
def test_a_scaled_deficit_plans_like_a_battery_divided_by_the_scale(
    scale: float, curves: str
) -> None:
    """Planning the chain × s (quantiles and bin edges) with battery (C, P) on deficit D gives the
    actions of the chain with (C/s, P/s) on D/s: bit for bit for powers of two, to float
    rounding otherwise; with prices, export credit, a reserve, an efficiency below 1, unequal
    charge and discharge limits or CityLearn's power and efficiency curves."""
    chain = _random_chain()
    home = HomeBattery(6.4, 5.0, 3.5, reserve_soc=0.1, efficiency=0.85)
    battery = home.model()
    if curves == "citylearn":
        battery = BatteryModel(
            6.4, 5.0, 0.9, np.array([[0, 0.83], [0.3, 0.83], [0.7, 0.9], [0.8, 0.9], [1, 0.85]]),
            np.array([[0, 1], [0.8, 1], [1, 0.2]]), reserve_kwh=0.5,
        )  # fmt: skip
    small = scaled_model(battery, scale) if curves == "citylearn" else scaled_battery(home, scale)
    big = DeficitChain(chain.next_deficit_kwh * scale, chain.deficit_edges_kwh * scale)
    planner = PricePlanner(big, battery, horizon_hours=24)
    adapted = PricePlanner(chain, small if curves == "citylearn" else small.model(), 24)  # type: ignore[arg-type]
    rng = np.random.default_rng(1)
    deficit = rng.normal(0.5, 1.5, 200) * scale
    soc = rng.uniform(0.0, 1.0, 200)
    clock, stored, imports, exports = _plans(planner, deficit, soc, seed=2)
    actions = planner.act(clock, deficit, stored, imports, exports)
    again = adapted.act(clock, deficit / scale, stored / scale, imports, exports)
    if scale in (2.0, 0.5):
        np.testing.assert_array_equal(actions, again)
    else:
        np.testing.assert_allclose(actions, again, rtol=0.0, atol=1e-12)
    assert np.ptp(actions) > 0.1  # the plans differ between homes: the check is not vacuous


def test_the_pinball_losses_and_the_fit_on_a_hand_computed_history() -> None:
    """Chain quantiles (1, 1) at levels ¼, ¾; a home whose deficit is always 2 kWh: the loss of
    scale s is mean(¼, ¾)·(2 − s) = (2 − s)/2 for s ≤ 2, so s = 1 costs 0.5, √2 costs
    0.2929 and 2 costs 0: the fit is 2."""
    chain = _flat_chain()
    hours = np.arange(24 * 20) % 24
    deficit = np.full(len(hours), 2.0)
    losses = pinball_losses(hours[:-1], deficit[:-1], deficit[1:], chain, np.array([1.0, 2**0.5]))
    np.testing.assert_allclose(losses, [0.5, (2 - 2**0.5) / 2], rtol=1e-12)
    follows = np.ones(len(hours) - 1, bool)
    assert fit_scale(hours, deficit, follows, chain) == 2.0
    # 4 kWh is beyond the grid's 2: the fit stops at the bound. 1.5 kWh: the loss is |1.5 − s|/2
    # either side, 0.043 at 2^(2/4) = 1.414 and 0.091 at 2^(3/4) = 1.682; 0.1 kWh: the bound ½.
    assert fit_scale(hours, np.full(len(hours), 4.0), follows, chain) == 2.0
    assert fit_scale(hours, np.full(len(hours), 1.5), follows, chain) == 2.0**0.5
    assert fit_scale(hours, np.full(len(hours), 0.1), follows, chain) == 0.5


def test_too_little_history_is_exactly_the_zero_shot_battery() -> None:
    chain, battery = _flat_chain(), HomeBattery(10.0, 5.0, 4.0, 0.2, 0.92)
    rows = MIN_HISTORY_DAYS * 24  # rows, so one pair fewer than needed
    hours, deficit = np.arange(rows) % 24, np.full(rows, 2.0)
    assert fit_scale(hours, deficit, np.ones(rows - 1, bool), chain) == 1.0
    assert fit_scale(hours[:0], deficit[:0], np.ones(0, bool), chain) == 1.0
    # Enough rows but a gap every other hour: too few pairs of consecutive hours.
    gaps = np.arange(2 * rows - 2) % 2 == 0  # rows − 1 pairs among 2·rows − 1 rows
    assert fit_scale(np.arange(2 * rows - 1) % 24, np.full(2 * rows - 1, 2.0), gaps, chain) == 1.0
    assert scaled_battery(battery, 1.0) is battery
    profile = profile_from_dict(_PROFILE)
    fitted = adapted_battery([], battery, chain, profile, NOW)
    assert fitted.scale == 1.0 and fitted.battery is battery and fitted.pairs == 0


def test_the_fit_refuses_inconsistent_histories() -> None:
    chain = _flat_chain()
    with pytest.raises(ValueError, match="N − 1"):
        fit_scale(np.zeros(3, np.int64), np.zeros(3), np.ones(3, bool), chain)
    with pytest.raises(ValueError, match="not finite"):
        fit_scale(np.zeros(3, np.int64), np.array([0.0, np.nan, 1.0]), np.ones(2, bool), chain)
    with pytest.raises(ValueError, match="contain 1"):
        fit_scale(np.zeros(3, np.int64), np.zeros(3), np.ones(2, bool), chain, scales=[0.5, 2.0])
    with pytest.raises(ValueError, match="finite and > 0"):
        scaled_battery(HomeBattery(5.0, 2.0), 0.0)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), octaves=st.integers(-3, 3))
def test_losses_are_equivariant_and_the_fit_is_bounded(seed: int, octaves: int) -> None:
    """A history 2^k times larger has 2^k times the losses at 2^k times the scales (exactly),
    so its fit on the grid is 2^k times the fit on the grid / 2^k; every fit is on the grid
    ½ … 2."""
    rng = np.random.default_rng(seed)
    chain = _random_chain(seed % 7)
    rows = 24 * (MIN_HISTORY_DAYS + 2)
    hours = rng.integers(0, 24, rows)
    deficit = rng.normal(rng.uniform(-0.5, 1.0), rng.uniform(0.2, 2.0), rows)
    follows = rng.uniform(size=rows - 1) < 0.98
    factor, grid = 2.0**octaves, scale_grid()
    losses = pinball_losses(hours[:-1], deficit[:-1], deficit[1:], chain, grid)
    scaled = pinball_losses(
        hours[:-1], deficit[:-1] * factor, deficit[1:] * factor, chain, grid * factor
    )
    np.testing.assert_array_equal(scaled, losses * factor)
    assert fit_scale(hours, deficit, follows, chain) in grid
    larger = fit_scale(hours, deficit * factor, follows, chain)
    assert larger in grid
    if abs(octaves) <= 1 and len(np.unique(losses)) == len(losses):  # grid / 2^k holds 1
        shifted = fit_scale(hours, deficit, follows, chain, scales=grid / factor)
        assert larger == shifted * factor


# ---- from the store's readings ------------------------------------------------------------------

NOW = datetime(2023, 3, 1, 0, tzinfo=UTC)
_PROFILE: dict[str, Any] = {
    "capacity_kwh": 10.0,
    "charge_power_kw": 5.0,
    "discharge_power_kw": 4.0,
    "timezone": "Europe/Berlin",
    "tariff": {"import_per_kwh": 0.3},
}


def _reading(end: datetime, load: float, pv: float) -> dict[str, Any]:
    return {"timestamp": end.isoformat(), "load_kwh": load, "pv_kwh": pv, "soc": 0.5}


def test_history_series_reads_the_contract_hours_gaps_and_unreadable_rows() -> None:
    """Local hours (Berlin, UTC+1 in winter), load − PV, net + battery readings, a gap, a reading
    that cannot be read, and nothing at or after `now`."""
    profile = profile_from_dict(_PROFILE)
    start = datetime(2023, 2, 1, 10, tzinfo=UTC)  # the hour ending 11:00 local
    hours = [start + timedelta(hours=h) for h in range(5)]
    net = {"timestamp": hours[1].isoformat(), "pv_kwh": 1.0, "soc": 0.5}
    net |= {"net_kwh": 0.5, "battery_kwh": -0.5}  # load = net + pv − battery = 2.0
    history = [
        (hours[0], _reading(hours[0], 1.0, 0.25)),
        (hours[1], net),
        (hours[2], {"timestamp": hours[2].isoformat(), "pv_kwh": 1.0}),  # no load: left out
        (hours[3], _reading(hours[3], 0.5, 1.5)),
        (hours[4], _reading(hours[4], 3.0, 0.0)),
        (NOW, _reading(NOW, 9.0, 0.0)),  # not before now
    ]
    clock, deficit, follows = history_series(history, profile, NOW)
    np.testing.assert_array_equal(clock, [11, 12, 14, 15])  # acted on: the hour after each
    np.testing.assert_allclose(deficit, [0.75, 1.0, -1.0, 3.0])
    np.testing.assert_array_equal(follows, [True, False, True])


def _store_hours(store: HomeStore, home: str, days: int, load: float) -> None:
    message = (StoredMessage(f"chorus/{home}/setpoint", "{}", True, None),)
    first = NOW - timedelta(days=days)
    with store.transaction():
        for h in range(days * 24):
            end = first + timedelta(hours=h)
            store.put(home, end, _reading(end, load, 0.0), message)


def test_the_fit_from_a_reopened_store_skips_a_corrupt_row(tmp_path: Path) -> None:
    """A home that always draws 2 kWh, stored over the window, reopened: s = 2, its battery is
    (C/2, P/2, same reserve and efficiency), and a corrupt row only breaks two pairs."""
    path = tmp_path / "state.db"
    store = HomeStore(path)
    _store_hours(store, "h1", WINDOW_DAYS, load=2.0)
    _store_hours(store, "h2", MIN_HISTORY_DAYS - 1, load=2.0)  # too short: zero-shot
    store.close()
    corrupt = int((NOW - timedelta(days=3)).timestamp())
    with sqlite3.connect(path) as db:
        db.execute(
            "UPDATE hours SET reading = '{no' WHERE home = 'h1' AND hour_utc = ?", (corrupt,)
        )
    again = HomeStore(path)
    history = again.history("h1")
    assert len(history) == WINDOW_DAYS * 24 - 1
    profile, chain = profile_from_dict(_PROFILE), _flat_chain()
    battery = HomeBattery(10.0, 5.0, 4.0, reserve_soc=0.1, efficiency=0.9)
    fitted = adapted_battery(history, battery, chain, profile, NOW)
    assert fitted.scale == 2.0 and fitted.pairs == WINDOW_DAYS * 24 - 3
    assert fitted.battery == HomeBattery(5.0, 2.5, 2.0, reserve_soc=0.1, efficiency=0.9)
    assert fitted.context_battery() == {
        "capacity_kwh": 5.0, "charge_kw": 2.5, "discharge_kw": 2.0, "reserve_soc": 0.1,
        "efficiency": 0.9,
    }  # fmt: skip
    assert fitted.observed_kwh(3.0) == 1.5
    short = adapted_battery(again.history("h2"), battery, chain, profile, NOW)
    assert short.scale == 1.0 and short.battery is battery
    assert planner_battery(profile) == HomeBattery(10.0, 5.0, 4.0, reserve_soc=0.0, efficiency=0.9)


def test_the_store_keeps_the_window_by_default() -> None:
    assert DEFAULT_MAX_ROWS_PER_HOME >= WINDOW_DAYS * 24
