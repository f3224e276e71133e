"""Regressions of issues #28 (items 3, 11, 12, 13) and #32 (items 6, 7) on the client side.

Hostile servers on real loopback sockets: an endless chunked body, endless `102 Processing`, an
answer for another model, an HTTP-date `Retry-After`; and non-finite settings refused up front.
Each server loop is bounded (a stop event and a byte or time budget), so a failing client fails
its test instead of hanging it.
"""

from __future__ import annotations

import asyncio
import math
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from email.utils import formatdate
from pathlib import Path

import numpy as np
import pytest

import clients
from clients.client import AsyncChorusClient, ChorusClient
from clients.controller import BatteryController, ControllerConfig, Source
from clients.errors import (
    ChorusTimeoutError,
    InvalidResponseError,
    ResponseTooLargeError,
    UnavailableError,
)
from clients.retry import NO_RETRY, RetryPolicy
from clients.wire import retry_after_seconds

pytest.register_assert_rewrite("tests.client_fixtures")
from tests.client_fixtures import Reply, ScriptedServer, act_body, raised_within  # noqa: E402

OBSERVATION = np.full(28, 0.5)
LIMIT_BYTES = 1024 * 1024
# What a hostile server sends at most before it stops by itself: far past every limit, so a
# client without one reads it all (and fails the test) rather than hanging it.
HOSTILE_BUDGET_BYTES = 256 * 1024 * 1024
SLACK_SECONDS = 0.5  # scheduling slack on a loaded 2-core machine


class HostileServer:
    """A raw-socket HTTP/1.1 server on 127.0.0.1: reads a request head, then runs `behaviour`
    on the connection until it stops or the client closes; counts the open connections."""

    def __init__(self, behaviour: str) -> None:
        self.behaviour = behaviour
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(0.05)
        self.url = f"http://127.0.0.1:{self.listener.getsockname()[1]}"
        self.stop = threading.Event()
        self._lock = threading.Lock()
        self.open_connections = 0
        self.accepted = 0
        self._threads: list[threading.Thread] = []
        self._acceptor = threading.Thread(target=self._accept, daemon=True)
        self._acceptor.start()

    def _accept(self) -> None:
        while not self.stop.is_set():
            try:
                connection, _ = self.listener.accept()
            except TimeoutError:
                continue
            with self._lock:
                self.open_connections += 1
                self.accepted += 1
            thread = threading.Thread(target=self._serve, args=(connection,), daemon=True)
            self._threads.append(thread)
            thread.start()

    def _serve(self, connection: socket.socket) -> None:
        try:
            with connection:
                connection.settimeout(5.0)
                head = b""
                while b"\r\n\r\n" not in head:
                    data = connection.recv(65536)
                    if not data:
                        return
                    head += data
                if self.behaviour == "endless_chunked":
                    self._endless_chunked(connection)
                else:
                    self._endless_processing(connection)
        except OSError:  # the client closed its end: what a bounded client does
            pass
        finally:
            with self._lock:
                self.open_connections -= 1

    def _endless_chunked(self, connection: socket.socket) -> None:
        connection.sendall(
            b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\n"
            b"transfer-encoding: chunked\r\n\r\n"
        )
        chunk = b"[" * 65536
        frame = f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n"
        sent = 0
        while sent < HOSTILE_BUDGET_BYTES and not self.stop.is_set():
            connection.sendall(frame)
            sent += len(chunk)
        connection.sendall(b"0\r\n\r\n")

    def _endless_processing(self, connection: socket.socket) -> None:
        # 102 every 10 ms resets any per-read timeout; 60 s is far past every deadline here.
        stop_at = time.monotonic() + 60.0
        while time.monotonic() < stop_at and not self.stop.is_set():
            connection.sendall(b"HTTP/1.1 102 Processing\r\n\r\n")
            time.sleep(0.01)

    def close(self) -> None:
        self.stop.set()
        self._acceptor.join(timeout=5.0)
        for thread in self._threads:
            thread.join(timeout=5.0)
        self.listener.close()


@pytest.fixture
def endless_body() -> Iterator[HostileServer]:
    server = HostileServer("endless_chunked")
    yield server
    server.close()


@pytest.fixture
def endless_processing() -> Iterator[HostileServer]:
    server = HostileServer("endless_processing")
    yield server
    server.close()


# --- #28.3: an endless body is cut off at max_response_bytes ------------------------------------


def test_the_sync_client_cuts_an_endless_body_off(endless_body: HostileServer) -> None:
    with ChorusClient(endless_body.url, retry=NO_RETRY, max_response_bytes=LIMIT_BYTES) as client:
        started = time.monotonic()
        with pytest.raises(ResponseTooLargeError) as caught:
            client.act("default", OBSERVATION)  # no deadline: the cap alone must end it
    assert caught.value.code == "response_too_large"
    assert time.monotonic() - started < 5.0


