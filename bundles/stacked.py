"""The one numpy → ONNX graph builder for ensemble bundles (docs/design.md §2, §5.4).

The trainer exports its SAC actors through here and every test builds its small bundles through
here, so the graph the service loads is always built the same way. No torch: members are plain numpy
weights stacked on a leading member axis.

Graph ``ensemble.onnx`` (input ``observation`` float32 ``[batch, obs_dim]``), computing
:func:`numpy_forward`::

    z      = (observation − obs_mean) / obs_std                      [B, F]
    h      = relu(z @ W₀ + b₀) … relu(h @ W_k + b_k)                 [N, B, H]
    mean   = h @ W_μ + b_μ                                           [N, B, D]
    action = action_bias + action_scale · tanh(mean)                 → [B, N, D]
    sigma  = exp(LOG_STD_MIN + ½(LOG_STD_MAX − LOG_STD_MIN)(tanh(h @ W_σ + b_σ) + 1))  → [B, N, D]

laid out so that a call runs as few nodes as possible, whatever N (the N=4 default, one thread:
17.7 µs per observation instead of 26.7 µs with one broadcasting MatMul per layer; 2.2 ms instead
of 2.4 ms per batch of 1024), and so that every row's outputs are bit-identical for any batch of
two or more rows (the service relies on it, see `service.runtime`):

* Every member reads the same z-scored observation, so the N first layers are one ``Gemm`` with
  ``[F, N·H]`` weights. (The z-score stays two explicit nodes: folded into the weights it would
  cancel large terms in float32, and observations beyond the float32 range after z-scoring would
  give saturated actions instead of the non-finite outputs the service refuses.)
* The later layers hold ``[N, in, out]`` stacked weights, one batched ``MatMul`` each.
* The two heads are one ``[N, H, 2D]`` product; both pass through tanh, so one ``Tanh`` and one
  affine map (``action_scale``/``action_bias`` for μ, the log-σ range for σ) serve both, then a
  ``Split`` and an ``Exp``.

The optional gating network (``gating.onnx``, input ``observation``, output ``weights``
``[batch, members]``) is an MLP of the z-scored observation built from :class:`GatingWeights`, with
a softmax head (weights ≥ 0, rows sum to 1) or a raw one (``bound·tanh``, any sign; seed 002 §4.3).
:func:`add_gating` writes a copy of any bundle with a gating network added, as a new version.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
from numpy.typing import NDArray
from onnx import TensorProto, helper, numpy_helper

from bundles.aggregation import GATING_HEADS
from bundles.manifest import (
    ACTION_OUTPUT,
    ENSEMBLE_FILE,
    FORMAT_VERSION,
    GATING_FILE,
    GATING_OUTPUT,
    INPUT_NAME,
    MANIFEST_FILE,
    SIGMA_OUTPUT,
    Manifest,
    read_files,
    read_manifest,
)

LOG_STD_MIN = -5.0
"""Lower bound of a member's log σ (CleanRL's SAC actor)."""
LOG_STD_MAX = 2.0
"""Upper bound of a member's log σ."""

OPSET = 17
"""ONNX opset of exported graphs; fixed so a bundle loads the same on every onnxruntime ≥ 1.14."""
IR_VERSION = 8
"""ONNX IR version matching :data:`OPSET`."""

BATCH_AXIS = "batch"

_CHECK_ROWS = 64
"""Observations in the onnxruntime-vs-numpy check done before a bundle is written."""
_CHECK_RTOL = 1e-4
_CHECK_ATOL = 1e-5

Float32Array = NDArray[np.float32]
Layer = tuple[NDArray[Any], NDArray[Any]]


