"""HTTP at its edges, through a real `chorus serve` process and raw sockets where a client library
would not send the bytes: aborted requests, the parser's own 400s, HEAD, transfer and content
codings, and what the open `/readyz` shows."""

from __future__ import annotations

import gzip
import json
import re
import socket
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.app import create_app
from service.settings import Settings
from tests.server_process import serve_process
from tests.service_fixtures import build_test_bundle

MAX_BODY_BYTES = 65_536
OBSERVATION = {"observation": [0.25] * 28}
ACT = "/v1/models/default/act"


@dataclass
class Server:
    url: str
    log: Path
    """The server's stderr (its JSON log lines), written as it runs."""

    def log_lines(self) -> list[dict[str, object]]:
        return [json.loads(line) for line in self.log.read_text().splitlines() if line.strip()]

    def address(self) -> tuple[str, int]:
        host, port = self.url.removeprefix("http://").split(":")
        return host, int(port)


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    repo = tmp_path_factory.mktemp("edge_models")
    build_test_bundle(repo, "default", members=2)
    # A refused bundle, so that /readyz has a problem to report (its reason names paths).
    broken = repo / "broken"
    broken.mkdir()
    (broken / "manifest.json").write_text('{"format": 1, "name": "broken"}')
    return repo


@pytest.fixture(scope="module")
def server(repo: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    log = tmp_path_factory.mktemp("edge_log") / "stderr.log"
    env = {
        "CHORUS_ACCESS_LOG": "false",
        "CHORUS_MAX_BODY_BYTES": str(MAX_BODY_BYTES),
        "CHORUS_REQUEST_TIMEOUT_S": "2",
    }
    with serve_process(log, env, "--model-dir", str(repo)) as running:
        yield Server(running.url, running.log_path)


def _exchange(server: Server, raw: bytes, *, then_close: bool = False) -> bytes:
    """Send ``raw`` and read until the server closes (or, with ``then_close``, close at once)."""
    with socket.create_connection(server.address(), timeout=10.0) as sock:
        sock.sendall(raw)
        if then_close:
            return b""
        received = b""
        while chunk := sock.recv(65536):
            received += chunk
        return received


def _parse(response: bytes) -> tuple[int, dict[str, str], bytes]:
    head, _, body = response.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:])
    return int(lines[0].split()[1]), {k.lower(): v for k, v in headers.items()}, body


def _requests_by_status(server: Server) -> dict[str, float]:
    """``chorus_requests_total`` summed by its status label (named ``status`` or ``code``)."""
    totals: dict[str, float] = {}
    text = httpx.get(f"{server.url}/metrics").text
    for labels, value in re.findall(r"^chorus_requests_total\{(.*)\} (\S+)$", text, re.M):
        status = re.search(r'\b(?:status|code)="(\d+)"', labels)
        assert status is not None, labels
        totals[status[1]] = totals.get(status[1], 0.0) + float(value)
    return totals


def _act_head(extra: str, length_header: str) -> bytes:
    return (
        f"POST {ACT} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        f"{length_header}\r\n{extra}\r\n"
    ).encode()


def test_client_aborts_count_as_499_not_500_and_log_no_traceback(server: Server) -> None:
    before = _requests_by_status(server)
    # Leaves mid-body; sends a chunk size no parser can read; sends half a body and waits past
    # the request deadline (the server answers 408 and closes).
    _exchange(
        server, _act_head("", "Content-Length: 500") + b'{"observation": [0.0,', then_close=True
    )
    bad_chunk = _exchange(server, _act_head("", "Transfer-Encoding: chunked") + b"zz\r\nxx\r\n")
    timed_out = _exchange(server, _act_head("", "Content-Length: 500") + b'{"observation": [')
    assert _parse(bad_chunk)[0] == 400 and _parse(timed_out)[0] == 408

    deadline = time.monotonic() + 10.0
    while _requests_by_status(server).get("499", 0.0) - before.get("499", 0.0) < 3:
        assert time.monotonic() < deadline, _requests_by_status(server)
        time.sleep(0.1)
    after = _requests_by_status(server)
    assert after.get("500", 0.0) == before.get("500", 0.0), after
    lines = [line for line in server.log_lines() if line["logger"] == "service.access"]
    assert not [line for line in lines if "exc_info" in line or line["level"] == "error"], lines
    assert any(line["msg"] == "client disconnected before its request was read" for line in lines)


