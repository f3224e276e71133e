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
  routes and, when the server has API keys, by the inference routes. Where a key is optional (the
  inference routes of a server without API keys) the operations inherit the document's
  ``security: [{}, {bearer: []}]`` and carry none of their own, since a generator reads an
  operation's own ``security`` as "needs a key" (openapi-python-client then demands an
  ``AuthenticatedClient``); operations that never check a key say ``security: []``.
* **Headers**: ``X-Request-ID`` (kept when valid, else generated, on every answer),
  ``Chorus-Error-Code`` on every error, and the binary tensor data extension's
  ``Inference-Header-Content-Length`` on the infer routes (request and answer).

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
from service.errors import ERROR_CODE_HEADER, MODEL_ERROR, is_oip
from service.middleware import _VALID_REQUEST_ID, UNMETERED_PATHS
from service.protocols import v2
from service.protocols.v1 import ActBatchRequest, ActRequest
from service.routing import DirectRoute

_REF = "#/components/schemas/{model}"
BEARER = "bearer"
"""Name of the security scheme."""
_FASTAPI_VALIDATION_SCHEMAS = ("HTTPValidationError", "ValidationError")
REQUEST_ID = "X-Request-ID"
_REQUEST_ID_SCHEMA = {"type": "string", "pattern": _VALID_REQUEST_ID.pattern.decode()}
_ERROR_CODE = {
    ERROR_CODE_HEADER: {
        "description": "The machine-readable error code (the body's error.code outside /v2).",
        "schema": {"type": "string"},
    }
}
_BINARY_LENGTH_SCHEMA = {"type": "integer", "minimum": 0}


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
    extra: dict[str, Any] = {"requestBody": body}
    if binary:
        extra["parameters"] = [
            {
                "name": v2.HEADER_LENGTH,
                "in": "header",
                "required": False,
                "description": "Binary tensor data extension: the byte length of the JSON "
                "header that starts the body; the input tensors' raw bytes follow it "
                "(Content-Type application/octet-stream).",
                "schema": _BINARY_LENGTH_SCHEMA,
            }
        ]
    return extra


def responses(model: type[BaseModel], *, binary: bool = False) -> dict[int | str, dict[str, Any]]:
    """``responses`` of a route answering ``model`` on success (its errors are added for all).

    ``binary``: the answer may follow the binary tensor data extension (described in words and
    by its header: a second response content type would make generated clients fail, as a
    second request content type does).
    """
    if not binary:
        return {200: {"model": model}}
    header = {
        v2.HEADER_LENGTH: {
            "description": "Present when outputs were asked for as binary data: the byte length "
            "of the JSON answer that starts the body (Content-Type application/octet-stream); "
            "each such output's raw little-endian float32 values follow, in order, its "
            "parameters.binary_data_size bytes each.",
            "schema": _BINARY_LENGTH_SCHEMA,
        }
    }
    return {
        200: {
            "model": model,
            "description": f"{model.__name__} as JSON, or that JSON then the binary outputs.",
            "headers": header,
        }
    }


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
        optional = False
        for path, operations in document["paths"].items():
            for operation in operations.values():
                name = operation["operationId"]
                if name in seen:
                    raise ValueError(f"operation id {name!r} is used twice (again on {path})")
                seen.add(name)
                _document_errors(operation, path, inference=keys.get(name) == "inference")
                _document_request_id(operation)
                security = _security(keys.get(name), inference_needs_key)
                optional |= security == OPTIONAL_KEY
                if security is not None and security != OPTIONAL_KEY:
                    operation["security"] = security
        if optional:
            # Inherited by the operations with no security of their own: the optional ones. The
            # ones that never check a key must then say so.
            document["security"] = OPTIONAL_KEY
            for operations in document["paths"].values():
                for operation in operations.values():
                    if keys.get(operation["operationId"]) is None:
                        operation["security"] = []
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


def _document_errors(operation: dict[str, Any], path: str, *, inference: bool) -> None:
    """Replace FastAPI's 422 with the error bodies this server sends (and, for the operations
    that run a bundle, its 503)."""
    answers = operation.setdefault("responses", {})
    answers.pop("422", None)
    if path in UNMETERED_PATHS:
        return  # the probes and the scrape always answer
    body = v2.OipError if is_oip(path) else ErrorBody
    content = {"application/json": {"schema": {"$ref": _REF.format(model=body.__name__)}}}
    statuses = "400" if is_oip(path) else "400 or 422"
    answers.setdefault(
        "4XX",
        {
            "description": f"A client mistake: {statuses} (the message names the field), "
            "401/403 (key), 404 (model or version), 413 (size).",
            "content": content,
            "headers": dict(_ERROR_CODE),
        },
    )
    answers.setdefault(
        "500",
        {
            "description": "An internal error (the server log has it, under the X-Request-ID).",
            "content": content,
            "headers": dict(_ERROR_CODE),
        },
    )
    if inference and operation.get("requestBody") is not None:
        answers.setdefault(
            "503",
            {
                "description": f"The served bundle could not answer (Chorus-Error-Code "
                f"{MODEL_ERROR}: a graph run failed or gave a wrongly shaped output; the bundle "
                "keeps serving other requests). Retry later or with another bundle.",
                "content": content,
                "headers": dict(_ERROR_CODE),
            },
        )


def _document_request_id(operation: dict[str, Any]) -> None:
    """``X-Request-ID``: an optional request header, and a header of every answer."""
    parameter = {
        "name": REQUEST_ID,
        "in": "header",
        "required": False,
        "description": "Kept as the request's id when it matches the pattern; else one is "
        "generated. Either way it is sent back and logged with the request.",
        "schema": _REQUEST_ID_SCHEMA,
    }
    operation.setdefault("parameters", []).append(parameter)
    for answer in operation["responses"].values():
        answer.setdefault("headers", {})[REQUEST_ID] = {
            "description": "The request's id (the client's, or a generated one).",
            "schema": _REQUEST_ID_SCHEMA,
        }


OPTIONAL_KEY: list[dict[str, list[str]]] = [{}, {BEARER: []}]
"""A security requirement met with no key (the empty alternative) or with a bearer key."""


def _security(key: str | None, inference_needs_key: bool) -> list[dict[str, list[str]]] | None:
    if key == "admin" or (key == "inference" and inference_needs_key):
        return [{BEARER: []}]
    if key == "inference":
        return OPTIONAL_KEY  # a server without API keys
    return None
