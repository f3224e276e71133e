"""Client-side Prometheus metrics (docs/design.md §5.5), served by `chorus drive --metrics-port`.

Declared once, here, on `REGISTRY`: a registry of the client's own, never prometheus_client's
default one. The service exports the default registry, so even in one process that imports both
(the `chorus` CLI, the test suite) the controller's counters cannot appear on the server's
`/metrics`. Labels are bounded: `reason` is one of the controller's fallback reasons and `source`
is `server` or `fallback` — never a building or home id.

prometheus-client is optional (it is not in the `client` extra): without it the counters are not
kept and `serving_metrics` says what to install. The controller keeps its own counts either way.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any

try:
    from prometheus_client import CollectorRegistry, Counter, start_http_server
except ImportError:  # the `client` extra alone: no metrics, same decisions
    REGISTRY: Any = None
    FALLBACKS: Any = None
    DECISIONS: Any = None
else:
    REGISTRY = CollectorRegistry(auto_describe=True)
    FALLBACKS = Counter(
        "chorus_controller_fallbacks",
        "Decisions where the controller did not use the server's answer, by reason.",
        ["reason"],
        registry=REGISTRY,
    )
    DECISIONS = Counter(
        "chorus_controller_decisions",
        "Decisions the controller made, by where the action came from.",
        ["source"],
        registry=REGISTRY,
    )


class MetricsUnavailableError(RuntimeError):
    """prometheus-client is not installed."""


def declare_labels(sources: Iterable[str], reasons: Iterable[str]) -> None:
    """Create every label child up front so dashboards see zeros instead of missing series."""
    if REGISTRY is None:
        return
    for source in sources:
        DECISIONS.labels(source=source)
    for reason in reasons:
        FALLBACKS.labels(reason=reason)


def record_decision(source: str, reason: str | None) -> None:
    """Count one decision, and its fallback reason when it has one."""
    if REGISTRY is None:
        return
    DECISIONS.labels(source=source).inc()
    if reason is not None:
        FALLBACKS.labels(reason=reason).inc()


def sample_value(name: str, labels: dict[str, str]) -> float | None:
    """A sample's current value in the client's registry (None: absent, or no prometheus)."""
    return None if REGISTRY is None else REGISTRY.get_sample_value(name, labels)


@contextmanager
def serving_metrics(port: int, host: str = "127.0.0.1") -> Iterator[None]:
    """Expose the client's registry on `http://host:port/metrics` while the block runs.

    Raises:
        MetricsUnavailableError: prometheus-client is not installed.
    """
    if REGISTRY is None:
        raise MetricsUnavailableError(
            "--metrics-port needs prometheus-client: pip install prometheus-client"
        )
    server, thread = start_http_server(port, addr=host, registry=REGISTRY)
    try:
        yield
    finally:
        server.shutdown()
        server.server_close()
        thread.join()
