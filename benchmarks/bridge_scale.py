"""Fleet bridge at scale: N simulated homes, a real mosquitto, one `chorus serve`, one bridge.

What it measures (issue #31 item 2): homes publish their reading for hour h spread uniformly over
a window (compressed time: the top of each hour lasts `--window-s`); the bridge
(``python -m chorus bridge mqtt --homes FILE``, its own process) answers them in ``/act/batch``
calls to one ``python -m chorus serve`` worker. Per N it prints: setpoints received / expected,
p50 and p99 from publishing a reading to receiving its setpoint, the share inside the deadline,
setpoints of the server (not the fallback), the bridge's RSS (total and per home), its CPU
(share of one core over the run, and CPU milliseconds per reading: what bounds one bridge core at
about 1000 / that readings per second, whatever else shares the machine) and the batch sizes.
With ``--bridges 2`` two bridges share the homes through the MQTT 5 shared subscription
``$share/chorus/chorus/+/readings`` (``--share-group``), each with its own state database;
afterwards the two databases together must hold every (home, hour) exactly once, and every
(home, hour) must have received exactly one setpoint.

With ``--contract`` every home is a home-contract home (docs/design.md §5.8): its profile carries a
contract (a 10 kWh / 5 kW battery, SoC in percent, a time-of-use tariff with an export rate, all
homes alike), it sends only the required readings (timestamp, load, PV, SoC), and the bridges
serve the embedded ``home`` bundle (their default for a homes file with contracts), whose price
planner plans each home with the context the bridge builds (`clients.home.profile.home_context`:
the tariff's next 48 h and the battery). ``--contract day-ahead`` adds the hour's known day-ahead
prices to every reading (``price_ahead_per_kwh``, 12–36 h, the same for every home, as in one
bidding zone, and other each hour).

With ``--pin`` each bridge runs on a CPU of its own (CPU 1, 2, …; on 2 CPUs several bridges share
CPU 1) and everything else this run starts — the server, the broker, the simulated homes — on CPU
0: "one bridge core" as the issue means it, on a machine that has no other load (other processes
are not moved).

Homes are simulated by a few MQTT clients of this process (the broker's load per message is what
a home's own connection would cost; the bridge cannot tell the difference). Every reading is
building 6's first test-split reading with the hour's timestamp, replayed (no clock check).

The broker gets ``max_queued_messages 1000000`` and ``max_inflight_messages 0``: mosquitto's
defaults (1000 queued, 20 in flight per client) drop readings beyond 1000 waiting for one
subscriber, which a fleet at the top of the hour exceeds; a production broker for a fleet needs
the same. At 10 000 homes on two bridges of a share group, mosquitto 2.0.11 here once delivered
only part of the readings to the bridges (the bridges' logs count what reached them; the printed
``databases:`` line says how many rows are missing); since the fleet bridge's acknowledgements
were fixed (session 13) the two such runs of session 14 lost none (research/serving/README.md).

Run: ``python benchmarks/bridge_scale.py --homes 100 1000 10000`` (``--help`` for options).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import socket
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from clients.home.simulated import reading_from_observation  # noqa: E402
from clients.sim.vec_env import VecBatteryEnv  # noqa: E402

MOSQUITTO = shutil.which("mosquitto") or shutil.which("mosquitto", path="/usr/sbin")
START_TIMEOUT_S = 60.0
FIRST_HOUR = datetime(2023, 1, 2, 0, tzinfo=UTC)
PUBLISHERS = 4
"""MQTT clients that publish the homes' readings (homes are split among them)."""
CONTRACT = {
    "capacity_kwh": 10.0,
    "charge_power_kw": 5.0,
    "discharge_power_kw": 5.0,
    "soc_unit": "percent",
    "timezone": "America/Los_Angeles",
    "tariff": {
        "import_per_kwh": 0.30,
        "export_per_kwh": 0.08,
        "time_of_use": [{"hours": [16, 21], "import_per_kwh": 0.52}],
    },
}
"""The home-contract profile of every home with ``--contract``."""
_DECIDED = re.compile(r"answered (\d+) readings: (\d+) decided in (\d+) batch calls")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def wait_for_port(port: int, process: subprocess.Popen[bytes], what: str) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"{what} exited with {process.returncode}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"{what} did not listen on {port} within {START_TIMEOUT_S} s")


def stop(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=15)


