"""The Open Inference Protocol (KServe v2) REST codec: infer bodies in, their answers out.

One input tensor ``observation`` (FP32 ``[batch, obs_dim]``, ``data`` flat row-major or nested);
``parameters.strategy`` picks the strategy and the other request ``parameters`` are its params
(``radius``, ``dimension``, ``weights``). The protocol allows only strings, numbers and booleans as
parameter values, so ``weights`` is a string: comma-separated numbers (``"0.4,0.3,0.2,0.1"``) or a
JSON array (``"[0.4, 0.3, 0.2, 0.1]"``); a JSON list is still read. The parameters standard
clients send for themselves (:data:`CLIENT_PARAMETERS`) are accepted and are not strategy params.
Outputs ``action``, ``action_std`` and (stochastic bundles) ``sigma_cv``, each FP32
``[batch, action_dim]``, ``weights`` ``[batch, members]`` and (bundles with a planner)
``planner_action``, ``member_action_std`` and (stochastic) ``member_sigma_cv``, each
``[batch, action_dim]``: all of them unless the request's ``outputs`` names some. ``action_std`` and
``sigma_cv`` describe the served action (the planner's share included, design §5.3); the
``member_*`` outputs are the members' own figures, which they equal without a planner.

A model is addressed by name, or by name and version (``/versions/{version}``); the one version a
bundle serves is its manifest's, and any other is a 404. The body may name the model too
(``model_name``, ``model_version``: KServe's ``InferRequest.to_rest()`` always sends
``model_name``); it must then be the model the path addresses, or the request is a 400 naming the
mismatch.

Binary tensor data extension: with an ``Inference-Header-Content-Length`` header, the body is that
many bytes of JSON followed by the input's raw little-endian, row-major values (its
``parameters.binary_data_size`` bytes, no ``data``). Outputs are sent as raw float32 after the
JSON header of the answer when the request's ``parameters.binary_data_output`` or an output's
``parameters.binary_data`` is true.

Validation is the hand path of :mod:`service.payloads` on the orjson-decoded header; the models
below document the same rules (strict, no unknown fields) in OpenAPI.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from itertools import chain
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, Field, StrictBool, StrictFloat, StrictInt, StrictStr
from pydantic.json_schema import SkipJsonSchema

from bundles.manifest import INPUT_NAME, Manifest
from bundles.numbers import rounded
from service.errors import BATCH_TOO_LARGE, INVALID_REQUEST, UNKNOWN_VERSION, ServiceError
from service.payloads import (
    NUMBER_TYPES,
    STRICT_BODY,
    Float32Array,
    InferenceCall,
    absent_not_null,
    dumps,
    finite_float32,
    float64,
    invalid,
    parse_json_object,
    parse_params,
    raise_first_non_number,
    resolve_strategy,
)
from service.runtime import Prediction
from service.version import SERVER_NAME, version

PLATFORM = "onnxruntime_onnx"
EXTENSIONS = ("binary_tensor_data",)
"""Protocol extensions listed in the server metadata (Triton's name for the binary extension)."""
CLIENT_PARAMETERS = frozenset(
    {"content_type", "headers", "binary_data_output", "priority", "timeout"}
)
"""Request parameters standard clients send for themselves (KServe's ``content_type`` and
``headers``; Triton's ``binary_data_output``, ``priority`` and ``timeout``). Accepted and not
strategy params; ``priority`` and ``timeout`` change nothing (one queue, millisecond answers)."""
SEQUENCE_PARAMETERS = ("sequence_id", "sequence_start", "sequence_end")
"""Triton's stateful-sequence parameters: accepted only as "no sequence" (id 0 or empty, start and
end false)."""
PROTOCOL_PARAMETERS = frozenset({"strategy", *CLIENT_PARAMETERS, *SEQUENCE_PARAMETERS})
"""Request parameters that are not strategy params."""
WEIGHTS_PARAMETER = "weights"
HEADER_LENGTH = "Inference-Header-Content-Length"
"""Binary tensor data extension: length of the JSON header that starts the body."""
_HEADER_LENGTH_DIGITS = 18
"""Most digits a header length may have: far above any body we accept, and well below the point
where ``int()`` refuses a string (``sys.get_int_max_str_digits()``)."""
_SHOWN_CHARS = 40
_DECIMAL = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?", re.ASCII)
"""A decimal number as a comma-separated ``weights`` item may write it."""
"""How much of a malformed header value an error message quotes."""
_WHERE = f"inputs[{INPUT_NAME}]"
_REQUEST_FIELDS = ("id", "model_name", "model_version", "parameters", "inputs", "outputs")
_INPUT_FIELDS = ("name", "shape", "datatype", "parameters", "data")
_OUTPUT_FIELDS = ("name", "parameters")


class InferInput(BaseModel):
    """An Open Inference Protocol ``$request_input``."""

    model_config = STRICT_BODY

    name: str = Field(description="Always 'observation'.")
    shape: list[int] = Field(description="[batch, obs_dim]")
    datatype: str = Field(description="'FP32' (or 'FP64').")
    parameters: dict[str, Any] | None = Field(
        default=None,
        description="binary_data_size: bytes of this tensor after the JSON header (binary "
        "tensor data extension; then there is no data).",
    )
    data: list[float] | list[list[float]] | None = Field(
        default=None, description="Row-major values, flat or one list per observation."
    )


ParameterValue = StrictStr | StrictInt | StrictFloat | StrictBool
"""An OIP ``$parameter`` value: a string, number or boolean."""
Parameters = dict[str, ParameterValue]


class InferRequestedOutput(BaseModel):
    """An Open Inference Protocol ``$request_output``."""

    model_config = STRICT_BODY

    name: str = Field(
        description="action, action_std, sigma_cv or weights; with a planner also "
        "planner_action, member_action_std, member_sigma_cv."
    )
    parameters: dict[str, Any] | None = Field(
        default=None, description="binary_data: true to receive this output as raw bytes."
    )


class InferRequest(BaseModel):
    """Body (or JSON header of the binary body) of ``POST /v2/models/{name}/infer``."""

    model_config = STRICT_BODY

    # Absent or a string: null is refused, so the schema does not offer it.
    id: str | SkipJsonSchema[None] = Field(
        default=None, description="Echoed in the answer.", json_schema_extra=absent_not_null
    )
    model_name: str | SkipJsonSchema[None] = Field(
        default=None,
        description="When present, the model the path names (else a 400).",
        json_schema_extra=absent_not_null,
    )
    model_version: str | SkipJsonSchema[None] = Field(
        default=None,
        description="When present, the version the model serves (else a 400).",
        json_schema_extra=absent_not_null,
    )
    parameters: Parameters | None = Field(
        default=None,
        description="strategy; the strategy's params (radius, dimension, weights as "
        "'0.4,0.3,0.2,0.1' or '[0.4, 0.3, 0.2, 0.1]'); binary_data_output (all outputs as raw "
        "bytes); priority, timeout, content_type and headers are accepted and ignored.",
    )
    inputs: list[InferInput] = Field(min_length=1, max_length=1)
    outputs: list[InferRequestedOutput] | None = Field(
        default=None, description="Outputs to send; all of them when absent."
    )


class InferOutput(BaseModel):
    """An Open Inference Protocol ``$response_output``."""

    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, Any] | None = Field(
        default=None, description="binary_data_size when the output follows as raw bytes."
    )
    data: list[float] | None = None


