"""A bundle's planner (design §2, ``planner``): every action is blended with ``planner.onnx``.

The pure blend against hand-computed values and properties; the manifest's rules; `chorus
compose` with a planner and its refusals; the runtime's load checks and predictions against the
blend computed by hand from the members and the planner graph; the real server's v1 and v2
answers; and `trainer.evaluation.served_policy`, the reference `chorus drive` is checked
against, on the same bundle.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import onnxruntime as ort
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bundles.aggregation import Aggregate, aggregate, blend_planner
from bundles.manifest import PLANNER_FILE, BundleError, Manifest, read_manifest
from bundles.numbers import to_json_numbers
from service.runtime import EnsembleRuntime
from service.settings import Settings
from tests.service_fixtures import build_test_bundle, running_server
from trainer.compose import compose_spec
from trainer.evaluation import bundle_members_fn, served_policy

BOUNDS = (np.array([-1.0]), np.array([1.0]))
OBS_DIM = 28


# --- the blend, pure ------------------------------------------------------------------------------


def test_blend_by_hand() -> None:
    combined = Aggregate(np.array([[0.5], [-0.8]]), np.array([[0.25, 0.75], [1.0, 0.0]]))
    mixed = blend_planner(combined, np.array([[-0.2], [0.4]]), 0.9, BOUNDS)
    # 0.1·0.5 + 0.9·(−0.2) = −0.13; 0.1·(−0.8) + 0.9·0.4 = 0.28
    np.testing.assert_allclose(mixed.action, [[-0.13], [0.28]], atol=1e-15)
    assert mixed.weights is not None
    np.testing.assert_allclose(mixed.weights, [[0.025, 0.075], [0.1, 0.0]], atol=1e-15)


def test_blend_is_clipped_to_the_bounds() -> None:
    mixed = blend_planner(
        Aggregate(np.array([[0.9]]), None),
        np.array([[0.9]]),
        0.5,
        (
            np.array([-0.5]),
            np.array([0.5]),
        ),
    )
    assert mixed.action.tolist() == [[0.5]] and mixed.weights is None


@pytest.mark.parametrize("blend", [-0.1, 1.5, float("nan")])
def test_blend_outside_zero_one_is_refused(blend: float) -> None:
    with pytest.raises(ValueError, match="planner blend"):
        blend_planner(Aggregate(np.zeros((1, 1)), None), np.zeros((1, 1)), blend, BOUNDS)


def test_blend_of_another_shape_is_refused() -> None:
    with pytest.raises(ValueError, match="shape"):
        blend_planner(Aggregate(np.zeros((2, 1)), None), np.zeros((1, 1)), 0.5, BOUNDS)


unit = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(
    arrays(np.float64, (5, 1), elements=unit),
    arrays(np.float64, (5, 1), elements=unit),
    st.floats(0.0, 1.0),
)
def test_blend_properties(action: np.ndarray, planned: np.ndarray, blend: float) -> None:
    mixed = blend_planner(Aggregate(action, None), planned, blend, BOUNDS).action
    assert np.all(mixed >= -1.0) and np.all(mixed <= 1.0)
    # Between the two (a convex combination inside the bounds needs no clipping).
    assert np.all(mixed >= np.minimum(action, planned) - 1e-12)
    assert np.all(mixed <= np.maximum(action, planned) + 1e-12)
    assert np.array_equal(
        blend_planner(Aggregate(action, None), planned, 0.0, BOUNDS).action, action
    )
    assert np.array_equal(
        blend_planner(Aggregate(action, None), planned, 1.0, BOUNDS).action, planned
    )


# --- bundles with a planner -----------------------------------------------------------------------


def compose_planned(
    tmp: Path,
    *,
    blend: Any = 0.75,
    planner: Path | None = None,
    default_strategy: str = "sigma_weighted",
    seed: int = 1,
    **extra: Any,
) -> Path:
    """Bundle ``planned`` in `tmp`: 4 test members (`seed`) and a one-member planner (`seed` + 1,
    unless `planner` is given) blended at `blend`; `extra` adds to the compose spec."""
    members = build_test_bundle(tmp / "parts", "members", members=4, seed=seed)
    planner = planner or build_test_bundle(
        tmp / "parts", "plan", members=1, stochastic=False, seed=seed + 1
    )
    spec = {
        "name": "planned",
        "version": "t.1",
        "default_strategy": default_strategy,
        "sources": [{"bundle": str(members)}],
        "planner": {"bundle": str(planner), "blend": blend, "label": "a one-member test bundle"},
        **extra,
    }
    return compose_spec(spec, tmp / "repo" / "planned", base_dir=tmp)


@pytest.fixture(scope="module")
def planned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return compose_planned(tmp_path_factory.mktemp("planner"))


def _observations(rows: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((rows, OBS_DIM)).astype(np.float32)


def _by_hand(bundle: Path, obs: np.ndarray, strategy: str) -> np.ndarray:
    """The members' strategy and the planner graph, blended by the formula of design §2."""
    actions, sigma = bundle_members_fn(bundle)(obs)
    combined = aggregate(strategy, actions, sigma).action
    session = ort.InferenceSession(str(bundle / PLANNER_FILE), providers=["CPUExecutionProvider"])
    planned = session.run(["action"], {"observation": obs})[0][:, 0, :]
    blend = read_manifest(bundle).planner.blend  # type: ignore[union-attr]
    return np.clip((1 - blend) * combined + blend * planned, -1.0, 1.0)


