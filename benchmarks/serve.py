"""Serving benchmark: Chorus `/act` against a bare FastAPI echo of the same JSON, in one run.

What it measures (issue 4, "Must show"):

1. **Overhead vs. an echo.** Our server and a bare FastAPI app that parses and echoes the same JSON
   body run under the same uvicorn settings (one worker each); the same client (wrk if installed,
   else an async httpx loop) loads each in turn. Printed: rps, p50, p99 and ours/echo for
   N = 1, 4, 8, 16 members (bundles built with `bundles.stacked`, 2×128 actors as trained), and
   for a plain FastAPI route around onnxruntime on the N=4 graph (the model's own cost), once per
   client concurrency (8 and 32 connections by default): concurrent requests share micro-batches
   (`service/batching.py`), so our ratio grows with the number of clients.
2. **Batch throughput.** Observations/s for 1024 observations per request, through
   `/v1/models/{name}/act/batch` (JSON) and `/v2/models/{name}/infer` with the KServe binary
   tensor data extension (raw float32 in and out), vs. a raw onnxruntime call on the same graph
   with the same session options and the same observations, in this process.
3. **Memory** (issue 28). The largest requests the server allows (``CHORUS_MAX_BATCH`` rows, a
   body under ``CHORUS_MAX_BODY_BYTES``) to every embedded bundle, for several rounds: each round
   sends, per bundle and per strategy it supports, one `/v1/models/{name}/act/batch` with
   ``members: true`` (the largest answer) and a JSON and a binary `/v2/models/{name}/infer`,
   from 1, 8 and 32 client connections (a fresh server each; ``--memory-connections``); printed
   is the one-worker server's RSS and peak RSS after each round (deploy/README.md sets the
   Kubernetes memory request and limit from it; ``--memory-model-dir`` measures another
   repository). Then the RSS of a server serving one N=4 bundle named `default` (the trained
   default when it exists) before and after a sustained `/act` load.
4. **What ships** (issue 33). The `/act` tables cover every embedded bundle and each ``--bundle
   DIR`` besides the synthetic N, at 1, 8 and 32 connections by default, 3 rounds with medians;
   ``--parts split`` prints the CPU time (``time.process_time``) of one lone observation in
   `EnsembleRuntime.predict` and of its parts (members = ``ensemble.onnx``, gating, planner =
   ``planner.onnx``, aggregation, diversity, planner blend); ``--parts workers`` compares ``chorus
   serve --workers 2`` against 1 with the echo's own 1 → 2 gain. ``--baseline-tree DIR`` (a
   worktree of main) runs that tree's server and runtime beside this one's in the same run, each
   on its own embedded bundles (a re-exported graph against the one it replaces).

Run: ``.venv/bin/python benchmarks/serve.py`` (``--help`` for options). Servers bind 127.0.0.1.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path

import httpx
import numpy as np
import onnxruntime as ort
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from bundles.aggregation import aggregate, blend_planner, diversity  # noqa: E402
from bundles.manifest import read_manifest  # noqa: E402
from bundles.stacked import StackedActorWeights, write_bundle  # noqa: E402
from service.cli import EVENT_LOOP, HTTP_PROTOCOL  # noqa: E402
from service.runtime import session_options  # noqa: E402
from service.settings import Settings, embedded_model_dir  # noqa: E402

OBS_DIM = 28
BATCH_OBSERVATIONS = 1024
TARGET_RATIO = 0.8
"""Issue 4's targets: /act ≥ 0.8× the echo's rps, batch obs/s ≥ 0.8× raw onnxruntime."""
_START_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class Load:
    """One load run's result."""

    rps: float
    p50_ms: float
    p99_ms: float
    errors: int
    requests: int
    cpu_us_per_request: float = math.nan
    """Server CPU time (user + system) per request: robust to other load on a shared machine."""


# --- the baseline: a bare FastAPI echo -----------------------------------------------------------


def echo_app() -> FastAPI:
    """Uvicorn factory for the baseline: parse the JSON body and send it back."""
    app = FastAPI()

    @app.post("/echo")
    async def echo(request: Request) -> JSONResponse:
        return JSONResponse(await request.json())

    return app


def onnx_app() -> FastAPI:
    """Uvicorn factory for a second reference: a plain FastAPI route around onnxruntime.

    Parses the same body, runs ``CHORUS_BENCH_GRAPH`` with the service's session options and
    returns the members' mean action: the model's own cost with no aggregation strategies,
    diversity, validation, metrics or request ids.
    """
    session = ort.InferenceSession(
        os.environ["CHORUS_BENCH_GRAPH"], session_options(1), providers=["CPUExecutionProvider"]
    )
    app = FastAPI()

    @app.post("/act")
    async def act(request: Request) -> JSONResponse:
        observation = np.asarray((await request.json())["observation"], dtype=np.float32)
        actions = session.run(["action"], {"observation": observation[None, :]})[0]
        return JSONResponse({"action": actions.mean(axis=1)[0].tolist()})

    return app


# --- bundles and servers -------------------------------------------------------------------------


def stacked_weights(members: int, hidden: Sequence[int], seed: int = 0) -> StackedActorWeights:
    """Random 28 → hidden → 1 SAC actors (benchmark only: timing does not depend on the values)."""
    rng = np.random.default_rng(seed)
    layers, width = [], OBS_DIM
    for size in hidden:
        layers.append(
            (
                rng.standard_normal((members, width, size)) / np.sqrt(width),
                np.zeros((members, size)),
            )
        )
        width = size

    def head() -> tuple[np.ndarray, np.ndarray]:
        return rng.standard_normal((members, width, 1)) / np.sqrt(width), np.zeros((members, 1))

    return StackedActorWeights(
        obs_mean=np.zeros(OBS_DIM),
        obs_std=np.ones(OBS_DIM),
        hidden=layers,
        mean_head=head(),
        log_std_head=head(),
        action_scale=np.ones(1),
        action_bias=np.zeros(1),
    )


