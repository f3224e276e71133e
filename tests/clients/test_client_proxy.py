"""The sync client honours the proxy variables as httpx does, and keeps its deadline through them.

httpx reads ``HTTP_PROXY`` & co. only for transports it makes itself; the sync client hands it
`clients.transport.DeadlineTransport`, so it builds the proxy mounts itself
(`clients.transport.environment_mounts`). The proxy here is a real HTTP server on a loopback
socket: a forward proxy receives the absolute URL in the request line, which is how these tests
know the request went through it (its target's host does not even resolve).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from clients.client import AsyncChorusClient, ChorusClient
from clients.errors import ChorusError, ChorusTimeoutError
from clients.retry import NO_RETRY
from clients.transport import environment_mounts

pytest.register_assert_rewrite("tests.client_fixtures")
from tests.client_fixtures import Reply, ScriptedServer, act_body, raised_within  # noqa: E402

OBSERVATION = np.full(28, 0.5)
TARGET = "http://chorus.invalid:8000"
"""A server that cannot be reached but through the proxy (``.invalid`` never resolves)."""
PROXY_VARIABLES = ("http_proxy", "https_proxy", "all_proxy", "no_proxy")


@pytest.fixture
def no_proxies(monkeypatch: pytest.MonkeyPatch) -> Iterator[pytest.MonkeyPatch]:
    for name in PROXY_VARIABLES:
        monkeypatch.delenv(name, raising=False)
        monkeypatch.delenv(name.upper(), raising=False)
    yield monkeypatch


def test_a_request_goes_through_http_proxy(
    scripted_server: ScriptedServer, no_proxies: pytest.MonkeyPatch
) -> None:
    no_proxies.setenv("HTTP_PROXY", scripted_server.url)
    scripted_server.script(Reply(200, act_body([0.25])))
    with ChorusClient(TARGET, retry=NO_RETRY) as client:
        answer = client.act("default", OBSERVATION, deadline_seconds=5.0)
    assert answer.action.tolist() == [0.25]
    (received,) = scripted_server.received
    assert received.path == f"{TARGET}/v1/models/default/act"  # the forward proxy's request line


def test_no_proxy_names_the_hosts_reached_directly(
    scripted_server: ScriptedServer, no_proxies: pytest.MonkeyPatch
) -> None:
    no_proxies.setenv("HTTP_PROXY", scripted_server.url)
    no_proxies.setenv("NO_PROXY", "example.org, chorus.invalid")
    with ChorusClient(TARGET, retry=NO_RETRY) as client, pytest.raises(ChorusError):
        client.act("default", OBSERVATION, deadline_seconds=5.0)  # direct: the name fails
    assert scripted_server.received == []


def test_the_deadline_holds_through_the_proxy(
    scripted_server: ScriptedServer, no_proxies: pytest.MonkeyPatch
) -> None:
    no_proxies.setenv("HTTP_PROXY", scripted_server.url)
    # A body trickled a byte every 50 ms resets any per-read timeout: only the deadline ends it.
    scripted_server.script(Reply(200, act_body([0.25]), seconds_per_byte=0.05))

    def ask() -> None:
        with ChorusClient(TARGET, retry=NO_RETRY) as client:
            client.act("default", OBSERVATION, deadline_seconds=0.5)

    error, seconds = raised_within(ask, join_seconds=10.0)
    assert seconds < 2.0 and isinstance(error, ChorusTimeoutError)


def test_the_sync_and_async_clients_route_alike(
    scripted_server: ScriptedServer, no_proxies: pytest.MonkeyPatch
) -> None:
    import asyncio

    no_proxies.setenv("HTTP_PROXY", scripted_server.url)
    scripted_server.script(Reply(200, act_body([0.5])), Reply(200, act_body([0.5])))

    async def ask_async() -> list[float]:
        async with AsyncChorusClient(TARGET, retry=NO_RETRY) as client:
            return (await client.act("default", OBSERVATION)).action.tolist()

    with ChorusClient(TARGET, retry=NO_RETRY) as client:
        sync = client.act("default", OBSERVATION).action.tolist()
    assert sync == asyncio.run(ask_async()) == [0.5]
    assert [r.path for r in scripted_server.received] == [f"{TARGET}/v1/models/default/act"] * 2


@pytest.mark.parametrize(
    ("variables", "patterns"),
    [
        ({}, {}),
        ({"HTTP_PROXY": "proxy:3128"}, {"http://": "http://proxy:3128"}),
        (
            {"HTTPS_PROXY": "http://p:1", "ALL_PROXY": "http://s:2", "NO_PROXY": "localhost"},
            {"https://": "http://p:1", "all://": "http://s:2", "all://localhost": None},
        ),
        (
            {"HTTP_PROXY": "http://p:1", "NO_PROXY": "10.0.0.1,::1,.example.com,example.net"},
            {
                "http://": "http://p:1",
                "all://10.0.0.1": None,
                "all://[::1]": None,
                "all://*.example.com": None,
                "all://*example.net": None,
            },
        ),
        ({"HTTP_PROXY": "http://p:1", "NO_PROXY": "*"}, {}),
    ],
)
def test_the_mounts_follow_httpx_rules(
    no_proxies: pytest.MonkeyPatch,
    variables: dict[str, str],
    patterns: dict[str, str | None],
) -> None:
    for name, value in variables.items():
        no_proxies.setenv(name, value)
    mounts = environment_mounts()
    assert set(mounts) == set(patterns)
    for pattern, proxy in patterns.items():
        transport = mounts[pattern]
        if proxy is None:
            assert transport is None
        else:
            assert transport is not None
            pool = transport._pool
            url = pool._proxy_url  # type: ignore[attr-defined]
            assert f"{url.scheme.decode()}://{url.host.decode()}:{url.port}" == proxy
