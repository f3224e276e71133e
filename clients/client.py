"""HTTP clients for a Chorus server (docs/design.md §3): `ChorusClient` and `AsyncChorusClient`.

Both clients speak the same API and return the same typed results; they differ only in how a request
is sent and how a backoff is slept. Everything else — building request bodies, parsing responses,
deciding whether a failed attempt may be retried — is written once, as plain functions below.

Retries are bounded and only where repeating the request cannot do harm:

* a request that never reached the server (connection refused, connect timeout, no free pooled
  connection) may always be sent again;
* a request that may have reached the server (read timeout, connection dropped mid-response,
  429/502/503/504) is sent again only when the call is idempotent. Inference calls (`act`,
  `act_batch`, `infer`) are: the server keeps no state per call, so answering twice changes
  nothing. `reload` is not.

Backoff is exponential with full jitter (a uniform draw in [0, min(cap, base·2^attempt)]), so many
homes that lost the server at the same moment do not come back in lockstep. An optional per-call
`deadline_seconds` caps the whole call, attempts and backoffs together: no attempt or backoff starts
past it, and each attempt's connect/read/write timeouts are trimmed to the time left. (httpx
timeouts are per phase, so only a server that trickles its answer byte by byte could overrun it.)
The battery controller uses it to bound each hourly decision.
"""

from __future__ import annotations

import asyncio
import math
import random
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import httpx
import numpy as np

DEFAULT_CONNECT_TIMEOUT_SECONDS = 2.0
DEFAULT_READ_TIMEOUT_SECONDS = 5.0
# Statuses that mean "not now" rather than "never": overload, gateway trouble, a draining pod.
RETRY_STATUSES = frozenset({429, 502, 503, 504})
# Cap on how much of an unparseable error body is quoted back in a ChorusError message.
_ERROR_BODY_PREVIEW_CHARS = 200

Observation = Sequence[float] | np.ndarray | Mapping[str, float]
T = TypeVar("T")


class ChorusError(Exception):
    """Everything that can go wrong talking to a Chorus server, as one exception.

    Attributes:
        status: HTTP status of the server's answer, or None when no answer came (transport failure).
        code: the server's machine-readable error code (`{"error": {"code": ...}}`), or for
            transport failures one of `timeout`, `connection_error`, `invalid_response`.
        message: the server's human-readable message, or what the transport reported.
    """

    def __init__(self, status: int | None, code: str, message: str) -> None:
        self.status = status
        self.code = code
        self.message = message
        where = f"HTTP {status}" if status is not None else "no response"
        super().__init__(f"{where} [{code}]: {message}")

    @property
    def is_server_error(self) -> bool:
        """True for 5xx answers: the server, not the request, is at fault."""
        return self.status is not None and self.status >= 500

    @property
    def is_transport_error(self) -> bool:
        """True when no HTTP answer came back at all (timeout, refused, dropped connection)."""
        return self.status is None


# --- typed results -------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelRef:
    """Which bundle answered: its name and version."""

    name: str
    version: str


@dataclass(frozen=True)
class MemberOutput:
    """One ensemble member's answer: its action `[D]` and, if stochastic, its σ `[D]` (pre-tanh)."""

    action: np.ndarray
    sigma: np.ndarray | None


@dataclass(frozen=True)
class ActResult:
    """The answer of `POST /v1/models/{name}/act`.

    Attributes:
        action: aggregated action `[D]`, in action units.
        strategy: the aggregation strategy the server applied.
        model: the bundle that answered.
        action_std: D^a, the members' action standard deviation per action dimension `[D]`.
        sigma_cv: D^σ, the coefficient of variation of the members' σ `[D]`; None for
            deterministic members.
        weights: member weights the strategy used `[N]`, when it has them.
        members: each member's own output, only when requested with `members=True`.
    """

    action: np.ndarray
    strategy: str
    model: ModelRef
    action_std: np.ndarray
    sigma_cv: np.ndarray | None
    weights: np.ndarray | None = None
    members: tuple[MemberOutput, ...] | None = None


