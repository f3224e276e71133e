"""The v1 protocol (design §3): ``/act`` and ``/act/batch`` bodies in, their answers out.

The request models (strict, no unknown fields, no NaN) state what a body may hold, for OpenAPI.
Bodies are validated by orjson and the hand checks of :mod:`service.payloads`: the model first,
then the checks it cannot express (observation length against the bundle, float32 range,
strategy support), measured slower than the hand checks alone, for one observation (8.5 vs
6.9 µs) and for 1024 (2.76 vs 2.11 ms; ``research/serving/README.md``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, Field
from pydantic.json_schema import SkipJsonSchema

from bundles.aggregation import STRATEGIES, Diversity
from bundles.manifest import BatteryProfile, InputsSpec, Manifest
from bundles.numbers import rounded, to_json_numbers
from service.payloads import (
    STRICT_BODY,
    InferenceCall,
    absent_not_null,
    dumps,
    invalid,
    parse_json_object,
    parse_observation,
    parse_params,
    parse_rows,
    resolve_strategy,
)
from service.planning_runtime import MAX_PRICE_HOURS, parse_context
from service.runtime import Prediction


def _strategy_schema(schema: dict[str, Any]) -> None:
    # Absent means the default; null is refused (see _parse_payload).
    absent_not_null(schema)
    schema["enum"] = list(STRATEGIES)


_STRATEGY = Field(
    default=None,
    description="Aggregation strategy; absent: the server or bundle default.",
    json_schema_extra=_strategy_schema,
)
_PARAMS = Field(
    default=None,
    description="Strategy parameters: radius (density), weights (weighted), dimension "
    "(majority_direction).",
)
_MEMBERS = Field(default=False, description="Also return every member's action and σ.")

Observation = list[float] | dict[str, float]
"""Raw observation values in graph order, or an object keyed by observation name."""


class Context(BaseModel):
    """A home's prices and battery, for a bundle with a price planner (design §3, ``context``)."""

    model_config = STRICT_BODY

    import_prices: list[float] = Field(
        min_length=1,
        max_length=MAX_PRICE_HOURS,
        description="Import price per kWh of the hour acted on and the hours after it; fewer "
        "than the planner's horizon are padded by repeating the last 24 given.",
    )
    export_prices: list[float] | SkipJsonSchema[None] = Field(
        default=None,
        max_length=MAX_PRICE_HOURS,
        min_length=1,
        description="Export credit per kWh likewise; absent: 0.",
        json_schema_extra=absent_not_null,
    )
    battery: BatteryProfile | SkipJsonSchema[None] = Field(
        default=None,
        description="The home's battery; absent: the bundle's price_planner.battery.",
        json_schema_extra=absent_not_null,
    )
    carbon_kg_per_kwh: list[float] | SkipJsonSchema[None] = Field(
        default=None,
        max_length=MAX_PRICE_HOURS,
        min_length=1,
        description="The grid's carbon intensity (kg per kWh, 0-10) likewise, with "
        "carbon_price_per_kg: the plan costs each kWh imported price + carbon_price_per_kg x "
        "intensity; absent: carbon is not priced.",
        json_schema_extra=absent_not_null,
    )
    carbon_price_per_kg: float | SkipJsonSchema[None] = Field(
        default=None,
        ge=0.0,
        description="What the home values a kg of CO2 at, in the prices' currency (with "
        "carbon_kg_per_kwh).",
        json_schema_extra=absent_not_null,
    )


_CONTEXT = Field(
    default=None,
    description="The home's prices and battery (bundles with a price planner only); absent: "
    "the bundle's defaults.",
    json_schema_extra=absent_not_null,
)


class ActRequest(BaseModel):
    """Body of ``POST /v1/models/{name}/act``."""

    model_config = STRICT_BODY

    observation: Observation
    strategy: str | SkipJsonSchema[None] = _STRATEGY
    params: dict[str, Any] | None = _PARAMS
    members: bool = _MEMBERS
    context: Context | SkipJsonSchema[None] = _CONTEXT


class ActBatchRequest(BaseModel):
    """Body of ``POST /v1/models/{name}/act/batch``."""

    model_config = STRICT_BODY

    observations: list[Observation] = Field(min_length=1)
    strategy: str | SkipJsonSchema[None] = _STRATEGY
    params: dict[str, Any] | None = _PARAMS
    members: bool = _MEMBERS
    context: Context | list[Context] | SkipJsonSchema[None] = _CONTEXT


