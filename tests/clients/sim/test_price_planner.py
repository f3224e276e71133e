"""clients.sim.price_planner: the price- and battery-aware planner on hand-solved days.

The hand cases use a deterministic chain (every quantile of hour h's next deficit is the same
number) and a lossless battery, so the best plan can be worked out on paper.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clients.sim.price_planner import DeficitChain, PricePlanner, flat_battery
from clients.sim.sdp import BatteryModel
from tests.clients.sim.test_sdp import SPEC, fitted

EDGES = np.array([0.0])
"""Two bins: a surplus (deficit < 0) and a deficit; the hand cases' chain ignores the bin."""


def chain_of(deficit_kwh: np.ndarray, quantiles: int = 3) -> DeficitChain:
    """Every hour's next deficit is ``deficit_kwh[h]`` for sure, whatever was observed."""
    table = np.broadcast_to(deficit_kwh[:, None, None], (24, len(EDGES) + 1, quantiles))
    return DeficitChain(np.array(table, dtype=np.float64), EDGES)


def ahead(prices_by_clock_hour: np.ndarray, hour: int, hours: int = 24) -> np.ndarray:
    """The prices of the ``hours`` hours from clock ``hour`` on, one home."""
    return prices_by_clock_hour[(hour + np.arange(hours)) % 24][None, :]


def act(
    planner: PricePlanner,
    hour: int,
    deficit_kwh: float,
    stored_kwh: float,
    imports: np.ndarray,
    exports: np.ndarray | None = None,
) -> float:
    """The request, in kWh, of one home whose prices are given by clock hour."""
    export_row = np.zeros(24) if exports is None else exports
    fraction = planner.act(
        [hour],
        [deficit_kwh],
        [stored_kwh],
        ahead(imports, hour, planner.horizon_hours),
        ahead(export_row, hour, planner.horizon_hours),
    )
    return float(fraction[0]) * planner.battery.capacity_kwh


LOSSLESS = flat_battery(6.4, 5.0, efficiency=1.0)


def night_and_evening() -> np.ndarray:
    """0.10 at 0–5, 0.25 by day, an evening from 0.60 at 17:00 falling to 0.40 at 21:00."""
    price = np.full(24, 0.25)
    price[0:6] = 0.10
    price[17:22] = [0.60, 0.55, 0.50, 0.45, 0.40]
    return price


def test_it_charges_in_the_cheap_hours_and_discharges_in_the_dear_ones() -> None:
    """A flat 1 kWh deficit. Every kWh bought at 0.10 saves at least 0.25 later and the day needs
    18 kWh after 6:00, more than the battery holds: in the last cheap hour it fills up (3 kWh
    stored + 3.4 kWh = 6.4). In the evening 3 kWh are best spent in the three dearest hours
    left (18:00 at 0.55, 19:00, 20:00), so at 18:00 it covers exactly that hour's 1 kWh; while
    cheap hours remain it never discharges (a kWh spent now is bought back at the same price)."""
    planner = PricePlanner(chain_of(np.ones(24)), LOSSLESS, horizon_hours=24)
    price = night_and_evening()
    assert act(planner, 5, 1.0, 3.0, price) == pytest.approx(3.4)
    assert act(planner, 18, 1.0, 3.0, price) == pytest.approx(-1.0)
    assert act(planner, 2, 1.0, 5.0, price) == 0.0


def test_an_export_credit_above_the_later_import_makes_it_export_rather_than_store() -> None:
    """A 2 kWh surplus at noon, a 1 kWh deficit in every other hour, import at 0.10 throughout.
    Without an export credit, storing the surplus saves 0.10 a kWh later: it charges exactly
    the 2 kWh (charging more imports at 0.10 what saves 0.10, so no more). With a 0.30 credit
    at noon, exporting earns more than storing saves: it leaves the battery alone."""
    deficit = np.ones(24)
    deficit[12] = -2.0
    planner = PricePlanner(chain_of(deficit), LOSSLESS, horizon_hours=24)
    imports = np.full(24, 0.10)
    assert act(planner, 12, 1.0, 0.0, imports) == pytest.approx(2.0)
    credit = np.zeros(24)
    credit[12] = 0.30
    assert act(planner, 12, 1.0, 0.0, imports, credit) == 0.0


