"""The MQTT bridge under hostile input and unreliable networks (issue #28, items 1, 6, 7, 10, 15).

Real parts only: Debian's mosquitto on a free loopback port
(tests/clients/home/test_bridge_mqtt.py's `Broker`), a real uvicorn server with the embedded
default ensemble, and the bridge itself, in a thread
(`MqttBridge.run`) or as the `chorus bridge mqtt` process. A network outage is a real TCP relay
between the bridge and the broker that the test cuts (every connection closed, new ones refused)
and restores, as ``ss -K`` plus a firewall would. Every wait is bounded.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt
import pytest

from clients.client import ChorusClient
from clients.controller import BatteryController, ControllerConfig
from clients.home.bridge import (
    BAD_READING,
    BrokerConfig,
    HomeBridge,
    HomeConfig,
    MqttBridge,
    Topics,
    redact_url,
)
from tests.clients.home import test_bridge_mqtt
from tests.clients.home.test_bridge_mqtt import (
    DEADLINE_S,
    MOSQUITTO,
    Broker,
    _reading_at,
    running_broker,
)
from tests.service_fixtures import stop_process

chorus_url = test_bridge_mqtt.chorus_url  # the module-scoped real server fixture, shared

HOME = "house6"
TOPICS = Topics.for_home(HOME)
NOW = datetime(2023, 1, 1, 13, tzinfo=UTC)
"""The bridge's clock in the tests that check timestamps against it."""
WAIT_S = 20.0
"""Longest wait for one answer, a connect or a reconnect (a shared 2-core machine)."""
QUIET_S = 1.0
"""How long a message that must not come is waited for."""
MAX_ANSWER_BYTES = 2000
"""An error message or log line about one message stays below this, whatever the message."""
SECRET = "S3cretPW"


def _good() -> dict[str, Any]:
    reading: dict[str, Any] = json.loads(_reading_at(NOW))
    return reading


def _with_number(field: str, digits: str) -> str:
    """A good reading whose `field` is the JSON number `digits` (too long for json.dumps)."""
    return json.dumps(_good() | {field: "@@"}).replace('"@@"', digits)


def _nested(depth: int) -> list[Any]:
    value: list[Any] = [1.0]
    for _ in range(depth):
        value = [value]
    return value


HOSTILE: dict[str, tuple[str, str | None]] = {
    # name: (payload, the field its error names)
    "100k_brackets": ("[" * 100_000, None),
    "50k_brackets": ("[" * 50_000, None),  # under the size cap: json's RecursionError
    "deep_objects": ('{"a":' * 10_000 + "1" + "}" * 10_000, None),
    "nested_value": (json.dumps(_good() | {"load_kwh": _nested(500)}), "load_kwh"),
    "int_400_digits": (_with_number("load_kwh", "1" + "0" * 400), "load_kwh"),  # OverflowError
    "int_5000_digits": (_with_number("load_kwh", "1" + "0" * 5000), "load_kwh"),  # digit limit
    "year_1": (json.dumps(_good() | {"timestamp": "0001-01-01T00:00:00+00:00"}), "timestamp"),
    "year_9999": (json.dumps(_good() | {"timestamp": "9999-12-31T23:00:00-23:00"}), "timestamp"),
    "60k_string": (json.dumps(_good() | {"soc": "x" * 60_000}), "soc"),
    "60k_key": (
        json.dumps(_good() | {"k" * 60_000: "x"}),
        "k" * 80 + "... (59920 more characters)",
    ),
    "10MB_string": (json.dumps(_good() | {"soc": "x" * 10_000_000}), None),
}


@pytest.fixture
def replay_bridge(chorus_url: str) -> Iterator[HomeBridge]:
    """A bridge without the clock check (replays): any year's timestamp reaches the calendar."""
    with ChorusClient(chorus_url) as client:
        controller = BatteryController(client, ControllerConfig(deadline_seconds=DEADLINE_S))
        config = HomeConfig(HOME, TOPICS, max_clock_skew_seconds=None)
        yield HomeBridge(config, controller)


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    """A mosquitto that persists its state (sessions, queued and retained messages)."""
    with running_broker(tmp_path, persistence=True) as running:
        yield running


