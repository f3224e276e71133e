"""The sync client's HTTP transport: httpx's own, with the call's deadline enforced on every socket
operation (issue #28.13).

httpx has per-operation timeouts only: a server that keeps sending `102 Processing`, or trickles
its status line a byte at a time, resets the read timeout with every byte and holds a call (its
thread and its socket) forever. `DeadlineTransport` gives each connect, read and write at most
what is left of the deadline set with `deadline(expires_at)` around a request, and once that has
passed it raises httpcore's own timeout, which httpx turns into `httpx.ReadTimeout` (etc.) and
which closes the connection. So a request abandoned by the controller ends at its deadline, with
its socket, instead of running on in a forgotten thread.

The deadline is a context variable: it belongs to the thread (or task) that makes the request,
which in the sync client is also the one that reads its answer, so calls sharing the connection
pool never see each other's deadlines.

The one seam on httpx's internals: `HTTPTransport` keeps its httpcore pool in `_pool`; the
constructor checks that it still does and fails loudly otherwise (tests/clients/test_client.py
builds one in every run), and pyproject.toml bounds httpx below its next minor release.
"""

from __future__ import annotations

import ipaddress
import ssl
import time
import typing
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

import httpcore
import httpx

_EXPIRES_AT: ContextVar[float | None] = ContextVar("chorus_call_expires_at", default=None)
"""`time.monotonic()` at which the current thread's call must end; None: no deadline."""


@contextmanager
def deadline(expires_at: float | None) -> Iterator[None]:
    """Within the block, every socket operation of a `DeadlineTransport` ends by `expires_at`."""
    token = _EXPIRES_AT.set(expires_at)
    try:
        yield
    finally:
        _EXPIRES_AT.reset(token)


def _within_deadline(timeout: float | None, error: type[Exception]) -> float | None:
    """`timeout` cut to what is left of the deadline; `error` once nothing is left."""
    expires_at = _EXPIRES_AT.get()
    if expires_at is None:
        return timeout
    left = expires_at - time.monotonic()
    if left <= 0:
        raise error("the call's deadline passed")
    return left if timeout is None else min(timeout, left)


class _DeadlineStream(httpcore.NetworkStream):
    """A network stream whose every read and write ends by the current call's deadline."""

    def __init__(self, stream: httpcore.NetworkStream) -> None:
        self._stream = stream

    def read(self, max_bytes: int, timeout: float | None = None) -> bytes:
        return self._stream.read(max_bytes, _within_deadline(timeout, httpcore.ReadTimeout))

    def write(self, buffer: bytes, timeout: float | None = None) -> None:
        self._stream.write(buffer, _within_deadline(timeout, httpcore.WriteTimeout))

    def close(self) -> None:
        self._stream.close()

    def start_tls(
        self,
        ssl_context: ssl.SSLContext,
        server_hostname: str | None = None,
        timeout: float | None = None,
    ) -> httpcore.NetworkStream:
        left = _within_deadline(timeout, httpcore.ConnectTimeout)
        return _DeadlineStream(self._stream.start_tls(ssl_context, server_hostname, left))

    def get_extra_info(self, info: str) -> typing.Any:
        return self._stream.get_extra_info(info)


class _DeadlineBackend(httpcore.NetworkBackend):
    """httpcore's sync backend, its connections cut to the current call's deadline."""

    def __init__(self) -> None:
        self._backend = httpcore.SyncBackend()

    def connect_tcp(
        self,
        host: str,
        port: int,
        timeout: float | None = None,
        local_address: str | None = None,
        socket_options: typing.Iterable[httpcore.SOCKET_OPTION] | None = None,
    ) -> httpcore.NetworkStream:
        left = _within_deadline(timeout, httpcore.ConnectTimeout)
        stream = self._backend.connect_tcp(host, port, left, local_address, socket_options)
        return _DeadlineStream(stream)

    def connect_unix_socket(
        self,
        path: str,
        timeout: float | None = None,
        socket_options: typing.Iterable[httpcore.SOCKET_OPTION] | None = None,
    ) -> httpcore.NetworkStream:
        left = _within_deadline(timeout, httpcore.ConnectTimeout)
        return _DeadlineStream(self._backend.connect_unix_socket(path, left, socket_options))

    def sleep(self, seconds: float) -> None:
        self._backend.sleep(seconds)


class DeadlineTransport(httpx.HTTPTransport):
    """`httpx.HTTPTransport` (default TLS verification and connection limits, through ``proxy``
    when given) whose sockets obey `deadline`. Like any transport handed to httpx, it reads no
    proxy variables itself: `environment_mounts` gives the client the proxies httpx would use."""

    def __init__(
        self, *, limits: httpx.Limits | None = None, proxy: str | httpx.Proxy | None = None
    ) -> None:
        limits = limits or httpx.Limits(max_connections=100, max_keepalive_connections=20)
        super().__init__(limits=limits, proxy=proxy)
        pool = getattr(self, "_pool", None)
        if not (
            isinstance(pool, httpcore.ConnectionPool)
            and isinstance(getattr(pool, "_network_backend", None), httpcore.NetworkBackend)
        ):
            raise RuntimeError(
                f"httpx {httpx.__version__}'s HTTPTransport no longer keeps its httpcore pool in "
                "`_pool` (or the pool its backend in `_network_backend`): clients.transport "
                "must be updated for this httpx"
            )
        # The pool (direct, or through an HTTP or SOCKS proxy) opens every connection with it.
        pool._network_backend = _DeadlineBackend()


def environment_mounts(
    limits: httpx.Limits | None = None,
) -> dict[str, DeadlineTransport | None]:
    """The client's ``mounts`` for the proxy variables (``HTTP_PROXY``, ``HTTPS_PROXY``,
    ``ALL_PROXY``, ``NO_PROXY``), as httpx reads them when it makes its own transport: a
    `DeadlineTransport` through the proxy per scheme, None (the client's own transport) for
    each ``NO_PROXY`` host; ``NO_PROXY=*`` turns every proxy off."""
    found = urllib.request.getproxies()
    mounts: dict[str, DeadlineTransport | None] = {}
    for scheme in ("http", "https", "all"):
        if url := found.get(scheme):
            proxy = url if "://" in url else f"http://{url}"
            mounts[f"{scheme}://"] = DeadlineTransport(limits=limits, proxy=proxy)
    for host in (name.strip() for name in found.get("no", "").split(",")):
        if host == "*":
            return {}
        if host:
            mounts[_no_proxy_pattern(host)] = None
    return mounts


def _no_proxy_pattern(host: str) -> str:
    """httpx's URL pattern of one ``NO_PROXY`` entry (curl's rules: a name covers its
    subdomains, an address or ``localhost`` only itself)."""
    if "://" in host:
        return host
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return f"all://{host}" if host.lower() == "localhost" else f"all://*{host}"
    return f"all://[{host}]" if address.version == 6 else f"all://{host}"
