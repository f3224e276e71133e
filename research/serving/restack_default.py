"""Re-export a bundle's ``ensemble.onnx`` of stacked parts as one batched graph, the same answers.

Issue #33. ``chorus compose`` writes a format 2 bundle of P stacked parts (``bundles.stacked``'s
layout, initializers prefixed ``part{k}_``) as P copies of the same 15 nodes side by side, then a
``Concat`` of their members: the embedded default's five 4-member parts are 77 nodes after
onnxruntime's optimiser, and a lone observation pays each node's overhead. Here the P parts become
one batch axis: the z-scores ``[P, 1, F]`` (each part keeps its own), the first layer as a batched
``MatMul`` ``[P, B, F] @ [P, F, M·H]`` then its bias, the hidden and head layers ``[P, M, B, H]
@ [P, M, H, H']``, the heads on ``[B, P·M, 2·D]``: 19 nodes. Every number is computed by the same
operation on the same operands as before (a ``Gemm`` with a bias is onnxruntime's MLAS product then
one add, as ``MatMul`` then ``Add`` is; the batched products are the per-part ones, matrix by
matrix), and :func:`restack` refuses to write unless the new graph's outputs equal the old one's
byte for byte on :func:`dense_observations` at several batch sizes.

Run (from the repository root; rewrites ``ensemble.onnx`` and its sha256 in ``manifest.json``)::

    PYTHONPATH=. .venv/bin/python research/serving/restack_default.py service/models/default

The embedded default was made so from ``chorus compose research/training/sdp/default_bundle.json``
(its ``ensemble.onnx`` is the ``pooled`` bundle's); ``tests/service/test_restacked_default.py``
holds it to that graph. Nothing else of the bundle changes, its version included: the answers are
the same bytes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
from numpy.typing import NDArray
from onnx import helper, numpy_helper

from bundles.manifest import ENSEMBLE_FILE, INPUT_NAME, BundleError, read_manifest
from service.runtime import session_options

PART_OPS = [
    "Sub", "Div", "Gemm", "Relu", "Reshape", "Transpose",
    *["MatMul", "Add", "Relu"], "MatMul", "Add", "Transpose",
    "Tanh", "Mul", "Add", "Split", "Exp",
]  # fmt: skip
"""One stochastic part with one hidden 2-D layer after the first, as ``bundles.stacked`` writes it
(the ``MatMul, Add, Relu`` triple repeats once per further hidden layer)."""
CHECK_BATCHES = (2, 3, 7, 64, 256, 1024)
"""Batch sizes of the equality check: 2 is a lone observation as the runtime runs it."""

Float32Array = NDArray[np.float32]


def dense_observations(obs_dim: int, rows: int, seed: int = 0) -> Float32Array:
    """Observations at several scales (z-scores near 0 up to far outside training), with zeros,
    −0.0 and rows repeated, for the byte-for-byte check."""
    rng = np.random.default_rng(seed)
    scales = rng.choice(np.array([1e-3, 0.1, 1.0, 10.0, 1e3]), size=(rows, 1))
    observations = (rng.standard_normal((rows, obs_dim)) * scales).astype(np.float32)
    observations[::17] = 0.0
    observations[1::17] = -0.0
    observations[2::17] = observations[3::17]
    return observations


def _part_ops(layers: int) -> list[str]:
    return PART_OPS[:6] + ["MatMul", "Add", "Relu"] * (layers - 2) + PART_OPS[9:]


def restack_model(source: onnx.ModelProto) -> onnx.ModelProto:
    """The batched graph of ``source``'s stacked parts (module docstring).

    Raises:
        ValueError: ``source`` is not P same-shaped stochastic parts of ``bundles.stacked``'s
            layout whose members are concatenated in part order.
    """
    init = {t.name: numpy_helper.to_array(t) for t in source.graph.initializer}
    parts = sorted({int(m.group(1)) for n in init if (m := re.match(r"part(\d+)_", n))})
    if not parts or parts != list(range(len(parts))):
        raise ValueError("no part{k}_ initializers numbered from 0")
    indices = [int(m.group(1)) for n in init if (m := re.match(r"part0_layer(\d+)_W$", n))]
    if len(indices) < 2:
        raise ValueError("part0 has not the layer{k}_W of a stacked actor")
    layers = 1 + max(indices)
    nodes = list(source.graph.node)
    expected = _part_ops(layers) * len(parts) + ["Concat", "Concat"]
    if [n.op_type for n in nodes] != expected:
        raise ValueError(f"nodes {[n.op_type for n in nodes]} are not {len(parts)} stacked parts")
    concat_inputs = [list(n.input) for n in nodes[-2:]]
    if concat_inputs != [[f"part{k}_{o}" for k in parts] for o in ("action", "sigma")]:
        raise ValueError(f"the outputs concatenate {concat_inputs}, not the parts in order")

    def stacked(name: str) -> NDArray[np.generic]:
        values = [init[f"part{k}_{name}"] for k in parts]
        if any(v.shape != values[0].shape or v.dtype != values[0].dtype for v in values):
            raise ValueError(f"the parts' {name} differ in shape or type")
        return np.stack(values)

    shape = stacked("layer0_shape")
    if not (shape == shape[0]).all() or shape[0][0] != -1:
        raise ValueError(f"the parts reshape their first layer to {shape.tolist()}")
    members, hidden = (int(v) for v in shape[0][1:])
    splits = stacked("heads_split_sizes")
    if not (splits == splits[0]).all() or splits[0][0] != splits[0][1]:
        raise ValueError(f"the parts split their heads as {splits.tolist()}")
    count = len(parts)
    initializers: list[onnx.TensorProto] = []
    graph_nodes: list[onnx.NodeProto] = []

    def const(name: str, value: NDArray[np.generic]) -> str:
        initializers.append(numpy_helper.from_array(np.ascontiguousarray(value), name))
        return name

    def node(op: str, inputs: list[str], output: str, **attrs: Any) -> str:
        graph_nodes.append(helper.make_node(op, inputs, [output], **attrs))
        return output

    x = node("Sub", [INPUT_NAME, const("obs_mean", stacked("obs_mean")[:, None, :])], "centred")
    x = node("Div", [x, const("obs_std", stacked("obs_std")[:, None, :])], "obs_z")  # [P, B, F]
    x = node("MatMul", [x, const("layer0_W", stacked("layer0_W"))], "layer0_matmul")
    x = node("Add", [x, const("layer0_b", stacked("layer0_b")[:, None, :])], "layer0_out")
    x = node("Relu", [x], "relu0")
    shape_pbmh = np.array([count, -1, members, hidden], np.int64)
    x = node("Reshape", [x, const("layer0_shape", shape_pbmh)], "layer0_pbmh")
    x = node("Transpose", [x], "layer0_pmbh", perm=[0, 2, 1, 3])  # [P, M, B, H]
    for index in range(1, layers):
        # [P, M, H, H'] and [P, M, 1, H']
        w, b = stacked(f"layer{index}_W"), stacked(f"layer{index}_b")
        x = node("MatMul", [x, const(f"layer{index}_W", w)], f"layer{index}_matmul")
        x = node("Add", [x, const(f"layer{index}_b", b)], f"layer{index}_out")
        if index < layers - 1:
            x = node("Relu", [x], f"relu{index}")
    x = node("Transpose", [x], "heads_bpmd", perm=[2, 0, 1, 3])  # [B, P, M, 2D]
    width = int(splits[0].sum())
    shape_bnd = np.array([-1, count * members, width], np.int64)
    x = node("Reshape", [x, const("heads_shape", shape_bnd)], "heads_bnd")
    x = node("Tanh", [x], "heads_tanh")
    scale = np.repeat(stacked("heads_scale"), members, axis=0)  # [P·M, 2D], per member its part's
    x = node("Mul", [x, const("heads_scale", scale)], "heads_scaled")
    offset = np.repeat(stacked("heads_offset"), members, axis=0)
    x = node("Add", [x, const("heads_offset", offset)], "heads_out")
    split = const("heads_split_sizes", splits[0])
    graph_nodes.append(helper.make_node("Split", [x, split], ["action", "log_std"], axis=2))
    node("Exp", ["log_std"], "sigma")
    graph = helper.make_graph(
        graph_nodes,
        "restacked",
        list(source.graph.input),
        list(source.graph.output),
        initializers,
    )
    model = helper.make_model(
        graph,
        opset_imports=list(source.opset_import),
        ir_version=source.ir_version,
        producer_name="research/serving/restack_default.py",
    )
    onnx.checker.check_model(model, full_check=True)
    return model


def mismatches(before: bytes, after: bytes, observations: Float32Array) -> list[str]:
    """Where two ensemble graphs' outputs differ in any byte (session options as served)."""
    sessions = [
        ort.InferenceSession(m, session_options(1), providers=["CPUExecutionProvider"])
        for m in (before, after)
    ]
    names = [o.name for o in sessions[0].get_outputs()]
    found = []
    for batch in CHECK_BATCHES:
        for start in range(0, len(observations) - batch + 1, batch):
            feed = {INPUT_NAME: observations[start : start + batch]}
            old, new = (s.run(names, feed) for s in sessions)
            found += [
                f"{name} of rows {start}:{start + batch}"
                for name, a, b in zip(names, old, new, strict=True)
                if a.shape != b.shape or a.tobytes() != b.tobytes()
            ]
    return found


