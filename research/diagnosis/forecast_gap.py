"""Where the distance to the hindsight bound goes: arbitrage, foresight, or the next hour (#14.3).

    PYTHONPATH=. .venv/bin/python research/diagnosis/forecast_gap.py > forecast_gap.md

Per fold, on its 10 targets over the test split (ratio of sums, 1.0 = no battery):

* **bound**: the hindsight LP (``clients.sim.oracle.set_schedules``), grid charging allowed;
* **self-consumption bound**: the same LP storing only each hour's PV surplus
  (``grid_charging=False``); the gap between the two is what arbitrage is worth at most;
* **… replayed**: that schedule through the real physics (``oracle.replay``), a feasible plan;
* **rule**: ``rbc_chorus`` as served, which forecasts the next hour's load d and PV g by the
  observed hour's (persistence);
* **rule, next hour known**: the same rule, its constants unchanged, reading the *next* row's
  true d, g or both instead of the observed row's (the hour that its action acts on): what a
  perfect one-hour forecast of each would be worth to it.

Nothing here is a controller one could serve (the bounds and the known-next-hour rules see the
future); they measure where the learned policies and the rule lose.
"""

from __future__ import annotations

import numpy as np

from clients.guard import LOAD_NAME, SOLAR_NAME
from clients.sim.baselines import rbc_chorus
from clients.sim.citylearn_data import OBSERVATION_NAMES, load_building
from clients.sim.costs import ratio_of_sums_score
from clients.sim.oracle import replay, set_schedules
from clients.sim.rollout import run_policy
from clients.sim.splits import split_rows, targets
from clients.sim.vec_env import VecBatteryEnv

LOAD = OBSERVATION_NAMES.index(LOAD_NAME)
SOLAR = OBSERVATION_NAMES.index(SOLAR_NAME)
SPLIT = "test"


def rule_knowing_next_hour(buildings: tuple[int, ...], load: bool, pv: bool) -> float:
    """The rule's score when it reads the next row's true load and/or PV (see the module doc)."""
    rows = split_rows(SPLIT)
    data = [load_building(b) for b in buildings]
    next_load = np.stack([d.non_shiftable_load_kwh[rows] for d in data], axis=1)
    next_pv = np.stack([d.solar_generation_kwh[rows] for d in data], axis=1)
    env = VecBatteryEnv(list(buildings), SPLIT)

    def policy(obs: np.ndarray) -> np.ndarray:
        seen = np.array(obs, copy=True)
        t = env.t + 1  # the row the action acts on, as oracle.replay answers it
        if load:
            seen[:, LOAD] = next_load[t]
        if pv:
            seen[:, SOLAR] = next_pv[t]
        return rbc_chorus(seen)

    return ratio_of_sums_score(run_policy(env, policy))


def main() -> None:
    print("# The distance to the hindsight bound, taken apart (`forecast_gap.py`)\n")
    print("Test cost %, each fold's 10 targets over Jan–Jul, ratio of sums.\n")
    header = (
        "| fold | bound | self-consumption bound | … replayed | rule | rule, next PV known "
        "| rule, next load known | rule, both known |"
    )
    print(header)
    print("|---|---|---|---|---|---|---|---|")
    for fold in (1, 2, 3):
        buildings = targets(fold)
        bound = set_schedules(buildings, SPLIT)
        pv_only = set_schedules(buildings, SPLIT, grid_charging=False)
        replayed = ratio_of_sums_score(replay(pv_only, SPLIT))
        rule = ratio_of_sums_score(run_policy(VecBatteryEnv(list(buildings), SPLIT), rbc_chorus))
        known = [
            rule_knowing_next_hour(buildings, load=load, pv=pv)
            for load, pv in ((False, True), (True, False), (True, True))
        ]
        cells = [bound.score, pv_only.score, replayed, rule, *known]
        print(f"| {fold} | " + " | ".join(f"{100 * c:.2f}" for c in cells) + " |", flush=True)


if __name__ == "__main__":
    main()