@dataclass(frozen=True)
class BatchActResult:
    """The answer of `POST /v1/models/{name}/act/batch`: `ActResult` fields with a batch axis.

    Attributes:
        actions: `[B, D]`.
        action_std: `[B, D]`.
        sigma_cv: `[B, D]`, or None for deterministic members.
        weights: `[B, N]`, when the strategy has them.
        members: per row, each member's output, only when requested.
    """

    actions: np.ndarray
    strategy: str
    model: ModelRef
    action_std: np.ndarray
    sigma_cv: np.ndarray | None
    weights: np.ndarray | None = None
    members: tuple[tuple[MemberOutput, ...], ...] | None = None

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def row(self, index: int) -> ActResult:
        """Return row `index` as a single-observation `ActResult`."""
        return ActResult(
            action=self.actions[index],
            strategy=self.strategy,
            model=self.model,
            action_std=self.action_std[index],
            sigma_cv=None if self.sigma_cv is None else self.sigma_cv[index],
            weights=None if self.weights is None else self.weights[index],
            members=None if self.members is None else self.members[index],
        )


@dataclass(frozen=True)
class ModelSummary:
    """One entry of `GET /v1/models`."""

    name: str
    version: str


@dataclass(frozen=True)
class ModelInfo:
    """`GET /v1/models/{name}`: the bundle's manifest and the strategies it supports.

    Attributes:
        observation_names: the observation vector's entries, in order (an `act` mapping uses them).
        action_low, action_high: action bounds `[D]`.
        members: number of ensemble members.
        manifest: the full manifest as the server sent it.
    """

    name: str
    version: str
    observation_names: tuple[str, ...]
    action_names: tuple[str, ...]
    action_low: np.ndarray
    action_high: np.ndarray
    members: int
    default_strategy: str
    strategies: tuple[str, ...]
    manifest: Mapping[str, Any] = field(repr=False)


@dataclass(frozen=True)
class InferResult:
    """The answer of OIP v2 `POST /v2/models/{name}/infer`: output tensors in their shapes."""

    model_name: str
    model_version: str | None
    outputs: Mapping[str, np.ndarray]

    @property
    def action(self) -> np.ndarray:
        """Aggregated actions `[B, D]`."""
        return self.outputs["action"]

    @property
    def action_std(self) -> np.ndarray | None:
        """D^a per row and action dimension `[B, D]`, when the server sent it."""
        return self.outputs.get("action_std")

    @property
    def sigma_cv(self) -> np.ndarray | None:
        """D^σ per row and action dimension `[B, D]`, when the server sent it."""
        return self.outputs.get("sigma_cv")


