"""`chorus serve`: run the service under uvicorn (design §1, §5.1).

Options override the matching ``CHORUS_*`` variables; everything else (keys, limits) is read from
the environment by :class:`service.settings.Settings`. Each worker process builds its app from the
environment, so ``--workers N`` serves the same configuration N times.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
LOG_LEVELS = ("critical", "error", "warning", "info", "debug")


def register(sub: Any) -> None:
    """Add the ``serve`` subcommand to the `chorus` parser's subparsers."""
    parser = sub.add_parser(
        "serve",
        help="serve model bundles over HTTP",
        description=(
            "Serve every bundle of a model repository over HTTP (v1 API, KServe v2 subset, "
            "/metrics). Other settings come from CHORUS_* environment variables: "
            "CHORUS_API_KEYS, CHORUS_ADMIN_KEYS, CHORUS_DEFAULT_STRATEGY, CHORUS_MAX_BODY_BYTES, "
            "CHORUS_MAX_BATCH, CHORUS_WATCH_INTERVAL_S, CHORUS_ACCESS_LOG."
        ),
    )
    parser.add_argument(
        "--host", default=DEFAULT_HOST, help=f"interface to bind (default {DEFAULT_HOST})"
    )
    parser.add_argument(
        "--port", type=int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT})"
    )
    parser.add_argument(
        "--model-dir",
        type=Path,
        default=None,
        help="model repository, one sub-directory per bundle "
        "(default: CHORUS_MODEL_DIR, else the embedded repository)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="uvicorn worker processes (default 1); each loads every bundle, and a reload request "
        "reaches only the worker that answers it, so combine several workers with --watch",
    )
    parser.add_argument(
        "--log-level",
        choices=LOG_LEVELS,
        default=None,
        help="JSON log level on stderr (default: CHORUS_LOG_LEVEL, else info)",
    )
    parser.add_argument(
        "--watch",
        action="store_true",
        help="poll the model repository and hot-reload bundles whose files change",
    )
    parser.set_defaults(func=run)


HTTP_PROTOCOL = "service.http_limits:GuardedHttpToolsProtocol"
EVENT_LOOP = "uvloop"
"""uvicorn's ``--http`` and ``--loop`` for ``chorus serve`` (and the serving benchmark): httptools
with bounded heads and request deadlines (`service.http_limits`), on uvloop."""

APP_FACTORY = "service.cli:worker_app"
"""What each uvicorn worker calls to build its app."""


def run(args: argparse.Namespace) -> int:
    """Start uvicorn with the options in ``args``; returns the exit code."""
    if args.workers < 1:
        print("chorus serve: --workers must be at least 1", file=sys.stderr)
        return 2
    # Imported here, not at the top: `chorus --help` and the client commands must work in a
    # client-only install (httpx + numpy), which has neither uvicorn nor pydantic.
    try:
        import uvicorn
        from pydantic import ValidationError

        from service.settings import Settings, describe_invalid
    except ImportError as exc:
        print(
            f"chorus serve needs the serving extra ({exc.name} is missing): "
            "pip install 'chorus-ensembles[serve]'",
            file=sys.stderr,
        )
        return 1
    if args.model_dir is not None:
        os.environ["CHORUS_MODEL_DIR"] = str(args.model_dir.resolve())
    if args.log_level is not None:
        os.environ["CHORUS_LOG_LEVEL"] = args.log_level
    if args.watch:
        os.environ["CHORUS_WATCH"] = "true"
    _warn_if_no_default()
    # A bad CHORUS_* value or a missing repository fails here, once, not in every worker.
    try:
        settings = Settings()
    except ValidationError as exc:
        print(f"chorus serve: {describe_invalid(exc)}", file=sys.stderr)
        return 2
    if not settings.model_dir.is_dir():
        print(
            f"chorus serve: model directory {settings.model_dir} does not exist or is not a "
            "directory (--model-dir / CHORUS_MODEL_DIR)",
            file=sys.stderr,
        )
        return 2
    own_metrics_dir = _prepare_metrics_dir(args.workers)
    try:
        uvicorn.run(
            APP_FACTORY,
            factory=True,
            host=args.host,
            port=args.port,
            workers=args.workers,
            log_config=None,  # service.log configures JSON logging in each worker
            access_log=False,  # our middleware logs each request with its request id
            server_header=False,
            # Named, not "auto": the C HTTP parser and event loop of uvicorn[standard] are what
            # benchmarks/serve.py measures, and a missing one should fail loudly, not slow down.
            http=HTTP_PROTOCOL,
            loop=EVENT_LOOP,
            timeout_keep_alive=settings.keep_alive_timeout_s,
        )
    finally:
        if own_metrics_dir is not None:
            shutil.rmtree(own_metrics_dir, ignore_errors=True)
    return 0


def worker_app() -> Any:
    """Uvicorn factory of each worker: the app from ``CHORUS_*``, its metrics set up to merge."""
    from service import metrics
    from service.app import app_from_environment

    metrics.worker_started()
    return app_from_environment()


def _prepare_metrics_dir(workers: int) -> Path | None:
    """Give several workers one fresh multiprocess metrics directory (`service.metrics`).

    Uses ``PROMETHEUS_MULTIPROC_DIR`` when set (emptied of an earlier server's files), else a new
    temporary directory, which is returned so that it is removed when the server stops. One
    worker without the variable keeps the in-memory registry; None then.
    """
    from service import metrics

    configured = metrics.multiprocess_dir()
    if configured is None and workers == 1:
        return None
    path = configured or Path(tempfile.mkdtemp(prefix="chorus-metrics-"))
    metrics.prepare_multiprocess_dir(path)
    # Set before uvicorn spawns the workers: prometheus-client reads it when they import it.
    os.environ[metrics.MULTIPROCESS_DIR_ENV] = str(path)
    return None if configured is not None else path


def _warn_if_no_default() -> None:
    """Say plainly, before the JSON logs start, that the embedded default bundle is absent."""
    from service.settings import embedded_model_dir

    model_dir = Path(os.environ.get("CHORUS_MODEL_DIR", embedded_model_dir()))
    if model_dir == embedded_model_dir() and not (model_dir / "default" / "manifest.json").exists():
        print(
            f"chorus serve: the embedded model repository {model_dir} has no 'default' bundle yet "
            "(training produces it); serving starts, /readyz answers 503 until a bundle is there. "
            "Use --model-dir DIR to serve other bundles.",
            file=sys.stderr,
        )
