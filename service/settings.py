"""Service configuration: one typed `Settings`, read from ``CHORUS_*`` environment variables.

Nothing reads the environment at import time; `create_app(settings)` receives a `Settings` object,
so tests and the CLI build their own.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, ValidationError, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from bundles.aggregation import STRATEGIES

LogLevel = Literal["critical", "error", "warning", "info", "debug"]

PRINTABLE_ASCII_MIN, PRINTABLE_ASCII_MAX = 0x20, 0x7E
"""The characters a bearer key may hold (space to tilde)."""


def embedded_model_dir() -> Path:
    """The model repository shipped inside the package (``service/models/``)."""
    return Path(str(files("service") / "models"))


class Settings(BaseSettings):
    """Everything the service can be told; environment variables are ``CHORUS_<FIELD>``."""

    model_config = SettingsConfigDict(env_prefix="CHORUS_", frozen=True, extra="ignore")

    model_dir: Path = Field(default_factory=embedded_model_dir)
    """Model repository: one sub-directory per bundle. Defaults to the embedded repository."""

    api_keys: Annotated[tuple[SecretStr, ...], NoDecode] = ()
    """Comma-separated bearer keys for ``/v1`` and ``/v2`` inference calls; unset or empty = open.
    A value naming no key (``,``) or a key outside printable ASCII is refused at start."""

    admin_keys: Annotated[tuple[SecretStr, ...], NoDecode] = ()
    """Comma-separated bearer keys for admin calls (reload); unset or empty = admin calls refused.
    Checked like ``api_keys``."""

    default_strategy: str | None = None
    """Strategy used when a request names none and the bundle supports it; unset = the bundle's
    own ``default_strategy``."""

    max_body_bytes: int = Field(default=1_048_576, gt=0)
    """Largest request body accepted; larger bodies get 413 before they are read."""

    max_batch: int = Field(default=4096, gt=0)
    """Most observations accepted in one batch or v2 inference request; more get 413."""

    watch: bool = False
    """Poll the model repository and hot-reload bundles whose files changed."""

    watch_interval_s: float = Field(default=2.0, gt=0)
    """Seconds between polls of the model repository when ``watch`` is on."""

    log_level: LogLevel = "info"
    """Level of the JSON logs on stderr."""

    access_log: bool = True
    """Log one JSON line per request (method, path, status, duration, request id)."""

    inference_threads: int = Field(default=1, ge=1)
    """onnxruntime intra-op threads per session; 1 suits one web worker per core."""

    native_telemetry: bool = False
    """FastAPI's built-in OpenTelemetry (traces, metrics and logs through the global providers).
    Off by default: it adds a layer and a provider check to every request (about 15 µs of CPU per
    `/act`, research/serving). OpenTelemetry middleware added with `app.add_middleware` works
    either way."""

    max_header_bytes: int = Field(default=65_536, gt=0)
    """Largest request head (request line and headers) accepted; a longer one gets 431 and the
    connection is closed, before the HTTP parser buffers it. API keys and request ids need well
    under 1 KiB."""

    max_headers: int = Field(default=100, gt=0)
    """Most headers accepted in one request; more get 431."""

    request_timeout_s: float = Field(default=10.0, gt=0)
    """Seconds a client has to send a whole request, from the moment the server waits for it (the
    connection opened, or the previous response was sent); then 408 and the connection is closed,
    so idle or half-sent connections cannot hold the server's descriptors."""

    keep_alive_timeout_s: int = Field(default=5, gt=0)
    """Seconds an idle keep-alive connection stays open after a response."""

    @field_validator("api_keys", "admin_keys", mode="before")
    @classmethod
    def _split_keys(cls, value: object) -> object:
        # The environment gives "k1,k2"; Python callers may pass a list or tuple. Blank entries
        # between keys are dropped, but a value that is set and names no key at all (",", " , ")
        # is a mistake that must not leave the server open: it is refused.
        if isinstance(value, str):
            keys = tuple(k.strip() for k in value.split(",") if k.strip())
            if value and not keys:
                raise ValueError(
                    f"{value!r} names no key (comma-separated keys; leave it unset or empty "
                    "for none)"
                )
            return keys
        return value

    @field_validator("api_keys", "admin_keys")
    @classmethod
    def _usable_keys(cls, keys: tuple[SecretStr, ...]) -> tuple[SecretStr, ...]:
        # A key that cannot travel in an `Authorization` header could never match: HTTP header
        # values are Latin-1 bytes and clients send ASCII. Which key is at fault is said by
        # position, never by value.
        for position, key in enumerate(keys, start=1):
            secret = key.get_secret_value()
            if not secret.strip():
                raise ValueError(f"key {position} is blank")
            if not all(PRINTABLE_ASCII_MIN <= ord(char) <= PRINTABLE_ASCII_MAX for char in secret):
                raise ValueError(
                    f"key {position} has a character outside printable ASCII, which no client "
                    "can send in an Authorization header"
                )
        return keys

    @field_validator("default_strategy")
    @classmethod
    def _known_strategy(cls, value: str | None) -> str | None:
        if value is not None and value not in STRATEGIES:
            raise ValueError(f"unknown strategy {value!r}; expected one of {', '.join(STRATEGIES)}")
        return value


def describe_invalid(exc: ValidationError) -> str:
    """One line naming each bad ``CHORUS_*`` variable and what is wrong, never its value.

    Pydantic's own text repeats the input, which for the key variables is the secret itself.
    """
    problems = []
    for error in exc.errors(include_input=False, include_url=False):
        field = str(error["loc"][0]) if error["loc"] else ""
        name = f"CHORUS_{field.upper()}" if field else "settings"
        problems.append(f"{name}: {error['msg']}")
    return "; ".join(problems)
