"""Bundle format 2 (bundles.heterogeneous, bundles.manifest) and chorus compose (trainer.compose).

A heterogeneous bundle here is built from the embedded default bundle's SAC members, random
deterministic members of another shape and a Stable-Baselines3-style actor that the test exports
from torch itself (obs → action with its own normalisation, ``torch.onnx.export`` as SB3's export
docs do); it is served by a real uvicorn server.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from torch import nn

from bundles.heterogeneous import (
    GraphMembers,
    build_heterogeneous_onnx,
    check_batch_invariance,
    parts_forward,
    write_bundle_v2,
)
from bundles.manifest import BundleError, Manifest, read_files, read_manifest, unsupported_reason
from bundles.stacked import StackedActorWeights, build_ensemble_onnx, numpy_forward
from chorus.cli import main
from service.runtime import EnsembleRuntime
from tests import REPO_ROOT
from tests.service_fixtures import random_weights, running_server
from trainer.compose import compose_spec, stacked_from_graph
from trainer.external import external_members, write_metadata

DEFAULT = REPO_ROOT / "tests/data/bundles/former_default"
"""A trained format 1 bundle (diverse SAC, N = 4): the randomised method's fold-1 trial 0, which
was the embedded default (2026-12-18.2) until that became the pooled bundle with a planner; a copy
of research/training/domain_randomization/bundle_trial0, so that no test reads the lab."""
OBS_DIM = 28
SB3_INPUTS = ("hour", "solar_generation", "electrical_storage_soc", "electricity_pricing")


class SB3StyleActor(nn.Module):
    """What SB3's ``OnnxablePolicy`` exports for TD3: normalised obs → MLP → tanh, in [−1, 1]."""

    def __init__(self, inputs: int) -> None:
        super().__init__()
        torch.manual_seed(3)
        self.register_buffer("obs_mean", torch.linspace(0.0, 1.0, inputs))
        self.register_buffer("obs_std", torch.linspace(1.0, 3.0, inputs))
        self.mu = nn.Sequential(nn.Linear(inputs, 32), nn.ReLU(), nn.Linear(32, 1), nn.Tanh())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.mu((observation - self.obs_mean) / self.obs_std)


def export_sb3_actor(path: Path, *, metadata: dict[str, Any] | None = None) -> SB3StyleActor:
    """Export the actor as SB3's docs do (dynamic batch axis, opset 17)."""
    actor = SB3StyleActor(len(SB3_INPUTS)).eval()
    torch.onnx.export(
        actor,
        (torch.zeros(1, len(SB3_INPUTS)),),
        str(path),
        input_names=["input"],
        output_names=["action"],
        dynamic_axes={"input": {0: "batch"}, "action": {0: "batch"}},
        opset_version=17,
        dynamo=False,
    )
    if metadata is not None:
        model = onnx.load(str(path))
        write_metadata(model, metadata)
        onnx.save(model, str(path))
    return actor


def default_observations(rows: int, seed: int = 0) -> np.ndarray:
    """Observations around the default bundle's training data."""
    init = {
        t.name: onnx.numpy_helper.to_array(t)
        for t in onnx.load(DEFAULT / "ensemble.onnx").graph.initializer
    }
    rng = np.random.default_rng(seed)
    z = rng.uniform(-2.0, 2.0, (rows, OBS_DIM))
    return (init["obs_mean"] + z * init["obs_std"]).astype(np.float32)


@pytest.fixture(scope="module")
def sb3_actor_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sb3") / "td3_actor.onnx"
    export_sb3_actor(path, metadata={"observation_names": list(SB3_INPUTS), "algorithm": "sb3_td3"})
    return path


@pytest.fixture(scope="module")
def composed(tmp_path_factory: pytest.TempPathFactory, sb3_actor_file: Path) -> Path:
    """models/het: default members 0 and 2, a deterministic format 1 bundle, the SB3 actor."""
    repo = tmp_path_factory.mktemp("models")
    shutil.copytree(DEFAULT, repo / "default")
    manifest = json.loads((repo / "default" / "manifest.json").read_text())
    (repo / "default" / "manifest.json").write_text(json.dumps(manifest | {"name": "default"}))
    det = random_weights(members=3, hidden=(24, 12), stochastic=False, seed=5)
    det = StackedActorWeights(**{**det.__dict__, "action_scale": np.array([0.5])})
    det_dir = write_bundle_v2(
        repo / "det2",
        [det],
        name="det2",
        version="1",
        observation=read_manifest(DEFAULT).observation.model_dump(),
        action=read_manifest(DEFAULT).action.model_dump(),
        members=[{"algorithm": "td3", "seed": 7}] * 3,
        default_strategy="mean",
        training={},
    )
    spec = {
        "name": "het",
        "version": "t.1",
        "default_strategy": "mean",
        "sources": [
            {"bundle": str(repo / "default"), "members": [0, 2]},
            {"bundle": str(det_dir), "members": [1, 2]},
            {"onnx": str(sb3_actor_file)},
        ],
        "training": {"purpose": "test"},
    }
    spec_path = repo.parent / "het.json"
    spec_path.write_text(json.dumps(spec))
    assert main(["compose", str(spec_path), "--out", str(repo / "het")]) == 0
    return repo


