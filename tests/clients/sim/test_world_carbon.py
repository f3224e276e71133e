"""A world's carbon (issue #29): its price per kg, the intensity a home knows ahead, and the
price planner column pricing it where the world scores emissions."""

from __future__ import annotations

import numpy as np

from clients.sim.baselines import POLICIES
from clients.sim.rollout import run_policy
from clients.sim.splits import sources
from clients.sim.vec_env import VecBatteryEnv
from clients.sim.worlds import CITYLEARN_2022, WorldEnv, persistence_ahead, world


def test_persistence_repeats_the_last_observed_day() -> None:
    """At row 50 (rows 0–49 observed): hour k ahead is row 26 + k for k < 24, then again."""
    series = np.arange(100.0)
    ahead = persistence_ahead(series, 50, 50)
    np.testing.assert_array_equal(ahead[:24], np.arange(26.0, 50.0))
    np.testing.assert_array_equal(ahead[24:48], np.arange(26.0, 50.0))
    np.testing.assert_array_equal(ahead[48:], [26.0, 27.0])
    assert persistence_ahead(series, 3, 2).tolist() == [0.0, 0.0]  # clipped at the first row


def test_the_carbon_price_is_the_sources_no_battery_price_per_emission() -> None:
    """λ = ΣC^noop_price / ΣC^noop_emission of fold 1's sources over the train split, as the
    simulator bills them; 0 in a world that scores the bill alone."""
    costs = run_policy(VecBatteryEnv(list(sources(1)), "train"), POLICIES["noop"])
    expected = costs.noop_price_cost.sum() / costs.noop_emission_cost.sum()
    assert np.isclose(CITYLEARN_2022.carbon_price_per_kg(), expected, rtol=1e-6)
    assert world("tou2022_noexp_6.4kwh").carbon_price_per_kg() == 0.0


def test_a_world_env_names_its_world_and_the_2022_one_is_the_data() -> None:
    env = CITYLEARN_2022.env("test", [6])
    assert isinstance(env, WorldEnv) and env.world is CITYLEARN_2022
    np.testing.assert_array_equal(env.reset(), VecBatteryEnv([6], "test").reset())


def test_the_planner_column_prices_carbon_only_where_the_score_counts_it() -> None:
    """In citylearn2022 pricing carbon changes the plan; in tou2022_noexp_6.4kwh (same data,
    tariff and battery, the bill alone) the column is the carbon-blind planner bit for bit."""
    from tools.world_zoo import price_planner_factory

    def actions(name: str, carbon: str) -> np.ndarray:
        env = world(name).env("train", [1, 2])
        taken: list[np.ndarray] = []
        run_policy(
            env,
            price_planner_factory(carbon)(env),
            hours=36,
            observe=lambda e, o, a: taken.append(np.array(a)),
        )
        return np.array(taken)

    assert not np.array_equal(
        actions("citylearn2022", "persistence"), actions("citylearn2022", "none")
    )
    np.testing.assert_array_equal(
        actions("tou2022_noexp_6.4kwh", "persistence"), actions("tou2022_noexp_6.4kwh", "none")
    )
