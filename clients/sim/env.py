"""Gymnasium form of the CityLearn 2022 battery task for one building and one split.

Needs `gymnasium` (the `train` extra); nothing in the `serve` extra imports this module. The physics
is `clients.sim.vec_env.VecBatteryEnv` with one environment, so this env and the vectorised one give
identical trajectories. Importing it registers the env as `ENV_ID` with Gymnasium:

    import gymnasium as gym
    import clients.sim.env  # registers chorus/Battery-v0
    env = gym.make("chorus/Battery-v0", building=6, split="test")
    env = gym.make("clients.sim.env:chorus/Battery-v0")  # the same, importing the module itself
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from clients.sim.costs import RewardNormalizer
from clients.sim.vec_env import VecBatteryEnv


class BatteryEnv(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """Control one home battery over a split of the CityLearn 2022 data (CityLearn 2.1.2 physics).

    ## Action space
    `Box(-1, 1, (1,), float32)`:

    | Num | Action             | Min | Max | Unit                           |
    |-----|--------------------|-----|-----|--------------------------------|
    | 0   | electrical_storage | -1  | 1   | fraction of capacity this hour |

    Positive charges, negative discharges. The battery's power limit (5 kW of a 6.4 kWh battery,
    lower above 80 % SoC) caps the effect of |a| > 0.78; no clipping is needed or applied.

    ## Observation space
    `Box(low, high, (28,), float32)`, raw values of the row just simulated, in CityLearn's order;
    bounds are the minima and maxima over the building's data year (SoC in [0, 1]):

    | Num | Observation                                 | Unit       |
    |-----|---------------------------------------------|------------|
    |  0  | month                                       | -          |
    |  1  | day_type                                    | -          |
    |  2  | hour                                        | h          |
    |  3  | outdoor_dry_bulb_temperature                | C          |
    |  4  | outdoor_dry_bulb_temperature_predicted_6h   | C          |
    |  5  | outdoor_dry_bulb_temperature_predicted_12h  | C          |
    |  6  | outdoor_dry_bulb_temperature_predicted_24h  | C          |
    |  7  | outdoor_relative_humidity                   | %          |
    |  8  | outdoor_relative_humidity_predicted_6h      | %          |
    |  9  | outdoor_relative_humidity_predicted_12h     | %          |
    | 10  | outdoor_relative_humidity_predicted_24h     | %          |
    | 11  | diffuse_solar_irradiance                    | W/m2       |
    | 12  | diffuse_solar_irradiance_predicted_6h       | W/m2       |
    | 13  | diffuse_solar_irradiance_predicted_12h      | W/m2       |
    | 14  | diffuse_solar_irradiance_predicted_24h      | W/m2       |
    | 15  | direct_solar_irradiance                     | W/m2       |
    | 16  | direct_solar_irradiance_predicted_6h        | W/m2       |
    | 17  | direct_solar_irradiance_predicted_12h       | W/m2       |
    | 18  | direct_solar_irradiance_predicted_24h       | W/m2       |
    | 19  | carbon_intensity                            | kg_CO2/kWh |
    | 20  | non_shiftable_load                          | kWh        |
    | 21  | solar_generation                            | kWh        |
    | 22  | electrical_storage_soc                      | -          |
    | 23  | net_electricity_consumption                 | kWh        |
    | 24  | electricity_pricing                         | $/kWh      |
    | 25  | electricity_pricing_predicted_6h            | $/kWh      |
    | 26  | electricity_pricing_predicted_12h           | $/kWh      |
    | 27  | electricity_pricing_predicted_24h           | $/kWh      |

    ## Rewards
    With rₜ^price = C^noop_price(t) − C_price(t) and rₜ^emission likewise (`clients.sim.costs`), the
    reward is ½(r̂ₜ^price + r̂ₜ^emission), where r̂ is `reward_normalizer`'s z-score (the paper's
    reward) or, without a normalizer, the raw component. `info` carries both raw components.

    ## Starting state
    The split's first row, uncontrolled, with the battery at its initial SoC (0) and full capacity.
    The data are fixed, so `reset` draws no randomness.

    ## Episode end
    After the split's last row (`episode_length` = rows − 1 steps). The data simply run out, so the
    episode is *truncated*, never terminated.

    ## Arguments
    * `building`: 1..17.
    * `split`: "train" (Aug–Dec), "test" (Jan–Jul) or "full".
    * `reward_normalizer`: optional `clients.sim.costs.RewardNormalizer`.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (Gymnasium's own convention)

    def __init__(
        self, building: int, split: str, reward_normalizer: RewardNormalizer | None = None
    ) -> None:
        self._env = VecBatteryEnv([building], split)
        self._reward_normalizer = reward_normalizer
        self.building = building
        self.split = split
        self.episode_length = self._env.episode_length
        self.observation_names = self._env.observation_names
        self.observation_units = self._env.observation_units
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space = spaces.Box(
            self._env.observation_low, self._env.observation_high, dtype=np.float32
        )

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start at the split's first row; returns (observation, info)."""
        super().reset(seed=seed)
        obs = self._env.reset()[0]
        return obs, self._info()

    def step(
        self, action: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply `action` (shape (1,)) to the next row."""
        result = self._env.step(np.asarray(action, dtype=np.float64).reshape(1))
        price, emission = result.reward_price, result.reward_emission
        if self._reward_normalizer is None:
            reward = 0.5 * (float(price[0]) + float(emission[0]))
        else:
            reward = float(self._reward_normalizer(price, emission)[0])
        info = self._info()
        info.update(reward_price=float(price[0]), reward_emission=float(emission[0]))
        return result.obs[0], reward, False, result.done, info

    def costs(self) -> dict[str, float]:
        """Episode costs so far: price, emission, their no-battery counterparts and the score."""
        costs = self._env.costs()
        return {
            "price_cost": float(costs.price_cost[0]),
            "emission_cost": float(costs.emission_cost[0]),
            "noop_price_cost": float(costs.noop_price_cost[0]),
            "noop_emission_cost": float(costs.noop_emission_cost[0]),
            "score": float(costs.score[0]),
        }

    def _info(self) -> dict[str, Any]:
        return {
            "row": int(self._env.data_rows[self._env.t]),
            "soc": float(self._env.soc[0]),
            "net_kwh": float(self._env.net_kwh[0]),
        }


ENV_ID = "chorus/Battery-v0"
"""The Gymnasium id of :class:`BatteryEnv`; ``gym.make`` kwargs default to building 1 (a source
building of fold 1) and its ``train`` split."""

if ENV_ID not in gym.registry:  # a re-import (importlib.reload) must not re-register and warn
    gym.register(
        id=ENV_ID,
        entry_point="clients.sim.env:BatteryEnv",
        kwargs={"building": 1, "split": "train"},
    )
