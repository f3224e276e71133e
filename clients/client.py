"""HTTP clients for a Chorus server (docs/design.md §3): `ChorusClient` and `AsyncChorusClient`.

Both speak the same API and return the same typed results (`clients.results`); they differ only
in how one attempt is sent and how a backoff is slept. Request bodies and parsers live in
`clients.wire`, the retry/deadline logic in `clients.retry`, the errors in `clients.errors`.

Configuration falls back on the environment: `base_url` on `CHORUS_URL`, `api_key` on
`CHORUS_API_KEY` (pass `api_key=""` to send no key even when it is set). Every call sends a fresh
`X-Request-ID`, which the server keeps and echoes; results and errors carry it as `request_id`.

Answers are read as a stream and cut off past `max_response_bytes` (`ResponseTooLargeError`), so
a server sending an endless body costs a bounded amount of memory, never all of it.
"""

from __future__ import annotations

import asyncio
import math
import os
import random
import time
import uuid
from collections.abc import Generator, Mapping
from typing import Any, TypeVar

import httpx

from clients.errors import RESPONSE_TOO_LARGE, ChorusError, ResponseTooLargeError
from clients.results import ActResult, BatchActResult, InferResult, ModelInfo, ModelSummary
from clients.retry import (
    Outcome,
    RetryPolicy,
    Send,
    Sleep,
    Step,
    attempts,
    late_answer_error,
    transport_error,
)
from clients.transport import DeadlineTransport, deadline, environment_mounts
from clients.wire import (
    REQUEST_ID_HEADER,
    Context,
    Contexts,
    Observation,
    Observations,
    Reply,
    Request,
    act_request,
    batch_request,
    get_request,
    infer_request,
    parse_model,
    parse_models,
    reload_request,
)

T = TypeVar("T")

URL_ENV = "CHORUS_URL"
API_KEY_ENV = "CHORUS_API_KEY"
DEFAULT_CONNECT_TIMEOUT_SECONDS = 2.0
DEFAULT_READ_TIMEOUT_SECONDS = 5.0
DEFAULT_MAX_RESPONSE_BYTES = 16 * 1024 * 1024
"""The longest answer read (16 MiB): the largest real one, a 4096-row `act/batch` with every
member's action and σ, is a few MB."""


def positive_seconds(value: float, name: str) -> float:
    """`value` as a float when it is a finite number > 0; else ValueError naming `name`."""
    # NaN and inf pass a plain `> 0`: an infinite timeout is no timeout, a NaN one breaks httpx.
    try:
        seconds = float(value)
    except (TypeError, ValueError):
        seconds = math.nan
    if isinstance(value, bool) or not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"{name} must be a finite number of seconds > 0, got {value!r}")
    return seconds


def _too_large(limit: int, response: httpx.Response, request_id: str) -> ResponseTooLargeError:
    return ResponseTooLargeError(
        response.status_code,
        RESPONSE_TOO_LARGE,
        f"the answer is longer than max_response_bytes={limit}; it was cut off",
        request_id=request_id,
    )


def _declared_too_long(response: httpx.Response, limit: int) -> bool:
    """True when the answer's Content-Length already says it is too long."""
    length = response.headers.get("content-length", "")
    return length.isdigit() and int(length) > limit


def _new_request_id() -> str:
    return uuid.uuid4().hex


class _ClientBase:
    """Configuration shared by the sync and async clients: URL, key, timeouts, retry policy."""

    def __init__(
        self,
        base_url: str | None,
        *,
        api_key: str | None,
        connect_timeout_seconds: float,
        read_timeout_seconds: float,
        retry: RetryPolicy | None,
        seed: int | None,
        max_response_bytes: int,
    ) -> None:
        connect_timeout_seconds = positive_seconds(
            connect_timeout_seconds, "connect_timeout_seconds"
        )
        read_timeout_seconds = positive_seconds(read_timeout_seconds, "read_timeout_seconds")
        if type(max_response_bytes) is not int or max_response_bytes < 1:
            raise ValueError(f"max_response_bytes must be an int >= 1, got {max_response_bytes!r}")
        self.max_response_bytes = max_response_bytes
        url = base_url if base_url is not None else os.environ.get(URL_ENV)
        if not url:
            raise ValueError(f"no server URL: pass base_url or set ${URL_ENV}")
        key = api_key if api_key is not None else os.environ.get(API_KEY_ENV)
        self.base_url = url.rstrip("/")
        self.retry = retry or RetryPolicy()
        self._timeout = httpx.Timeout(read_timeout_seconds, connect=connect_timeout_seconds)
        self._headers = {"Authorization": f"Bearer {key}"} if key else {}
        self._rng = random.Random(seed)

    def _steps(
        self, request: Request[T], deadline_seconds: float | None, request_id: str
    ) -> Generator[Step, Outcome, T]:
        return attempts(
            request,
            policy=self.retry,
            timeout=self._timeout,
            deadline_seconds=deadline_seconds,
            rng=self._rng,
            request_id=request_id,
        )