@dataclass(frozen=True)
class StackedActorWeights:
    """The actors of N ensemble members, stacked on axis 0 (design §5.4).

    Attributes:
        obs_mean: ``[F]`` observation mean, subtracted inside the graph.
        obs_std: ``[F]`` observation standard deviation (all > 0; floor it before export).
        hidden: Hidden layers ``(W [N, in, out], b [N, out])``, each followed by ReLU.
        mean_head: ``(W [N, h, D], b [N, D])`` producing μ (pre-tanh).
        log_std_head: ``(W [N, h, D], b [N, D])`` producing raw log σ, or ``None`` for
            deterministic members.
        action_scale: ``[D]`` c_a per action dimension.
        action_bias: ``[D]`` offset per action dimension.
    """

    obs_mean: NDArray[Any]
    obs_std: NDArray[Any]
    hidden: list[Layer]
    mean_head: Layer
    log_std_head: Layer | None
    action_scale: NDArray[Any]
    action_bias: NDArray[Any]

    def __post_init__(self) -> None:
        features = np.shape(self.obs_mean)
        if len(features) != 1 or np.shape(self.obs_std) != features:
            raise ValueError("obs_mean and obs_std must both have shape [obs_dim]")
        if not np.all(np.asarray(self.obs_std) > 0):
            raise ValueError("obs_std must be > 0 everywhere (floor constant features)")
        layers = [*self.hidden, self.mean_head, *([self.log_std_head] if self.log_std_head else [])]
        arrays = [self.obs_mean, self.obs_std, self.action_scale, self.action_bias]
        if not all(
            np.all(np.isfinite(a)) for a in [*arrays, *(x for layer in layers for x in layer)]
        ):
            raise ValueError("every weight, bias, normaliser and action scale must be finite")
        width = features[0]
        for index, (w, b) in enumerate(self.hidden):
            _check_layer(w, b, self.members, width, f"hidden[{index}]")
            width = np.shape(w)[2]
        _check_layer(*self.mean_head, self.members, width, "mean_head")
        if self.log_std_head is not None:
            _check_layer(*self.log_std_head, self.members, width, "log_std_head")
            if np.shape(self.log_std_head[0])[2] != self.action_dim:
                raise ValueError("log_std_head must have as many outputs as mean_head")
        width = self.action_dim
        if np.shape(self.action_scale) != (width,) or np.shape(self.action_bias) != (width,):
            raise ValueError(f"action_scale and action_bias must have shape [{width}]")

    @property
    def members(self) -> int:
        """N, the number of stacked members."""
        return int(np.shape(self.mean_head[0])[0])

    @property
    def obs_dim(self) -> int:
        """F, the observation length."""
        return int(np.shape(self.obs_mean)[0])

    @property
    def action_dim(self) -> int:
        """D, the action dimensions."""
        return int(np.shape(self.mean_head[0])[2])

    @property
    def stochastic(self) -> bool:
        """Whether the members output σ."""
        return self.log_std_head is not None


@dataclass(frozen=True)
class GatingWeights:
    """A learned gating network over N members: ``weights = head(MLP(z-scored observation))``.

    Attributes:
        obs_mean: ``[F]`` observation mean.
        obs_std: ``[F]`` observation standard deviation (> 0).
        hidden: Hidden layers ``(W [in, out], b [out])``, each followed by ReLU.
        logits: ``(W [h, N], b [N])``, the member scores x before the head.
        head: ``softmax`` (softmax(x)) or ``raw`` (``raw_bound``·tanh(x)), ``GATING_HEADS``.
        raw_bound: B, the largest |weight| of a raw head.
    """

    obs_mean: NDArray[Any]
    obs_std: NDArray[Any]
    hidden: list[Layer]
    logits: Layer
    head: str = "softmax"
    raw_bound: float = 1.0

    def __post_init__(self) -> None:
        if self.head not in GATING_HEADS:
            raise ValueError(f"gating head must be one of {GATING_HEADS}, got {self.head!r}")
        if not (math.isfinite(self.raw_bound) and self.raw_bound > 0.0):
            raise ValueError(f"raw_bound must be finite and > 0, got {self.raw_bound}")

    @property
    def members(self) -> int:
        """N, the number of members weighed."""
        return int(np.shape(self.logits[1])[0])


