"""Rule-based controllers: their rules hour by hour, and their scores on the test split."""

from __future__ import annotations

import numpy as np
import pytest

from clients.sim.baselines import (
    CAPACITY_KWH,
    POLICIES,
    TOU_POWER_FRACTION,
    noop,
    rbc_chorus,
    rbc_tou,
)
from clients.sim.citylearn_data import OBSERVATION_NAMES
from clients.sim.costs import Costs, ratio_of_sums_score
from clients.sim.splits import FOLDS, targets
from clients.sim.vec_env import VecBatteryEnv

HOUR = OBSERVATION_NAMES.index("hour")
SOC = OBSERVATION_NAMES.index("electrical_storage_soc")
LOAD = OBSERVATION_NAMES.index("non_shiftable_load")
SOLAR = OBSERVATION_NAMES.index("solar_generation")


def observations(hours: list[int], soc: float, load: float = 1.0, solar: float = 0.0) -> np.ndarray:
    obs = np.zeros((len(hours), 28), dtype=np.float32)
    obs[:, HOUR] = hours
    obs[:, SOC] = soc
    obs[:, LOAD] = load
    obs[:, SOLAR] = solar
    return obs


def test_policies_are_registered() -> None:
    assert set(POLICIES) == {"noop", "rbc_tou", "rbc_chorus"}
    assert np.all(noop(observations([1, 12], 0.5)) == 0.0)


def test_rbc_tou_hours() -> None:
    hours = list(range(1, 25))
    action = rbc_tou(observations(hours, soc=0.5))
    by_hour = dict(zip(hours, action, strict=True))
    charge = {9, 10, 11}  # acts on 9:00–12:00
    discharge = {18, 19, 20, 21, 22, 23, 24, 1, 2, 3, 4, 5, 6, 7, 8}  # acts on 18:00–09:00
    for hour, value in by_hour.items():
        if hour in charge:
            assert value == pytest.approx(2.0 / 6.4)
        elif hour in discharge:
            assert value == pytest.approx(-TOU_POWER_FRACTION)
        else:
            assert value == 0.0


def test_rbc_tou_discharges_only_above_a_quarter() -> None:
    assert rbc_tou(observations([20, 20], soc=0.24)).tolist() == [0.0, 0.0]
    assert rbc_tou(observations([20], soc=0.25)).tolist() == [-TOU_POWER_FRACTION]
    assert rbc_tou(observations([10], soc=1.0)).tolist() == [TOU_POWER_FRACTION]


def test_rbc_chorus_rules() -> None:
    surplus = rbc_chorus(observations([12], soc=0.5, load=0.5, solar=2.1))
    assert surplus[0] == pytest.approx(1.6 / CAPACITY_KWH)
    held = rbc_chorus(observations([8, 14], soc=0.5, load=1.5, solar=0.5))
    assert held.tolist() == [0.0, 0.0]
    spent = rbc_chorus(observations([15, 22, 3], soc=0.5, load=1.5, solar=0.5))
    np.testing.assert_allclose(spent, -0.9 * 1.0 / CAPACITY_KWH, rtol=1e-6)


@pytest.fixture(scope="module")
def test_split_costs() -> dict[str, Costs]:
    buildings = [b for fold in FOLDS for b in fold]
    results = {}
    for name in ("rbc_tou", "rbc_chorus"):
        env = VecBatteryEnv(buildings, "test")
        obs = env.reset()
        done = False
        while not done:
            step = env.step(POLICIES[name](obs))
            obs, done = step.obs, step.done
        results[name] = env.costs()
    return results


@pytest.mark.parametrize("fold", [1, 2, 3])
def test_rbc_chorus_beats_rbc_tou_on_every_folds_targets(
    test_split_costs: dict[str, Costs], fold: int
) -> None:
    buildings = [b for f in FOLDS for b in f]
    index = [buildings.index(b) for b in targets(fold)]

    tou = ratio_of_sums_score(test_split_costs["rbc_tou"].subset(index))
    chorus = ratio_of_sums_score(test_split_costs["rbc_chorus"].subset(index))
    assert tou < 1.0  # RBC_ToU saves something ...
    assert chorus < tou - 0.05  # ... and ours clearly more
