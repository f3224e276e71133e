"""A real `chorus serve` process for tests: a free loopback port, its log in a file, SIGTERM.

Unlike ``tests.service_fixtures.running_server`` (uvicorn in a thread of the test process), this is
the server as deployed, with its own memory (``rss_mb``), its own signal handling (``stop`` times
SIGTERM) and its JSON log on stderr, written to a file so a chatty server never blocks on a pipe.

PYTEST_DONT_REWRITE
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx

from tests.service_fixtures import free_port

START_TIMEOUT_S = 60.0
SERVE = (
    "import argparse, sys\n"
    "from service import cli\n"
    "parser = argparse.ArgumentParser(prog='chorus')\n"
    "cli.register(parser.add_subparsers())\n"
    "args = parser.parse_args(['serve', *sys.argv[1:]])\n"
    "sys.exit(args.func(args))\n"
)
"""`python -c SERVE ARGS` runs `chorus serve ARGS` without the rest of the `chorus` tree (each
part registers its own subcommand)."""


@dataclass
class ServerProcess:
    """A running server: its process, base URL and log file."""

    process: subprocess.Popen[bytes]
    url: str
    log_path: Path

    def log(self) -> str:
        """Everything the server wrote to stderr so far."""
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def rss_mb(self) -> tuple[float, float]:
        """(RSS, peak RSS) in MiB, from ``/proc/<pid>/status``."""
        fields = {}
        for line in Path(f"/proc/{self.process.pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                fields[key] = int(value.split()[0]) / 1024
        return fields["VmRSS"], fields["VmHWM"]

    def stop(self, timeout_s: float) -> float | None:
        """SIGTERM; seconds until it exited, or None (then it is killed) past ``timeout_s``."""
        if self.process.poll() is not None:
            return 0.0
        started = time.monotonic()
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout=30)
            return None
        return time.monotonic() - started


@contextmanager
def serve_process(
    log_path: Path,
    env: Mapping[str, str],
    *args: str,
    entry: Sequence[str] = ("-c", SERVE),
    preexec_fn: Callable[[], None] | None = None,
    ready_path: str = "/healthz",
) -> Iterator[ServerProcess]:
    """Run ``chorus serve --port <free> *args`` with ``CHORUS_*`` variables ``env``.

    ``entry``: the interpreter arguments that run ``chorus serve`` (``("-m", "chorus.cli",
    "serve")``: the whole ``chorus`` command, as its console script runs it). Yields once
    ``ready_path`` answers 200 (``/readyz``: once the bundles are loaded too); on exit the
    process is stopped (SIGTERM, then SIGKILL).
    """
    port = free_port()
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            [sys.executable, *entry, "--port", str(port), *args],
            stdout=subprocess.DEVNULL,
            stderr=log,
            env={**os.environ, "OMP_NUM_THREADS": "1", **env},
            preexec_fn=preexec_fn,
        )
    server = ServerProcess(process, f"http://127.0.0.1:{port}", log_path)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if process.poll() is not None:
                raise AssertionError(f"server exited during startup: {server.log()[-3000:]}")
            try:
                if httpx.get(f"{server.url}{ready_path}", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise AssertionError(f"server did not answer {ready_path}: {server.log()[-3000:]}")
            time.sleep(0.1)
        yield server
    finally:
        server.stop(timeout_s=15.0)