class ModelRef(BaseModel):
    name: str
    version: str


class ActDiversity(BaseModel):
    action_std: list[float] = Field(description="D^a per action dimension (paper 000, eq. 5).")
    sigma_cv: list[float] | None = Field(
        description="D^σ per action dimension (eq. 7); null for deterministic members."
    )


_SERVED = (
    "D^a and D^σ of the served action: on a bundle with a planner of blend β, (1 − β) times "
    "the members' figures (design §5.3); without a planner, the members' figures."
)
_MEMBERS_ONLY = "D^a and D^σ of the members alone, the planner left out (design §5.3)."


class MemberAction(BaseModel):
    action: list[float]
    sigma: list[float] | None


class PlannerAction(BaseModel):
    """What a bundle's planner proposed and its share of the action (design §2, ``planner``)."""

    action: list[float]
    blend: float


class ActResponse(BaseModel):
    """Answer of ``POST /v1/models/{name}/act``."""

    action: list[float]
    strategy: str
    model: ModelRef
    diversity: ActDiversity = Field(description=_SERVED)
    member_diversity: ActDiversity = Field(description=_MEMBERS_ONLY)
    weights: list[float] | None = Field(
        description="Weight each member got in the action (scaled by 1 − the planner's blend "
        "when the bundle has a planner)."
    )
    members: list[MemberAction] | None
    planner: PlannerAction | None = Field(
        default=None, description="With members: true on a bundle with a planner, its action."
    )


class BatchDiversity(BaseModel):
    action_std: list[list[float]]
    sigma_cv: list[list[float]] | None


class ActBatchResponse(BaseModel):
    """Answer of ``POST /v1/models/{name}/act/batch``: one row per observation."""

    actions: list[list[float]]
    strategy: str
    model: ModelRef
    diversity: BatchDiversity = Field(description=_SERVED)
    member_diversity: BatchDiversity = Field(description=_MEMBERS_ONLY)
    weights: list[list[float]] | None
    members: list[list[MemberAction]] | None
    planner: list[PlannerAction] | None = Field(
        default=None, description="With members: true on a bundle with a planner, its actions."
    )


class ModelSummary(BaseModel):
    """One loaded bundle, as ``GET /v1/models`` lists it."""

    name: str
    version: str
    members: int = Field(description="Ensemble size N.")
    stochastic: bool = Field(description="Whether the members output σ.")
    obs_dim: int
    action_dim: int
    default_strategy: str
    strategies: list[str] = Field(description="The strategies this bundle supports.")
    ready: bool


class ModelList(BaseModel):
    """Answer of ``GET /v1/models``."""

    models: list[ModelSummary]


class ModelDescription(ModelSummary):
    """Answer of ``GET /v1/models/{name}``: the summary and the bundle's manifest."""

    manifest: dict[str, Any] = Field(description="The bundle's manifest.json (design §2).")
    inputs: InputsSpec = Field(
        description="The observations the bundle's graphs read (required in a by-name "
        "observation) and those they do not (unread: may be left out), derived from the manifest."
    )


class ReloadResponse(BaseModel):
    """Answer of ``POST /v1/models/{name}/reload``."""

    model: ModelRef = Field(description="The version now serving.")
    reloaded: bool


# --- requests ------------------------------------------------------------------------------------


def parse_act(
    body: bytes,
    manifest: Manifest,
    default_strategy: str | None,
    *,
    batch: bool,
    max_batch: int,
) -> InferenceCall:
    """Validate an ``/act`` (``batch=False``) or ``/act/batch`` body for ``manifest``.

    Raises:
        ServiceError: 400 for a body that is not JSON, 413 for too many observations, 422 for
            every other mistake, with the hand path's message.
    """
    payload = parse_json_object(body)
    return _parse_payload(payload, manifest, default_strategy, batch=batch, max_batch=max_batch)


