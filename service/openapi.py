"""The OpenAPI document: what FastAPI cannot infer, and what it would get wrong.

* **Bodies of the inference routes.** They are :class:`service.routing.DirectRoute` s whose bodies
  the protocol codecs (`service.protocols`) read, so FastAPI does not see the body models in the
  route signatures. They are attached with ``openapi_extra`` (request bodies: :func:`request_body`)
  and ``responses`` (:func:`responses`), and :func:`install_openapi` publishes the request models.
* **Operation ids** are the endpoint functions' names (``act``, ``list_models``, ``infer``), not
  FastAPI's ``act_v1_models__name__act_post``, so a generated client reads as the API does.
* **Errors** are documented as the server sends them: ``{"error": {"code", "message"}}`` (and
  under ``/v2`` the protocol's ``{"error": "<message>"}``), for 4XX and 500, replacing the
  ``HTTPValidationError`` 422 body that FastAPI documents and this server never sends.
* **Security**: a ``bearer`` scheme (``Authorization: Bearer <key>``), required by the admin
  routes and, when the server has API keys, by the inference routes.

``tests/service/test_openapi.py`` generates a client from the document and drives a real server
with it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from fastapi import APIRouter, FastAPI
from fastapi.routing import APIRoute
from pydantic import BaseModel, Field

from service.auth import require_admin_key, require_inference_key
from service.errors import ERROR_CODE_HEADER, is_oip
from service.middleware import UNMETERED_PATHS
from service.protocols import v2
from service.protocols.v1 import ActBatchRequest, ActRequest
from service.routing import DirectRoute

_REF = "#/components/schemas/{model}"
BEARER = "bearer"
"""Name of the security scheme."""
_FASTAPI_VALIDATION_SCHEMAS = ("HTTPValidationError", "ValidationError")


class ErrorDetail(BaseModel):
    code: str = Field(description="Machine-readable error code, e.g. invalid_request.")
    message: str = Field(description="What was wrong, naming the field and what was expected.")


class ErrorBody(BaseModel):
    """Every 4xx and 5xx answer outside ``/v2``."""

    error: ErrorDetail


REQUEST_MODELS: tuple[type[BaseModel], ...] = (ActRequest, ActBatchRequest, v2.InferRequest)
"""Models referenced by :func:`request_body`; :func:`install_openapi` publishes them."""


def operation_id(route: APIRoute) -> str:
    """A route's OpenAPI operation id: its endpoint function's name (FastAPI's ``name``)."""
    return route.name


def request_body(model: type[BaseModel], *, binary: bool = False) -> dict[str, Any]:
    """``openapi_extra`` documenting ``model`` as the JSON request body of a route.

    Args:
        model: One of :data:`REQUEST_MODELS`.
        binary: Also describe the binary tensor data extension. In words only, as the protocol's
            own OpenAPI file does: a second request content type makes generated clients fail
            (openapi-python-client writes an ``infer`` that cannot be imported).
    """
    schema = {"$ref": _REF.format(model=model.__name__)}
    body: dict[str, Any] = {"required": True, "content": {"application/json": {"schema": schema}}}
    if binary:
        body["description"] = (
            f"{model.__name__} as JSON; or, with the binary tensor data extension, an "
            "Inference-Header-Content-Length header giving the length of that JSON, which then "
            "declares each binary input's parameters.binary_data_size, and the input tensors' "
            "raw bytes after it (little-endian, row-major)."
        )
    return {"requestBody": body}


def responses(model: type[BaseModel]) -> dict[int | str, dict[str, Any]]:
    """``responses`` of a route answering ``model`` on success (its errors are added for all)."""
    return {200: {"model": model}}


def install_openapi(
    app: FastAPI, routers: Iterable[APIRouter], *, inference_needs_key: bool
) -> None:
    """Make ``app.openapi()`` the document this module describes.

    Args:
        app: The Chorus app, with ``routers`` included.
        routers: Every router of the app (their routes tell which operations need which key).
        inference_needs_key: Whether the server has API keys (then inference needs one).
    """
    generate: Callable[[], dict[str, Any]] = app.openapi
    keys = _keys_by_operation(routers)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        document = generate()
        components = document.setdefault("components", {})
        schemas = components.setdefault("schemas", {})
        published: tuple[type[BaseModel], ...] = (*REQUEST_MODELS, ErrorBody, v2.OipError)
        for model in published:
            schema = model.model_json_schema(ref_template=_REF)
            schemas.update(schema.pop("$defs", {}))
            schemas[model.__name__] = schema
        for name in _FASTAPI_VALIDATION_SCHEMAS:
            schemas.pop(name, None)
        components["securitySchemes"] = {
            BEARER: {
                "type": "http",
                "scheme": "bearer",
                "description": "Authorization: Bearer <key>: a key of CHORUS_API_KEYS for "
                "inference and model metadata, of CHORUS_ADMIN_KEYS for reloads.",
            }
        }
        seen: set[str] = set()
        for path, operations in document["paths"].items():
            for operation in operations.values():
                name = operation["operationId"]
                if name in seen:
                    raise ValueError(f"operation id {name!r} is used twice (again on {path})")
                seen.add(name)
                _document_errors(operation, path)
                security = _security(keys.get(name), inference_needs_key)
                if security is not None:
                    operation["security"] = security
        app.openapi_schema = document
        return document

    app.openapi = openapi  # type: ignore[method-assign]


def _keys_by_operation(routers: Iterable[APIRouter]) -> dict[str, str]:
    """Operation id → ``"admin"`` or ``"inference"``, for the operations that check a key."""
    keys = {}
    for router in routers:
        for route in router.routes:
            if not isinstance(route, APIRoute):
                continue
            checks = {dependency.call for dependency in route.dependant.dependencies}
            if require_admin_key in checks:
                keys[operation_id(route)] = "admin"
            elif isinstance(route, DirectRoute) or require_inference_key in checks:
                keys[operation_id(route)] = "inference"  # direct routes check it themselves
    return keys


def _document_errors(operation: dict[str, Any], path: str) -> None:
    """Replace FastAPI's 422 with the error bodies this server sends."""
    answers = operation.setdefault("responses", {})
    answers.pop("422", None)
    if path in UNMETERED_PATHS:
        return  # the probes and the scrape always answer
    body = v2.OipError if is_oip(path) else ErrorBody
    content = {"application/json": {"schema": {"$ref": _REF.format(model=body.__name__)}}}
    headers = {
        ERROR_CODE_HEADER: {
            "description": "The machine-readable error code.",
            "schema": {"type": "string"},
        }
    }
    statuses = "400" if is_oip(path) else "400 or 422"
    answers.setdefault(
        "4XX",
        {
            "description": f"A client mistake: {statuses} (the message names the field), "
            "401/403 (key), 404 (model or version), 413 (size).",
            "content": content,
            "headers": headers,
        },
    )
    answers.setdefault(
        "500", {"description": "An internal error (the server log has it).", "content": content}
    )


def _security(key: str | None, inference_needs_key: bool) -> list[dict[str, list[str]]] | None:
    if key == "admin" or (key == "inference" and inference_needs_key):
        return [{BEARER: []}]
    if key == "inference":
        return [{}, {BEARER: []}]  # an empty requirement: a server without API keys
    return None
