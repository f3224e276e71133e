"""Request bodies → validated numpy, and predictions → response bodies, for the v1 and v2 APIs.

Plain code rather than pydantic models: this runs on every request, and checking a list of 28
numbers with ``set(map(type, ...))`` costs a microsecond where a model costs tens. Every mistake
raises :class:`ChorusError` (4xx) with a message that names the field and what was expected.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import chain
from typing import Any

import numpy as np
import orjson
from numpy.typing import NDArray

from service.aggregation import STRATEGIES
from service.bundle import Manifest, unsupported_reason
from service.errors import (
    BATCH_TOO_LARGE,
    INVALID_JSON,
    INVALID_REQUEST,
    UNKNOWN_STRATEGY,
    UNSUPPORTED_STRATEGY,
    ChorusError,
)
from service.runtime import Prediction

_NUMBER_TYPES = frozenset({int, float})
_FLOAT32_MAX = float(np.finfo(np.float32).max)
RESPONSE_DECIMALS = 7
"""Decimals of every number in a response (see :func:`to_json_numbers`)."""
_PREVIEW_NAMES = 6
"""How many expected observation names an error message lists before eliding."""

Float32Array = NDArray[np.float32]


@dataclass(frozen=True, slots=True)
class InferenceRequest:
    """A validated inference call."""

    observations: Float32Array
    """``[B, F]`` finite float32 raw observations."""
    strategy: str
    params: Mapping[str, Any]
    members: bool


def parse_json_object(body: bytes) -> dict[str, Any]:
    """Decode a request body that must be a JSON object.

    orjson parses strict JSON several times faster than the standard library. What it refuses is
    handed to :func:`json.loads`, which also reads the ``NaN``/``Infinity`` literals and integers
    beyond 64 bits that ``json.dumps`` clients send: those bodies then reach the field checks and
    get a 422 naming the entry (not a 400), exactly as before orjson.
    """
    try:
        payload = orjson.loads(body)
    except orjson.JSONDecodeError:
        try:
            payload = json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ChorusError(400, INVALID_JSON, f"request body is not valid JSON: {exc}") from exc
    if not isinstance(payload, dict):
        raise ChorusError(422, INVALID_REQUEST, "request body must be a JSON object")
    return payload


def parse_act(
    payload: dict[str, Any],
    manifest: Manifest,
    default_strategy: str | None,
    *,
    batch: bool,
    max_batch: int,
) -> InferenceRequest:
    """Validate a ``/v1/models/{name}/act`` (``batch=False``) or ``/act/batch`` body."""
    field = "observations" if batch else "observation"
    unknown = set(payload) - {field, "strategy", "params", "members"}
    if unknown:
        raise _invalid(
            f"unknown field {sorted(unknown)[0]!r}; expected {field}, strategy, params, members"
        )
    if field not in payload:
        raise _invalid(f"{field} is required")
    if batch:
        observations = parse_rows(payload[field], manifest, field, max_batch)
    else:
        observations = parse_observation(payload[field], manifest, field)[None, :]
    members = payload.get("members", False)
    if not isinstance(members, bool):
        raise _invalid("members must be true or false")
    return InferenceRequest(
        observations=observations,
        strategy=resolve_strategy(payload.get("strategy"), manifest, default_strategy),
        params=parse_params(payload.get("params"), "params"),
        members=members,
    )


def parse_observation(value: Any, manifest: Manifest, field: str) -> Float32Array:
    """One observation, a list of numbers in graph order or an object keyed by name → ``[F]``."""
    if isinstance(value, dict):
        return _by_name(value, manifest, field)
    if not isinstance(value, list):
        raise _invalid(f"{field} must be a list of {manifest.obs_dim} numbers or an object by name")
    if len(value) != manifest.obs_dim:
        raise _invalid(f"{field} has {len(value)} values; expected {manifest.obs_dim}")
    if not set(map(type, value)) <= _NUMBER_TYPES:
        _raise_first_non_number(value, field)
    return _finite_float32(_float64(value, field), value, field)


def parse_rows(value: Any, manifest: Manifest, field: str, max_batch: int) -> Float32Array:
    """A batch: a non-empty list of observations (lists or objects) → ``[B, F]``."""
    if not isinstance(value, list) or not value:
        raise _invalid(f"{field} must be a non-empty list of observations")
    if len(value) > max_batch:
        raise ChorusError(
            413,
            BATCH_TOO_LARGE,
            f"{field} has {len(value)} observations; the limit is {max_batch} (CHORUS_MAX_BATCH)",
        )
    plain = set(map(type, value)) == {list} and set(map(len, value)) == {manifest.obs_dim}
    if plain and set(map(type, chain.from_iterable(value))) <= _NUMBER_TYPES:
        # Fast path: every row is a list of the right length holding only numbers.
        rows = _float64(value, field)
        if np.all(np.isfinite(rows)) and np.all(np.abs(rows) <= _FLOAT32_MAX):
            return rows.astype(np.float32)
    return np.stack(
        [parse_observation(row, manifest, f"{field}[{i}]") for i, row in enumerate(value)]
    )


def parse_v2_tensor(
    data: Any,
    shape: Any,
    datatype: Any,
    manifest: Manifest,
    max_batch: int,
    *,
    raw: bytes | None = None,
) -> Float32Array:
    """The v2 ``observation`` input → ``[B, F]``.

    Its values are ``data`` (flat row-major or nested), or with the binary tensor data extension
    ``raw``: little-endian, row-major, in ``datatype``'s native size.
    """
    where = "inputs[observation]"
    if datatype not in ("FP32", "FP64"):
        raise _invalid(f"{where}.datatype is {datatype!r}; expected 'FP32' (or 'FP64')")
    if (
        not isinstance(shape, list)
        or len(shape) != 2
        or not all(type(n) is int for n in shape)
        or shape[1] != manifest.obs_dim
        or shape[0] < 1
    ):
        raise _invalid(f"{where}.shape is {shape!r}; expected [batch, {manifest.obs_dim}]")
    if shape[0] > max_batch:
        raise ChorusError(
            413,
            BATCH_TOO_LARGE,
            f"{where} has {shape[0]} observations; the limit is {max_batch} (CHORUS_MAX_BATCH)",
        )
    if raw is not None:
        return _binary_rows(raw, datatype, shape, where)
    if not isinstance(data, list):
        raise _invalid(f"{where}.data must be a list of numbers")
    nested = [type(row) is list for row in data]
    if any(nested) and not all(nested):
        raise _invalid(f"{where}.data must be flat (row-major) or one list per observation")
    flat = list(chain.from_iterable(data)) if data and nested[0] else data
    if len(flat) != shape[0] * shape[1]:
        raise _invalid(
            f"{where}.data has {len(flat)} values; shape {shape} needs {shape[0] * shape[1]}"
        )
    if not set(map(type, flat)) <= _NUMBER_TYPES:
        _raise_first_non_number(flat, f"{where}.data")
    values = _finite_float32(_float64(flat, f"{where}.data"), flat, f"{where}.data")
    return values.reshape(shape[0], shape[1])


def resolve_strategy(value: Any, manifest: Manifest, default_strategy: str | None) -> str:
    """The requested strategy, else the server default if the bundle supports it, else its own."""
    if value is None:
        if default_strategy is not None and unsupported_reason(manifest, default_strategy) is None:
            return default_strategy
        return manifest.default_strategy
    if value not in STRATEGIES:
        raise ChorusError(
            422,
            UNKNOWN_STRATEGY,
            f"strategy {value!r} is unknown; expected one of {', '.join(STRATEGIES)}",
        )
    reason = unsupported_reason(manifest, value)
    if reason is not None:
        raise ChorusError(422, UNSUPPORTED_STRATEGY, reason)
    return str(value)


def parse_params(value: Any, field: str) -> Mapping[str, Any]:
    """Strategy parameters: an object, or absent / null for none."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _invalid(f"{field} must be an object")
    return value