@pytest.mark.parametrize(
    "malformed",
    [
        b"GET /healthz HTTP/1.1\r\nHost: x\r\nNo colon here\r\n\r\n",
        b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03 TLS on a plain port\r\n\r\n",
        _act_head("", "Transfer-Encoding: chunked") + b"zz\r\n",
    ],
    ids=["header", "tls-hello", "chunk-size"],
)
def test_the_parsers_own_400_is_json_with_the_error_code(server: Server, malformed: bytes) -> None:
    status, headers, body = _parse(_exchange(server, malformed))
    assert status == 400
    assert headers["content-type"] == "application/json"
    assert headers["chorus-error-code"] == "invalid_http"
    assert headers["connection"] == "close" and int(headers["content-length"]) == len(body)
    assert json.loads(body)["error"]["code"] == "invalid_http"


def _get_paths() -> list[str]:
    """Every documented GET path of the app, its parameters filled for the test repository."""
    app = create_app(Settings())
    document = app.openapi()
    fill = {"{name}": "default", "{version}": "test.1"}
    paths = []
    for path, operations in document["paths"].items():
        if "get" in operations:
            for placeholder, value in fill.items():
                path = path.replace(placeholder, value)
            paths.append(path)
    return [*paths, "/openapi.json", "/docs"]


@pytest.mark.parametrize("path", _get_paths())
def test_head_is_served_wherever_get_is(server: Server, path: str) -> None:
    get = httpx.get(f"{server.url}{path}")
    head = httpx.head(f"{server.url}{path}")
    assert get.status_code in (200, 503), (path, get.status_code)  # /readyz: a refused bundle
    assert head.status_code == get.status_code, (path, head.text)
    assert head.content == b""
    assert head.headers["content-type"] == get.headers["content-type"]
    if path == "/metrics":
        # The exposition changes between two scrapes (this test's own GET is counted, CPU seconds
        # move), so its length may differ by a few digits; it must still be declared.
        assert abs(int(head.headers["content-length"]) - len(get.content)) <= 64
    else:
        assert head.headers.get("content-length") == get.headers.get("content-length")


def test_head_where_there_is_no_get_is_still_405(server: Server) -> None:
    response = httpx.head(f"{server.url}{ACT}")
    assert response.status_code == 405 and response.headers["chorus-error-code"] == (
        "method_not_allowed"
    )
    assert response.content == b""


@pytest.mark.parametrize("coding", ["gzip, chunked", "deflate,chunked", "identity, chunked"])
def test_a_transfer_coding_other_than_chunked_is_501(server: Server, coding: str) -> None:
    body = gzip.compress(json.dumps(OBSERVATION).encode())
    chunked = f"{len(body):x}\r\n".encode() + body + b"\r\n0\r\n\r\n"
    status, headers, answer = _parse(
        _exchange(server, _act_head("", f"Transfer-Encoding: {coding}") + chunked)
    )
    assert status == 501, answer
    assert headers["chorus-error-code"] == "unsupported_transfer_coding"
    assert headers["connection"] == "close"
    assert coding in json.loads(answer)["error"]["message"]


def _encode(coding: str, data: bytes) -> bytes:
    return gzip.compress(data) if coding in ("gzip", "x-gzip") else zlib.compress(data)


@pytest.mark.parametrize("coding", ["gzip", "x-gzip", "deflate", "GZip"])
def test_a_compressed_body_is_decoded(server: Server, coding: str) -> None:
    plain = httpx.post(f"{server.url}{ACT}", json=OBSERVATION)
    body = _encode(coding.lower(), json.dumps(OBSERVATION).encode())
    packed = httpx.post(
        f"{server.url}{ACT}",
        content=body,
        headers={"Content-Type": "application/json", "Content-Encoding": coding},
    )
    assert plain.status_code == packed.status_code == 200, packed.text
    assert packed.json()["action"] == plain.json()["action"]


def test_a_compressed_body_streamed_in_chunks_and_v2_are_decoded(server: Server) -> None:
    body = gzip.compress(json.dumps(OBSERVATION).encode())
    pieces = [body[i : i + 7] for i in range(0, len(body), 7)]
    headers = {"Content-Type": "application/json", "Content-Encoding": "gzip"}
    streamed = httpx.post(f"{server.url}{ACT}", content=iter(pieces), headers=headers)
    assert streamed.status_code == 200, streamed.text
    v2 = {"inputs": [{"name": "observation", "shape": [1, 28], "datatype": "FP32",
                      "data": [0.25] * 28}]}  # fmt: skip
    infer = httpx.post(
        f"{server.url}/v2/models/default/infer",
        content=zlib.compress(json.dumps(v2).encode()),
        headers={"Content-Type": "application/json", "Content-Encoding": "deflate"},
    )
    assert infer.status_code == 200, infer.text


