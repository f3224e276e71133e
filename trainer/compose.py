"""``chorus compose``: one format 2 bundle from members of checkpoints, bundles and ONNX actors.

A compose spec (JSON) lists the sources in member order::

    {"name": "heterogeneous", "version": "2026-12-16.1", "default_strategy": "mean",
     "sources": [
       {"bundle": "service/models/default"},                      # every member
       {"bundle": "runs/td3/bundle", "members": [0, 2]},          # format 1 or 2
       {"checkpoint": "runs/ppo/checkpoint.pt", "members": [1]},  # any trainer's checkpoint
       {"onnx": "sb3_actor.onnx", "algorithm": "sb3_td3", "obs_mean": [...], ...},
       {"bundle": "/tmp/run7/bundle", "label": "td3 run 7, fold 1"}   # named so in the manifest
     ],
     "planner": {"bundle": "service/models/sdp", "blend": 0.9, "label": "..."},   # optional
     "training": {"...": "free-form provenance"}}

The spec is typed strictly (``trainer.validation``): a value of the wrong type
(``"members": "01"``, ``true`` for an index, a number for a path), an unknown key, NaN or a
missing ``version`` is refused with every such field named by its path
(``sources[2].members[0]: ...``), before any source is read. Relative paths are relative to the
spec file. A source's optional ``label`` replaces its path in the manifest
(``training.composed_from`` and each member's ``source``), for sources whose path means nothing
to the bundle's users. A format 1 bundle's graph is read back into its
stacked weights (so its members stay fused, and a subset can be taken); a format 2 bundle's graph is
embedded whole and its members picked; a checkpoint's members come from its trainer
(``trainer.algorithms``); an ONNX actor comes with its declarations (``trainer.external``).
The optional ``planner`` is a bundle of one deterministic member (e.g. ``service/models/sdp``)
whose graph becomes ``planner.onnx``: every action of the composed bundle is then
``(1 − blend)·strategy + blend·planner`` (design §2); its hashes are checked as it is read. A
source bundle's own planner is not a member, so a source gives its members only: name a planner
in the spec to keep one.
Every source's members in the composed graph must reproduce the source itself (its own graph,
its torch actors, or the actor file with its declared preprocessing) to 1e-5 on probe
observations; ``bundles.heterogeneous.write_bundle_v2`` adds ``onnx.checker``, the batch
invariance check and the manifest with hashes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from google.protobuf.message import DecodeError
from numpy.typing import NDArray
from onnx import numpy_helper
from pydantic import Field, ValidationError, field_validator

from bundles.heterogeneous import (
    GraphMembers,
    Part,
    Planner,
    build_heterogeneous_onnx,
    parts_forward,
    write_bundle_v2,
)
from bundles.manifest import (
    ACTION_OUTPUT,
    ENSEMBLE_FILE,
    FORMAT_VERSION,
    INPUT_NAME,
    SIGMA_OUTPUT,
    BundleError,
    Manifest,
    read_files,
    read_manifest,
)
from bundles.stacked import StackedActorWeights
from trainer.external import Declarations, external_members
from trainer.validation import FiniteFloat, StrictModel, describe, excerpt, one_line

PARITY_ATOL = 1e-5
"""Largest |composed − source| accepted on any member output."""
PROBE_ROWS = 256
"""Observations of the per-source parity check."""

PLANNER_SHAPE = '{"bundle": path, "blend": number, "label": optional}'
"""What a spec's ``planner`` entry looks like, for the message refusing another."""


# --- the spec -------------------------------------------------------------------------------------