def _parse_payload(
    payload: dict[str, Any],
    manifest: Manifest,
    default_strategy: str | None,
    *,
    batch: bool,
    max_batch: int,
) -> InferenceCall:
    """The hand path: every check in order, the first failure raised with its message."""
    field = "observations" if batch else "observation"
    unknown = set(payload) - {field, "strategy", "params", "members", "context"}
    if unknown:
        raise invalid(
            f"unknown field {sorted(unknown)[0]!r}; expected {field}, strategy, params, members, "
            "context"
        )
    if field not in payload:
        raise invalid(f"{field} is required")
    if batch:
        observations = parse_rows(payload[field], manifest, field, max_batch)
    else:
        observations = parse_observation(payload[field], manifest, field)[None, :]
    if "strategy" in payload and payload["strategy"] is None:
        raise invalid(
            f"strategy is null; expected one of {', '.join(STRATEGIES)}, or leave it out for "
            "the default"
        )
    members = payload.get("members", False)
    if not isinstance(members, bool):
        raise invalid("members must be true or false")
    if "context" in payload and payload["context"] is None:
        raise invalid("context is null; give the home's prices, or leave it out for the defaults")
    return InferenceCall(
        observations=observations,
        strategy=resolve_strategy(payload.get("strategy"), manifest, default_strategy),
        params=parse_params(payload.get("params"), "params"),
        members=members,
        context=parse_context(payload.get("context"), manifest, observations.shape[0], batch=batch),
    )


# --- responses -----------------------------------------------------------------------------------


def render_act(prediction: Prediction, manifest: Manifest, members: bool) -> bytes:
    """JSON of the ``/act`` answer: the first (only) row of a prediction.

    The row's numeric fields are rounded in one pass over their concatenation: on a single
    observation the number of numpy calls, not their arithmetic, is the cost.
    """
    spread, member_spread = prediction.diversity, prediction.member_diversity
    weights = prediction.aggregate.weights
    fields = [prediction.aggregate.action[0]]
    for figures in (spread, member_spread):
        fields.append(figures.action_std[0])
        if figures.sigma_cv is not None:
            fields.append(figures.sigma_cv[0])
    if weights is not None:
        fields.append(weights[0])
    numbers = rounded(np.concatenate(fields))
    rows, start = [], 0
    for values in fields:  # views of the rounded row, one per field
        rows.append(numbers[start : start + len(values)])
        start += len(values)
    stochastic = spread.sigma_cv is not None
    served = {"action_std": rows[1], "sigma_cv": rows[2] if stochastic else None}
    at = 3 if stochastic else 2
    members_only = {"action_std": rows[at], "sigma_cv": rows[at + 1] if stochastic else None}
    return dumps(
        {
            "action": rows[0],
            "strategy": prediction.strategy,
            "model": {"name": manifest.name, "version": manifest.version},
            "diversity": served,
            "member_diversity": members_only,
            "weights": rows[-1] if weights is not None else None,
            "members": _members(prediction)[0] if members else None,
            "planner": _first(_planner(prediction, manifest)) if members else None,
        }
    )


def render_batch(prediction: Prediction, manifest: Manifest, members: bool) -> bytes:
    """JSON of the ``/act/batch`` answer: one row per observation in every per-row field.

    ``json.loads`` of it gives the same numbers as :func:`service.payloads.to_json_numbers`.
    """
    weights = prediction.aggregate.weights
    return dumps(
        {
            "actions": rounded(prediction.aggregate.action),
            "strategy": prediction.strategy,
            "model": {"name": manifest.name, "version": manifest.version},
            "diversity": _batch_diversity(prediction.diversity),
            "member_diversity": _batch_diversity(prediction.member_diversity),
            "weights": None if weights is None else rounded(weights),
            "members": _members(prediction) if members else None,
            "planner": _planner(prediction, manifest) if members else None,
        }
    )


def _batch_diversity(spread: Diversity) -> dict[str, Any]:
    """A batch's D^a and D^σ as the response's nested lists (rounded)."""
    cv = spread.sigma_cv
    return {
        "action_std": rounded(spread.action_std),
        "sigma_cv": None if cv is None else rounded(cv),
    }


def _planner(prediction: Prediction, manifest: Manifest) -> list[dict[str, Any]] | None:
    """Each row's planner action and blend; ``None`` for a bundle without a planner."""
    planner = prediction.outputs.planner_actions
    blend = manifest.planner_blend
    if planner is None or blend is None:
        return None
    return [{"action": row, "blend": blend} for row in to_json_numbers(planner)]


def _first(rows: list[dict[str, Any]] | None) -> dict[str, Any] | None:
    return None if rows is None else rows[0]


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