class InferResponse(BaseModel):
    """Answer of ``POST /v2/models/{name}/infer`` (or its JSON header, binary extension)."""

    model_name: str
    model_version: str | None = None
    id: str | None = None
    parameters: dict[str, Any] | None = None
    outputs: list[InferOutput]


class ServerMetadata(BaseModel):
    """``$metadata_server_response`` (``GET /v2``)."""

    name: str
    version: str
    extensions: list[str] = Field(description="binary_tensor_data: the binary tensor extension.")


class ServerLive(BaseModel):
    """``GET /v2/health/live``."""

    live: bool


class ServerReady(BaseModel):
    """``GET /v2/health/ready``: 200 with true, or 503 with false."""

    ready: bool


class MetadataTensor(BaseModel):
    """``$metadata_tensor``: a tensor's name, datatype and shape (-1: any batch size)."""

    name: str
    datatype: str
    shape: list[int]


class ModelMetadata(BaseModel):
    """``$metadata_model_response`` (``GET /v2/models/{name}[/versions/{version}]``)."""

    name: str
    versions: list[str] = Field(description="The one version served: the manifest's.")
    platform: str
    inputs: list[MetadataTensor]
    outputs: list[MetadataTensor]


class ModelReady(BaseModel):
    """``$ready_model_response`` (``GET /v2/models/{name}[/versions/{version}]/ready``)."""

    name: str
    ready: bool