def write_benchmark_bundle(repo: Path, name: str, members: int, hidden: Sequence[int]) -> Path:
    """Write an N-member bundle called ``name`` into ``repo``."""
    return write_bundle(
        repo / name,
        stacked_weights(members, hidden),
        name=name,
        version="bench",
        observation={"names": [f"o{i}" for i in range(OBS_DIM)], "units": [""] * OBS_DIM},
        action={"names": ["electrical_storage"], "low": [-1.0], "high": [1.0]},
        members=[{"algorithm": "sac", "seed": i, "stochastic": True} for i in range(members)],
        default_strategy="sigma_weighted",
        training={"note": "benchmark weights"},
    )


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@contextmanager
def uvicorn_process(
    target: str, env: dict[str, str], *, tree: Path = REPO_ROOT, workers: int = 1
) -> Iterator[tuple[str, int]]:
    """Run ``uvicorn --factory target`` from source tree ``tree`` and yield (base URL, pid).

    Every server gets the HTTP parser and event loop that ``chorus serve`` uses; ``tree`` is
    another checkout (``--baseline-tree``) when its code is measured beside this one's. With
    ``workers`` > 1 the pid is uvicorn's supervisor (its CPU time excludes the workers').
    """
    port = free_port()
    command = [
        sys.executable, "-m", "uvicorn", target, "--factory", "--host", "127.0.0.1",
        "--port", str(port), "--log-level", "warning", "--no-access-log",
        "--http", HTTP_PROTOCOL, "--loop", EVENT_LOOP, "--app-dir", str(tree),
        "--workers", str(workers),
    ]  # fmt: skip
    with _process(command, env, tree) as process:
        yield _wait_ready(port, process, target), process.pid


@contextmanager
def chorus_serve(model_dir: Path, workers: int, tree: Path = REPO_ROOT) -> Iterator[str]:
    """Run the real ``python -m chorus serve --workers N`` of ``tree``; yield its base URL."""
    port = free_port()
    command = [
        sys.executable, "-m", "chorus", "serve", "--host", "127.0.0.1", "--port", str(port),
        "--model-dir", str(model_dir), "--workers", str(workers), "--log-level", "warning",
    ]  # fmt: skip
    env = {"CHORUS_ACCESS_LOG": "false", "PROMETHEUS_MULTIPROC_DIR": ""}
    with _process(command, env, tree) as process:
        yield _wait_ready(port, process, "chorus serve")


@contextmanager
def _process(
    command: list[str], env: dict[str, str], tree: Path
) -> Iterator[subprocess.Popen[bytes]]:
    """Start ``command`` in ``tree`` importing that tree's code; terminate it on exit."""
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(tree), **env}
    if not environment.get("PROMETHEUS_MULTIPROC_DIR"):
        environment.pop("PROMETHEUS_MULTIPROC_DIR", None)
    process = subprocess.Popen(
        command,
        cwd=tree,
        env=environment,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        yield process
    finally:
        process.terminate()
        process.wait(timeout=30)


def _wait_ready(port: int, process: subprocess.Popen[bytes], what: str) -> str:
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + _START_TIMEOUT_S
    while True:
        try:
            if httpx.get(f"{url}/docs", timeout=1.0).status_code < 500:
                return url
        except httpx.TransportError:
            pass
        if process.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"{what} did not start")
        time.sleep(0.1)


# --- load generators -----------------------------------------------------------------------------

_WRK_LATENCY = re.compile(r"^\s+(50|99)(?:\.000)?%\s+([\d.]+)(us|ms|s)\s*$", re.MULTILINE)
_UNITS_MS = {"us": 1e-3, "ms": 1.0, "s": 1e3}


JSON_HEADERS = {"Content-Type": "application/json"}


def load_wrk(
    url: str, body: bytes, seconds: float, connections: int, headers: dict[str, str] | None = None
) -> Load:
    """wrk with one thread, ``connections`` keep-alive connections, POSTing ``body``."""
    lines = ['wrk.method = "POST"']
    for name, value in (headers or JSON_HEADERS).items():
        lines.append(f'wrk.headers["{name}"] = "{value}"')
    # Decimal escapes: any byte, binary tensor data included, survives as a Lua string.
    lines.append('wrk.body = "' + "".join(f"\\{byte}" for byte in body) + '"')
    with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as script:
        script.write("\n".join(lines) + "\n")
    duration = f"-d{max(1, round(seconds))}s"
    command = ["wrk", "-t1", f"-c{connections}", duration, "--latency", "-s", script.name, url]
    try:
        result = subprocess.run(
            command, capture_output=True, text=True, check=True, timeout=seconds + 60
        )
    finally:
        os.unlink(script.name)
    out = result.stdout
    latency = {q: float(v) * _UNITS_MS[u] for q, v, u in _WRK_LATENCY.findall(out)}
    errors = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    socket_errors = re.search(r"Socket errors: .*", out)
    return Load(
        rps=float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1)),  # type: ignore[union-attr]
        p50_ms=latency["50"],
        p99_ms=latency["99"],
        errors=int(errors.group(1)) if errors else (1 if socket_errors else 0),
        requests=int(re.search(r"(\d+) requests in", out).group(1)),  # type: ignore[union-attr]
    )


