"""Torch actors → ``StackedActorWeights`` → checked ONNX bundle (Stable-Baselines3's export recipe).

The stacked torch actor already has the bundle's layer layout, so the conversion is a copy of
tensors, with one fold: observations the trainer ignores are masked after the z-score, which is the
same as zeroing their rows in the first weight matrix, so the graph needs no extra node.

The graph is built once (``bundles.stacked.build_ensemble_onnx``, which runs ``onnx.checker``), and
before anything is written onnxruntime must reproduce the torch actors (``action`` and ``sigma``) to
a max abs error of :data:`PARITY_ATOL` on observations drawn around the training distribution;
``bundles.stacked.write_bundle`` then checks that same graph against the numpy forward pass, hashes
the files and validates the manifest.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch

from bundles.stacked import (
    INPUT_NAME,
    GatingWeights,
    StackedActorWeights,
    build_ensemble_onnx,
    write_bundle,
)
from clients.sim.splits import sources, targets
from trainer.config import SACConfig
from trainer.evaluation import MembersFn
from trainer.networks import StackedActor, ensemble_members_fn

DATASET = "citylearn_challenge_2022"
TRAIN_MONTHS = (8, 9, 10, 11, 12)
"""Months of the ``train`` split (clients.splits: the opening July hour, then Aug–Dec)."""
TEST_MONTHS = (1, 2, 3, 4, 5, 6, 7)
"""Months of the ``test`` split."""

PARITY_ATOL = 1e-5
"""Largest |onnxruntime − torch| accepted on any output element."""

PARITY_ROWS = 256
"""Observations compared in the parity check."""

ACTION_SPEC: dict[str, Any] = {"names": ["electrical_storage"], "low": [-1.0], "high": [1.0]}
"""CityLearn 2022's battery action: fraction of capacity charged (+) / discharged (−) per hour."""


def data_provenance(buildings: Sequence[int], fold: int) -> dict[str, Any]:
    """The manifest ``training`` entries naming the data: trained on ``buildings``' train split,
    tested on ``fold``'s target buildings' test split."""
    return {
        "dataset": DATASET,
        "buildings": list(buildings),
        "months": list(TRAIN_MONTHS),
        "test_buildings": list(targets(fold)),
        "test_months": list(TEST_MONTHS),
    }


def stacked_weights(actor: StackedActor) -> StackedActorWeights:
    """Copy the torch actors' parameters into the bundle builder's numpy layout."""

    def numpy(t: torch.Tensor) -> np.ndarray:
        return t.detach().cpu().numpy().astype(np.float32)

    mask = numpy(actor.normalize.obs_mask)
    hidden = [(numpy(layer.weight), numpy(layer.bias)) for layer in actor.hidden_layers()]
    first_w, first_b = hidden[0]
    hidden[0] = (first_w * mask[None, :, None], first_b)
    return StackedActorWeights(
        obs_mean=numpy(actor.normalize.obs_mean),
        obs_std=numpy(actor.normalize.obs_std),
        hidden=hidden,
        mean_head=(numpy(actor.fc_mean.weight), numpy(actor.fc_mean.bias)),
        log_std_head=(numpy(actor.fc_log_std.weight), numpy(actor.fc_log_std.bias)),
        action_scale=numpy(actor.action_scale),
        action_bias=numpy(actor.action_bias),
    )


def probe_observations(
    weights: StackedActorWeights | GatingWeights, rows: int = PARITY_ROWS, seed: int = 0
) -> np.ndarray:
    """Observations within ±3 standard deviations of the training data (fixed seed)."""
    rng = np.random.default_rng(seed)
    mean, std = np.asarray(weights.obs_mean), np.asarray(weights.obs_std)
    return (mean + rng.uniform(-3.0, 3.0, (rows, len(mean))) * std).astype(np.float32)


def parity_error(model: onnx.ModelProto, members_fn: MembersFn, obs: np.ndarray) -> float:
    """Max |onnxruntime − torch| over the graph's outputs (``action``, and ``sigma`` if any)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(
        model.SerializeToString(), options, providers=["CPUExecutionProvider"]
    )
    got = session.run(None, {INPUT_NAME: obs.astype(np.float32)})
    action, sigma = members_fn(obs)
    expected = [action] if sigma is None else [action, sigma]
    if len(got) != len(expected):
        raise ValueError(f"graph has {len(got)} outputs, torch members {len(expected)}")
    return float(max(np.abs(g - e).max() for g, e in zip(got, expected, strict=True)))


def export_bundle(
    actor: StackedActor,
    out_dir: Path,
    *,
    name: str,
    version: str,
    config: SACConfig,
    observation_names: Sequence[str],
    observation_units: Sequence[str],
    training: Mapping[str, Any] | None = None,
    default_strategy: str = "sigma_weighted",
) -> Path:
    """Check and write one bundle directory for ``actor``.

    Args:
        actor: the trained ensemble.
        out_dir: bundle directory (``<model repository>/<name>``).
        name: bundle name written into the manifest.
        version: bundle version string.
        config: the run's hyperparameters, recorded in the manifest's ``training``.
        observation_names: the 28 CityLearn observation names, in graph input order.
        observation_units: their units.
        training: extra provenance (test costs reached…) merged into ``training``.
        default_strategy: the manifest's default aggregation.

    Returns:
        The bundle directory.

    Raises:
        ValueError: onnxruntime and torch differ by more than :data:`PARITY_ATOL`.
    """
    weights = stacked_weights(actor)
    model = build_ensemble_onnx(weights)
    error = parity_error(model, ensemble_members_fn(actor), probe_observations(weights))
    if not error <= PARITY_ATOL:
        raise ValueError(
            f"onnxruntime differs from torch by {error:.3g} > {PARITY_ATOL}; nothing written"
        )
    provenance = {
        **data_provenance(sources(config.fold), config.fold),
        "algorithm": "sac_dvd",
        "parity_max_abs_error": error,
        **dataclasses.asdict(config),
    }
    provenance |= dict(training or {})
    members = [
        {"algorithm": "sac", "seed": config.seed, "stochastic": True} for _ in range(config.members)
    ]
    return write_bundle(
        out_dir,
        weights,
        name=name,
        version=version,
        observation={"names": list(observation_names), "units": list(observation_units)},
        action=ACTION_SPEC,
        members=members,
        default_strategy=default_strategy,
        training=provenance,
        ensemble=model,
    )
