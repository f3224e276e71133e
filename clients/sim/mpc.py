"""`mpc_persistence`: what Home Assistant users run today, EMHASS's naive MPC, as a batch policy.

Every hour, for every environment, a linear program plans the next ``HORIZON_HOURS`` hours and
the first hour of the plan is executed (receding horizon). The LP is the oracle's
(`clients.sim.oracle.solve_many`, all environments in one block-diagonal HiGHS call), fed with

* the forecast: persistence, as EMHASS's default ``naive`` load forecast — each hour's load and PV
  are those of the same hour yesterday, as observed (before a day has been seen, the latest
  observed hour stands in);
* the tariff's known import and export prices of those hours (a time-of-use schedule is known;
  a day-ahead tariff publishes 11–35 h ahead, so 24 h ahead is at most a little generous);
* the battery's relaxation (`clients.sim.oracle.RelaxedBattery`) starting from the observed SoC;
* the cost only (price weight 1, no emission weight), as EMHASS's ``profit`` cost function.

EMHASS's other defaults (``config_defaults.json`` of emhass 0.18.7) are *not* modelled: a SoC
window of 30–90 %, a soft final SoC of 60 % at the horizon's end, no battery discharge to the grid,
95 % charge and discharge efficiency. Each restricts the plan, so this MPC is, if anything, kinder
than EMHASS's defaults.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from clients.sim.oracle import HourlyData, RelaxedBattery, solve_many
from clients.sim.vec_env import LOAD_INDEX, PV_INDEX, SOC_INDEX, VecBatteryEnv

FloatArray = NDArray[np.float64]
HORIZON_HOURS = 24
"""EMHASS's default prediction horizon for the naive MPC: a day."""
HOURS_PER_DAY = 24


class MpcPersistence:
    """The policy ``obs [E, 28] -> action [E]`` of one `VecBatteryEnv` (it reads ``env.t`` and the
    env's prices; build a new one for every run)."""

    def __init__(self, env: VecBatteryEnv, horizon_hours: int = HORIZON_HOURS) -> None:
        if horizon_hours < 1:
            raise ValueError(f"the horizon must be at least one hour, got {horizon_hours}")
        self.env = env
        self.horizon_hours = horizon_hours
        self.import_per_kwh = env.import_per_kwh
        self.export_per_kwh = env.export_per_kwh
        self.batteries = [RelaxedBattery.from_spec(spec) for spec in env.batteries]
        self.capacity_kwh = np.array([b.capacity_kwh for b in self.batteries])
        self._deficits: list[FloatArray] = []  # observed load − PV of every row so far

    def forecast_kwh(self, t: int, hours: int) -> FloatArray:
        """[E, hours]: the persistence forecast of load − PV for rows t + 1 … t + hours."""
        rows = np.arange(t + 1, t + hours + 1) - HOURS_PER_DAY
        latest = len(self._deficits) - 1
        seen = np.stack(self._deficits)  # [rows seen, E]
        result: FloatArray = seen[np.where(rows >= 0, np.minimum(rows, latest), latest)].T
        return result

    def __call__(self, obs: NDArray[np.floating]) -> FloatArray:
        t = self.env.t
        if t == 0:
            self._deficits = []
        self._deficits.append(obs[:, LOAD_INDEX].astype(np.float64) - obs[:, PV_INDEX])
        hours = min(self.horizon_hours, self.env.episode_length - t)
        if hours < 1:
            return np.zeros(len(obs))
        forecast = self.forecast_kwh(t, hours)
        stored_kwh = np.clip(obs[:, SOC_INDEX].astype(np.float64), 0.0, 1.0) * self.capacity_kwh
        window = slice(t, t + hours + 1)  # row 0 of a window is the observed, uncontrolled one
        windows = [
            HourlyData(
                noop_net_kwh=np.concatenate([[0.0], forecast[e]]),
                price_per_kwh=self.import_per_kwh[window, e],
                carbon_kg_per_kwh=np.zeros(hours + 1),
                battery=replace(self.batteries[e], initial_kwh=float(stored_kwh[e])),
                export_per_kwh=self.export_per_kwh[window, e],
            )
            for e in range(len(obs))
        ]
        schedules = solve_many(windows, [1.0] * len(windows), [0.0] * len(windows))
        return np.array([s.actions[1] for s in schedules])
