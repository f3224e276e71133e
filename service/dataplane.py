"""`DataPlane`: the inference step behind every protocol, with no HTTP in it.

Like MLServer's ``DataPlane``: one object owns the model registry, one micro-batcher per loaded
runtime and the thread for large batches, and answers ``infer`` for a validated
:class:`service.payloads.InferenceCall`. The v1 and v2 routers translate HTTP to that call and the
prediction back; this is the one place that counts, times and reports diversity, so both APIs do
it in exactly one way. `service.app`'s lifespan creates it and closes it.
"""

from __future__ import annotations

import asyncio
import contextvars
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from weakref import WeakKeyDictionary

import numpy as np

from bundles.aggregation import AggregationError
from service import metrics
from service.batching import MicroBatcher
from service.errors import (
    INVALID_PARAMS,
    MODEL_ERROR,
    NON_FINITE_OUTPUT,
    UNKNOWN_MODEL,
    UNSUPPORTED_STRATEGY,
    ServiceError,
)
from service.payloads import InferenceCall
from service.registry import Registry, UnknownModelError
from service.runtime import (
    EnsembleRuntime,
    ModelOutputError,
    NonFiniteOutputError,
    PredictCall,
    Prediction,
)

logger = logging.getLogger(__name__)

INLINE_BATCH_MAX = 64
"""Batches up to this size run on the event loop (tens of µs), in a micro-batch with the other
requests that arrived together (`service.batching`); bigger ones go to the inference thread so one
large request does not stall every other connection."""


class DataPlane:
    """The registry, its batchers and the inference thread of one app (module docstring)."""

    def __init__(
        self, registry: Registry, metric_buffer: metrics.MetricBuffer | None = None
    ) -> None:
        self.registry = registry
        # The app's (shared with its request middleware), or one of its own.
        self.metric_buffer = metrics.MetricBuffer() if metric_buffer is None else metric_buffer
        # One batcher per loaded runtime: a reloaded bundle gets a new runtime, hence its own
        # batches, so requests in flight finish on the version they started with.
        self._batchers: WeakKeyDictionary[EnsembleRuntime, MicroBatcher] = WeakKeyDictionary()
        # One thread rather than anyio's pool, because the same thread keeps its caches warm for
        # the weights (measured: a third less CPU per batch of 1024 than `run_in_threadpool`),
        # and a web worker per core gains nothing from parallel batches. onnxruntime releases
        # the GIL, so the event loop keeps serving meanwhile.
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="chorus-inference")

    def close(self) -> None:
        """Stop the inference thread once the batch it may be running is done; record every
        pending metric."""
        self._executor.shutdown(wait=True)
        self.metric_buffer.flush()

    def model(self, name: str) -> EnsembleRuntime:
        """The runtime serving ``name`` now; hold it for the whole request.

        Raises:
            ServiceError: 404 when no bundle of that name is loaded.
        """
        try:
            return self.registry.get(name)
        except UnknownModelError as exc:
            raise ServiceError(404, UNKNOWN_MODEL, str(exc)) from exc

    def batcher(self, runtime: EnsembleRuntime) -> MicroBatcher:
        """The micro-batcher of ``runtime`` (created on first use)."""
        found = self._batchers.get(runtime)
        if found is None:
            found = self._batchers[runtime] = MicroBatcher(runtime)
        return found

    async def infer(
        self, runtime: EnsembleRuntime, call: InferenceCall, *, endpoint: str
    ) -> Prediction:
        """Run one call validated against ``runtime.manifest`` and record its metrics.

        Takes the runtime the call was validated against rather than its name, so that a reload
        in between cannot hand the call to a bundle with another observation layout.

        Args:
            runtime: From :meth:`model`.
            call: The validated call.
            endpoint: Route template labelling ``chorus_batch_size``.

        Raises:
            ServiceError: 422 for strategies or parameters the aggregation refuses, and for
                observations that drive the graphs to non-finite outputs; 503 when the bundle's
                graphs fail to run or give wrongly shaped outputs (logged, without a traceback:
                the bundle is at fault, not the server's code).
        """
        batch = call.observations.shape[0]
        buffer = self.metric_buffer
        buffer.observe(metrics.batch_size(endpoint), batch)
        inference_duration, action_std, sigma_cv = metrics.model_metrics(runtime.manifest.name)
        started = time.perf_counter()
        try:
            if batch <= INLINE_BATCH_MAX:
                prediction = await self.batcher(runtime).predict(
                    PredictCall(call.observations, call.strategy, call.params, call.context)
                )
            else:
                context = contextvars.copy_context()  # the request id tags logs written there too
                job = partial(
                    runtime.predict, call.observations, call.strategy, call.params, call.context
                )
                prediction = await asyncio.get_running_loop().run_in_executor(
                    self._executor, context.run, job
                )
        except AggregationError as exc:
            code = UNSUPPORTED_STRATEGY if exc.field == "strategy" else INVALID_PARAMS
            raise ServiceError(422, code, str(exc)) from exc
        except NonFiniteOutputError as exc:
            raise ServiceError(422, NON_FINITE_OUTPUT, str(exc)) from exc
        except ModelOutputError as exc:
            manifest = runtime.manifest
            logger.error(
                "model failed to answer",
                extra={"model": manifest.name, "version": manifest.version, "reason": str(exc)},
            )
            message = f"model {manifest.name!r} version {manifest.version!r} cannot answer: {exc}"
            raise ServiceError(503, MODEL_ERROR, message) from exc
        buffer.observe(inference_duration, time.perf_counter() - started)
        # One value per response: the mean over observations and action dimensions (sum / size:
        # the same number as `.mean()` without its generic machinery). The served figures and,
        # beside them, the members' own (design §5.3).
        member_std, member_cv = metrics.member_diversity_metrics(runtime.manifest.name)
        for figures, std_series, cv_series in (
            (prediction.diversity, action_std, sigma_cv),
            (prediction.member_diversity, member_std, member_cv),
        ):
            buffer.observe(
                std_series,
                float(np.add.reduce(figures.action_std, axis=None)) / figures.action_std.size,
            )
            if figures.sigma_cv is not None:
                buffer.observe(
                    cv_series,
                    float(np.add.reduce(figures.sigma_cv, axis=None)) / figures.sigma_cv.size,
                )
        return prediction