# --- retry policy --------------------------------------------------------------------------------


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how patiently a failed call is tried again.

    Attributes:
        max_attempts: total attempts per call, the first included (1 = never retry).
        backoff_initial_seconds: cap of the first backoff draw.
        backoff_max_seconds: no backoff draw exceeds this, however many attempts came before.
        retry_statuses: HTTP statuses worth another attempt (idempotent calls only).
    """

    max_attempts: int = 3
    backoff_initial_seconds: float = 0.05
    backoff_max_seconds: float = 2.0
    retry_statuses: frozenset[int] = RETRY_STATUSES

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {self.max_attempts}")
        if not 0 <= self.backoff_initial_seconds <= self.backoff_max_seconds:
            raise ValueError("need 0 <= backoff_initial_seconds <= backoff_max_seconds")

    def backoff_seconds(self, attempt: int, rng: random.Random) -> float:
        """Full-jitter exponential backoff before attempt `attempt + 1` (counted from 0)."""
        cap = min(self.backoff_max_seconds, self.backoff_initial_seconds * 2.0**attempt)
        return rng.uniform(0.0, cap)


NO_RETRY = RetryPolicy(max_attempts=1)


@dataclass(frozen=True)
class _Request(Generic[T]):
    """One API call, independent of sync/async: what to send and how to read the answer."""

    method: str
    path: str
    parse: Callable[[Any], T]
    body: Any = None
    idempotent: bool = True
    headers: Mapping[str, str] | None = None


class _Attempts:
    """Book-keeping for one call: per-attempt timeouts inside the deadline, backoff choice."""

    def __init__(
        self,
        policy: RetryPolicy,
        timeout: httpx.Timeout,
        deadline_seconds: float | None,
        rng: random.Random,
    ) -> None:
        self._policy = policy
        self._timeout = timeout
        self._rng = rng
        self._expires = None if deadline_seconds is None else time.monotonic() + deadline_seconds
        self.attempt = 0

    def _remaining_seconds(self) -> float:
        return math.inf if self._expires is None else self._expires - time.monotonic()

    def next_timeout(self) -> httpx.Timeout:
        """Timeouts for the next attempt, each trimmed to what is left of the deadline."""
        remaining = self._remaining_seconds()
        if remaining <= 0:
            raise ChorusError(None, "timeout", "call deadline passed before the request was sent")
        if math.isinf(remaining):
            return self._timeout

        def trim(value: float | None) -> float:
            return remaining if value is None else min(value, remaining)

        return httpx.Timeout(
            connect=trim(self._timeout.connect),
            read=trim(self._timeout.read),
            write=trim(self._timeout.write),
            pool=trim(self._timeout.pool),
        )

    def backoff_or_raise(self, error: ChorusError, *, retry_safe: bool) -> float:
        """Seconds to sleep before trying again, or raise `error` when the call must give up."""
        self.attempt += 1
        if not retry_safe or self.attempt >= self._policy.max_attempts:
            raise error
        delay = self._policy.backoff_seconds(self.attempt - 1, self._rng)
        if delay >= self._remaining_seconds():
            raise error
        return delay


def _transport_failure(exc: httpx.TransportError, idempotent: bool) -> tuple[ChorusError, bool]:
    """Translate an httpx transport exception; the flag says whether another attempt is safe."""
    # Connect-phase failures mean the server never saw the request: safe to resend anything.
    undelivered = isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout | httpx.PoolTimeout)
    code = "timeout" if isinstance(exc, httpx.TimeoutException) else "connection_error"
    message = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return ChorusError(None, code, message), undelivered or idempotent


def _error_from_response(response: httpx.Response) -> ChorusError:
    """Build a ChorusError from a 4xx/5xx answer, reading the server's `{"error": {...}}` body."""
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and isinstance(body.get("error"), dict):
        error = body["error"]
        return ChorusError(
            response.status_code, str(error.get("code", "error")), str(error.get("message", ""))
        )
    code = f"http_{response.status_code}"
    if isinstance(body, dict) and "detail" in body:  # a framework default, should one slip through
        return ChorusError(response.status_code, code, str(body["detail"]))
    return ChorusError(response.status_code, code, response.text[:_ERROR_BODY_PREVIEW_CHARS])


def _decode(response: httpx.Response, request: _Request[T]) -> T:
    """Parse a 2xx answer with the request's parser; a malformed body becomes `invalid_response`."""
    try:
        return request.parse(response.json())
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise ChorusError(
            response.status_code, "invalid_response", f"{request.path}: {type(exc).__name__}: {exc}"
        ) from exc


# --- request bodies ------------------------------------------------------------------------------


def _finite_vector(values: Sequence[float] | np.ndarray, what: str) -> list[float]:
    """Return `values` as a JSON-ready list, refusing NaN/inf locally (JSON cannot carry them)."""
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(f"{what} must be one-dimensional, got shape {array.shape}")
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        raise ValueError(f"{what} has a non-finite value at index {int(bad[0])}: {array[bad[0]]}")
    return [float(x) for x in array]


def _observation_json(observation: Observation) -> list[float] | dict[str, float]:
    if isinstance(observation, Mapping):
        values = _finite_vector(list(observation.values()), "observation")
        return dict(zip(observation.keys(), values, strict=True))
    return _finite_vector(observation, "observation")


def _observations_json(observations: Sequence[Sequence[float]] | np.ndarray) -> list[list[float]]:
    matrix = np.asarray(observations, dtype=np.float64)
    if matrix.ndim != 2:
        raise ValueError(f"observations must be [batch, obs_dim], got shape {matrix.shape}")
    return [_finite_vector(row, f"observations[{i}]") for i, row in enumerate(matrix)]


def _act_body(
    strategy: str | None, params: Mapping[str, Any] | None, members: bool
) -> dict[str, Any]:
    body: dict[str, Any] = {"members": members}
    if strategy is not None:
        body["strategy"] = strategy
    if params is not None:
        body["params"] = dict(params)
    return body


def _infer_body(
    observations: np.ndarray, strategy: str | None, params: Mapping[str, Any] | None
) -> dict[str, Any]:
    rows = _observations_json(observations)
    parameters: dict[str, Any] = dict(params or {})
    if strategy is not None:
        parameters["strategy"] = strategy
    tensor = {
        "name": "observation",
        "shape": [len(rows), len(rows[0]) if rows else 0],
        "datatype": "FP32",
        "data": [x for row in rows for x in row],
    }
    body: dict[str, Any] = {"inputs": [tensor]}
    if parameters:
        body["parameters"] = parameters
    return body