class OipError(BaseModel):
    """Every error under ``/v2`` (``$inference_error_response`` and the metadata errors)."""

    error: str = Field(description="What was wrong, naming the field and what was expected.")


@dataclass(frozen=True, slots=True)
class V2Request:
    """A validated infer request: the call, and what its answer must carry."""

    call: InferenceCall
    outputs: list[tuple[str, bool]]
    """(name, as binary data) of each output to send, in order."""
    id: str | None


@dataclass(frozen=True, slots=True)
class V2Answer:
    """An encoded infer answer: JSON alone, or (``header_length`` set) JSON then raw outputs."""

    body: bytes
    header_length: int | None


# --- requests ------------------------------------------------------------------------------------


def parse_infer(
    body: bytes,
    header_length: str | None,
    manifest: Manifest,
    default_strategy: str | None,
    max_batch: int,
) -> V2Request:
    """Validate an infer body (and its ``Inference-Header-Content-Length`` value) for ``manifest``.

    Raises:
        ServiceError: 400 for a malformed header length or a header that is not JSON, 413 for too
            many observations, 422 for every other mistake, naming the field (a 422 is answered
            as 400 on ``/v2``, see :func:`service.errors.error_response`).
    """
    header, tensor_bytes = split_binary_body(body, header_length)
    payload = parse_json_object(header)
    _refuse_unknown(payload, _REQUEST_FIELDS, "")
    if "id" in payload and not isinstance(payload["id"], str):
        raise invalid("id must be a string")
    _check_named_model(payload, manifest)
    inputs = payload.get("inputs")
    if not isinstance(inputs, list) or len(inputs) != 1 or not isinstance(inputs[0], dict):
        raise invalid(f"inputs must be a list with one tensor named {INPUT_NAME!r}")
    tensor = inputs[0]
    if tensor.get("name") != INPUT_NAME:
        raise invalid(f"inputs[0].name is {tensor.get('name')!r}; expected {INPUT_NAME!r}")
    _refuse_unknown(tensor, _INPUT_FIELDS, f" in {_WHERE}")
    observations = parse_tensor(
        tensor.get("data"),
        tensor.get("shape"),
        tensor.get("datatype"),
        manifest,
        max_batch,
        raw=_input_bytes(tensor, tensor_bytes),
    )
    parameters = parse_params(payload.get("parameters"), "parameters")
    call = InferenceCall(
        observations=observations,
        strategy=resolve_strategy(parameters.get("strategy"), manifest, default_strategy),
        params=_strategy_params(parameters),
        members=False,
    )
    binary_default = parameters.get("binary_data_output", False)
    if not isinstance(binary_default, bool):
        raise invalid("parameters.binary_data_output must be true or false")
    outputs = _wanted_outputs(payload.get("outputs"), manifest, binary_default)
    return V2Request(call, outputs, payload.get("id"))


def _check_named_model(payload: Mapping[str, Any], manifest: Manifest) -> None:
    """Refuse a body whose ``model_name`` / ``model_version`` is not the model the path addresses.

    The path already chose ``manifest`` (and checked a ``/versions/{version}`` against it), so
    both must equal the manifest's; a body naming another model is a client's mistake, never
    answered with this one.
    """
    for field, served in (("model_name", manifest.name), ("model_version", manifest.version)):
        if field not in payload:
            continue
        named = payload[field]
        if not isinstance(named, str):
            raise invalid(f"{field} must be a string")
        if named != served:
            raise invalid(
                f"{field} is {named[:_SHOWN_CHARS]!r} but this path serves {served!r}; "
                f"send the path's {field.removeprefix('model_')} or leave {field} out"
            )


