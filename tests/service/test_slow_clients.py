"""Bounded request heads and request deadlines, through a real `chorus serve` process.

`service.http_limits` is what makes these hold: uvicorn's httptools protocol alone buffers a head
of any size and never times out a connection that has not yet been answered.
"""

from __future__ import annotations

import json
import resource
import socket
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import ExitStack, contextmanager
from pathlib import Path

import httpx
import pytest

from tests.server_process import SERVE, serve_process
from tests.service_fixtures import build_test_bundle

REQUEST_TIMEOUT_S = 1.0
"""CHORUS_REQUEST_TIMEOUT_S of the servers here: short, so the tests wait little."""
MAX_HEADER_BYTES = 8192
MAX_HEADERS = 20
OBSERVATION = {"observation": [0.0] * 28}


@contextmanager
def chorus_serve(
    *args: str,
    env: Mapping[str, str] = {},
    preexec_fn: Callable[[], None] | None = None,
    entry: tuple[str, ...] = ("-c", SERVE),
) -> Iterator[str]:
    """A real ``chorus serve --port P *args`` on 127.0.0.1; yields its URL once /readyz answers
    (`tests.server_process.serve_process`, its log in a temporary file)."""
    with (
        tempfile.TemporaryDirectory() as scratch,
        serve_process(
            Path(scratch) / "serve.log",
            {"CHORUS_ACCESS_LOG": "false", **env},
            *args,
            entry=entry,
            preexec_fn=preexec_fn,
            ready_path="/readyz",
        ) as server,
    ):
        yield server.url


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    repo = tmp_path_factory.mktemp("slow_client_models")
    build_test_bundle(repo, "default", members=2)
    return repo


LIMITS = {
    "CHORUS_REQUEST_TIMEOUT_S": str(REQUEST_TIMEOUT_S),
    "CHORUS_MAX_HEADER_BYTES": str(MAX_HEADER_BYTES),
    "CHORUS_MAX_HEADERS": str(MAX_HEADERS),
}


@pytest.fixture(scope="module")
def url(repo: Path) -> Iterator[str]:
    with chorus_serve("--model-dir", str(repo), env=LIMITS) as url:
        yield url


def _address(url: str) -> tuple[str, int]:
    host, port = url.removeprefix("http://").split(":")
    return host, int(port)


def _exchange(url: str, raw: bytes, read_timeout_s: float = 10.0) -> tuple[bytes, float]:
    """Send ``raw``, read until the server closes; (everything it sent, seconds until closed)."""
    with socket.create_connection(_address(url), timeout=read_timeout_s) as sock:
        start = time.monotonic()
        sock.sendall(raw)
        received = b""
        while chunk := sock.recv(65536):
            received += chunk
        return received, time.monotonic() - start


def _read_response(sock: socket.socket) -> bytes:
    """One whole response (head and Content-Length body) from a kept-alive connection."""
    received = b""
    while b"\r\n\r\n" not in received:
        received += sock.recv(65536)
    head, _, body = received.partition(b"\r\n\r\n")
    length = int(
        next(
            v
            for k, v in (h.split(b": ", 1) for h in head.split(b"\r\n")[1:])
            if k.lower() == b"content-length"
        )
    )
    while len(body) < length:
        body += sock.recv(65536)
    return head + b"\r\n\r\n" + body


def _status_and_error(response: bytes) -> tuple[int, str]:
    head, _, body = response.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)["error"]["code"]


def _act_head(headers: list[tuple[str, str]], content_length: int) -> bytes:
    lines = [
        "POST /v1/models/default/act HTTP/1.1",
        "Host: 127.0.0.1",
        "Content-Type: application/json",
        f"Content-Length: {content_length}",
        *(f"{name}: {value}" for name, value in headers),
    ]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def test_an_oversized_head_gets_431_without_being_buffered(url: str) -> None:
    # 48 MB took 3.6 s and 70 MB of RSS before; the answer now comes after the first 8 KiB.
    huge = _act_head([("X-Padding", "a" * 48_000_000)], 2)
    response, seconds = _exchange(url, huge[: MAX_HEADER_BYTES * 4])
    assert _status_and_error(response) == (431, "headers_too_large")
    assert b"CHORUS_MAX_HEADER_BYTES" in response and seconds < REQUEST_TIMEOUT_S


