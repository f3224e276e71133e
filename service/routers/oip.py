"""The Open Inference Protocol (KServe v2) REST subset, so standard inference clients work.

Implemented: server live/ready, model metadata, model ready and infer, for the un-versioned paths.
One input tensor ``observation`` (FP32 ``[batch, obs_dim]``, ``data`` flat row-major or nested);
``parameters.strategy`` picks the strategy and the other request ``parameters`` are its params
(``radius``, ``dimension``, ``weights``). Outputs ``action``, ``action_std`` and (stochastic
bundles) ``sigma_cv``, each FP32 ``[batch, action_dim]``; ``weights`` ``[batch, members]`` on
request. Errors use the service-wide ``{"error": {"code", "message"}}`` body.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from numpy.typing import NDArray
from starlette.responses import JSONResponse, Response

from service.auth import require_inference_key
from service.bundle import INPUT_NAME, Manifest
from service.deps import InferenceDep, RegistryDep
from service.errors import INVALID_REQUEST, ChorusError
from service.payloads import (
    InferenceRequest,
    dumps,
    parse_json_object,
    parse_params,
    parse_v2_tensor,
    resolve_strategy,
    to_json_numbers,
)
from service.runtime import Prediction
from service.serving import lookup, predict

router = APIRouter(prefix="/v2", tags=["v2"])
INFERENCE = [Depends(require_inference_key)]

INFER = "/v2/models/{name}/infer"
PLATFORM = "onnxruntime_onnx"
PROTOCOL_PARAMETERS = frozenset({"strategy", "content_type", "binary_data_output"})
"""Request parameters that are not strategy params (the last two come from common v2 clients)."""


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


@router.post("/models/{name}/infer")
async def infer(name: str, request: Request, serving: InferenceDep) -> Response:
    """Run the ensemble on an ``observation`` tensor."""
    runtime = lookup(serving.registry, name, request)
    manifest = runtime.manifest
    payload = parse_json_object(await request.body())
    settings = serving.settings
    call, wanted = _parse_infer(payload, manifest, settings.default_strategy, settings.max_batch)
    prediction = await predict(runtime, call, request, INFER)
    outputs = _outputs(prediction)
    body: dict[str, Any] = {"model_name": manifest.name, "model_version": manifest.version}
    if "id" in payload:
        body["id"] = payload["id"]
    body["parameters"] = {"strategy": call.strategy}
    body["outputs"] = [_tensor(output, outputs[output]) for output in wanted]
    return Response(dumps(body), media_type="application/json")


def _parse_infer(
    payload: dict[str, Any], manifest: Manifest, default_strategy: str | None, max_batch: int
) -> tuple[InferenceRequest, list[str]]:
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
        tensor.get("data"), tensor.get("shape"), tensor.get("datatype"), manifest, max_batch
    )
    parameters = parse_params(payload.get("parameters"), "parameters")
    params = {k: v for k, v in parameters.items() if k not in PROTOCOL_PARAMETERS}
    call = InferenceRequest(
        observations=observations,
        strategy=resolve_strategy(parameters.get("strategy"), manifest, default_strategy),
        params=params,
        members=False,
    )
    return call, _wanted_outputs(payload.get("outputs"), manifest)


def _available_outputs(manifest: Manifest) -> dict[str, int]:
    """Output name → its width (second dimension)."""
    widths = {"action": manifest.action_dim, "action_std": manifest.action_dim}
    if manifest.stochastic:
        widths["sigma_cv"] = manifest.action_dim
    widths["weights"] = manifest.n_members
    return widths


def _wanted_outputs(requested: Any, manifest: Manifest) -> list[str]:
    available = _available_outputs(manifest)
    if requested is None:
        return [name for name in available if name != "weights"]
    if not isinstance(requested, list) or not all(
        isinstance(o, dict) and isinstance(o.get("name"), str) for o in requested
    ):
        raise _invalid("outputs must be a list of objects with a name")
    names = [o["name"] for o in requested]
    for output in names:
        if output not in available:
            raise _invalid(f"output {output!r} does not exist; available: {', '.join(available)}")
    return names


def _outputs(prediction: Prediction) -> dict[str, NDArray[Any] | None]:
    return {
        "action": prediction.aggregate.action,
        "action_std": prediction.diversity.action_std,
        "sigma_cv": prediction.diversity.sigma_cv,
        "weights": prediction.aggregate.weights,
    }


def _tensor(name: str, values: NDArray[Any] | None) -> dict[str, Any]:
    assert values is not None  # _available_outputs lists only outputs this bundle produces
    return {
        "name": name,
        "shape": list(values.shape),
        "datatype": "FP32",
        "data": to_json_numbers(values.ravel()),
    }


def _tensor_meta(name: str, shape: list[int]) -> dict[str, Any]:
    return {"name": name, "datatype": "FP32", "shape": shape}


def _invalid(message: str) -> ChorusError:
    return ChorusError(422, INVALID_REQUEST, message)