# --- format 2 graphs ------------------------------------------------------------------------------


def test_mixed_graph_has_no_sigma_and_matches_each_part() -> None:
    sac = random_weights(members=3, hidden=(16, 16), seed=1)
    td3 = random_weights(members=2, hidden=(8,), stochastic=False, seed=2)
    model = build_heterogeneous_onnx([sac, td3], OBS_DIM)
    assert [o.name for o in model.graph.output] == ["action"]
    obs = np.random.default_rng(0).standard_normal((10, OBS_DIM)).astype(np.float32)
    (action,) = ort.InferenceSession(model.SerializeToString()).run(None, {"observation": obs})
    assert action.shape == (10, 5, 1)
    np.testing.assert_allclose(action[:, :3], numpy_forward(sac, obs)[0], atol=1e-5)
    np.testing.assert_allclose(action[:, 3:], numpy_forward(td3, obs)[0], atol=1e-5)


def test_all_stochastic_format2_keeps_sigma() -> None:
    parts = [
        random_weights(members=2, hidden=(16,), seed=1),
        random_weights(members=1, hidden=(9, 9), seed=2),
    ]
    model = build_heterogeneous_onnx(parts, OBS_DIM)
    obs = np.random.default_rng(1).standard_normal((6, OBS_DIM)).astype(np.float32)
    action, sigma = ort.InferenceSession(model.SerializeToString()).run(None, {"observation": obs})
    want_action, want_sigma = parts_forward(parts, obs)
    assert want_sigma is not None and sigma.shape == (6, 3, 1)
    np.testing.assert_allclose(sigma, want_sigma, rtol=1e-5)
    np.testing.assert_allclose(action, want_action, atol=1e-5)


@pytest.mark.parametrize("stochastic", [True, False])
def test_format2_rows_are_bit_identical_across_batch_sizes(
    stochastic: bool, sb3_actor_file: Path
) -> None:
    sb3 = external_members(
        sb3_actor_file,
        {},
        observation_names=read_manifest(DEFAULT).observation.names,
        action_low=[-1.0],
        action_high=[1.0],
    ).part
    parts: list[Any] = [
        random_weights(members=4, hidden=(32, 32), seed=3),
        random_weights(members=2, hidden=(400, 300), stochastic=stochastic, seed=4),
        sb3,
    ]
    model = build_heterogeneous_onnx(parts, OBS_DIM)
    obs = default_observations(70)
    check_batch_invariance(model, obs)  # raises on any differing bit
    session = ort.InferenceSession(model.SerializeToString())
    full = session.run(None, {"observation": obs})[0]
    for size in (2, 5, 33):
        part = session.run(None, {"observation": obs[7 : 7 + size]})[0]
        assert np.array_equal(part, full[7 : 7 + size])


def test_deterministic_format1_graph_is_batch_invariant() -> None:
    """One-column heads used to take a batch-dependent path (every deterministic D = 1 bundle)."""
    weights = random_weights(members=4, hidden=(64, 64), stochastic=False, seed=6)
    check_batch_invariance(build_ensemble_onnx(weights), default_observations(64, seed=2))


def test_default_bundle_reads_back_and_rebuilds_to_the_same_bytes() -> None:
    """Format 1 is unchanged: the shipped default graph is exactly what the builder makes of it."""
    manifest = read_manifest(DEFAULT)
    data = read_files(DEFAULT, manifest)["ensemble.onnx"]
    weights = stacked_from_graph(onnx.load_from_string(data), manifest)
    assert weights.members == 4 and weights.stochastic
    assert build_ensemble_onnx(weights).SerializeToString() == data


# --- manifest validation --------------------------------------------------------------------------


