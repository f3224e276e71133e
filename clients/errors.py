"""What can go wrong talking to a Chorus server: one base error, one subclass per kind of failure.

| class                  | when                                                      | status      |
|------------------------|-----------------------------------------------------------|-------------|
| `AuthError`            | the key is missing, wrong, or not allowed here            | 401, 403    |
| `NotFoundError`        | no such model or route                                    | 404         |
| `BadRequestError`      | the server refused the request as sent (fix the request)  | other 4xx   |
| `UnavailableError`     | overloaded, failing or unreachable (try again later)      | 429, 5xx, — |
| `ChorusTimeoutError`   | no complete answer in time (a kind of `UnavailableError`) | —           |
| `InvalidResponseError` | a 2xx answer that is malformed, non-finite or mis-shaped, | 2xx         |
|                        | or names another model than the one asked                 |             |
| `ResponseTooLargeError`| an answer longer than the client's `max_response_bytes`   | any         |
|                        | (a kind of `InvalidResponseError`)                        |             |

Catch `ChorusError` for all of them. Every error carries the `request_id` of the call: the one the
server echoed in `x-request-id`, or, when no answer came, the one the client sent — so a failure in
a home's log can be found in the server's access log.
"""

from __future__ import annotations

TIMEOUT = "timeout"
CONNECTION_ERROR = "connection_error"
INVALID_RESPONSE = "invalid_response"
WRONG_MODEL = "wrong_model"
RESPONSE_TOO_LARGE = "response_too_large"


class ChorusError(Exception):
    """Base of every client failure (see the module table for the subclasses).

    Attributes:
        status: HTTP status of the server's answer, or None when no answer came.
        code: the server's machine-readable error code (`{"error": {"code": ...}}`), or for
            failures without an error body one of `timeout`, `connection_error`,
            `invalid_response`, `wrong_model`, `response_too_large`, `http_<status>`.
        message: the server's human-readable message, or what the transport reported.
        request_id: the call's request id (the server's `x-request-id`, else the one sent).
        retry_after_seconds: the server's `Retry-After`, when it sent one.
    """

    def __init__(
        self,
        status: int | None,
        code: str,
        message: str,
        *,
        request_id: str | None = None,
        retry_after_seconds: float | None = None,
    ) -> None:
        self.status = status
        self.code = code
        self.message = message
        self.request_id = request_id
        self.retry_after_seconds = retry_after_seconds
        where = f"HTTP {status}" if status is not None else "no response"
        tag = f" (request {request_id})" if request_id else ""
        super().__init__(f"{where} [{code}]: {message}{tag}")

    @property
    def is_server_error(self) -> bool:
        """True for 5xx answers: the server, not the request, is at fault."""
        return self.status is not None and self.status >= 500

    @property
    def is_transport_error(self) -> bool:
        """True when no HTTP answer came back at all (timeout, refused, dropped connection)."""
        return self.status is None


class AuthError(ChorusError):
    """401/403: the API key is missing or wrong, or lacks the right (e.g. admin) for this call."""


class NotFoundError(ChorusError):
    """404: no model (or route) of that name on the server."""


class BadRequestError(ChorusError):
    """Any other 4xx: the request is wrong as sent (unknown strategy, bad params, too large)."""


class UnavailableError(ChorusError):
    """429, 5xx, or the server could not be reached / dropped the connection: try again later."""


class ChorusTimeoutError(UnavailableError):
    """No complete answer in time: a connect/read timeout, or the call's deadline passed."""


class InvalidResponseError(ChorusError):
    """A success status with a body that does not follow the API (malformed, non-finite, shape),
    or that answers for another model than the one asked (code `wrong_model`)."""


class ResponseTooLargeError(InvalidResponseError):
    """The answer's body is longer than the client's `max_response_bytes`: it was cut off while
    streaming, never buffered whole (a real answer is far smaller; an endless one is a broken or
    hostile server). Not retried: the same server would send the same again."""


def error_for_status(status: int) -> type[ChorusError]:
    """The error class for a non-2xx HTTP status."""
    if status in (401, 403):
        return AuthError
    if status == 404:
        return NotFoundError
    if status == 429 or status >= 500:
        return UnavailableError
    if 400 <= status < 500:
        return BadRequestError
    return InvalidResponseError  # 1xx/3xx where an answer was due: not the API
