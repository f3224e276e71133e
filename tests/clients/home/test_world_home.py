"""A world's home on the home contract (clients.home.world_home): the readings it publishes, by
hand against the world's price series."""

from __future__ import annotations

import numpy as np

from clients.home.features import ServedInputs
from clients.home.profile import home_context, home_observation
from clients.home.world_home import env_readings, row_timestamp, world_profile
from clients.sim.citylearn_data import OBSERVATION_NAMES
from clients.sim.worlds import world

READ = ("hour", "non_shiftable_load", "solar_generation", "electrical_storage_soc")


def test_a_reading_carries_the_required_fields_and_the_prices_known_then() -> None:
    env = world("tou_evening_noexp_6.4kwh").env("test", [6])
    obs = env.reset()
    reading = env_readings(env, obs)[0]
    imports = env.import_per_kwh[:, 0]
    assert set(reading) == {
        "timestamp", "load_kwh", "pv_kwh", "soc", "price_per_kwh", "price_ahead_per_kwh",
    }  # fmt: skip
    assert reading["timestamp"] == row_timestamp(int(env.data_rows[0])).isoformat()
    assert reading["timestamp"] == "2023-01-01T01:00:00-08:00"  # the action acts on 01:00–02:00
    assert reading["price_per_kwh"] == imports[0]
    ahead = reading["price_ahead_per_kwh"]
    # At 01:00 a day-ahead home knows today's 23 remaining hours; the rest repeat the last day.
    assert len(ahead) == 48 and ahead[:23] == imports[1:24].tolist()
    assert ahead[23:47] == imports[0:24].tolist() and ahead[47] == imports[0]


def test_after_13_00_tomorrow_is_known_and_exports_are_sent_where_credited() -> None:
    env = world("dynamic_fit_3.3kwh").env("test", [6])
    obs = env.reset()
    for _ in range(13):  # the reading of 14:00: the action acts on 14:00–15:00
        obs = env.step(np.zeros(1)).obs
    reading = env_readings(env, obs)[0]
    assert reading["timestamp"].startswith("2023-01-01T14:00")
    imports, exports = env.import_per_kwh[:, 0], env.export_per_kwh[:, 0]
    t = env.t
    assert reading["price_ahead_per_kwh"][:34] == imports[t + 1 : t + 35].tolist()  # 10 + 24 h
    assert reading["export_ahead_per_kwh"][:34] == exports[t + 1 : t + 35].tolist()
    assert reading["export_price_per_kwh"] == exports[t]


def test_the_bridge_reads_it_as_the_simulator_observed_it() -> None:
    the_world = world("flat_fit_13.5kwh")
    env = the_world.env("test", [7])
    obs = env.reset()
    for _ in range(30):
        obs = env.step(np.full(1, 0.2)).obs
    reading = env_readings(env, obs)[0]
    profile = world_profile(the_world)
    seen = home_observation(reading, profile, inputs=ServedInputs(frozenset(READ)))
    for name in READ:
        column = OBSERVATION_NAMES.index(name)
        assert seen[column] == obs[0, column], name
    context = home_context(reading, profile)
    assert context["battery"]["capacity_kwh"] == 13.5 and context["battery"]["charge_kw"] == 5.0
    assert context["export_prices"] == reading["export_ahead_per_kwh"]
