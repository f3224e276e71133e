"""The wire formats of docs/design.md §3: request bodies out, typed results and errors in.

Pure functions of bytes and headers, shared by the sync and async clients. Parsing is strict,
because a controller acts on what comes back: a value that is not a JSON number (`"0.5"`, `true`),
a non-finite number, or an array of the wrong shape makes the whole answer an
`InvalidResponseError`, never a silently converted value.

v2 inference speaks the Open Inference Protocol's binary tensor data extension by default: the
observations go as raw little-endian float32 after a JSON header whose length is in the
`Inference-Header-Content-Length` header, and the outputs come back the same way (exact float32,
no decimal round trip, no per-number JSON parsing).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC
from email.utils import parsedate_to_datetime
from typing import Any, Generic, TypeVar

import numpy as np

from clients.errors import (
    INVALID_RESPONSE,
    WRONG_MODEL,
    ChorusError,
    InvalidResponseError,
    error_for_status,
)
from clients.results import (
    ActResult,
    BatchActResult,
    InferResult,
    MemberOutput,
    ModelInfo,
    ModelRef,
    ModelSummary,
    PlannerOutput,
)

T = TypeVar("T")
Observation = Sequence[float] | np.ndarray | Mapping[str, float]
Observations = Sequence[Sequence[float]] | np.ndarray
Context = Mapping[str, Any]
"""A request's ``context`` (design §3): ``import_prices``, optionally ``export_prices`` (per kWh,
the hour acted on first) and ``battery`` (``capacity_kwh``, ``charge_kw``, ...)."""
Contexts = Context | Sequence[Context]
"""A batch's ``context``: one for every row, or one per row."""
_PRICE_SERIES = ("import_prices", "export_prices")

REQUEST_ID_HEADER = "x-request-id"
ERROR_CODE_HEADER = "chorus-error-code"
"""The server's machine-readable error code, on every error answer (v1 and v2)."""
RETRY_AFTER_HEADER = "retry-after"
HEADER_LENGTH = "Inference-Header-Content-Length"
"""OIP binary tensor data extension: byte length of the JSON header that starts the body."""
JSON_MEDIA_TYPE = "application/json"
BINARY_MEDIA_TYPE = "application/octet-stream"
INPUT_NAME = "observation"
FP32_LITTLE_ENDIAN = np.dtype("<f4")
# Cap on how much of an unparseable error body is quoted back in an error message.
_ERROR_BODY_PREVIEW_CHARS = 200
# JSON numbers, and nothing else: bool is an int subclass, so types are compared exactly.
_NUMBER_TYPES = (int, float)


@dataclass(frozen=True)
class Reply:
    """A complete HTTP answer, as the transport read it."""

    status: int
    headers: Mapping[str, str]
    content: bytes
    request_id: str | None

    @property
    def is_success(self) -> bool:
        """True for 2xx."""
        return 200 <= self.status < 300


@dataclass(frozen=True)
class Request(Generic[T]):
    """One API call, independent of sync/async: what to send and how to read the answer."""

    method: str
    path: str
    parse: Callable[[Reply], T]
    content: bytes | None = None
    headers: Mapping[str, str] | None = None
    idempotent: bool = True


# --- request bodies ------------------------------------------------------------------------------


def _finite_matrix(values: Any, what: str, ndim: int) -> np.ndarray:
    """`values` as float64 of `ndim` dimensions; NaN/inf refused here (JSON cannot carry them)."""
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != ndim:
        expected = "[obs_dim]" if ndim == 1 else "[batch, obs_dim]"
        raise ValueError(f"{what} must be {expected}, got shape {array.shape}")
    bad = np.argwhere(~np.isfinite(array))
    if bad.size:
        index = tuple(int(i) for i in bad[0])
        where = index[0] if ndim == 1 else index
        raise ValueError(f"{what} has a non-finite value at index {where}: {array[index]}")
    return array