class _Labelled(StrictModel):
    label: str | None = None
    """Replaces the source's path in the manifest."""

    @field_validator("label")
    @classmethod
    def _not_blank(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            raise ValueError(f"a source's label must be a non-empty string, got {value!r}")
        return value


class BundleEntry(_Labelled):
    """``{"bundle": dir, "members": [indices], "label": text}``: members of a bundle."""

    bundle: str = Field(min_length=1)
    members: list[int] | None = None


class CheckpointEntry(_Labelled):
    """``{"checkpoint": file or run dir, "members": [indices], "label": text}``."""

    checkpoint: str = Field(min_length=1)
    members: list[int] | None = None


class OnnxEntry(_Labelled, Declarations):
    """``{"onnx": file, "label": text, ...declarations}`` (``trainer.external``)."""

    onnx: str = Field(min_length=1)


SourceEntry = BundleEntry | CheckpointEntry | OnnxEntry
ENTRY_KINDS: dict[str, type[BundleEntry] | type[CheckpointEntry] | type[OnnxEntry]] = {
    "bundle": BundleEntry,
    "checkpoint": CheckpointEntry,
    "onnx": OnnxEntry,
}
"""A source's kind is the one of these keys it has."""


class PlannerEntry(_Labelled):
    """``{"bundle": dir, "blend": share, "label": text}``."""

    bundle: str = Field(min_length=1)
    blend: FiniteFloat

    @field_validator("blend", mode="before")
    @classmethod
    def _share(cls, value: Any) -> Any:
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= 1:
            raise ValueError(f"planner blend must be a number in [0, 1], got {value!r}")
        return value


class ComposeSpec(StrictModel):
    """The spec's top level (module docstring); ``sources`` and ``planner`` are typed by
    :func:`parse_spec`, so that each source is named by its index and checked by its kind."""

    name: str | None = None
    version: str = Field(min_length=1)
    default_strategy: str = "mean"
    sources: list[Any]
    planner: Any = None
    training: dict[str, Any] = Field(default_factory=dict)

    @field_validator("sources")
    @classmethod
    def _some(cls, value: list[Any]) -> list[Any]:
        if not value:
            raise ValueError("a compose spec needs sources, one at least")
        return value


def parse_spec(spec: Any) -> tuple[ComposeSpec, list[SourceEntry], PlannerEntry | None]:
    """The spec typed, every malformed field of it named in one message.

    Raises:
        ValueError: Wrong types or values, unknown keys, sources that name no or several kinds.
    """
    try:
        top = ComposeSpec.model_validate(spec)
    except ValidationError as exc:
        raise ValueError(f"invalid compose spec: {describe(exc)}") from None
    problems: list[str] = []
    entries = []
    for index, raw in enumerate(top.sources):
        entry = _entry(raw, index, problems)
        if entry is not None:
            entries.append(entry)
    planner = None
    if top.planner is not None:
        if not isinstance(top.planner, dict) or sorted(set(top.planner) - {"label"}) != [
            "blend",
            "bundle",
        ]:
            problems.append(f"planner must be {PLANNER_SHAPE}, got {excerpt(top.planner)}")
        else:
            try:
                planner = PlannerEntry.model_validate(top.planner)
            except ValidationError as exc:
                problems.append(describe(exc, "planner"))
    if problems:
        raise ValueError(f"invalid compose spec: {'; '.join(problems)}")
    return top, entries, planner


def _entry(raw: Any, index: int, problems: list[str]) -> SourceEntry | None:
    where = f"sources[{index}]"
    if not isinstance(raw, dict):
        problems.append(f"{where}: a source is an object naming a bundle, checkpoint or onnx file")
        return None
    kinds = [k for k in ENTRY_KINDS if k in raw]
    if len(kinds) != 1:
        problems.append(
            f"{where}: a source names exactly one of {', '.join(ENTRY_KINDS)}; keys {sorted(raw)}"
        )
        return None
    model = ENTRY_KINDS[kinds[0]]
    unknown = sorted(set(raw) - set(model.model_fields))
    if unknown:
        what = "declarations" if model is OnnxEntry else "keys"
        problems.append(f"{where}: unknown {what} {unknown}; known: {sorted(model.model_fields)}")
        return None
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        problems.append(describe(exc, where))
        return None


SourceFn = Callable[[NDArray[np.float32]], tuple[NDArray[Any], NDArray[Any] | None]]
"""A source computed on its own: ``obs [B, F] → (action, sigma | None) [B, n, D]``."""


@dataclass(frozen=True)
class Source:
    """One spec entry resolved: its graph part, manifest entries and its own forward pass."""

    label: str
    part: Part
    members: list[dict[str, Any]]
    forward: SourceFn
    provenance: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """What the manifest's ``training.composed_from`` records about it besides its label."""


def compose(spec_path: Path | str, out_dir: Path | str) -> Path:
    """Read a compose spec (module docstring), check every source, write the bundle.

    Raises:
        ValueError: A bad spec, a source that cannot be read, or a failed check (the message
            names the source); nothing is written.
    """
    spec_file = Path(spec_path)
    try:
        if not spec_file.is_file():  # a FIFO would block the read
            raise OSError(f"no regular file at {spec_file}")
        text = spec_file.read_text(encoding="utf-8")
        spec = json.loads(text, parse_constant=_refuse_constant)
    except (OSError, UnicodeDecodeError, RecursionError, ValueError) as exc:
        # ValueError: a JSON syntax error, NaN/Infinity, or an integer past Python's digit limit.
        raise ValueError(f"{spec_file}: not a readable JSON compose spec: {exc}") from None
    return compose_spec(spec, out_dir, base_dir=spec_file.parent)


def compose_spec(spec: Any, out_dir: Path | str, *, base_dir: Path) -> Path:
    """:func:`compose` for a spec already parsed; relative paths resolve against ``base_dir``."""
    top, entries, planner_entry = parse_spec(spec)
    observation, action = _specs(entries, base_dir)
    sources = []
    for entry in entries:
        with graph_errors(str(base_dir / _entry_path(entry))):
            sources.append(_source(entry, base_dir, observation, action))
    parts = [s.part for s in sources]
    probe = _probe(parts, len(observation["names"]))
    parity = check_parity(sources, probe)
    training = {
        **top.training,
        "composed_from": [
            {"source": s.label, "members": len(s.members), "parity_max_abs_error": e}
            | dict(s.provenance)
            for s, e in zip(sources, parity, strict=True)
        ],
    }
    planner = (
        None
        if planner_entry is None
        else planner_source(planner_entry, base_dir, observation, action)
    )
    try:
        with graph_errors("the composed bundle (its graph or planner)"):
            return write_bundle_v2(
                out_dir,
                parts,
                name=top.name if top.name is not None else Path(out_dir).name,
                version=top.version,
                observation=observation,
                action=action,
                members=[m for s in sources for m in s.members],
                default_strategy=top.default_strategy,
                training=training,
                probe=probe,
                planner=planner,
            )
    except ValidationError as exc:  # the manifest refused the spec's name or strategy
        raise ValueError(f"the composed manifest is invalid: {describe(exc)}") from None


def planner_source(
    entry: PlannerEntry, base_dir: Path, observation: Mapping[str, Any], action: Mapping[str, Any]
) -> Planner:
    """A spec's ``planner`` entry: ``{"bundle": path, "blend": share, "label": optional}``.

    Raises:
        ValueError: A bundle that is not one deterministic member, or one whose observation or
            action specs differ from the composed bundle's.
    """
    path = base_dir / entry.bundle
    try:
        manifest = read_manifest(path)
        contents = read_files(path, manifest)
    except BundleError as exc:
        raise ValueError(f"planner bundle {path}: {exc}") from exc
    if manifest.n_members != 1 or manifest.stochastic or manifest.has_planner:
        raise ValueError(
            f"planner bundle {path} must hold one deterministic member and no planner; it has "
            f"{manifest.n_members} member(s), stochastic={manifest.stochastic}"
        )
    if (manifest.observation.model_dump(), manifest.action.model_dump()) != (
        dict(observation),
        dict(action),
    ):
        raise ValueError(
            f"planner bundle {path} reads other observations or acts otherwise than the sources"
        )
    spec = {
        "blend": entry.blend,
        "algorithm": manifest.members[0].algorithm,
        "source": entry.label if entry.label is not None else entry.bundle,
        "training": {
            "bundle": {"name": manifest.name, "version": manifest.version},
            **manifest.training,
        },
    }
    return Planner(_graph(contents, path), spec)


def check_parity(sources: Sequence[Source], probe: NDArray[np.float32]) -> list[float]:
    """Max |composed graph − source| per source, on both outputs the composed graph has.

    Raises:
        ValueError: Some source differs by more than :data:`PARITY_ATOL`.
    """
    import onnxruntime as ort

    with graph_errors("the composed graph"):
        model = build_heterogeneous_onnx([s.part for s in sources], probe.shape[1])
        session = ort.InferenceSession(
            model.SerializeToString(), providers=["CPUExecutionProvider"]
        )
        composed = session.run(None, {INPUT_NAME: probe})
    errors, start = [], 0
    for source in sources:
        stop = start + len(source.members)
        with graph_errors(source.label):
            action, sigma = source.forward(probe)
        expected = [action] if len(composed) == 1 else [action, sigma]
        error = max(
            float(np.abs(got[:, start:stop] - np.asarray(ref)).max())
            for got, ref in zip(composed, expected, strict=True)
        )
        if not error <= PARITY_ATOL:
            raise ValueError(
                f"{source.label}: the composed graph differs from the source by {error:.3g} > "
                f"{PARITY_ATOL}"
            )
        errors.append(error)
        start = stop
    return errors


# --- sources --------------------------------------------------------------------------------------


def _source(
    entry: SourceEntry,
    base_dir: Path,
    observation: Mapping[str, Any],
    action: Mapping[str, Any],
) -> Source:
    if isinstance(entry, BundleEntry):
        path = base_dir / entry.bundle
        source = bundle_source(path, entry.members)
    elif isinstance(entry, CheckpointEntry):
        path = base_dir / entry.checkpoint
        source = checkpoint_source(path, entry.members)
    else:
        path = base_dir / entry.onnx
        source = _onnx_source(path, entry, observation, action)
    if entry.label is None:
        return source
    label = entry.label
    members = [
        m | {"source": str(m["source"]).replace(str(path), label, 1)} for m in source.members
    ]
    return dataclasses.replace(source, label=label, members=members)


def _onnx_source(
    path: Path, entry: OnnxEntry, observation: Mapping[str, Any], action: Mapping[str, Any]
) -> Source:
    actor = external_members(
        path,
        entry.model_dump(exclude_unset=True, exclude={"onnx", "label"}),
        observation_names=observation["names"],
        action_low=action["low"],
        action_high=action["high"],
    )
    member = {"algorithm": actor.algorithm, "source": actor.source}
    return Source(str(path), actor.part, [member], lambda obs: parts_forward([actor.part], obs))


def bundle_source(path: Path, members: Sequence[int] | None) -> Source:
    """Members of a bundle directory: format 1 as stacked weights, format 2 as its whole graph."""
    manifest = read_manifest(path)
    graph = _graph(read_files(path, manifest), path)
    picked = _pick(members, manifest.n_members, str(path))
    entries = []
    for index in picked:
        given = manifest.members[index].model_dump()
        entries.append(
            {
                "algorithm": given["algorithm"],
                "seed": given["seed"],
                "source": f"{path}#{index}",
            }
            | ({"hidden_sizes": given["hidden_sizes"]} if given.get("hidden_sizes") else {})
        )
    if manifest.format_version == FORMAT_VERSION:
        try:
            weights = select_members(stacked_from_graph(graph, manifest), picked)
        except (KeyError, ValueError, IndexError) as exc:  # a graph of another layout
            raise ValueError(
                f"{path}: {ENSEMBLE_FILE} is not a format 1 stacked graph ({exc!r})"
            ) from None
        part: Part = weights
    else:
        part = GraphMembers(
            model=graph,
            inputs=tuple(range(manifest.obs_dim)),
            kind="ensemble",
            action_dim=manifest.action_dim,
            select=tuple(picked),
            graph_members=manifest.n_members,
            graph_stochastic=manifest.stochastic,
        )
    return Source(str(path), part, entries, _graph_source_fn(graph, picked))


def checkpoint_source(path: Path, members: Sequence[int] | None) -> Source:
    """Members of any trainer's checkpoint (``trainer.algorithms.result_from_checkpoint``)."""
    import torch

    from trainer import deterministic
    from trainer.algorithms import algorithm_of, result_from_checkpoint
    from trainer.export import stacked_weights
    from trainer.networks import StackedActor, ensemble_members_fn

    checkpoint = path / "checkpoint.pt" if path.is_dir() else path
    result = result_from_checkpoint(checkpoint)
    actor = result.actor
    if isinstance(actor, deterministic.DeterministicActor):
        weights, members_fn = actor.weights(), deterministic.members_fn(actor)
    elif isinstance(actor, StackedActor):
        weights, members_fn = stacked_weights(actor), ensemble_members_fn(actor)
    else:
        raise ValueError(f"{path}: no export for members of type {type(actor).__name__}")
    picked = _pick(members, weights.members, str(path))
    algorithm, seed = algorithm_of(result.config).name, int(result.config.seed)
    entries = [{"algorithm": algorithm, "seed": seed, "source": f"{path}#{i}"} for i in picked]

    def forward(obs: NDArray[np.float32]) -> tuple[NDArray[Any], NDArray[Any] | None]:
        with torch.no_grad():
            action, sigma = members_fn(obs)
        return action[:, picked], None if sigma is None else sigma[:, picked]

    from trainer.members import training_buildings

    provenance = {"buildings": list(training_buildings(result.config)), "fold": result.config.fold}
    return Source(str(path), select_members(weights, picked), entries, forward, provenance)


# --- format 1 graphs read back --------------------------------------------------------------------


def stacked_from_graph(graph: onnx.ModelProto, manifest: Manifest) -> StackedActorWeights:
    """The stacked weights of a format 1 ``ensemble.onnx`` (``bundles.stacked``'s layout).

    The parity check of :func:`compose` proves the reading: the composed graph must reproduce
    the source graph.
    """
    init = {t.name: numpy_helper.to_array(t) for t in graph.graph.initializer}
    n, d = manifest.n_members, manifest.action_dim
    first_w = init["layer0_W"]
    width = first_w.shape[1] // n
    layers = [
        (first_w.reshape(-1, n, width).transpose(1, 0, 2), init["layer0_b"].reshape(n, width))
    ]
    index = 1
    while f"layer{index}_W" in init:
        layers.append((init[f"layer{index}_W"], init[f"layer{index}_b"][:, 0, :]))
        index += 1
    *hidden, (head_w, head_b) = layers
    scale, offset = init["heads_scale"], init["heads_offset"]
    stochastic = manifest.stochastic
    return StackedActorWeights(
        obs_mean=init["obs_mean"],
        obs_std=init["obs_std"],
        hidden=list(hidden),
        mean_head=(head_w[:, :, :d], head_b[:, :d]),
        log_std_head=(head_w[:, :, d : 2 * d], head_b[:, d : 2 * d]) if stochastic else None,
        action_scale=scale[:d],
        action_bias=offset[:d],
    )


def select_members(weights: StackedActorWeights, picked: Sequence[int]) -> StackedActorWeights:
    """The stacked weights of ``picked`` members only."""
    rows = list(picked)

    def take(layer: tuple[NDArray[Any], NDArray[Any]]) -> tuple[NDArray[Any], NDArray[Any]]:
        return np.asarray(layer[0])[rows], np.asarray(layer[1])[rows]

    return StackedActorWeights(
        obs_mean=weights.obs_mean,
        obs_std=weights.obs_std,
        hidden=[take(layer) for layer in weights.hidden],
        mean_head=take(weights.mean_head),
        log_std_head=None if weights.log_std_head is None else take(weights.log_std_head),
        action_scale=weights.action_scale,
        action_bias=weights.action_bias,
    )


# --- helpers --------------------------------------------------------------------------------------


def _specs(entries: Sequence[SourceEntry], base_dir: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """The observation and action specs of the bundle sources (they must agree) or CityLearn's."""
    from clients.sim.vec_env import VecBatteryEnv
    from trainer.export import ACTION_SPEC

    found = []
    for entry in entries:
        if isinstance(entry, BundleEntry):
            manifest = read_manifest(base_dir / entry.bundle)
            found.append((manifest.observation.model_dump(), manifest.action.model_dump()))
    if not found:
        names = list(VecBatteryEnv.observation_names)
        return {"names": names, "units": list(VecBatteryEnv.observation_units)}, dict(ACTION_SPEC)
    for other in found[1:]:
        if other != found[0]:
            raise ValueError("the bundle sources disagree on their observation or action specs")
    return found[0]


def _graph(contents: Mapping[str, bytes], path: Path) -> onnx.ModelProto:
    """A bundle's ``ensemble.onnx``, its hash already checked against the manifest."""
    try:
        return onnx.load_from_string(contents[ENSEMBLE_FILE])
    except DecodeError as exc:
        raise ValueError(f"{path}: {ENSEMBLE_FILE} is not an ONNX graph: {exc}") from None


@contextlib.contextmanager
def graph_errors(what: str) -> Iterator[None]:
    """Turn onnx's and onnxruntime's own exceptions (no ``ValueError``s: a graph the checker or
    the runtime refuses) into a ``ValueError`` naming ``what`` failed."""
    from onnxruntime.capi import onnxruntime_pybind11_state as ort_errors

    try:
        yield
    except (
        onnx.checker.ValidationError,
        onnx.shape_inference.InferenceError,
        ort_errors.Fail,
        ort_errors.InvalidArgument,
        ort_errors.InvalidGraph,
        ort_errors.InvalidProtobuf,
        ort_errors.NotImplemented,
        ort_errors.RuntimeException,
    ) as exc:
        raise ValueError(f"{what}: {one_line(exc)}") from None


def _entry_path(entry: SourceEntry) -> str:
    if isinstance(entry, BundleEntry):
        return entry.bundle
    return entry.checkpoint if isinstance(entry, CheckpointEntry) else entry.onnx


def _refuse_constant(name: str) -> None:
    raise ValueError(f"{name} is not a JSON number")


def _pick(members: Sequence[int] | None, available: int, label: str) -> list[int]:
    picked = list(range(available)) if members is None else list(members)
    if not picked or any(not 0 <= m < available for m in picked) or len(set(picked)) != len(picked):
        raise ValueError(
            f"{label}: members {excerpt(picked)} must be distinct indices below {available}"
        )
    return picked


def _graph_source_fn(graph: onnx.ModelProto, picked: Sequence[int]) -> SourceFn:
    import onnxruntime as ort

    session = ort.InferenceSession(graph.SerializeToString(), providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]

    def forward(obs: NDArray[np.float32]) -> tuple[NDArray[Any], NDArray[Any] | None]:
        outputs = dict(zip(names, session.run(None, {INPUT_NAME: obs}), strict=True))
        sigma = outputs.get(SIGMA_OUTPUT)
        return outputs[ACTION_OUTPUT][:, picked], None if sigma is None else sigma[:, picked]

    return forward


def _probe(parts: Sequence[Part], obs_dim: int) -> NDArray[np.float32]:
    """Observations within ±3 std of the first stacked part's data (standard normal without)."""
    rng = np.random.default_rng(0)
    z = rng.uniform(-3.0, 3.0, (PROBE_ROWS, obs_dim))
    stacked = [p for p in parts if isinstance(p, StackedActorWeights)]
    if not stacked:
        return z.astype(np.float32)
    return (np.asarray(stacked[0].obs_mean) + z * np.asarray(stacked[0].obs_std)).astype(np.float32)