def _v2_manifest(**changes: Any) -> dict[str, Any]:
    member = {
        "algorithm": "td3",
        "stochastic": False,
        "branch": 0,
        "architecture": "mlp",
        "hidden_sizes": [8],
        "inputs": ["a", "b"],
        "normalization": "zscore",
    }
    data: dict[str, Any] = {
        "format_version": 2,
        "name": "x",
        "version": "1",
        "observation": {"names": ["a", "b"], "units": ["", ""]},
        "action": {"names": ["u"], "low": [-1.0], "high": [1.0]},
        "members": [member, {**member, "branch": 1, "stochastic": True, "algorithm": "sac"}],
        "default_strategy": "mean",
        "files": {"ensemble.onnx": "0" * 64},
    }
    for key, value in changes.items():
        data[key] = value
    return data


def test_mixed_manifest_strategies_and_reason() -> None:
    manifest = Manifest.model_validate(_v2_manifest())
    assert not manifest.stochastic and manifest.deterministic_members == [0]
    assert "sigma_weighted" not in manifest.strategies and "density" in manifest.strategies
    reason = unsupported_reason(manifest, "min_sigma")
    assert reason is not None and "deterministic members: 0 (td3)" in reason


@pytest.mark.parametrize(
    ("members", "fragment"),
    [
        ([{"algorithm": "sac", "seed": 0, "stochastic": True}], "member 0: branch: Field required"),
        ([{"branch": 1}], "branches must be numbered"),
        ([{"inputs": ["a", "zzz"]}], "reads unknown observations ['zzz']"),
        ([{}, {"branch": 0, "stochastic": True}], "differs from its branch 0"),
        ([{"architecture": "mlp", "hidden_sizes": None}], "needs hidden_sizes"),
        ([{"normalization": "minmax"}], "normalization"),
        ([{"colour": "red"}], "colour"),
    ],
)
def test_format2_manifest_refusals(
    members: list[dict[str, Any]], fragment: str, tmp_path: Path
) -> None:
    base = _v2_manifest()["members"][0]
    entries = [m if "seed" in m and "branch" not in m else {**base, **m} for m in members]
    (tmp_path / "manifest.json").write_text(json.dumps(_v2_manifest(members=entries)))
    with pytest.raises(BundleError) as caught:
        read_manifest(tmp_path)
    assert fragment in str(caught.value)