def load_httpx(
    url: str, body: bytes, seconds: float, connections: int, headers: dict[str, str] | None = None
) -> Load:
    """Fallback: ``connections`` concurrent httpx loops for ``seconds``."""

    async def run() -> tuple[list[float], int]:
        latencies: list[float] = []
        errors = 0
        limits = httpx.Limits(max_connections=connections)
        async with httpx.AsyncClient(limits=limits, timeout=30.0) as client:
            stop = time.perf_counter() + seconds

            async def worker() -> None:
                nonlocal errors
                while time.perf_counter() < stop:
                    start = time.perf_counter()
                    response = await client.post(url, content=body, headers=headers or JSON_HEADERS)
                    latencies.append(time.perf_counter() - start)
                    errors += response.status_code != 200

            await asyncio.gather(*(worker() for _ in range(connections)))
        return latencies, errors

    latencies, errors = asyncio.run(run())
    quantiles = statistics.quantiles(latencies, n=100)
    return Load(
        len(latencies) / seconds, quantiles[49] * 1e3, quantiles[98] * 1e3, errors, len(latencies)
    )


# --- measurements --------------------------------------------------------------------------------


def act_body(seed: int = 0) -> bytes:
    """A realistic /act body: 28 observations with float noise, the default strategy."""
    observation = np.random.default_rng(seed).standard_normal(OBS_DIM).round(6).tolist()
    return json.dumps({"observation": observation}).encode()


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measured(
    args: argparse.Namespace,
    pid: int,
    url: str,
    body: bytes,
    connections: int,
    headers: dict[str, str] | None = None,
) -> Load:
    """One load run against ``url`` plus the server's CPU time per request during it."""
    before = cpu_seconds(pid)
    result: Load = args.load(url, body, args.seconds, connections, headers)
    spent_s = cpu_seconds(pid) - before
    return replace(result, cpu_us_per_request=spent_s / max(result.requests, 1) * 1e6)


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def raw_onnxruntime(bundle: Path, obs: np.ndarray, repeats: int) -> tuple[float, float]:
    """`session.run` alone on ``obs`` with the service's session options: (obs/s, CPU µs/obs)."""
    session = ort.InferenceSession(
        str(bundle / "ensemble.onnx"), session_options(1), providers=["CPUExecutionProvider"]
    )
    session.run(None, {"observation": obs})
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        session.run(None, {"observation": obs})
    observations = repeats * len(obs)
    cpu_us = (time.process_time() - cpu_start) / observations * 1e6
    return observations / (time.perf_counter() - start), cpu_us


def _row(label: str, result: Load, echo: Load) -> str:
    errors = f"  errors={result.errors}" if result.errors else ""
    ratio = result.rps / echo.rps
    cpu_ratio = echo.cpu_us_per_request / result.cpu_us_per_request
    numbers = f"{result.rps:8.0f} {result.p50_ms:8.2f} {result.p99_ms:8.2f} {ratio:8.2f}"
    return f"{label:34} {numbers} {result.cpu_us_per_request:10.0f} {cpu_ratio:9.2f}{errors}"


