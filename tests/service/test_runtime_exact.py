"""The runtime's answers, byte for byte, against the bundle contract computed from the files (#33).

Every speed change to `service.runtime` (session options, the lone-call path, batching) must leave
the bytes of every answer as they were. The reference here is built from nothing but the bundle's
files, onnxruntime with the options the runtime shipped with before issue 33, and
`bundles.aggregation`: each graph run on the observation doubled (a lone row runs as two, see
`service.runtime`), its first row taken, the strategy and diversity on float64 copies, then the
planner blend (`planner.onnx`'s, or the price planner's without a context). Checked for every
embedded bundle and every strategy it supports, alone and as one micro-batch of lone calls.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import pytest

from bundles.aggregation import (
    Aggregate,
    Diversity,
    aggregate,
    blend_planner,
    diversity,
    served_diversity,
)
from bundles.manifest import (
    ENSEMBLE_FILE,
    GATING_FILE,
    PLANNER_FILE,
    PRICE_PLANNER_FILE,
    Manifest,
    open_price_planner,
    read_manifest,
)
from service.runtime import EnsembleRuntime, PredictCall, Prediction
from service.settings import embedded_model_dir

EMBEDDED = sorted(p.name for p in embedded_model_dir().iterdir() if (p / "manifest.json").is_file())
OBSERVATIONS = 300


def _reference_options() -> ort.SessionOptions:
    """The session options of the runtime before issue 33, pinned here on purpose."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.enable_cpu_mem_arena = False
    return options


@dataclass
class Reference:
    """A bundle's graphs opened from its files, answering as the contract says."""

    bundle: Path
    manifest: Manifest

    def __post_init__(self) -> None:
        def session(file_name: str) -> ort.InferenceSession | None:
            path = self.bundle / file_name
            if not path.is_file():
                return None
            return ort.InferenceSession(str(path), _reference_options(), ["CPUExecutionProvider"])

        self.ensemble = session(ENSEMBLE_FILE)
        self.gating = session(GATING_FILE)
        self.planner = session(PLANNER_FILE)
        priced = self.bundle / PRICE_PLANNER_FILE
        self.price_planner = (
            open_price_planner(self.manifest, priced.read_bytes()) if priced.is_file() else None
        )

    def answer(
        self, observation: np.ndarray, strategy: str, params: dict[str, Any] | None
    ) -> tuple[Aggregate, Diversity, Diversity]:
        """The combined action, the served diversity and the members' own (design §5.3)."""
        assert self.ensemble is not None
        feed = {"observation": np.concatenate((observation, observation))}
        names = ["action", "sigma"] if self.manifest.stochastic else ["action"]
        results = self.ensemble.run(names, feed)
        actions = results[0][:1].astype(np.float64)
        sigma = results[1][:1].astype(np.float64) if len(results) > 1 else None
        gating = None if self.gating is None else self.gating.run(["weights"], feed)[0][:1]
        bounds = (np.asarray(self.manifest.action.low), np.asarray(self.manifest.action.high))
        head = self.manifest.gating_head or "softmax"
        combined = aggregate(
            strategy, actions, sigma, params, gating, action_bounds=bounds, gating_head=head
        )
        blend = 0.0
        if self.planner is not None and self.manifest.planner is not None:
            planned = self.planner.run(["action"], feed)[0][:1, 0, :]
            blend = self.manifest.planner.blend
            combined = blend_planner(combined, planned, blend, bounds)
        if self.price_planner is not None and self.manifest.price_planner is not None:
            # No context: the bundle's default prices and battery (design §2).
            planned = self.price_planner.actions(observation)
            blend = self.manifest.price_planner.blend
            combined = blend_planner(combined, planned, blend, bounds)
        members = diversity(actions, sigma)
        return combined, served_diversity(members, blend), members


def _params(manifest: Manifest, strategy: str) -> dict[str, Any] | None:
    # `weighted` is the one strategy without a default for its params.
    return {"weights": [1.0] * manifest.n_members} if strategy == "weighted" else None


def _assert_same_bytes(
    got: Prediction, want: tuple[Aggregate, Diversity, Diversity], where: str
) -> None:
    combined, served, members = want
    pairs = {
        "action": (got.aggregate.action, combined.action),
        "weights": (got.aggregate.weights, combined.weights),
        "action_std": (got.diversity.action_std, served.action_std),
        "sigma_cv": (got.diversity.sigma_cv, served.sigma_cv),
        "member action_std": (got.member_diversity.action_std, members.action_std),
        "member sigma_cv": (got.member_diversity.sigma_cv, members.sigma_cv),
    }
    for name, (mine, theirs) in pairs.items():
        if theirs is None:
            assert mine is None, f"{where}: {name} should be None"
            continue
        assert mine is not None, f"{where}: {name} is None"
        mine, theirs = np.asarray(mine), np.asarray(theirs)
        assert mine.dtype == theirs.dtype and mine.shape == theirs.shape, f"{where}: {name}"
        assert mine.tobytes() == theirs.tobytes(), f"{where}: {name} differs"


@pytest.mark.parametrize("name", EMBEDDED)
def test_every_answer_is_byte_identical_to_the_contract(name: str) -> None:
    bundle = embedded_model_dir() / name
    runtime = EnsembleRuntime(bundle)
    runtime.load()
    manifest = read_manifest(bundle)
    reference = Reference(bundle, manifest)
    rng = np.random.default_rng(33)
    observations = rng.uniform(-3.0, 3.0, (OBSERVATIONS, manifest.obs_dim)).astype(np.float32)
    for strategy in manifest.strategies:
        params = _params(manifest, strategy)
        wanted = [reference.answer(o[None, :], strategy, params) for o in observations]
        for index, observation in enumerate(observations):
            got = runtime.predict(observation[None, :], strategy, params)
            _assert_same_bytes(got, wanted[index], f"{name} {strategy} observation {index}")
        # The same lone calls as one micro-batch.
        calls = [PredictCall(o[None, :], strategy, params) for o in observations]
        for index, result in enumerate(runtime.predict_many(calls)):
            assert isinstance(result, Prediction), f"{name} {strategy}: {result}"
            _assert_same_bytes(result, wanted[index], f"{name} {strategy} batched {index}")