def _strategy_params(parameters: Mapping[str, Any]) -> dict[str, Any]:
    """The strategy's params among the request ``parameters`` (``weights`` read from its string)."""
    sequence_id = parameters.get("sequence_id", 0)
    if sequence_id not in (0, "") or type(sequence_id) is bool:
        raise invalid(
            f"parameters.sequence_id is {sequence_id!r}; Chorus models are stateless, so "
            "sequences are not supported (send 0 or leave it out)"
        )
    for flag in ("sequence_start", "sequence_end"):
        if parameters.get(flag, False) is not False:
            raise invalid(
                f"parameters.{flag} is {parameters[flag]!r}; Chorus models are stateless, so "
                "sequences are not supported (send false or leave it out)"
            )
    params = {k: v for k, v in parameters.items() if k not in PROTOCOL_PARAMETERS}
    weights = params.get(WEIGHTS_PARAMETER)
    if isinstance(weights, str):
        params[WEIGHTS_PARAMETER] = parse_weights(weights)
    return params


def parse_weights(text: str) -> list[float]:
    """``parameters.weights`` as numbers: ``"0.4,0.3,0.2,0.1"`` or ``"[0.4, 0.3, 0.2, 0.1]"``.

    Their count and range are the strategy's to check (:mod:`bundles.aggregation`).
    """
    try:
        if text.lstrip().startswith("["):
            values = json.loads(text)
            if isinstance(values, list) and set(map(type, values)) <= NUMBER_TYPES:
                return [float(v) for v in values]
        else:
            items = text.split(",")
            # float() also reads Python's own literals ("1_0" is 10, "inf", "nan"): only decimal
            # numbers as JSON writes them are weights.
            if all(_DECIMAL.fullmatch(item.strip()) for item in items):
                return [float(item) for item in items]
    except (ValueError, OverflowError, RecursionError):  # not numbers, or beyond a float
        pass
    raise invalid(
        f"parameters.{WEIGHTS_PARAMETER} is {text[:_SHOWN_CHARS]!r}; expected numbers separated "
        "by commas ('0.4,0.3,0.2,0.1') or a JSON array of numbers ('[0.4, 0.3, 0.2, 0.1]')"
    )


def check_version(manifest: Manifest, version: str) -> None:
    """Refuse a ``/versions/{version}`` path naming a version the bundle does not serve (404)."""
    if version != manifest.version:
        raise ServiceError(
            404,
            UNKNOWN_VERSION,
            f"model {manifest.name!r} has no version {version!r}; it serves {manifest.version!r}",
        )


def split_binary_body(body: bytes, header_length: str | None) -> tuple[bytes, bytes | None]:
    """Split a body into its JSON header and the binary tensor bytes after it.

    Without the ``Inference-Header-Content-Length`` header the whole body is JSON (``None`` bytes).

    Raises:
        ServiceError: 400 when the header is not a decimal byte count (ASCII digits only: ``'²'``
            passes ``str.isdigit``), 422 when it counts more bytes than the body has.
    """
    if header_length is None:
        return body, None
    if (
        not header_length.isascii()
        or not header_length.isdigit()
        or len(header_length) > _HEADER_LENGTH_DIGITS
    ):
        raise ServiceError(
            400,
            INVALID_REQUEST,
            f"{HEADER_LENGTH} is {header_length[:_SHOWN_CHARS]!r}; expected the byte length of "
            f"the JSON header in decimal digits (at most {_HEADER_LENGTH_DIGITS})",
        )
    length = int(header_length)
    if length > len(body):
        raise invalid(
            f"{HEADER_LENGTH} is {header_length!r}; expected the byte length of the JSON header, "
            f"at most the body's {len(body)} bytes"
        )
    return body[:length], body[length:]


