"""clients.sim.sdp: the stochastic-DP controller on hand-solved days and on the real data."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clients.sim.baselines import rbc_chorus
from clients.sim.battery import BatteryParams, initial_state, step_battery
from clients.sim.citylearn_data import OBSERVATION_NAMES, load_building
from clients.sim.costs import ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.sdp import (
    HISTORY_FIELDS,
    SIZE_SCALES,
    BatteryModel,
    SdpPolicy,
    default_policy,
    fit,
    fit_on,
    history_pairs,
    observation_pairs,
    scaled_pairs,
)
from clients.sim.splits import sources
from clients.sim.vec_env import VecBatteryEnv
from tests import REPO_ROOT

SPEC = load_building(1).battery
COLUMN = {name: i for i, name in enumerate(OBSERVATION_NAMES)}


def day_rows(
    deficit_kwh: np.ndarray, price: np.ndarray, days: int = 30, soc: float = 0.0
) -> np.ndarray:
    """Observation rows of ``days`` identical days: row k of a day covers clock hour k.

    CityLearn's ``hour`` of a row covering clock hour k is k + 1 (`clients.sim.baselines`).
    """
    rows = np.zeros((days * 24, len(OBSERVATION_NAMES)))
    clock = np.tile(np.arange(24), days)
    rows[:, COLUMN["hour"]] = clock + 1
    rows[:, COLUMN["non_shiftable_load"]] = np.maximum(deficit_kwh[clock], 0.0)
    rows[:, COLUMN["solar_generation"]] = np.maximum(-deficit_kwh[clock], 0.0)
    rows[:, COLUMN["electricity_pricing"]] = price[clock]
    rows[:, COLUMN["carbon_intensity"]] = price[clock]
    rows[:, COLUMN["electrical_storage_soc"]] = soc
    return rows


def fitted(deficit_kwh: np.ndarray, price: np.ndarray) -> SdpPolicy:
    rows = day_rows(deficit_kwh, price)
    return fit(rows[:-1], rows[1:], SPEC, days=10)


def observation(clock_hour_of_next_row: int, deficit_kwh: float, soc: float) -> np.ndarray:
    row = np.zeros((1, len(OBSERVATION_NAMES)))
    row[0, COLUMN["hour"]] = clock_hour_of_next_row  # the observed row covers the hour before
    row[0, COLUMN["non_shiftable_load"]] = max(deficit_kwh, 0.0)
    row[0, COLUMN["solar_generation"]] = max(-deficit_kwh, 0.0)
    row[0, COLUMN["electrical_storage_soc"]] = soc
    return row


def test_it_stores_exactly_the_surplus_when_every_stored_kwh_is_needed() -> None:
    """Flat prices, 0.6 kWh of PV surplus in hours 8–11, a 1 kWh deficit in hours 18–20.

    The day's surplus is less than its deficit, so a kWh not stored is lost, and a kWh charged
    from the grid only loses energy (no price spread): store exactly the surplus.
    """
    deficit = np.zeros(24)
    deficit[8:12] = -0.6
    deficit[18:21] = 1.0
    policy = fitted(deficit, np.ones(24))
    # Observing hour 8's surplus (the row before 9:00), empty battery.
    assert policy(observation(9, -0.6, 0.0))[0] * SPEC.capacity_kwh == pytest.approx(0.6)


def test_it_discharges_exactly_the_deficit_of_the_dearest_hours() -> None:
    """1.2 kWh of surplus in hours 8–11; a 1 kWh deficit in hours 18–20 at price 2 and 21–23 at
    price 1.5. The battery cannot cover all six, so a kWh exported is a kWh imported later at 1.5,
    and a kWh kept from an hour at 2 saves only 1.5 later: discharge exactly the deficit.
    """
    deficit = np.zeros(24)
    deficit[8:12] = -1.2
    deficit[18:24] = 1.0
    price = np.ones(24)
    price[18:21] = 2.0
    price[21:24] = 1.5
    policy = fitted(deficit, price)
    # Observing hour 18's deficit (the row before 19:00), half full.
    assert policy(observation(19, 1.0, 0.5))[0] * SPEC.capacity_kwh == pytest.approx(-1.0)


def test_a_price_spread_makes_it_charge_from_the_grid() -> None:
    """A flat 1 kWh load, price 1 in hours 0–11 and 4 after: charging at 1 to save 4 pays."""
    price = np.where(np.arange(24) < 12, 1.0, 4.0)
    policy = fitted(np.ones(24), price)
    assert policy(observation(3, 1.0, 0.0))[0] > 0.0
    # The last dear hour (23:00–24:00), nearly full: cover it, export nothing.
    assert policy(observation(23, 1.0, 0.9))[0] * SPEC.capacity_kwh == pytest.approx(-1.0)


def test_no_spread_no_grid_charging() -> None:
    policy = fitted(np.ones(24), np.ones(24))
    assert policy(observation(3, 1.0, 0.0))[0] == 0.0


def test_the_battery_model_is_the_simulators_first_hour() -> None:
    """Against `step_battery` from a fresh battery at the same stored energy (no wear yet)."""
    model = BatteryModel.from_spec(SPEC)
    params = BatteryParams.from_specs([SPEC])
    for soc in (0.0, 0.3, 0.85, 1.0):
        for request_kwh in (-5.0, -1.3, 0.0, 0.7, 2.5, 5.0):
            state = initial_state(params)._replace(soc=np.array([soc]))
            after_state, balance = step_battery(state, np.array([request_kwh / 6.4]), params)
            after, model_balance = model.step(np.array([soc * 6.4]), np.array([request_kwh]))
            assert model_balance[0] == pytest.approx(balance[0], abs=1e-5)
            assert after[0] == pytest.approx(after_state.soc[0] * 6.4, abs=1e-5)


def test_too_few_pairs_are_refused() -> None:
    rows = day_rows(np.ones(24), np.ones(24), days=5)
    with pytest.raises(ValueError, match="every clock hour needs 20"):
        fit(rows[:-1], rows[1:], SPEC)


def test_a_non_finite_observation_is_refused() -> None:
    rows = day_rows(np.ones(24), np.ones(24))
    rows[5, COLUMN["non_shiftable_load"]] = np.nan
    with pytest.raises(ValueError, match="must be finite"):
        fit(rows[:-1], rows[1:], SPEC)


def test_no_import_is_refused() -> None:
    rows = day_rows(-np.ones(24), np.ones(24))
    with pytest.raises(ValueError, match="import nothing"):
        fit(rows[:-1], rows[1:], SPEC)


@pytest.fixture(scope="module")
def fold1() -> SdpPolicy:
    return fit_on(sources(1), "train", days=10)


@settings(max_examples=60, deadline=None)
@given(
    rows=st.lists(
        st.tuples(
            st.integers(1, 24),
            st.floats(0.0, 12.0),
            st.floats(0.0, 12.0),
            st.floats(-0.5, 1.5),
        ),
        min_size=1,
        max_size=8,
    )
)
def test_actions_are_finite_and_within_the_battery(
    fold1: SdpPolicy, rows: list[tuple[int, float, float, float]]
) -> None:
    obs = np.zeros((len(rows), len(OBSERVATION_NAMES)))
    for i, (hour, load, pv, soc) in enumerate(rows):
        obs[i, [COLUMN["hour"], COLUMN["non_shiftable_load"], COLUMN["solar_generation"]]] = (
            hour,
            load,
            pv,
        )
        obs[i, COLUMN["electrical_storage_soc"]] = soc
    action = fold1(obs)
    assert np.all(np.isfinite(action))
    assert np.all(np.abs(action) <= SPEC.nominal_power_kw / SPEC.capacity_kwh + 1e-12)


def test_an_unreadable_row_gets_nothing_and_leaves_the_others(fold1: SdpPolicy) -> None:
    rows = np.repeat(observation(20, 1.0, 0.5), 5, axis=0)
    for i, name in enumerate(("hour", "non_shiftable_load", "solar_generation")):
        rows[i, COLUMN[name]] = (np.nan, np.inf, -np.inf)[i]
    rows[3, COLUMN["electrical_storage_soc"]] = np.nan
    actions = fold1(rows)
    assert actions[:4].tolist() == [0.0] * 4
    assert actions[4] == fold1(rows[4:])[0] < 0.0  # the readable row: a discharge at 20:00


def test_save_and_load_answer_the_same(fold1: SdpPolicy, tmp_path: Path) -> None:
    fold1.save(tmp_path / "sdp.npz")
    loaded = SdpPolicy.load(tmp_path / "sdp.npz")
    original = run_policy(VecBatteryEnv([6, 7], "test"), fold1)
    again = run_policy(VecBatteryEnv([6, 7], "test"), loaded)
    assert np.array_equal(original.price_cost, again.price_cost)
    assert np.array_equal(original.emission_cost, again.emission_cost)


def test_fitted_on_fold_1_sources_it_beats_the_rule_on_a_target(fold1: SdpPolicy) -> None:
    """Building 7 (a fold-1 target, never fitted on), test months: spiky load, where the rule's
    persistence guess loses most (research/training/sdp/)."""
    sdp = ratio_of_sums_score(run_policy(VecBatteryEnv([7], "test"), fold1))
    rule = ratio_of_sums_score(run_policy(VecBatteryEnv([7], "test"), rbc_chorus))
    assert sdp < rule - 0.01


def _real_observations() -> np.ndarray:
    """Two weeks of fold 1's targets under the fold-1 SDP, ``[3360, 28]`` float32."""
    policy = default_policy()
    env = VecBatteryEnv([6, 7, 8, 9, 10, 11, 13, 14, 16, 17], "test")
    rows = [env.reset()]
    for _ in range(335):
        rows.append(env.step(policy(rows[-1])).obs)
    return np.concatenate(rows).astype(np.float32)


