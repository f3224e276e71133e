"""Bounded memory under the largest requests, with answers unchanged bit for bit (issue 28, item 2).

The runtime slices big batches into runs of ``RUN_MAX_ROWS`` and opens sessions without a CPU
memory arena (`service.runtime`). Checked here on the five embedded bundles: a sliced batch equals
one unsliced run with onnxruntime's default arena, bit for bit; row i of a batch equals observation
i alone; and a real server answering rounds of the largest allowed batches stays below the
Kubernetes memory request (deploy/k8s/deployment.yaml). How much below, and the figures the limits
were set from, is ``benchmarks/serve.py --parts memory`` (deploy/README.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np
import onnxruntime as ort
import pytest
import yaml

from bundles.manifest import ENSEMBLE_FILE, GATING_FILE, PLANNER_FILE, read_manifest
from service.runtime import RUN_MAX_ROWS, EnsembleRuntime, MemberOutputs, session_options
from service.settings import Settings, embedded_model_dir
from tests.server_process import serve_process

EMBEDDED = sorted(p.name for p in embedded_model_dir().iterdir() if (p / "manifest.json").is_file())
DEPLOYMENT = Path(__file__).resolve().parent.parent / "deploy" / "k8s" / "deployment.yaml"
ROWS = 2 * RUN_MAX_ROWS + 1
"""Three slices, the last a lone row (which the runtime runs as two)."""


def _observations(rows: int, obs_dim: int, seed: int = 28) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-2.0, 2.0, (rows, obs_dim)).astype(np.float32)


def _unsliced(bundle: Path, observations: np.ndarray) -> MemberOutputs:
    """Every graph of ``bundle`` run once on the whole batch, with onnxruntime's default arena."""
    options = session_options(1)
    options.enable_cpu_mem_arena = True
    feed = {"observation": observations}

    def run(file_name: str, output: str) -> np.ndarray | None:
        if not (bundle / file_name).is_file():
            return None
        session = ort.InferenceSession(str(bundle / file_name), options, ["CPUExecutionProvider"])
        result: np.ndarray = session.run([output], feed)[0]
        return result

    actions = run(ENSEMBLE_FILE, "action")
    assert actions is not None
    planner = run(PLANNER_FILE, "action")
    return MemberOutputs(
        actions=actions,
        sigma=run(ENSEMBLE_FILE, "sigma") if read_manifest(bundle).stochastic else None,
        gating_weights=run(GATING_FILE, "weights"),
        planner_actions=None if planner is None else planner[:, 0, :],
    )


def _assert_identical(got: np.ndarray | None, expected: np.ndarray | None) -> None:
    assert (got is None) == (expected is None)
    if got is not None and expected is not None:
        assert got.shape == expected.shape and got.dtype == expected.dtype
        assert got.tobytes() == expected.tobytes()


@pytest.fixture(scope="module")
def runtimes() -> dict[str, EnsembleRuntime]:
    loaded = {}
    for name in EMBEDDED:
        runtime = EnsembleRuntime(embedded_model_dir() / name)
        runtime.load()
        loaded[name] = runtime
    return loaded


@pytest.mark.parametrize("name", EMBEDDED)
def test_sliced_runs_equal_one_arena_run_bit_for_bit(
    runtimes: dict[str, EnsembleRuntime], name: str
) -> None:
    runtime = runtimes[name]
    observations = _observations(ROWS, runtime.manifest.obs_dim)
    expected = _unsliced(runtime.bundle_dir, observations)
    for _ in range(2):  # and the same again after a first run
        got = runtime.infer(observations)
        _assert_identical(got.actions, expected.actions)
        _assert_identical(got.sigma, expected.sigma)
        _assert_identical(got.gating_weights, expected.gating_weights)
        _assert_identical(got.planner_actions, expected.planner_actions)


@pytest.mark.parametrize("name", EMBEDDED)
def test_batch_row_equals_the_observation_alone(
    runtimes: dict[str, EnsembleRuntime], name: str
) -> None:
    runtime = runtimes[name]
    observations = _observations(ROWS, runtime.manifest.obs_dim, seed=5)
    strategy = runtime.manifest.default_strategy
    batch = runtime.predict(observations, strategy, None)
    for row in (0, RUN_MAX_ROWS - 1, RUN_MAX_ROWS, 2 * RUN_MAX_ROWS - 1, ROWS - 1):
        alone = runtime.predict(observations[row : row + 1], strategy, None)
        _assert_identical(alone.aggregate.action[0], batch.aggregate.action[row])
        _assert_identical(alone.outputs.actions[0], batch.outputs.actions[row])
        _assert_identical(alone.diversity.action_std[0], batch.diversity.action_std[row])


def _memory_request_mib() -> float:
    """The chorus container's memory request in the Deployment, in MiB."""
    deployment = yaml.safe_load(DEPLOYMENT.read_text())
    (container,) = deployment["spec"]["template"]["spec"]["containers"]
    request = container["resources"]["requests"]["memory"]
    assert request.endswith("Mi"), request
    return float(request.removesuffix("Mi"))


def test_largest_batches_to_every_bundle_stay_below_the_memory_request(tmp_path: Path) -> None:
    settings = Settings()
    request_mib = _memory_request_mib()
    env = {"CHORUS_MODEL_DIR": str(embedded_model_dir()), "CHORUS_ACCESS_LOG": "false"}
    rng = np.random.default_rng(2)
    with serve_process(tmp_path / "server.log", env) as server, httpx.Client(timeout=120) as client:
        assert client.get(f"{server.url}/readyz").status_code == 200
        for _ in range(2):
            for name in EMBEDDED:
                obs_dim = read_manifest(embedded_model_dir() / name).obs_dim
                # One decimal, so that the most rows allowed fit in the largest body allowed.
                rows = rng.integers(-9, 10, (settings.max_batch, obs_dim)) / 10
                body = json.dumps({"observations": rows.tolist(), "members": True}).encode()
                assert len(body) <= settings.max_body_bytes
                response = client.post(
                    f"{server.url}/v1/models/{name}/act/batch",
                    content=body,
                    headers={"Content-Type": "application/json"},
                )
                assert response.status_code == 200, response.text
        rss, peak = server.rss_mb()
    # Before issue 28 one round took the server from ~120 MiB to ~660 and a second to ~1 050.
    assert peak < request_mib, (rss, peak, request_mib)