def _finite_number(value: Any, what: str) -> Any:
    """A number as JSON carries it (numpy scalars unwrapped); NaN/inf refused; anything else as
    given, for the server to name."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        return value
    number = value.item() if isinstance(value, np.generic) else value
    if not math.isfinite(number):
        raise ValueError(f"{what} is not finite: {number}")
    return number


def context_body(context: Context, what: str = "context") -> dict[str, Any]:
    """A context as the JSON object the server reads: its price series as lists of finite
    numbers, its battery's numbers finite. Values of the wrong kind and unknown fields go as
    given, so the server's 422 names them (design §3), except what JSON cannot carry (NaN, inf).

    Raises:
        ValueError: naming the context that is not a mapping or the series or number that is not
            finite.
    """
    if not isinstance(context, Mapping):
        raise ValueError(f"{what} must be a mapping (import_prices, ...), got {type(context)}")
    body: dict[str, Any] = {}
    for key, value in context.items():
        if key in _PRICE_SERIES and value is not None and not isinstance(value, str | Mapping):
            body[key] = _finite_matrix(value, f"{what}.{key}", 1).tolist()
        elif key == "battery" and isinstance(value, Mapping):
            body[key] = {
                name: _finite_number(number, f"{what}.battery.{name}")
                for name, number in value.items()
            }
        else:
            body[key] = value
    return body


def contexts_body(contexts: Contexts, rows: int) -> dict[str, Any] | list[dict[str, Any]]:
    """A batch's context: one mapping for every row, or a sequence of one per row.

    Raises:
        ValueError: a sequence of the wrong length, or a context `context_body` refuses.
    """
    if isinstance(contexts, Mapping):
        return context_body(contexts)
    if isinstance(contexts, str | bytes) or not isinstance(contexts, Sequence):
        raise ValueError(f"contexts must be a mapping or a sequence of them, got {type(contexts)}")
    if len(contexts) != rows:
        raise ValueError(f"contexts has {len(contexts)} entries for {rows} observations")
    return [context_body(c, f"contexts[{i}]") for i, c in enumerate(contexts)]


def _json_bytes(body: Any) -> bytes:
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()


def _json_headers() -> dict[str, str]:
    return {"Content-Type": JSON_MEDIA_TYPE}


def _options(
    strategy: str | None, params: Mapping[str, Any] | None, members: bool
) -> dict[str, Any]:
    body: dict[str, Any] = {"members": members}
    if strategy is not None:
        body["strategy"] = strategy
    if params is not None:
        body["params"] = dict(params)
    return body


def act_request(
    model: str,
    observation: Observation,
    strategy: str | None,
    params: Mapping[str, Any] | None,
    members: bool,
    context: Context | None = None,
) -> Request[ActResult]:
    """`POST /v1/models/{model}/act` for one observation (a vector, or a name → value map),
    with the home's prices and battery when `context` is given (a price planner's bundle)."""
    sent: list[float] | dict[str, float]
    if isinstance(observation, Mapping):
        values = _finite_matrix(list(observation.values()), "observation", 1).tolist()
        sent = dict(zip(observation.keys(), values, strict=True))
    else:
        sent = _finite_matrix(observation, "observation", 1).tolist()
    body = {"observation": sent, **_options(strategy, params, members)}
    if context is not None:
        body["context"] = context_body(context)
    path = f"/v1/models/{model}/act"
    return Request(
        "POST", path, lambda reply: parse_act(reply, model), _json_bytes(body), _json_headers()
    )


def batch_request(
    model: str,
    observations: Observations,
    strategy: str | None,
    params: Mapping[str, Any] | None,
    members: bool,
    contexts: Contexts | None = None,
) -> Request[BatchActResult]:
    """`POST /v1/models/{model}/act/batch` for observations `[B, obs_dim]`, with `contexts` (one
    for every row, or one per row) when given."""
    matrix = _finite_matrix(observations, "observations", 2)
    body = {"observations": matrix.tolist(), **_options(strategy, params, members)}
    rows = len(matrix)
    if contexts is not None:
        body["context"] = contexts_body(contexts, rows)
    path = f"/v1/models/{model}/act/batch"
    return Request(
        "POST",
        path,
        lambda reply: parse_batch(reply, rows, model),
        _json_bytes(body),
        _json_headers(),
    )


def infer_request(
    model: str,
    observations: Observations,
    strategy: str | None,
    params: Mapping[str, Any] | None,
    *,
    binary: bool,
) -> Request[InferResult]:
    """OIP v2 `POST /v2/models/{model}/infer`; `binary` uses the binary tensor data extension."""
    matrix = _finite_matrix(observations, "observations", 2)
    # OIP parameter values are strings, numbers or booleans: a list (params.weights) goes as the
    # JSON array string the server reads.
    parameters: dict[str, Any] = {
        name: json.dumps(np.asarray(value).tolist())
        if isinstance(value, list | tuple | np.ndarray)
        else value
        for name, value in (params or {}).items()
    }
    if strategy is not None:
        parameters["strategy"] = strategy
    tensor: dict[str, Any] = {"name": INPUT_NAME, "shape": list(matrix.shape), "datatype": "FP32"}
    path = f"/v2/models/{model}/infer"
    rows = len(matrix)

    def parse(reply: Reply) -> InferResult:
        return parse_infer(reply, rows, model)

    if not binary:
        tensor["data"] = matrix.ravel().tolist()
        body: dict[str, Any] = {"inputs": [tensor]}
        if parameters:
            body["parameters"] = parameters
        return Request("POST", path, parse, _json_bytes(body), _json_headers())
    blob = np.ascontiguousarray(matrix, dtype=FP32_LITTLE_ENDIAN).tobytes()
    tensor["parameters"] = {"binary_data_size": len(blob)}
    parameters["binary_data_output"] = True
    header = _json_bytes({"inputs": [tensor], "parameters": parameters})
    headers = {"Content-Type": BINARY_MEDIA_TYPE, HEADER_LENGTH: str(len(header))}
    return Request("POST", path, parse, header + blob, headers)


def get_request(path: str, parse: Callable[[Reply], T]) -> Request[T]:
    """A GET with no body."""
    return Request("GET", path, parse)


def reload_request(name: str, admin_key: str) -> Request[Any]:
    """`POST /v1/models/{name}/reload` with the admin key; not idempotent (never resent)."""
    headers = {"Authorization": f"Bearer {admin_key}"}
    path = f"/v1/models/{name}/reload"
    return Request("POST", path, _json_value, headers=headers, idempotent=False)


# --- strict readers ------------------------------------------------------------------------------


def _numbers(value: Any, what: str, ndim: int) -> np.ndarray:
    """A JSON array of `ndim` dimensions of finite numbers, as float64; anything else raises."""
    array = np.asarray(value, dtype=object)
    if array.ndim != ndim:
        raise ValueError(f"{what} must be a {ndim}-dimensional array of numbers, got {value!r}")
    flat = array.ravel()
    if not all(type(x) in _NUMBER_TYPES for x in flat):
        raise ValueError(f"{what} must hold JSON numbers only, got {value!r}")
    numbers = flat.astype(np.float64).reshape(array.shape)
    if not np.all(np.isfinite(numbers)):
        raise ValueError(f"{what} has a non-finite value")
    return numbers


def _optional_numbers(value: Any, what: str, ndim: int) -> np.ndarray | None:
    return None if value is None else _numbers(value, what, ndim)


def _same_shape(array: np.ndarray | None, reference: np.ndarray, what: str) -> None:
    if array is not None and array.shape != reference.shape:
        raise ValueError(f"{what} has shape {array.shape}, the actions {reference.shape}")


def _rows(array: np.ndarray | None, rows: int, what: str) -> None:
    if array is not None and array.shape[0] != rows:
        raise ValueError(f"{what} has {array.shape[0]} rows for {rows} observations")


def _text(value: Any, what: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a string, got {value!r}")
    return value


def _object(value: Any, what: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ValueError(f"{what} must be a JSON object, got {type(value).__name__}")
    return value


def _list(value: Any, what: str) -> list[Any]:
    if not isinstance(value, list):
        raise ValueError(f"{what} must be a JSON array, got {type(value).__name__}")
    return value


def _json_value(reply: Reply) -> Any:
    return json.loads(reply.content, parse_constant=_refuse_constant)


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def _json_body(reply: Reply) -> Mapping[str, Any]:
    return _object(_json_value(reply), "the answer")


def _model_ref(body: Mapping[str, Any], reply: Reply, asked: str | None) -> ModelRef:
    model = _object(body.get("model"), "model")
    ref = ModelRef(_text(model.get("name"), "model.name"), _text(model.get("version"), "version"))
    check_model(reply, ref.name, asked)
    return ref


def check_model(reply: Reply, answered: str, asked: str | None) -> None:
    """Raise `InvalidResponseError` (`wrong_model`) when the answer names another model than the
    one asked (`asked` None: no check). An answer for another bundle is never used as this one's:
    a proxy or a server that routes wrongly must not steer the battery with the wrong policy."""
    if asked is not None and answered != asked:
        raise InvalidResponseError(
            reply.status,
            WRONG_MODEL,
            f"asked model {asked!r}, the answer is for model {answered!r}",
            request_id=reply.request_id,
        )


def _planner(value: Any, what: str, action: np.ndarray) -> PlannerOutput:
    """A `{"action": [D], "blend": number}` planner entry."""
    entry = _object(value, what)
    planned = _numbers(entry.get("action"), f"{what}.action", 1)
    _same_shape(planned, action, f"{what}.action")
    blend = _numbers([entry.get("blend")], f"{what}.blend", 1)[0]
    if not 0.0 <= blend <= 1.0:
        raise ValueError(f"{what}.blend must be in [0, 1], got {blend!r}")
    return PlannerOutput(planned, float(blend))


def _members(value: Any, action: np.ndarray, what: str) -> tuple[MemberOutput, ...]:
    members = []
    for i, entry in enumerate(_list(value, what)):
        member = _object(entry, f"{what}[{i}]")
        member_action = _numbers(member.get("action"), f"{what}[{i}].action", action.ndim)
        sigma = _optional_numbers(member.get("sigma"), f"{what}[{i}].sigma", action.ndim)
        _same_shape(member_action, action, f"{what}[{i}].action")
        _same_shape(sigma, action, f"{what}[{i}].sigma")
        members.append(MemberOutput(member_action, sigma))
    return tuple(members)


# --- response parsers ----------------------------------------------------------------------------


def parse_act(reply: Reply, model: str | None = None) -> ActResult:
    """`act` answer → `ActResult`; with `model`, an answer naming another model is refused."""
    body = _json_body(reply)
    diversity = _object(body.get("diversity"), "diversity")
    action = _numbers(body.get("action"), "action", 1)
    action_std = _numbers(diversity.get("action_std"), "diversity.action_std", 1)
    sigma_cv = _optional_numbers(diversity.get("sigma_cv"), "diversity.sigma_cv", 1)
    _same_shape(action_std, action, "diversity.action_std")
    _same_shape(sigma_cv, action, "diversity.sigma_cv")
    members = body.get("members")
    planner = body.get("planner")
    return ActResult(
        action=action,
        strategy=_text(body.get("strategy"), "strategy"),
        model=_model_ref(body, reply, model),
        action_std=action_std,
        sigma_cv=sigma_cv,
        weights=_optional_numbers(body.get("weights"), "weights", 1),
        members=None if members is None else _members(members, action, "members"),
        request_id=reply.request_id,
        planner=None if planner is None else _planner(planner, "planner", action),
    )


def parse_batch(reply: Reply, rows: int, model: str | None = None) -> BatchActResult:
    """`act/batch` answer for `rows` observations → `BatchActResult` (`model`: as `parse_act`)."""
    body = _json_body(reply)
    diversity = _object(body.get("diversity"), "diversity")
    actions = _numbers(body.get("actions"), "actions", 2)
    action_std = _numbers(diversity.get("action_std"), "diversity.action_std", 2)
    sigma_cv = _optional_numbers(diversity.get("sigma_cv"), "diversity.sigma_cv", 2)
    weights = _optional_numbers(body.get("weights"), "weights", 2)
    _rows(actions, rows, "actions")
    _rows(weights, rows, "weights")
    _same_shape(action_std, actions, "diversity.action_std")
    _same_shape(sigma_cv, actions, "diversity.sigma_cv")
    members = body.get("members")
    per_row = None
    if members is not None:
        per_row = tuple(
            _members(row, actions[i], f"members[{i}]")
            for i, row in enumerate(_list(members, "members"))
        )
        if len(per_row) != rows:
            raise ValueError(f"members has {len(per_row)} rows for {rows} observations")
    planner = body.get("planner")
    planned = None
    if planner is not None:
        planned_rows = _list(planner, "planner")
        if len(planned_rows) != rows:
            raise ValueError(f"planner has {len(planned_rows)} rows for {rows} observations")
        planned = tuple(
            _planner(entry, f"planner[{i}]", actions[i]) for i, entry in enumerate(planned_rows)
        )
    return BatchActResult(
        actions=actions,
        strategy=_text(body.get("strategy"), "strategy"),
        model=_model_ref(body, reply, model),
        action_std=action_std,
        sigma_cv=sigma_cv,
        weights=weights,
        members=per_row,
        request_id=reply.request_id,
        planner=planned,
    )


def parse_models(reply: Reply) -> tuple[ModelSummary, ...]:
    """`GET /v1/models` → the loaded bundles."""
    entries = _list(_json_body(reply).get("models"), "models")
    summaries = []
    for i, entry in enumerate(entries):
        model = _object(entry, f"models[{i}]")
        summaries.append(
            ModelSummary(_text(model.get("name"), "name"), _text(model.get("version"), "version"))
        )
    return tuple(summaries)


def parse_model(reply: Reply) -> ModelInfo:
    """`GET /v1/models/{name}` → `ModelInfo`."""
    body = _json_body(reply)
    manifest = _object(body.get("manifest"), "manifest")
    action = _object(manifest.get("action"), "manifest.action")
    low = _numbers(action.get("low"), "manifest.action.low", 1)
    high = _numbers(action.get("high"), "manifest.action.high", 1)
    if low.shape != high.shape or not np.all(low <= high):
        raise ValueError(f"manifest.action bounds low={low.tolist()} high={high.tolist()}")
    observation = _object(manifest.get("observation"), "manifest.observation")
    return ModelInfo(
        name=_text(manifest.get("name"), "manifest.name"),
        version=_text(manifest.get("version"), "manifest.version"),
        observation_names=_texts(observation.get("names"), "manifest.observation.names"),
        action_names=_texts(action.get("names"), "manifest.action.names"),
        action_low=low,
        action_high=high,
        members=len(_list(manifest.get("members"), "manifest.members")),
        default_strategy=_text(manifest.get("default_strategy"), "manifest.default_strategy"),
        strategies=_texts(body.get("strategies", []), "strategies"),
        manifest=manifest,
        request_id=reply.request_id,
        inputs=body["inputs"] if isinstance(body.get("inputs"), dict) else None,
    )


def _texts(value: Any, what: str) -> tuple[str, ...]:
    return tuple(_text(v, f"{what}[{i}]") for i, v in enumerate(_list(value, what)))


def parse_infer(reply: Reply, rows: int, model: str | None = None) -> InferResult:
    """OIP v2 infer answer (JSON, or JSON header + binary tensors) → `InferResult` (`model`: as
    `parse_act`)."""
    header_length = reply.headers.get(HEADER_LENGTH)
    if header_length is None:
        header, blobs = reply.content, b""
    else:
        if not header_length.isdigit() or int(header_length) > len(reply.content):
            raise ValueError(f"{HEADER_LENGTH} {header_length!r} is not a length in the body")
        header, blobs = reply.content[: int(header_length)], reply.content[int(header_length) :]
    body = _object(json.loads(header, parse_constant=_refuse_constant), "the answer")
    outputs: dict[str, np.ndarray] = {}
    offset = 0
    for i, entry in enumerate(_list(body.get("outputs"), "outputs")):
        tensor = _object(entry, f"outputs[{i}]")
        name = _text(tensor.get("name"), f"outputs[{i}].name")
        shape = tuple(int(n) for n in _numbers(tensor.get("shape"), f"{name}.shape", 1))
        size = _object(tensor.get("parameters") or {}, f"{name}.parameters").get("binary_data_size")
        if size is None:
            values = _numbers(tensor.get("data"), f"{name}.data", 1)
        else:
            if type(size) is not int or not 0 <= size <= len(blobs) - offset:
                raise ValueError(f"{name}.parameters.binary_data_size {size!r} overruns the body")
            chunk = blobs[offset : offset + size]
            offset += size
            values = np.frombuffer(chunk, dtype=FP32_LITTLE_ENDIAN).astype(np.float64)
            if not np.all(np.isfinite(values)):
                raise ValueError(f"{name} has a non-finite value")
        if values.size != math.prod(shape) or (len(shape) == 2 and shape[0] != rows):
            raise ValueError(f"{name} has {values.size} values for shape {list(shape)}")
        outputs[name] = values.reshape(shape)
    if "action" not in outputs:
        raise ValueError("the answer has no action output")
    if offset != len(blobs):
        raise ValueError(f"{len(blobs) - offset} bytes after the last binary output")
    version = body.get("model_version")
    model_name = _text(body.get("model_name"), "model_name")
    check_model(reply, model_name, model)
    return InferResult(
        model_name=model_name,
        model_version=None if version is None else _text(version, "model_version"),
        outputs=outputs,
        request_id=reply.request_id,
    )


_MALFORMED = (ValueError, TypeError, KeyError, IndexError, AttributeError, OverflowError)


def decode(reply: Reply, request: Request[T]) -> T:
    """Parse a 2xx answer with the request's parser; anything malformed: `InvalidResponseError`."""
    try:
        return request.parse(reply)
    except _MALFORMED as exc:
        raise InvalidResponseError(
            reply.status,
            INVALID_RESPONSE,
            f"{request.path}: {type(exc).__name__}: {exc}",
            request_id=reply.request_id,
        ) from exc


