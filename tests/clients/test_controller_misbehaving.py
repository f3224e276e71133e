"""Regressions of issue #17 (items 2, 6, 8, 9): servers on real sockets that answer badly.

The controller promises a finite, in-bounds action every hour, within its deadline, whatever the
server does; a malformed, nonsensical or late answer is a fallback, never a crash or a "server"
decision. And the client's counters never show on the server's `/metrics`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

from clients import drive_cli
from clients.client import AsyncChorusClient, ChorusClient
from clients.controller import BatteryController, ControllerConfig, Source
from clients.errors import ChorusTimeoutError
from clients.retry import NO_RETRY

pytest.register_assert_rewrite("tests.client_fixtures")
from tests.client_fixtures import Reply, ScriptedServer, act_body  # noqa: E402

OBSERVATION = np.full(28, 0.5)
TRICKLE_SECONDS_PER_BYTE = 0.05
DEADLINE_SECONDS = 1.0
# The deadline plus one trickled byte and scheduling slack on a loaded 2-core machine.
DEADLINE_SLACK_SECONDS = 0.5


@pytest.fixture
def controller(scripted_server: ScriptedServer) -> Iterator[BatteryController]:
    with ChorusClient(scripted_server.url, retry=NO_RETRY) as client:
        yield BatteryController(client, ControllerConfig(deadline_seconds=DEADLINE_SECONDS))


def _with(**changes: Any) -> dict[str, Any]:
    body = act_body([0.25])
    for key, value in changes.items():
        if key in ("action_std", "sigma_cv"):
            body["diversity"][key] = value
        else:
            body[key] = value
    return body


MALFORMED = {
    # item 2: shapes that used to crash the controller
    "weights_scalar": Reply(200, _with(weights=5)),
    "action_scalar": Reply(200, _with(action=0.25)),
    "action_nested": Reply(200, _with(action=[[0.25]])),
    "action_std_wrong_length": Reply(200, _with(action_std=[0.1, 0.2])),
    "members_not_a_list": Reply(200, _with(members=7)),
    "body_a_list": Reply(200, []),
    "body_not_json": Reply(200, raw=b"<html>hello</html>"),
    "diversity_missing": Reply(200, {k: v for k, v in act_body([0.2]).items() if k != "diversity"}),
    # item 8: nonsense that used to be accepted as the server's decision
    "action_1e9": Reply(200, _with(action=[1e9])),
    "action_string": Reply(200, _with(action=["0.5"])),
    "action_true": Reply(200, _with(action=[True])),
    "action_nan": Reply(200, raw=json.dumps(_with(action=[math.nan])).encode()),
    "action_std_nan": Reply(200, raw=json.dumps(_with(action_std=[math.nan])).encode()),
    "action_std_negative": Reply(200, _with(action_std=[-0.1])),
    "sigma_cv_infinite": Reply(200, raw=json.dumps(_with(sigma_cv=[math.inf])).encode()),
}


@pytest.mark.parametrize("reply", MALFORMED.values(), ids=MALFORMED.keys())
def test_a_malformed_answer_is_an_invalid_response_fallback(
    scripted_server: ScriptedServer, controller: BatteryController, reply: Reply
) -> None:
    scripted_server.script(reply)
    decision = controller.decide(OBSERVATION)
    assert (decision.source, decision.reason) == (Source.FALLBACK, "invalid_response")
    assert np.all(np.isfinite(decision.action)) and -1.0 <= decision.action[0] <= 1.0


def test_a_malformed_batch_answer_falls_back_on_every_row(
    scripted_server: ScriptedServer, controller: BatteryController
) -> None:
    body = {
        "actions": [[0.1], [0.2]],
        "strategy": "mean",
        "model": {"name": "default", "version": "v1"},
        "diversity": {"action_std": [[0.0], [0.0]], "sigma_cv": None},
        "weights": 5,
    }
    scripted_server.script(Reply(200, body))
    decisions = controller.decide_batch(np.stack([OBSERVATION, OBSERVATION]))
    assert [d.reason for d in decisions] == ["invalid_response", "invalid_response"]


def test_a_trickled_answer_is_cut_off_at_the_deadline(
    scripted_server: ScriptedServer, controller: BatteryController
) -> None:
    trickle = Reply(200, act_body([0.25]), seconds_per_byte=TRICKLE_SECONDS_PER_BYTE)
    assert len(json.dumps(trickle.body)) * TRICKLE_SECONDS_PER_BYTE > 5 * DEADLINE_SECONDS
    scripted_server.script(trickle)
    started = time.monotonic()
    decision = controller.decide(OBSERVATION)
    elapsed = time.monotonic() - started
    assert (decision.source, decision.reason) == (Source.FALLBACK, "timeout")
    assert elapsed < DEADLINE_SECONDS + DEADLINE_SLACK_SECONDS


def test_the_async_client_cuts_a_trickled_answer_off_too(scripted_server: ScriptedServer) -> None:
    scripted_server.script(Reply(200, act_body([0.25]), seconds_per_byte=TRICKLE_SECONDS_PER_BYTE))

    async def ask() -> None:
        async with AsyncChorusClient(scripted_server.url, retry=NO_RETRY) as client:
            await client.act("default", OBSERVATION, deadline_seconds=DEADLINE_SECONDS)

    started = time.monotonic()
    with pytest.raises(ChorusTimeoutError):
        asyncio.run(ask())
    assert time.monotonic() - started < DEADLINE_SECONDS + DEADLINE_SLACK_SECONDS


def _drive_args(url: str, *extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="chorus")
    drive_cli.register(parser.add_subparsers(dest="command", required=True))
    argv = ["drive", "--url", url, "--buildings", "6", "--hours", "3", "--no-progress", *extra]
    return parser.parse_args(argv)


def test_drive_precheck_survives_a_model_answer_that_is_a_list(
    scripted_server: ScriptedServer, capsys: pytest.CaptureFixture[str]
) -> None:
    scripted_server.script(default=Reply(200, []))
    assert drive_cli.run(_drive_args(scripted_server.url)) == 0
    captured = capsys.readouterr()
    assert "warning: cannot check the model" in captured.err and "invalid_response" in captured.err
    assert scripted_server.received[0].path == "/v1/models/default"
    assert len(scripted_server.received) >= 3  # the drive went on and asked every hour


def test_fail_on_fallback_makes_a_dead_server_exit_non_zero(
    refused_url: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert drive_cli.run(_drive_args(refused_url, "--deadline", "0.2")) == 0
    assert drive_cli.run(_drive_args(refused_url, "--deadline", "0.2", "--fail-on-fallback")) == 1
    assert "3 building-hours fell back" in capsys.readouterr().err


def test_controller_counters_never_reach_the_server_metrics(server_url: str) -> None:
    # This process has imported the controller (and so declared its counters) and the service.
    with ChorusClient(server_url) as client:
        decision = BatteryController(client).decide(np.zeros(28))
    assert decision.source is Source.SERVER
    exported = httpx.get(f"{server_url}/metrics", timeout=10).text
    assert "chorus_requests_total" in exported
    assert "chorus_controller" not in exported


def test_a_trickled_status_line_and_headers_are_cut_off_at_the_deadline() -> None:
    # httpx only has per-read timeouts, and a byte every 50 ms never trips them: the client's own
    # deadline check covers the body, so the controller must bound the whole call itself.
    answer = json.dumps(act_body([0.25])).encode()
    response = (
        b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\n"
        + f"content-length: {len(answer)}\r\n\r\n".encode()
        + answer
    )
    assert len(response) * TRICKLE_SECONDS_PER_BYTE > 5 * DEADLINE_SECONDS
    stop = threading.Event()
    listener = socket.create_server(("127.0.0.1", 0))
    listener.settimeout(5.0)

    def trickle_everything() -> None:
        connection, _ = listener.accept()
        with connection:
            connection.recv(65536)
            for byte in response:
                if stop.is_set():
                    return
                connection.sendall(bytes([byte]))
                time.sleep(TRICKLE_SECONDS_PER_BYTE)

    server = threading.Thread(target=trickle_everything, daemon=True)
    server.start()
    url = f"http://127.0.0.1:{listener.getsockname()[1]}"
    try:
        with ChorusClient(url, retry=NO_RETRY) as client:
            controller = BatteryController(
                client, ControllerConfig(deadline_seconds=DEADLINE_SECONDS)
            )
            started = time.monotonic()
            decision = controller.decide(OBSERVATION)
            elapsed = time.monotonic() - started
    finally:
        stop.set()
        server.join(timeout=5.0)
        listener.close()
    assert (decision.source, decision.reason) == (Source.FALLBACK, "timeout")
    assert elapsed < DEADLINE_SECONDS + DEADLINE_SLACK_SECONDS