# --- responses ---------------------------------------------------------------------------------


def render_act(prediction: Prediction, manifest: Manifest, members: bool) -> dict[str, Any]:
    """Body of ``/act``: the first (only) row of a prediction (values as for :func:`dumps`).

    The row's numeric fields are rounded in one pass over their concatenation: on a single
    observation the number of numpy calls, not their arithmetic, is the cost.
    """
    spread = prediction.diversity
    weights = prediction.aggregate.weights
    fields = [prediction.aggregate.action[0], spread.action_std[0]]
    if spread.sigma_cv is not None:
        fields.append(spread.sigma_cv[0])
    if weights is not None:
        fields.append(weights[0])
    numbers = rounded(np.concatenate(fields))
    rows, start = [], 0
    for values in fields:  # views of the rounded row, one per field
        rows.append(numbers[start : start + len(values)])
        start += len(values)
    action, action_std = rows[0], rows[1]
    sigma_cv = rows[2] if spread.sigma_cv is not None else None
    return {
        "action": action,
        "strategy": prediction.strategy,
        "model": {"name": manifest.name, "version": manifest.version},
        "diversity": {"action_std": action_std, "sigma_cv": sigma_cv},
        "weights": rows[-1] if weights is not None else None,
        "members": _members(prediction)[0] if members else None,
    }


def render_batch(prediction: Prediction, manifest: Manifest, members: bool) -> dict[str, Any]:
    """Body of ``/act/batch``: one row per observation in every per-observation field.

    Numeric fields are rounded float64 arrays (see :func:`rounded`) that :func:`dumps` writes
    directly; ``json.loads(dumps(body))`` gives the same numbers as :func:`to_json_numbers`.
    """
    spread = prediction.diversity
    weights = prediction.aggregate.weights
    return {
        "actions": rounded(prediction.aggregate.action),
        "strategy": prediction.strategy,
        "model": {"name": manifest.name, "version": manifest.version},
        "diversity": {
            "action_std": rounded(spread.action_std),
            "sigma_cv": None if spread.sigma_cv is None else rounded(spread.sigma_cv),
        },
        "weights": None if weights is None else rounded(weights),
        "members": _members(prediction) if members else None,
    }