def _headers(request: Request[Any], request_id: str) -> dict[str, str]:
    return {REQUEST_ID_HEADER: request_id, **(request.headers or {})}


def _reply(response: httpx.Response, content: bytes, request_id: str) -> Reply:
    echoed = response.headers.get(REQUEST_ID_HEADER, request_id)
    return Reply(response.status_code, response.headers, content, echoed)


class ChorusClient(_ClientBase):
    """Synchronous client for a Chorus server. Thread-safe (one httpx connection pool); close it.

    Args:
        base_url: e.g. `http://127.0.0.1:8000`; default `$CHORUS_URL`.
        api_key: sent as `Authorization: Bearer <key>`; default `$CHORUS_API_KEY`.
        connect_timeout_seconds: limit for establishing a TCP connection.
        read_timeout_seconds: limit between bytes of the answer (and for writing / pool waits).
        retry: retry policy; `NO_RETRY` to fail on the first error.
        seed: seeds the backoff jitter, for reproducible tests.
        transport: optional httpx transport; the default, `clients.transport.DeadlineTransport`,
            ends every socket operation at the call's deadline (another transport keeps only
            httpx's per-read timeouts before the body) and goes through the proxies of
            ``HTTP_PROXY`` / ``HTTPS_PROXY`` / ``ALL_PROXY`` but ``NO_PROXY``'s hosts, as httpx.
        max_response_bytes: the longest answer read; a longer one raises `ResponseTooLargeError`.

    Every call takes `deadline_seconds`, a limit on the whole call (attempts, backoffs and the
    answer's arrival together). Failures raise subclasses of `clients.errors.ChorusError`.
    """

    def __init__(
        self,
        base_url: str | None = None,
        *,
        api_key: str | None = None,
        connect_timeout_seconds: float = DEFAULT_CONNECT_TIMEOUT_SECONDS,
        read_timeout_seconds: float = DEFAULT_READ_TIMEOUT_SECONDS,
        retry: RetryPolicy | None = None,
        seed: int | None = None,
        transport: httpx.BaseTransport | None = None,
        max_response_bytes: int = DEFAULT_MAX_RESPONSE_BYTES,
    ) -> None:
        super().__init__(
            base_url,
            api_key=api_key,
            connect_timeout_seconds=connect_timeout_seconds,
            read_timeout_seconds=read_timeout_seconds,
            retry=retry,
            seed=seed,
            max_response_bytes=max_response_bytes,
        )
        self._http = httpx.Client(
            base_url=self.base_url,
            headers=self._headers,
            timeout=self._timeout,
            transport=DeadlineTransport() if transport is None else transport,
            # httpx reads the proxy variables only for transports it makes itself.
            mounts=environment_mounts() if transport is None else None,
        )

    def __enter__(self) -> ChorusClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def _call(self, request: Request[T], deadline_seconds: float | None) -> T:
        request_id = _new_request_id()
        steps = self._steps(request, deadline_seconds, request_id)
        outcome: Outcome = None
        while True:
            try:
                step = steps.send(outcome)
            except StopIteration as done:
                result: T = done.value
                return result
            if isinstance(step, Sleep):
                time.sleep(step.seconds)
                outcome = None
            else:
                outcome = self._send(request, step, request_id)

    def _send(self, request: Request[Any], step: Send, request_id: str) -> Reply | ChorusError:
        """One attempt; the transport ends it at the deadline, however the server sends (a
        trickle, endless `102 Processing`), and the body is cut off past `max_response_bytes`.
        Leaving the `stream` block early closes the connection rather than pooling it."""
        limit = self.max_response_bytes
        try:
            with (
                deadline(step.expires_at),
                self._http.stream(
                    request.method,
                    request.path,
                    content=request.content,
                    headers=_headers(request, request_id),
                    timeout=step.timeout,
                ) as response,
            ):
                echoed = response.headers.get(REQUEST_ID_HEADER, request_id)
                if _declared_too_long(response, limit):
                    return _too_large(limit, response, echoed)
                content = bytearray()
                for chunk in response.iter_bytes():
                    content += chunk
                    if len(content) > limit:
                        return _too_large(limit, response, echoed)
                    if step.expires_at is not None and time.monotonic() > step.expires_at:
                        return late_answer_error(echoed)
        except httpx.TimeoutException as exc:
            if step.expires_at is not None and time.monotonic() >= step.expires_at:
                return late_answer_error(request_id)
            return transport_error(exc, request_id)
        except httpx.TransportError as exc:
            return transport_error(exc, request_id)
        return _reply(response, bytes(content), request_id)

    def act(
        self,
        model: str,
        observation: Observation,
        *,
        strategy: str | None = None,
        params: Mapping[str, Any] | None = None,
        members: bool = False,
        context: Context | None = None,
        deadline_seconds: float | None = None,
    ) -> ActResult:
        """Ask bundle `model` for the action for one observation (vector or name → value map).

        `context`: the home's prices and battery (`{"import_prices": [...], "export_prices":
        [...], "battery": {...}}`, design §3), for a bundle with a price planner; the result's
        ``planner`` (with ``members=True``) is the plan made with it.

        Raises:
            ChorusError: a subclass saying what failed (`clients.errors`).
            ValueError: the observation or context is not finite (caught before sending).
        """
        request = act_request(model, observation, strategy, params, members, context)
        return self._call(request, deadline_seconds)

    def act_batch(
        self,
        model: str,
        observations: Observations,
        *,
        strategy: str | None = None,
        params: Mapping[str, Any] | None = None,
        members: bool = False,
        contexts: Contexts | None = None,
        deadline_seconds: float | None = None,
    ) -> BatchActResult:
        """Ask for actions for many observations `[B, obs_dim]` in one call (raises like `act`);
        `contexts` is one context for every row or a sequence of one per row."""
        request = batch_request(model, observations, strategy, params, members, contexts)
        return self._call(request, deadline_seconds)

    def infer(
        self,
        model: str,
        observations: Observations,
        *,
        strategy: str | None = None,
        params: Mapping[str, Any] | None = None,
        binary: bool = True,
        deadline_seconds: float | None = None,
    ) -> InferResult:
        """OIP v2 inference on `[B, obs_dim]` (binary tensors unless `binary=False`; raises like
        `act`)."""
        request = infer_request(model, observations, strategy, params, binary=binary)
        return self._call(request, deadline_seconds)

    def models(self, *, deadline_seconds: float | None = None) -> tuple[ModelSummary, ...]:
        """List the loaded bundles."""
        return self._call(get_request("/v1/models", parse_models), deadline_seconds)

    def model(self, name: str, *, deadline_seconds: float | None = None) -> ModelInfo:
        """Return bundle `name`'s manifest and supported strategies."""
        return self._call(get_request(f"/v1/models/{name}", parse_model), deadline_seconds)

    def reload(self, name: str, admin_key: str, *, deadline_seconds: float | None = None) -> Any:
        """Ask the server to reload bundle `name` (admin key); not retried once it may arrive."""
        return self._call(reload_request(name, admin_key), deadline_seconds)

    def ready(self, *, timeout_seconds: float | None = None) -> bool:
        """True when `/readyz` says every configured bundle is loaded; False otherwise."""
        timeout = self._timeout if timeout_seconds is None else httpx.Timeout(timeout_seconds)
        try:
            return self._http.get("/readyz", timeout=timeout).status_code == 200
        except httpx.TransportError:
            return False