def test_compose_writes_the_planner_and_its_provenance(planned: Path) -> None:
    manifest = read_manifest(planned)
    assert manifest.has_planner and manifest.planner is not None
    assert manifest.planner.blend == 0.75 and manifest.planner.source == "a one-member test bundle"
    assert manifest.planner.training["bundle"] == {"name": "plan", "version": "test.1"}
    assert PLANNER_FILE in manifest.files and (planned / PLANNER_FILE).exists()
    # σ strategies still work: the members are all stochastic, the planner is not a member.
    assert (
        manifest.stochastic and manifest.n_members == 4 and "sigma_weighted" in manifest.strategies
    )


def test_runtime_blends_every_strategy(planned: Path) -> None:
    runtime = EnsembleRuntime(planned)
    runtime.load()
    obs = _observations(16)
    for strategy in ("sigma_weighted", "min_sigma", "mean", "data_center"):
        got = runtime.predict(obs, strategy, None)
        np.testing.assert_allclose(
            got.aggregate.action, _by_hand(planned, obs, strategy), atol=1e-6
        )
        assert got.aggregate.weights is not None
        np.testing.assert_allclose(got.aggregate.weights.sum(axis=1), 0.25, atol=1e-12)
    weighted = runtime.predict(obs, "weighted", {"weights": [1, 0, 0, 0]}).aggregate.action
    actions, _ = bundle_members_fn(planned)(obs)
    planner = runtime.infer(obs).planner_actions
    assert planner is not None
    np.testing.assert_allclose(weighted, 0.25 * actions[:, 0] + 0.75 * planner, atol=1e-6)


def test_rows_do_not_depend_on_the_batch(planned: Path) -> None:
    runtime = EnsembleRuntime(planned)
    runtime.load()
    obs = _observations(9, seed=3)
    batch = runtime.predict(obs, "sigma_weighted", None).aggregate.action
    for row in range(len(obs)):
        alone = runtime.predict(obs[row : row + 1], "sigma_weighted", None).aggregate.action
        assert np.array_equal(alone[0], batch[row])


