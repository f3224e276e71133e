"""`chorus bridge mqtt` against a real mosquitto broker and a real Chorus server (issue #16).

The end-to-end test runs the bridge's CLI as a subprocess between Debian's `mosquitto` (started
here on a free loopback port, as tests/service/test_prometheus_live.py starts Prometheus) and a real
uvicorn server with the embedded default ensemble. The simulated battery of building 6 publishes a
week of readings; the broker is killed and restarted with an hour in flight; bad readings are
mixed in. Every hour's action must equal `chorus drive` over HTTP bit for bit.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import paho.mqtt.client as mqtt
import pytest

from clients.client import ChorusClient
from clients.controller import BatteryController, ControllerConfig
from clients.drive import DriveConfig, drive
from clients.home.bridge import BAD_READING, BrokerConfig, HomeBridge, HomeConfig, Topics
from clients.home.setpoints import HomeBattery, setpoint_w
from clients.home.simulated import SimulatedHome, reading_from_observation, row_timestamp
from clients.sim.vec_env import VecBatteryEnv
from tests.service_fixtures import free_port, running_server, stop_process

MOSQUITTO = shutil.which("mosquitto") or shutil.which("mosquitto", path="/usr/sbin")
WEEK_H = 168
RESTART_AT_HOUR = 84
BAD_AT_HOUR = 40
DEADLINE_S = 10.0  # generous: a shared 2-core machine must not turn a slow answer into a fallback
BROKER_START_TIMEOUT_S = 10.0
BRIDGE_EXIT_TIMEOUT_S = 60.0
HOME = "house6"


@pytest.fixture(scope="module")
def chorus_url() -> Iterator[str]:
    """A real server over the embedded model repository (the shipped default ensemble)."""
    from service.settings import Settings

    with running_server(Settings()) as url:
        yield url


class Broker:
    """mosquitto on 127.0.0.1:`port`, restartable on the same port.

    Anonymous unless a `password_file` (mosquitto_passwd's) is given; with `persistence` it keeps
    sessions, queued messages and retained ones across a restart in `workdir`, as a production
    broker configured with mosquitto's ``persistence true`` does.
    """

    def __init__(
        self, workdir: Path, *, persistence: bool = False, password_file: Path | None = None
    ) -> None:
        self.port = free_port()
        self.config = workdir / "mosquitto.conf"
        lines = [f"listener {self.port} 127.0.0.1"]
        if password_file is None:
            lines.append("allow_anonymous true")
        else:
            lines += ["allow_anonymous false", f"password_file {password_file}"]
        if os.geteuid() == 0:
            lines.append(
                "user root"
            )  # as root mosquitto would switch to a user who cannot write here
        if persistence:
            lines += ["persistence true", f"persistence_location {workdir}/"]
        else:
            lines.append("persistence false")
        self.config.write_text("\n".join(lines) + "\n")
        self.log = workdir / "mosquitto.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        assert MOSQUITTO is not None
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen(
                [MOSQUITTO, "-c", str(self.config)], stdout=log, stderr=subprocess.STDOUT
            )
        deadline = time.monotonic() + BROKER_START_TIMEOUT_S
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.log.read_text()[-2000:]
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                return
            except OSError:
                time.sleep(0.05)
        raise AssertionError(f"mosquitto did not listen within {BROKER_START_TIMEOUT_S} s")

    def kill(self) -> None:
        """A broker crash: SIGKILL, no goodbye to the clients."""
        assert self.proc is not None
        self.proc.kill()
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        """A clean shutdown (SIGTERM): a persistent broker saves its state."""
        if self.proc is not None and self.proc.poll() is None:
            stop_process(self.proc)  # type: ignore[arg-type]

    def restart(self) -> None:
        self.stop()
        self.start()


@contextlib.contextmanager
def running_broker(workdir: Path, *, persistence: bool = False) -> Iterator[Broker]:
    """A started `Broker` in `workdir`, stopped on exit; the test is skipped without mosquitto."""
    if MOSQUITTO is None:
        pytest.skip(
            "mosquitto not installed (Debian package `mosquitto`; .ci/install-system-deps.sh)"
        )
    running = Broker(workdir, persistence=persistence)
    running.start()
    try:
        yield running
    finally:
        running.stop()


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    with running_broker(tmp_path) as running:
        yield running


class Probe:
    """A plain MQTT client of the test: publishes raw payloads, collects a topic's messages."""

    def __init__(self, port: int, topic: str) -> None:
        self.messages: list[dict[str, object]] = []
        self.connected = threading.Event()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
        self.client.on_connect = lambda c, *_: (c.subscribe(topic, qos=1), self.connected.set())
        self.client.on_message = lambda c, u, m: self.messages.append(json.loads(m.payload))
        self.client.connect("127.0.0.1", port)
        self.client.loop_start()
        assert self.connected.wait(10), "probe could not connect"

    def publish(self, topic: str, payload: str) -> None:
        self.client.publish(topic, payload, qos=1).wait_for_publish(timeout=5)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def _bridge_process(broker_port: int, chorus_url: str, log: Path) -> subprocess.Popen[bytes]:
    command = [
        sys.executable, "-m", "chorus.cli", "bridge", "mqtt",
        "--broker", f"mqtt://127.0.0.1:{broker_port}", "--url", chorus_url, "--home", HOME,
        "--deadline", str(DEADLINE_S), "--no-clock-check", "--reconnect-max", "1",
        "--hours", str(WEEK_H),
    ]  # fmt: skip
    with log.open("wb") as handle:
        return subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT)