def numpy_forward(
    weights: StackedActorWeights, obs: NDArray[Any]
) -> tuple[Float32Array, Float32Array | None]:
    """The reference forward pass the graph must reproduce.

    Args:
        weights: Stacked member weights.
        obs: ``[B, F]`` raw observations.

    Returns:
        ``action [B, N, D]`` and ``sigma [B, N, D]`` (``None`` for deterministic members), float32.
    """
    h = (_f32(obs) - _f32(weights.obs_mean)) / _f32(weights.obs_std)
    for w, b in weights.hidden:
        h = np.maximum(h @ _f32(w) + _f32(b)[:, None, :], 0.0)
    mean = h @ _f32(weights.mean_head[0]) + _f32(weights.mean_head[1])[:, None, :]
    action = _f32(weights.action_bias) + _f32(weights.action_scale) * np.tanh(mean)
    if weights.log_std_head is None:
        return _f32(action.transpose(1, 0, 2)), None
    raw = h @ _f32(weights.log_std_head[0]) + _f32(weights.log_std_head[1])[:, None, :]
    log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (np.tanh(raw) + 1.0)
    return _f32(action.transpose(1, 0, 2)), _f32(np.exp(log_std).transpose(1, 0, 2))


def numpy_gating_forward(gating: GatingWeights, obs: NDArray[Any]) -> Float32Array:
    """Reference forward pass of the gating network: ``[B, F]`` → ``[B, N]`` weights."""
    h = (_f32(obs) - _f32(gating.obs_mean)) / _f32(gating.obs_std)
    for w, b in gating.hidden:
        h = np.maximum(h @ _f32(w) + _f32(b), 0.0)
    logits = h @ _f32(gating.logits[0]) + _f32(gating.logits[1])
    if gating.head == "raw":
        return _f32(np.float32(gating.raw_bound) * np.tanh(logits))
    shifted = np.exp(logits - logits.max(axis=1, keepdims=True))
    return _f32(shifted / shifted.sum(axis=1, keepdims=True))


def build_ensemble_onnx(weights: StackedActorWeights) -> onnx.ModelProto:
    """Build ``ensemble.onnx`` for stacked member weights (graph in the module docstring)."""
    g = _GraphBuilder()
    outputs = [ACTION_OUTPUT, *([SIGMA_OUTPUT] if weights.stochastic else [])]
    add_stacked_branch(g, weights, INPUT_NAME, "", ACTION_OUTPUT, SIGMA_OUTPUT)
    shape_out = [BATCH_AXIS, weights.members, weights.action_dim]
    return g.model("chorus_ensemble", weights.obs_dim, {name: shape_out for name in outputs})


