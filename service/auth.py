"""Bearer-key checks for inference and admin routes (design §3).

* ``CHORUS_API_KEYS`` set → ``/v1`` and ``/v2`` inference calls need ``Authorization: Bearer <key>``
  with an API or admin key. Unset → inference is open.
* Admin calls (reload) always need a key from ``CHORUS_ADMIN_KEYS``; with none configured they are
  refused.
* No or malformed credentials, or an unknown key → 401 (with ``WWW-Authenticate``); a valid key
  without the needed privilege, or admin calls disabled → 403.

Keys are compared as sha256 digests with :func:`hmac.compare_digest` against every configured key,
so neither the key's length nor which key matched shows in the timing. Keys are never logged.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Iterable

from fastapi import Request
from pydantic import SecretStr

from service.errors import FORBIDDEN, UNAUTHORIZED, ServiceError

_BEARER_PREFIX = "bearer "
_CHALLENGE = {"WWW-Authenticate": 'Bearer realm="chorus"'}


class KeyRing:
    """A set of secret keys that can only be asked "is this one of them?" in constant time."""

    def __init__(self, keys: Iterable[SecretStr]) -> None:
        self._digests = tuple(_digest(k.get_secret_value()) for k in keys)

    def __bool__(self) -> bool:
        return bool(self._digests)

    def __contains__(self, candidate: object) -> bool:
        if not isinstance(candidate, str):
            return False
        probe = _digest(candidate)
        matched = False
        for digest in self._digests:  # no early exit: every key is compared
            matched |= hmac.compare_digest(probe, digest)
        return matched


class Authenticator:
    """The configured key rings and the two checks the routers depend on."""

    def __init__(self, api_keys: Iterable[SecretStr], admin_keys: Iterable[SecretStr]) -> None:
        self.api_keys = KeyRing(api_keys)
        self.admin_keys = KeyRing(admin_keys)

    @property
    def inference_needs_key(self) -> bool:
        """Whether inference calls must carry a key (``CHORUS_API_KEYS`` is set)."""
        return bool(self.api_keys)

    def check_inference(self, authorization: str | None) -> None:
        """Allow an inference call, or raise 401."""
        if not self.api_keys:
            return
        key = _bearer(authorization)
        if key not in self.api_keys and key not in self.admin_keys:
            raise ServiceError(401, UNAUTHORIZED, "invalid API key", headers=_CHALLENGE)

    def check_admin(self, authorization: str | None) -> None:
        """Allow an admin call, or raise 401 / 403."""
        key = _bearer(authorization)
        if not self.admin_keys:
            raise ServiceError(
                403, FORBIDDEN, "admin calls are disabled: CHORUS_ADMIN_KEYS is empty"
            )
        if key in self.admin_keys:
            return
        if key in self.api_keys:
            raise ServiceError(
                403, FORBIDDEN, "this key may call inference but not admin endpoints"
            )
        raise ServiceError(401, UNAUTHORIZED, "invalid admin key", headers=_CHALLENGE)


def _bearer(authorization: str | None) -> str:
    """The key of an ``Authorization: Bearer <key>`` header, or 401."""
    if authorization is None:
        raise ServiceError(
            401, UNAUTHORIZED, "missing Authorization: Bearer <key> header", headers=_CHALLENGE
        )
    if not authorization.lower().startswith(_BEARER_PREFIX) or not authorization[7:].strip():
        raise ServiceError(
            401, UNAUTHORIZED, "Authorization header must be 'Bearer <key>'", headers=_CHALLENGE
        )
    return authorization[len(_BEARER_PREFIX) :].strip()


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode()).digest()


def _authenticator(request: Request) -> Authenticator:
    authenticator: Authenticator = request.app.state.authenticator
    return authenticator


async def require_inference_key(request: Request) -> None:
    """FastAPI dependency for inference routes."""
    _authenticator(request).check_inference(request.headers.get("authorization"))


async def require_admin_key(request: Request) -> None:
    """FastAPI dependency for admin routes."""
    _authenticator(request).check_admin(request.headers.get("authorization"))