def _bad_payloads(t: int) -> list[tuple[str, str | None]]:
    """(payload, field the error must name) — none of them has the timestamp the home waits on."""
    env = VecBatteryEnv([6], "test")
    good = reading_from_observation(env.reset()[0], int(env.data_rows[0]))
    later = row_timestamp(int(env.data_rows[0]) + 10_000).isoformat()  # never a driven hour
    missing = {k: v for k, v in good.items() if k != "load_kwh"} | {"timestamp": later}
    stale = good | {"timestamp": row_timestamp(int(env.data_rows[t]) - 2).isoformat()}
    as_string = good | {"timestamp": later, "soc": "0.5"}
    return [
        (json.dumps(missing), "load_kwh"),
        (
            json.dumps(good | {"timestamp": later, "outdoor_temperature_c": math.nan}),
            "outdoor_temperature_c",
        ),
        (json.dumps(stale), "timestamp"),
        (json.dumps(as_string), "soc"),
        ("{not json", None),
    ]


def test_a_week_over_mqtt_equals_the_http_drive_through_a_broker_restart(
    broker: Broker, chorus_url: str, tmp_path: Path
) -> None:
    topics = Topics.for_home(HOME)
    bridge = _bridge_process(broker.port, chorus_url, tmp_path / "bridge.log")
    probe = Probe(broker.port, topics.error)
    home = SimulatedHome(
        BrokerConfig("127.0.0.1", broker.port, reconnect_max_seconds=1),
        topics,
        building=6,
        republish_seconds=1.0,
        hour_timeout_seconds=30.0,
    )

    def on_published(t: int) -> None:
        if t == BAD_AT_HOUR:
            for payload, _ in _bad_payloads(t):
                probe.publish(topics.readings, payload)
        if t == RESTART_AT_HOUR:  # the hour's reading is in flight when the broker dies
            probe.close()
            broker.kill()
            broker.start()

    try:
        run = home.run(WEEK_H, on_published=on_published)
        assert bridge.wait(timeout=BRIDGE_EXIT_TIMEOUT_S) == 0  # it answered exactly 168 hours
    finally:
        if bridge.poll() is None:
            stop_process(bridge)  # type: ignore[arg-type]
        probe.close()
    log = (tmp_path / "bridge.log").read_text()
    assert "lost the broker" in log, log[-3000:]
    assert "planner made for" not in log  # the default's planner is for this 6.4 kWh battery

    reference = drive(
        DriveConfig(
            url=chorus_url,
            buildings=(6,),
            hours=WEEK_H,
            controller=ControllerConfig(deadline_seconds=DEADLINE_S),
        )
    )
    np.testing.assert_array_equal(run.actions, reference.trajectory.action[:, 0])
    assert set(run.sources) == {"server"} and reference.buildings[0].fallbacks == 0
    costs = run.env.costs()
    assert float(costs.price_cost[0]) == reference.buildings[0].price_cost
    assert float(costs.emission_cost[0]) == reference.buildings[0].emission_cost
    # The setpoints are the actions in W at each hour's SoC (0 at the start of the split).
    soc_before = np.concatenate([[0.0], reference.trajectory.soc[:-1, 0]])
    np.testing.assert_array_equal(run.power_w, setpoint_w(run.actions, soc_before, HomeBattery()))
    assert np.any(run.power_w > 0) and np.any(run.power_w < 0)

    # One subscription, QoS 1, one publisher: the errors come back in the order sent.
    errors = probe.messages
    assert [e["field"] for e in errors] == [f for _, f in _bad_payloads(BAD_AT_HOUR)], errors
    assert "nan is not a finite number" in str(errors[1]["message"])


# ---- HomeBridge without a broker: the same bridge object, fed payloads directly ----------------


