"""Request and response bodies of the inference endpoints, for the OpenAPI document only.

The inference routes are :class:`service.routing.DirectRoute` s: :mod:`service.payloads` validates
their bodies by hand (faster, with messages that name the field), so FastAPI does not see these
models in the route signatures. They are attached with ``openapi_extra`` (request bodies, via
:func:`request_body` and :func:`install_request_schemas`) and ``responses`` (response bodies), so
``/docs`` describes every field. The service tests validate real responses against them, which
keeps the documentation and the code in step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI
from pydantic import BaseModel, Field

from service.aggregation import STRATEGIES

_REF = "#/components/schemas/{model}"
_STRATEGY = Field(
    default=None,
    description="Aggregation strategy; absent: the server or bundle default.",
    json_schema_extra={"enum": list(STRATEGIES)},
)
_PARAMS = Field(
    default=None,
    description="Strategy parameters: radius (density), weights (weighted), dimension "
    "(majority_direction).",
)

Observation = list[float] | dict[str, float]
"""Raw observation values in graph order, or an object keyed by observation name."""


class ErrorDetail(BaseModel):
    code: str = Field(description="Machine-readable error code, e.g. invalid_request.")
    message: str = Field(description="What was wrong, naming the field and what was expected.")


class ErrorBody(BaseModel):
    """Every 4xx and 5xx answer."""

    error: ErrorDetail


class ActRequest(BaseModel):
    """Body of ``POST /v1/models/{name}/act``."""

    observation: Observation
    strategy: str | None = _STRATEGY
    params: dict[str, Any] | None = _PARAMS
    members: bool = Field(default=False, description="Also return every member's action and σ.")


class ActBatchRequest(BaseModel):
    """Body of ``POST /v1/models/{name}/act/batch``."""

    observations: list[Observation] = Field(min_length=1)
    strategy: str | None = _STRATEGY
    params: dict[str, Any] | None = _PARAMS
    members: bool = Field(default=False, description="Also return every member's action and σ.")


class ModelRef(BaseModel):
    name: str
    version: str


class ActDiversity(BaseModel):
    action_std: list[float] = Field(description="D^a per action dimension (paper 000, eq. 5).")
    sigma_cv: list[float] | None = Field(
        description="D^σ per action dimension (eq. 7); null for deterministic members."
    )


class MemberAction(BaseModel):
    action: list[float]
    sigma: list[float] | None


class ActResponse(BaseModel):
    """Answer of ``POST /v1/models/{name}/act``."""

    action: list[float]
    strategy: str
    model: ModelRef
    diversity: ActDiversity
    weights: list[float] | None = Field(description="Weight each member got in the action.")
    members: list[MemberAction] | None


class BatchDiversity(BaseModel):
    action_std: list[list[float]]
    sigma_cv: list[list[float]] | None


class ActBatchResponse(BaseModel):
    """Answer of ``POST /v1/models/{name}/act/batch``: one row per observation."""

    actions: list[list[float]]
    strategy: str
    model: ModelRef
    diversity: BatchDiversity
    weights: list[list[float]] | None
    members: list[list[MemberAction]] | None


class InferInput(BaseModel):
    """An Open Inference Protocol ``$request_input``."""

    name: str = Field(description="Always 'observation'.")
    shape: list[int] = Field(description="[batch, obs_dim]")
    datatype: str = Field(description="'FP32' (or 'FP64').")
    parameters: dict[str, Any] | None = Field(
        default=None,
        description="binary_data_size: bytes of this tensor after the JSON header (binary "
        "tensor data extension; then there is no data).",
    )
    data: list[Any] | None = Field(default=None, description="Row-major values, flat or nested.")


class InferRequestedOutput(BaseModel):
    """An Open Inference Protocol ``$request_output``."""

    name: str = Field(description="action, action_std, sigma_cv or weights.")
    parameters: dict[str, Any] | None = Field(
        default=None, description="binary_data: true to receive this output as raw bytes."
    )


class InferRequest(BaseModel):
    """Body (or JSON header of the binary body) of ``POST /v2/models/{name}/infer``."""

    id: str | None = None
    parameters: dict[str, Any] | None = Field(
        default=None,
        description="strategy, the strategy's params, and binary_data_output (all outputs as "
        "raw bytes).",
    )
    inputs: list[InferInput] = Field(min_length=1, max_length=1)
    outputs: list[InferRequestedOutput] | None = None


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


REQUEST_MODELS: tuple[type[BaseModel], ...] = (ActRequest, ActBatchRequest, InferRequest)
"""Models referenced by :func:`request_body`; :func:`install_request_schemas` publishes them."""


def request_body(model: type[BaseModel], *, binary: bool = False) -> dict[str, Any]:
    """``openapi_extra`` documenting ``model`` as the JSON request body of a route.

    Args:
        model: One of :data:`REQUEST_MODELS`.
        binary: Also document the binary tensor data extension body (JSON header + raw bytes).
    """
    schema = {"$ref": _REF.format(model=model.__name__)}
    content: dict[str, Any] = {"application/json": {"schema": schema}}
    if binary:
        content["application/octet-stream"] = {
            "schema": {
                "type": "string",
                "format": "binary",
                "description": f"{model.__name__} JSON of Inference-Header-Content-Length bytes, "
                "then each binary input tensor, little-endian, row-major.",
            }
        }
    return {"requestBody": {"required": True, "content": content}}


def responses(model: type[BaseModel]) -> dict[int | str, dict[str, Any]]:
    """``responses`` for a route answering ``model`` on success and :class:`ErrorBody` otherwise."""
    return {
        200: {"model": model},
        "4XX": {"model": ErrorBody, "description": "A client mistake, named in the message."},
    }


def install_request_schemas(app: FastAPI) -> None:
    """Add :data:`REQUEST_MODELS` (and the models they nest) to the app's OpenAPI components."""
    generate: Callable[[], dict[str, Any]] = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        document = generate()
        schemas = document.setdefault("components", {}).setdefault("schemas", {})
        for model in REQUEST_MODELS:
            schema = model.model_json_schema(ref_template=_REF)
            schemas.update(schema.pop("$defs", {}))
            schemas[model.__name__] = schema
        app.openapi_schema = document
        return document

    app.openapi = openapi  # type: ignore[method-assign]
