"""Prometheus metrics of the service, declared once (the names are a contract, design §5.5).

Labels have bounded cardinality: ``model`` is a loaded bundle name (or ``""`` when the request named
none that exists), ``strategy`` one of the known strategy names (or ``""``), ``endpoint`` a route
template such as ``/v1/models/{name}/act``, ``code`` the HTTP status code (the
name Prometheus conventions and client libraries use for it).

With several worker processes (``chorus serve --workers N``) each worker counts its own requests,
so a scrape answered by one worker would see only its share. `chorus serve` then runs
prometheus-client's multiprocess mode: it points ``PROMETHEUS_MULTIPROC_DIR`` at a fresh directory
before the workers start (:func:`prepare_multiprocess_dir`), every worker writes its values to
files there, and :func:`exposition` merges the files of all workers, live and exited, on every
scrape. One worker keeps the in-memory registry: nothing to merge, and no file write per increment.
The merge serves only the families declared here (:data:`SERVICE_METRICS`), and adds each live
worker's ``process_*`` series, labelled ``pid`` (:class:`WorkerProcesses`).
"""

from __future__ import annotations

import asyncio
import atexit
import os
from collections.abc import Iterator, Sequence
from contextlib import suppress
from functools import lru_cache, partial
from pathlib import Path

import numpy as np
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    REGISTRY,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    ProcessCollector,
    generate_latest,
    multiprocess,
)
from prometheus_client.metrics_core import Metric

from bundles.manifest import Manifest

DURATION_BUCKETS_S = (
    50e-6,
    100e-6,
    250e-6,
    500e-6,
    1e-3,
    2.5e-3,
    5e-3,
    10e-3,
    25e-3,
    50e-3,
    100e-3,
    250e-3,
    500e-3,
    1.0,
)
"""Latency buckets from 50 µs to 1 s."""

BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192)
"""Observations per request, powers of two."""

DIVERSITY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
"""D^a is bounded by the action range (≤ 1 for actions in [-1, 1]); D^σ is a ratio near 0–1."""

REQUESTS = Counter(
    "chorus_requests",
    "HTTP requests answered, by model, strategy, endpoint and status code.",
    ["model", "strategy", "endpoint", "code"],
)
REQUEST_DURATION = Histogram(
    "chorus_request_duration_seconds",
    "Time from request start to response start, by endpoint.",
    ["endpoint"],
    buckets=DURATION_BUCKETS_S,
)
INFERENCE_DURATION = Histogram(
    "chorus_inference_duration_seconds",
    "Time in onnxruntime plus aggregation for one request's batch, by model.",
    ["model"],
    buckets=DURATION_BUCKETS_S,
)
BATCH_SIZE = Histogram(
    "chorus_batch_size",
    "Observations per inference request, by endpoint.",
    ["endpoint"],
    buckets=BATCH_BUCKETS,
)
ACTION_STD = Histogram(
    "chorus_action_std",
    "Action diversity D^a of the served action per response, the planner's share included "
    "(mean over action dims and observations), by model.",
    ["model"],
    buckets=DIVERSITY_BUCKETS,
)
SIGMA_CV = Histogram(
    "chorus_sigma_cv",
    "Uncertainty diversity D^sigma of the served action per response, the planner's share "
    "included (mean over action dims and observations).",
    ["model"],
    buckets=DIVERSITY_BUCKETS,
)
MEMBER_ACTION_STD = Histogram(
    "chorus_member_action_std",
    "Action diversity D^a of the members alone per response (the planner left out), by model.",
    ["model"],
    buckets=DIVERSITY_BUCKETS,
)
MEMBER_SIGMA_CV = Histogram(
    "chorus_member_sigma_cv",
    "Uncertainty diversity D^sigma of the members alone per response (the planner left out).",
    ["model"],
    buckets=DIVERSITY_BUCKETS,
)
MODEL_INFO = Gauge(
    "chorus_model_info",
    "1 for each loaded bundle, labelled with its name, version and member count.",
    ["model", "version", "members"],
    # Multiprocess mode: 1 while any live worker serves that version (a reload reaches only the
    # worker that answers it); an exited worker's values are dropped by `mark_process_dead`.
    multiprocess_mode="livemax",
)
RELOADS = Counter(
    "chorus_reloads",
    "Bundle reloads (HTTP or --watch), by model and outcome (success, failure).",
    ["model", "outcome"],
)