def _actor_actions(path: Path, obs: np.ndarray) -> np.ndarray:
    """The ONNX actor file at ``path`` on observations ``[B, 28]``: its ``[B]`` actions."""
    import onnxruntime

    from trainer.sdp_actor import INPUTS

    session = onnxruntime.InferenceSession(str(path))
    served: np.ndarray = session.run(None, {"observation": obs[:, [COLUMN[n] for n in INPUTS]]})[0]
    return served[:, 0]


def test_the_onnx_actor_answers_as_the_numpy_policy(tmp_path: Path) -> None:
    pytest.importorskip("torch")

    from trainer.external import external_members
    from trainer.sdp_actor import INPUTS, export

    path = tmp_path / "sdp.onnx"
    export(default_policy(), path)
    obs = _real_observations()
    rng = np.random.default_rng(0)
    odd = obs[rng.integers(0, len(obs), 500)].copy()
    odd[:, [COLUMN["non_shiftable_load"], COLUMN["solar_generation"]]] = rng.uniform(0, 9, (500, 2))
    odd[:, COLUMN["electrical_storage_soc"]] = rng.uniform(-0.2, 1.2, 500)
    rows = np.concatenate([obs, odd])
    served = _actor_actions(path, rows)
    np.testing.assert_array_equal(served, default_policy()(rows).astype(np.float32))
    # Its declarations let `chorus compose` place it in any bundle with these observations.
    actor = external_members(
        path, {}, observation_names=OBSERVATION_NAMES, action_low=[-1.0], action_high=[1.0]
    )
    assert actor.algorithm == "sdp"
    assert actor.part.inputs == tuple(COLUMN[name] for name in INPUTS)


