"""External ONNX actors (Stable-Baselines3, CleanRL, RLlib exports) as members of a bundle.

An external actor is an ONNX file with one float32 input ``[batch, k]`` and either one output, the
action y ∈ [−1, 1] (Stable-Baselines3's exported ``actor(obs, deterministic=True)``: a squashed
action before ``unscale_action``), or two, the pre-tanh mean μ and log σ of a tanh-squashed
Gaussian. What the file does not know about our task is *declared*, per field, in the compose
spec, or read from the file's ``metadata_props`` (key ``chorus.<field>``, JSON value; a declared
value wins):

==================  ==========================================================================
field               meaning (default)
==================  ==========================================================================
observation_names   the bundle observations the actor reads, in its input order (all, in order)
obs_mean, obs_std   z-score applied before the actor, one per input (none: the actor normalises
                    inside its graph, or needs none)
obs_clip            clip of the (z-scored) inputs to ±this, VecNormalize's ``clip_obs`` (none)
output              ``action`` or ``mean_log_std`` (``action``)
action_low/high     the bundle actions y = −1 and y = +1 map to (the bundle's action bounds)
algorithm           the member's ``algorithm`` in the manifest (``external``)
==================  ==========================================================================

:func:`external_members` turns a file and its declarations into an
:class:`bundles.heterogeneous.GraphMembers` part; both sources of declarations are typed by
:class:`Declarations` (strict: a string where numbers go, or NaN, is refused naming the field).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import onnx
from google.protobuf.message import DecodeError
from pydantic import Field, ValidationError

from bundles.heterogeneous import GraphMembers
from trainer.validation import FiniteFloat, StrictModel, describe

METADATA_PREFIX = "chorus."
"""Prefix of the ``metadata_props`` keys an exporter may set on an actor file."""


class Declarations(StrictModel):
    """What a compose spec or a file's metadata may say about an external actor (the table of
    the module docstring); the shapes are checked against the file by :func:`external_members`
    and :class:`bundles.heterogeneous.GraphMembers`."""

    observation_names: list[str] | None = None
    obs_mean: list[FiniteFloat] | None = None
    obs_std: list[FiniteFloat] | None = None
    obs_clip: FiniteFloat | None = None
    output: Literal["action", "mean_log_std"] = "action"
    action_low: list[FiniteFloat] | None = None
    action_high: list[FiniteFloat] | None = None
    algorithm: str = Field(default="external", min_length=1)


FIELDS = tuple(Declarations.model_fields)
"""Everything a declaration (or the file's metadata) may say about an external actor."""


@dataclass(frozen=True)
class ExternalActor:
    """An external actor file with its declarations resolved.

    Attributes:
        part: The graph branch for :func:`bundles.heterogeneous.write_bundle_v2`.
        algorithm: Its manifest ``algorithm``.
        source: The file it came from.
    """

    part: GraphMembers
    algorithm: str
    source: str


def read_metadata(model: onnx.ModelProto) -> dict[str, Any]:
    """The ``chorus.*`` declarations stored in an ONNX file's ``metadata_props``.

    Raises:
        ValueError: A ``chorus.*`` value is not JSON or names an unknown field.
    """
    found = {}
    for prop in model.metadata_props:
        if not prop.key.startswith(METADATA_PREFIX):
            continue
        field = prop.key.removeprefix(METADATA_PREFIX)
        if field not in FIELDS:
            raise ValueError(
                f"metadata key {prop.key!r} is not one of chorus.{{{', '.join(FIELDS)}}}"
            )
        try:
            found[field] = json.loads(prop.value)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise ValueError(f"metadata {prop.key!r} is not JSON: {exc}") from exc
    return found


def write_metadata(model: onnx.ModelProto, declarations: Mapping[str, Any]) -> None:
    """Store declarations in ``model.metadata_props`` (what an exporter of actors may do)."""
    unknown = sorted(set(declarations) - set(FIELDS))
    if unknown:
        raise ValueError(f"unknown declarations {unknown}; known: {list(FIELDS)}")
    onnx.helper.set_model_props(
        model, {METADATA_PREFIX + k: json.dumps(v) for k, v in declarations.items()}
    )


def external_members(
    path: Path | str,
    declared: Mapping[str, Any],
    *,
    observation_names: Sequence[str],
    action_low: Sequence[float],
    action_high: Sequence[float],
) -> ExternalActor:
    """Load an external actor and resolve its declarations (module docstring).

    Args:
        path: The ONNX file.
        declared: Declarations from the compose spec (override the file's metadata).
        observation_names: The bundle's observation names.
        action_low: The bundle's action lower bounds.
        action_high: The bundle's action upper bounds.

    Raises:
        ValueError: The file, its declarations and the bundle disagree (each message names it).
    """
    source = Path(path)
    if not source.is_file():  # a FIFO or a device would block the read, a directory fail late
        raise ValueError(f"{source}: not a valid ONNX file: no regular file there")
    try:
        model = onnx.load(str(source))
        onnx.checker.check_model(model, full_check=True)
    except (
        OSError,
        DecodeError,  # not a protobuf at all (a text file, random bytes)
        onnx.checker.ValidationError,
        onnx.shape_inference.InferenceError,
    ) as exc:
        raise ValueError(f"{source}: not a valid ONNX file: {exc}") from exc
    unknown = sorted(set(declared) - set(FIELDS) - {"onnx"})
    if unknown:
        raise ValueError(f"{source}: unknown declarations {unknown}; known: {list(FIELDS)}")
    try:
        fields = Declarations.model_validate(
            read_metadata(model) | {k: v for k, v in declared.items() if k in FIELDS}
        )
    except ValidationError as exc:
        raise ValueError(f"{source}: {describe(exc)}") from None
    names = list(
        observation_names if fields.observation_names is None else fields.observation_names
    )
    missing = [n for n in names if n not in observation_names]
    if missing:
        raise ValueError(f"{source}: reads observations {missing} the bundle does not have")
    _check_signature(model, source, len(names), 1 if fields.output == "action" else 2)
    low = np.asarray(action_low if fields.action_low is None else fields.action_low, np.float64)
    high = np.asarray(action_high if fields.action_high is None else fields.action_high, np.float64)
    if low.shape == high.shape and not np.all(low < high):
        raise ValueError(f"{source}: action_low {low.tolist()} must lie below action_high")
    try:
        part = GraphMembers(
            model=model,
            inputs=tuple(list(observation_names).index(n) for n in names),
            kind=fields.output,
            action_dim=len(action_low),
            obs_mean=_optional_array(fields.obs_mean),
            obs_std=_optional_array(fields.obs_std),
            obs_clip=fields.obs_clip,
            action_scale=(high - low) / 2.0,
            action_bias=(high + low) / 2.0,
        )
    except ValueError as exc:  # shapes or values of the declarations
        raise ValueError(f"{source}: {exc}") from None
    return ExternalActor(part, fields.algorithm, str(source))


def _check_signature(model: onnx.ModelProto, source: Path, inputs: int, outputs: int) -> None:
    initialised = {t.name for t in model.graph.initializer}
    graph_inputs = [i for i in model.graph.input if i.name not in initialised]
    if len(graph_inputs) != 1:
        raise ValueError(f"{source}: an actor has one input, this file has {len(graph_inputs)}")
    dims = graph_inputs[0].type.tensor_type.shape.dim
    if len(dims) != 2 or (dims[1].HasField("dim_value") and dims[1].dim_value != inputs):
        raise ValueError(
            f"{source}: input must be [batch, {inputs}] (the declared observations), got "
            f"{[d.dim_value or d.dim_param for d in dims]}"
        )
    if dims[0].HasField("dim_value"):
        raise ValueError(f"{source}: input needs a dynamic batch axis (dynamic_axes on export)")
    if len(model.graph.output) < outputs:
        raise ValueError(
            f"{source}: output needs {outputs} graph outputs, has {len(model.graph.output)}"
        )


def _optional_array(values: Sequence[float] | None) -> np.ndarray | None:
    return None if values is None else np.asarray(values, np.float64)