def add_stacked_branch(
    g: _GraphBuilder,
    weights: StackedActorWeights,
    source: str,
    prefix: str,
    action_out: str,
    sigma_out: str,
) -> tuple[str, str | None]:
    """Add the nodes computing ``weights``' members from the raw observations ``source``.

    Node and initialiser names start with ``prefix`` (empty for a format 1 graph, which is this
    one branch), so several branches can share a graph (format 2, ``bundles.heterogeneous``).

    Returns:
        The names of the branch's ``[B, N, D]`` action (``action_out``) and σ (``sigma_out``, or
        ``None`` for deterministic members).
    """
    n, d = weights.members, weights.action_dim
    # Both heads in one layer: [N, H, D] ⊕ [N, H, D] → [N, H, 2D]. Deterministic members repeat
    # μ's head instead of the σ head: onnxruntime multiplies by a one-column matrix on a path
    # whose rows depend on the batch size (every deterministic D = 1 graph broke §5.6 before), and
    # the copy is dropped by the Split.
    heads = [weights.mean_head, weights.log_std_head or weights.mean_head]
    head: Layer = (
        np.concatenate([np.asarray(w, np.float64) for w, _ in heads], axis=2),
        np.concatenate([np.asarray(b, np.float64) for _, b in heads], axis=1),
    )
    layers = [*weights.hidden, head]
    first_w, first_b = np.asarray(layers[0][0]), np.asarray(layers[0][1])
    width = first_w.shape[2]
    # Every member reads the same observation: their first layers are one [F, N·out] Gemm.
    concatenated = first_w.transpose(1, 0, 2).reshape(weights.obs_dim, n * width)
    z = g.normalise(source, weights.obs_mean, weights.obs_std, prefix)
    x = g.node(
        "Gemm",
        [
            z,
            g.const(concatenated, f"{prefix}layer0_W"),
            g.const(first_b.reshape(-1), f"{prefix}layer0_b"),
        ],
        f"{prefix}layer0_out",
    )
    if weights.hidden:
        x = g.node("Relu", [x], f"{prefix}relu0")
    shape = g.int_const(np.array([-1, n, width]), f"{prefix}layer0_shape")
    x = g.node("Reshape", [x, shape], f"{prefix}layer0_bnh")  # [B, N, out]
    if weights.hidden:
        x = g.node("Transpose", [x], f"{prefix}layer0_nbh", perm=[1, 0, 2])  # [N, B, H]
        for index, (w, b) in enumerate(layers[1:], start=1):
            x = g.dense(x, w, _member_bias(b), f"{prefix}layer{index}")
            if index < len(weights.hidden):
                x = g.node("Relu", [x], f"{prefix}relu{index}")
        x = g.node("Transpose", [x], f"{prefix}heads_bnd", perm=[1, 0, 2])  # [B, N, 2D]
    # μ and raw log σ both go through tanh, then one affine map: c_a·tanh + bias for the action,
    # log σ = (MIN + ½(MAX − MIN)) + ½(MAX − MIN)·tanh for σ.
    half_range = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)
    scale = [*np.asarray(weights.action_scale, np.float64)]
    offset = [*np.asarray(weights.action_bias, np.float64)]
    if weights.log_std_head is None:
        scale, offset = scale * 2, offset * 2
    else:
        scale += [half_range] * d
        offset += [LOG_STD_MIN + half_range] * d
    squashed = g.node("Tanh", [x], f"{prefix}heads_tanh")
    scaled = g.node(
        "Mul", [squashed, g.const(np.array(scale), f"{prefix}heads_scale")], f"{prefix}heads_scaled"
    )
    offset_name = g.const(np.array(offset), f"{prefix}heads_offset")
    both = g.node("Add", [scaled, offset_name], f"{prefix}heads_out")
    split = g.int_const(np.array([d, d]), f"{prefix}heads_split_sizes")
    log_std = f"{prefix}log_std" if weights.log_std_head is not None else f"{prefix}action_copy"
    g.nodes.append(
        helper.make_node(
            "Split", [both, split], [action_out, log_std], name=f"{prefix}heads_split", axis=2
        )
    )
    if weights.log_std_head is None:
        return action_out, None
    g.node("Exp", [log_std], sigma_out)
    return action_out, sigma_out


def build_gating_onnx(gating: GatingWeights) -> onnx.ModelProto:
    """Build ``gating.onnx``: the softmax or raw head over an MLP of the z-scored observation."""
    g = _GraphBuilder()
    h = g.normalise(INPUT_NAME, gating.obs_mean, gating.obs_std)
    for index, (w, b) in enumerate(gating.hidden):
        h = g.node("Relu", [g.dense(h, w, b, f"hidden{index}")], f"relu{index}")
    logits = g.dense(h, *gating.logits, "logits")
    if gating.head == "raw":
        squashed = g.node("Tanh", [logits], "logits_tanh")
        bound = g.const(np.array([gating.raw_bound]), "raw_bound")
        g.node("Mul", [squashed, bound], GATING_OUTPUT)
    else:
        g.nodes.append(helper.make_node("Softmax", [logits], [GATING_OUTPUT], axis=1))
    shape = [BATCH_AXIS, gating.members]
    return g.model("chorus_gating", int(np.shape(gating.obs_mean)[0]), {GATING_OUTPUT: shape})