def _members(prediction: Prediction) -> list[list[dict[str, Any]]]:
    actions = to_json_numbers(prediction.outputs.actions)
    sigma = None if prediction.outputs.sigma is None else to_json_numbers(prediction.outputs.sigma)
    return [
        [
            {"action": member, "sigma": None if sigma is None else sigma[row][index]}
            for index, member in enumerate(row_actions)
        ]
        for row, row_actions in enumerate(actions)
    ]


def rounded(values: NDArray[Any]) -> NDArray[np.float64]:
    """``values`` as a C-contiguous float64 array rounded to :data:`RESPONSE_DECIMALS` decimals.

    The graphs compute in float32, whose resolution near 1 is about 1e-7, so further digits carry
    no information; dropping them halves the size of batch responses. Float64 (not float32) so
    that the shortest decimal form of each number is the rounded value itself.
    """
    # `ndarray.round` rather than `np.round`: the same operation without the dispatch wrapper.
    return np.ascontiguousarray(np.asarray(values, dtype=np.float64).round(RESPONSE_DECIMALS))


def to_json_numbers(values: NDArray[Any]) -> Any:
    """The nested lists of floats a client decodes from a response field holding ``values``."""
    return rounded(values).tolist()


def dumps(body: Any) -> bytes:
    """Compact JSON bytes of a response body; numpy arrays are written directly (orjson).

    Every float we send was checked finite (inputs) or computed from finite graph outputs, so
    orjson's writing of NaN as ``null`` never applies.
    """
    return orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)


# --- helpers -------------------------------------------------------------------------------------


def _invalid(message: str) -> ChorusError:
    return ChorusError(422, INVALID_REQUEST, message)


def _by_name(value: dict[str, Any], manifest: Manifest, field: str) -> Float32Array:
    names = manifest.observation.names
    unknown = [key for key in value if key not in set(names)]
    if unknown:
        preview = ", ".join(names[:_PREVIEW_NAMES]) + (", …" if len(names) > _PREVIEW_NAMES else "")
        raise _invalid(f"{field} has unknown name {unknown[0]!r}; expected names: {preview}")
    missing = [name for name in names if name not in value]
    if missing:
        raise _invalid(
            f"{field} is missing {len(missing)} names: {', '.join(missing[:_PREVIEW_NAMES])}"
        )
    ordered = [value[name] for name in names]
    for name, number in zip(names, ordered, strict=True):
        if type(number) not in _NUMBER_TYPES:
            raise _invalid(f"{field}.{name} must be a number, got {_describe(number)}")
    return _finite_float32(_float64(ordered, field), ordered, field, names)


def _binary_rows(raw: bytes, datatype: str, shape: list[int], where: str) -> Float32Array:
    """Binary tensor data → finite float32 ``shape``, naming the first bad value."""
    dtype = np.dtype("<f4" if datatype == "FP32" else "<f8")
    expected = shape[0] * shape[1] * dtype.itemsize
    if len(raw) != expected:
        raise _invalid(
            f"{where} has {len(raw)} bytes of binary data; "
            f"{datatype} shape {shape} needs {expected}"
        )
    values = np.frombuffer(raw, dtype=dtype)
    field = f"{where} binary data"
    if dtype.itemsize == 4 and np.isfinite(values).all():  # float32 cannot exceed its own range
        return values.astype(np.float32).reshape(shape)  # a native-order, writable copy
    return _finite_float32(values.astype(np.float64), values, field).reshape(shape)


def _float64(values: Sequence[Any], field: str) -> NDArray[np.float64]:
    """Numbers (already type-checked) as float64; integers too large for a float are refused."""
    try:
        return np.array(values, dtype=np.float64)
    except OverflowError as exc:
        raise _invalid(f"{field} holds an integer too large for a float") from exc


def _raise_first_non_number(values: Sequence[Any], field: str) -> None:
    for index, number in enumerate(values):
        if type(number) not in _NUMBER_TYPES:
            raise _invalid(f"{field}[{index}] must be a number, got {_describe(number)}")


def _finite_float32(
    array: NDArray[np.float64],
    values: Sequence[Any] | NDArray[Any],
    field: str,
    names: Sequence[str] | None = None,
) -> Float32Array:
    """Refuse NaN, ±inf and magnitudes float32 cannot hold, naming the first bad entry."""
    if array.size and float(np.abs(array).max()) <= _FLOAT32_MAX:  # NaN fails the comparison
        return array.astype(np.float32)
    bad = ~np.isfinite(array) | (np.abs(array) > _FLOAT32_MAX)
    if bad.any():
        index = int(np.argmax(bad))
        where = f"{field}.{names[index]}" if names else f"{field}[{index}]"
        number = float(values[index])
        problem = "is not finite" if not math.isfinite(number) else "is outside the float32 range"
        raise _invalid(f"{where} = {number!r} {problem}; observations must be finite numbers")
    return array.astype(np.float32)


def _describe(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    text = json.dumps(value) if isinstance(value, str) else type(value).__name__
    return text[:40]