def parse_tensor(
    data: Any,
    shape: Any,
    datatype: Any,
    manifest: Manifest,
    max_batch: int,
    *,
    raw: bytes | None = None,
) -> Float32Array:
    """The ``observation`` input → ``[B, F]``.

    Its values are ``data`` (flat row-major or nested), or with the binary tensor data extension
    ``raw``: little-endian, row-major, in ``datatype``'s native size.
    """
    if datatype not in ("FP32", "FP64"):
        raise invalid(f"{_WHERE}.datatype is {datatype!r}; expected 'FP32' (or 'FP64')")
    if (
        not isinstance(shape, list)
        or len(shape) != 2
        or not all(type(n) is int for n in shape)
        or shape[1] != manifest.obs_dim
        or shape[0] < 1
    ):
        raise invalid(f"{_WHERE}.shape is {shape!r}; expected [batch, {manifest.obs_dim}]")
    if shape[0] > max_batch:
        raise ServiceError(
            413,
            BATCH_TOO_LARGE,
            f"{_WHERE} has {shape[0]} observations; the limit is {max_batch} (CHORUS_MAX_BATCH)",
        )
    if raw is not None:
        return _binary_rows(raw, datatype, shape)
    if not isinstance(data, list):
        raise invalid(f"{_WHERE}.data must be a list of numbers")
    nested = [type(row) is list for row in data]
    if any(nested) and not all(nested):
        raise invalid(f"{_WHERE}.data must be flat (row-major) or one list per observation")
    if data and nested[0]:
        # Ragged rows could add up to the right count with values in the wrong columns.
        ragged = next((i for i, row in enumerate(data) if len(row) != shape[1]), None)
        if ragged is not None:
            raise invalid(
                f"{_WHERE}.data[{ragged}] has {len(data[ragged])} values; shape {shape} needs "
                f"{shape[1]} in each of its {len(data)} rows"
            )
    flat = list(chain.from_iterable(data)) if data and nested[0] else data
    if len(flat) != shape[0] * shape[1]:
        raise invalid(
            f"{_WHERE}.data has {len(flat)} values; shape {shape} needs {shape[0] * shape[1]}"
        )
    if not set(map(type, flat)) <= NUMBER_TYPES:
        raise_first_non_number(flat, f"{_WHERE}.data")
    values = finite_float32(float64(flat, f"{_WHERE}.data"), flat, f"{_WHERE}.data")
    return values.reshape(shape[0], shape[1])


def _refuse_unknown(fields: dict[str, Any], known: tuple[str, ...], where: str) -> None:
    unknown = set(fields) - set(known)
    if unknown:
        raise invalid(f"unknown field {sorted(unknown)[0]!r}{where}; expected {', '.join(known)}")


def _input_bytes(tensor: dict[str, Any], tensor_bytes: bytes | None) -> bytes | None:
    """The binary data of the (only) input, or ``None`` when it comes as JSON ``data``."""
    parameters = parse_params(tensor.get("parameters"), f"{_WHERE}.parameters")
    size = parameters.get("binary_data_size")
    if size is None:
        if tensor_bytes:
            raise invalid(
                f"the body has {len(tensor_bytes)} bytes after the JSON header but no input "
                "declares parameters.binary_data_size"
            )
        return None
    if type(size) is not int or size < 0:
        raise invalid(f"{_WHERE}.parameters.binary_data_size must be a byte count, got {size!r}")
    if tensor_bytes is None:
        raise invalid(
            f"{_WHERE}.parameters.binary_data_size needs the {HEADER_LENGTH} header giving the "
            "JSON header's length"
        )
    if "data" in tensor:
        raise invalid(f"{_WHERE} has both data and parameters.binary_data_size; send one")
    if size != len(tensor_bytes):
        raise invalid(
            f"{_WHERE}.parameters.binary_data_size is {size} but {len(tensor_bytes)} bytes follow "
            "the JSON header"
        )
    return tensor_bytes


def _binary_rows(raw: bytes, datatype: str, shape: list[int]) -> Float32Array:
    """Binary tensor data → finite float32 ``shape``, naming the first bad value."""
    dtype = np.dtype("<f4" if datatype == "FP32" else "<f8")
    expected = shape[0] * shape[1] * dtype.itemsize
    if len(raw) != expected:
        raise invalid(
            f"{_WHERE} has {len(raw)} bytes of binary data; "
            f"{datatype} shape {shape} needs {expected}"
        )
    values = np.frombuffer(raw, dtype=dtype)
    if dtype.itemsize == 4 and np.isfinite(values).all():  # float32 cannot exceed its own range
        return values.astype(np.float32).reshape(shape)  # a native-order, writable copy
    field = f"{_WHERE} binary data"
    return finite_float32(values.astype(np.float64), values, field).reshape(shape)


def available_outputs(manifest: Manifest) -> dict[str, int]:
    """Output name → its width (second dimension)."""
    widths = {"action": manifest.action_dim, "action_std": manifest.action_dim}
    if manifest.stochastic:
        widths["sigma_cv"] = manifest.action_dim
    widths["weights"] = manifest.n_members
    if manifest.planner_blend is not None:  # planner.onnx or price_planner.npz
        widths["planner_action"] = manifest.action_dim
        widths["member_action_std"] = manifest.action_dim
        if manifest.stochastic:
            widths["member_sigma_cv"] = manifest.action_dim
    return widths