def restack(bundle: Path, rows: int = 4096) -> str:
    """Rewrite ``bundle``'s ``ensemble.onnx`` batched and its hash in the manifest; the new
    sha256. Refuses (ValueError) unless every output byte is the old graph's."""
    manifest = read_manifest(bundle)
    path = bundle / ENSEMBLE_FILE
    before = path.read_bytes()
    after = restack_model(onnx.load_from_string(before)).SerializeToString()
    different = mismatches(before, after, dense_observations(manifest.obs_dim, rows))
    if different:
        raise ValueError(f"the batched graph differs from the parts: {different[:5]}")
    path.write_bytes(after)
    manifest_path = bundle / "manifest.json"
    document = json.loads(manifest_path.read_text())
    document["files"][ENSEMBLE_FILE] = hashlib.sha256(after).hexdigest()
    manifest_path.write_text(json.dumps(document, indent=2, ensure_ascii=False) + "\n")
    return str(document["files"][ENSEMBLE_FILE])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path, help="a bundle directory of stacked parts")
    args = parser.parse_args(argv)
    try:
        digest = restack(args.bundle)
    except (ValueError, BundleError, OSError) as exc:
        print(f"restack_default.py: {exc}", file=sys.stderr)
        return 2
    print(f"{args.bundle / ENSEMBLE_FILE}: batched, the same bytes out; sha256 {digest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