# ---- item 1: no message ends the bridge; what one message logs is bounded ----------------------


@pytest.mark.parametrize("name", list(HOSTILE))
def test_a_hostile_reading_gets_a_bounded_error_and_the_idle_setpoint(
    replay_bridge: HomeBridge, name: str, caplog: pytest.LogCaptureFixture
) -> None:
    payload, field = HOSTILE[name]
    with caplog.at_level(logging.WARNING, logger="chorus.bridge"):
        error, setpoint = replay_bridge.handle(payload)
    assert error.topic == TOPICS.error and setpoint.topic == TOPICS.setpoint and setpoint.retain
    problem = json.loads(error.payload)
    assert problem["field"] == field, problem
    assert len(error.payload) < MAX_ANSWER_BYTES
    idle = json.loads(setpoint.payload)
    assert (idle["power_w"], idle["reason"]) == (0.0, BAD_READING)
    assert caplog.records and max(len(r.getMessage()) for r in caplog.records) < MAX_ANSWER_BYTES
    assert replay_bridge.decisions == 0


def test_huge_integers_and_dates_name_the_problem(replay_bridge: HomeBridge) -> None:
    def message(name: str) -> str:
        return str(json.loads(replay_bridge.handle(HOSTILE[name][0])[0].payload)["message"])

    assert message("int_400_digits") == "reading 'load_kwh' = inf is not a finite number"
    assert message("int_5000_digits") == "reading 'load_kwh' = inf is not a finite number"
    assert "outside the years 1..9999" in message("year_1")
    assert "outside the years 1..9999" in message("year_9999")
    assert "nested too deeply" in message("50k_brackets")
    assert "has 10000" in message("10MB_string") and "at most 65536" in message("10MB_string")