def _wanted_outputs(
    requested: Any, manifest: Manifest, binary_default: bool
) -> list[tuple[str, bool]]:
    """(name, as binary) of each output to send; ``binary_default`` unless the output says."""
    available = available_outputs(manifest)
    if requested is None:
        return [(name, binary_default) for name in available]
    if not isinstance(requested, list) or not all(
        isinstance(o, dict) and isinstance(o.get("name"), str) for o in requested
    ):
        raise invalid("outputs must be a list of objects with a name")
    wanted = []
    for output in requested:
        name = output["name"]
        if name not in available:
            raise invalid(f"output {name!r} does not exist; available: {', '.join(available)}")
        _refuse_unknown(output, _OUTPUT_FIELDS, f" in outputs[{name}]")
        parameters = parse_params(output.get("parameters"), f"outputs[{name}].parameters")
        binary = parameters.get("binary_data", binary_default)
        if not isinstance(binary, bool):
            raise invalid(f"outputs[{name}].parameters.binary_data must be true or false")
        wanted.append((name, binary))
    return wanted


# --- responses -----------------------------------------------------------------------------------


def render_infer(prediction: Prediction, manifest: Manifest, request: V2Request) -> V2Answer:
    """The infer answer: the JSON header, then the outputs asked for as binary data, if any."""
    values = {
        "action": prediction.aggregate.action,
        "action_std": prediction.diversity.action_std,
        "sigma_cv": prediction.diversity.sigma_cv,
        "weights": prediction.aggregate.weights,
        "planner_action": prediction.outputs.planner_actions,
        "member_action_std": prediction.member_diversity.action_std,
        "member_sigma_cv": prediction.member_diversity.sigma_cv,
    }
    body: dict[str, Any] = {"model_name": manifest.name, "model_version": manifest.version}
    if request.id is not None:
        body["id"] = request.id
    body["parameters"] = {"strategy": prediction.strategy}
    tensors = [_tensor(name, values[name], binary) for name, binary in request.outputs]
    body["outputs"] = [meta for meta, _ in tensors]
    blobs = [blob for _, blob in tensors if blob is not None]
    json_header = dumps(body)
    if not blobs:
        return V2Answer(json_header, None)
    return V2Answer(b"".join([json_header, *blobs]), len(json_header))


def _tensor(
    name: str, values: NDArray[Any] | None, binary: bool
) -> tuple[dict[str, Any], bytes | None]:
    """An output's ``$response_output`` and, sent as binary data, its bytes.

    JSON data is rounded like every response number (:func:`service.payloads.rounded`); binary
    data is the float32 values themselves, little-endian and row-major.
    """
    assert values is not None  # available_outputs lists only outputs this bundle produces
    meta: dict[str, Any] = {"name": name, "shape": list(values.shape), "datatype": "FP32"}
    if not binary:
        meta["data"] = rounded(values).ravel()
        return meta, None
    blob = np.ascontiguousarray(values, dtype="<f4").tobytes()
    meta["parameters"] = {"binary_data_size": len(blob)}
    return meta, blob


def model_metadata(manifest: Manifest) -> dict[str, Any]:
    """The ``$metadata_model_response`` of a bundle: name, versions, platform, tensors."""
    batch_dim = -1  # v2 metadata marks a variable-size dimension with -1
    return {
        "name": manifest.name,
        "versions": [manifest.version],
        "platform": PLATFORM,
        "inputs": [_tensor_meta(INPUT_NAME, [batch_dim, manifest.obs_dim])],
        "outputs": [
            _tensor_meta(output, [batch_dim, width])
            for output, width in available_outputs(manifest).items()
        ],
    }


def server_metadata() -> dict[str, Any]:
    """The ``$metadata_server_response``: name, version and extensions of the server."""
    return {"name": SERVER_NAME, "version": version(), "extensions": list(EXTENSIONS)}


def _tensor_meta(name: str, shape: list[int]) -> dict[str, Any]:
    return {"name": name, "datatype": "FP32", "shape": shape}
