"""The retry driver: one call's attempts, backoffs and deadline, written once for both clients.

`attempts(...)` is a generator that does no I/O (the "sans-I/O" pattern): it yields `Send` (make
one attempt with these timeouts, send me its `Reply` or the `ChorusError` it failed with) and
`Sleep` (back off this long, send me None), and returns the decoded result or raises the error
that ends the call. `ChorusClient` drives it with blocking calls and `time.sleep`,
`AsyncChorusClient` with `await` and `asyncio.sleep`; neither has any retry logic of its own.

Retries are bounded and only where repeating the request cannot do harm:

* a request that never reached the server (connection refused, connect timeout, no free pooled
  connection) may always be sent again;
* a request that may have reached the server (read timeout, connection dropped mid-response,
  429/502/503/504) is sent again only when the call is idempotent. Inference calls are: the
  server keeps no state per call, so answering twice changes nothing. `reload` is not.

Backoff is exponential with full jitter (a uniform draw in [0, min(cap, base·2^attempt)]), so many
homes that lost the server at the same moment do not come back in lockstep. A server's
`Retry-After` (delta-seconds or an HTTP-date, `clients.wire.retry_after_seconds`) is a floor on
the wait; one longer than `max_retry_after_seconds` (or than what is
left of the deadline) ends the call at once, with the error carrying it.

The per-call deadline caps the whole call, attempts and backoffs together: no attempt or backoff
starts past it, each attempt's timeouts are trimmed to the time left, and `Send.expires_at` tells
the transport when to abandon an answer that is still arriving (a server trickling bytes would
otherwise reset httpx's per-read timeout forever).
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Generator
from dataclasses import dataclass
from typing import TypeVar

import httpx

from clients.errors import (
    CONNECTION_ERROR,
    TIMEOUT,
    ChorusError,
    ChorusTimeoutError,
    InvalidResponseError,
    UnavailableError,
)
from clients.wire import Reply, Request, decode, error_from_reply

T = TypeVar("T")

RETRY_STATUSES = frozenset({429, 502, 503, 504})
"""Statuses that mean "not now" rather than "never": overload, gateway trouble, a draining pod."""


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how patiently a failed call is tried again.

    Attributes:
        max_attempts: total attempts per call, the first included (1 = never retry).
        backoff_initial_seconds: cap of the first backoff draw.
        backoff_max_seconds: no backoff draw exceeds this, however many attempts came before.
        max_retry_after_seconds: the longest server `Retry-After` still waited for.
        retry_statuses: HTTP statuses worth another attempt (idempotent calls only).
    """

    max_attempts: int = 3
    backoff_initial_seconds: float = 0.05
    backoff_max_seconds: float = 2.0
    max_retry_after_seconds: float = 10.0
    retry_statuses: frozenset[int] = RETRY_STATUSES

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {self.max_attempts}")
        if not 0 <= self.backoff_initial_seconds <= self.backoff_max_seconds < math.inf:
            raise ValueError("need 0 <= backoff_initial_seconds <= backoff_max_seconds, finite")
        # `not 0 <= x < inf` also refuses NaN, which every comparison would let through.
        if not 0 <= self.max_retry_after_seconds < math.inf:
            raise ValueError(
                f"max_retry_after_seconds must be finite and >= 0, got "
                f"{self.max_retry_after_seconds}"
            )

    def backoff_seconds(self, attempt: int, rng: random.Random) -> float:
        """Full-jitter exponential backoff before attempt `attempt + 1` (counted from 0)."""
        cap = min(self.backoff_max_seconds, self.backoff_initial_seconds * 2.0**attempt)
        return rng.uniform(0.0, cap)


NO_RETRY = RetryPolicy(max_attempts=1)


@dataclass(frozen=True)
class Send:
    """Make one attempt with `timeout`; abandon an answer still arriving at `expires_at`."""

    timeout: httpx.Timeout
    expires_at: float | None
    """`time.monotonic()` value of the call's deadline; None: no deadline."""


@dataclass(frozen=True)
class Sleep:
    """Back off for `seconds` before the next attempt."""

    seconds: float


Step = Send | Sleep
Outcome = Reply | ChorusError | None


def transport_error(exc: httpx.TransportError, request_id: str) -> ChorusError:
    """The typed error of an httpx transport failure (no HTTP answer came)."""
    message = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    error: ChorusError
    if isinstance(exc, httpx.TimeoutException):
        error = ChorusTimeoutError(None, TIMEOUT, message, request_id=request_id)
    else:
        error = UnavailableError(None, CONNECTION_ERROR, message, request_id=request_id)
    error.__cause__ = exc  # `attempts` reads it to tell an undelivered request from a lost answer
    return error


def late_answer_error(request_id: str | None) -> ChorusError:
    """The answer was still arriving when the call's deadline passed."""
    return ChorusTimeoutError(
        None, TIMEOUT, "call deadline passed while the answer was arriving", request_id=request_id
    )


def _undelivered(error: ChorusError) -> bool:
    """True when the request cannot have reached the server (safe to resend anything)."""
    cause = error.__cause__
    return isinstance(cause, httpx.ConnectError | httpx.ConnectTimeout | httpx.PoolTimeout)


def attempts(
    request: Request[T],
    *,
    policy: RetryPolicy,
    timeout: httpx.Timeout,
    deadline_seconds: float | None,
    rng: random.Random,
    request_id: str,
) -> Generator[Step, Outcome, T]:
    """Drive one call: yield `Send`/`Sleep` steps, return the decoded result or raise its error."""
    expires_at = None if deadline_seconds is None else time.monotonic() + deadline_seconds

    def remaining_seconds() -> float:
        return math.inf if expires_at is None else expires_at - time.monotonic()

    error: ChorusError | None = None
    for attempt in range(policy.max_attempts):
        remaining = remaining_seconds()
        if remaining <= 0:  # the last failure, when there was one, says more than "no time"
            message = "call deadline passed before the request was sent"
            raise error or ChorusTimeoutError(None, TIMEOUT, message, request_id=request_id)
        outcome = yield Send(_trimmed(timeout, remaining), expires_at)
        if isinstance(outcome, Reply) and outcome.is_success:
            return decode(outcome, request)
        if isinstance(outcome, Reply):
            error = error_from_reply(outcome)
            retry_safe = request.idempotent and outcome.status in policy.retry_statuses
        else:
            assert outcome is not None, "a Send step is answered with its Reply or ChorusError"
            error = outcome
            # An answer that arrived but is unusable (too large) would come back the same.
            retry_safe = not isinstance(error, InvalidResponseError) and (
                request.idempotent or _undelivered(error)
            )
        if not retry_safe or attempt + 1 >= policy.max_attempts:
            raise error
        delay = policy.backoff_seconds(attempt, rng)
        if error.retry_after_seconds is not None:
            if error.retry_after_seconds > policy.max_retry_after_seconds:
                raise error
            delay = max(delay, error.retry_after_seconds)
        if delay >= remaining_seconds():
            raise error
        yield Sleep(delay)
    raise AssertionError("unreachable: the last attempt returns or raises")


def _trimmed(timeout: httpx.Timeout, remaining_seconds: float) -> httpx.Timeout:
    """`timeout` with every phase cut to what is left of the deadline."""
    if math.isinf(remaining_seconds):
        return timeout

    def trim(value: float | None) -> float:
        return remaining_seconds if value is None else min(value, remaining_seconds)

    return httpx.Timeout(
        connect=trim(timeout.connect),
        read=trim(timeout.read),
        write=trim(timeout.write),
        pool=trim(timeout.pool),
    )