# --- errors --------------------------------------------------------------------------------------


def retry_after_seconds(headers: Mapping[str, str], now: float | None = None) -> float | None:
    """The `Retry-After` header in seconds from `now` (Unix time; None: the clock), or None.

    RFC 9110 §10.2.3 allows two forms: delta-seconds (`120`) and an HTTP-date
    (`Fri, 31 Dec 1999 23:59:59 GMT`), which counts from the clock and is 0 once it has passed.
    Anything else (negative, non-finite, unparseable) is no header at all.
    """
    value = headers.get(RETRY_AFTER_HEADER)
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:
        return _seconds_until(value, time.time() if now is None else now)
    return seconds if math.isfinite(seconds) and seconds >= 0 else None


def _seconds_until(http_date: str, now: float) -> float | None:
    """Seconds from `now` to an HTTP-date (0 when past), or None when it is not one."""
    try:
        when = parsedate_to_datetime(http_date)
    except (TypeError, ValueError, IndexError, OverflowError):
        return None
    if when.tzinfo is None:  # the asctime form carries no zone; every HTTP-date is in GMT
        when = when.replace(tzinfo=UTC)
    try:
        return max(when.timestamp() - now, 0.0)
    except (OverflowError, OSError):
        return None


def error_from_reply(reply: Reply) -> ChorusError:
    """The typed error of a non-2xx answer, with the code and message of its `{"error": ...}`.

    v1 errors are `{"error": {"code", "message"}}`; under `/v2` they are the Open Inference
    Protocol's `{"error": "<message>"}`, with the code in the `Chorus-Error-Code` header.
    """
    try:
        body = json.loads(reply.content)
    except ValueError:
        body = None
    code = reply.headers.get(ERROR_CODE_HEADER, f"http_{reply.status}")
    message = reply.content.decode(errors="replace")[:_ERROR_BODY_PREVIEW_CHARS]
    if isinstance(body, dict) and isinstance(body.get("error"), dict):
        code = str(body["error"].get("code", code))
        message = str(body["error"].get("message", ""))
    elif isinstance(body, dict) and isinstance(body.get("error"), str):
        message = body["error"]
    elif isinstance(body, dict) and "detail" in body:  # a framework default, should one slip by
        message = str(body["detail"])
    return error_for_status(reply.status)(
        reply.status,
        code,
        message,
        request_id=reply.request_id,
        retry_after_seconds=retry_after_seconds(reply.headers),
    )