def write_bundle(
    out_dir: Path | str,
    weights: StackedActorWeights,
    *,
    name: str,
    version: str,
    observation: Mapping[str, Any],
    action: Mapping[str, Any],
    members: Sequence[Mapping[str, Any]],
    default_strategy: str,
    training: Mapping[str, Any],
    gating: GatingWeights | None = None,
    ensemble: onnx.ModelProto | None = None,
) -> Path:
    """Export, check and write one bundle directory (``manifest.json`` + graphs).

    The graphs pass ``onnx.checker``; onnxruntime must reproduce :func:`numpy_forward` on probe
    observations; the manifest is validated by :class:`bundles.manifest.Manifest` and checked
    against the weights (dimensions, member count, stochasticity, action bounds). Each file is
    written under a temporary name and renamed into place, the manifest last, so a watching server
    never loads a half-written bundle (a reader that catches the new graph before the new manifest
    sees a hash mismatch, refuses it and keeps the old bundle).

    Args:
        out_dir: The bundle directory (``<model repository>/<name>``); created if missing.
        weights: Stacked member weights.
        name: Bundle name (a safe directory name).
        version: Bundle version string.
        observation: ``{"names": [...], "units": [...]}``.
        action: ``{"names": [...], "low": [...], "high": [...]}``.
        members: One ``{"algorithm", "seed", "stochastic"}`` per member.
        default_strategy: Strategy used when a request names none.
        training: Free-form training provenance.
        gating: Optional gating network, written as ``gating.onnx``.
        ensemble: ``build_ensemble_onnx(weights)`` when the caller has already built (and checked)
            it, so an export builds its graph once; it is still checked against the numpy forward
            pass of ``weights`` here.

    Returns:
        The bundle directory.

    Raises:
        ValueError: The weights, graphs and manifest disagree, or onnxruntime differs from numpy.
    """
    out = Path(out_dir)
    graphs = {ENSEMBLE_FILE: ensemble if ensemble is not None else build_ensemble_onnx(weights)}
    if gating is not None:
        if gating.members != weights.members:
            raise ValueError(
                f"gating weighs {gating.members} members, the ensemble has {weights.members}"
            )
        graphs[GATING_FILE] = build_gating_onnx(gating)
    probe = _probe_observations(weights)
    _check_against_numpy(graphs[ENSEMBLE_FILE], probe, numpy_forward(weights, probe))
    if gating is not None:
        _check_against_numpy(
            graphs[GATING_FILE], probe, (numpy_gating_forward(gating, probe), None)
        )
    payloads = {file_name: model.SerializeToString() for file_name, model in graphs.items()}
    manifest = Manifest.model_validate(
        {
            "format_version": FORMAT_VERSION,
            "name": name,
            "version": version,
            "observation": dict(observation),
            "action": dict(action),
            "members": [dict(m) for m in members],
            "default_strategy": default_strategy,
            "files": {f: hashlib.sha256(data).hexdigest() for f, data in payloads.items()},
            "training": dict(training),
            "gating": None if gating is None else {"head": gating.head},
        }
    )
    _check_manifest_matches(manifest, weights)
    out.mkdir(parents=True, exist_ok=True)
    for file_name, data in payloads.items():
        _write_atomically(out / file_name, data)
    if gating is None:
        (out / GATING_FILE).unlink(missing_ok=True)
    _write_atomically(out / MANIFEST_FILE, manifest.model_dump_json(indent=2).encode() + b"\n")
    return out