def test_a_negative_price_makes_it_charge_and_import_without_a_deficit() -> None:
    """No deficit at all; the grid pays 0.05 a kWh imported at 3:00: charge all the battery
    takes in the hour (5 kW), though the energy is never needed at home."""
    planner = PricePlanner(chain_of(np.zeros(24)), LOSSLESS, horizon_hours=24)
    imports = np.full(24, 0.20)
    imports[3] = -0.05
    assert act(planner, 3, 0.0, 0.0, imports) == pytest.approx(5.0)
    assert act(planner, 4, 0.0, 0.0, imports) == 0.0  # at 0.20 it buys nothing to keep


def closed_day(battery: BatteryModel) -> tuple[float, float]:
    """(most energy stored, largest hourly charge) over one day from midnight, empty, with the
    night-and-evening tariff and a flat 1 kWh deficit, through the battery's own physics."""
    planner = PricePlanner(chain_of(np.ones(24)), battery, horizon_hours=24)
    price, stored, most, largest = night_and_evening(), 0.0, 0.0, 0.0
    for hour in range(24):
        request = act(planner, hour, 1.0, stored, price)
        after, balance = battery.step(np.array([stored]), np.array([request]))
        stored = float(after[0])
        most, largest = max(most, stored), max(largest, float(balance[0]))
    return most, largest


def test_a_bigger_battery_stores_more_and_a_weaker_one_charges_slower() -> None:
    small = closed_day(flat_battery(3.3, 1.6))
    middle = closed_day(flat_battery(6.4, 5.0))
    big = closed_day(flat_battery(13.5, 5.0))
    assert small[0] < middle[0] < big[0]
    assert big[0] > 10.0  # the night's energy saves at least 0.25 − 0.10 on 18 kWh after 6:00
    assert small[1] <= 1.6 + 1e-12 < middle[1]


def random_chain(seed: int = 0, bins: int = 4, quantiles: int = 6) -> DeficitChain:
    rng = np.random.default_rng(seed)
    table = np.sort(rng.normal(0.5, 1.2, (24, bins, quantiles)), axis=2)
    return DeficitChain(table, np.linspace(-1.0, 1.5, bins - 1))