def test_served_policy_is_the_runtime_rounded(planned: Path) -> None:
    """`chorus drive`'s in-process reference applies the planner as the server does."""
    runtime = EnsembleRuntime(planned)
    runtime.load()
    obs = _observations(12, seed=4)
    strategy, policy = served_policy(planned)
    assert strategy == "sigma_weighted"
    served = np.asarray(to_json_numbers(runtime.predict(obs, strategy, None).aggregate.action))
    assert np.array_equal(policy(obs), np.clip(served[:, 0], -1, 1))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"blend": 1.5}, "planner blend"),
        ({"blend": True}, "planner blend"),
        ({"blend": "0.5"}, "planner blend"),
    ],
)
def test_compose_refuses_a_bad_blend(tmp_path: Path, change: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        compose_planned(tmp_path, **change)
    assert not (tmp_path / "repo" / "planned").exists()


def test_compose_refuses_a_planner_of_several_or_stochastic_members(tmp_path: Path) -> None:
    several = build_test_bundle(tmp_path / "p", "two", members=2, stochastic=False)
    with pytest.raises(ValueError, match="one deterministic member"):
        compose_planned(tmp_path, planner=several)
    stochastic = build_test_bundle(tmp_path / "p", "sac", members=1, stochastic=True)
    with pytest.raises(ValueError, match="one deterministic member"):
        compose_planned(tmp_path, planner=stochastic)


def test_compose_refuses_a_planner_of_other_observations(tmp_path: Path) -> None:
    other = build_test_bundle(tmp_path / "p", "short", members=1, stochastic=False, obs_dim=5)
    with pytest.raises(ValueError, match="other observations"):
        compose_planned(tmp_path, planner=other)


def test_compose_refuses_a_malformed_planner_entry(tmp_path: Path) -> None:
    members = build_test_bundle(tmp_path / "p", "members", members=2)
    spec = {"version": "t", "sources": [{"bundle": str(members)}], "planner": {"blend": 0.5}}
    with pytest.raises(ValueError, match="planner must be"):
        compose_spec(spec, tmp_path / "out", base_dir=tmp_path)


# --- what the service refuses ---------------------------------------------------------------------


def _manifest_json(bundle: Path) -> dict[str, Any]:
    loaded: dict[str, Any] = json.loads((bundle / "manifest.json").read_text())
    return loaded


def test_manifest_needs_the_planner_entry_and_file_together(planned: Path) -> None:
    raw = _manifest_json(planned)
    without_entry = {**raw, "planner": None}
    with pytest.raises(ValueError, match="planner and files"):
        Manifest.model_validate(without_entry)
    without_file = {**raw, "files": {k: v for k, v in raw["files"].items() if k != PLANNER_FILE}}
    with pytest.raises(ValueError, match="planner and files"):
        Manifest.model_validate(without_file)
    for blend in (1.01, -0.5, float("nan")):
        with pytest.raises(ValueError, match="blend"):
            Manifest.model_validate({**raw, "planner": {**raw["planner"], "blend": blend}})


def _copy(planned: Path, tmp: Path) -> Path:
    copy = tmp / "planned"
    shutil.copytree(planned, copy)
    return copy


def test_an_unlisted_planner_file_is_refused(tmp_path: Path) -> None:
    bundle = build_test_bundle(tmp_path, "plain", members=2)
    (bundle / PLANNER_FILE).write_bytes(b"stray")
    with pytest.raises(BundleError, match=r"planner\.onnx is present but not listed"):
        EnsembleRuntime(bundle).load()


def _replace_planner(bundle: Path, graph: Path) -> None:
    data = graph.read_bytes()
    (bundle / PLANNER_FILE).write_bytes(data)
    raw = _manifest_json(bundle)
    raw["files"][PLANNER_FILE] = hashlib.sha256(data).hexdigest()
    (bundle / "manifest.json").write_text(json.dumps(raw))


def test_a_planner_graph_of_several_members_is_refused(planned: Path, tmp_path: Path) -> None:
    bundle = _copy(planned, tmp_path)
    two = build_test_bundle(tmp_path / "p", "two", members=2, stochastic=False)
    _replace_planner(bundle, two / "ensemble.onnx")
    with pytest.raises(BundleError, match=r"planner\.onnx action has shape"):
        EnsembleRuntime(bundle).load()


def test_a_planner_hash_mismatch_is_refused(planned: Path, tmp_path: Path) -> None:
    bundle = _copy(planned, tmp_path)
    other = build_test_bundle(tmp_path / "p", "other", members=1, stochastic=False, seed=9)
    shutil.copy(other / "ensemble.onnx", bundle / PLANNER_FILE)
    with pytest.raises(BundleError, match=r"planner\.onnx has sha256"):
        EnsembleRuntime(bundle).load()


# --- over HTTP ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def planned_server(planned: Path) -> Iterator[str]:
    with running_server(Settings(model_dir=planned.parent)) as url:
        yield url


def test_served_answers_carry_the_planner(planned: Path, planned_server: str) -> None:
    obs = _observations(3, seed=5)
    info = httpx.get(f"{planned_server}/v1/models/planned").json()
    assert info["manifest"]["planner"]["blend"] == 0.75
    batch = httpx.post(
        f"{planned_server}/v1/models/planned/act/batch",
        json={"observations": obs.tolist(), "members": True},
    ).json()
    np.testing.assert_allclose(
        batch["actions"], _by_hand(planned, obs, "sigma_weighted"), atol=1e-6
    )
    assert [p["blend"] for p in batch["planner"]] == [0.75] * 3
    one = httpx.post(
        f"{planned_server}/v1/models/planned/act", json={"observation": obs[0].tolist()}
    ).json()
    assert one["action"] == batch["actions"][0] and one["planner"] is None  # members not asked
    infer = httpx.post(
        f"{planned_server}/v2/models/planned/infer",
        json={
            "inputs": [
                {
                    "name": "observation",
                    "shape": [3, OBS_DIM],
                    "datatype": "FP32",
                    "data": obs.ravel().tolist(),
                }
            ]
        },
    ).json()
    outputs = {o["name"]: o["data"] for o in infer["outputs"]}
    assert outputs["action"] == [a[0] for a in batch["actions"]]
    assert outputs["planner_action"] == [p["action"][0] for p in batch["planner"]]


# --- the bridge's check of a planner against the home's battery -----------------------------------


def test_the_bridge_warns_when_the_planner_is_for_another_battery() -> None:
    from clients.home.cli import planner_battery_warning
    from service.settings import embedded_model_dir

    bundle = embedded_model_dir() / "default"
    if not (bundle / "manifest.json").exists():
        pytest.skip("the embedded default bundle is not in this checkout")
    manifest = read_manifest(bundle).model_dump(mode="json")
    assert planner_battery_warning(manifest, 6.4, 5.0) is None
    warning = planner_battery_warning(manifest, 12.8, 5.0)
    assert warning is not None
    assert "6.4 kWh / 5 kW battery" in warning and "12.8 kWh / 5 kW" in warning
    assert "--blend-rule sdp" in warning
    assert planner_battery_warning(manifest, 6.4, 7.0) is not None
    assert planner_battery_warning({**manifest, "planner": None}, 12.8, 5.0) is None
    unknown = {**manifest, "planner": {**manifest["planner"], "training": {}}}
    assert planner_battery_warning(unknown, 12.8, 5.0) is None