def test_the_embedded_sdp_bundle_is_the_current_policy() -> None:
    """`service/models/sdp` must be re-composed whenever `clients.sim.sdp` changes its answers
    (research/training/sdp/README.md says how)."""
    pytest.importorskip("onnxruntime")
    from trainer.evaluation import bundle_members_fn

    bundle = REPO_ROOT / "service" / "models" / "sdp"
    if not (bundle / "manifest.json").exists():
        pytest.skip("the embedded sdp bundle is not in this checkout")
    obs = _real_observations()
    actions, sigma = bundle_members_fn(bundle)(obs)
    assert actions.shape == (len(obs), 1, 1) and sigma is None
    np.testing.assert_array_equal(actions[:, 0, 0], default_policy()(obs).astype(np.float32))


def test_the_actor_command_plans_for_the_battery_it_is_given(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("torch")

    from trainer.sdp_actor import main

    assert main(["--out", str(tmp_path / "big.onnx"), "--capacity-kwh", "12.8"]) == 0
    obs = _real_observations()[:500]
    served = _actor_actions(tmp_path / "big.onnx", obs)
    np.testing.assert_array_equal(served, default_policy(12.8)(obs).astype(np.float32))
    for bad in (["--capacity-kwh", "0"], ["--fit-buildings", "1-99"]):
        with pytest.raises(SystemExit) as exit_info:
            main(["--out", str(tmp_path / "x.onnx"), *bad])
        assert exit_info.value.code == 2
    assert "--capacity-kwh must be > 0" in capsys.readouterr().err


# --- fitting on a home's own history -----------------------------------------------------------


def _home_history(building: int, split: str) -> np.ndarray:
    """A home's hourly record as a monitoring system would keep it: ``[hours, 28]``."""
    now, following = observation_pairs([building], split)
    return np.concatenate([now, following[-1:]])


def _write_history(path: Path, rows: np.ndarray, fields: tuple[str, ...] = HISTORY_FIELDS) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["timestamp", *fields])
        for i, row in enumerate(rows):
            cells = [
                "" if np.isnan(row[COLUMN[f]]) else repr(float(row[COLUMN[f]])) for f in fields
            ]
            writer.writerow([f"t{i}", *cells])