def test_the_async_client_cuts_an_endless_body_off(endless_body: HostileServer) -> None:
    async def ask() -> None:
        async with AsyncChorusClient(
            endless_body.url, retry=NO_RETRY, max_response_bytes=LIMIT_BYTES
        ) as client:
            await client.act("default", OBSERVATION)

    with pytest.raises(ResponseTooLargeError):
        asyncio.run(ask())


def test_a_too_large_answer_is_not_retried(endless_body: HostileServer) -> None:
    retry = RetryPolicy(max_attempts=3, backoff_initial_seconds=0.0, backoff_max_seconds=0.0)
    with (
        ChorusClient(endless_body.url, retry=retry, max_response_bytes=LIMIT_BYTES) as client,
        pytest.raises(ResponseTooLargeError),
    ):
        client.act("default", OBSERVATION)
    assert endless_body.accepted == 1


def test_the_controller_falls_back_within_its_deadline_on_an_endless_body(
    endless_body: HostileServer,
) -> None:
    deadline_seconds = 1.0
    with ChorusClient(endless_body.url, retry=NO_RETRY) as client:  # the default cap
        controller = BatteryController(client, ControllerConfig(deadline_seconds=deadline_seconds))
        started = time.monotonic()
        decision = controller.decide(OBSERVATION)
        elapsed = time.monotonic() - started
    assert (decision.source, decision.reason) == (Source.FALLBACK, "invalid_response")
    assert "max_response_bytes" in decision.detail
    assert np.all(np.isfinite(decision.action)) and -1.0 <= decision.action[0] <= 1.0
    assert elapsed < deadline_seconds + SLACK_SECONDS


def test_the_response_cap_is_checked() -> None:
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match="max_response_bytes"):
            ChorusClient("http://127.0.0.1:9", max_response_bytes=bad)  # type: ignore[arg-type]


# --- #28.13: abandoned calls end with their threads and sockets ----------------------------------


def _decision_threads() -> int:
    return sum(t.name == "chorus-decision" and t.is_alive() for t in threading.enumerate())


def test_the_sync_client_ends_endless_processing_at_the_deadline(
    endless_processing: HostileServer,
) -> None:
    def ask() -> None:
        with ChorusClient(endless_processing.url, retry=NO_RETRY) as client:
            client.act("default", OBSERVATION, deadline_seconds=0.3)

    error, seconds = raised_within(ask, join_seconds=10.0)
    assert seconds < 0.3 + SLACK_SECONDS and isinstance(error, ChorusTimeoutError)


def test_abandoned_decisions_leave_no_threads_or_sockets(endless_processing: HostileServer) -> None:
    config = ControllerConfig(
        deadline_seconds=0.2, reprobe_initial_seconds=0.05, reprobe_max_seconds=0.05
    )
    threads_before = _decision_threads()
    with ChorusClient(endless_processing.url, retry=NO_RETRY) as client:
        controller = BatteryController(client, config)
        stop_at = time.monotonic() + 3.0
        decisions = 0
        while time.monotonic() < stop_at:
            decision = controller.decide(OBSERVATION)
            assert np.all(np.isfinite(decision.action)) and decision.source is Source.FALLBACK
            decisions += 1
            time.sleep(0.05)
        time.sleep(0.5)  # longer than any deadline: every call has ended or never will
        asked = endless_processing.accepted
        left_threads = _decision_threads() - threads_before
        left_sockets = endless_processing.open_connections
    assert asked >= 5, f"only {asked} of {decisions} decisions reached the server"
    assert left_threads == 0, f"{left_threads} decision threads alive after {asked} calls"
    assert left_sockets == 0, f"{left_sockets} sockets open after {asked} calls"


def test_the_async_client_closes_its_sockets_on_endless_processing(
    endless_processing: HostileServer,
) -> None:
    async def ask_five_times() -> int:
        timeouts = 0
        async with AsyncChorusClient(endless_processing.url, retry=NO_RETRY) as client:
            for _ in range(5):
                try:
                    await client.act("default", OBSERVATION, deadline_seconds=0.2)
                except ChorusTimeoutError:
                    timeouts += 1
        return timeouts

    assert asyncio.run(ask_five_times()) == 5
    time.sleep(0.3)  # the server thread notices the closed socket at its next 102
    assert endless_processing.accepted == 5 and endless_processing.open_connections == 0


# --- #28.11: non-finite settings are refused ------------------------------------------------------


