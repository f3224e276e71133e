"""service.registry and service.runtime: validated loading, refusals, atomic reload, polling."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from bundles.manifest import BundleError, Manifest
from bundles.stacked import build_ensemble_onnx, numpy_forward
from service.registry import Registry, RegistryEvents, UnknownModelError
from service.runtime import EnsembleRuntime
from tests.service_fixtures import build_test_bundle, random_weights


def _edit_manifest(bundle: Path, **changes: object) -> None:
    path = bundle / "manifest.json"
    data = json.loads(path.read_text()) | changes
    path.write_text(json.dumps(data))


def _replace_graph(bundle: Path, model_bytes: bytes) -> None:
    """Swap ensemble.onnx for other bytes and re-sign the manifest: only graph checks can fail."""
    (bundle / "ensemble.onnx").write_bytes(model_bytes)
    data = json.loads((bundle / "manifest.json").read_text())
    data["files"]["ensemble.onnx"] = hashlib.sha256(model_bytes).hexdigest()
    (bundle / "manifest.json").write_text(json.dumps(data))


def test_runtime_predicts_what_numpy_computes(tmp_path: Path) -> None:
    bundle = build_test_bundle(tmp_path, "default", members=4, obs_dim=6, seed=5)
    runtime = EnsembleRuntime(bundle)
    assert not runtime.ready
    runtime.load()
    assert runtime.ready and runtime.manifest.n_members == 4
    obs = np.random.default_rng(0).standard_normal((3, 6)).astype(np.float32)
    prediction = runtime.predict(obs, "mean", None)
    actions, sigma = numpy_forward(random_weights(members=4, obs_dim=6, seed=5), obs)
    np.testing.assert_allclose(prediction.outputs.actions, actions, rtol=1e-5, atol=1e-6)
    assert sigma is not None and prediction.outputs.sigma is not None
    np.testing.assert_allclose(prediction.outputs.sigma, sigma, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(prediction.aggregate.action, actions.mean(axis=1), atol=1e-6)


def test_registry_serves_several_bundles(tmp_path: Path) -> None:
    build_test_bundle(tmp_path, "alpha", members=2, obs_dim=4)
    build_test_bundle(tmp_path, "beta", members=3, obs_dim=5, stochastic=False)
    (tmp_path / "__pycache__").mkdir()
    (tmp_path / ".hidden").mkdir()
    registry = Registry(tmp_path)
    registry.load_all()
    assert registry.names() == ["alpha", "beta"]
    assert registry.ready and registry.readiness_problems() == []
    assert registry.get("beta").manifest.n_members == 3
    with pytest.raises(UnknownModelError, match="loaded models: alpha, beta"):
        registry.get("gamma")


@pytest.mark.parametrize(
    ("break_bundle", "fragment"),
    [
        (lambda b: (b / "ensemble.onnx").write_bytes(b"junk"), "sha256"),
        (lambda b: (b / "manifest.json").unlink(), "missing"),
        (lambda b: _edit_manifest(b, format_version=7), "unsupported format_version 7"),
        (lambda b: _edit_manifest(b, name="other"), "differs from its directory"),
        (
            lambda b: _edit_manifest(
                b, observation={"names": [f"o{i}" for i in range(5)], "units": [""] * 5}
            ),
            "manifest implies",
        ),
        (
            lambda b: _edit_manifest(
                b,
                members=[{"algorithm": "sac", "seed": i, "stochastic": False} for i in range(2)],
                default_strategy="mean",
            ),
            "outputs are ['action', 'sigma'], expected ['action']",
        ),
        (lambda b: _replace_graph(b, b"not an onnx graph"), "not a loadable ONNX graph"),
    ],
)
def test_bad_bundles_are_refused_with_their_reason(
    tmp_path: Path, break_bundle: object, fragment: str
) -> None:
    build_test_bundle(tmp_path, "good", members=2, obs_dim=4)
    bad = build_test_bundle(tmp_path, "bad", members=2, obs_dim=4)
    break_bundle(bad)  # type: ignore[operator]
    registry = Registry(tmp_path)
    registry.load_all()
    assert registry.names() == ["good"]  # the good bundle still serves
    assert not registry.ready
    assert fragment in registry.failures()["bad"]
    assert any(fragment in p for p in registry.readiness_problems())


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
def test_non_finite_test_inference_is_refused(tmp_path: Path) -> None:
    bundle = build_test_bundle(tmp_path, "nan", members=2, obs_dim=3)
    weights = random_weights(members=2, obs_dim=3)
    # A denormal std turns the all-zero probe into ±inf after z-scoring, and inf − inf into NaN.
    tiny_std = type(weights)(**{**weights.__dict__, "obs_std": np.full(3, 1e-45)})
    _replace_graph(bundle, build_ensemble_onnx(tiny_std).SerializeToString())
    with pytest.raises(BundleError, match="non-finite"):
        EnsembleRuntime(bundle).load()


def test_fixed_batch_axis_is_refused(tmp_path: Path) -> None:
    bundle = build_test_bundle(tmp_path, "fixed", members=2, obs_dim=3)
    model = build_ensemble_onnx(random_weights(members=2, obs_dim=3))
    model.graph.input[0].type.tensor_type.shape.dim[0].dim_value = 1
    _replace_graph(bundle, model.SerializeToString())
    with pytest.raises(BundleError, match="dynamic batch axis"):
        EnsembleRuntime(bundle).load()


def test_empty_and_missing_repositories_are_not_ready(tmp_path: Path) -> None:
    empty = Registry(tmp_path)
    empty.load_all()
    assert not empty.ready
    assert "no bundles in" in empty.readiness_problems()[0]
    missing = Registry(tmp_path / "nowhere")
    missing.load_all()
    assert not missing.ready and "does not exist" in missing.readiness_problems()[0]


def test_reload_swaps_only_after_every_check(tmp_path: Path) -> None:
    events: list[tuple[str, ...]] = []
    registry = Registry(
        tmp_path,
        events=RegistryEvents(
            loaded=lambda new, old: events.append(
                ("loaded", new.version, old.version if old else "")
            ),
            reloaded=lambda name, outcome: events.append(("reload", name, outcome)),
        ),
    )
    build_test_bundle(tmp_path, "m", members=2, obs_dim=3, version="v1")
    registry.load_all()
    first = registry.get("m")
    build_test_bundle(tmp_path, "m", members=3, obs_dim=3, version="v2", seed=1)
    manifest = registry.reload("m")
    assert isinstance(manifest, Manifest) and manifest.version == "v2"
    assert registry.get("m").manifest.n_members == 3
    # A request that held the old runtime still runs on it.
    assert first.manifest.version == "v1"
    assert first.predict(np.zeros((1, 3), np.float32), "mean", None).aggregate.action.shape == (
        1,
        1,
    )

    (tmp_path / "m" / "ensemble.onnx").write_bytes(b"half-written")
    with pytest.raises(BundleError, match="sha256"):
        registry.reload("m")
    assert registry.get("m").manifest.version == "v2"  # the old version keeps serving
    assert registry.ready  # a refused reload of a serving bundle does not unready the server
    assert events == [
        ("loaded", "v1", ""),
        ("loaded", "v2", "v1"),
        ("reload", "m", "success"),
        ("reload", "m", "failure"),
    ]


@pytest.mark.parametrize("name", ["../m", "..", "nope", ".hidden", "a/b"])
def test_reload_refuses_names_outside_the_repository(tmp_path: Path, name: str) -> None:
    build_test_bundle(tmp_path / "repo", "m", members=2, obs_dim=3)
    build_test_bundle(tmp_path, "outside", members=2, obs_dim=3)
    registry = Registry(tmp_path / "repo")
    registry.load_all()
    with pytest.raises(UnknownModelError):
        registry.reload(name)


def test_poll_reloads_changed_and_new_bundles_only(tmp_path: Path) -> None:
    build_test_bundle(tmp_path, "a", members=2, obs_dim=3, version="v1")
    registry = Registry(tmp_path)
    registry.load_all()
    assert registry.poll() == []  # nothing changed since loading
    build_test_bundle(tmp_path, "a", members=2, obs_dim=3, version="v2")
    _bump_mtime(tmp_path / "a" / "manifest.json")
    build_test_bundle(tmp_path, "b", members=2, obs_dim=3, version="v1")
    assert sorted(registry.poll()) == [("a", "success"), ("b", "success")]
    assert registry.get("a").manifest.version == "v2" and registry.names() == ["a", "b"]
    (tmp_path / "b" / "ensemble.onnx").write_bytes(b"broken")
    assert registry.poll() == [("b", "failure")]
    assert registry.poll() == []  # a refused bundle is not retried until its files change again
    assert registry.get("b").manifest.version == "v1"


def _bump_mtime(path: Path) -> None:
    # Rewrites within one timestamp tick could look unchanged; make the change visible.
    stat = path.stat()
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))
