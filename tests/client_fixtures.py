"""Pytest plugin: a real HTTP server on 127.0.0.1 that misbehaves on purpose, for client tests.

It is not a model of Chorus: it answers each request with the next step of a script (a JSON
answer, a delay, an answer trickled byte by byte, or a dropped connection), records what it
received, and lets the client and controller tests exercise timeouts, 5xx, retries, malformed
answers and dropped connections over real sockets. The end-to-end tests use the real Chorus server
instead.

Use it with `pytest_plugins = ["tests.client_fixtures"]`.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import pytest


@dataclass(frozen=True)
class Reply:
    """Answer with `status` and JSON `body` after `delay_seconds`."""

    status: int = 200
    body: Any = None
    delay_seconds: float = 0.0
    raw: bytes | None = None  # sent instead of `body` (for malformed answers)
    headers: dict[str, str] = field(default_factory=dict)
    seconds_per_byte: float = 0.0  # > 0: the body is trickled, one byte at a time


@dataclass(frozen=True)
class Drop:
    """Read the request, then close the connection without answering."""


Step = Reply | Drop


@dataclass
class Received:
    """One request as the server saw it."""

    method: str
    path: str
    headers: dict[str, str]
    body: Any
    """The body parsed as JSON; None when empty or not JSON (see `raw`)."""
    raw: bytes = b""


@dataclass
class ScriptedServer:
    """Handle to a running scripted server: queue steps, read what arrived."""

    url: str
    default: Step = field(default_factory=lambda: Reply(404, {"error": {"code": "no_script"}}))
    steps: list[Step] = field(default_factory=list)
    received: list[Received] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def script(self, *steps: Step, default: Step | None = None) -> None:
        """Answer the next requests with `steps` in order, then with `default`."""
        with self.lock:
            self.steps = list(steps)
            self.received.clear()
            if default is not None:
                self.default = default

    def next_step(self, received: Received) -> Step:
        with self.lock:
            self.received.append(received)
            return self.steps.pop(0) if self.steps else self.default


def _handler(server_state: ScriptedServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"  # keep-alive, as a real server does
        # Headers and body go out in two writes; with Nagle on, the body would wait for the
        # client's delayed ACK (~40 ms per request).
        disable_nagle_algorithm = True

        def log_message(self, format: str, *args: Any) -> None:  # quiet test output
            return

        def _serve(self) -> None:
            length = int(self.headers.get("Content-Length") or 0)
            raw = self.rfile.read(length) if length else b""
            try:
                body = json.loads(raw) if raw else None
            except ValueError:  # e.g. the binary tensor extension: JSON header + raw bytes
                body = None
            step = server_state.next_step(
                Received(self.command, self.path, dict(self.headers.items()), body, raw)
            )
            if isinstance(step, Drop):
                self.close_connection = True
                self.connection.shutdown(socket.SHUT_RDWR)
                return
            time.sleep(step.delay_seconds)
            payload = step.raw if step.raw is not None else json.dumps(step.body).encode()
            try:
                self.send_response(step.status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                for name, value in step.headers.items():
                    self.send_header(name, value)
                self.end_headers()
                if step.seconds_per_byte > 0:
                    for i in range(len(payload)):
                        self.wfile.write(payload[i : i + 1])
                        time.sleep(step.seconds_per_byte)
                else:
                    self.wfile.write(payload)
            except (BrokenPipeError, ConnectionResetError):  # the client gave up waiting
                self.close_connection = True

        do_GET = _serve
        do_POST = _serve

    return Handler


@pytest.fixture
def scripted_server() -> Iterator[ScriptedServer]:
    """A scripted HTTP server on a free 127.0.0.1 port, shut down after the test."""
    state = ScriptedServer(url="")
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _handler(state))
    httpd.daemon_threads = True
    state.url = f"http://127.0.0.1:{httpd.server_address[1]}"
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05})
    thread.start()
    try:
        yield state
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=5)


@pytest.fixture
def refused_url() -> str:
    """A 127.0.0.1 URL where nothing listens (connection refused)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    return f"http://127.0.0.1:{port}"


def act_body(action: list[float], *, action_std: float = 0.1, sigma_cv: float = 0.2) -> Any:
    """A §3 `act` answer for a one-dimensional action."""
    return {
        "action": action,
        "strategy": "sigma_weighted",
        "model": {"name": "default", "version": "v1"},
        "diversity": {"action_std": [action_std], "sigma_cv": [sigma_cv]},
        "weights": [0.5, 0.5],
        "members": None,
    }


def raised_within(call: Callable[[], object], join_seconds: float) -> tuple[BaseException, float]:
    """Run ``call`` in a daemon thread: what it raised and the seconds it took. Fails the test if
    it is still running after ``join_seconds`` (a deadline that did not hold) or returned."""
    outcome: list[BaseException] = []

    def run() -> None:
        try:
            call()
        except BaseException as exc:
            outcome.append(exc)

    started = time.monotonic()
    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(timeout=join_seconds)
    assert not worker.is_alive(), f"the call was still running after {join_seconds} s"
    assert len(outcome) == 1, "the call returned instead of raising"
    return outcome[0], time.monotonic() - started
