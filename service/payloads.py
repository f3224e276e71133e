"""What the v1 and v2 codecs (`service.protocols`) share: JSON in, validated numpy, JSON out.

The request models of each protocol are pydantic (`service.protocols.v1`, `.v2`); this module holds
the hand-written checks behind them, which give every refused body a message naming the field and
what was expected (and are faster than a model where a batch is big, see the protocol modules).
Every mistake raises :class:`ServiceError` (4xx).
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
from pydantic import ConfigDict

from bundles.aggregation import STRATEGIES
from bundles.manifest import Manifest, unsupported_reason
from bundles.planning import HomeContext
from service.errors import (
    BATCH_TOO_LARGE,
    INVALID_JSON,
    INVALID_REQUEST,
    UNKNOWN_STRATEGY,
    UNSUPPORTED_STRATEGY,
    ServiceError,
)

STRICT_BODY = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)
"""Configuration of every request-body model: exact types, no unknown fields, no NaN or ±inf."""


def absent_not_null(schema: dict[str, Any]) -> None:
    """``json_schema_extra`` of a field that may be left out but is refused as null.

    Such a field is typed ``X | SkipJsonSchema[None]`` with a ``None`` default that means
    "absent": pydantic would still document ``default: null``, which the schema then forbids
    (openapi-spec-validator checks defaults against their schema).
    """
    schema.pop("default", None)


NUMBER_TYPES = frozenset({int, float})
FLOAT32_MAX = float(np.finfo(np.float32).max)
_PREVIEW_NAMES = 6
"""How many expected observation names an error message lists before eliding."""
_MISSING_NAMES = 12
"""How many missing required names an error message lists before eliding."""

Float32Array = NDArray[np.float32]


@dataclass(frozen=True, slots=True)
class InferenceCall:
    """A validated inference call, whichever protocol it came in."""

    observations: Float32Array
    """``[B, F]`` finite float32 raw observations."""
    strategy: str
    params: Mapping[str, Any]
    members: bool
    context: Sequence[HomeContext] | None = None
    """Each row's prices and battery, for a bundle's price planner (`bundles.planning`)."""


def parse_json_object(body: bytes) -> dict[str, Any]:
    """Decode a request body that must be a JSON object.

    orjson parses strict JSON several times faster than the standard library. What it refuses is
    handed to :func:`json.loads`, which also reads the ``NaN``/``Infinity`` literals and integers
    beyond 64 bits that ``json.dumps`` clients send: those bodies then reach the field checks and
    get a 422 naming the entry (not a 400), exactly as before orjson. What neither can read is a
    400: besides broken syntax, nesting deeper than the interpreter's recursion limit
    (``RecursionError``) and integers of more than ``sys.get_int_max_str_digits()`` digits
    (``ValueError``), wherever they are in the body.
    """
    try:
        payload = orjson.loads(body)
    except orjson.JSONDecodeError:
        try:
            payload = json.loads(body)
        except RecursionError as exc:
            raise ServiceError(
                400, INVALID_JSON, "request body is not valid JSON: it nests too deeply"
            ) from exc
        except (ValueError, UnicodeDecodeError) as exc:  # JSONDecodeError is a ValueError
            raise ServiceError(400, INVALID_JSON, f"request body is not valid JSON: {exc}") from exc
    if not isinstance(payload, dict):
        raise ServiceError(422, INVALID_REQUEST, "request body must be a JSON object")
    return payload


def parse_observation(value: Any, manifest: Manifest, field: str) -> Float32Array:
    """One observation, a list of numbers in graph order or an object keyed by name → ``[F]``."""
    if isinstance(value, dict):
        return _by_name(value, manifest, field)
    if not isinstance(value, list):
        raise invalid(f"{field} must be a list of {manifest.obs_dim} numbers or an object by name")
    if len(value) != manifest.obs_dim:
        raise invalid(f"{field} has {len(value)} values; expected {manifest.obs_dim}")
    if not set(map(type, value)) <= NUMBER_TYPES:
        raise_first_non_number(value, field)
    return finite_float32(float64(value, field), value, field)


def parse_rows(value: Any, manifest: Manifest, field: str, max_batch: int) -> Float32Array:
    """A batch: a non-empty list of observations (lists or objects) → ``[B, F]``."""
    if not isinstance(value, list) or not value:
        raise invalid(f"{field} must be a non-empty list of observations")
    if len(value) > max_batch:
        raise ServiceError(
            413,
            BATCH_TOO_LARGE,
            f"{field} has {len(value)} observations; the limit is {max_batch} (CHORUS_MAX_BATCH)",
        )
    plain = set(map(type, value)) == {list} and set(map(len, value)) == {manifest.obs_dim}
    if plain and set(map(type, chain.from_iterable(value))) <= NUMBER_TYPES:
        # Fast path: every row is a list of the right length holding only numbers.
        rows = float64(value, field)
        if fits_float32(rows):
            return rows.astype(np.float32)
    return np.stack(
        [parse_observation(row, manifest, f"{field}[{i}]") for i, row in enumerate(value)]
    )


def resolve_strategy(value: Any, manifest: Manifest, default_strategy: str | None) -> str:
    """The requested strategy, else the server default if the bundle supports it, else its own."""
    if value is None:
        if default_strategy is not None and unsupported_reason(manifest, default_strategy) is None:
            return default_strategy
        return manifest.default_strategy
    if value not in STRATEGIES:
        raise ServiceError(
            422,
            UNKNOWN_STRATEGY,
            f"strategy {value!r} is unknown; expected one of {', '.join(STRATEGIES)}",
        )
    reason = unsupported_reason(manifest, value)
    if reason is not None:
        raise ServiceError(422, UNSUPPORTED_STRATEGY, reason)
    return str(value)


def parse_params(value: Any, field: str) -> Mapping[str, Any]:
    """Strategy parameters: an object, or absent / null for none."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise invalid(f"{field} must be an object")
    return value


