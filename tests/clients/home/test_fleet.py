"""One bridge for many homes against a real mosquitto and a real Chorus server (issue #31).

The fleet runs in a thread (`MqttFleet.run`) or as the `chorus bridge mqtt --homes` process;
homes are plain MQTT clients of the test that publish readings (the reading of building 6 at a
chosen timestamp, `tests.clients.home.test_bridge_mqtt._reading_at`). Every wait is bounded.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest

from clients.client import ChorusClient
from clients.controller import ControllerConfig
from clients.home.bridge import BAD_READING, BrokerConfig
from clients.home.fleet import Fleet, FleetLimits, MqttFleet
from clients.home.store import HomeStore, epoch_seconds
from tests.clients.home import test_bridge_mqtt
from tests.clients.home.test_bridge_mqtt import (
    DEADLINE_S,
    Broker,
    _reading_at,
    running_broker,
)
from tests.clients.home.test_bridge_reliability import WAIT_S, Collector, _retained
from tests.service_fixtures import stop_process

chorus_url = test_bridge_mqtt.chorus_url  # the module-scoped real server fixture, shared

NOW = datetime(2023, 1, 1, 13, tzinfo=UTC)
REPLAY = {"max_clock_skew_seconds": None}
"""Profile of a replayed home: any timestamp (the readings are of 2023)."""
LIMITS = FleetLimits()
ON_TIME_S = 5.0
"""A reading of a well-behaved home is answered within this, flood or not (deadline: 10 s)."""


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    with running_broker(tmp_path) as running:
        yield running


@contextlib.contextmanager
def fleet_thread(
    chorus_url: str,
    port: int,
    homes: dict[str, dict[str, Any]],
    *,
    client_id: str = "fleet-test",
    share_group: str | None = None,
    store: HomeStore | None = None,
    discovery_prefix: str | None = None,
    clock: Any = None,
    limits: FleetLimits = LIMITS,
    max_batch: int = 256,
) -> Iterator[MqttFleet]:
    """An `MqttFleet` serving `homes` in a thread, connected; stopped (bounded) on exit."""
    with ChorusClient(chorus_url) as client:
        options: dict[str, Any] = {} if clock is None else {"clock": clock}
        fleet = Fleet(
            client, ControllerConfig(deadline_seconds=DEADLINE_S), store=store, limits=limits,
            **options,
        )  # fmt: skip
        for home, profile in homes.items():
            fleet.add(home, profile)
        broker = BrokerConfig("127.0.0.1", port, client_id=client_id, reconnect_max_seconds=1)
        runner = MqttFleet(
            fleet,
            broker,
            discovery_prefix=discovery_prefix,
            share_group=share_group,
            max_batch=max_batch,
        )
        thread = threading.Thread(target=runner.run, name=client_id, daemon=True)
        thread.start()
        try:
            assert runner.connected.wait(WAIT_S), "the fleet bridge did not connect"
            yield runner
        finally:
            runner.stop()
            thread.join(timeout=WAIT_S)
        assert not thread.is_alive()


def _setpoint_of(home: str, stamp: datetime) -> Any:
    def wanted(topic: str, body: Any) -> bool:
        return (
            topic == f"chorus/{home}/setpoint"
            and isinstance(body, dict)
            and body.get("timestamp") == stamp.isoformat()
            and body.get("reason") != BAD_READING
        )

    return wanted


def test_three_homes_garbage_flood_and_fine_on_one_bridge(broker: Broker, chorus_url: str) -> None:
    homes = {name: REPLAY for name in ("garbage", "flood", "fine")}
    collector = Collector(broker.port, "chorus/+/setpoint", "chorus/+/error")
    try:
        with fleet_thread(chorus_url, broker.port, homes) as runner:
            for hour in range(200):  # the flood: a new hour each time, as fast as QoS 1 goes
                stamp = NOW + timedelta(hours=hour)
                collector.client.publish("chorus/flood/readings", _reading_at(stamp), qos=1)
            collector.publish("chorus/garbage/readings", "{not json")
            sent = time.monotonic()
            collector.publish("chorus/fine/readings", _reading_at(NOW))
            answer = collector.wait_for(_setpoint_of("fine", NOW), WAIT_S)
            latency_s = time.monotonic() - sent
            assert answer is not None and answer[1]["source"] == "server"
            assert answer[1]["valid_until"] == (NOW + timedelta(hours=1)).isoformat()
            assert latency_s < ON_TIME_S, latency_s
            garbage = collector.wait_for(lambda t, _: t == "chorus/garbage/error")
            assert garbage is not None and "not JSON" in garbage[1]["message"]
            idle = collector.wait_for(
                lambda t, b: t == "chorus/garbage/setpoint" and b["reason"] == BAD_READING
            )
            assert idle is not None and idle[1]["power_w"] == 0.0
            limited = collector.wait_for(
                lambda t, b: t == "chorus/flood/error" and "rate limit" in b["message"]
            )
            assert limited is not None
            time.sleep(0.5)  # let the flood's tail arrive
            assert collector.count("chorus/flood/error") == 1  # one per burst, not per message
            flood_answers = runner.fleet.homes["flood"].decisions
            assert 1 <= flood_answers <= LIMITS.burst
            assert runner.fleet.dropped >= 200 - LIMITS.burst
            assert runner.fleet.homes["fine"].decisions == 1
    finally:
        collector.close()


def test_rounds_overlap_their_calls_and_each_home_is_answered_once_per_hour_in_order(
    broker: Broker, chorus_url: str
) -> None:
    """Readings that queue up are checked while the round before waits for the server (batches
    of 4 here, so 40 homes × 3 hours make many rounds); a home's repeated hour, sent while its
    first is in flight, still gets the first answer and no second decision; every home's
    setpoints come in hour order."""
    homes = {f"h{i:02d}": REPLAY for i in range(40)}
    stamps = [NOW + timedelta(hours=h) for h in range(3)]
    collector = Collector(broker.port, "chorus/+/setpoint")
    try:
        with fleet_thread(chorus_url, broker.port, homes, max_batch=4) as runner:
            for stamp in stamps:
                for home in homes:
                    topic = f"chorus/{home}/readings"
                    collector.client.publish(topic, _reading_at(stamp), qos=1)
                    if home < "h05":  # a repeat right behind it
                        collector.client.publish(topic, _reading_at(stamp), qos=1)
            expected = len(homes) * len(stamps) + 5 * len(stamps)
            deadline = time.monotonic() + 60.0
            while collector.count_prefix("chorus/") < expected and time.monotonic() < deadline:
                time.sleep(0.05)
            assert runner.overlapped > 0
            assert runner.fleet.decided == len(homes) * len(stamps)
    finally:
        collector.close()
    by_home: dict[str, list[Any]] = {}
    for topic, body in collector.messages:
        by_home.setdefault(topic.split("/")[1], []).append(body)
    for home, bodies in by_home.items():
        hours = [b["timestamp"] for b in bodies]
        repeats = 2 if home < "h05" else 1
        assert hours == [s.isoformat() for s in stamps for _ in range(repeats)], home
        assert all(b["source"] == "server" for b in bodies), home
        if repeats == 2:
            assert bodies[0::2] == bodies[1::2], home  # the repeat is the first answer
    assert len(by_home) == len(homes)


def test_a_late_subscriber_never_gets_last_hours_setpoint_and_removal_clears_it(
    broker: Broker, chorus_url: str
) -> None:
    """The clock stands 2 s before the end of the hour the setpoint acts on: the broker drops
    the retained setpoint then (MQTT 5 message expiry). A home added by its retained config
    topic and removed by clearing it leaves no retained setpoint nor discovery config."""
    clock_now = NOW + timedelta(hours=1) - timedelta(seconds=2)
    profile = {"max_clock_skew_seconds": 3600}
    collector = Collector(broker.port, "chorus/+/setpoint", "chorus/+/error")
    try:
        with fleet_thread(
            chorus_url, broker.port, {"a": profile}, clock=lambda: clock_now,
            discovery_prefix="homeassistant",
        ):  # fmt: skip
            collector.publish("chorus/a/readings", _reading_at(NOW))
            assert collector.wait_for(_setpoint_of("a", NOW)) is not None
            assert _retained(broker.port, "chorus/a/setpoint") is not None
            time.sleep(3.0)
            assert _retained(broker.port, "chorus/a/setpoint") is None

            # A home that joins by its retained config topic, then leaves.
            collector.publish("chorus/b/config", json.dumps(profile), retain=True)
            deadline = time.monotonic() + WAIT_S
            while time.monotonic() < deadline:  # the config is read on the bridge's thread
                collector.publish("chorus/b/readings", _reading_at(NOW))
                if collector.wait_for(_setpoint_of("b", NOW), 0.5) is not None:
                    break
            discovery = "homeassistant/sensor/chorus_b_setpoint/config"
            assert _retained(broker.port, discovery) is not None
            collector.publish("chorus/b/config", "", retain=True)
            deadline = time.monotonic() + WAIT_S
            while time.monotonic() < deadline:
                if _retained(broker.port, discovery) is None:
                    break
            assert _retained(broker.port, discovery) is None
            assert _retained(broker.port, "chorus/b/setpoint") is None
            assert _retained(broker.port, "chorus/b/diversity") is None

            # A bad config is answered on the home's error topic, naming the key.
            collector.publish("chorus/c/config", json.dumps({"capacity_kwh": -1}))
            bad = collector.wait_for(lambda t, _: t == "chorus/c/error")
            assert bad is not None and bad[1]["field"] == "capacity_kwh", bad
            assert "bad config" in bad[1]["message"]
    finally:
        collector.close()


def test_two_bridges_in_a_share_group_split_the_homes_answering_each_hour_once(
    broker: Broker, chorus_url: str, tmp_path: Path
) -> None:
    homes = {f"h{i}": REPLAY for i in range(12)}
    hours = [NOW + timedelta(hours=h) for h in range(3)]
    stores = [HomeStore(tmp_path / f"bridge{i}.db") for i in range(2)]
    collector = Collector(broker.port, "chorus/+/setpoint")
    try:
        with (
            fleet_thread(chorus_url, broker.port, homes, client_id="b0", share_group="chorus",
                         store=stores[0]) as first,
            fleet_thread(chorus_url, broker.port, homes, client_id="b1", share_group="chorus",
                         store=stores[1]) as second,
        ):  # fmt: skip
            for stamp in hours:
                for home in homes:
                    collector.client.publish(f"chorus/{home}/readings", _reading_at(stamp), qos=1)
                for home in homes:
                    assert collector.wait_for(_setpoint_of(home, stamp)) is not None, home
            decided = (first.fleet.decided, second.fleet.decided)
        rows = stores[0].hours() + stores[1].hours()
        expected = sorted((h, epoch_seconds(s)) for h in homes for s in hours)
        assert sorted(rows) == expected  # every hour answered, none twice (across both bridges)
        assert sum(decided) == len(expected) and min(decided) > 0, decided  # both took a share
        assert collector.count("chorus/h0/setpoint") == len(hours)
    finally:
        collector.close()
        for store in stores:
            store.close()


# ---- kill -9 mid-hour, restart on the same --state-db ---------------------------------------

FLEET_HOMES = 30
_DECIDED = re.compile(r"answered \d+ readings: (\d+) decided")


def _fleet_process(
    broker_port: int, chorus_url: str, homes_file: Path, state_db: Path, log: Path
) -> subprocess.Popen[bytes]:
    command = [
        sys.executable, "-m", "chorus.cli", "bridge", "mqtt", "--homes", str(homes_file),
        "--broker", f"mqtt://127.0.0.1:{broker_port}", "--url", chorus_url,
        "--client-id", "fleet-restart", "--state-db", str(state_db), "--no-clock-check",
        "--deadline", str(DEADLINE_S), "--no-discovery", "--max-batch", "4",
        "--batch-wait-ms", "20",
    ]  # fmt: skip
    with log.open("ab") as handle:
        return subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT)


def test_kill_9_mid_hour_then_restart_answers_every_hour_once(
    broker: Broker, chorus_url: str, tmp_path: Path
) -> None:
    homes = [f"k{i}" for i in range(FLEET_HOMES)]
    homes_file = tmp_path / "homes.json"
    homes_file.write_text(json.dumps([{"home": h} for h in homes]))
    state_db, log = tmp_path / "state.db", tmp_path / "fleet.log"
    hours = [NOW + timedelta(hours=h) for h in range(3)]
    collector = Collector(broker.port, "chorus/+/setpoint", "chorus/+/error")
    bridge = _fleet_process(broker.port, chorus_url, homes_file, state_db, log)
    try:
        for index, stamp in enumerate(hours):
            if index == 0:  # the bridge's session must exist before readings are queued for it
                deadline = time.monotonic() + 3 * WAIT_S
                while collector.wait_for(_setpoint_of(homes[0], stamp), 0.5) is None:
                    assert time.monotonic() < deadline, log.read_text()[-2000:]
                    collector.publish(f"chorus/{homes[0]}/readings", _reading_at(stamp))
            for home in homes:
                collector.client.publish(f"chorus/{home}/readings", _reading_at(stamp), qos=1)
            if index == 1:  # mid-hour: some homes answered, the rest queued or in a batch
                assert collector.wait_for(_setpoint_of(homes[0], stamp)) is not None
                bridge.send_signal(signal.SIGKILL)
                bridge.wait(timeout=WAIT_S)
                answered_before = sum(
                    collector.wait_for(_setpoint_of(h, stamp), 0) is not None for h in homes
                )
                bridge = _fleet_process(broker.port, chorus_url, homes_file, state_db, log)
            for home in homes:
                found = collector.wait_for(_setpoint_of(home, stamp), 3 * WAIT_S)
                assert found is not None, (home, stamp, log.read_text()[-2000:])
            if index == 1:  # every home sends the hour again, and one the hour before: the
                # restarted bridge knows from the database what was answered before the kill
                for home in homes:
                    collector.client.publish(f"chorus/{home}/readings", _reading_at(stamp), qos=1)
                collector.publish(f"chorus/{homes[-1]}/readings", _reading_at(hours[0]))
                stale = collector.wait_for(
                    lambda t, b: (
                        t == f"chorus/{homes[-1]}/error"
                        and "older than the last hour answered" in b["message"]
                    )
                )
                assert stale is not None
    finally:
        stop_process(bridge)  # type: ignore[arg-type]
        collector.close()
    assert answered_before < FLEET_HOMES  # killed mid-hour: some of its homes still waited
    store = HomeStore(state_db)
    expected = sorted((h, epoch_seconds(s)) for h in homes for s in hours)
    assert sorted(store.hours()) == expected  # none lost
    text = log.read_text()
    assert "was already stored" not in text  # no hour decided again after the restart
    # The killed process may have decided (and stored) a batch it never got to log.
    assert sum(int(n) for n in _DECIDED.findall(text)) <= len(expected)
    # Every setpoint a home got for an hour is the same answer (a redelivery re-sends it).
    for home in homes:
        for stamp in hours:
            bodies = {
                json.dumps(b, sort_keys=True)
                for t, b in collector.messages
                if _setpoint_of(home, stamp)(t, b)
            }
            assert len(bodies) == 1, (home, stamp, bodies)


# ---- Fleet.handle_batch without a broker ---------------------------------------------------


def test_a_batch_decides_each_home_once_per_hour_one_call_per_battery(chorus_url: str) -> None:
    with ChorusClient(chorus_url) as client:
        fleet = Fleet(client, ControllerConfig(deadline_seconds=DEADLINE_S))
        fleet.add("a", REPLAY)
        fleet.add("b", REPLAY | {"capacity_kwh": 10.0})
        later = NOW + timedelta(hours=1)
        items = [
            ("a", _reading_at(NOW)), ("a", _reading_at(NOW)), ("a", _reading_at(later)),
            ("b", _reading_at(NOW)), ("ghost", _reading_at(NOW)),
        ]  # fmt: skip
        messages = fleet.handle_batch(items)
    setpoints = [json.loads(m.payload) for m in messages if m.topic.endswith("/setpoint")]
    assert [(m["timestamp"], m["source"]) for m in setpoints] == [
        (NOW.isoformat(), "server"),  # a and b in round 1: one call each (two batteries)
        (NOW.isoformat(), "server"),
        (NOW.isoformat(), "server"),  # a's repeat in round 2: the same answer, no decision
        (later.isoformat(), "server"),  # a's next hour in round 3
    ]
    assert setpoints[0] == setpoints[2]
    assert fleet.decided == 3 and fleet.dropped == 1
    assert fleet.homes["a"].decisions == 2 and fleet.homes["b"].decisions == 1
    assert fleet.batch_sizes == {1: 3}
    assert fleet.homes["a"].controller is not fleet.homes["b"].controller


def test_a_failed_batch_falls_back_per_home_on_its_own_reading() -> None:
    """No server (a closed port): every home of the batch gets the fallback rule's action for
    its own observation and battery, not one answer for all."""
    import numpy as np

    from clients.home.features import build_observation
    from clients.sim.baselines import POLICIES, for_capacity

    stamps = {
        "idle": NOW.replace(hour=3),
        "charge": NOW.replace(hour=11),
        "big": NOW.replace(hour=11),
    }
    with ChorusClient("http://127.0.0.1:9") as client:
        fleet = Fleet(client, ControllerConfig(deadline_seconds=1.0))
        for home in stamps:
            fleet.add(home, REPLAY | ({"capacity_kwh": 13.5} if home == "big" else {}))
        messages = fleet.handle_batch([(h, _reading_at(s)) for h, s in stamps.items()])
    actions = {}
    for message in messages:
        body = json.loads(message.payload)
        if message.topic.endswith("/setpoint"):
            assert (body["source"], body["reason"]) == ("fallback", "connection")
            actions[message.topic.split("/")[1]] = body["action"]
    for home, stamp in stamps.items():
        observation = build_observation(json.loads(_reading_at(stamp)))[None].astype(np.float32)
        capacity = 13.5 if home == "big" else 6.4
        rule = for_capacity(POLICIES["rbc_tou"], capacity)(observation).reshape(-1)[0]
        assert actions[home] == pytest.approx(float(np.clip(rule, -1.0, 1.0)))
    assert len(set(actions.values())) > 1  # the homes' own answers, not one broadcast


@pytest.mark.parametrize(
    ("arguments", "names"),
    [
        (["--home", "h1", "--homes", "HOMES"], "--home serves one home; --homes and --share-group"),
        (["--homes", "HOMES", "--share-group", "g"], "--share-group needs --client-id"),
        (["--homes", "MISSING"], "cannot read --homes"),
        (["--homes", "BAD"], "--homes: home 'h1': unknown timezone"),
        (["--homes", "HOMES", "--readings-topic", "x/y"], "--readings-topic is for one --home"),
        (["--homes", "HOMES", "--state-db", "NOTADB"], "cannot open the state database"),
    ],
)
def test_bad_fleet_options_exit_2_with_one_line(
    tmp_path: Path, arguments: list[str], names: str
) -> None:
    (tmp_path / "homes.json").write_text(json.dumps([{"home": "h1"}]))
    (tmp_path / "bad.json").write_text(json.dumps([{"home": "h1", "timezone": "Mars/Base"}]))
    (tmp_path / "not.db").write_bytes(b"not SQLite at all" * 100)
    paths = {"HOMES": "homes.json", "MISSING": "missing.json", "BAD": "bad.json",
             "NOTADB": "not.db"}  # fmt: skip
    arguments = [str(tmp_path / paths[a]) if a in paths else a for a in arguments]
    run = subprocess.run(
        [sys.executable, "-m", "chorus.cli", "bridge", "mqtt", "--broker", "mqtt://127.0.0.1:1",
         *arguments],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 2, run.stderr
    assert run.stderr.startswith("chorus bridge mqtt: ") and run.stderr.count("\n") == 1
    assert names in run.stderr