@contextmanager
def started(
    command: list[str], log: Path, port: int | None, what: str, cpus: set[int] | None = None
) -> Iterator[Any]:
    """`command` running (its output in `log`; on `cpus` only when given), until the block ends."""
    env = os.environ | {"PYTHONPATH": str(REPO_ROOT), "OMP_NUM_THREADS": "1"}
    pin = None if cpus is None else (lambda: os.sched_setaffinity(0, cpus))
    with log.open("ab") as handle:
        process = subprocess.Popen(
            command, stdout=handle, stderr=subprocess.STDOUT, env=env, preexec_fn=pin
        )
    try:
        if port is not None:
            wait_for_port(port, process, what)
        yield process
    finally:
        stop(process)


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Collector:
    """Subscribes to every setpoint; records when each (home, timestamp) arrived."""

    def __init__(self, port: int) -> None:
        self.arrived: dict[tuple[str, str], float] = {}
        self.count: Counter[tuple[str, str]] = Counter()
        self.sources: Counter[str] = Counter()
        self._lock = threading.Lock()
        ready = threading.Event()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
        self.client.on_connect = lambda c, *_: c.subscribe("chorus/+/setpoint", qos=1)
        self.client.on_subscribe = lambda *_: ready.set()
        self.client.on_message = self._on_message
        self.client.connect("127.0.0.1", port)
        self.client.loop_start()
        if not ready.wait(30):
            raise RuntimeError("collector could not subscribe")

    def _on_message(self, client: mqtt.Client, userdata: Any, message: mqtt.MQTTMessage) -> None:
        now = time.monotonic()
        if not message.payload or message.retain:
            return
        body = json.loads(message.payload)
        key = (message.topic.split("/")[1], str(body["timestamp"]))
        with self._lock:
            self.count[key] += 1
            self.arrived.setdefault(key, now)
            self.sources[str(body["source"])] += 1

    def received(self, keys: Sequence[tuple[str, str]]) -> int:
        with self._lock:
            return sum(k in self.arrived for k in keys)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


class Homes:
    """`PUBLISHERS` MQTT clients publishing the readings of N homes."""

    def __init__(
        self, port: int, homes: list[str], reading: Callable[[datetime], dict[str, Any]]
    ) -> None:
        self.homes, self.reading = homes, reading
        self.clients = []
        for index in range(PUBLISHERS):
            client = mqtt.Client(
                mqtt.CallbackAPIVersion.VERSION2, client_id=f"homes-{index}", protocol=mqtt.MQTTv5
            )
            client.max_inflight_messages_set(0)
            client.max_queued_messages_set(0)
            client.connect("127.0.0.1", port)
            client.loop_start()
            self.clients.append(client)
        self.sent: dict[tuple[str, str], float] = {}

    def publish_hour(self, stamp: datetime, window_s: float) -> None:
        """Every home's reading for `stamp`, spread uniformly over `window_s` seconds."""
        payload = json.dumps(self.reading(stamp))
        start = time.monotonic()
        n = len(self.homes)
        for index, home in enumerate(self.homes):
            due = start + window_s * index / n
            if (early := due - time.monotonic()) > 0:
                time.sleep(early)
            self.sent[(home, stamp.isoformat())] = time.monotonic()
            self.clients[index % PUBLISHERS].publish(f"chorus/{home}/readings", payload, qos=1)

    def close(self) -> None:
        for client in self.clients:
            client.disconnect()
            client.loop_stop()


@dataclass
class Row:
    homes: int
    bridges: int
    expected: int
    received: int
    p50_s: float
    p99_s: float
    inside: float
    server_share: float
    rss_mib: float
    rss_per_home_kib: float
    cpu_share: float
    cpu_ms_per_reading: float
    batch_mean: float
    batch_max: int
    duplicates: int
    db_rows_ok: bool | None


def broker_config(workdir: Path, port: int, inflight: int | None) -> Path:
    lines = [
        f"listener {port} 127.0.0.1",
        "allow_anonymous true",
        "persistence false",
        "max_queued_messages 1000000",
    ]
    if inflight is not None:
        lines.append(f"max_inflight_messages {inflight}")
    if os.geteuid() == 0:
        lines.append("user root")
    path = workdir / "mosquitto.conf"
    path.write_text("\n".join(lines) + "\n")
    return path


def readings(full: dict[str, Any], contract: str | None) -> Callable[[datetime], dict[str, Any]]:
    """The reading every home sends for the hour ending at a timestamp: the 28-field `full`
    reading, or (`contract`) its required readings, SoC in percent, with ``day-ahead`` prices."""
    if contract is None:
        return lambda stamp: full | {"timestamp": stamp.isoformat()}
    required = {
        "load_kwh": full["load_kwh"],
        "pv_kwh": full["pv_kwh"],
        "soc": 100.0 * full["soc"],
    }

    def reading(stamp: datetime) -> dict[str, Any]:
        body: dict[str, Any] = {"timestamp": stamp.isoformat(), **required}
        if contract == "day-ahead":
            # Published at 13:00 for tomorrow: 12–36 h known; an evening peak, a midday dip.
            hour = stamp.hour
            known = 36 - (hour - 13) % 24
            body["price_ahead_per_kwh"] = [
                round(0.28 + 0.12 * math.sin((hour + k - 11) * math.pi / 12.0), 4)
                for k in range(known)
            ]
        return body

    return reading


