"""The simulated battery as a home on MQTT: it publishes readings and applies the bridge's answers.

`SimulatedHome` steps `clients.sim.vec_env.VecBatteryEnv` for one building. Each hour it publishes
the row's reading to the home's readings topic (what a real home's energy system would send) and
waits for the setpoint with that reading's timestamp; it re-publishes the reading every
`republish_seconds` until the answer comes (so a broker restart costs time, not an hour), then
applies the answer's action to the simulator. This is the loop an integrator wires to a real home,
run against the simulator first (examples/bridge_simulated_home.py,
tests/clients/home/test_bridge_mqtt.py).

The data year of CityLearn 2022 runs from the hour ending 2022-08-01 00:00 (row 0, the last hour of
Sunday 31 July: hour 24, day_type 7) to 31 July 2023 at hourly steps with no daylight saving, so
row r ends at `clients.home.world_home.FIRST_ROW_END` + r hours in a fixed UTC−8 offset (the data
are Californian; `row_timestamp`).

With a `world` (`clients.sim.worlds.World`) the home lives under that world's tariff, export
credit and battery and publishes *required-only* home-contract readings
(`clients.home.world_home.world_reading`: load, PV, SoC, the hour's price and the prices known
ahead); its bridge needs `world_profile(world)` as the home's profile.
"""

from __future__ import annotations

import contextlib
import json
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import paho.mqtt.client as mqtt
from numpy.typing import NDArray

from clients.home.bridge import BrokerConfig, Topics
from clients.home.features import OBSERVATION_FIELDS
from clients.home.world_home import env_readings, row_timestamp
from clients.sim.citylearn_data import OBSERVATION_NAMES
from clients.sim.vec_env import VecBatteryEnv
from clients.sim.worlds import World

_CALENDAR = ("month", "day_type", "hour")


def reading_from_observation(observation: NDArray[np.floating], data_row: int) -> dict[str, Any]:
    """The JSON reading a home would publish for a simulator observation of `data_row`."""
    reading: dict[str, Any] = {"timestamp": row_timestamp(data_row).isoformat()}
    for name, value in zip(OBSERVATION_NAMES, observation.tolist(), strict=True):
        if name not in _CALENDAR:
            reading[OBSERVATION_FIELDS[name]] = value
    return reading


@dataclass(frozen=True)
class HomeRun:
    """What a simulated home went through, one entry per hour."""

    actions: NDArray[np.float64]
    power_w: NDArray[np.float64]
    sources: tuple[str, ...]
    env: VecBatteryEnv
    """The simulator after the run (costs, state)."""
    republished: int
    """Readings sent again because no answer came in time."""


class SimulatedHome:
    """One simulated building that talks to a bridge over MQTT.

    Args:
        broker: the broker.
        topics: the home's topics (the bridge's).
        building: CityLearn building 1..17.
        split: `train`, `test` or `full`.
        republish_seconds: wait for an answer before sending the reading again.
        hour_timeout_seconds: give up on an hour (RuntimeError) after this long.
        world: the world the home lives in; it then publishes required-only home-contract
            readings (module docstring). None: the 28-observation readings of the 2022 data.
    """

    def __init__(
        self,
        broker: BrokerConfig,
        topics: Topics,
        building: int,
        split: str = "test",
        *,
        republish_seconds: float = 2.0,
        hour_timeout_seconds: float = 60.0,
        world: World | None = None,
    ) -> None:
        self.broker, self.topics = broker, topics
        self.world = world
        self.env = (
            VecBatteryEnv([building], split) if world is None else world.env(split, [building])
        )
        self.republish_seconds = republish_seconds
        self.hour_timeout_seconds = hour_timeout_seconds
        self._answers: queue.Queue[dict[str, Any]] = queue.Queue()
        self._client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
        if broker.username is not None:
            self._client.username_pw_set(broker.username, broker.password)
        if broker.tls:
            self._client.tls_set(ca_certs=broker.ca_file)
        self._client.reconnect_delay_set(broker.reconnect_min_seconds, broker.reconnect_max_seconds)
        self._client.on_connect = self._on_connect
        self._client.on_message = self._on_message

    def _on_connect(self, client: mqtt.Client, *_: Any) -> None:
        client.subscribe(self.topics.setpoint, qos=self.broker.qos)

    def _on_message(self, client: mqtt.Client, userdata: Any, message: mqtt.MQTTMessage) -> None:
        # Anything that is not a bridge's JSON answer is ignored; the hour's wait handles silence.
        with contextlib.suppress(json.JSONDecodeError):
            self._answers.put(json.loads(message.payload))

    def run(
        self, hours: int | None = None, *, on_published: Callable[[int], None] | None = None
    ) -> HomeRun:
        """Drive `hours` decisions (None: the whole split).

        Args:
            hours: decisions to drive.
            on_published: called with the hour index right after its reading is first sent
                (tests restart the broker there, with the hour in flight).
        """
        env = self.env
        steps = env.episode_length if hours is None else min(hours, env.episode_length)
        actions, power, sources, republished = np.zeros(steps), np.zeros(steps), [], 0
        self._client.connect_async(self.broker.host, self.broker.port)
        self._client.loop_start()
        try:
            obs = env.reset()
            for t in range(steps):
                reading = self.reading(obs[0], t)
                answer, sends = self._exchange(reading, t, on_published)
                republished += sends - 1
                actions[t], power[t] = answer["action"], answer["power_w"]
                sources.append(answer["source"])
                obs = env.step(np.array([actions[t]])).obs
        finally:
            self._client.disconnect()
            self._client.loop_stop()
        return HomeRun(actions, power, tuple(sources), env, republished)

    def reading(self, observation: NDArray[np.floating], t: int) -> dict[str, Any]:
        """The reading published for the observation of episode row `t`."""
        if self.world is None:
            return reading_from_observation(observation, int(self.env.data_rows[t]))
        if t != self.env.t:
            raise ValueError(f"the env is at row {self.env.t}, not {t}")
        return env_readings(self.env, observation[None, :])[0]

    def _exchange(
        self, reading: dict[str, Any], t: int, on_published: Callable[[int], None] | None
    ) -> tuple[dict[str, Any], int]:
        """Publish `reading` (again every `republish_seconds`) until its answer arrives."""
        payload, stamp = json.dumps(reading), reading["timestamp"]
        deadline = time.monotonic() + self.hour_timeout_seconds
        sends = 0
        while time.monotonic() < deadline:
            self._client.publish(self.topics.readings, payload, qos=self.broker.qos)
            sends += 1
            if on_published is not None and sends == 1:
                on_published(t)
            wait_until = min(deadline, time.monotonic() + self.republish_seconds)
            while (left := wait_until - time.monotonic()) > 0:
                try:
                    answer = self._answers.get(timeout=left)
                except queue.Empty:
                    break
                if answer.get("timestamp") == stamp:
                    return answer, sends
        raise RuntimeError(f"no setpoint for {stamp} within {self.hour_timeout_seconds} s")
