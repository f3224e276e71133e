"""bundles.stacked (numpy → ONNX) and bundles.manifest (manifest schema, file checks)."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from bundles.manifest import (
    BundleError,
    Manifest,
    read_files,
    read_manifest,
    unsupported_reason,
)
from bundles.stacked import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    OPSET,
    StackedActorWeights,
    build_ensemble_onnx,
    build_gating_onnx,
    numpy_forward,
    numpy_gating_forward,
    write_bundle,
)
from tests.service_fixtures import build_test_bundle, random_gating, random_weights


def _session(model: onnx.ModelProto) -> ort.InferenceSession:
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])


def _one_member(log_std: bool = True) -> StackedActorWeights:
    # F=1, N=1, D=1, no hidden layer: z = (o − 1)/2, μ = 2z, raw log σ = 0.
    return StackedActorWeights(
        obs_mean=np.array([1.0]),
        obs_std=np.array([2.0]),
        hidden=[],
        mean_head=(np.array([[[2.0]]]), np.array([[0.0]])),
        log_std_head=(np.array([[[0.0]]]), np.array([[0.0]])) if log_std else None,
        action_scale=np.array([0.5]),
        action_bias=np.array([0.1]),
    )


def test_forward_pass_matches_hand_computed_member() -> None:
    action, sigma = numpy_forward(_one_member(), np.array([[3.0]]))
    # z = 1, μ = 2 → a = 0.1 + 0.5·tanh(2); log σ = −5 + 3.5·(tanh 0 + 1) = −1.5
    np.testing.assert_allclose(action, [[[0.1 + 0.5 * math.tanh(2.0)]]], rtol=1e-6)
    assert sigma is not None
    np.testing.assert_allclose(
        sigma, [[[math.exp(LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN))]]]
    )
    np.testing.assert_allclose(sigma, [[[math.exp(-1.5)]]], rtol=1e-6)
    out = _session(build_ensemble_onnx(_one_member())).run(
        None, {"observation": np.array([[3.0]], np.float32)}
    )
    np.testing.assert_allclose(out[0], action, rtol=1e-6)
    np.testing.assert_allclose(out[1], sigma, rtol=1e-6)


@pytest.mark.parametrize(
    ("members", "hidden", "action_dim"), [(1, (), 1), (4, (16,), 1), (3, (8, 8), 2)]
)
@pytest.mark.parametrize("batch", [1, 7])
def test_onnxruntime_matches_numpy(
    members: int, hidden: tuple[int, ...], action_dim: int, batch: int
) -> None:
    weights = random_weights(
        members=members, obs_dim=5, action_dim=action_dim, hidden=hidden, seed=3
    )
    obs = np.random.default_rng(1).standard_normal((batch, 5)).astype(np.float32)
    action, sigma = _session(build_ensemble_onnx(weights)).run(None, {"observation": obs})
    ref_action, ref_sigma = numpy_forward(weights, obs)
    assert action.shape == sigma.shape == (batch, members, action_dim)
    np.testing.assert_allclose(action, ref_action, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(sigma, ref_sigma, rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(action) <= 1.0)
    assert np.all(
        (sigma >= math.exp(LOG_STD_MIN) * 0.999) & (sigma <= math.exp(LOG_STD_MAX) * 1.001)
    )


def test_graph_io_dynamic_batch_and_opset() -> None:
    model = build_ensemble_onnx(random_weights(members=4, obs_dim=28))
    onnx.checker.check_model(model, full_check=True)
    assert [o.version for o in model.opset_import if o.domain == ""] == [OPSET]
    (obs,) = model.graph.input
    assert obs.name == "observation"
    assert [d.dim_param or d.dim_value for d in obs.type.tensor_type.shape.dim] == ["batch", 28]
    outputs = {
        o.name: [d.dim_param or d.dim_value for d in o.type.tensor_type.shape.dim]
        for o in model.graph.output
    }
    assert outputs == {"action": ["batch", 4, 1], "sigma": ["batch", 4, 1]}


def test_deterministic_graph_has_no_sigma_output() -> None:
    model = build_ensemble_onnx(random_weights(members=2, obs_dim=3, stochastic=False))
    assert [o.name for o in model.graph.output] == ["action"]
    assert (
        numpy_forward(random_weights(members=2, obs_dim=3, stochastic=False), np.zeros((1, 3)))[1]
        is None
    )


def test_node_count_does_not_grow_with_members() -> None:
    # Members are stacked tensors in one batched MatMul per layer, not N branches.
    counts = {
        n: len(build_ensemble_onnx(random_weights(members=n, obs_dim=6)).graph.node)
        for n in (1, 4, 16)
    }
    assert len(set(counts.values())) == 1, counts


def test_gating_graph_matches_numpy_and_rows_sum_to_one() -> None:
    gating = random_gating(members=4, obs_dim=6)
    obs = np.random.default_rng(2).standard_normal((9, 6)).astype(np.float32)
    (weights,) = _session(build_gating_onnx(gating)).run(None, {"observation": obs})
    np.testing.assert_allclose(weights, numpy_gating_forward(gating, obs), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, rtol=1e-5)
    assert weights.shape == (9, 4) and np.all(weights >= 0)


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"obs_std": np.array([1.0, 0.0, 1.0])}, "obs_std must be > 0"),
        ({"obs_std": np.ones(2)}, "shape [obs_dim]"),
        ({"action_bias": np.array([np.nan])}, "finite"),
        ({"action_scale": np.ones(2)}, "action_scale"),
        ({"mean_head": (np.zeros((3, 8, 1)), np.zeros((3, 1)))}, "mean_head"),
        ({"log_std_head": (np.zeros((3, 16, 2)), np.zeros((3, 2)))}, "log_std_head"),
    ],
)
def test_inconsistent_weights_are_refused(change: dict[str, object], fragment: str) -> None:
    base = random_weights(members=3, obs_dim=3)
    fields = {f: getattr(base, f) for f in base.__dataclass_fields__} | change
    with pytest.raises(ValueError, match=None) as info:
        StackedActorWeights(**fields)  # type: ignore[arg-type]
    assert fragment in str(info.value)


# --- write_bundle + manifest ---------------------------------------------------------------------


def test_written_bundle_validates_and_hashes_match(tmp_path: Path) -> None:
    bundle = build_test_bundle(tmp_path, "alpha", members=3, obs_dim=5, gating=True)
    manifest = read_manifest(bundle)
    contents = read_files(bundle, manifest)
    assert manifest.name == "alpha" and manifest.n_members == 3 and manifest.obs_dim == 5
    assert contents["ensemble.onnx"] == (bundle / "ensemble.onnx").read_bytes()
    assert manifest.files["ensemble.onnx"] == hashlib.sha256(contents["ensemble.onnx"]).hexdigest()
    assert manifest.has_gating and "gating" in manifest.strategies
    assert sorted(p.name for p in bundle.iterdir()) == [
        "ensemble.onnx",
        "gating.onnx",
        "manifest.json",
    ]


def test_rewriting_without_gating_removes_the_old_gating_file(tmp_path: Path) -> None:
    build_test_bundle(tmp_path, "alpha", members=2, obs_dim=4, gating=True)
    bundle = build_test_bundle(tmp_path, "alpha", members=2, obs_dim=4, gating=False)
    read_files(bundle, read_manifest(bundle))
    assert not (bundle / "gating.onnx").exists()


def _write(tmp_path: Path, **overrides: object) -> Path:
    weights = random_weights(members=2, obs_dim=3)
    kwargs: dict[str, object] = {
        "name": "b",
        "version": "1",
        "observation": {"names": ["x", "y", "z"], "units": ["", "", ""]},
        "action": {"names": ["a"], "low": [-1.0], "high": [1.0]},
        "members": [{"algorithm": "sac", "seed": i, "stochastic": True} for i in range(2)],
        "default_strategy": "sigma_weighted",
        "training": {},
    } | overrides
    return write_bundle(tmp_path / "b", weights, **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("overrides", "fragment"),
    [
        (
            {"observation": {"names": ["x", "y"], "units": ["", ""]}},
            "2 observation names for obs_dim 3",
        ),
        (
            {"members": [{"algorithm": "sac", "seed": 0, "stochastic": True}]},
            "1 members listed, 2 stacked",
        ),
        ({"action": {"names": ["a"], "low": [-0.5], "high": [1.0]}}, "action bounds"),
        ({"default_strategy": "gating"}, "not supported by this bundle"),
        ({"name": "../escape"}, "must match"),
    ],
)
def test_write_bundle_refuses_a_manifest_that_disagrees(
    tmp_path: Path, overrides: dict[str, object], fragment: str
) -> None:
    with pytest.raises(ValueError, match=None) as info:
        _write(tmp_path, **overrides)
    assert fragment in str(info.value)
    assert not (tmp_path / "b" / "manifest.json").exists()


def _manifest_dict(tmp_path: Path) -> dict[str, object]:
    bundle = build_test_bundle(tmp_path, "m", members=2, obs_dim=3)
    data: dict[str, object] = json.loads((bundle / "manifest.json").read_text())
    return data


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"format_version": 3}, "unsupported format_version 3"),
        ({"name": "../../etc"}, "must match"),
        ({"name": ".hidden"}, "must match"),
        ({"files": {"ensemble.onnx": "0" * 64, "../x.onnx": "0" * 64}}, "unexpected file"),
        ({"files": {"gating.onnx": "0" * 64}}, "must list ensemble.onnx"),
        ({"files": {"ensemble.onnx": "abc"}}, "64 lowercase hex"),
        ({"default_strategy": "teleport"}, "not supported"),
        ({"members": []}, "at least 1"),
        ({"surprise": 1}, "Extra inputs"),
        ({"observation": {"names": ["a", "a", "b"], "units": ["", "", ""]}}, "unique"),
        ({"observation": {"names": ["a", "b", "c"], "units": [""]}}, "3 names but 1 units"),
        ({"action": {"names": ["a"], "low": [1.0], "high": [-1.0]}}, "below its high"),
    ],
)
def test_manifest_schema_refuses(tmp_path: Path, change: dict[str, object], fragment: str) -> None:
    data = _manifest_dict(tmp_path) | change
    with pytest.raises(ValueError, match=None) as info:
        Manifest.model_validate(data)
    assert fragment in str(info.value)


def test_mixed_stochastic_members_are_refused(tmp_path: Path) -> None:
    data = _manifest_dict(tmp_path)
    data["members"] = [
        {"algorithm": "sac", "seed": 0, "stochastic": True},
        {"algorithm": "td3", "seed": 1, "stochastic": False},
    ]
    data["default_strategy"] = "mean"
    with pytest.raises(ValueError, match="all stochastic or all deterministic"):
        Manifest.model_validate(data)


def test_deterministic_bundle_supports_no_sigma_strategies(tmp_path: Path) -> None:
    manifest = read_manifest(
        build_test_bundle(tmp_path, "det", members=2, obs_dim=3, stochastic=False)
    )
    assert "sigma_weighted" not in manifest.strategies and "min_sigma" not in manifest.strategies
    assert "mean" in manifest.strategies and "gating" not in manifest.strategies
    reason = unsupported_reason(manifest, "sigma_weighted")
    assert reason is not None and "deterministic" in reason
    assert unsupported_reason(manifest, "mean") is None


def test_read_manifest_reports_missing_and_garbage(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="missing"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match="not readable JSON"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format_version": 9}))
    with pytest.raises(BundleError, match="unsupported format_version 9"):
        read_manifest(tmp_path)


def test_verify_files_catches_tampering(tmp_path: Path) -> None:
    bundle = build_test_bundle(tmp_path, "t", members=2, obs_dim=3)
    manifest = read_manifest(bundle)
    with (bundle / "ensemble.onnx").open("ab") as handle:
        handle.write(b"\0")
    with pytest.raises(BundleError, match="sha256"):
        read_files(bundle, manifest)
    (bundle / "ensemble.onnx").unlink()
    with pytest.raises(BundleError, match="missing"):
        read_files(bundle, manifest)


def test_unlisted_gating_file_is_refused(tmp_path: Path) -> None:
    bundle = build_test_bundle(tmp_path, "t", members=2, obs_dim=3)
    (bundle / "gating.onnx").write_bytes(b"stray")
    with pytest.raises(BundleError, match="not listed"):
        read_files(bundle, read_manifest(bundle))