def run_once(n: int, bridges: int, args: argparse.Namespace, chorus_url: str, work: Path) -> Row:
    assert MOSQUITTO is not None, "mosquitto is not installed"
    home_ids = [f"home{i:05d}" for i in range(n)]
    homes_file = work / f"homes-{n}.json"
    profile: dict[str, Any] = {"max_clock_skew_seconds": None}
    if args.contract is not None:
        profile["contract"] = CONTRACT
    homes_file.write_text(json.dumps([{"home": h, **profile} for h in home_ids]))
    env = VecBatteryEnv([6], "test")
    full = reading_from_observation(env.reset()[0], int(env.data_rows[0]))
    reading = readings(full, args.contract)
    port = free_port()
    broker_log = work / f"mosquitto-{n}-{bridges}.log"
    with started(
        [MOSQUITTO, "-c", str(broker_config(work, port, args.broker_inflight))],
        broker_log,
        port,
        "mosquitto",
    ):
        collector = Collector(port)
        logs = [work / f"bridge-{n}-{bridges}-{b}.log" for b in range(bridges)]
        dbs = [work / f"state-{n}-{bridges}-{b}.db" for b in range(bridges)]
        for path in logs + dbs:
            path.unlink(missing_ok=True)
        with _bridges(port, chorus_url, homes_file, logs, dbs, args) as processes:
            time.sleep(args.settle_s)  # connected and subscribed (the log says so; be generous)
            publisher = Homes(port, home_ids, reading)
            cpu_before = [cpu_seconds(p.pid) for p in processes]
            started_at = time.monotonic()
            keys: list[tuple[str, str]] = []
            for hour in range(args.hours):
                stamp = FIRST_HOUR + timedelta(hours=hour)
                hour_keys = [(h, stamp.isoformat()) for h in home_ids]
                keys += hour_keys
                publisher.publish_hour(stamp, args.window_s)
                deadline = time.monotonic() + args.hour_timeout_s
                while collector.received(hour_keys) < n and time.monotonic() < deadline:
                    time.sleep(0.05)
            wall_s = time.monotonic() - started_at
            time.sleep(0.5)  # late duplicates, if any, arrive
            cpu_s = sum(cpu_seconds(p.pid) - c for p, c in zip(processes, cpu_before, strict=True))
            rss = sum(rss_kib(p.pid) for p in processes)
            publisher.close()
        collector.close()
    latencies = sorted(
        collector.arrived[k] - publisher.sent[k] for k in keys if k in collector.arrived
    )
    # One battery for every home: one batch call per log line, of `decided` rows.
    batches = [int(m[2]) for log in logs for m in _DECIDED.finditer(log.read_text()) if m[2] != "0"]
    db_ok = None
    if bridges > 1:
        rows: Counter[tuple[str, int]] = Counter()
        for path in dbs:
            with sqlite3.connect(path) as db:
                rows.update(db.execute("SELECT home, hour_utc FROM hours").fetchall())
        db_ok = len(rows) == len(keys) and set(rows.values()) == {1}
        if not db_ok:
            twice = sum(c > 1 for c in rows.values())
            print(f"  databases: {len(rows)} of {len(keys)} (home, hour) rows, {twice} twice",
                  file=sys.stderr)  # fmt: skip
    total = sum(collector.sources.values())
    return Row(
        homes=n,
        bridges=bridges,
        expected=len(keys),
        received=len(latencies),
        p50_s=_quantile(latencies, 0.5),
        p99_s=_quantile(latencies, 0.99),
        inside=sum(x <= args.deadline_s for x in latencies) / len(keys),
        server_share=collector.sources["server"] / total if total else 0.0,
        rss_mib=rss / 1024,
        rss_per_home_kib=rss / n,
        cpu_share=cpu_s / wall_s,
        cpu_ms_per_reading=1000 * cpu_s / len(keys),
        batch_mean=statistics.fmean(batches) if batches else 0.0,
        batch_max=max(batches, default=0),
        duplicates=sum(c - 1 for c in collector.count.values() if c > 1),
        db_rows_ok=db_ok,
    )


def _quantile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    return values[min(len(values) - 1, int(q * len(values)))]