def test_history_pairs_drop_gaps_and_outages() -> None:
    rows = _home_history(6, "train")[:100].copy()
    now, following, dropped = history_pairs(rows)
    assert dropped == 0 and len(now) == 99
    np.testing.assert_array_equal(following[:-1], now[1:])
    rows[10, COLUMN["non_shiftable_load"]] = np.nan  # a meter outage: pairs 9→10 and 10→11 go
    gap = np.delete(rows, 50, axis=0)  # a lost hour: 49→51 is no pair
    now, following, dropped = history_pairs(gap)
    assert dropped == 3 and len(now) == len(gap) - 1 - 3
    assert np.all(following[:, COLUMN["hour"]] == now[:, COLUMN["hour"]] % 24 + 1)
    with pytest.raises(ValueError, match="a history is"):
        history_pairs(rows[:, :5])


def test_the_actor_command_fits_a_homes_own_history(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A CSV of building 6's train split gives exactly the policy `fit` makes of its pairs."""
    pytest.importorskip("torch")

    from trainer.sdp_actor import main

    history = tmp_path / "home.csv"
    _write_history(history, _home_history(6, "train"))
    out = tmp_path / "mine.onnx"
    assert main(["--out", str(out), "--history", str(history), "--capacity-kwh", "10"]) == 0
    assert "fitted on 3671 hour pairs of the history (0 dropped at gaps)" in capsys.readouterr().err
    spec = replace(load_building(1).battery, capacity_kwh=10.0)
    expected = fit(*observation_pairs([6], "train"), spec)
    obs = _real_observations()[:500]
    served = _actor_actions(out, obs)
    np.testing.assert_array_equal(served, expected(obs).astype(np.float32))
    assert not np.array_equal(served, default_policy(10.0)(obs).astype(np.float32))


@pytest.mark.parametrize(
    ("write", "message"),
    [
        (
            lambda p: _write_history(p, _home_history(6, "train"), HISTORY_FIELDS[:3]),
            "the header lacks electricity_pricing, carbon_intensity",
        ),
        (
            lambda p: p.write_text(
                "hour,non_shiftable_load,solar_generation,electricity_pricing,"
                "carbon_intensity\n1,0.5,0,abc,0.2\n"
            ),
            "line 2: electricity_pricing",
        ),
        (lambda p: _write_history(p, _home_history(6, "train")[:200]), "every clock hour needs"),
        (
            lambda p: p.write_text(
                "hour,non_shiftable_load,solar_generation,electricity_pricing,carbon_intensity\n"
            ),
            "no rows after the header",
        ),
    ],
)
def test_the_actor_command_refuses_a_history_it_cannot_fit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], write: Any, message: str
) -> None:
    from trainer.sdp_actor import main

    history = tmp_path / "home.csv"
    write(history)
    with pytest.raises(SystemExit) as exit_info:
        main(["--out", str(tmp_path / "x.onnx"), "--history", str(history)])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x.onnx").exists()


