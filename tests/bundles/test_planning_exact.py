"""The price planner's answers are those of its first implementation, bit for bit (issue #29.3).

The planner was made faster (`PlannerTables`' layouts, fewer passes per hour of the plan, an exact
quantile for τ, fewer small operations in the decision); a served bundle's actions must not move
(tests/service/test_runtime_exact.py, the zoo's cached home column and ``PLANNER_VERSION`` in
tools/world_zoo.py assume so). The reference here is that first implementation, kept as it was:
tables in the layouts [j, i, bin] built from the definition (the cell-by-cell sum), the backward
induction of whole arrays with ``np.quantile`` for τ, and the decision's array operations. Values
are compared with == (a zero may differ in sign, nothing else), actions byte for byte.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import clients.sim.sdp
from bundles import planning
from bundles.manifest import PRICE_PLANNER_FILE, open_price_planner, read_manifest
from bundles.planning import DeficitChain, HomeBattery, HomeContext, PricePlanner
from service.settings import embedded_model_dir
from tests.bundles.test_planning import BATTERIES, cell_by_cell_expected_import, sampled_hour


@dataclass(frozen=True)
class ReferenceTables:
    """The tables in their first layouts: G [24, S_j, S_i, bins], b and +inf/0 [S_j, S_i, 1]."""

    stored_kwh: np.ndarray
    balance_kwh: np.ndarray
    unreachable: np.ndarray
    expected_import_kwh: np.ndarray
    mean_deficit_kwh: np.ndarray
    transition: np.ndarray


def reference_tables(
    chain: DeficitChain, battery: planning.BatteryModel, points: int
) -> ReferenceTables:
    """`build_tables` as first written, G summed cell by cell (the definition)."""
    stored, after, balance = sampled_hour(battery, points)
    balance_kwh, within = planning.grid_balances(stored, after, balance)  # [i, j]
    unreachable = np.where(within, 0.0, np.inf).T[:, :, None]
    balance_kwh = balance_kwh.T[:, :, None]
    quantiles = chain.next_deficit_kwh
    bins = quantiles.shape[1]
    following = chain.bin(quantiles)
    return ReferenceTables(
        stored,
        balance_kwh,
        unreachable,
        cell_by_cell_expected_import(quantiles, balance_kwh[:, :, 0]),
        quantiles.mean(axis=2),
        (following[..., None] == np.arange(bins)).mean(axis=2),
    )


def reference_interp(values: np.ndarray, stored_kwh: np.ndarray, step_kwh: float) -> np.ndarray:
    points = values.shape[-1]
    position = np.clip(stored_kwh / step_kwh, 0.0, points - 1.0)
    low = np.minimum(np.floor(position).astype(np.int64), points - 2)
    frac = position - low
    below = np.take_along_axis(values, low, axis=-1)
    above = np.take_along_axis(values, low + 1, axis=-1)
    result: np.ndarray = below * (1.0 - frac) + above * frac
    return result


def reference_values(
    planner: PricePlanner,
    tables: ReferenceTables,
    hour: int,
    imports: np.ndarray,
    exports: np.ndarray,
) -> np.ndarray:
    """`PricePlanner.values` as first written."""
    level = planner.terminal_quantile
    worth = max(float(np.quantile(imports, level)), float(np.quantile(exports, level)))
    tau = float(np.sqrt(planner.battery.efficiency)) * max(worth, 0.0)
    bins = tables.transition.shape[1]
    terminal = -tau * tables.stored_kwh
    value = np.broadcast_to(terminal[:, None], (len(tables.stored_kwh), bins))
    for k in range(planner.horizon_hours - 1, 0, -1):
        h = (hour + k) % 24
        future = value @ tables.transition[h].T
        cost = (imports[k] - exports[k]) * tables.expected_import_kwh[h]
        cost += exports[k] * tables.balance_kwh + tables.unreachable
        cost += future[:, None, :]
        value = cost.min(axis=0) + exports[k] * tables.mean_deficit_kwh[h]
    return value


def reference_act(
    planner: PricePlanner,
    tables: ReferenceTables,
    hour: int,
    deficit_kwh: float,
    stored: float,
    imports: np.ndarray,
    exports: np.ndarray,
) -> tuple[float, np.ndarray]:
    """(`PricePlanner.act` of one home as first written, its plan's values)."""
    battery = planner.battery
    values = reference_values(planner, tables, hour, imports, exports)
    deficit_bin = int(planner.chain.bin(np.array([deficit_kwh]))[0])
    following = planner.chain.next_deficit_kwh[hour, deficit_bin]
    next_value = values @ tables.transition[hour, deficit_bin]
    discharge_kw = battery.discharge_power_kw or battery.power_kw
    grid = np.linspace(-discharge_kw, battery.power_kw, planning.ACTION_GRID_POINTS)
    requests = np.concatenate([grid, np.clip(-following, -discharge_kw, battery.power_kw)])
    after, balance = battery.step(np.full(len(requests), stored), requests)
    imported = np.maximum(following[:, None] + balance, 0.0).mean(axis=0)
    spread = imports[0] - exports[0]
    future = reference_interp(next_value[None, :], after[None, :], tables.stored_kwh[1])[0]
    costs = spread * imported + exports[0] * balance + future
    best = costs.min()
    tied = costs <= best + planning.TIE_TOLERANCE * (1.0 + abs(best))
    chosen = requests[np.argmin(np.where(tied, np.abs(requests), np.inf))]
    delivered = battery.deliverable(np.array([stored]), np.array([chosen]))[0]
    return float(delivered / battery.capacity_kwh), values


@cache
def battery_2022() -> planning.BatteryModel:
    """The 2022 battery with its efficiency and capacity-power curves (not flat)."""
    return clients.sim.sdp.default_policy().battery


@st.composite
def plans(draw: st.DrawFn) -> dict[str, object]:
    """A chain, battery, knobs and a few homes with prices that exercise every branch: import
    prices with negative hours and repeats, export credits none, flat, hourly (some hours 0,
    some below 0) or equal to the import price (a spread of 0), and carbon priced or not."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    bins, quantiles = draw(st.integers(1, 6)), draw(st.integers(1, 8))
    chain = DeficitChain(
        np.sort(rng.normal(0.4, 1.2, (24, bins, quantiles)), axis=2),
        np.sort(rng.choice(np.linspace(-1.0, 2.0, 31), bins - 1, replace=False)),
    )
    use_2022 = draw(st.booleans()) and draw(st.booleans())
    battery = battery_2022() if use_2022 else draw(BATTERIES).model()
    horizon = draw(st.integers(1, 48))
    hours = horizon + draw(st.integers(0, 24))
    homes = draw(st.integers(1, 3))
    imports = rng.normal(0.2, 0.15, (homes, hours))  # some hours below 0
    if draw(st.booleans()):  # a time-of-use tariff: few distinct prices
        imports = np.round(imports * 4.0) / 4.0
    credit = draw(st.sampled_from(["none", "flat", "hourly", "import"]))
    exports = {
        "none": np.zeros((homes, hours)),
        "flat": np.full((homes, hours), draw(st.sampled_from([0.05, 0.08, -0.01]))),
        "hourly": np.where(rng.random((homes, hours)) < 0.3, 0.0, rng.normal(0.05, 0.05)),
        "import": imports,
    }[credit]
    if credit == "hourly" and draw(st.booleans()):
        exports = np.where(exports == 0.0, -0.0, exports)
    if draw(st.booleans()):  # carbon priced: p + λ·c (bundles.planning.carbon_priced)
        carbon = rng.uniform(0.05, 0.6, (homes, hours))
        imports = planning.carbon_priced(imports, carbon, draw(st.floats(0.0, 0.5)))
    return {
        "planner": PricePlanner(
            chain,
            battery,
            horizon,
            draw(st.integers(2, 33)),
            draw(st.sampled_from([0.0, 0.25, 0.5, 1.0, 0.37])),
        ),
        "hour": rng.integers(0, 24, homes),
        "deficit": rng.normal(0.4, 1.5, homes),
        "stored": np.where(
            rng.random(homes) < 0.2,
            rng.choice([0.0, battery.capacity_kwh], homes),
            rng.uniform(0.0, battery.capacity_kwh, homes),
        ),
        "imports": imports,
        "exports": np.ascontiguousarray(exports),
    }


@settings(max_examples=120, deadline=None)
@given(case=plans())
def test_values_and_actions_are_the_first_implementations(case: dict[str, object]) -> None:
    planner = case["planner"]
    assert isinstance(planner, PricePlanner)
    hour, deficit, stored = (np.asarray(case[k]) for k in ("hour", "deficit", "stored"))
    imports, exports = np.asarray(case["imports"]), np.asarray(case["exports"])
    tables = reference_tables(planner.chain, planner.battery, len(planner.tables.stored_kwh))
    expected = []
    for e in range(len(hour)):
        action, values = reference_act(
            planner,
            tables,
            int(hour[e]),
            float(deficit[e]),
            float(stored[e]),
            imports[e],
            exports[e],
        )
        got = planner.values(int(hour[e]), imports[e], exports[e])
        assert got.shape == values.shape
        assert np.array_equal(got, values), e  # == : a zero may differ in sign only
        expected.append(action)
    actions = planner.act(hour, deficit, stored, imports, exports)
    assert actions.tobytes() == np.array(expected).tobytes()


@settings(max_examples=200, deadline=None)
@given(
    values=st.lists(
        st.floats(-1e3, 1e3) | st.sampled_from([0.0, -0.0, 0.25, 0.25]), min_size=1, max_size=80
    ),
    level=st.floats(0.0, 1.0) | st.sampled_from([0.0, 0.25, 0.5, 0.75, 1.0]),
)
def test_the_linear_quantile_is_numpys(values: list[float], level: float) -> None:
    array = np.array(values)
    assert planning.linear_quantile(array, level) == float(np.quantile(array, level))


def test_the_linear_quantile_is_numpys_on_many_price_series() -> None:
    """Numpy's two ways to weigh the neighbours differ in the last bit for ~1 in 100 series of
    prices; 5000 series catch a quantile that weighs them the other way."""
    rng = np.random.default_rng(7)
    for _ in range(5000):
        prices = rng.normal(0.2, 0.1, int(rng.integers(1, 80)))
        level = float(rng.choice([0.25, 0.37, 0.5, 0.75, 0.9, float(rng.random())]))
        assert planning.linear_quantile(prices, level) == float(np.quantile(prices, level))


def test_the_quantile_by_hand() -> None:
    """(n − 1)·q = 3·0.25 = 0.75 between 1 and 2 (sorted): weight ≥ 0.5, so 2 − 1·0.25 = 1.75;
    q = 0.1 → 0.3 between 1 and 2: 1 + 1·0.3 = 1.3; q = 1 → the largest."""
    prices = np.array([4.0, 2.0, 1.0, 8.0])
    assert planning.linear_quantile(prices, 0.25) == 1.75
    assert planning.linear_quantile(prices, 0.1) == 1.3
    assert planning.linear_quantile(prices, 1.0) == 8.0


HOME = embedded_model_dir() / "home"
REQUESTS = 300


def test_the_embedded_home_bundle_answers_as_first_written() -> None:
    """The home bundle's served planner (`open_price_planner`) on a few hundred random requests,
    each row with its own context (1–72 prices, credits none, flat or hourly, the default or
    another battery, carbon or not), against the first implementation row by row."""
    manifest = read_manifest(HOME)
    served = open_price_planner(manifest, (HOME / PRICE_PLANNER_FILE).read_bytes())
    names = manifest.observation.names
    columns = [names.index(n) for n in planning.PLANNED_INPUTS]
    rng = np.random.default_rng(29)
    observations = np.zeros((REQUESTS, len(names)), np.float32)
    observations[:, columns[0]] = rng.integers(1, 25, REQUESTS)
    observations[:, columns[1]] = rng.uniform(0.0, 4.0, REQUESTS)
    observations[:, columns[2]] = rng.uniform(0.0, 3.0, REQUESTS)
    observations[:, columns[3]] = rng.uniform(0.0, 1.0, REQUESTS)
    batteries = (None, HomeBattery(13.5, 5.0), HomeBattery(3.3, 1.6, 2.5, 0.1, 0.92))
    contexts = []
    for row in range(REQUESTS):
        hours = int(rng.integers(1, 73))
        credit = row % 3
        exports = (
            None
            if credit == 0
            else np.full(hours, 0.06)
            if credit == 1
            else rng.uniform(0, 0.1, 30)
        )
        carbon = rng.uniform(0.1, 0.5, 24) if row % 4 == 0 else None
        contexts.append(
            HomeContext(
                rng.normal(0.25, 0.1, hours),
                exports,
                batteries[(row // 3) % 3],
                carbon,
                0.2 if carbon is not None else 0.0,
            )
        )
    got = served.actions(observations, contexts)
    planned = {}
    for row, home in enumerate(contexts):
        battery = home.battery or served.default_battery
        if battery not in planned:
            planner = served.planner_for(battery)
            planned[battery] = (planner, reference_tables(planner.chain, planner.battery, 33))
        planner, tables = planned[battery]
        obs = observations[row, columns].astype(np.float64)
        imports, exports = served._prices(observations, row, home)  # the padding is not tested
        action, _ = reference_act(
            planner,
            tables,
            int(planning.next_clock_hour(obs[:1])[0]),
            float(obs[1] - obs[2]),
            float(np.clip(obs[3], 0.0, 1.0) * battery.capacity_kwh),
            imports,
            exports,
        )
        assert got[row, 0].tobytes() == np.float32(action).tobytes(), row
