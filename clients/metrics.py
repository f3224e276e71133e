"""Client-side Prometheus metrics (docs/design.md §5.5), served by `chorus drive --metrics-port`.

Declared once, here, on the default registry. Labels are bounded: `reason` is one of the
controller's fallback reasons and `source` is `server` or `fallback` — never a building or home id.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager

from prometheus_client import Counter, start_http_server

FALLBACKS = Counter(
    "chorus_controller_fallbacks",
    "Decisions where the controller did not use the server's answer, by reason.",
    ["reason"],
)
DECISIONS = Counter(
    "chorus_controller_decisions",
    "Decisions the controller made, by where the action came from.",
    ["source"],
)


def declare_labels(sources: Iterable[str], reasons: Iterable[str]) -> None:
    """Create every label child up front so dashboards see zeros instead of missing series."""
    for source in sources:
        DECISIONS.labels(source=source)
    for reason in reasons:
        FALLBACKS.labels(reason=reason)


def record_decision(source: str, reason: str | None) -> None:
    """Count one decision, and its fallback reason when it has one."""
    DECISIONS.labels(source=source).inc()
    if reason is not None:
        FALLBACKS.labels(reason=reason).inc()


@contextmanager
def serving_metrics(port: int, host: str = "127.0.0.1") -> Iterator[None]:
    """Expose the default registry on `http://host:port/metrics` while the block runs."""
    server, thread = start_http_server(port, addr=host)
    try:
        yield
    finally:
        server.shutdown()
        server.server_close()
        thread.join()
