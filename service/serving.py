"""The inference step shared by the v1 and v2 routes: look up, predict, measure.

Kept out of the routers so that both APIs count, time and report diversity in exactly one way.
"""

from __future__ import annotations

import asyncio
import contextvars
import time
from concurrent.futures import ThreadPoolExecutor
from functools import partial

import numpy as np
from fastapi import Request

from service import metrics
from service.aggregation import AggregationError
from service.batching import batcher
from service.errors import (
    INVALID_PARAMS,
    NON_FINITE_OUTPUT,
    UNKNOWN_MODEL,
    UNSUPPORTED_STRATEGY,
    ChorusError,
)
from service.payloads import InferenceRequest
from service.registry import Registry, UnknownModelError
from service.runtime import EnsembleRuntime, NonFiniteOutputError, PredictCall, Prediction

INLINE_BATCH_MAX = 64
"""Batches up to this size run on the event loop (tens of µs), in a micro-batch with the other
requests that arrived together (`service.batching`); bigger ones go to the inference thread so one
large request does not stall every other connection."""

_INFERENCE_THREAD = ThreadPoolExecutor(max_workers=1, thread_name_prefix="chorus-inference")
"""One thread (started on first use) for the large batches of this process: onnxruntime releases
the GIL, so the event loop keeps serving meanwhile. One rather than anyio's pool, because the
same thread keeps its caches warm for the weights (measured: a third less CPU per batch of 1024
than `run_in_threadpool`), and a web worker per core gains nothing from parallel batches."""


def lookup(registry: Registry, name: str, request: Request) -> EnsembleRuntime:
    """The runtime serving ``name`` (held for the whole request), or 404."""
    try:
        runtime = registry.get(name)
    except UnknownModelError as exc:
        raise ChorusError(404, UNKNOWN_MODEL, str(exc)) from exc
    request.state.model = name
    return runtime


async def predict(
    runtime: EnsembleRuntime, call: InferenceRequest, request: Request, endpoint: str
) -> Prediction:
    """Run one validated call and record its metrics.

    Raises:
        ChorusError: 422 for strategies or parameters the aggregation refuses, and for
            observations that drive the graphs to non-finite outputs.
    """
    name = runtime.manifest.name
    request.state.strategy = call.strategy
    batch = call.observations.shape[0]
    metrics.batch_size(endpoint).observe(batch)
    inference_duration, action_std, sigma_cv = metrics.model_metrics(name)
    started = time.perf_counter()
    try:
        if batch <= INLINE_BATCH_MAX:
            prediction = await batcher(runtime).predict(
                PredictCall(call.observations, call.strategy, call.params)
            )
        else:
            context = contextvars.copy_context()  # the request id tags logs written there too
            job = partial(runtime.predict, call.observations, call.strategy, call.params)
            prediction = await asyncio.get_running_loop().run_in_executor(
                _INFERENCE_THREAD, context.run, job
            )
    except AggregationError as exc:
        code = UNSUPPORTED_STRATEGY if exc.field == "strategy" else INVALID_PARAMS
        raise ChorusError(422, code, str(exc)) from exc
    except NonFiniteOutputError as exc:
        raise ChorusError(422, NON_FINITE_OUTPUT, str(exc)) from exc
    inference_duration.observe(time.perf_counter() - started)
    # One value per response: the mean over observations and action dimensions (sum / size: the
    # same number as `.mean()` without its generic machinery).
    spread = prediction.diversity
    action_std.observe(float(np.add.reduce(spread.action_std, axis=None)) / spread.action_std.size)
    if spread.sigma_cv is not None:
        sigma_cv.observe(float(np.add.reduce(spread.sigma_cv, axis=None)) / spread.sigma_cv.size)
    return prediction
