"""The embedded default's batched ``ensemble.onnx`` answers its composed parts' bytes (issue #33).

The default is ``chorus compose research/training/sdp/default_bundle.json`` (the ``pooled``
bundle's 20 members in five stacked parts, with a planner) with its ``ensemble.onnx`` re-exported
by ``research/serving/restack_default.py`` as one batched graph. The ``pooled`` bundle keeps the
composed graph, so it is the reference: every output byte of the default's graph must be pooled's,
and restacking pooled's graph must give the default's file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest

from bundles.manifest import ENSEMBLE_FILE, read_manifest
from research.serving.restack_default import (
    dense_observations,
    main,
    mismatches,
    restack,
    restack_model,
)
from service.settings import embedded_model_dir

MODELS = embedded_model_dir()


def test_the_defaults_members_are_the_pooled_parts_byte_for_byte() -> None:
    default, pooled = (MODELS / name / ENSEMBLE_FILE for name in ("default", "pooled"))
    assert default.read_bytes() != pooled.read_bytes()  # the batched graph is what ships
    observations = dense_observations(read_manifest(MODELS / "default").obs_dim, 8192, seed=7)
    assert mismatches(pooled.read_bytes(), default.read_bytes(), observations) == []


def test_the_defaults_graph_is_the_restacked_pooled_graph() -> None:
    restacked = restack_model(onnx.load(str(MODELS / "pooled" / ENSEMBLE_FILE)))
    assert restacked.SerializeToString() == (MODELS / "default" / ENSEMBLE_FILE).read_bytes()
    assert len(restacked.graph.node) == 19  # against 87 in five parts


def test_restack_refuses_a_graph_that_is_not_stacked_parts(tmp_path: Path) -> None:
    bundle = tmp_path / "default"
    bundle.mkdir()
    for source in (MODELS / "default").iterdir():
        (bundle / source.name).write_bytes(source.read_bytes())
    before = {p.name: p.read_bytes() for p in bundle.iterdir()}
    with pytest.raises(ValueError, match="no part"):
        restack(bundle)  # already batched
    with pytest.raises(ValueError, match="layer"):  # one part, not a stacked actor
        restack_model(onnx.load(str(MODELS / "sdp" / ENSEMBLE_FILE)))
    assert {p.name: p.read_bytes() for p in bundle.iterdir()} == before


def test_the_restack_command_refuses_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([str(tmp_path / "nowhere")]) == 2  # no bundle: named, no traceback
    assert main([str(MODELS / "sdp")]) == 2  # not stacked parts (the bundle is not written)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and "nowhere" in lines[0] and "stacked actor" in lines[1]


def test_a_restacked_copy_of_pooled_loads_with_the_defaults_hash(tmp_path: Path) -> None:
    bundle = tmp_path / "pooled"
    bundle.mkdir()
    for source in (MODELS / "pooled").iterdir():
        (bundle / source.name).write_bytes(source.read_bytes())
    digest = restack(bundle)
    assert digest == read_manifest(MODELS / "default").files[ENSEMBLE_FILE]
    assert read_manifest(bundle).files[ENSEMBLE_FILE] == digest
    assert np.array_equal(
        np.frombuffer((bundle / ENSEMBLE_FILE).read_bytes(), np.uint8),
        np.frombuffer((MODELS / "default" / ENSEMBLE_FILE).read_bytes(), np.uint8),
    )