# Labelled children, cached: `.labels()` validates and locks on every call, which shows on the hot
# path. The caches stay small because every label has bounded cardinality (module docstring).


@lru_cache(maxsize=4096)
def requests_counter(model: str, strategy: str, endpoint: str, code: str) -> Counter:
    """The ``chorus_requests_total`` child for these labels."""
    return REQUESTS.labels(model, strategy, endpoint, code)


@lru_cache(maxsize=256)
def request_duration(endpoint: str) -> Histogram:
    """The ``chorus_request_duration_seconds`` child for an endpoint."""
    return REQUEST_DURATION.labels(endpoint)


@lru_cache(maxsize=256)
def batch_size(endpoint: str) -> Histogram:
    """The ``chorus_batch_size`` child for an endpoint."""
    return BATCH_SIZE.labels(endpoint)


@lru_cache(maxsize=1024)
def model_metrics(model: str) -> tuple[Histogram, Histogram, Histogram]:
    """(inference duration, served D^a, served D^σ) children for a model."""
    return INFERENCE_DURATION.labels(model), ACTION_STD.labels(model), SIGMA_CV.labels(model)


@lru_cache(maxsize=256)
def member_diversity_metrics(model: str) -> tuple[Histogram, Histogram]:
    """(members' D^a, members' D^σ) children for a model."""
    return MEMBER_ACTION_STD.labels(model), MEMBER_SIGMA_CV.labels(model)


# --- the hot path's updates, recorded in bulk ---------------------------------------------------


BUFFER_INTERVAL_S = 0.05
"""Longest delay of a buffered request metric in a one-worker server (`MetricBuffer`)."""