def test_a_decompression_bomb_is_413(server: Server) -> None:
    # 20 MB of spaces in 20 kB: under the limit encoded, 300 times over it decoded. The server
    # stops decoding one byte past CHORUS_MAX_BODY_BYTES.
    bomb = gzip.compress(b'{"observation": [0.0' + b" " * 20_000_000 + b"]}", compresslevel=9)
    assert len(bomb) < MAX_BODY_BYTES
    response = httpx.post(f"{server.url}{ACT}", content=bomb, headers={"Content-Encoding": "gzip"})
    assert response.status_code == 413, response.text
    assert response.headers["chorus-error-code"] == "body_too_large"
    assert "decoded (gzip)" in response.json()["error"]["message"]


@pytest.mark.parametrize(
    ("coding", "body", "status", "code", "fragment"),
    [
        ("br", b"\x0b\x02\x80{}\x03", 415, "unsupported_content_encoding", "'br'"),
        ("gzip, zstd", b"x", 415, "unsupported_content_encoding", "'zstd'"),
        ("gzip", b"not gzip at all", 400, "invalid_content_encoding", "not valid gzip"),
        ("gzip", gzip.compress(b'{"observation": []}')[:-6], 400, "invalid_content_encoding",
         "truncated"),
        ("deflate", zlib.compress(b"{}") + b"junk", 400, "invalid_content_encoding", "after"),
    ],
    ids=["brotli", "zstd-in-a-list", "corrupt", "truncated", "trailing"],
)  # fmt: skip
def test_a_body_in_an_unknown_or_broken_coding_is_refused(
    server: Server, coding: str, body: bytes, status: int, code: str, fragment: str
) -> None:
    for path in (ACT, "/v2/models/default/infer"):
        response = httpx.post(
            f"{server.url}{path}",
            content=body,
            headers={"Content-Type": "application/json", "Content-Encoding": coding},
        )
        assert response.status_code == status, response.text
        assert response.headers["chorus-error-code"] == code
        error = response.json()["error"]
        assert fragment in (error if isinstance(error, str) else error["message"])
        if status == 415:
            assert response.headers["accept-encoding"] == "gzip, deflate"


def test_the_open_readiness_probe_names_bundles_only(server: Server, repo: Path) -> None:
    response = httpx.get(f"{server.url}/readyz")
    assert response.status_code == 503
    assert str(repo) not in response.text  # the refusal's reason names the manifest's path
    assert response.json() == {
        "ready": False,
        "models": ["default"],
        "problems": ["broken: refused; the server log has the reason"],
    }
    # The reason, with its paths, is in the log for the operator.
    refused = [line for line in server.log_lines() if line["msg"] == "bundle refused"]
    assert refused and refused[0]["model"] == "broken"


def test_a_missing_repository_is_not_named_by_readiness(tmp_path: Path) -> None:
    from tests.service_fixtures import running_server

    missing = tmp_path / "no" / "such" / "repository"
    with running_server(Settings(model_dir=missing)) as url:
        response = httpx.get(f"{url}/readyz")
    assert response.status_code == 503
    assert str(tmp_path) not in response.text
    assert response.json()["problems"] == [
        "the model repository does not exist; the server log names it"
    ]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    body=st.one_of(
        st.binary(max_size=300),
        st.binary(max_size=300).map(gzip.compress).map(lambda b: b[: len(b) // 2]),
        st.binary(max_size=300).map(zlib.compress),
    ),
    coding=st.sampled_from(["gzip", "deflate", "gzip, deflate", "x-gzip", "identity", "br", ""]),
    path=st.sampled_from([ACT, "/v1/models/default/act/batch", "/v2/models/default/infer"]),
)
def test_no_encoded_body_causes_a_5xx(server: Server, body: bytes, coding: str, path: str) -> None:
    response = httpx.post(
        f"{server.url}{path}",
        content=body,
        headers={"Content-Type": "application/json", "Content-Encoding": coding},
    )
    assert response.status_code < 500, response.text
    assert response.status_code == 200 or "chorus-error-code" in response.headers