def test_too_many_headers_get_431_and_a_head_at_the_limits_is_served(url: str) -> None:
    body = json.dumps(OBSERVATION).encode()
    # _act_head writes 3 headers itself; with these and `Connection: close` there are exactly
    # MAX_HEADERS.
    at_limit = [*((f"X-H{i}", "v") for i in range(MAX_HEADERS - 4)), ("Connection", "close")]
    response, _ = _exchange(url, _act_head(at_limit, len(body)) + body)
    assert response.startswith(b"HTTP/1.1 200"), response[:200]
    one_more = [("X-Extra", "v"), *at_limit]
    response, _ = _exchange(url, _act_head(one_more, len(body)) + body)
    assert _status_and_error(response) == (431, "headers_too_large")
    assert f"more than {MAX_HEADERS}".encode() in response

    padding = MAX_HEADER_BYTES - len(
        _act_head([("X-Padding", ""), ("Connection", "close")], len(body))
    )
    long_head = _act_head([("X-Padding", "a" * padding), ("Connection", "close")], len(body))
    assert len(long_head) == MAX_HEADER_BYTES
    response, _ = _exchange(url, long_head + body)
    assert response.startswith(b"HTTP/1.1 200"), response[:200]
    response, _ = _exchange(url, long_head.replace(b"X-Padding: ", b"X-Padding: a") + body)
    assert _status_and_error(response) == (431, "headers_too_large")


@pytest.mark.parametrize(
    ("sent", "answer"),
    [
        (b"", None),  # connected, said nothing: closed without an answer
        (b"POST /v1/models/default/act HT", 408),  # half a request line
        (_act_head([], 500) + b'{"observation": [0.0,', 408),  # half a body
    ],
    ids=["idle", "half-request-line", "half-body"],
)
def test_incomplete_requests_time_out(url: str, sent: bytes, answer: int | None) -> None:
    response, seconds = _exchange(url, sent)
    assert REQUEST_TIMEOUT_S * 0.9 <= seconds < REQUEST_TIMEOUT_S + 2.0
    if answer is None:
        assert response == b""
    else:
        assert _status_and_error(response) == (answer, "request_timeout")


def test_a_keep_alive_connection_serves_again_and_then_times_out(url: str) -> None:
    body = json.dumps(OBSERVATION).encode()
    request = _act_head([], len(body)) + body
    with socket.create_connection(_address(url), timeout=10.0) as sock:
        for _ in range(3):  # each request gets a fresh deadline, whatever the one before took
            sock.sendall(request)
            assert _read_response(sock).startswith(b"HTTP/1.1 200")
            time.sleep(REQUEST_TIMEOUT_S * 0.6)
        start = time.monotonic()
        assert sock.recv(65536) == b""  # idle after a response: closed, no answer owed
        assert time.monotonic() - start < REQUEST_TIMEOUT_S + 2.0


DESCRIPTOR_LIMIT = 256
HALF_OPEN_CONNECTIONS = 300


def _lower_descriptor_limit() -> None:
    resource.setrlimit(resource.RLIMIT_NOFILE, (DESCRIPTOR_LIMIT, DESCRIPTOR_LIMIT))


def test_half_open_connections_past_the_descriptor_limit_do_not_lock_out_clients(
    repo: Path,
) -> None:
    bound_s = 4 * REQUEST_TIMEOUT_S + 10.0  # the backlog drains one deadline per round at worst
    with (
        chorus_serve(
            "--model-dir", str(repo), env=LIMITS, preexec_fn=_lower_descriptor_limit
        ) as url,
        ExitStack() as stack,
    ):
        for _ in range(HALF_OPEN_CONNECTIONS):
            sock = stack.enter_context(socket.create_connection(_address(url), timeout=5.0))
            sock.sendall(b"POST /v1/models/default/act HTTP/1.1\r\nContent-Le")
        start = time.monotonic()
        served = None
        while served is None and time.monotonic() - start < bound_s:
            try:
                served = httpx.post(
                    f"{url}/v1/models/default/act", json=OBSERVATION, timeout=bound_s
                )
            except httpx.TransportError:  # refused or reset while descriptors were exhausted
                time.sleep(0.2)
        waited_s = time.monotonic() - start
    assert served is not None and served.status_code == 200, f"not served in {bound_s} s"
    assert waited_s < bound_s