@pytest.mark.parametrize("one_tariff", [False, True])
def test_a_batch_answers_what_each_row_answers_alone(one_tariff: bool) -> None:
    """Homes with their own prices, and homes on one tariff at one hour (whose plan a batch
    solves once): each row's answer is the same bits alone."""
    planner = PricePlanner(random_chain(), flat_battery(10.0, 5.0, 4.0, 0.92, 0.1))
    rng = np.random.default_rng(1)
    homes = 12
    hour = np.full(homes, 7) if one_tariff else rng.integers(0, 24, homes)
    deficit = rng.normal(0.3, 1.0, homes)
    stored = rng.uniform(0.0, 10.0, homes)
    imports = rng.normal(0.25, 0.1, (1 if one_tariff else homes, 50)) * np.ones((homes, 1))
    exports = rng.uniform(0.0, 0.1, (homes, 50))
    if one_tariff:
        exports[:] = exports[0]
    batch = planner.act(hour, deficit, stored, imports, exports)
    alone = [
        planner.act(
            hour[e : e + 1],
            deficit[e : e + 1],
            stored[e : e + 1],
            imports[e : e + 1],
            exports[e : e + 1],
        )[0]
        for e in range(homes)
    ]
    assert np.array_equal(batch, np.array(alone))
    assert len(set(batch.tolist())) > 1  # the homes' own states still tell them apart


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"imports": np.full((1, 24), np.nan)}, "import_price must be finite"),
        ({"exports": np.full((1, 24), np.inf)}, "export_price must be finite"),
        ({"imports": np.ones((1, 23))}, "covers 23 hours, fewer than the horizon of 24"),
        ({"exports": np.ones((1, 30))}, "must match"),
        ({"imports": np.ones((2, 24))}, r"import_price must be \[homes \(1\), hours\]"),
        ({"stored": [7.0]}, r"stored_kwh must lie in \[0, 6.4\]"),
        ({"hour": [24]}, "hour must be a whole clock hour"),
        ({"deficit": [np.nan]}, "deficit_kwh must be finite"),
        ({"hour": [1, 2]}, r"hour must have one value per home \(1\)"),
    ],
)
def test_bad_inputs_are_refused_by_name(change: dict[str, object], message: str) -> None:
    planner = PricePlanner(chain_of(np.ones(24)), LOSSLESS, horizon_hours=24)
    inputs: dict[str, object] = {
        "hour": [3],
        "deficit": [1.0],
        "stored": [1.0],
        "imports": np.ones((1, 24)),
        "exports": np.zeros((1, 24)),
    }
    inputs.update(change)
    with pytest.raises(ValueError, match=message):
        planner.act(
            inputs["hour"],
            inputs["deficit"],
            inputs["stored"],  # type: ignore[arg-type]
            inputs["imports"],
            inputs["exports"],
        )  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("battery", "knobs", "message"),
    [
        (flat_battery(-1.0, 5.0), {}, "capacity_kwh must be finite and > 0"),
        (flat_battery(6.4, 0.0), {}, "power_kw must be finite and > 0"),
        (flat_battery(6.4, 5.0, -2.0), {}, "discharge_power_kw must be finite and > 0"),
        (flat_battery(6.4, 5.0, efficiency=1.2), {}, "efficiency must be at most 1"),
        (flat_battery(6.4, 5.0, reserve_soc=1.0), {}, r"reserve_kwh must lie in \[0, capacity\)"),
        (LOSSLESS, {"horizon_hours": 0}, "horizon_hours must be at least 1"),
        (LOSSLESS, {"horizon_hours": 2.5}, "horizon_hours must be an integer"),
        (LOSSLESS, {"stored_points": 1}, "stored_points must be at least 2"),
        (LOSSLESS, {"terminal_quantile": 1.5}, r"terminal_quantile must lie in \[0, 1\]"),
    ],
)
def test_bad_batteries_and_knobs_are_refused_by_name(
    battery: BatteryModel, knobs: dict[str, float], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        PricePlanner(chain_of(np.ones(24)), battery, **knobs)  # type: ignore[arg-type]


def test_a_bad_chain_is_refused_by_name() -> None:
    table = chain_of(np.ones(24)).next_deficit_kwh
    with pytest.raises(ValueError, match=r"next_deficit_kwh must be \[24, bins, M\]"):
        PricePlanner(DeficitChain(table[:23], EDGES), LOSSLESS)
    with pytest.raises(ValueError, match="must ascend"):
        PricePlanner(DeficitChain(table * np.arange(3)[::-1], EDGES), LOSSLESS)
    with pytest.raises(ValueError, match="must be finite"):
        PricePlanner(DeficitChain(np.full_like(table, np.nan), EDGES), LOSSLESS)


@settings(max_examples=40, deadline=None)
@given(
    capacity=st.floats(0.5, 20.0),
    charge=st.floats(0.2, 8.0),
    discharge=st.floats(0.2, 8.0),
    efficiency=st.floats(0.6, 1.0),
    reserve=st.floats(0.0, 0.5),
    soc=st.floats(0.0, 1.0),
    hour=st.integers(0, 23),
    deficit=st.floats(-6.0, 6.0),
    horizon=st.integers(1, 30),
    seed=st.integers(0, 2**16),
)
def test_the_action_is_finite_and_within_the_battery(
    capacity: float,
    charge: float,
    discharge: float,
    efficiency: float,
    reserve: float,
    soc: float,
    hour: int,
    deficit: float,
    horizon: int,
    seed: int,
) -> None:
    battery = flat_battery(capacity, charge, discharge, efficiency, reserve)
    planner = PricePlanner(random_chain(seed % 7), battery, horizon_hours=horizon)
    rng = np.random.default_rng(seed)
    imports = rng.normal(0.2, 0.3, (1, horizon))  # negative hours too
    exports = rng.uniform(-0.05, 0.3, (1, horizon))
    stored = soc * capacity
    action = planner.act([hour], [deficit], [stored], imports, exports)
    assert np.isfinite(action).all()
    request = action * capacity
    assert battery.deliverable(np.array([stored]), request) == pytest.approx(request, abs=1e-12)
    assert -discharge - 1e-12 <= request[0] <= charge + 1e-12
    after, _ = battery.step(np.array([stored]), request)
    assert 0.0 <= after[0] <= capacity


def test_the_2022_curves_battery_is_planned_through_its_model() -> None:
    """A battery with the 2022 curves and a reserve: the request never goes below the reserve."""
    curved = replace(
        flat_battery(6.4, 5.0, efficiency=0.9),
        efficiency_knots=np.array([[0.0, 0.83], [0.3, 0.83], [0.7, 0.9], [0.8, 0.9], [1.0, 0.85]]),
        power_knots=np.array([[0.0, 1.0], [0.8, 1.0], [1.0, 0.2]]),
        reserve_kwh=1.0,
    )
    planner = PricePlanner(chain_of(np.full(24, 3.0)), curved, horizon_hours=24)
    dear = np.full(24, 0.5)
    dear[0] = 1.0  # a very dear first hour: discharge all the reserve allows
    request = act(planner, 0, 3.0, 2.0, dear)
    assert request == pytest.approx(-(2.0 - 1.0) * np.sqrt(0.9))


def test_energy_left_after_the_horizon_is_worth_the_prices_given() -> None:
    """A one-hour plan sees only the terminal value −τ·s. A 2 kWh surplus at noon, √η = 0.9:
    with import prices of 0.5 ahead, τ = 0.9 · 0.5, so storing the surplus pays and importing
    more (0.5 a kWh for 0.9 · 0.45 of value) does not: it charges exactly the surplus. With
    prices of 0 a stored kWh is worth nothing and it leaves the battery alone."""
    deficit = np.ones(24)
    deficit[12] = -2.0
    planner = PricePlanner(chain_of(deficit), flat_battery(6.4, 5.0, efficiency=0.81), 1)
    worth = planner.terminal_value_per_kwh(np.full(24, 0.5), np.zeros(24))
    assert worth == pytest.approx(0.45)
    assert act(planner, 12, -2.0, 0.0, np.full(24, 0.5)) == pytest.approx(2.0)
    assert act(planner, 12, -2.0, 0.0, np.zeros(24)) == 0.0


def test_given_the_stationary_dps_weights_it_answers_the_stationary_dps_hand_cases() -> None:
    """`tests/clients/sim/test_sdp.py`'s two hand-solved days, fitted by `clients.sim.sdp.fit`,
    with the policy's own clock-hour weights as the prices: the same answers (0.6 kWh stored,
    1 kWh discharged)."""
    surplus = np.zeros(24)
    surplus[8:12] = -0.6
    surplus[18:21] = 1.0
    evening = np.zeros(24)
    evening[8:12] = -1.2
    evening[18:24] = 1.0
    price = np.ones(24)
    price[18:21] = 2.0
    price[21:24] = 1.5
    for deficit, prices, hour, observed, soc, expected in (
        (surplus, np.ones(24), 9, -0.6, 0.0, 0.6),
        (evening, price, 19, 1.0, 0.5, -1.0),
    ):
        policy = fitted(deficit, prices)
        planner = PricePlanner(DeficitChain.from_policy(policy), policy.battery)
        request = act(planner, hour, observed, soc * SPEC.capacity_kwh, policy.hour_weight)
        assert request == pytest.approx(expected)
