"""The home default driven end to end in three worlds, bit for bit (issue #29's goal).

A real `chorus serve` process serves the embedded ``home`` bundle; a real mosquitto carries the
readings; one `chorus bridge mqtt --profile` process per home turns them into requests with a
context. Each simulated home (`SimulatedHome(world=...)`) lives in a world other than CityLearn
2022's and publishes only the required home-contract readings with the prices a day-ahead home
knows. Every hour's action and the bill must equal the in-process run of the same bundle
(`tools/world_zoo.py`'s ``home`` column: `trainer.evaluation.served_policy`, its context built as
the bridge builds it: the same reading, `home_context`, the JSON the server reads,
`service.planning_runtime`).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
from dataclasses import astuple
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from clients.home.bridge import BrokerConfig, Topics
from clients.home.profile import HomeProfile
from clients.home.simulated import HomeRun, SimulatedHome
from clients.home.world_home import world_profile
from clients.sim.vec_env import VecBatteryEnv
from clients.sim.worlds import World, world
from tests import REPO_ROOT
from tests.clients.home.test_bridge_mqtt import MOSQUITTO, Broker
from tests.server_process import serve_process
from tests.service_fixtures import stop_process
from tools.world_zoo import home_policy

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # ~45 s: 3 bridges, 48 h each

HOME = REPO_ROOT / "service" / "models" / "home"
HOURS = 48
WORLDS = (
    ("dynamic_fit_10kwh", 6),  # day-ahead prices with negative hours, a feed-in at spot, 10 kWh
    ("tou_evening_noexp_3.3kwh", 7),  # an evening peak, no export credit, 3.3 kWh / 1.6 kW
    ("flat_fit_13.5kwh", 8),  # a flat price with a feed-in tariff, 13.5 kWh
)
DEADLINE_S = 10.0
BRIDGE_EXIT_TIMEOUT_S = 120.0
REQUIRED_ONLY = {"timestamp", "load_kwh", "pv_kwh", "soc", "price_per_kwh", "price_ahead_per_kwh"}
EXPORTS = {"export_price_per_kwh", "export_ahead_per_kwh"}


def profile_json(profile: HomeProfile) -> dict[str, Any]:
    return {
        "capacity_kwh": profile.capacity_kwh,
        "charge_power_kw": profile.charge_power_kw,
        "discharge_power_kw": profile.discharge_power_kw,
        "efficiency": profile.efficiency,
    }


def in_process(
    the_world: World, building: int, hours: int = HOURS
) -> tuple[np.ndarray, VecBatteryEnv]:
    """The bundle in-process on the world's home for `hours`: the ``home`` column of
    tools/world_zoo.py, each hour's context made from the reading the simulated home publishes,
    as the bridge and the server make it."""
    env = the_world.env("test", [building])
    policy = home_policy(env)
    actions = np.zeros(hours)
    obs = env.reset()
    for t in range(hours):
        actions[t] = policy(obs)[0]
        obs = env.step(actions[t : t + 1]).obs
    return actions, env


def bridge_process(
    broker: Broker, url: str, home: str, profile: Path, log: Path
) -> subprocess.Popen[bytes]:
    command = [
        sys.executable, "-m", "chorus.cli", "bridge", "mqtt",
        "--broker", f"mqtt://127.0.0.1:{broker.port}", "--url", url, "--home", home,
        "--model", "home", "--profile", str(profile), "--deadline", str(DEADLINE_S),
        "--no-clock-check", "--reconnect-max", "1", "--hours", str(HOURS),
    ]  # fmt: skip
    with log.open("wb") as handle:
        return subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT)


def test_three_worlds_over_mqtt_equal_the_bundle_in_process(tmp_path: Path) -> None:
    if MOSQUITTO is None:
        pytest.skip("mosquitto not installed (Debian package `mosquitto`)")
    models = tmp_path / "models"
    shutil.copytree(HOME, models / "home")
    broker = Broker(tmp_path)
    broker.start()
    bridges: list[subprocess.Popen[bytes]] = []
    runs: dict[str, HomeRun] = {}
    try:
        with serve_process(tmp_path / "serve.log", {}, "--model-dir", str(models)) as server:
            assert httpx.get(f"{server.url}/readyz", timeout=10).status_code == 200
            homes = []
            for name, building in WORLDS:
                the_world = world(name)
                profile = tmp_path / f"{name}.json"
                profile.write_text(json.dumps(profile_json(world_profile(the_world))))
                log = tmp_path / f"{name}.log"
                bridges.append(bridge_process(broker, server.url, name, profile, log))
                homes.append(
                    SimulatedHome(
                        BrokerConfig("127.0.0.1", broker.port, reconnect_max_seconds=1),
                        Topics.for_home(name),
                        building,
                        republish_seconds=1.0,
                        hour_timeout_seconds=60.0,
                        world=the_world,
                    )
                )
            errors: list[BaseException] = []

            def drive(name: str, home: SimulatedHome) -> None:
                try:
                    runs[name] = home.run(HOURS)
                except BaseException as error:  # handed to the test's thread
                    errors.append(error)

            threads = [
                threading.Thread(target=drive, args=(name, home))
                for (name, _), home in zip(WORLDS, homes, strict=True)
            ]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join(timeout=BRIDGE_EXIT_TIMEOUT_S * 2)
            assert not errors, errors
            for process in bridges:
                assert process.wait(timeout=BRIDGE_EXIT_TIMEOUT_S) == 0  # answered 48 hours
    finally:
        for process in bridges:
            if process.poll() is None:
                stop_process(process)  # type: ignore[arg-type]
        broker.stop()

    for name, building in WORLDS:
        the_world = world(name)
        log = (tmp_path / f"{name}.log").read_text()
        assert "cannot ask the server" not in log, log[-2000:]
        home = SimulatedHome(
            BrokerConfig("127.0.0.1", 1), Topics.for_home(name), building, world=the_world
        )
        first = home.reading(home.env.reset()[0], 0)
        assert set(first) == REQUIRED_ONLY | (EXPORTS if the_world.has_export_credit else set())
        run = runs[name]
        assert set(run.sources) == {"server"}, (name, run.sources)
        actions, env = in_process(the_world, building)
        np.testing.assert_array_equal(run.actions, actions, err_msg=name)
        for served, local in zip(astuple(run.env.costs()), astuple(env.costs()), strict=True):
            np.testing.assert_array_equal(served, local, err_msg=name)
        assert np.any(actions > 0) and np.any(actions < 0), name  # it charges and discharges