@pytest.mark.parametrize("value", [math.inf, math.nan, -1.0, 0.0])
@pytest.mark.parametrize(
    "setting", ["deadline_seconds", "reprobe_initial_seconds", "reprobe_max_seconds"]
)
def test_the_controller_refuses_a_non_finite_or_non_positive_time(
    setting: str, value: float
) -> None:
    with pytest.raises(ValueError, match=setting):
        ControllerConfig(**{setting: value})  # type: ignore[arg-type]


@pytest.mark.parametrize("value", [math.inf, math.nan, -0.1])
@pytest.mark.parametrize(
    "setting", ["max_action_std", "max_sigma_cv", "battery_capacity_kwh", "battery_power_kw"]
)
def test_the_controller_refuses_a_non_finite_threshold_or_battery(
    setting: str, value: float
) -> None:
    with pytest.raises(ValueError, match=setting):
        ControllerConfig(**{setting: value})  # type: ignore[arg-type]


@pytest.mark.parametrize("value", [math.inf, math.nan, 0.0])
@pytest.mark.parametrize("setting", ["connect_timeout_seconds", "read_timeout_seconds"])
def test_the_client_refuses_a_non_finite_timeout(setting: str, value: float) -> None:
    with pytest.raises(ValueError, match=setting):
        ChorusClient("http://127.0.0.1:9", **{setting: value})  # type: ignore[arg-type]


def test_the_retry_policy_refuses_non_finite_waits() -> None:
    with pytest.raises(ValueError, match="max_retry_after_seconds"):
        RetryPolicy(max_retry_after_seconds=math.nan)
    with pytest.raises(ValueError, match="backoff"):
        RetryPolicy(backoff_max_seconds=math.inf)


# --- #28.12: an answer for another model is not used ---------------------------------------------


def _for_model(name: str, version: str) -> dict[str, object]:
    body = act_body([0.25])
    body["model"] = {"name": name, "version": version}
    return body


def test_the_client_refuses_an_answer_for_another_model(scripted_server: ScriptedServer) -> None:
    scripted_server.script(Reply(200, _for_model("other", "666")))
    with (
        ChorusClient(scripted_server.url, retry=NO_RETRY) as client,
        pytest.raises(InvalidResponseError) as caught,
    ):
        client.act("default", OBSERVATION)
    assert caught.value.code == "wrong_model" and "'other'" in caught.value.message


def test_the_controller_falls_back_on_an_answer_for_another_model(
    scripted_server: ScriptedServer,
) -> None:
    scripted_server.script(
        Reply(200, _for_model("other", "666")),
        Reply(200, _for_model("default", "v1")),
        Reply(200, _for_model("default", "v1")),
    )
    with ChorusClient(scripted_server.url, retry=NO_RETRY) as client:
        wrong = BatteryController(client).decide(OBSERVATION)
        pinned = BatteryController(client, ControllerConfig(model_version="v2"))
        other_version = pinned.decide(OBSERVATION)
        right = BatteryController(client, ControllerConfig(model_version="v1")).decide(OBSERVATION)
    assert (wrong.source, wrong.reason) == (Source.FALLBACK, "invalid_response")
    assert "'other'" in wrong.detail
    assert (other_version.source, other_version.reason) == (Source.FALLBACK, "invalid_response")
    assert "'v1'" in other_version.detail and "'v2'" in other_version.detail
    assert right.source is Source.SERVER and right.action.tolist() == [0.25]


def test_batch_and_v2_answers_for_another_model_are_refused(
    scripted_server: ScriptedServer,
) -> None:
    batch = {
        "actions": [[0.1]],
        "strategy": "mean",
        "model": {"name": "other", "version": "666"},
        "diversity": {"action_std": [[0.0]], "sigma_cv": None},
    }
    infer = {
        "model_name": "other",
        "outputs": [{"name": "action", "shape": [1, 1], "datatype": "FP64", "data": [0.1]}],
    }
    scripted_server.script(Reply(200, batch), Reply(200, infer))
    with ChorusClient(scripted_server.url, retry=NO_RETRY) as client:
        for call in (
            lambda: client.act_batch("default", OBSERVATION[None, :]),
            lambda: client.infer("default", OBSERVATION[None, :], binary=False),
        ):
            with pytest.raises(InvalidResponseError) as caught:
                call()
            assert caught.value.code == "wrong_model"


# --- #32.6: Retry-After as an HTTP-date ----------------------------------------------------------