class MetricBuffer:
    """The request metrics of one app, recorded in bulk at most ``interval_s`` after the fact.

    prometheus-client takes a lock per value and walks the buckets on every observation; the six
    updates of one ``/act`` request (a counter and five histograms) cost about 15 µs of CPU,
    measured in-process with 8 concurrent requests (103 µs per request with them, 89 without),
    more than parsing the request. Requests append here instead (a list append each), and a
    flush applies each histogram child's pending values with one update per bucket they fall in
    and each counter child's with one increment: the same counts, and the same sums up to the
    order of float additions. A flush runs ``interval_s`` after the first pending update (an
    event-loop timer), before every ``/metrics`` exposition (`service.routers.health`) and when
    the app shuts down, so a scrape is exact. With several workers (multiprocess mode) the
    worker answering a scrape cannot flush the others, so there every update is applied at once
    (``interval_s`` 0, the default then): a scrape still counts every answered request. Used from
    the event loop only: no lock.
    """

    def __init__(self, interval_s: float | None = None) -> None:
        if interval_s is None:
            interval_s = 0.0 if multiprocess_dir() is not None else BUFFER_INTERVAL_S
        self.interval_s = interval_s
        self._observations: dict[Histogram, list[float]] = {}
        self._increments: dict[Counter, int] = {}
        self._timer: asyncio.TimerHandle | None = None

    def observe(self, histogram: Histogram, value: float) -> None:
        """``histogram.observe(value)``, applied at the next flush."""
        if not self.interval_s:
            histogram.observe(value)
            return
        pending = self._observations.get(histogram)
        if pending is None:
            self._observations[histogram] = [value]
            self._schedule()
        else:
            pending.append(value)

    def inc(self, counter: Counter) -> None:
        """``counter.inc()``, applied at the next flush."""
        if not self.interval_s:
            counter.inc()
            return
        self._increments[counter] = self._increments.get(counter, 0) + 1
        self._schedule()

    def _schedule(self) -> None:
        if self._timer is not None:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no event loop to wait in: nothing to gain by waiting
            self.flush()
            return
        self._timer = loop.call_later(self.interval_s, self.flush)

    def flush(self) -> None:
        """Apply every pending update now."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        observations, self._observations = self._observations, {}
        increments, self._increments = self._increments, {}
        for histogram, values in observations.items():
            observe_many(histogram, values)
        for counter, count in increments.items():
            counter.inc(count)


def observe_many(histogram: Histogram, values: Sequence[float]) -> None:
    """``histogram.observe(v)`` for every ``v`` in ``values``, one update per bucket touched.

    Reads prometheus-client's per-child ``_upper_bounds``, ``_buckets`` and ``_sum`` (the same in
    its in-memory and multiprocess values); should a release rename them, it falls back to one
    ``observe`` per value, and ``tests/service/test_metrics.py`` compares both ways' expositions.
    """
    bounds = getattr(histogram, "_upper_bounds", None)
    buckets = getattr(histogram, "_buckets", None)
    total = getattr(histogram, "_sum", None)
    if bounds is None or buckets is None or total is None or len(bounds) != len(buckets):
        for value in values:
            histogram.observe(value)
        return
    array = np.asarray(values, dtype=np.float64)
    nan = np.isnan(array)
    numbers = array[~nan]
    total.inc(float(numbers.sum()))
    # `observe` counts a value in the first bucket whose bound is >= it: searchsorted's "left"
    # (the last bound is +Inf, so every number has one).
    index = np.searchsorted(np.asarray(bounds, dtype=np.float64), numbers, side="left")
    counts = np.bincount(index, minlength=len(bounds))
    for i in np.flatnonzero(counts):
        buckets[i].inc(int(counts[i]))
    # Releases differ on NaN (0.27 counts it in +Inf, earlier ones in no bucket): `observe` itself
    # decides for the rare NaN.
    for value in array[nan]:
        histogram.observe(float(value))


SERVICE_METRICS = (
    REQUESTS,
    REQUEST_DURATION,
    INFERENCE_DURATION,
    BATCH_SIZE,
    ACTION_STD,
    SIGMA_CV,
    MEMBER_ACTION_STD,
    MEMBER_SIGMA_CV,
    MODEL_INFO,
    RELOADS,
)
"""Every metric this module declares: what a multiprocess exposition serves."""

RELOAD_OUTCOMES = ("success", "failure")
"""Values of the ``outcome`` label of ``chorus_reloads_total``."""


def model_loaded(manifest: Manifest, previous: Manifest | None) -> None:
    """Point ``chorus_model_info`` at the version now serving; start its reload counters at 0.

    The counters exist from the first load on, so the first refused reload is a step from 0 to 1
    that ``increase()`` sees (a series born at 1 has no earlier sample, and its alert never fires).
    """
    if previous is not None:
        old = (previous.name, previous.version, str(previous.n_members))
        # Zero first: in multiprocess mode `remove` forgets only this process's handle, while the
        # value in the worker's file would keep reporting the old version.
        MODEL_INFO.labels(*old).set(0)
        # KeyError: those labels were never set in this process.
        with suppress(KeyError):
            MODEL_INFO.remove(*old)
    MODEL_INFO.labels(manifest.name, manifest.version, str(manifest.n_members)).set(1)
    for outcome in RELOAD_OUTCOMES:
        RELOADS.labels(manifest.name, outcome)


def reload_finished(model: str, outcome: str) -> None:
    """Count one reload attempt."""
    RELOADS.labels(model, outcome).inc()


# --- several worker processes ---------------------------------------------------------------------

MULTIPROCESS_DIR_ENV = "PROMETHEUS_MULTIPROC_DIR"
"""Where prometheus-client's multiprocess mode keeps each process's values (read at import)."""


def multiprocess_dir() -> Path | None:
    """The multiprocess directory this process writes to, or None in single-process mode."""
    value = os.environ.get(MULTIPROCESS_DIR_ENV)
    return Path(value) if value else None


def prepare_multiprocess_dir(path: Path) -> None:
    """Make ``path`` an empty multiprocess directory for a new server.

    Files left by an earlier server would be merged into this one's counters, so every start
    begins from none. Only prometheus-client's own ``*.db`` files are removed.
    """
    path.mkdir(parents=True, exist_ok=True)
    for stale in path.glob("*.db"):
        stale.unlink()


def worker_started() -> None:
    """Call once in each worker process: at its exit, drop its live gauges from the merge."""
    if multiprocess_dir() is not None:
        atexit.register(multiprocess.mark_process_dead, os.getpid())


class _ServiceFamilies:
    """The multiprocess merge of the service's own metric families only.

    Every metric created in a process writes to the multiprocess directory, whichever registry
    it belongs to: ``chorus`` imports the controller (`clients.metrics`, its own registry) for
    its drive commands, so its ``chorus_controller_*`` counters, declared at zero and never
    updated by a server, would otherwise be merged into the server's exposition.
    """

    def __init__(self, directory: Path) -> None:
        self._merge = multiprocess.MultiProcessCollector(None, path=str(directory))

    def collect(self) -> Iterator[Metric]:
        names = service_family_names()
        return (family for family in self._merge.collect() if family.name in names)


@lru_cache(maxsize=1)
def service_family_names() -> frozenset[str]:
    """Names of the metric families this module declares (counters without ``_total``)."""
    return frozenset(family.name for metric in SERVICE_METRICS for family in metric.describe())


class WorkerProcesses:
    """``process_*`` of every live worker of this server, labelled ``pid``.

    prometheus-client's process collector reports the process it runs in, so with several
    workers a scrape would show whichever worker answered; multiprocess mode drops it altogether.
    The workers are the processes that wrote to the multiprocess directory and are children of
    this worker's parent (uvicorn's supervisor): an exited worker's files stay (its counts still
    count), and its pid may since belong to an unrelated process.
    """

    def __init__(self, directory: Path, proc: Path = Path("/proc")) -> None:
        self._directory = directory
        self._proc = proc

    def collect(self) -> Iterator[Metric]:
        supervisor = os.getppid()
        families: dict[str, Metric] = {}
        for pid in sorted(self._writers()):
            if _parent_pid(self._proc, pid) != supervisor:
                continue
            reader = ProcessCollector(pid=partial(int, pid), proc=str(self._proc), registry=None)
            for family in reader.collect():
                merged = families.setdefault(
                    family.name, Metric(family.name, family.documentation, family.type)
                )
                for sample in family.samples:
                    merged.add_sample(sample.name, {**sample.labels, "pid": str(pid)}, sample.value)
        return iter(families.values())

    def _writers(self) -> set[int]:
        pids = (path.stem.rsplit("_", 1)[-1] for path in self._directory.glob("*.db"))
        return {int(pid) for pid in pids if pid.isdigit()}


def _parent_pid(proc: Path, pid: int) -> int | None:
    """The parent of ``pid`` from ``/proc/<pid>/stat`` (None: no such process, or no /proc)."""
    try:
        stat = (proc / str(pid) / "stat").read_text()
    except OSError:
        return None
    # "pid (comm) state ppid ...": comm may hold spaces and parentheses, so split after the last.
    fields = stat.rpartition(")")[2].split()
    return int(fields[1]) if len(fields) > 1 and fields[1].isdigit() else None


def exposition() -> tuple[bytes, str]:
    """The /metrics body and content type: every worker's values merged, or this process's."""
    directory = multiprocess_dir()
    if directory is None:
        return generate_latest(REGISTRY), CONTENT_TYPE_LATEST
    merged = CollectorRegistry()
    merged.register(_ServiceFamilies(directory))
    merged.register(WorkerProcesses(directory))
    return generate_latest(merged), CONTENT_TYPE_LATEST