def add_gating(
    source_dir: Path | str,
    out_dir: Path | str,
    gating: GatingWeights,
    *,
    name: str,
    version: str,
    training: Mapping[str, Any],
    graph: onnx.ModelProto | None = None,
) -> Path:
    """Write a copy of the bundle in ``source_dir`` with ``gating`` as its ``gating.onnx``.

    Any bundle the service reads works (its members are copied as bytes, whatever their graph):
    the manifest keeps everything but the name, version, file hashes, the ``gating`` entry
    (``{"head", "training"}``) and the default strategy (``gating``), and is validated by
    :class:`bundles.manifest.Manifest`. The gating graph must reproduce :func:`numpy_gating_forward`
    on probe observations around the gating's own z-score statistics. Files are written as
    :func:`write_bundle` writes them, manifest last.

    Args:
        source_dir: The bundle whose members the gating network weighs.
        out_dir: The new bundle directory (may be ``source_dir`` itself).
        gating: The gating network (as many members as the bundle).
        name: The new bundle's name.
        version: The new bundle's version.
        training: Provenance of the gating run (config, costs), the manifest's ``gating.training``.
        graph: ``build_gating_onnx(gating)`` when the caller has already built (and checked) it;
            it is still checked against :func:`numpy_gating_forward` here.

    Returns:
        The new bundle directory.

    Raises:
        ValueError: The member counts or observation sizes disagree, or onnxruntime differs from
            numpy.
        bundles.manifest.BundleError: The source bundle is unreadable or corrupt.
    """
    source, out = Path(source_dir), Path(out_dir)
    manifest = read_manifest(source)
    contents = read_files(source, manifest)
    if gating.members != manifest.n_members:
        raise ValueError(
            f"gating weighs {gating.members} members, bundle {manifest.name!r} has "
            f"{manifest.n_members}"
        )
    if np.shape(gating.obs_mean) != (manifest.obs_dim,):
        raise ValueError(
            f"gating reads {np.shape(gating.obs_mean)} observations, the bundle {manifest.obs_dim}"
        )
    graph = graph if graph is not None else build_gating_onnx(gating)
    rng = np.random.default_rng(0)
    z = rng.standard_normal((_CHECK_ROWS, manifest.obs_dim)) * 2.0
    probe = _f32(_f32(gating.obs_mean) + z * _f32(gating.obs_std))
    _check_against_numpy(graph, probe, (numpy_gating_forward(gating, probe), None))
    contents[GATING_FILE] = graph.SerializeToString()
    fields = manifest.model_dump(mode="json")
    fields |= {
        "name": name,
        "version": version,
        "files": {f: hashlib.sha256(data).hexdigest() for f, data in contents.items()},
        "gating": {"head": gating.head, "training": dict(training)},
        # The gating network is what this bundle adds, so a request naming no strategy uses it.
        "default_strategy": "gating",
    }
    new_manifest = Manifest.model_validate(fields)
    out.mkdir(parents=True, exist_ok=True)
    for file_name, data in contents.items():
        _write_atomically(out / file_name, data)
    _write_atomically(out / MANIFEST_FILE, new_manifest.model_dump_json(indent=2).encode() + b"\n")
    return out


# --- graph construction ---------------------------------------------------------------------------


class _GraphBuilder:
    """Collects nodes and initialisers with unique names."""

    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []

    def const(self, value: Any, name: str) -> str:
        self.initializers.append(numpy_helper.from_array(_f32(value), name))
        return name

    def int_const(self, value: NDArray[Any], name: str) -> str:
        """An int64 initialiser (shapes and split sizes)."""
        self.initializers.append(numpy_helper.from_array(np.asarray(value, np.int64), name))
        return name

    def node(self, op: str, inputs: list[str], output: str, **attrs: Any) -> str:
        self.nodes.append(helper.make_node(op, inputs, [output], name=output, **attrs))
        return output

    def normalise(
        self, source: str, mean: NDArray[Any], std: NDArray[Any], prefix: str = ""
    ) -> str:
        centred = self.node(
            "Sub", [source, self.const(mean, f"{prefix}obs_mean")], f"{prefix}obs_centred"
        )
        return self.node("Div", [centred, self.const(std, f"{prefix}obs_std")], f"{prefix}obs_z")

    def dense(self, x: str, w: NDArray[Any], b: NDArray[Any], name: str) -> str:
        product = self.node("MatMul", [x, self.const(w, f"{name}_W")], f"{name}_matmul")
        return self.node("Add", [product, self.const(b, f"{name}_b")], f"{name}_out")

    def model(
        self, graph_name: str, obs_dim: int, outputs: dict[str, list[Any]]
    ) -> onnx.ModelProto:
        graph = helper.make_graph(
            self.nodes,
            graph_name,
            [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, [BATCH_AXIS, obs_dim])],
            [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in outputs.items()],
            initializer=self.initializers,
        )
        model = helper.make_model(
            graph,
            opset_imports=[helper.make_opsetid("", OPSET)],
            producer_name="chorus.exporter",
        )
        model.ir_version = IR_VERSION
        onnx.checker.check_model(model, full_check=True)
        return model