# --- response parsers ----------------------------------------------------------------------------


def _array(value: Any) -> np.ndarray:
    return np.asarray(value, dtype=np.float64)


def _optional_array(value: Any) -> np.ndarray | None:
    return None if value is None else _array(value)


def _model_ref(body: Mapping[str, Any]) -> ModelRef:
    model = body["model"]
    return ModelRef(name=str(model["name"]), version=str(model["version"]))


def _members(value: Any) -> tuple[MemberOutput, ...] | None:
    if value is None:
        return None
    return tuple(MemberOutput(_array(m["action"]), _optional_array(m.get("sigma"))) for m in value)


def _parse_act(body: Mapping[str, Any]) -> ActResult:
    diversity = body["diversity"]
    return ActResult(
        action=_array(body["action"]),
        strategy=str(body["strategy"]),
        model=_model_ref(body),
        action_std=_array(diversity["action_std"]),
        sigma_cv=_optional_array(diversity.get("sigma_cv")),
        weights=_optional_array(body.get("weights")),
        members=_members(body.get("members")),
    )


def _parse_batch(body: Mapping[str, Any]) -> BatchActResult:
    diversity = body["diversity"]
    members = body.get("members")
    return BatchActResult(
        actions=_array(body["actions"]),
        strategy=str(body["strategy"]),
        model=_model_ref(body),
        action_std=_array(diversity["action_std"]),
        sigma_cv=_optional_array(diversity.get("sigma_cv")),
        weights=_optional_array(body.get("weights")),
        members=None if members is None else tuple(_members(row) or () for row in members),
    )


def _parse_models(body: Any) -> tuple[ModelSummary, ...]:
    entries = body["models"] if isinstance(body, Mapping) else body
    return tuple(ModelSummary(str(m["name"]), str(m["version"])) for m in entries)


def _parse_model(body: Mapping[str, Any]) -> ModelInfo:
    manifest = body.get("manifest", body)
    action = manifest["action"]
    return ModelInfo(
        name=str(manifest["name"]),
        version=str(manifest["version"]),
        observation_names=tuple(manifest["observation"]["names"]),
        action_names=tuple(action["names"]),
        action_low=_array(action["low"]),
        action_high=_array(action["high"]),
        members=len(manifest["members"]),
        default_strategy=str(manifest["default_strategy"]),
        strategies=tuple(body.get("strategies", ())),
        manifest=manifest,
    )


def _parse_infer(body: Mapping[str, Any]) -> InferResult:
    outputs = {
        str(t["name"]): _array(t["data"]).reshape([int(n) for n in t["shape"]])
        for t in body["outputs"]
    }
    version = body.get("model_version")
    return InferResult(str(body["model_name"]), None if version is None else str(version), outputs)


def _parse_ignore(body: Any) -> Any:
    return body


# --- the clients ---------------------------------------------------------------------------------