def test_retry_after_reads_both_forms_of_rfc_9110() -> None:
    now = 784111777.0  # Sun, 06 Nov 1994 08:49:37 GMT, RFC 9110's example date
    for date in (
        "Sun, 06 Nov 1994 08:49:47 GMT",  # IMF-fixdate
        "Sunday, 06-Nov-94 08:49:47 GMT",  # obsolete RFC 850 form
        "Sun Nov  6 08:49:47 1994",  # obsolete asctime form
    ):
        assert retry_after_seconds({"retry-after": date}, now) == 10.0, date
    assert retry_after_seconds({"retry-after": "Sun, 06 Nov 1994 08:49:27 GMT"}, now) == 0.0
    assert retry_after_seconds({"retry-after": "120"}, now) == 120.0
    for junk in ("soon", "-5", "nan", "inf", "Sun, 99 Nov 1994 08:49:47 GMT", ""):
        assert retry_after_seconds({"retry-after": junk}, now) is None, junk
    assert retry_after_seconds({}, now) is None


def test_a_far_http_date_retry_after_ends_the_call_at_once(
    scripted_server: ScriptedServer,
) -> None:
    later = formatdate(time.time() + 60, usegmt=True)
    overloaded = Reply(429, {"error": {"code": "overloaded"}}, headers={"Retry-After": later})
    scripted_server.script(overloaded, default=Reply(200, act_body([0.25])))
    retry = RetryPolicy(max_attempts=3, backoff_initial_seconds=0.01, max_retry_after_seconds=10)
    with (
        ChorusClient(scripted_server.url, retry=retry) as client,
        pytest.raises(UnavailableError) as caught,
    ):
        client.act("default", OBSERVATION)
    assert len(scripted_server.received) == 1
    assert caught.value.retry_after_seconds is not None
    assert 55.0 < caught.value.retry_after_seconds <= 60.0


def test_a_near_http_date_retry_after_is_waited_for(scripted_server: ScriptedServer) -> None:
    # An HTTP-date has whole seconds: "now + 2 s" written down is 1 to 2 s away.
    soon = formatdate(time.time() + 2, usegmt=True)
    overloaded = Reply(429, {"error": {"code": "overloaded"}}, headers={"Retry-After": soon})
    scripted_server.script(overloaded, default=Reply(200, act_body([0.25])))
    retry = RetryPolicy(max_attempts=2, backoff_initial_seconds=0.01, max_retry_after_seconds=10)
    with ChorusClient(scripted_server.url, retry=retry) as client:
        started = time.monotonic()
        result = client.act("default", OBSERVATION)
        waited = time.monotonic() - started
    assert result.action.tolist() == [0.25] and len(scripted_server.received) == 2
    assert waited >= 0.9


# --- #32.7: the planner's output and the package version ---------------------------------------


def test_act_results_carry_the_planner(scripted_server: ScriptedServer) -> None:
    single = act_body([0.25])
    single["planner"] = {"action": [0.75], "blend": 0.9}
    batch = {
        "actions": [[0.1], [0.2]],
        "strategy": "mean",
        "model": {"name": "default", "version": "v1"},
        "diversity": {"action_std": [[0.0], [0.0]], "sigma_cv": None},
        "planner": [{"action": [0.5], "blend": 0.9}, {"action": [-0.5], "blend": 0.9}],
    }
    bad = act_body([0.25])
    bad["planner"] = {"action": [0.75], "blend": 1.5}
    scripted_server.script(Reply(200, single), Reply(200, batch), Reply(200, bad))
    with ChorusClient(scripted_server.url, retry=NO_RETRY) as client:
        one = client.act("default", OBSERVATION, members=True)
        many = client.act_batch("default", np.stack([OBSERVATION, OBSERVATION]), members=True)
        with pytest.raises(InvalidResponseError, match="blend"):
            client.act("default", OBSERVATION, members=True)
    assert one.planner is not None
    assert (one.planner.action.tolist(), one.planner.blend) == ([0.75], 0.9)
    assert many.planner is not None and [p.action.tolist() for p in many.planner] == [[0.5], [-0.5]]
    row = many.row(1).planner
    assert row is not None and row.action.tolist() == [-0.5]


def test_the_embedded_default_bundle_answers_with_its_planner(tmp_path: Path) -> None:
    from service.settings import Settings
    from tests.service_fixtures import running_server

    shutil.copytree(Path("service/models/default"), tmp_path / "default")
    with (
        running_server(Settings(model_dir=tmp_path)) as url,
        ChorusClient(url, retry=NO_RETRY) as client,
    ):
        with_members = client.act("default", np.zeros(28), members=True)
        without = client.act("default", np.zeros(28))
    assert with_members.planner is not None and 0.0 <= with_members.planner.blend <= 1.0
    assert np.all(np.abs(with_members.planner.action) <= 1.0)
    assert without.planner is None


def test_the_clients_package_has_a_version() -> None:
    from importlib import metadata

    assert clients.__version__ == metadata.version("chorus-ensembles")