@contextmanager
def _bridges(
    port: int,
    chorus_url: str,
    homes_file: Path,
    logs: list[Path],
    dbs: list[Path],
    args: argparse.Namespace,
) -> Iterator[list[subprocess.Popen[bytes]]]:
    processes: list[subprocess.Popen[bytes]] = []
    contexts = []
    try:
        for index, (log, db) in enumerate(zip(logs, dbs, strict=True)):
            command = [
                sys.executable, "-m", "chorus", "bridge", "mqtt", "--homes", str(homes_file),
                "--broker", f"mqtt://127.0.0.1:{port}", "--url", chorus_url,
                "--state-db", str(db), "--no-clock-check", "--deadline", str(args.deadline_s),
                "--max-batch", str(args.max_batch), "--batch-wait-ms", str(args.batch_wait_ms),
                "--client-id", f"bench-bridge-{index}", "--no-discovery",
            ]  # fmt: skip
            if len(logs) > 1:
                command += ["--share-group", "chorus"]
            cpus = None if not args.pin else {1 + index % ((os.cpu_count() or 2) - 1)}
            context = started(command, log, None, "bridge", cpus)
            processes.append(context.__enter__())
            contexts.append(context)
        yield processes
    finally:
        for context in reversed(contexts):
            context.__exit__(None, None, None)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--homes", type=int, nargs="+", default=[100, 1000, 10000])
    parser.add_argument("--bridges", type=int, nargs="+", default=[1], help="1 and/or 2")
    parser.add_argument("--hours", type=int, default=3, help="hours published per run")
    parser.add_argument("--window-s", type=float, default=5.0, help="spread of an hour's readings")
    parser.add_argument("--deadline-s", type=float, default=2.0, help="the controller's deadline")
    parser.add_argument("--max-batch", type=int, default=256)
    parser.add_argument("--batch-wait-ms", type=float, default=50.0)
    parser.add_argument("--settle-s", type=float, default=3.0, help="wait after the bridges start")
    parser.add_argument("--hour-timeout-s", type=float, default=120.0)
    parser.add_argument(
        "--broker-inflight",
        type=int,
        default=0,
        help="mosquitto's max_inflight_messages (0: no maximum; -1: leave mosquitto's default)",
    )
    parser.add_argument(
        "--contract",
        choices=("tariff", "day-ahead"),
        help="home-contract homes served by the home bundle (module docstring)",
    )
    parser.add_argument(
        "--pin",
        action="store_true",
        help="each bridge on a CPU of its own (1, 2, ...), everything else of this run on CPU 0",
    )
    parser.add_argument("--keep", default=None, help="keep logs and databases in this folder")
    args = parser.parse_args(argv)
    if args.broker_inflight < 0:
        args.broker_inflight = None
    if args.pin:
        if (os.cpu_count() or 1) < 2:
            parser.error("--pin needs at least 2 CPUs")
        os.sched_setaffinity(0, {0})  # the server, broker and homes inherit it
    with tempfile.TemporaryDirectory(prefix="chorus-bridge-scale-") as tmp:
        work = Path(args.keep or tmp)
        work.mkdir(parents=True, exist_ok=True)
        port = free_port()
        serve = [sys.executable, "-m", "chorus", "serve", "--port", str(port), "--workers", "1",
                 "--log-level", "warning"]  # fmt: skip
        with started(serve, work / "serve.log", port, "chorus serve"):
            url = f"http://127.0.0.1:{port}"
            print(
                f"{'homes':>6} {'bridges':>7} {'answered':>13} {'p50 s':>7} {'p99 s':>7} "
                f"{'<=deadline':>10} {'server':>7} {'RSS MiB':>8} {'KiB/home':>9} "
                f"{'CPU':>5} {'CPU ms/rd':>9} {'batch mean/max':>15} {'dup':>4} {'db once':>7}",
                flush=True,
            )
            for bridges in args.bridges:
                for n in args.homes:
                    row = run_once(n, bridges, args, url, work)
                    print(
                        f"{row.homes:>6} {row.bridges:>7} {row.received:>6}/{row.expected:<6} "
                        f"{row.p50_s:>7.3f} {row.p99_s:>7.3f} {row.inside:>10.1%} "
                        f"{row.server_share:>7.1%} {row.rss_mib:>8.1f} "
                        f"{row.rss_per_home_kib:>9.1f} {row.cpu_share:>5.0%} "
                        f"{row.cpu_ms_per_reading:>9.2f} "
                        f"{row.batch_mean:>8.1f}/{row.batch_max:<6} {row.duplicates:>4} "
                        f"{'-' if row.db_rows_ok is None else row.db_rows_ok!s:>7}",
                        flush=True,
                    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
