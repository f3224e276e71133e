"""What the OpenAPI document says about the inference routes, which FastAPI cannot infer.

The inference routes are :class:`service.routing.DirectRoute` s: their bodies are read by the
protocol codecs (`service.protocols`), so FastAPI does not see the body models in the route
signatures. They are attached with ``openapi_extra`` (request bodies, via :func:`request_body` and
:func:`install_request_schemas`) and ``responses`` (response bodies), so ``/docs`` describes every
field. The service tests validate real responses against the models, which keeps the
documentation and the code in step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI
from pydantic import BaseModel, Field

from service.protocols.v1 import ActBatchRequest, ActRequest
from service.protocols.v2 import InferRequest

_REF = "#/components/schemas/{model}"


class ErrorDetail(BaseModel):
    code: str = Field(description="Machine-readable error code, e.g. invalid_request.")
    message: str = Field(description="What was wrong, naming the field and what was expected.")


class ErrorBody(BaseModel):
    """Every 4xx and 5xx answer."""

    error: ErrorDetail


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