def test_format1_still_refuses_mixed_members(tmp_path: Path) -> None:
    data = _v2_manifest(
        format_version=1,
        members=[
            {"algorithm": "sac", "seed": 0, "stochastic": True},
            {"algorithm": "td3", "seed": 0, "stochastic": False},
        ],
    )
    (tmp_path / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(BundleError, match="all stochastic or all deterministic"):
        read_manifest(tmp_path)


# --- compose --------------------------------------------------------------------------------------


def test_compose_parity_and_manifest(composed: Path, sb3_actor_file: Path) -> None:
    manifest = read_manifest(composed / "het")
    assert manifest.format_version == 2
    assert [m.algorithm for m in manifest.members] == ["sac", "sac", "td3", "td3", "sb3_td3"]
    assert [m.branch for m in manifest.members] == [0, 0, 1, 1, 2]
    sb3 = manifest.members[4]
    assert sb3.architecture == "onnx" and sb3.inputs == list(SB3_INPUTS)
    assert manifest.members[2].hidden_sizes == [24, 12]
    sac_inputs = manifest.members[0].inputs
    assert "month" not in sac_inputs and "hour" in sac_inputs  # the default ignores month, day_type
    for entry in manifest.training["composed_from"]:
        assert entry["parity_max_abs_error"] <= 1e-5
    # Parity by hand: the composed graph against the default graph and the torch actor itself.
    obs = default_observations(50, seed=4)
    runtime = EnsembleRuntime(composed / "het")
    runtime.load()
    actions = runtime.infer(obs).actions
    default = ort.InferenceSession(str(DEFAULT / "ensemble.onnx")).run(None, {"observation": obs})
    np.testing.assert_allclose(actions[:, :2], default[0][:, [0, 2]], atol=1e-5)
    names = manifest.observation.names
    columns = [names.index(n) for n in SB3_INPUTS]
    actor = SB3StyleActor(len(SB3_INPUTS)).eval()
    with torch.no_grad():
        torch_action = actor(torch.as_tensor(obs[:, columns])).numpy()
    np.testing.assert_allclose(actions[:, 4], torch_action, atol=1e-5)


def test_compose_declarations_override_metadata(tmp_path: Path) -> None:
    path = tmp_path / "actor.onnx"
    export_sb3_actor(
        path, metadata={"observation_names": ["month", "hour", "day_type", "carbon_intensity"]}
    )
    spec = {
        "version": "1",
        "sources": [
            {
                "onnx": str(path),
                "observation_names": list(SB3_INPUTS),
                "action_low": [-0.5],
                "action_high": [0.5],
            }
        ],
    }
    out = compose_spec(spec, tmp_path / "ext", base_dir=tmp_path)
    manifest = read_manifest(out)
    assert (
        manifest.members[0].inputs == list(SB3_INPUTS)
        and manifest.members[0].algorithm == "external"
    )
    runtime = EnsembleRuntime(out)
    runtime.load()
    assert float(np.abs(runtime.infer(default_observations(40)).actions).max()) <= 0.5


def test_a_labelled_source_is_named_by_its_label_in_the_manifest(tmp_path: Path) -> None:
    export_sb3_actor(tmp_path / "actor.onnx", metadata={"observation_names": list(SB3_INPUTS)})
    spec = {
        "version": "1",
        "sources": [
            {"bundle": str(DEFAULT), "members": [1, 3], "label": "the default, fold 1"},
            {"onnx": "actor.onnx", "label": "an SB3 actor"},
        ],
    }
    manifest = read_manifest(compose_spec(spec, tmp_path / "out", base_dir=tmp_path))
    sources = [entry["source"] for entry in manifest.training["composed_from"]]
    assert sources == ["the default, fold 1", "an SB3 actor"]
    assert [m.source for m in manifest.members] == [
        "the default, fold 1#1",
        "the default, fold 1#3",
        "an SB3 actor",
    ]


@pytest.mark.parametrize(
    ("source", "fragment"),
    [
        ({"onnx": "actor.onnx", "observation_names": ["hour", "wind"]}, "does not have"),
        ({"onnx": "actor.onnx", "output": "mean_log_std"}, "needs 2 graph outputs"),
        ({"onnx": "actor.onnx", "observation_names": ["hour"]}, "input must be [batch, 1]"),
        ({"onnx": "actor.onnx", "flavour": 1}, "unknown declarations ['flavour']"),
        ({"bundle": str(DEFAULT), "members": [4]}, "distinct indices below 4"),
        ({"bundle": str(DEFAULT), "onnx": "actor.onnx"}, "exactly one of"),
        ({"bundle": str(DEFAULT), "label": " "}, "label must be a non-empty string"),
    ],
)
def test_compose_refusals(source: dict[str, Any], fragment: str, tmp_path: Path) -> None:
    export_sb3_actor(tmp_path / "actor.onnx", metadata={"observation_names": list(SB3_INPUTS)})
    with pytest.raises(ValueError) as caught:
        compose_spec({"version": "1", "sources": [source]}, tmp_path / "out", base_dir=tmp_path)
    assert fragment in str(caught.value)
    assert not (tmp_path / "out").exists()


def test_compose_cli_says_why(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "bad.json").write_text('{"version": "1", "sources": []}')
    assert main(["compose", str(tmp_path / "bad.json"), "--out", str(tmp_path / "o")]) == 2
    assert "needs sources" in capsys.readouterr().err


# --- served over HTTP -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def het_server(composed: Path) -> Iterator[str]:
    from service.settings import Settings

    with running_server(Settings(model_dir=composed)) as url:
        yield url


def test_served_mixed_bundle(het_server: str) -> None:
    info = httpx.get(f"{het_server}/v1/models/het").json()
    members = info["manifest"]["members"]
    assert [(m["algorithm"], m["hidden_sizes"]) for m in members] == [
        ("sac", [128, 128]),
        ("sac", [128, 128]),
        ("td3", [24, 12]),
        ("td3", [24, 12]),
        ("sb3_td3", None),
    ]
    assert "sigma_weighted" not in info["strategies"]
    obs = default_observations(3, seed=9).tolist()
    for strategy in ("mean", "data_center", "density", "majority_direction"):
        answer = httpx.post(
            f"{het_server}/v1/models/het/act",
            json={"observation": obs[0], "strategy": strategy, "members": True},
        )
        assert answer.status_code == 200, answer.text
        body = answer.json()
        assert body["diversity"]["sigma_cv"] is None
        assert all(m["sigma"] is None for m in body["members"]) and len(body["members"]) == 5
        assert -1.0 <= body["action"][0] <= 1.0
    for strategy in ("sigma_weighted", "min_sigma"):
        refused = httpx.post(
            f"{het_server}/v1/models/het/act/batch",
            json={"observations": obs, "strategy": strategy},
        )
        assert refused.status_code == 422
        message = refused.json()["error"]["message"]
        assert "deterministic members: 2 (td3), 3 (td3), 4 (sb3_td3)" in message
    # The default bundle next to it still serves σ-weighting.
    assert (
        httpx.post(f"{het_server}/v1/models/default/act", json={"observation": obs[0]}).status_code
        == 200
    )


def test_served_rows_do_not_depend_on_the_batch(het_server: str) -> None:
    obs = default_observations(9, seed=11).tolist()
    batch = httpx.post(
        f"{het_server}/v1/models/het/act/batch", json={"observations": obs, "strategy": "mean"}
    ).json()["actions"]
    for row, expected in zip(obs, batch, strict=True):
        alone = httpx.post(
            f"{het_server}/v1/models/het/act", json={"observation": row, "strategy": "mean"}
        )
        assert alone.json()["action"] == expected


def test_graph_members_validation() -> None:
    model = build_ensemble_onnx(random_weights(members=2, obs_dim=3))
    with pytest.raises(ValueError, match="select"):
        GraphMembers(
            model=model,
            inputs=(0, 1, 2),
            kind="ensemble",
            action_dim=1,
            select=(5,),
            graph_members=2,
        )
    with pytest.raises(ValueError, match="action_scale"):
        GraphMembers(model=model, inputs=(0,), kind="action", action_dim=1)
    with pytest.raises(ValueError, match="distinct"):
        GraphMembers(model=model, inputs=(0, 0), kind="ensemble", action_dim=1)


def test_specialised_members_from_checkpoints(tmp_path: Path) -> None:
    """Seed 002 §4.3.3: one TD3 member per source building, composed with a default member."""
    from trainer.algorithms import train
    from trainer.config import TD3Config

    for building in (1, 2):
        config = TD3Config(
            members=1,
            episodes=1,
            buildings=(building,),
            observation_steps=40,
            max_pass_steps=120,
            hidden_sizes=(16, 16),
            critic_hidden_sizes=(16, 16),
            batch_size=16,
        )
        result = train(config, tmp_path / f"building{building}")
        assert result.history[-1]["updates"] > 0
    spec = {
        "version": "1",
        "sources": [
            {"checkpoint": "building1"},
            {"checkpoint": "building2/checkpoint.pt"},
            {"bundle": str(DEFAULT), "members": [3]},
        ],
    }
    out = compose_spec(spec, tmp_path / "specialised", base_dir=tmp_path)
    manifest = read_manifest(out)
    assert [m.algorithm for m in manifest.members] == ["td3", "td3", "sac"]
    composed_from = manifest.training["composed_from"]
    assert [c.get("buildings") for c in composed_from] == [[1], [2], None]
    assert all(c["parity_max_abs_error"] <= 1e-5 for c in composed_from)
    runtime = EnsembleRuntime(out)
    runtime.load()
    spread = runtime.predict(default_observations(8), "mean", None).diversity.action_std
    assert np.all(spread > 0)  # the specialists act differently


def test_buildings_must_be_sources_of_the_fold() -> None:
    from trainer.config import TD3Config

    with pytest.raises(ValueError, match="source buildings of fold 1"):
        TD3Config(buildings=(6,))


def test_embedded_repository_serves_heterogeneous_next_to_default() -> None:
    """The shipped bundle: diverse SAC + TD3 + PPO + an external actor, σ strategies refused."""
    from service.settings import Settings, embedded_model_dir

    repo = embedded_model_dir()
    if not (repo / "heterogeneous" / "manifest.json").exists():
        pytest.skip("no heterogeneous bundle in this checkout's embedded repository")
    with running_server(Settings(model_dir=repo)) as url:
        listed = {m["name"] for m in httpx.get(f"{url}/v1/models").json()["models"]}
        assert {"default", "heterogeneous"} <= listed
        info = httpx.get(f"{url}/v1/models/heterogeneous").json()
        algorithms = [m["algorithm"] for m in info["manifest"]["members"]]
        assert {"sac", "td3", "ppo"} <= set(algorithms)
        assert any(m["architecture"] == "onnx" for m in info["manifest"]["members"])
        obs = default_observations(4, seed=12).tolist()
        for strategy in ("mean", "data_center", "density", "majority_direction", "weighted"):
            params = {"weights": [1.0] * len(algorithms)} if strategy == "weighted" else None
            answer = httpx.post(
                f"{url}/v1/models/heterogeneous/act/batch",
                json={"observations": obs, "strategy": strategy, "params": params},
            )
            assert answer.status_code == 200, answer.text
            assert answer.json()["diversity"]["sigma_cv"] is None
        refused = httpx.post(
            f"{url}/v1/models/heterogeneous/act",
            json={"observation": obs[0], "strategy": "sigma_weighted"},
        )
        assert refused.status_code == 422 and "(td3)" in refused.json()["error"]["message"]
