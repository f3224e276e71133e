"""The Open Inference Protocol (KServe v2) REST subset, so standard inference clients work.

Implemented: server live/ready, model metadata, model ready and infer, for the un-versioned paths.
One input tensor ``observation`` (FP32 ``[batch, obs_dim]``, ``data`` flat row-major or nested);
``parameters.strategy`` picks the strategy and the other request ``parameters`` are its params
(``radius``, ``dimension``, ``weights``). Outputs ``action``, ``action_std`` and (stochastic
bundles) ``sigma_cv``, each FP32 ``[batch, action_dim]``; ``weights`` ``[batch, members]`` on
request. Errors use the service-wide ``{"error": {"code", "message"}}`` body.

The binary tensor data extension is supported on ``infer``: with an
``Inference-Header-Content-Length`` header, the body is that many bytes of JSON followed by the
input's raw little-endian, row-major values (its ``parameters.binary_data_size`` bytes, no
``data``). Outputs are sent as raw float32 after the JSON header of the answer when the request's
``parameters.binary_data_output`` or an output's ``parameters.binary_data`` is true; the answer
then carries the same header and ``application/octet-stream``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, Request
from numpy.typing import NDArray
from starlette.responses import JSONResponse, Response

from service.auth import require_inference_key
from service.bundle import INPUT_NAME, Manifest
from service.deps import RegistryDep, authorised
from service.errors import INVALID_REQUEST, ChorusError
from service.payloads import (
    InferenceRequest,
    dumps,
    parse_json_object,
    parse_params,
    parse_v2_tensor,
    resolve_strategy,
    rounded,
)
from service.routing import DirectRoute
from service.runtime import Prediction
from service.schemas import InferRequest, InferResponse, request_body, responses
from service.serving import lookup, predict

inference = APIRouter(prefix="/v2", tags=["v2"], route_class=DirectRoute)
"""The hot route: it checks the key and validates the body itself (see `DirectRoute`)."""
router = APIRouter(prefix="/v2", tags=["v2"])
INFERENCE = [Depends(require_inference_key)]

INFER = "/v2/models/{name}/infer"
PLATFORM = "onnxruntime_onnx"
PROTOCOL_PARAMETERS = frozenset({"strategy", "content_type", "binary_data_output"})
"""Request parameters that are not strategy params (the last two come from common v2 clients)."""
HEADER_LENGTH = "Inference-Header-Content-Length"
"""Binary tensor data extension: length of the JSON header that starts the body."""
BINARY_MEDIA_TYPE = "application/octet-stream"


@router.get("/health/live")
async def server_live() -> dict[str, bool]:
    """The server is up."""
    return {"live": True}


@router.get("/health/ready")
async def server_ready(registry: RegistryDep) -> JSONResponse:
    """Every bundle is loaded (200) or not (503)."""
    return JSONResponse({"ready": registry.ready}, status_code=200 if registry.ready else 503)


@router.get("/models/{name}", dependencies=INFERENCE)
async def model_metadata(name: str, request: Request, registry: RegistryDep) -> dict[str, Any]:
    """Name, versions, platform and the input/output tensors of one model."""
    manifest = lookup(registry, name, request).manifest
    batch_dim = -1  # v2 metadata marks a variable-size dimension with -1
    return {
        "name": manifest.name,
        "versions": [manifest.version],
        "platform": PLATFORM,
        "inputs": [_tensor_meta(INPUT_NAME, [batch_dim, manifest.obs_dim])],
        "outputs": [
            _tensor_meta(output, [batch_dim, width])
            for output, width in _available_outputs(manifest).items()
        ],
    }


@router.get("/models/{name}/ready", dependencies=INFERENCE)
async def model_ready(name: str, request: Request, registry: RegistryDep) -> dict[str, Any]:
    """200 with ``ready: true`` for a loaded model; unknown models are 404."""
    runtime = lookup(registry, name, request)
    return {"name": name, "ready": runtime.ready}


@inference.post(
    "/models/{name}/infer",
    openapi_extra=request_body(InferRequest, binary=True),
    responses=responses(InferResponse),
    response_class=Response,
)
async def infer(request: Request, name: str) -> Response:
    """Run the ensemble on an ``observation`` tensor (JSON, or binary tensor data extension)."""
    serving = authorised(request)
    runtime = lookup(serving.registry, name, request)
    manifest = runtime.manifest
    header, tensor_bytes = split_binary_body(
        await request.body(), request.headers.get(HEADER_LENGTH)
    )
    payload = parse_json_object(header)
    settings = serving.settings
    call, wanted = _parse_infer(
        payload, manifest, settings.default_strategy, settings.max_batch, tensor_bytes
    )
    prediction = await predict(runtime, call, request, INFER)
    outputs = _outputs(prediction)
    body: dict[str, Any] = {"model_name": manifest.name, "model_version": manifest.version}
    if "id" in payload:
        body["id"] = payload["id"]
    body["parameters"] = {"strategy": call.strategy}
    tensors = [_tensor(output, outputs[output], binary) for output, binary in wanted]
    body["outputs"] = [meta for meta, _ in tensors]
    blobs = [blob for _, blob in tensors if blob is not None]
    json_header = dumps(body)
    if not blobs:
        return Response(json_header, media_type="application/json")
    return Response(
        b"".join([json_header, *blobs]),
        media_type=BINARY_MEDIA_TYPE,
        headers={HEADER_LENGTH: str(len(json_header))},
    )


def split_binary_body(body: bytes, header_length: str | None) -> tuple[bytes, bytes | None]:
    """Split a body into its JSON header and the binary tensor bytes after it.

    Without the ``Inference-Header-Content-Length`` header the whole body is JSON (``None`` bytes).

    Raises:
        ChorusError: 422 when the header is not a length within the body.
    """
    if header_length is None:
        return body, None
    if not header_length.isdigit() or int(header_length) > len(body):
        raise _invalid(
            f"{HEADER_LENGTH} is {header_length!r}; expected the byte length of the JSON header, "
            f"at most the body's {len(body)} bytes"
        )
    length = int(header_length)
    return body[:length], body[length:]


def _parse_infer(
    payload: dict[str, Any],
    manifest: Manifest,
    default_strategy: str | None,
    max_batch: int,
    tensor_bytes: bytes | None,
) -> tuple[InferenceRequest, list[tuple[str, bool]]]:
    """The validated call, and the outputs to send as (name, as binary data)."""
    unknown = set(payload) - {"id", "parameters", "inputs", "outputs"}
    if unknown:
        raise _invalid(
            f"unknown field {sorted(unknown)[0]!r}; expected id, parameters, inputs, outputs"
        )
    if "id" in payload and not isinstance(payload["id"], str):
        raise _invalid("id must be a string")
    inputs = payload.get("inputs")
    if not isinstance(inputs, list) or len(inputs) != 1 or not isinstance(inputs[0], dict):
        raise _invalid(f"inputs must be a list with one tensor named {INPUT_NAME!r}")
    tensor = inputs[0]
    if tensor.get("name") != INPUT_NAME:
        raise _invalid(f"inputs[0].name is {tensor.get('name')!r}; expected {INPUT_NAME!r}")
    observations = parse_v2_tensor(
        tensor.get("data"),
        tensor.get("shape"),
        tensor.get("datatype"),
        manifest,
        max_batch,
        raw=_input_bytes(tensor, tensor_bytes),
    )
    parameters = parse_params(payload.get("parameters"), "parameters")
    params = {k: v for k, v in parameters.items() if k not in PROTOCOL_PARAMETERS}
    call = InferenceRequest(
        observations=observations,
        strategy=resolve_strategy(parameters.get("strategy"), manifest, default_strategy),
        params=params,
        members=False,
    )
    binary_default = parameters.get("binary_data_output", False)
    if not isinstance(binary_default, bool):
        raise _invalid("parameters.binary_data_output must be true or false")
    return call, _wanted_outputs(payload.get("outputs"), manifest, binary_default)


def _input_bytes(tensor: dict[str, Any], tensor_bytes: bytes | None) -> bytes | None:
    """The binary data of the (only) input, or ``None`` when it comes as JSON ``data``."""
    where = "inputs[observation]"
    parameters = parse_params(tensor.get("parameters"), f"{where}.parameters")
    size = parameters.get("binary_data_size")
    if size is None:
        if tensor_bytes:
            raise _invalid(
                f"the body has {len(tensor_bytes)} bytes after the JSON header but no input "
                "declares parameters.binary_data_size"
            )
        return None
    if type(size) is not int or size < 0:
        raise _invalid(f"{where}.parameters.binary_data_size must be a byte count, got {size!r}")
    if tensor_bytes is None:
        raise _invalid(
            f"{where}.parameters.binary_data_size needs the {HEADER_LENGTH} header giving the "
            "JSON header's length"
        )
    if "data" in tensor:
        raise _invalid(f"{where} has both data and parameters.binary_data_size; send one")
    if size != len(tensor_bytes):
        raise _invalid(
            f"{where}.parameters.binary_data_size is {size} but {len(tensor_bytes)} bytes follow "
            "the JSON header"
        )
    return tensor_bytes


def _available_outputs(manifest: Manifest) -> dict[str, int]:
    """Output name → its width (second dimension)."""
    widths = {"action": manifest.action_dim, "action_std": manifest.action_dim}
    if manifest.stochastic:
        widths["sigma_cv"] = manifest.action_dim
    widths["weights"] = manifest.n_members
    return widths


def _wanted_outputs(
    requested: Any, manifest: Manifest, binary_default: bool
) -> list[tuple[str, bool]]:
    """(name, as binary) of each output to send; ``binary_default`` unless the output says."""
    available = _available_outputs(manifest)
    if requested is None:
        return [(name, binary_default) for name in available if name != "weights"]
    if not isinstance(requested, list) or not all(
        isinstance(o, dict) and isinstance(o.get("name"), str) for o in requested
    ):
        raise _invalid("outputs must be a list of objects with a name")
    wanted = []
    for output in requested:
        name = output["name"]
        if name not in available:
            raise _invalid(f"output {name!r} does not exist; available: {', '.join(available)}")
        parameters = parse_params(output.get("parameters"), f"outputs[{name}].parameters")
        binary = parameters.get("binary_data", binary_default)
        if not isinstance(binary, bool):
            raise _invalid(f"outputs[{name}].parameters.binary_data must be true or false")
        wanted.append((name, binary))
    return wanted


def _outputs(prediction: Prediction) -> dict[str, NDArray[Any] | None]:
    return {
        "action": prediction.aggregate.action,
        "action_std": prediction.diversity.action_std,
        "sigma_cv": prediction.diversity.sigma_cv,
        "weights": prediction.aggregate.weights,
    }


def _tensor(
    name: str, values: NDArray[Any] | None, binary: bool
) -> tuple[dict[str, Any], bytes | None]:
    """An output's ``$response_output`` and, sent as binary data, its bytes.

    JSON data is rounded like every response number (:func:`service.payloads.rounded`); binary
    data is the float32 values themselves, little-endian and row-major.
    """
    assert values is not None  # _available_outputs lists only outputs this bundle produces
    meta: dict[str, Any] = {"name": name, "shape": list(values.shape), "datatype": "FP32"}
    if not binary:
        meta["data"] = rounded(values).ravel()
        return meta, None
    blob = np.ascontiguousarray(values, dtype="<f4").tobytes()
    meta["parameters"] = {"binary_data_size": len(blob)}
    return meta, blob


def _tensor_meta(name: str, shape: list[int]) -> dict[str, Any]:
    return {"name": name, "datatype": "FP32", "shape": shape}


def _invalid(message: str) -> ChorusError:
    return ChorusError(422, INVALID_REQUEST, message)