@pytest.fixture
def home_bridge(chorus_url: str) -> Iterator[HomeBridge]:
    now = datetime(2023, 1, 1, 13, tzinfo=UTC)
    with ChorusClient(chorus_url) as client:
        controller = BatteryController(client, ControllerConfig(deadline_seconds=DEADLINE_S))
        yield HomeBridge(HomeConfig(HOME, Topics.for_home(HOME)), controller, clock=lambda: now)


def _reading_at(end: datetime) -> str:
    env = VecBatteryEnv([6], "test")
    return json.dumps(reading_from_observation(env.reset()[0], 0) | {"timestamp": end.isoformat()})


def test_bad_readings_get_an_error_and_the_idle_fallback(home_bridge: HomeBridge) -> None:
    hour_off = datetime(2023, 1, 1, 14, tzinfo=UTC)  # the bridge's clock says 13:00 UTC
    for payload, field in [
        (_reading_at(hour_off), "timestamp"),
        ("[1, 2]", None),
        (json.dumps({"timestamp": "2023-01-01T13:00:00+00:00"}), "outdoor_temperature_c"),
    ]:
        error, setpoint = home_bridge.handle(payload)
        assert error.topic == f"chorus/{HOME}/error" and not error.retain
        assert json.loads(error.payload)["field"] == field
        idle = json.loads(setpoint.payload)
        assert (idle["power_w"], idle["action"], idle["reason"]) == (0.0, 0.0, BAD_READING)
    assert (
        "+1.00 h off the bridge's clock"
        in json.loads(home_bridge.handle(_reading_at(hour_off))[0].payload)["message"]
    )
    assert home_bridge.decisions == 0


def test_a_repeated_hour_is_answered_again_without_a_second_decision(
    home_bridge: HomeBridge,
) -> None:
    payload = _reading_at(datetime(2023, 1, 1, 13, tzinfo=UTC))
    first = home_bridge.handle(payload)
    assert home_bridge.handle(payload) == first
    assert home_bridge.decisions == 1
    setpoint, diversity = (json.loads(m.payload) for m in first)
    assert setpoint["source"] == "server" and setpoint["timestamp"] == "2023-01-01T13:00:00+00:00"
    assert diversity["action_std"] > 0 and diversity["sigma_cv"] > 0
    earlier = home_bridge.handle(_reading_at(datetime(2023, 1, 1, 12, 55, tzinfo=UTC)))
    assert json.loads(earlier[0].payload)["field"] == "timestamp"


def test_home_assistant_discovery_messages(home_bridge: HomeBridge) -> None:
    messages = home_bridge.discovery("homeassistant")
    configs = {m.topic: json.loads(m.payload) for m in messages}
    assert all(m.retain for m in messages)
    setpoint = configs[f"homeassistant/sensor/chorus_{HOME}_setpoint/config"]
    assert setpoint["unique_id"] == f"chorus_{HOME}_setpoint"
    assert setpoint["state_topic"] == f"chorus/{HOME}/setpoint"
    assert setpoint["unit_of_measurement"] == "W" and setpoint["device_class"] == "power"
    assert setpoint["availability"][0]["topic"] == f"chorus/{HOME}/availability"
    assert {c["device"]["identifiers"][0] for c in configs.values()} == {f"chorus_{HOME}"}
    assert len({c["unique_id"] for c in configs.values()}) == len(configs) == 6


def test_broker_urls() -> None:
    plain = BrokerConfig.from_url("mqtt://127.0.0.1")
    assert (plain.host, plain.port, plain.tls) == ("127.0.0.1", 1883, False)
    secure = BrokerConfig.from_url("mqtts://u%40x:p@broker.local", qos=2)
    assert (secure.port, secure.tls, secure.username, secure.password, secure.qos) == (
        8883, True, "u@x", "p", 2,
    )  # fmt: skip
    for bad in ("http://host", "mqtt://", "mqtt://host:99999"):
        with pytest.raises(ValueError, match="broker URL"):
            BrokerConfig.from_url(bad)


def test_the_cli_explains_the_extra_when_paho_is_missing(tmp_path: Path) -> None:
    blocker = tmp_path / "paho"  # a package named paho that cannot be imported
    blocker.mkdir()
    (blocker / "__init__.py").write_text("raise ImportError('paho blocked by the test')\n")
    env = {"PYTHONPATH": f"{tmp_path}:{Path.cwd()}", "PATH": "/usr/bin:/bin"}
    help_run = subprocess.run(
        [sys.executable, "-m", "chorus.cli", "--help"], env=env, capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip
    assert help_run.returncode == 0 and "bridge" in help_run.stdout
    bridge_run = subprocess.run(
        [sys.executable, "-m", "chorus.cli", "bridge", "mqtt", "--broker", "mqtt://h",
         "--home", "x"], env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert bridge_run.returncode == 1
    assert "pip install 'chorus-ensembles[bridge]'" in bridge_run.stderr