# --- responses ---------------------------------------------------------------------------------


def dumps(body: Any) -> bytes:
    """Compact JSON bytes of a response body; numpy arrays are written directly (orjson).

    Every float we send was checked finite (inputs) or computed from finite graph outputs, so
    orjson's writing of NaN as ``null`` never applies.
    """
    return orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)


# --- helpers -------------------------------------------------------------------------------------


def invalid(message: str) -> ServiceError:
    """The 422 for a body that breaks a field rule."""
    return ServiceError(422, INVALID_REQUEST, message)


def _by_name(value: dict[str, Any], manifest: Manifest, field: str) -> Float32Array:
    """An observation by name: every name the graphs read (`Manifest.inputs`) must be given; a
    name they do not read may be left out and is filled with the neutral value (design §2)."""
    names = manifest.observation.names
    known = manifest.observation_index
    unknown = [key for key in value if key not in known]
    if unknown:
        preview = ", ".join(names[:_PREVIEW_NAMES]) + (", …" if len(names) > _PREVIEW_NAMES else "")
        raise invalid(f"{field} has unknown name {unknown[0]!r}; expected names: {preview}")
    inputs = manifest.inputs
    missing = [name for name in inputs.required if name not in value]
    if missing:
        shown = ", ".join(missing[:_MISSING_NAMES])
        more = (
            f", … ({len(missing) - _MISSING_NAMES} more)" if len(missing) > _MISSING_NAMES else ""
        )
        raise invalid(
            f"{field} is missing {len(missing)} names the model reads: {shown}{more} "
            f"(it may leave out only names it does not read: {len(inputs.unread)} of "
            f"{len(names)})"
        )
    for name, number in value.items():
        if type(number) not in NUMBER_TYPES:
            raise invalid(f"{field}.{name} must be a number, got {_describe(number)}")
    # Unread names left out get the neutral value, which the graphs never read.
    ordered = [value.get(name, inputs.neutral) for name in names]
    return finite_float32(float64(ordered, field), ordered, field, names)


def float64(values: Sequence[Any], field: str) -> NDArray[np.float64]:
    """Numbers (already type-checked) as float64; integers too large for a float are refused."""
    try:
        return np.array(values, dtype=np.float64)
    except OverflowError as exc:
        raise invalid(f"{field} holds an integer too large for a float") from exc


def raise_first_non_number(values: Sequence[Any], field: str) -> None:
    for index, number in enumerate(values):
        if type(number) not in NUMBER_TYPES:
            raise invalid(f"{field}[{index}] must be a number, got {_describe(number)}")


def fits_float32(array: NDArray[np.float64]) -> bool:
    """Whether every value is finite and within float32's range (NaN fails the comparison)."""
    return bool(array.size) and float(np.abs(array).max()) <= FLOAT32_MAX


def finite_float32(
    array: NDArray[np.float64],
    values: Sequence[Any] | NDArray[Any],
    field: str,
    names: Sequence[str] | None = None,
) -> Float32Array:
    """Refuse NaN, ±inf and magnitudes float32 cannot hold, naming the first bad entry."""
    if fits_float32(array):
        return array.astype(np.float32)
    bad = ~np.isfinite(array) | (np.abs(array) > FLOAT32_MAX)
    if bad.any():
        index = int(np.argmax(bad))
        where = f"{field}.{names[index]}" if names else f"{field}[{index}]"
        number = float(values[index])
        problem = "is not finite" if not math.isfinite(number) else "is outside the float32 range"
        raise invalid(f"{where} = {number!r} {problem}; observations must be finite numbers")
    return array.astype(np.float32)


def _describe(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    text = json.dumps(value) if isinstance(value, str) else type(value).__name__
    return text[:40]
