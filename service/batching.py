"""Micro-batching: concurrent inference requests share one run of the graphs.

Requests that reach the model within a couple of turns of the event loop join one micro-batch.
The first schedules the flush ``GATHER_TURNS`` turns ahead with ``loop.call_soon``: in each turn the
loop polls its sockets (without blocking, since a callback is pending) and starts the requests
whose bytes arrived meanwhile, so they join too. There is no timer: a request that arrives alone
waits only for those turns, microseconds.

Why: on a single observation the ensemble's cost is reading its weights (N·(F·H + H² + …) float32,
330 kB for the default) from memory, and between two requests a web worker's caches have gone cold.
A micro-batch of eight reads them once instead of eight times (``benchmarks/serve.py``). Answers do
not change: every row's outputs are bit-identical whatever batch it runs in (`service.runtime`).
"""

from __future__ import annotations

import asyncio
import contextvars
from dataclasses import dataclass

from service.runtime import EnsembleRuntime, PredictCall, Prediction

MICROBATCH_MAX_ROWS = 256
"""Observations per graph run; a flush with more pending splits them into several runs."""

GATHER_TURNS = 2
"""Event-loop turns between the first pending call and the flush. Measured with wrk against the
default bundle (benchmarks/serve.py settings): 1 turn gave 4 739 rps at 8 connections and 6 347 at
32; 2 turns 5 702 and 6 945; 3 and 4 turns no better (5 959 / 6 472, 5 410 / 7 346); 1 connection
was the same for all (2 300–2 500). Running a call at once when nothing is pending (no turns at all;
issue 33, ``benchmarks/serve.py --parts act --baseline-tree`` against that variant, medians of 3
rounds on a loaded shared machine) gave a lone client no gain beyond the noise (server CPU vs echo
0.21 instead of 0.19 for the default bundle) and cut 8 connections from 0.61× to 0.24× the echo's
rps: concurrent requests then never share a batch."""


@dataclass
class _Job:
    call: PredictCall
    future: asyncio.Future[Prediction]


class MicroBatcher:
    """Collects one runtime's pending calls and runs them together (module docstring)."""

    def __init__(self, runtime: EnsembleRuntime, max_rows: int = MICROBATCH_MAX_ROWS) -> None:
        self._runtime = runtime
        self._max_rows = max_rows
        self._pending: list[_Job] = []

    async def predict(self, call: PredictCall) -> Prediction:
        """What ``runtime.predict`` gives for ``call``, computed in the next micro-batch.

        Raises:
            AggregationError, NonFiniteOutputError: as ``runtime.predict`` would, for this call.
        """
        loop = asyncio.get_running_loop()
        job = _Job(call, loop.create_future())
        if not self._pending:
            # An empty context: the flush serves several requests, it must not carry one's id.
            loop.call_soon(self._countdown, loop, GATHER_TURNS, context=contextvars.Context())
        self._pending.append(job)
        return await job.future

    def _countdown(self, loop: asyncio.AbstractEventLoop, turns: int) -> None:
        if turns > 1:
            loop.call_soon(self._countdown, loop, turns - 1)
        else:
            self._flush()

    def _flush(self) -> None:
        jobs, self._pending = self._pending, []
        for chunk in _chunks(jobs, self._max_rows):
            try:
                results = self._runtime.predict_many([job.call for job in chunk])
            except Exception as exc:  # ModelOutputError (a 503) or a bug: the whole chunk gets it
                for job in chunk:
                    if not job.future.done():
                        job.future.set_exception(exc)
                continue
            for job, result in zip(chunk, results, strict=True):
                if job.future.done():  # the request was cancelled (client gone)
                    continue
                if isinstance(result, Exception):
                    job.future.set_exception(result)
                else:
                    job.future.set_result(result)


def _chunks(jobs: list[_Job], max_rows: int) -> list[list[_Job]]:
    """Consecutive runs of jobs with at most ``max_rows`` observations (a bigger job runs alone)."""
    chunks: list[list[_Job]] = []
    rows = 0
    for job in jobs:
        size = job.call.observations.shape[0]
        if not chunks or rows + size > max_rows:
            chunks.append([])
            rows = 0
        chunks[-1].append(job)
        rows += size
    return chunks