# --- checks and helpers ---------------------------------------------------------------------------


def _check_layer(w: Any, b: Any, members: int, fan_in: int, label: str) -> None:
    if np.ndim(w) != 3 or np.shape(w)[0] != members or np.shape(w)[1] != fan_in:
        raise ValueError(
            f"{label}: W must have shape [{members}, {fan_in}, out], got {np.shape(w)}"
        )
    if np.shape(b) != (members, np.shape(w)[2]):
        raise ValueError(
            f"{label}: b must have shape [{members}, {np.shape(w)[2]}], got {np.shape(b)}"
        )


def _member_bias(b: NDArray[Any]) -> NDArray[Any]:
    """``[N, out]`` → ``[N, 1, out]`` so the bias broadcasts over the batch axis."""
    return np.asarray(b)[:, None, :]


def _probe_observations(weights: StackedActorWeights) -> Float32Array:
    """Observations spread around the training distribution, fixed so exports are reproducible."""
    rng = np.random.default_rng(0)
    z = rng.standard_normal((_CHECK_ROWS, weights.obs_dim)) * 2.0
    return _f32(_f32(weights.obs_mean) + z * _f32(weights.obs_std))


def _check_against_numpy(
    model: onnx.ModelProto,
    probe: Float32Array,
    expected: tuple[Float32Array, Float32Array | None],
) -> None:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(
        model.SerializeToString(), options, providers=["CPUExecutionProvider"]
    )
    got = session.run(None, {INPUT_NAME: probe})
    references = [e for e in expected if e is not None]
    if len(got) != len(references):
        raise ValueError(f"graph has {len(got)} outputs, expected {len(references)}")
    for output, reference in zip(got, references, strict=True):
        try:
            np.testing.assert_allclose(output, reference, rtol=_CHECK_RTOL, atol=_CHECK_ATOL)
        except AssertionError as exc:
            raise ValueError(f"onnxruntime disagrees with the numpy forward pass: {exc}") from exc


def _check_manifest_matches(manifest: Manifest, weights: StackedActorWeights) -> None:
    problems = []
    if manifest.obs_dim != weights.obs_dim:
        problems.append(f"{manifest.obs_dim} observation names for obs_dim {weights.obs_dim}")
    if manifest.action_dim != weights.action_dim:
        problems.append(f"{manifest.action_dim} action names for action_dim {weights.action_dim}")
    if manifest.n_members != weights.members:
        problems.append(f"{manifest.n_members} members listed, {weights.members} stacked")
    if manifest.stochastic != weights.stochastic:
        problems.append("members' 'stochastic' flags disagree with log_std_head")
    reach = np.abs(_f32(weights.action_scale))
    bias = _f32(weights.action_bias)
    low, high = np.asarray(manifest.action.low), np.asarray(manifest.action.high)
    if np.any(bias - reach < low - _CHECK_ATOL) or np.any(bias + reach > high + _CHECK_ATOL):
        problems.append("action_bias ± action_scale leaves the manifest's action bounds")
    if problems:
        raise ValueError("manifest does not match the weights: " + "; ".join(problems))


def _write_atomically(path: Path, data: bytes) -> None:
    """Write to a hidden sibling, then rename: readers see the old file or the new, never half."""
    staging = path.with_name(f".{path.name}.tmp")
    staging.write_bytes(data)
    os.replace(staging, path)


def _f32(value: Any) -> Float32Array:
    return np.asarray(value, dtype=np.float32)