def bench_act(
    repos: dict[str, Path], bundles: dict[str, int], body: bytes, args: argparse.Namespace
) -> None:
    """For every client concurrency, ``args.rounds`` times: echo, ``/act`` of every bundle (by
    name: its member count) on this tree's server and on the ``--baseline-tree`` one's, a plain
    FastAPI + onnxruntime route, echo again (same client and body). Each round's ratios use the
    mean of its two echo runs, so drift in the machine's load shows instead of hiding in one ratio;
    with several rounds a summary gives each endpoint's median ratio and range, which a burst of
    other load on a shared machine moves less than any single round."""
    synthetic = sorted(n for name, n in bundles.items() if name == f"n{n}")
    reference = synthetic[len(synthetic) // 2 - 1] if len(synthetic) > 1 else synthetic[0]
    graph = {"CHORUS_BENCH_GRAPH": str(repos[""] / f"n{reference}" / "ensemble.onnx")}
    with ExitStack() as stack:
        echo_url, echo_pid = stack.enter_context(uvicorn_process("benchmarks.serve:echo_app", {}))
        onnx_url, onnx_pid = stack.enter_context(
            uvicorn_process("benchmarks.serve:onnx_app", graph)
        )
        servers = {
            label: stack.enter_context(
                uvicorn_process(
                    "service.app:app_from_environment", _server_env(repos[label], args), tree=tree
                )
            )
            for label, tree in _trees(args).items()
        }
        for c in args.connections:
            rounds: list[dict[str, Load]] = []
            echoes: list[Load] = []
            for round_index in range(args.rounds):
                first = measured(args, echo_pid, f"{echo_url}/echo", body, c)
                results = {}
                for name, n in bundles.items():
                    for label, (url, pid) in servers.items():
                        results[f"{label}{name} (N={n})"] = measured(
                            args, pid, f"{url}/v1/models/{name}/act", body, c
                        )
                results[f"bare FastAPI + ORT (N={reference})"] = measured(
                    args, onnx_pid, f"{onnx_url}/act", body, c
                )
                second = measured(args, echo_pid, f"{echo_url}/echo", body, c)
                title = f"{c} connections" + (
                    f", round {round_index + 1} of {args.rounds}" if args.rounds > 1 else ""
                )
                echoes.append(_print_act_table(title, first, second, results))
                rounds.append(results)
            if args.rounds > 1:
                _print_act_summary(c, echoes, rounds)


def model_repositories(
    repo: Path, names: Sequence[str], args: argparse.Namespace
) -> dict[str, Path]:
    """Label prefix → the model repository each tree's servers and runtime are measured on.

    This tree's is ``repo``. The ``--baseline-tree``'s is a copy of it whose embedded bundles are
    that tree's own files (``service/models/<name>``, where it ships one of the name), so a
    re-exported graph is compared with the graph it replaces, not with itself.
    """
    repos = {"": repo}
    if args.baseline_tree is not None:
        base = repo.parent / f"{repo.name}-base"
        shutil.copytree(repo, base)
        models = args.baseline_tree.resolve() / "service" / "models"
        for name in names:
            if (models / name / "manifest.json").is_file():
                shutil.rmtree(base / name)
                shutil.copytree(models / name, base / name)
        repos["base:"] = base
    return repos


def _trees(args: argparse.Namespace) -> dict[str, Path]:
    """Label prefix → source tree of the Chorus servers to compare (this one first)."""
    trees = {"": REPO_ROOT}
    if args.baseline_tree is not None:
        trees["base:"] = args.baseline_tree.resolve()
    return trees


def _print_act_summary(connections: int, echoes: list[Load], rounds: list[dict[str, Load]]) -> None:
    """Medians over rounds: the echo's rps, p50 and p99, then each endpoint's ratios to it."""
    print(f"\n{connections} connections, medians of {len(rounds)} rounds (shared 2-core machine)")
    print(
        f"{'endpoint':34} {'rps':>8} {'vs echo':>8} {'min-max':>10} {'p50 ms':>7} {'p99 ms':>7} "
        f"{'p99/echo':>8} {'CPU vs echo':>11}"
    )
    median = statistics.median
    print(
        f"{'echo (bare FastAPI)':34} {median(e.rps for e in echoes):8.0f} {1.0:8.2f} {'':10} "
        f"{median(e.p50_ms for e in echoes):7.2f} {median(e.p99_ms for e in echoes):7.2f}"
    )
    for label in rounds[0]:
        runs = [r[label] for r in rounds]
        rps = [run.rps / echo.rps for run, echo in zip(runs, echoes, strict=True)]
        p99 = [run.p99_ms / echo.p99_ms for run, echo in zip(runs, echoes, strict=True)]
        cpu = [
            echo.cpu_us_per_request / run.cpu_us_per_request
            for run, echo in zip(runs, echoes, strict=True)
        ]
        print(
            f"{label:34} {median(r.rps for r in runs):8.0f} {median(rps):8.2f} "
            f"{min(rps):4.2f}-{max(rps):4.2f} {median(r.p50_ms for r in runs):7.2f} "
            f"{median(r.p99_ms for r in runs):7.2f} {median(p99):8.2f} {median(cpu):11.2f}"
        )


def _print_act_table(title: str, first: Load, second: Load, results: dict[str, Load]) -> Load:
    """One round's table; returns the mean of its two echo runs, the ratios' denominator."""
    echo = Load(
        rps=(first.rps + second.rps) / 2,
        p50_ms=(first.p50_ms + second.p50_ms) / 2,
        p99_ms=(first.p99_ms + second.p99_ms) / 2,
        errors=first.errors + second.errors,
        requests=first.requests + second.requests,
        cpu_us_per_request=(first.cpu_us_per_request + second.cpu_us_per_request) / 2,
    )
    # "CPU vs echo" = echo's server CPU per request / this one's: the throughput ratio one core
    # would give, less disturbed by the other load on a shared machine than the rps ratio.
    header = (
        f"{'rps':>8} {'p50 ms':>8} {'p99 ms':>8} {'vs echo':>8} {'CPU us/req':>10} "
        f"{'CPU vs echo':>9}"
    )
    print(f"\n{title}")
    print(f"{'endpoint':34} {header}")
    print(_row("echo (bare FastAPI), before", first, echo))
    for label, result in results.items():
        print(_row(label, result, echo))
    print(_row("echo (bare FastAPI), after", second, echo))
    return echo


def binary_infer_body(
    rows: np.ndarray, parameters: dict[str, object] | None = None
) -> tuple[bytes, dict[str, str]]:
    """A v2 infer request with the binary tensor data extension: JSON header, then raw float32.

    All outputs are asked for as binary data too (``binary_data_output``), besides the request
    ``parameters`` given (a strategy and its params).
    """
    data = np.ascontiguousarray(rows, dtype="<f4").tobytes()
    tensor = {
        "name": "observation",
        "shape": list(rows.shape),
        "datatype": "FP32",
        "parameters": {"binary_data_size": len(data)},
    }
    everything = {"binary_data_output": True, **(parameters or {})}
    header = json.dumps({"inputs": [tensor], "parameters": everything}).encode()
    headers = {
        "Content-Type": "application/octet-stream",
        "Inference-Header-Content-Length": str(len(header)),
    }
    return header + data, headers


def bench_batch(repo: Path, members: int, args: argparse.Namespace) -> None:
    """Observations/s for 1024 rows per request, JSON and binary, vs raw ORT, per concurrency.

    With one connection the server idles while the client builds and reads each 115 kB body; with
    two, one request's transfer overlaps the other's inference (the throughput a busy server
    sees). Raw onnxruntime is timed before and after the served runs (the mean is the reference,
    as for the echo); CPU time per observation (server process vs. this process for raw) is
    printed beside, being less sensitive to the other load on a shared machine.
    """
    rows = np.random.default_rng(2).standard_normal((BATCH_OBSERVATIONS, OBS_DIM)).round(6)
    json_body = json.dumps({"observations": rows.tolist()}).encode()
    binary_body, binary_headers = binary_infer_body(rows)
    name = f"n{members}"
    obs = rows.astype(np.float32)
    raw_before = raw_onnxruntime(repo / name, obs, repeats=100)
    with uvicorn_process("service.app:app_from_environment", _server_env(repo, args)) as (
        url,
        pid,
    ):
        check = httpx.post(
            f"{url}/v2/models/{name}/infer", content=binary_body, headers=binary_headers
        )
        check.raise_for_status()
        served = {}
        for c in args.batch_connections:
            served[f"JSON /v1/models/{{name}}/act/batch, {c} conn."] = measured(
                args, pid, f"{url}/v1/models/{name}/act/batch", json_body, c
            )
            served[f"binary /v2/models/{{name}}/infer, {c} conn."] = measured(
                args, pid, f"{url}/v2/models/{name}/infer", binary_body, c, binary_headers
            )
    raw_after = raw_onnxruntime(repo / name, obs, repeats=100)
    raw = (raw_before[0] + raw_after[0]) / 2
    raw_cpu = (raw_before[1] + raw_after[1]) / 2
    print(
        f"\nbatch of {BATCH_OBSERVATIONS} (N={members}); raw onnxruntime "
        f"session.run on the same graph and rows: {raw_before[0]:,.0f} obs/s before, "
        f"{raw_after[0]:,.0f} after; {raw_cpu * 1e3:.0f} ns CPU/obs"
    )
    for label, result in served.items():
        obs_per_s = result.rps * BATCH_OBSERVATIONS
        cpu_ns = result.cpu_us_per_request / BATCH_OBSERVATIONS * 1e3
        verdict = "meets" if obs_per_s >= TARGET_RATIO * raw else "misses"
        errors = f", errors={result.errors}" if result.errors else ""
        print(
            f"  {label:44} {obs_per_s:10,.0f} obs/s  p50 {result.p50_ms:6.2f} ms  "
            f"p99 {result.p99_ms:6.2f} ms  {obs_per_s / raw:5.2f}x raw ({verdict} "
            f"{TARGET_RATIO}x); {cpu_ns:4.0f} ns CPU/obs = raw/{cpu_ns / (raw_cpu * 1e3):.2f}"
            f"{errors}"
        )


def rss_fields_mb(pid: int) -> tuple[float, float]:
    """(RSS, peak RSS) of a process in MiB, from ``/proc/<pid>/status``."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            fields[key] = int(value.split()[0]) / 1024
    return fields["VmRSS"], fields["VmHWM"]


@dataclass(frozen=True)
class LargeRequest:
    """One of :func:`largest_requests`."""

    path: str
    body: bytes
    headers: dict[str, str]
    strategy: str


def largest_requests(model_dir: Path, max_rows: int, max_body_bytes: int) -> list[LargeRequest]:
    """Per bundle of ``model_dir`` and per strategy it supports: the biggest v1 and v2 requests.

    Observations are one-decimal values in [-0.9, 0.9] so that ``max_rows`` rows of the JSON body
    stay under ``max_body_bytes`` (the memory a request costs does not depend on the values).
    """
    requests = []
    for bundle in sorted(p for p in model_dir.iterdir() if (p / "manifest.json").is_file()):
        manifest = read_manifest(bundle)
        rng = np.random.default_rng(28)
        rows = rng.integers(-9, 10, size=(max_rows, manifest.obs_dim)) / 10
        for strategy in manifest.strategies:
            # `weighted` is the one strategy without a default for its params.
            params = {"weights": [1.0] * manifest.n_members} if strategy == "weighted" else {}
            body = {"observations": rows.tolist(), "strategy": strategy, "members": True}
            if params:
                body["params"] = params
            json_body = json.dumps(body, separators=(",", ":")).encode()
            requests.append(
                LargeRequest(
                    f"/v1/models/{bundle.name}/act/batch", json_body, dict(JSON_HEADERS), strategy
                )
            )
            parameters = {"strategy": strategy, **params}
            tensor = {"name": "observation", "shape": list(rows.shape), "datatype": "FP32"}
            v2_json = {
                "inputs": [{**tensor, "data": rows.ravel().tolist()}],
                "parameters": parameters,
            }
            requests.append(
                LargeRequest(
                    f"/v2/models/{bundle.name}/infer",
                    json.dumps(v2_json, separators=(",", ":")).encode(),
                    dict(JSON_HEADERS),
                    strategy,
                )
            )
            binary_body, binary_headers = binary_infer_body(rows, parameters)
            requests.append(
                LargeRequest(
                    f"/v2/models/{bundle.name}/infer", binary_body, binary_headers, strategy
                )
            )
    too_large = [r for r in requests if len(r.body) > max_body_bytes]
    if too_large:
        raise RuntimeError(
            f"{too_large[0].path}: {len(too_large[0].body)} > {max_body_bytes} bytes"
        )
    return requests


def bench_largest_requests(args: argparse.Namespace) -> None:
    """RSS of one worker serving a repository (the embedded bundles by default) after rounds of
    the largest requests.

    One fresh server per client concurrency in ``args.memory_connections``: with C connections,
    C of a round's requests are in flight at once (their bodies, parsed rows and answers coexist).
    """
    model_dir = args.memory_model_dir or embedded_model_dir()
    settings = Settings(model_dir=model_dir)
    requests = largest_requests(model_dir, settings.max_batch, settings.max_body_bytes)
    env = {
        "CHORUS_MODEL_DIR": str(model_dir),
        "CHORUS_LOG_LEVEL": "warning",
        "CHORUS_ACCESS_LOG": "false",
    }
    bundles = sorted({r.path.split("/")[3] for r in requests})
    print(
        f"\nlargest requests: {settings.max_batch} rows, members: true, to each of "
        f"{len(bundles)} bundles of {model_dir} ({', '.join(bundles)}) and each strategy it "
        f"supports, v1 JSON act/batch, v2 JSON and v2 binary infer: {len(requests)} requests a "
        "round "
        f"(bodies up to {max(len(r.body) for r in requests):,} bytes)"
    )
    print(
        f"{'connections':>11} {'after':14} {'RSS MiB':>8} {'peak MiB':>8} {'seconds':>8} "
        f"{'non-200':>8}"
    )
    for connections in args.memory_connections:
        server = uvicorn_process("service.app:app_from_environment", env)
        limits = httpx.Limits(max_connections=connections)
        with (
            server as (url, pid),
            httpx.Client(base_url=url, timeout=300.0, limits=limits) as client,
            ThreadPoolExecutor(connections) as pool,
        ):
            client.get("/readyz").raise_for_status()
            rss, peak = rss_fields_mb(pid)
            print(f"{connections:11d} {'start (ready)':14} {rss:8.1f} {peak:8.1f}")

            def send(request: LargeRequest) -> bool:
                response = client.post(request.path, content=request.body, headers=request.headers)
                if response.status_code == 200:
                    return True
                print(
                    f"  {request.path} {request.strategy}: {response.status_code} "
                    f"{response.text[:200]}"
                )
                return False

            for round_index in range(args.memory_rounds):
                start = time.perf_counter()
                failed = sum(not ok for ok in pool.map(send, requests))
                seconds = time.perf_counter() - start
                rss, peak = rss_fields_mb(pid)
                print(
                    f"{connections:11d} {'round ' + str(round_index + 1):14} {rss:8.1f} "
                    f"{peak:8.1f} {seconds:8.1f} {failed:8d}"
                )


def bench_memory(repo: Path, hidden: list[int], body: bytes, args: argparse.Namespace) -> None:
    """RSS of one worker serving `default` (the trained one when shipped) around a long load."""
    trained = embedded_model_dir() / "default"
    if (trained / "manifest.json").exists():
        shutil.copytree(trained, repo / "default")
        which = "trained default bundle"
    else:
        write_benchmark_bundle(repo, "default", 4, hidden)
        which = "N=4 benchmark bundle named default (no trained default shipped yet)"
    with uvicorn_process("service.app:app_from_environment", _server_env(repo, args)) as (url, pid):
        act = f"{url}/v1/models/default/act"
        httpx.post(act, content=body, headers={"Content-Type": "application/json"})
        before = rss_mb(pid)
        loaded = args.load(act, body, args.rss_seconds, args.connections[0])
        after = rss_mb(pid)
    print(
        f"\nRSS of one worker serving the {which}: {before:.1f} MB before, {after:.1f} MB after "
        f"{args.rss_seconds:g} s at {loaded.rps:.0f} rps (change {after - before:+.1f} MB)"
    )


SPLIT_OBSERVATIONS = 300
"""Distinct observations of the in-process split, each predicted alone."""

_PREDICT_TIMER = """
import json, sys, time
from pathlib import Path
import numpy as np
from service.runtime import EnsembleRuntime
observations = np.load(sys.argv[1])
result = {}
for directory in sys.argv[2:]:
    runtime = EnsembleRuntime(Path(directory))
    runtime.load()
    strategy = runtime.manifest.default_strategy
    rows = observations[:, : runtime.manifest.obs_dim]
    for row in rows[:20]:
        runtime.predict(row[None, :], strategy, None)
    start = time.process_time()
    for row in rows:
        runtime.predict(row[None, :], strategy, None)
    result[directory] = (time.process_time() - start) / len(rows) * 1e6
print(json.dumps(result))
"""
"""Run with a tree's ``PYTHONPATH``: CPU µs per lone observation of its `EnsembleRuntime.predict`
(the public API, so an older tree's runtime is timed the same way)."""


def _cpu_us_per_call(calls: Sequence[Callable[[], object]]) -> float:
    """CPU time (this process, all threads) per call of ``calls``, after one warm-up call."""
    calls[0]()
    start = time.process_time()
    for call in calls:
        call()
    return (time.process_time() - start) / len(calls) * 1e6


def bench_split(names: Sequence[str], repos: dict[str, Path], args: argparse.Namespace) -> None:
    """In-process CPU µs of one observation, per bundle: `EnsembleRuntime.predict` of each tree
    on its own repository (`model_repositories`), and its parts computed here on this tree's
    bundle the way the runtime does (each graph run on the observation doubled, the default
    strategy on float64 copies, diversity, the planner blend)."""
    rng = np.random.default_rng(3)
    observations = rng.standard_normal((SPLIT_OBSERVATIONS, OBS_DIM)).astype(np.float32)
    runs: dict[str, list[dict[str, float]]] = {label: [] for label in _trees(args)}
    with tempfile.NamedTemporaryFile(suffix=".npy") as saved:
        np.save(saved.name, observations)
        for round_index in range(args.rounds):
            trees = list(_trees(args).items())
            # Alternate the order: a burst of other load then hits each tree as often.
            for label, tree in trees if round_index % 2 == 0 else trees[::-1]:
                command = [sys.executable, "-c", _PREDICT_TIMER, saved.name]
                command += [str(repos[label] / name) for name in names]
                environment = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(tree)}
                out = subprocess.run(
                    command, env=environment, cwd=tree, capture_output=True, text=True, check=True
                ).stdout
                timed = json.loads(out)
                runs[label].append({n: timed[str(repos[label] / n)] for n in names})
    totals = {
        label: {n: statistics.median(r[n] for r in results) for n in names}
        for label, results in runs.items()
    }
    print(
        f"\nin-process CPU µs per lone observation (time.process_time over {SPLIT_OBSERVATIONS} "
        f"distinct ones; predict: median of {args.rounds} rounds, trees alternating; shared "
        "2-core machine, so CPU not wall time)"
    )
    tree_columns = " ".join(f"{(label or 'this ') + 'predict':>13}" for label in totals)
    # Members: every tree's own ensemble.onnx, taking turns in this process (a re-exported
    # graph against the one it replaces); the other parts are this tree's.
    base_columns = "".join(f" {label + 'members':>12}" for label in totals if label)
    print(
        f"{'bundle':16} {tree_columns} {'members':>8}{base_columns} {'gating':>7} {'planner':>8} "
        f"{'aggregate':>9} {'diversity':>9} {'blend':>6}"
    )
    for name in names:
        parts = _split_parts(repos[""] / name, observations)
        members = _members_side_by_side(
            [repos[label] / name for label in totals], observations, args.rounds
        )
        parts["members"] = members[0]
        base_members = "".join(f" {m:12.1f}" for m in members[1:])
        predicted = " ".join(f"{totals[label][name]:13.1f}" for label in totals)
        cells = " ".join(
            f"{parts[part]:{width}.1f}" if part in parts else f"{'-':>{width}}"
            for part, width in (
                ("gating", 7), ("planner", 8), ("aggregate", 9), ("diversity", 9), ("blend", 6),
            )
        )  # fmt: skip
        print(f"{name:16} {predicted} {parts['members']:8.1f}{base_members} {cells}")


def _members_side_by_side(
    directories: Sequence[Path], observations: np.ndarray, rounds: int
) -> list[float]:
    """CPU µs per lone observation of each directory's ``ensemble.onnx``, in one process, the
    graphs taking turns for ``rounds`` rounds: the median of each."""
    sessions = [
        ort.InferenceSession(
            str(d / "ensemble.onnx"), session_options(1), providers=["CPUExecutionProvider"]
        )
        for d in directories
    ]
    obs_dim = read_manifest(directories[0]).obs_dim
    feeds = [{"observation": np.concatenate((o, o))[:, :obs_dim]} for o in observations[:, None]]
    times: list[list[float]] = [[] for _ in sessions]
    for _ in range(rounds):
        for session, timed in zip(sessions, times, strict=True):
            names = [o.name for o in session.get_outputs()]
            timed.append(_cpu_us_per_call([partial(session.run, names, f) for f in feeds]))
    return [statistics.median(timed) for timed in times]


def _split_parts(directory: Path, observations: np.ndarray) -> dict[str, float]:
    """CPU µs per lone observation of each part of `predict` for the bundle in ``directory``."""
    manifest = read_manifest(directory)
    rows = [np.concatenate((o, o))[:, : manifest.obs_dim] for o in observations[:, None, :]]

    def session(file_name: str) -> ort.InferenceSession:
        return ort.InferenceSession(
            str(directory / file_name), session_options(1), providers=["CPUExecutionProvider"]
        )

    ensemble = session("ensemble.onnx")
    outputs = [o.name for o in ensemble.get_outputs()]
    parts = {
        "members": _cpu_us_per_call(
            [partial(ensemble.run, outputs, {"observation": r}) for r in rows]
        )
    }
    gating = None
    if manifest.has_gating:
        g = session("gating.onnx")
        parts["gating"] = _cpu_us_per_call([partial(g.run, None, {"observation": r}) for r in rows])
        gating = g.run(None, {"observation": rows[0]})[0][:1]
    results = ensemble.run(outputs, {"observation": rows[0]})
    actions = results[0][:1].astype(np.float64)
    sigma = results[1][:1].astype(np.float64) if len(results) > 1 else None
    bounds = (np.asarray(manifest.action.low), np.asarray(manifest.action.high))
    strategy = manifest.default_strategy
    options = {"action_bounds": bounds, "gating_head": manifest.gating_head or "softmax"}
    combine = partial(aggregate, strategy, actions, sigma, None, gating, **options)
    parts["aggregate"] = _cpu_us_per_call([combine] * len(rows))
    parts["diversity"] = _cpu_us_per_call([partial(diversity, actions, sigma)] * len(rows))
    if manifest.planner is not None:
        planner = session("planner.onnx")
        parts["planner"] = _cpu_us_per_call(
            [partial(planner.run, None, {"observation": r}) for r in rows]
        )
        planned = planner.run(None, {"observation": rows[0]})[0][:1, 0, :]
        blend = partial(blend_planner, combine(), planned, manifest.planner.blend, bounds)
        parts["blend"] = _cpu_us_per_call([blend] * len(rows))
    return parts


def bench_workers(repos: dict[str, Path], body: bytes, args: argparse.Namespace) -> None:
    """rps of the echo and of ``chorus serve`` (each tree) with 1 and then 2 workers, per round;
    the gain from 1 to 2 of each, and Chorus's gain over the echo's (the physical limit here)."""
    connections = args.worker_connections
    print(
        f"\nworkers: {connections} connections to /v1/models/default/act and the echo, "
        f"{args.rounds} rounds (shared 2-core machine: the load generator competes for the cores)"
    )
    gains: dict[str, list[float]] = {}
    for round_index in range(args.rounds):
        rps: dict[str, dict[int, float]] = {}
        for workers in (1, 2):
            with uvicorn_process("benchmarks.serve:echo_app", {}, workers=workers) as (url, _):
                load = args.load(f"{url}/echo", body, args.seconds, connections)
                rps.setdefault("echo (bare FastAPI)", {})[workers] = load.rps
            for label, tree in _trees(args).items():
                with chorus_serve(repos[label], workers, tree) as url:
                    load = args.load(
                        f"{url}/v1/models/default/act", body, args.seconds, connections
                    )
                    rps.setdefault(f"{label}chorus serve (default)", {})[workers] = load.rps
        echo_gain = rps["echo (bare FastAPI)"][2] / rps["echo (bare FastAPI)"][1]
        print(f"round {round_index + 1}: " + "; ".join(
            f"{label} {r[1]:.0f} → {r[2]:.0f} rps (×{r[2] / r[1]:.2f})" for label, r in rps.items()
        ))  # fmt: skip
        for label, r in rps.items():
            gains.setdefault(label, []).append((r[2] / r[1]) / echo_gain)
    for label, values in gains.items():
        print(
            f"  {label:34} gain 1→2 workers / echo's gain: median {statistics.median(values):.2f} "
            f"({min(values):.2f}-{max(values):.2f})"
        )


def _server_env(repo: Path, args: argparse.Namespace) -> dict[str, str]:
    return {
        "CHORUS_MODEL_DIR": str(repo),
        "CHORUS_LOG_LEVEL": "warning",
        "CHORUS_ACCESS_LOG": "true" if args.access_log else "false",
    }


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--members", default="1,4,8,16", help="ensemble sizes N (default 1,4,8,16)")
    parser.add_argument("--hidden", default="128,128", help="actor hidden widths (default 128,128)")
    parser.add_argument("--seconds", type=int, default=5, help="seconds per load run (default 5)")
    parser.add_argument(
        "--connections",
        type=lambda text: [int(c) for c in text.split(",")],
        default=[1, 8, 32],
        help="client connections, one /act table each (default 1,8,32; the memory run uses the "
        "first): with more, more requests share a micro-batch (service/batching.py)",
    )
    parser.add_argument(
        "--batch-connections",
        type=lambda text: [int(c) for c in text.split(",")],
        default=[1, 2],
        help="client connections for the batch-of-1024 runs (default 1,2)",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="repeat each /act table (and the worker runs) this many times and print the median "
        "ratios (default 3)",
    )
    parser.add_argument("--rss-seconds", type=int, default=60, help="memory load run (default 60)")
    parser.add_argument(
        "--memory-rounds",
        type=int,
        default=5,
        help="rounds of the largest requests to every embedded bundle (default 5)",
    )
    parser.add_argument(
        "--memory-connections",
        type=lambda text: [int(c) for c in text.split(",")],
        default=[1, 8, 32],
        help="client connections sending the largest requests, one fresh server each "
        "(default 1,8,32)",
    )
    parser.add_argument(
        "--memory-model-dir",
        type=Path,
        default=None,
        help="model repository of the largest-requests run (default: the embedded one)",
    )
    parser.add_argument(
        "--shipped",
        default=None,
        help="comma-separated embedded bundles to measure (default: every one)",
    )
    parser.add_argument(
        "--bundle",
        type=Path,
        action="append",
        default=[],
        help="a bundle directory to measure besides the embedded ones (repeatable)",
    )
    parser.add_argument(
        "--baseline-tree",
        type=Path,
        default=None,
        help="another checkout (a worktree of main): its Chorus server and runtime are measured "
        "beside this tree's, rows labelled 'base:'",
    )
    parser.add_argument(
        "--worker-connections",
        type=int,
        default=32,
        help="client connections of the 1- vs 2-worker runs (default 32)",
    )
    parser.add_argument("--client", choices=("auto", "wrk", "httpx"), default="auto", help="load")
    parser.add_argument(
        "--access-log", action="store_true", help="keep our JSON access log on (output discarded)"
    )
    parser.add_argument(
        "--parts",
        default="act,split,workers,batch,memory",
        help="which measurements (default act,split,workers,batch,memory)",
    )
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    members = [int(n) for n in args.members.split(",")]
    hidden = [int(h) for h in args.hidden.split(",")]
    use_wrk = args.client == "wrk" or (args.client == "auto" and shutil.which("wrk") is not None)
    args.load = load_wrk if use_wrk else load_httpx
    print(
        f"client: {'wrk -t1' if use_wrk else 'httpx async loop'}, "
        f"{'/'.join(map(str, args.connections))} connections, "
        f"{args.seconds} s per run; actors 28-{'-'.join(map(str, hidden))}-1; one uvicorn worker "
        f"per server (--http {HTTP_PROTOCOL} --loop {EVENT_LOOP}); access log "
        f"{'on' if args.access_log else 'off'}; {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    body = act_body()
    with tempfile.TemporaryDirectory() as tmp:
        repo = Path(tmp) / "models"  # the baseline tree's beside it (`model_repositories`)
        repo.mkdir()
        bundles = {f"n{n}": n for n in members}
        for n in members:
            write_benchmark_bundle(repo, f"n{n}", n, hidden)
        shipped = sorted(
            p for p in embedded_model_dir().iterdir() if (p / "manifest.json").is_file()
        )
        if args.shipped is not None:
            wanted = args.shipped.split(",")
            unknown = sorted(set(wanted) - {p.name for p in shipped})
            if unknown:
                raise SystemExit(f"serve.py: no embedded bundle {unknown[0]!r}")
            shipped = [p for p in shipped if p.name in wanted]
        for directory in [*shipped, *args.bundle]:
            if directory.name in bundles:
                raise SystemExit(f"serve.py: two bundles named {directory.name!r}")
            shutil.copytree(directory, repo / directory.name)
            bundles[directory.name] = read_manifest(directory).n_members
        parts = set(args.parts.split(","))
        repos = model_repositories(repo, [d.name for d in shipped], args)
        if "act" in parts:
            bench_act(repos, bundles, body, args)
        if "split" in parts:
            bench_split(list(bundles), repos, args)
        if "workers" in parts:
            bench_workers(repos, body, args)
        if "batch" in parts:
            bench_batch(repo, 4 if 4 in members else members[0], args)
        if "memory" in parts:
            bench_largest_requests(args)
            memory_repo = repo / "memory"
            memory_repo.mkdir()
            bench_memory(memory_repo, hidden, body, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