def test_a_history_pools_with_the_fit_buildings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("torch")

    from trainer.sdp_actor import main

    history = tmp_path / "home.csv"
    _write_history(history, _home_history(6, "train"))
    out = tmp_path / "both.onnx"
    assert main(["--out", str(out), "--history", str(history), "--fit-buildings", "1,2"]) == 0
    assert "with buildings [1, 2]' train split" in capsys.readouterr().err
    own, theirs = observation_pairs([6], "train"), observation_pairs([1, 2], "train")
    expected = fit(
        np.concatenate([own[0], theirs[0]]),
        np.concatenate([own[1], theirs[1]]),
        load_building(1).battery,
    )
    obs = _real_observations()[:500]
    served = _actor_actions(out, obs)
    np.testing.assert_array_equal(served, expected(obs).astype(np.float32))
    with pytest.raises(SystemExit):
        main(["--out", "x.onnx", "--history", str(tmp_path / "missing.csv")])
    assert "missing.csv" in capsys.readouterr().err


# --- size copies --------------------------------------------------------------------------------


def test_scaled_pairs_by_hand() -> None:
    now = np.zeros((1, len(OBSERVATION_NAMES)))
    now[0, COLUMN["non_shiftable_load"]], now[0, COLUMN["solar_generation"]] = 2.0, 1.0
    now[0, COLUMN["electricity_pricing"]] = 0.3
    following = now + 1.0
    a, b = scaled_pairs(now, following, (0.5, 2.0))
    assert a.shape == b.shape == (4, len(OBSERVATION_NAMES))
    # Load factor outer, PV factor inner: (0.5, 0.5), (0.5, 2), (2, 0.5), (2, 2).
    np.testing.assert_array_equal(a[:, COLUMN["non_shiftable_load"]], [1.0, 1.0, 4.0, 4.0])
    np.testing.assert_array_equal(a[:, COLUMN["solar_generation"]], [0.5, 2.0, 0.5, 2.0])
    np.testing.assert_array_equal(b[:, COLUMN["non_shiftable_load"]], [1.5, 1.5, 6.0, 6.0])
    np.testing.assert_array_equal(a[:, COLUMN["electricity_pricing"]], [0.3] * 4)  # unscaled
    same = scaled_pairs(now, following, (1.0,))
    assert np.array_equal(same[0], now) and np.array_equal(same[1], following)
    for bad in ((), (0.0, 1.0), (float("inf"),), (-1.0,)):
        with pytest.raises(ValueError, match="scales"):
            scaled_pairs(now, following, bad)


def test_fit_on_fits_the_size_copies() -> None:
    now, following = observation_pairs([1, 2], "train")
    copies = fit(*scaled_pairs(now, following, SIZE_SCALES), load_building(1).battery, days=10)
    plain = fit(now, following, load_building(1).battery, days=10)
    obs = _real_observations()[:400]
    np.testing.assert_array_equal(fit_on([1, 2], "train", days=10)(obs), copies(obs))
    np.testing.assert_array_equal(
        fit_on([1, 2], "train", days=10, size_scales=(1.0,))(obs), plain(obs)
    )
    assert not np.array_equal(copies(obs), plain(obs))
