"""Micro-batching: rows do not depend on their batch, and a micro-batch answers as solo calls do."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from bundles.aggregation import AggregationError
from service.batching import MicroBatcher
from service.dataplane import INLINE_BATCH_MAX, DataPlane
from service.payloads import InferenceCall
from service.registry import Registry
from service.runtime import (
    EnsembleRuntime,
    NonFiniteOutputError,
    PredictCall,
    PredictError,
    Prediction,
)
from service.settings import embedded_model_dir
from tests.service_fixtures import build_test_bundle

BATCH_SIZES = (1, 2, 3, 4, 5, 7, 8, 13, 16, 31, 64, 100, 257)


def _runtime(path: Path) -> EnsembleRuntime:
    runtime = EnsembleRuntime(path)
    runtime.load()
    return runtime


@pytest.fixture(scope="module")
def default_runtime() -> EnsembleRuntime:
    return _runtime(embedded_model_dir() / "default")


@pytest.fixture(scope="module")
def gated_runtime(tmp_path_factory: pytest.TempPathFactory) -> EnsembleRuntime:
    repo = tmp_path_factory.mktemp("batching")
    return _runtime(build_test_bundle(repo, "gated", members=4, action_dim=2, gating=True))


def _observations(runtime: EnsembleRuntime, rows: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (3.0 * rng.standard_normal((rows, runtime.manifest.obs_dim))).astype(np.float32)


@pytest.mark.parametrize("which", ["default_runtime", "gated_runtime"])
def test_rows_are_bit_identical_whatever_the_batch(which: str, request: pytest.FixtureRequest):
    runtime: EnsembleRuntime = request.getfixturevalue(which)
    obs = _observations(runtime, 520)
    whole = runtime.infer(obs)
    for size in BATCH_SIZES:
        for start in range(0, 2 * size + 1, size):  # a few consecutive chunks of each size
            part = runtime.infer(obs[start : start + size])
            expected = whole.rows(start, start + size)
            np.testing.assert_array_equal(part.actions, expected.actions, err_msg=f"B={size}")
            np.testing.assert_array_equal(part.sigma, expected.sigma, err_msg=f"B={size}")
            np.testing.assert_array_equal(part.gating_weights, expected.gating_weights)


def _assert_same(got: Prediction | PredictError, expected: Prediction | PredictError) -> None:
    if isinstance(expected, Exception):
        assert type(got) is type(expected) and str(got) == str(expected)
        return
    assert isinstance(got, Prediction)
    assert got.strategy == expected.strategy
    np.testing.assert_array_equal(got.aggregate.action, expected.aggregate.action)
    np.testing.assert_array_equal(got.aggregate.weights, expected.aggregate.weights)
    np.testing.assert_array_equal(got.diversity.action_std, expected.diversity.action_std)
    np.testing.assert_array_equal(got.diversity.sigma_cv, expected.diversity.sigma_cv)
    np.testing.assert_array_equal(got.outputs.actions, expected.outputs.actions)
    np.testing.assert_array_equal(got.outputs.sigma, expected.outputs.sigma)


def _solo(runtime: EnsembleRuntime, call: PredictCall) -> Prediction | PredictError:
    try:
        return runtime.predict(call.observations, call.strategy, call.params)
    except (AggregationError, NonFiniteOutputError) as exc:
        return exc


def _mixed_calls(runtime: EnsembleRuntime) -> list[PredictCall]:
    obs = _observations(runtime, 12, seed=3)
    extreme = np.full((1, runtime.manifest.obs_dim), 3e38, np.float32)
    extreme[0, ::2] = -3e38  # z-scores beyond float32: non-finite outputs
    members = runtime.manifest.n_members
    return [
        PredictCall(obs[0:1], "sigma_weighted", None),
        PredictCall(obs[1:4], "sigma_weighted", {}),
        PredictCall(obs[4:5], "mean", None),
        PredictCall(np.concatenate([obs[5:6], extreme]), "sigma_weighted", None),
        PredictCall(obs[6:7], "density", {"radius": 0.05}),
        PredictCall(obs[7:8], "weighted", {"weights": [1.0] * (members - 1)}),  # wrong length
        PredictCall(obs[8:9], "no_such_strategy", None),
        PredictCall(obs[9:11], "min_sigma", None),
        PredictCall(obs[11:12], "sigma_weighted", None),
    ]


@pytest.mark.parametrize("which", ["default_runtime", "gated_runtime"])
def test_predict_many_answers_each_call_as_predict_does(
    which: str, request: pytest.FixtureRequest
) -> None:
    runtime: EnsembleRuntime = request.getfixturevalue(which)
    calls = _mixed_calls(runtime)
    if runtime.manifest.has_gating:
        calls.append(PredictCall(_observations(runtime, 2, seed=5), "gating", None))
    results = runtime.predict_many(calls)
    assert len(results) == len(calls)
    for call, result in zip(calls, results, strict=True):
        _assert_same(result, _solo(runtime, call))
    assert isinstance(results[3], NonFiniteOutputError) and "rows [1]" in str(results[3])
    assert isinstance(results[5], AggregationError) and isinstance(results[6], AggregationError)


class _CountingRuntime(EnsembleRuntime):
    """The real runtime, recording the sizes of the micro-batches it is given."""

    def __init__(self, bundle_dir: Path) -> None:
        super().__init__(bundle_dir)
        self.batches: list[int] = []

    def predict_many(self, calls: Sequence[PredictCall]) -> list[Prediction | PredictError]:
        self.batches.append(len(calls))
        return super().predict_many(calls)


def test_concurrent_calls_share_one_graph_run_and_keep_their_own_answers() -> None:
    runtime = _CountingRuntime(embedded_model_dir() / "default")
    runtime.load()
    calls = _mixed_calls(runtime)

    async def together() -> list[Prediction | BaseException]:
        shared = MicroBatcher(runtime)
        return await asyncio.gather(*(shared.predict(c) for c in calls), return_exceptions=True)

    results = asyncio.run(together())
    assert runtime.batches == [len(calls)]
    for call, result in zip(calls, results, strict=True):
        assert not isinstance(result, BaseException) or isinstance(result, Exception)
        _assert_same(result, _solo(runtime, call))  # type: ignore[arg-type]


def test_a_flush_splits_at_max_rows_and_a_lone_call_waits_for_nothing() -> None:
    runtime = _CountingRuntime(embedded_model_dir() / "default")
    runtime.load()
    obs = _observations(runtime, 10)

    async def run() -> None:
        shared = MicroBatcher(runtime, max_rows=4)
        calls = [PredictCall(obs[i : i + 2], "mean", None) for i in range(0, 10, 2)]
        await asyncio.gather(*(shared.predict(c) for c in calls))
        assert runtime.batches == [2, 2, 1]  # 2+2 rows, 2+2 rows, then the fifth call
        runtime.batches.clear()
        await shared.predict(PredictCall(obs[:1], "mean", None))
        assert runtime.batches == [1]

    asyncio.run(run())


def test_a_cancelled_request_does_not_disturb_its_batch() -> None:
    runtime = _runtime(embedded_model_dir() / "default")
    obs = _observations(runtime, 3)

    async def run() -> None:
        shared = MicroBatcher(runtime)
        tasks = [
            asyncio.create_task(shared.predict(PredictCall(obs[i : i + 1], "mean", None)))
            for i in range(3)
        ]
        await asyncio.sleep(0)  # every task has joined the pending batch
        tasks[1].cancel()
        done = await asyncio.gather(*tasks, return_exceptions=True)
        assert isinstance(done[1], asyncio.CancelledError)
        for i in (0, 2):
            _assert_same(done[i], _solo(runtime, PredictCall(obs[i : i + 1], "mean", None)))

    asyncio.run(run())


def test_each_runtime_has_its_own_batcher_in_each_data_plane() -> None:
    first = _runtime(embedded_model_dir() / "default")
    second = _runtime(embedded_model_dir() / "default")
    plane, other = (
        DataPlane(Registry(embedded_model_dir())),
        DataPlane(Registry(embedded_model_dir())),
    )
    try:
        assert plane.batcher(first) is plane.batcher(first)
        assert plane.batcher(first) is not plane.batcher(second)
        assert other.batcher(first) is not plane.batcher(first)
    finally:
        plane.close()
        other.close()


def test_data_plane_answers_as_the_runtime_and_closes_its_thread(tmp_path: Path) -> None:
    build_test_bundle(tmp_path, "m", members=3, seed=4)
    registry = Registry(tmp_path)
    registry.load_all()
    plane = DataPlane(registry)
    runtime = plane.model("m")
    obs = np.random.default_rng(6).standard_normal((INLINE_BATCH_MAX + 1, 28)).astype(np.float32)
    small, large = (InferenceCall(rows, "mean", {}, False) for rows in (obs[:2], obs))

    async def run(call: InferenceCall) -> Prediction:
        return await plane.infer(runtime, call, endpoint="test")

    for call in (small, large):  # the micro-batcher, then the inference thread
        expected = _solo(runtime, PredictCall(call.observations, "mean", None))
        _assert_same(asyncio.run(run(call)), expected)
    plane.close()
    with pytest.raises(RuntimeError, match="shutdown"):
        asyncio.run(run(large))
