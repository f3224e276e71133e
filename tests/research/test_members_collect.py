"""research/members/collect.py: the planner-in-the-loop episodes imitation members learn from."""

from __future__ import annotations

import numpy as np

from clients.sim.citylearn_data import OBSERVATION_NAMES
from clients.sim.splits import sources, split_rows
from clients.sim.worlds import world
from research.members import collect


def test_one_world_is_collected_with_the_planner_acting_and_the_oracle_as_target() -> None:
    the_world = world("flat_noexp_3.3kwh")
    arrays = collect.collect(the_world, draws=1)
    homes, hours = len(sources(1)), split_rows("train").stop - split_rows("train").start
    assert arrays["obs"].shape[:2] == (homes, hours - 1) or arrays["obs"].shape[:2] == (
        homes,
        hours,
    )
    assert arrays["obs"].shape[2] == len(OBSERVATION_NAMES)
    assert arrays["tracking"].shape == arrays["planner"].shape == arrays["obs"].shape[:2]
    assert np.all(np.abs(arrays["tracking"]) <= 1.0) and np.all(np.isfinite(arrays["planner"]))
    # The planner acts: its actions are not all idle.
    assert np.abs(arrays["planner"]).max() > 0.1
    assert list(arrays["building"]) == list(sources(1))