class _ClientBase:
    """Configuration shared by the sync and async clients, and the request catalogue."""

    def __init__(
        self,
        base_url: str,
        *,
        api_key: str | None,
        connect_timeout_seconds: float,
        read_timeout_seconds: float,
        retry: RetryPolicy,
        seed: int | None,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.retry = retry
        self._timeout = httpx.Timeout(read_timeout_seconds, connect=connect_timeout_seconds)
        self._headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._rng = random.Random(seed)

    def _attempts(self, deadline_seconds: float | None) -> _Attempts:
        return _Attempts(self.retry, self._timeout, deadline_seconds, self._rng)

    @staticmethod
    def _act_request(
        model: str,
        observation: Observation,
        strategy: str | None,
        params: Mapping[str, Any] | None,
        members: bool,
    ) -> _Request[ActResult]:
        body = {
            "observation": _observation_json(observation),
            **_act_body(strategy, params, members),
        }
        return _Request("POST", f"/v1/models/{model}/act", _parse_act, body)

    @staticmethod
    def _batch_request(
        model: str,
        observations: Sequence[Sequence[float]] | np.ndarray,
        strategy: str | None,
        params: Mapping[str, Any] | None,
        members: bool,
    ) -> _Request[BatchActResult]:
        body = {
            "observations": _observations_json(observations),
            **_act_body(strategy, params, members),
        }
        return _Request("POST", f"/v1/models/{model}/act/batch", _parse_batch, body)

    @staticmethod
    def _infer_request(
        model: str,
        observations: Sequence[Sequence[float]] | np.ndarray,
        strategy: str | None,
        params: Mapping[str, Any] | None,
    ) -> _Request[InferResult]:
        body = _infer_body(np.asarray(observations), strategy, params)
        return _Request("POST", f"/v2/models/{model}/infer", _parse_infer, body)

    @staticmethod
    def _reload_request(name: str, admin_key: str) -> _Request[Any]:
        headers = {"Authorization": f"Bearer {admin_key}"}
        path = f"/v1/models/{name}/reload"
        return _Request("POST", path, _parse_ignore, idempotent=False, headers=headers)


class ChorusClient(_ClientBase):
    """Synchronous client for a Chorus server. Thread-safe (one httpx connection pool); close it.

    Args:
        base_url: e.g. `http://127.0.0.1:8000`.
        api_key: sent as `Authorization: Bearer <key>` when the server sets `CHORUS_API_KEYS`.
        connect_timeout_seconds: limit for establishing a TCP connection.
        read_timeout_seconds: limit between bytes of the answer (and for writing / pool waits).
        retry: retry policy; `NO_RETRY` to fail on the first error.
        seed: seeds the backoff jitter, for reproducible tests.
        transport: optional httpx transport (e.g. with connection limits).
    """

    def __init__(
        self,
        base_url: str,
        *,
        api_key: str | None = None,
        connect_timeout_seconds: float = DEFAULT_CONNECT_TIMEOUT_SECONDS,
        read_timeout_seconds: float = DEFAULT_READ_TIMEOUT_SECONDS,
        retry: RetryPolicy | None = None,
        seed: int | None = None,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        super().__init__(
            base_url,
            api_key=api_key,
            connect_timeout_seconds=connect_timeout_seconds,
            read_timeout_seconds=read_timeout_seconds,
            retry=retry or RetryPolicy(),
            seed=seed,
        )
        self._http = httpx.Client(
            base_url=self.base_url,
            headers=self._headers,
            timeout=self._timeout,
            transport=transport,
        )

    def __enter__(self) -> ChorusClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def _call(self, request: _Request[T], deadline_seconds: float | None = None) -> T:
        attempts = self._attempts(deadline_seconds)
        while True:
            try:
                response = self._http.request(
                    request.method,
                    request.path,
                    json=request.body,
                    headers=request.headers,
                    timeout=attempts.next_timeout(),
                )
            except httpx.TransportError as exc:
                error, retry_safe = _transport_failure(exc, request.idempotent)
                time.sleep(attempts.backoff_or_raise(error, retry_safe=retry_safe))
                continue
            if response.is_success:
                return _decode(response, request)
            error = _error_from_response(response)
            retry_safe = request.idempotent and response.status_code in self.retry.retry_statuses
            time.sleep(attempts.backoff_or_raise(error, retry_safe=retry_safe))

    def act(
        self,
        model: str,
        observation: Observation,
        *,
        strategy: str | None = None,
        params: Mapping[str, Any] | None = None,
        members: bool = False,
        deadline_seconds: float | None = None,
    ) -> ActResult:
        """Ask bundle `model` for the action for one observation (vector or name → value map).

        Raises:
            ChorusError: the server refused (4xx/5xx) or could not be reached within the retries.
            ValueError: the observation is not a finite vector (caught before sending).
        """
        request = self._act_request(model, observation, strategy, params, members)
        return self._call(request, deadline_seconds)

    def act_batch(
        self,
        model: str,
        observations: Sequence[Sequence[float]] | np.ndarray,
        *,
        strategy: str | None = None,
        params: Mapping[str, Any] | None = None,
        members: bool = False,
        deadline_seconds: float | None = None,
    ) -> BatchActResult:
        """Ask for actions for many observations `[B, obs_dim]` in one call (raises like `act`)."""
        request = self._batch_request(model, observations, strategy, params, members)
        return self._call(request, deadline_seconds)

    def infer(
        self,
        model: str,
        observations: Sequence[Sequence[float]] | np.ndarray,
        *,
        strategy: str | None = None,
        params: Mapping[str, Any] | None = None,
        deadline_seconds: float | None = None,
    ) -> InferResult:
        """OIP v2 (KServe) inference on `[B, obs_dim]` observations (raises like `act`)."""
        request = self._infer_request(model, observations, strategy, params)
        return self._call(request, deadline_seconds)

    def models(self) -> tuple[ModelSummary, ...]:
        """List the loaded bundles."""
        return self._call(_Request("GET", "/v1/models", _parse_models))

    def model(self, name: str) -> ModelInfo:
        """Return bundle `name`'s manifest and supported strategies."""
        return self._call(_Request("GET", f"/v1/models/{name}", _parse_model))

    def reload(self, name: str, admin_key: str) -> Any:
        """Ask the server to reload bundle `name` (admin key); not retried once it may arrive."""
        return self._call(self._reload_request(name, admin_key))

    def ready(self) -> bool:
        """True when `/readyz` says every configured bundle is loaded; False otherwise."""
        try:
            return self._http.get("/readyz", timeout=self._timeout).status_code == 200
        except httpx.TransportError:
            return False


class AsyncChorusClient(_ClientBase):
    """Asynchronous twin of `ChorusClient` (same arguments, same results, `await` every call)."""

    def __init__(
        self,
        base_url: str,
        *,
        api_key: str | None = None,
        connect_timeout_seconds: float = DEFAULT_CONNECT_TIMEOUT_SECONDS,
        read_timeout_seconds: float = DEFAULT_READ_TIMEOUT_SECONDS,
        retry: RetryPolicy | None = None,
        seed: int | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        super().__init__(
            base_url,
            api_key=api_key,
            connect_timeout_seconds=connect_timeout_seconds,
            read_timeout_seconds=read_timeout_seconds,
            retry=retry or RetryPolicy(),
            seed=seed,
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

    async def _call(self, request: _Request[T], deadline_seconds: float | None = None) -> T:
        attempts = self._attempts(deadline_seconds)
        while True:
            try:
                response = await self._http.request(
                    request.method,
                    request.path,
                    json=request.body,
                    headers=request.headers,
                    timeout=attempts.next_timeout(),
                )
            except httpx.TransportError as exc:
                error, retry_safe = _transport_failure(exc, request.idempotent)
                await asyncio.sleep(attempts.backoff_or_raise(error, retry_safe=retry_safe))
                continue
            if response.is_success:
                return _decode(response, request)
            error = _error_from_response(response)
            retry_safe = request.idempotent and response.status_code in self.retry.retry_statuses
            await asyncio.sleep(attempts.backoff_or_raise(error, retry_safe=retry_safe))

    async def act(
        self,
        model: str,
        observation: Observation,
        *,
        strategy: str | None = None,
        params: Mapping[str, Any] | None = None,
        members: bool = False,
        deadline_seconds: float | None = None,
    ) -> ActResult:
        """See `ChorusClient.act`."""
        request = self._act_request(model, observation, strategy, params, members)
        return await self._call(request, deadline_seconds)

    async def act_batch(
        self,
        model: str,
        observations: Sequence[Sequence[float]] | np.ndarray,
        *,
        strategy: str | None = None,
        params: Mapping[str, Any] | None = None,
        members: bool = False,
        deadline_seconds: float | None = None,
    ) -> BatchActResult:
        """See `ChorusClient.act_batch`."""
        request = self._batch_request(model, observations, strategy, params, members)
        return await self._call(request, deadline_seconds)

    async def infer(
        self,
        model: str,
        observations: Sequence[Sequence[float]] | np.ndarray,
        *,
        strategy: str | None = None,
        params: Mapping[str, Any] | None = None,
        deadline_seconds: float | None = None,
    ) -> InferResult:
        """See `ChorusClient.infer`."""
        request = self._infer_request(model, observations, strategy, params)
        return await self._call(request, deadline_seconds)

    async def models(self) -> tuple[ModelSummary, ...]:
        """See `ChorusClient.models`."""
        return await self._call(_Request("GET", "/v1/models", _parse_models))

    async def model(self, name: str) -> ModelInfo:
        """See `ChorusClient.model`."""
        return await self._call(_Request("GET", f"/v1/models/{name}", _parse_model))

    async def reload(self, name: str, admin_key: str) -> Any:
        """See `ChorusClient.reload`."""
        return await self._call(self._reload_request(name, admin_key))

    async def ready(self) -> bool:
        """See `ChorusClient.ready`."""
        try:
            return (await self._http.get("/readyz", timeout=self._timeout)).status_code == 200
        except httpx.TransportError:
            return False