class AsyncChorusClient(_ClientBase):
    """Asynchronous twin of `ChorusClient` (same arguments, same results, `await` every call)."""

    def __init__(
        self,
        base_url: str | None = None,
        *,
        api_key: str | None = None,
        connect_timeout_seconds: float = DEFAULT_CONNECT_TIMEOUT_SECONDS,
        read_timeout_seconds: float = DEFAULT_READ_TIMEOUT_SECONDS,
        retry: RetryPolicy | None = None,
        seed: int | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        max_response_bytes: int = DEFAULT_MAX_RESPONSE_BYTES,
    ) -> None:
        super().__init__(
            base_url,
            api_key=api_key,
            connect_timeout_seconds=connect_timeout_seconds,
            read_timeout_seconds=read_timeout_seconds,
            retry=retry,
            seed=seed,
            max_response_bytes=max_response_bytes,
        )
        self._http = httpx.AsyncClient(
            base_url=self.base_url,
            headers=self._headers,
            timeout=self._timeout,
            transport=transport,
        )

    async def __aenter__(self) -> AsyncChorusClient:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Close the connection pool."""
        await self._http.aclose()

    async def _call(self, request: Request[T], deadline_seconds: float | None) -> T:
        request_id = _new_request_id()
        steps = self._steps(request, deadline_seconds, request_id)
        outcome: Outcome = None
        while True:
            try:
                step = steps.send(outcome)
            except StopIteration as done:
                result: T = done.value
                return result
            if isinstance(step, Sleep):
                await asyncio.sleep(step.seconds)
                outcome = None
            else:
                outcome = await self._send(request, step, request_id)

    async def _send(
        self, request: Request[Any], step: Send, request_id: str
    ) -> Reply | ChorusError:
        """One attempt, cancelled outright (its connection closed) when the call's deadline
        passes; the body is cut off past `max_response_bytes`."""
        left = None if step.expires_at is None else step.expires_at - time.monotonic()
        limit = self.max_response_bytes
        try:
            async with (
                asyncio.timeout(left),
                self._http.stream(
                    request.method,
                    request.path,
                    content=request.content,
                    headers=_headers(request, request_id),
                    timeout=step.timeout,
                ) as response,
            ):
                echoed = response.headers.get(REQUEST_ID_HEADER, request_id)
                if _declared_too_long(response, limit):
                    return _too_large(limit, response, echoed)
                content = bytearray()
                async for chunk in response.aiter_bytes():
                    content += chunk
                    if len(content) > limit:
                        return _too_large(limit, response, echoed)
        except TimeoutError:
            return late_answer_error(request_id)
        except httpx.TransportError as exc:
            return transport_error(exc, request_id)
        return _reply(response, bytes(content), request_id)

    async def act(
        self,
        model: str,
        observation: Observation,
        *,
        strategy: str | None = None,
        params: Mapping[str, Any] | None = None,
        members: bool = False,
        context: Context | None = None,
        deadline_seconds: float | None = None,
    ) -> ActResult:
        """See `ChorusClient.act`."""
        request = act_request(model, observation, strategy, params, members, context)
        return await self._call(request, deadline_seconds)

    async def act_batch(
        self,
        model: str,
        observations: Observations,
        *,
        strategy: str | None = None,
        params: Mapping[str, Any] | None = None,
        members: bool = False,
        contexts: Contexts | None = None,
        deadline_seconds: float | None = None,
    ) -> BatchActResult:
        """See `ChorusClient.act_batch`."""
        request = batch_request(model, observations, strategy, params, members, contexts)
        return await self._call(request, deadline_seconds)

    async def infer(
        self,
        model: str,
        observations: Observations,
        *,
        strategy: str | None = None,
        params: Mapping[str, Any] | None = None,
        binary: bool = True,
        deadline_seconds: float | None = None,
    ) -> InferResult:
        """See `ChorusClient.infer`."""
        request = infer_request(model, observations, strategy, params, binary=binary)
        return await self._call(request, deadline_seconds)

    async def models(self, *, deadline_seconds: float | None = None) -> tuple[ModelSummary, ...]:
        """See `ChorusClient.models`."""
        return await self._call(get_request("/v1/models", parse_models), deadline_seconds)

    async def model(self, name: str, *, deadline_seconds: float | None = None) -> ModelInfo:
        """See `ChorusClient.model`."""
        return await self._call(get_request(f"/v1/models/{name}", parse_model), deadline_seconds)

    async def reload(
        self, name: str, admin_key: str, *, deadline_seconds: float | None = None
    ) -> Any:
        """See `ChorusClient.reload`."""
        return await self._call(reload_request(name, admin_key), deadline_seconds)

    async def ready(self, *, timeout_seconds: float | None = None) -> bool:
        """See `ChorusClient.ready`."""
        timeout = self._timeout if timeout_seconds is None else httpx.Timeout(timeout_seconds)
        try:
            return (await self._http.get("/readyz", timeout=timeout)).status_code == 200
        except httpx.TransportError:
            return False
