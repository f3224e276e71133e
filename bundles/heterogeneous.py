"""Bundle format 2: members of different algorithms, shapes and preprocessing in one graph.

docs/design.md §2 (the format's rules) and §5.4 (this API). A format 2 bundle is a list of
*parts*, each one branch of ``ensemble.onnx``:

* :class:`bundles.stacked.StackedActorWeights` — members that share their layer widths, their
  z-score and their action scaling, fused exactly as in format 1 (one ``Gemm`` for their first
  layers, one batched ``MatMul`` per later layer; a member's masked inputs are zero rows of its
  first weights). Our trainers (SAC, TD3, DDPG, PPO) export such parts.
* :class:`GraphMembers` — members computed by an ONNX graph built elsewhere: an external actor
  (Stable-Baselines3, CleanRL, RLlib exported to ONNX; ``trainer.external`` reads them) or the
  ensemble graph of another bundle. The graph is embedded with its names prefixed, fed by the
  declared preprocessing (the observation columns it reads, an optional z-score and clip), and
  its output mapped to the bundle's action units.

The branches' ``[B, n, D]`` outputs are concatenated on the member axis into ``action`` (and
``sigma``). ``sigma`` exists only when **every** member is stochastic: a mixed bundle has no σ
output at all (no NaN placeholders to leak), so the service offers it the strategies that need no
σ and reports D^σ as null, exactly as for a deterministic bundle of format 1.

Every node is row-wise (Gemm/MatMul rows, element-wise maps, Gather and Concat copy), so each
row's outputs stay bit-identical for any batch of two or more rows (design §5.6) as long as the
embedded graphs are row-wise too; :func:`check_batch_invariance` verifies it before writing.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import onnx
import onnxruntime as ort
from numpy.typing import NDArray
from onnx import compose, version_converter

from bundles.manifest import (
    ACTION_OUTPUT,
    ENSEMBLE_FILE,
    FORMAT_VERSION_2,
    GATING_FILE,
    INPUT_NAME,
    MANIFEST_FILE,
    PLANNER_FILE,
    SIGMA_OUTPUT,
    Manifest,
)
from bundles.stacked import (
    BATCH_AXIS,
    LOG_STD_MAX,
    LOG_STD_MIN,
    OPSET,
    Float32Array,
    StackedActorWeights,
    _check_against_numpy,
    _GraphBuilder,
    _write_atomically,
    add_stacked_branch,
    numpy_forward,
)

GraphKind = Literal["action", "mean_log_std", "ensemble"]
"""What an embedded graph outputs (see :class:`GraphMembers`)."""

_PROBE_ROWS = 64
"""Observations of the parity and batch-invariance checks."""
_INVARIANCE_BATCHES = (2, 3, 17, 64)
"""Batch sizes whose rows must equal the same rows of the full probe batch, bit for bit."""


@dataclass(frozen=True)
class Planner:
    """A bundle's ``planner.onnx`` and its manifest entry (design §2, ``planner``).

    Attributes:
        model: The graph of a one-member deterministic bundle (input ``observation``, output
            ``action`` ``[batch, 1, action_dim]``).
        spec: The manifest's ``planner`` entry: ``blend``, ``algorithm``, ``source``,
            ``training``.
    """

    model: onnx.ModelProto
    spec: Mapping[str, Any]


@dataclass(frozen=True)
class GraphMembers:
    """Members computed by a foreign ONNX graph, with the preprocessing and scaling around it.

    Attributes:
        model: The graph: one float32 input ``[batch, len(inputs)]``; outputs per ``kind``.
        inputs: Indices of the bundle's observation columns the graph reads, in its input order.
        action_dim: D, the bundle's action dimensions.
        kind: ``action``: the first output is ``[B, D]``, taken to lie in [−1, 1] (clipped there,
            as Stable-Baselines3 clips before unscaling), and the member's action is
            ``action_bias + action_scale·y``. ``mean_log_std``: the first two outputs are the
            pre-tanh mean μ and log σ ``[B, D]`` of a tanh-squashed Gaussian; the action is
            ``action_bias + action_scale·tanh(μ)`` and σ = exp(clip(log σ, LOG_STD_MIN,
            LOG_STD_MAX)). ``ensemble``: a Chorus ensemble graph (``action`` and maybe ``sigma``
            ``[B, N, D]`` in action units); ``select`` picks its members, no scaling.
        obs_mean: ``[len(inputs)]`` z-score mean applied before the graph, or ``None``.
        obs_std: ``[len(inputs)]`` z-score std (> 0), with ``obs_mean``.
        obs_clip: The z-scored (or raw) inputs are clipped to ±this (VecNormalize's
            ``clip_obs``), or ``None``.
        action_scale: ``[D]`` for ``action`` and ``mean_log_std``.
        action_bias: ``[D]`` for ``action`` and ``mean_log_std``.
        select: Member indices kept from an ``ensemble`` graph (``None``: all).
    """

    model: onnx.ModelProto
    inputs: tuple[int, ...]
    kind: GraphKind
    action_dim: int
    obs_mean: NDArray[Any] | None = None
    obs_std: NDArray[Any] | None = None
    obs_clip: float | None = None
    action_scale: NDArray[Any] | None = None
    action_bias: NDArray[Any] | None = None
    select: tuple[int, ...] | None = None
    graph_members: int = 1
    """Members the graph outputs (``ensemble`` graphs: N; external actors: 1)."""
    graph_stochastic: bool = False
    """Whether an ``ensemble`` graph outputs ``sigma``."""

    def __post_init__(self) -> None:
        k = len(self.inputs)
        if k == 0 or len(set(self.inputs)) != k or min(self.inputs) < 0:
            raise ValueError(f"inputs must be distinct observation indices, got {self.inputs}")
        if (self.obs_mean is None) != (self.obs_std is None):
            raise ValueError("obs_mean and obs_std go together")
        if (
            self.obs_mean is not None
            and self.obs_std is not None
            and (np.shape(self.obs_mean) != (k,) or np.shape(self.obs_std) != (k,))
        ):
            raise ValueError(f"obs_mean and obs_std must have shape [{k}] (one per input)")
        if self.obs_std is not None and not np.all(np.asarray(self.obs_std) > 0):
            raise ValueError("obs_std must be > 0 everywhere")
        if self.obs_clip is not None and not self.obs_clip > 0:
            raise ValueError(f"obs_clip must be > 0, got {self.obs_clip}")
        scaled = self.kind in ("action", "mean_log_std")
        shape = (self.action_dim,)
        if scaled and (
            self.action_scale is None
            or self.action_bias is None
            or np.shape(self.action_scale) != shape
            or np.shape(self.action_bias) != shape
        ):
            raise ValueError(f"action_scale and action_bias must have shape [{self.action_dim}]")
        if self.select is not None and (
            self.kind != "ensemble"
            or not self.select
            or not all(0 <= i < self.graph_members for i in self.select)
        ):
            raise ValueError(f"select {self.select} must pick members of an ensemble graph")

    @property
    def members(self) -> int:
        """Members this part contributes."""
        if self.kind != "ensemble":
            return 1
        return len(self.select) if self.select is not None else self.graph_members

    @property
    def stochastic(self) -> bool:
        """Whether the members report σ."""
        return self.kind == "mean_log_std" or (self.kind == "ensemble" and self.graph_stochastic)


Part = StackedActorWeights | GraphMembers
"""One branch of a format 2 graph."""


def parts_forward(
    parts: Sequence[Part], obs: NDArray[Any], *, with_sigma: bool | None = None
) -> tuple[Float32Array, Float32Array | None]:
    """The reference the composed graph must reproduce: each part computed on its own.

    ``StackedActorWeights`` by :func:`bundles.stacked.numpy_forward`; ``GraphMembers`` by
    onnxruntime on the *original* graph with the preprocessing and scaling in numpy.

    Returns:
        ``action [B, N, D]`` and ``sigma [B, N, D]`` (``None`` unless every member is stochastic,
        or ``with_sigma`` is False).
    """
    if with_sigma is None:
        with_sigma = all(p.stochastic for p in parts)
    actions: list[Float32Array] = []
    sigmas: list[Float32Array] = []
    for part in parts:
        if isinstance(part, StackedActorWeights):
            action, sigma = numpy_forward(part, obs)
        else:
            action, sigma = _graph_forward(part, obs)
        actions.append(action)
        if sigma is not None:
            sigmas.append(sigma)
    sigma_out = np.concatenate(sigmas, axis=1) if with_sigma else None
    return np.concatenate(actions, axis=1), sigma_out


def build_heterogeneous_onnx(parts: Sequence[Part], obs_dim: int) -> onnx.ModelProto:
    """One ``ensemble.onnx`` with a branch per part, concatenated on the member axis.

    ``sigma`` is an output only when every part is stochastic (module docstring); otherwise the
    parts' σ nodes are not even built.
    """
    if not parts:
        raise ValueError("a bundle needs at least one part")
    action_dims = {_action_dim(p) for p in parts}
    if len(action_dims) != 1:
        raise ValueError(f"parts disagree on the action dimension: {sorted(action_dims)}")
    for part in parts:
        if isinstance(part, StackedActorWeights) and part.obs_dim != obs_dim:
            raise ValueError(f"a part reads {part.obs_dim} observations, the bundle {obs_dim}")
        if isinstance(part, GraphMembers) and max(part.inputs) >= obs_dim:
            raise ValueError(f"a graph reads observation {max(part.inputs)} of {obs_dim}")
    with_sigma = all(p.stochastic for p in parts)
    g = _GraphBuilder()
    actions, sigmas = [], []
    for index, part in enumerate(parts):
        prefix = f"part{index}_"
        if isinstance(part, StackedActorWeights):
            weights = part if with_sigma else dataclasses.replace(part, log_std_head=None)
            action, sigma = add_stacked_branch(
                g, weights, INPUT_NAME, prefix, f"{prefix}action", f"{prefix}sigma"
            )
        else:
            action, sigma = _add_graph_branch(g, part, prefix, with_sigma)
        actions.append(action)
        sigmas.append(sigma)
    g.node("Concat", actions, ACTION_OUTPUT, axis=1)
    outputs = [ACTION_OUTPUT]
    if with_sigma:
        g.node("Concat", [s for s in sigmas if s is not None], SIGMA_OUTPUT, axis=1)
        outputs.append(SIGMA_OUTPUT)
    n, d = sum(p.members for p in parts), action_dims.pop()
    return g.model("chorus_ensemble", obs_dim, {o: [BATCH_AXIS, n, d] for o in outputs})


def write_bundle_v2(
    out_dir: Path | str,
    parts: Sequence[Part],
    *,
    name: str,
    version: str,
    observation: Mapping[str, Any],
    action: Mapping[str, Any],
    members: Sequence[Mapping[str, Any]],
    default_strategy: str,
    training: Mapping[str, Any],
    probe: NDArray[Any] | None = None,
    planner: Planner | None = None,
) -> Path:
    """Build, check and write a format 2 bundle (``manifest.json`` + ``ensemble.onnx``).

    Checks before anything is written: ``onnx.checker``; onnxruntime on the composed graph
    reproduces :func:`parts_forward` (each part on its own) within 1e-5 + 1e-4·|x| on probe
    observations, the format 1 writer's tolerance (``chorus compose`` adds a strict ≤ 1e-5
    max-abs check against every source itself); every
    row is bit-identical across batch sizes ≥ 2; the manifest validates as format 2
    (:class:`bundles.manifest.Manifest`). Files are renamed into place, the manifest last.

    Args:
        out_dir: The bundle directory (``<model repository>/<name>``); created if missing.
        parts: The branches, members in order.
        name: Bundle name.
        version: Bundle version.
        observation: ``{"names": [...], "units": [...]}`` of the raw observation.
        action: ``{"names": [...], "low": [...], "high": [...]}``.
        members: One mapping per member (all parts' members, in order) with ``algorithm`` and
            optionally ``seed``, ``source`` and ``hidden_sizes`` (a stacked part's true widths
            when it was padded to fuse); ``stochastic``, ``branch``, ``architecture``,
            ``inputs`` and ``normalization`` are filled in from the parts (a given value must
            agree).
        default_strategy: The strategy used when a request names none.
        training: Free-form provenance.
        probe: ``[B, F]`` observations for the checks (default: around the first stacked
            part's z-score, or standard normal).
        planner: A planner every action is blended with (``planner.onnx``); its graph must be
            row-wise (the same batch invariance check) and give finite actions inside the bounds
            on the probe, which the service checks again on load.

    Returns:
        The bundle directory.

    Raises:
        ValueError: Parts, members and manifest disagree, or a check failed; nothing written.
    """
    obs_names = list(observation["names"])
    model = build_heterogeneous_onnx(parts, len(obs_names))
    probe = _probe(parts, len(obs_names)) if probe is None else np.asarray(probe, np.float32)
    _check_against_numpy(model, probe, parts_forward(parts, probe))
    check_batch_invariance(model, probe)
    entries = member_entries(parts, members, obs_names)
    payload = model.SerializeToString()
    files = {ENSEMBLE_FILE: hashlib.sha256(payload).hexdigest()}
    planner_payload = None
    if planner is not None:
        _check_planner(planner.model, probe, action)
        check_batch_invariance(planner.model, probe)
        planner_payload = planner.model.SerializeToString()
        files[PLANNER_FILE] = hashlib.sha256(planner_payload).hexdigest()
    manifest = Manifest.model_validate(
        {
            "format_version": FORMAT_VERSION_2,
            "name": name,
            "version": version,
            "observation": dict(observation),
            "action": dict(action),
            "members": entries,
            "default_strategy": default_strategy,
            "files": files,
            "training": dict(training),
            "planner": None if planner is None else dict(planner.spec),
        }
    )
    _check_action_bounds(parts, manifest)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _write_atomically(out / ENSEMBLE_FILE, payload)
    (out / GATING_FILE).unlink(missing_ok=True)
    if planner_payload is None:
        (out / PLANNER_FILE).unlink(missing_ok=True)
    else:
        _write_atomically(out / PLANNER_FILE, planner_payload)
    _write_atomically(out / MANIFEST_FILE, manifest.model_dump_json(indent=2).encode() + b"\n")
    return out


def _check_planner(model: onnx.ModelProto, probe: NDArray[Any], action: Mapping[str, Any]) -> None:
    """The planner reads ``observation``, gives ``[B, 1, D]`` finite actions inside the bounds."""
    session = _session(model)
    inputs = [i.name for i in session.get_inputs()]
    outputs = [o.name for o in session.get_outputs()]
    if inputs != [INPUT_NAME] or outputs != [ACTION_OUTPUT]:
        raise ValueError(
            f"a planner graph reads {INPUT_NAME!r} and outputs {ACTION_OUTPUT!r}; "
            f"this one reads {inputs} and outputs {outputs}"
        )
    (actions,) = session.run([ACTION_OUTPUT], {INPUT_NAME: probe})
    dim = len(action["names"])
    if actions.shape != (probe.shape[0], 1, dim):
        raise ValueError(
            f"the planner gave actions of shape {actions.shape}; expected "
            f"[batch, 1, {dim}] (one deterministic member)"
        )
    low, high = np.asarray(action["low"]), np.asarray(action["high"])
    if not (np.all(np.isfinite(actions)) and np.all(actions >= low) and np.all(actions <= high)):
        raise ValueError("the planner gave non-finite actions or actions outside the bounds")


def member_entries(
    parts: Sequence[Part], members: Sequence[Mapping[str, Any]], obs_names: Sequence[str]
) -> list[dict[str, Any]]:
    """The manifest's ``members``: the caller's provenance plus what the parts say about each."""
    derived = [
        entry for index, p in enumerate(parts) for entry in _part_entries(p, index, obs_names)
    ]
    if len(members) != len(derived):
        raise ValueError(f"{len(members)} member entries for {len(derived)} members in the parts")
    entries = []
    for index, (given, facts) in enumerate(zip(members, derived, strict=True)):
        entry = {"seed": None, "source": "", **dict(given)}
        for key, value in facts.items():
            if key == "hidden_sizes" and key in entry:
                _check_padded(entry[key], value, index)
                continue
            if key in given and given[key] != value:
                raise ValueError(
                    f"member {index}: {key} {given[key]!r} but its part says {value!r}"
                )
            entry[key] = value
        entries.append(entry)
    return entries


def check_batch_invariance(model: onnx.ModelProto, probe: NDArray[Any]) -> None:
    """Every row's outputs must be bit-identical for every batch size ≥ 2 (design §5.6).

    Raises:
        ValueError: Some batch size changed some row's bits (an embedded graph is not row-wise).
    """
    session = _session(model)
    full = session.run(None, {INPUT_NAME: probe})
    for size in _INVARIANCE_BATCHES:
        for start in range(0, probe.shape[0] - size + 1, size):
            part = session.run(None, {INPUT_NAME: probe[start : start + size]})
            for got, reference in zip(part, full, strict=True):
                if not np.array_equal(got, reference[start : start + size]):
                    raise ValueError(
                        f"rows {start}..{start + size - 1} differ in batches of {size} from the "
                        "same rows of a larger batch: the graph's rows depend on the batch"
                    )


# --- branches -------------------------------------------------------------------------------------


def _add_graph_branch(
    g: _GraphBuilder, part: GraphMembers, prefix: str, with_sigma: bool
) -> tuple[str, str | None]:
    """Embed ``part.model`` (names prefixed) behind its preprocessing; outputs ``[B, n, D]``."""
    model = _at_opset(part.model)
    # The graph's own names get one more prefix, so they cannot meet the nodes added around it.
    embedded = compose.add_prefix(model, f"{prefix}graph_")
    graph = embedded.graph
    initialised = {t.name for t in graph.initializer}
    (graph_input,) = [i.name for i in graph.input if i.name not in initialised]
    x = g.node(
        "Gather",
        [INPUT_NAME, g.int_const(np.array(part.inputs), f"{prefix}columns")],
        f"{prefix}inputs",
        axis=1,
    )
    if part.obs_mean is not None and part.obs_std is not None:
        x = g.normalise(x, part.obs_mean, part.obs_std, prefix)
    if part.obs_clip is not None:
        bound = float(part.obs_clip)
        x = g.node(
            "Clip",
            [
                x,
                g.const(np.array(-bound), f"{prefix}clip_low"),
                g.const(np.array(bound), f"{prefix}clip_high"),
            ],
            f"{prefix}inputs_clipped",
        )
    g.node("Identity", [x], graph_input)
    g.nodes.extend(graph.node)
    g.initializers.extend(graph.initializer)
    outputs = [o.name for o in graph.output]
    if part.kind == "ensemble":
        action, sigma = outputs[0], (outputs[1] if part.graph_stochastic else None)
        if part.select is not None:
            picked = g.int_const(np.array(part.select), f"{prefix}select")
            action = g.node("Gather", [action, picked], f"{prefix}action", axis=1)
            if sigma is not None and with_sigma:
                sigma = g.node("Gather", [sigma, picked], f"{prefix}sigma", axis=1)
        return action, sigma if with_sigma else None
    axes = g.int_const(np.array([1]), f"{prefix}member_axis")
    assert part.action_scale is not None and part.action_bias is not None  # __post_init__
    if part.kind == "action":
        y = g.node(
            "Clip",
            [
                outputs[0],
                g.const(np.array(-1.0), f"{prefix}unit_low"),
                g.const(np.array(1.0), f"{prefix}unit_high"),
            ],
            f"{prefix}unit_action",
        )
    else:
        y = g.node("Tanh", [outputs[0]], f"{prefix}squashed")
    scaled = g.node(
        "Mul", [y, g.const(part.action_scale, f"{prefix}action_scale")], f"{prefix}scaled"
    )
    action = g.node(
        "Add", [scaled, g.const(part.action_bias, f"{prefix}action_bias")], f"{prefix}action_bd"
    )
    action = g.node("Unsqueeze", [action, axes], f"{prefix}action")
    if part.kind != "mean_log_std" or not with_sigma:
        return action, None
    log_std = g.node(
        "Clip",
        [
            outputs[1],
            g.const(np.array(LOG_STD_MIN), f"{prefix}log_std_min"),
            g.const(np.array(LOG_STD_MAX), f"{prefix}log_std_max"),
        ],
        f"{prefix}log_std_clipped",
    )
    sigma = g.node("Exp", [log_std], f"{prefix}sigma_bd")
    return action, g.node("Unsqueeze", [sigma, axes], f"{prefix}sigma")


def _graph_forward(
    part: GraphMembers, obs: NDArray[Any]
) -> tuple[Float32Array, Float32Array | None]:
    """``part`` computed from its original graph, the preprocessing and scaling in numpy."""
    x: Float32Array = np.asarray(obs, np.float32)[:, list(part.inputs)]
    if part.obs_mean is not None and part.obs_std is not None:
        mean, std = np.asarray(part.obs_mean, np.float32), np.asarray(part.obs_std, np.float32)
        x = ((x - mean) / std).astype(np.float32)
    if part.obs_clip is not None:
        x = np.clip(x, np.float32(-part.obs_clip), np.float32(part.obs_clip))
    session = _session(part.model)
    feed = {session.get_inputs()[0].name: x.astype(np.float32)}
    outputs = session.run(None, feed)
    if part.kind == "ensemble":
        picked = list(part.select) if part.select is not None else slice(None)
        sigma = outputs[1][:, picked] if part.graph_stochastic else None
        return outputs[0][:, picked], sigma
    assert part.action_scale is not None and part.action_bias is not None
    scale, bias = part.action_scale.astype(np.float32), part.action_bias.astype(np.float32)
    if part.kind == "action":
        action = bias + scale * np.clip(outputs[0], -1.0, 1.0)
        return action[:, None, :].astype(np.float32), None
    action = bias + scale * np.tanh(outputs[0])
    sigma = np.exp(np.clip(outputs[1], LOG_STD_MIN, LOG_STD_MAX))
    return action[:, None, :].astype(np.float32), sigma[:, None, :].astype(np.float32)


def _at_opset(model: onnx.ModelProto) -> onnx.ModelProto:
    """The graph converted to :data:`OPSET` (one opset per bundle graph), default domain only."""
    domains = {o.domain for o in model.opset_import if o.domain not in ("", "ai.onnx")}
    if domains:
        raise ValueError(f"embedded graphs may use only the default ONNX domain, not {domains}")
    (version,) = [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")]
    if version == OPSET:
        return model
    try:
        return version_converter.convert_version(model, OPSET)
    except Exception as exc:  # the converter raises bare RuntimeErrors and checker errors
        raise ValueError(
            f"cannot convert the graph from opset {version} to {OPSET}: {exc}"
        ) from exc


# --- manifest entries and checks ------------------------------------------------------------------


def _part_entries(part: Part, branch: int, obs_names: Sequence[str]) -> list[dict[str, Any]]:
    common = {"stochastic": part.stochastic, "branch": branch}
    if isinstance(part, StackedActorWeights):
        sizes = [int(np.shape(w)[2]) for w, _ in part.hidden]
        first = np.asarray(part.hidden[0][0] if part.hidden else part.mean_head[0])
        entries = []
        for member in range(part.members):
            # A masked input is a zero row of the member's first weights (trainer.export).
            read = np.any(first[member] != 0.0, axis=1)
            entries.append(
                common
                | {
                    "architecture": "mlp",
                    "hidden_sizes": sizes,
                    "inputs": [n for n, used in zip(obs_names, read, strict=True) if used],
                    "normalization": "zscore",
                }
            )
        return entries
    facts = common | {
        "architecture": "onnx",
        "inputs": [obs_names[i] for i in part.inputs],
        "normalization": "zscore" if part.obs_mean is not None else "none",
    }
    return [dict(facts) for _ in range(part.members)]


def _check_padded(declared: Any, stacked: list[int], index: int) -> None:
    widths = list(declared)
    if len(widths) != len(stacked) or any(
        not 0 < w <= s for w, s in zip(widths, stacked, strict=True)
    ):
        raise ValueError(
            f"member {index}: hidden_sizes {widths} must have the depth of its part {stacked} and "
            "fit in it (a narrower member padded with zero units)"
        )


def _check_action_bounds(parts: Sequence[Part], manifest: Manifest) -> None:
    """Every scaled member's reach, bias ± |scale|, must lie inside the manifest's bounds.

    An embedded ``ensemble`` graph is another bundle's, whose load already checked its actions.
    """
    low, high = np.asarray(manifest.action.low), np.asarray(manifest.action.high)
    for index, part in enumerate(parts):
        if isinstance(part, GraphMembers) and part.kind == "ensemble":
            continue
        scale, bias = part.action_scale, part.action_bias
        reach, centre = np.abs(np.asarray(scale, np.float64)), np.asarray(bias, np.float64)
        if np.any(centre - reach < low - 1e-6) or np.any(centre + reach > high + 1e-6):
            raise ValueError(
                f"part {index}: action_bias ± action_scale leaves the manifest's action bounds"
            )


def _action_dim(part: Part) -> int:
    return part.action_dim


def _probe(parts: Sequence[Part], obs_dim: int) -> Float32Array:
    """Observations around the first stacked part's training data (fixed, reproducible)."""
    rng = np.random.default_rng(0)
    z = rng.standard_normal((_PROBE_ROWS, obs_dim)) * 2.0
    stacked = [p for p in parts if isinstance(p, StackedActorWeights)]
    if not stacked:
        return z.astype(np.float32)
    return (stacked[0].obs_mean + z * stacked[0].obs_std).astype(np.float32)


def _session(model: onnx.ModelProto) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    return ort.InferenceSession(
        model.SerializeToString(), options, providers=["CPUExecutionProvider"]
    )