class Collector:
    """A plain MQTT client of the test: subscribes to topics and keeps every message it gets."""

    def __init__(self, port: int, *topics: str) -> None:
        self.messages: list[tuple[str, Any]] = []
        self._changed = threading.Condition()
        subscribed = threading.Event()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
        self.client.on_connect = lambda c, *_: c.subscribe([(t, 1) for t in topics])
        self.client.on_subscribe = lambda *_: subscribed.set()
        self.client.on_message = self._on_message
        self.client.connect("127.0.0.1", port)
        self.client.loop_start()
        assert subscribed.wait(WAIT_S), "the test's client could not subscribe"

    def _on_message(self, client: mqtt.Client, userdata: Any, message: mqtt.MQTTMessage) -> None:
        try:
            body: Any = json.loads(message.payload)
        except ValueError:
            body = message.payload.decode(errors="replace")
        with self._changed:
            self.messages.append((message.topic, body))
            self._changed.notify_all()

    def wait_for(
        self, wanted: Callable[[str, Any], bool], timeout_s: float = WAIT_S
    ) -> tuple[str, Any] | None:
        """The first message `wanted` accepts, waiting up to `timeout_s`; None if none came."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                for topic, body in self.messages:
                    if wanted(topic, body):
                        return topic, body
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._changed.wait(left)

    def count(self, topic: str) -> int:
        with self._changed:
            return sum(t == topic for t, _ in self.messages)

    def count_prefix(self, prefix: str) -> int:
        """Messages so far on topics that start with `prefix`."""
        with self._changed:
            return sum(t.startswith(prefix) for t, _ in self.messages)

    def publish(self, topic: str, payload: str, *, retain: bool = False) -> None:
        self.client.publish(topic, payload, qos=1, retain=retain).wait_for_publish(timeout=WAIT_S)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def _retained(port: int, topic: str) -> Any:
    """The retained message of `topic` now (None if there is none)."""
    collector = Collector(port, topic)
    try:
        found = collector.wait_for(lambda t, _: t == topic, QUIET_S)
    finally:
        collector.close()
    return None if found is None else found[1]


def _answer_to(stamp: datetime) -> Callable[[str, Any], bool]:
    """Accepts a decision's setpoint for the hour ending at `stamp` (not a bad reading's idle)."""

    def wanted(topic: str, body: Any) -> bool:
        return (
            topic == TOPICS.setpoint
            and body["timestamp"] == stamp.isoformat()
            and body["reason"] != BAD_READING
        )

    return wanted


@dataclass
class Running:
    runner: MqttBridge
    thread: threading.Thread


@contextlib.contextmanager
def running(bridge: HomeBridge, broker: BrokerConfig) -> Iterator[Running]:
    """`MqttBridge.run` in a thread, connected; stopped (bounded) on exit."""
    runner = MqttBridge(bridge, broker, discovery_prefix=None)
    thread = threading.Thread(target=runner.run, name="bridge", daemon=True)
    thread.start()
    try:
        assert runner.connected.wait(WAIT_S), "the bridge did not connect"
        yield Running(runner, thread)
    finally:
        runner.stop()
        thread.join(timeout=WAIT_S)


def test_the_bridge_outlives_every_hostile_message(
    broker: Broker, replay_bridge: HomeBridge
) -> None:
    collector = Collector(broker.port, TOPICS.error, TOPICS.setpoint, TOPICS.availability)
    config = BrokerConfig("127.0.0.1", broker.port, reconnect_max_seconds=1)
    try:
        with running(replay_bridge, config) as bridge:
            for payload, _ in HOSTILE.values():
                collector.publish(TOPICS.readings, payload)
            collector.publish(TOPICS.readings, _reading_at(NOW))
            answer = collector.wait_for(_answer_to(NOW))
            assert answer is not None and answer[1]["source"] == "server", collector.messages[-3:]
            assert bridge.thread.is_alive() and bridge.runner.connected.is_set()
            assert collector.count(TOPICS.error) == len(HOSTILE)
            assert _retained(broker.port, TOPICS.availability) == "online"
    finally:
        collector.close()


# ---- item 6: a stale reading leaves the current hour's setpoint in place -----------------------


def test_a_stale_reading_gets_an_error_but_leaves_the_current_setpoint(chorus_url: str) -> None:
    with ChorusClient(chorus_url) as client:
        controller = BatteryController(client, ControllerConfig(deadline_seconds=DEADLINE_S))
        bridge = HomeBridge(HomeConfig(HOME, TOPICS), controller, clock=lambda: NOW)
        setpoint, _ = bridge.handle(_reading_at(NOW))
        assert json.loads(setpoint.payload)["source"] == "server"
        for earlier in (NOW - timedelta(hours=1), NOW - timedelta(minutes=5)):
            (error,) = bridge.handle(_reading_at(earlier))  # the error only: no setpoint
            assert "older than the last hour answered" in json.loads(error.payload)["message"]
        fresh = HomeBridge(HomeConfig(HOME, TOPICS), controller, clock=lambda: NOW)
        (error,) = fresh.handle(_reading_at(NOW - timedelta(hours=3)))  # e.g. retained, at start
        assert "-3.00 h off the bridge's clock" in json.loads(error.payload)["message"]
        error, idle = fresh.handle(_reading_at(NOW + timedelta(hours=3)))  # ahead: hold
        assert json.loads(idle.payload)["reason"] == BAD_READING
        assert bridge.decisions == 1 and fresh.decisions == 0


def test_a_stale_reading_on_the_broker_never_replaces_the_retained_setpoint(
    broker: Broker, chorus_url: str
) -> None:
    earlier = NOW - timedelta(hours=1)
    collector = Collector(broker.port, TOPICS.error, TOPICS.setpoint)
    config = BrokerConfig("127.0.0.1", broker.port, reconnect_max_seconds=1)
    with ChorusClient(chorus_url) as client:
        controller = BatteryController(client, ControllerConfig(deadline_seconds=DEADLINE_S))
        try:
            with running(
                HomeBridge(HomeConfig(HOME, TOPICS), controller, clock=lambda: NOW), config
            ):
                collector.publish(TOPICS.readings, _reading_at(NOW))
                good = collector.wait_for(_answer_to(NOW))
                assert good is not None
                collector.publish(TOPICS.readings, _reading_at(earlier), retain=True)
                assert collector.wait_for(lambda t, b: t == TOPICS.error) is not None
                assert collector.wait_for(_answer_to(earlier), QUIET_S) is None
                assert _retained(broker.port, TOPICS.setpoint) == good[1]
            # A bridge starting now gets the retained old reading first thing.
            errors = collector.count(TOPICS.error)
            with running(
                HomeBridge(HomeConfig(HOME, TOPICS), controller, clock=lambda: NOW), config
            ):
                assert collector.wait_for(lambda t, _: collector.count(TOPICS.error) > errors)
                assert collector.wait_for(_answer_to(earlier), QUIET_S) is None
                assert _retained(broker.port, TOPICS.setpoint) == good[1]
        finally:
            collector.close()


# ---- item 7: a reading sent while the bridge is away is answered when it is back ---------------


class Relay:
    """A TCP relay from a free loopback port to the broker that the test can cut and restore.

    `cut` closes every relayed connection, and until `restore` each new one is closed as soon as
    it is accepted: the bridge's reconnects fail as they would with the network down. (The port
    stays bound throughout, so no other socket can take it in between.)
    """

    def __init__(self, target_port: int) -> None:
        self._target = target_port
        self._lock = threading.Lock()
        self._sockets: list[socket.socket] = []
        self._open = True
        self._listener = socket.create_server(("127.0.0.1", 0))
        self._listener.settimeout(0.1)
        self.port: int = self._listener.getsockname()[1]
        self._closed = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                near, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                if not self._open:
                    near.close()
                    continue
                far = socket.create_connection(("127.0.0.1", self._target), timeout=WAIT_S)
                for sock in (near, far):
                    sock.settimeout(None)
                self._sockets += [near, far]
            for source, sink in ((near, far), (far, near)):
                threading.Thread(target=_pump, args=(source, sink), daemon=True).start()

    def cut(self) -> None:
        with self._lock:
            self._open = False
            sockets, self._sockets = self._sockets, []
        for sock in sockets:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()

    def restore(self) -> None:
        with self._lock:
            self._open = True

    def close(self) -> None:
        self.cut()
        self._closed.set()
        self._listener.close()


def _pump(source: socket.socket, sink: socket.socket) -> None:
    with contextlib.suppress(OSError):
        while data := source.recv(65536):
            sink.sendall(data)
    with contextlib.suppress(OSError):
        sink.shutdown(socket.SHUT_RDWR)


@pytest.mark.parametrize("broker_restarts", [False, True], ids=["connection_dropped", "restart"])
def test_a_reading_sent_while_the_bridge_is_away_is_answered_after_it_reconnects(
    broker: Broker, replay_bridge: HomeBridge, broker_restarts: bool
) -> None:
    first, second = NOW, NOW + timedelta(hours=1)
    relay = Relay(broker.port)
    config = BrokerConfig("127.0.0.1", relay.port, reconnect_max_seconds=1)
    publisher = Collector(broker.port, TOPICS.setpoint)
    try:
        with running(replay_bridge, config) as bridge:
            publisher.publish(TOPICS.readings, _reading_at(first))
            assert publisher.wait_for(_answer_to(first)) is not None
            relay.cut()
            deadline = time.monotonic() + WAIT_S
            while bridge.runner.connected.is_set() and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not bridge.runner.connected.is_set(), "the bridge did not notice the cut"
            publisher.publish(TOPICS.readings, _reading_at(second))  # nobody there to hear it
            if broker_restarts:
                publisher.close()
                broker.restart()
            relay.restore()
            deadline = time.monotonic() + WAIT_S
            while time.monotonic() < deadline and replay_bridge.decisions < 2:
                time.sleep(0.05)
            assert replay_bridge.decisions == 2, "the reading sent while away was never answered"
            assert bridge.runner.sessions_resumed >= 1
            assert bridge.runner.client_id == f"chorus-bridge-{HOME}"
            answer = Collector(broker.port, TOPICS.setpoint)
            try:
                assert answer.wait_for(_answer_to(second)) is not None
            finally:
                answer.close()
    finally:
        relay.close()
        with contextlib.suppress(Exception):
            publisher.close()


class Blackhole:
    """A loopback TCP server that accepts and reads requests but never answers one."""

    def __init__(self) -> None:
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self.received = b""
        self._changed = threading.Condition()
        self._peers: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        with contextlib.suppress(OSError):
            while True:
                peer, _ = self._listener.accept()
                self._peers.append(peer)
                threading.Thread(target=self._read, args=(peer,), daemon=True).start()

    def _read(self, peer: socket.socket) -> None:
        with contextlib.suppress(OSError):
            while chunk := peer.recv(65536):
                with self._changed:
                    self.received += chunk
                    self._changed.notify_all()

    def wait_for(self, wanted: bytes, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while wanted not in self.received:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(left)
            return True

    def close(self) -> None:
        for held in (self._listener, *self._peers):
            with contextlib.suppress(OSError):
                held.close()


def _bridge_process(
    broker_port: int, url: str, deadline_s: float, log: Path
) -> subprocess.Popen[str]:
    command = [
        sys.executable, "-m", "chorus.cli", "bridge", "mqtt", "--home", HOME,
        "--broker", f"mqtt://127.0.0.1:{broker_port}", "--url", url, "--deadline", str(deadline_s),
        "--no-discovery", "--no-clock-check",
    ]  # fmt: skip
    with log.open("a") as handle:
        return subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT, text=True)


def test_a_reading_the_bridge_died_deciding_is_answered_by_the_next_bridge(
    broker: Broker, chorus_url: str, tmp_path: Path
) -> None:
    """A reading is acknowledged only once answered: killed mid-decision, the broker keeps it."""
    log = tmp_path / "bridge.log"
    collector = Collector(broker.port, TOPICS.setpoint, TOPICS.availability)
    server = Blackhole()
    bridge = _bridge_process(broker.port, f"http://127.0.0.1:{server.port}", 60.0, log)
    try:
        online = collector.wait_for(lambda t, b: t == TOPICS.availability and b == "online")
        assert online is not None, log.read_text()[-2000:]
        collector.publish(TOPICS.readings, _reading_at(NOW))
        # The bridge got the reading and is waiting for its decision: killed there.
        assert server.wait_for(b"POST ", WAIT_S), log.read_text()[-2000:]
        bridge.kill()
        bridge.wait(timeout=WAIT_S)
        assert collector.wait_for(_answer_to(NOW), QUIET_S) is None  # never answered
        bridge = _bridge_process(broker.port, chorus_url, DEADLINE_S, log)
        answer = collector.wait_for(_answer_to(NOW))
        assert answer is not None, "the reading the first bridge died on was lost"
        assert answer[1]["source"] == "server"
    finally:
        stop_process(bridge)
        server.close()
        collector.close()


def test_qos_0_is_refused_and_the_client_id_is_the_homes() -> None:
    with pytest.raises(ValueError, match="qos must be 1 or 2"):
        BrokerConfig("127.0.0.1", qos=0)
    with pytest.raises(ValueError, match="client id must not be empty"):
        BrokerConfig("127.0.0.1", client_id="")


# ---- item 10: credentials never show -----------------------------------------------------------


def _bridge_cli(
    *arguments: str, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "chorus.cli", "bridge", "mqtt", *arguments],
        capture_output=True, text=True, timeout=60, env=env,
    )  # fmt: skip


@pytest.mark.parametrize(
    "url",
    [
        f"mqtts://alice:{SECRET}@host:99999",  # bad port
        f"http://alice:{SECRET}@host",  # wrong scheme
        f"mqtt://alice:{SECRET}@",  # no host
        f"alice:{SECRET}@host",  # no scheme
        f"mqtt://alice:{SECRET}/x@host:99999",  # an unencoded / in the password
        f"mqtt://alice:{SECRET}@[::1",  # not even a URL
    ],
)
def test_a_bad_broker_url_never_shows_the_password(url: str) -> None:
    run = _bridge_cli("--broker", url, "--home", HOME)
    assert run.returncode == 2
    assert SECRET not in run.stdout + run.stderr
    assert run.stderr.startswith("chorus bridge mqtt: broker URL") and run.stderr.count("\n") == 1
    assert "alice:***@" in run.stderr


def test_credentials_are_redacted_in_reprs_and_urls() -> None:
    broker = BrokerConfig.from_url(f"mqtt://alice:{SECRET}@127.0.0.1")
    assert broker.password == SECRET and SECRET not in repr(broker)
    assert redact_url(f"mqtts://a:{SECRET}@h:1") == "mqtts://a:***@h:1"
    assert redact_url("mqtt://alice@h") == "mqtt://alice@h"  # no password, nothing to hide


def _password_broker(tmp_path: Path, password: str) -> Broker:
    if MOSQUITTO is None:
        pytest.skip("mosquitto not installed (Debian package `mosquitto`)")
    passwords = tmp_path / "passwords"
    subprocess.run(
        ["mosquitto_passwd", "-b", "-c", str(passwords), "alice", password],
        check=True, capture_output=True, timeout=30,
    )  # fmt: skip
    broker = Broker(tmp_path, password_file=passwords)
    broker.start()
    return broker


@pytest.mark.parametrize("source", ["environment", "file"])
def test_the_password_from_the_environment_or_a_file_logs_in(
    tmp_path: Path, chorus_url: str, source: str
) -> None:
    broker = _password_broker(tmp_path, SECRET)
    env = {k: v for k, v in os.environ.items() if k != "CHORUS_MQTT_PASSWORD"}
    options = ["--password-file", str(tmp_path / "secret")]
    if source == "environment":
        env["CHORUS_MQTT_PASSWORD"], options = SECRET, []
    else:
        (tmp_path / "secret").write_text(SECRET + "\n")
    command = [
        sys.executable, "-m", "chorus.cli", "bridge", "mqtt", "--home", HOME, *options,
        "--broker", f"mqtt://alice@127.0.0.1:{broker.port}", "--url", chorus_url,
        "--deadline", str(DEADLINE_S), "--no-clock-check", "--hours", "1", "--log-level", "debug",
    ]  # fmt: skip
    log_path = tmp_path / "bridge.log"
    with log_path.open("wb") as log:
        bridge = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        _login_and_answer(broker, bridge)  # the broker refuses anyone without alice's password
        assert bridge.wait(timeout=WAIT_S) == 0
    finally:
        if bridge.poll() is None:
            stop_process(bridge)  # type: ignore[arg-type]
        broker.stop()
    log_text = log_path.read_text()
    assert "connected to 127.0.0.1" in log_text and SECRET not in log_text, log_text[-2000:]


def _login_and_answer(broker: Broker, bridge: subprocess.Popen[bytes]) -> None:
    """Publish a reading as alice until the bridge (a subprocess) answers it and exits."""
    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
    client.username_pw_set("alice", SECRET)
    answered = threading.Event()
    client.on_connect = lambda c, *_: c.subscribe(TOPICS.setpoint, qos=1)
    client.on_message = lambda *_: answered.set()
    client.connect("127.0.0.1", broker.port)
    client.loop_start()
    try:
        deadline = time.monotonic() + 3 * WAIT_S
        while not answered.is_set() and bridge.poll() is None and time.monotonic() < deadline:
            client.publish(TOPICS.readings, _reading_at(NOW), qos=1)
            answered.wait(1.0)
        assert answered.is_set(), "the bridge never answered: did it log in?"
    finally:
        client.disconnect()
        client.loop_stop()


# ---- item 15: topics are checked at start ------------------------------------------------------


@pytest.mark.parametrize(
    ("option", "value", "names"),
    [
        ("--topic-prefix", "a/+", "topic prefix 'a/+' must not contain '+'"),
        ("--topic-prefix", "#", "topic prefix '#' must not contain '#'"),
        ("--topic-prefix", "", "topic prefix must not be empty"),
        ("--topic-prefix", "$SYS", "topic prefix '$SYS' must not start with '$'"),
        ("--home", "a/b", "home id 'a/b' must not contain '/'"),
        ("--readings-topic", "meters/#", "readings topic 'meters/#' must not contain '#'"),
        ("--discovery-prefix", "ha/+", "discovery prefix 'ha/+' must not contain '+'"),
    ],
)
def test_a_bad_topic_is_refused_at_start(option: str, value: str, names: str) -> None:
    arguments = {"--broker": "mqtt://127.0.0.1:1", "--home": HOME, option: value}
    run = _bridge_cli(*(part for pair in arguments.items() for part in pair))
    assert run.returncode == 2
    assert run.stderr.startswith(f"chorus bridge mqtt: {names}") and run.stderr.count("\n") == 1
