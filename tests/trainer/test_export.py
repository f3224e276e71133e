"""Export: torch actors → StackedActorWeights → checked bundle; parity with onnxruntime."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from bundles import stacked as bundle
from bundles.manifest import read_files, read_manifest
from bundles.stacked import numpy_forward
from clients.sim.vec_env import VecBatteryEnv
from trainer import export
from trainer.config import SACConfig
from trainer.export import (
    PARITY_ATOL,
    export_bundle,
    parity_error,
    probe_observations,
    stacked_weights,
)
from trainer.networks import StackedActor, ensemble_members_fn

CONFIG = SACConfig(members=3, hidden_sizes=(16, 8))


def _trained_looking_actor(seed: int = 0) -> StackedActor:
    """An actor with non-trivial normalisation and mask, as the trainer leaves it."""
    torch.manual_seed(seed)
    actor = StackedActor(3, 28, 1, (16, 8), action_scale=0.5)
    with torch.no_grad():
        actor.normalize.obs_mean.copy_(torch.randn(28) * 10)
        actor.normalize.obs_std.copy_(torch.rand(28) * 5 + 0.1)
        actor.normalize.obs_mask[[0, 1]] = 0.0
        for p in actor.parameters():
            p.mul_(2.0)  # push tanh and σ away from their initial values
    return actor


def _export(actor: StackedActor, out: Path) -> Path:
    return export_bundle(
        actor,
        out,
        name="test",
        version="t.1",
        config=CONFIG,
        observation_names=VecBatteryEnv.observation_names,
        observation_units=VecBatteryEnv.observation_units,
        training={"note": "unit test"},
    )


def test_stacked_weights_reproduce_torch_in_numpy() -> None:
    actor = _trained_looking_actor()
    obs = probe_observations(stacked_weights(actor))
    action, sigma = numpy_forward(stacked_weights(actor), obs)
    with torch.no_grad():
        t_action, t_sigma = actor.act(torch.from_numpy(obs))
    np.testing.assert_allclose(action, t_action.transpose(0, 1).numpy(), atol=1e-5)
    np.testing.assert_allclose(sigma, t_sigma.transpose(0, 1).numpy(), rtol=1e-5, atol=1e-6)


def test_exported_bundle_matches_torch_and_validates(tmp_path: Path) -> None:
    actor = _trained_looking_actor()
    out = _export(actor, tmp_path / "test")
    manifest = read_manifest(out)
    assert set(read_files(out, manifest)) == {"ensemble.onnx"}  # hashes checked
    assert (
        manifest.n_members == 3
        and manifest.stochastic
        and manifest.default_strategy == "sigma_weighted"
    )
    assert manifest.training["members"] == 3 and manifest.training["note"] == "unit test"
    assert manifest.training["buildings"] == [1, 2, 3, 4, 5]
    assert manifest.training["months"] == [8, 9, 10, 11, 12]
    assert manifest.training["parity_max_abs_error"] <= PARITY_ATOL
    session = ort.InferenceSession(str(out / "ensemble.onnx"), providers=["CPUExecutionProvider"])
    obs = probe_observations(stacked_weights(actor), rows=33, seed=5)
    got_action, got_sigma = session.run(["action", "sigma"], {"observation": obs})
    assert got_action.shape == got_sigma.shape == (33, 3, 1)
    with torch.no_grad():
        action, sigma = actor.act(torch.from_numpy(obs))
    assert np.abs(got_action - action.transpose(0, 1).numpy()).max() <= PARITY_ATOL
    assert np.abs(got_sigma - sigma.transpose(0, 1).numpy()).max() <= PARITY_ATOL


def test_masked_observations_have_no_effect_in_the_graph(tmp_path: Path) -> None:
    out = _export(_trained_looking_actor(), tmp_path / "test")
    session = ort.InferenceSession(str(out / "ensemble.onnx"), providers=["CPUExecutionProvider"])
    obs = np.ones((4, 28), np.float32)
    changed = obs.copy()
    changed[:, :2] = 1e4  # month and day_type far outside anything seen in training
    np.testing.assert_array_equal(
        session.run(None, {"observation": obs})[0], session.run(None, {"observation": changed})[0]
    )


def test_export_refuses_to_write_when_parity_fails(tmp_path: Path) -> None:
    class Drifting(StackedActor):
        """An actor whose torch forward no longer matches its weights (as a bad export would)."""

        def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            action, sigma = super().act(obs)
            return action + 1e-3, sigma

    actor = Drifting(3, 28, 1, (16, 8), 0.5)
    assert (
        parity_error(
            bundle.build_ensemble_onnx(stacked_weights(actor)),
            ensemble_members_fn(actor),
            probe_observations(stacked_weights(actor)),
        )
        > PARITY_ATOL
    )
    with pytest.raises(ValueError, match="nothing written"):
        _export(actor, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_manifest_json_is_plain_and_lists_every_observation(tmp_path: Path) -> None:
    out = _export(_trained_looking_actor(), tmp_path / "test")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["observation"]["names"] == list(VecBatteryEnv.observation_names)
    assert manifest["action"] == {"names": ["electrical_storage"], "low": [-1.0], "high": [1.0]}


def test_an_export_builds_and_checks_its_graph_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = {"build": 0, "check": 0}

    def counted(name: str, function: Callable[..., Any]) -> Callable[..., Any]:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            calls[name] += 1
            return function(*args, **kwargs)

        return wrapper

    build = counted("build", bundle.build_ensemble_onnx)
    monkeypatch.setattr(bundle, "build_ensemble_onnx", build)
    monkeypatch.setattr(export, "build_ensemble_onnx", build)
    monkeypatch.setattr(onnx.checker, "check_model", counted("check", onnx.checker.check_model))
    _export(_trained_looking_actor(), tmp_path / "test")
    assert calls == {"build": 1, "check": 1}
