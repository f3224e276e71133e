"""A fleet of homes served by one server: the price planner's cost per request with many batteries.

    PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python benchmarks/fleet.py [--homes 10000]
        [--batteries 200] [--tariffs 0] [--batch 64] [--baseline-tree DIR]
        [--parts in-process,http]

Issue #29.3 asks for p99 under 5 ms per request on one core with 10 000 homes served by one server
that keeps no state of any home. A real fleet has many batteries (every installer's product, every
owner's reserve), and each request carries its own prices, so the planner's tables, which depend
on the battery, are built on the request path whenever a battery is not cached.

**The fleet** (seeded, `draw_fleet`): ``--batteries`` distinct batteries, capacity uniform in 2–20
kWh (0.1 kWh steps), charge power uniform in 1–10 kW (0.1 kW), for half of them a discharge power
of its own drawn likewise (the others discharge at the charge power), reserve SoC uniform in 0–0.2
(0.01), round-trip efficiency uniform in 0.85–0.95 (0.01); each of ``--homes`` homes gets one of
them uniformly (the worst case for a cache: no battery is popular). Each home has its own
day-ahead-like prices (`day_ahead_like`): a home-level price 0.15–0.40 per kWh, a midday dip and
an evening peak, hourly noise with a few negative hours, 12–36 hours known (a day-ahead tariff
published at 13:00 covers the rest of today and tomorrow), and for a third of the homes a flat
export credit of 0.05–0.10; its readings (load 0–4 kWh, PV 0–3 kWh, SoC 0–1) are drawn too.
With ``--tariffs N`` the homes share N tariffs drawn likewise (home h has tariff h mod N), as the
customers of a supplier's day-ahead or time-of-use tariff do; batteries and readings are unchanged.

**The pattern**: an hour of the fleet, every home asking once at the same clock hour, in a
shuffled order; as single ``/act`` requests, and as ``/act/batch`` requests of ``--batch`` homes
(consecutive homes of that order: a batch mixes batteries as a bridge's batch would). Measured
twice on the embedded ``sdp`` bundle given the default chain as its price planner
(`trainer.price_planner_export.add_price_planner`, blend 0.9):

* **in-process**: `service.planning_runtime.parse_context` and `service.runtime.EnsembleRuntime.
  predict` per request, its wall and the process's CPU time (which other load on a shared machine
  does not inflate by preemption);
* **HTTP**: one uvicorn worker (`benchmarks.serve.uvicorn_process`, what ``chorus serve`` runs),
  one client connection, requests one after another: the client's wall time per request, the
  server's CPU time per decision over the hour, and its resident memory (RSS and peak) after it.

Each tree (this one, and ``--baseline-tree``'s checkout run with the same seeds) is measured in a
child process importing that tree's code; the tables print side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
REPO_ROOT = Path(__file__).resolve().parents[1]
SEED = 29
PARTS = ("in-process", "http")


@dataclass(frozen=True)
class Fleet:
    """One hour's requests of a fleet: per home its battery, prices and readings."""

    batteries: list[dict[str, float]]
    """A `bundles.manifest.BatteryProfile`'s fields per distinct battery."""
    battery_of_home: NDArray[np.int64]
    contexts: list[dict[str, object]]
    """Each home's request ``context``, in the order the homes ask."""
    load_kwh: FloatArray
    pv_kwh: FloatArray
    soc: FloatArray
    observed_hour: int
    """The clock hour every home observed (1–24), the hour before the one acted on."""


def draw_batteries(rng: np.random.Generator, count: int) -> list[dict[str, float]]:
    """``count`` distinct batteries of the mix the module docstring describes."""
    drawn: dict[tuple[float, ...], dict[str, float]] = {}
    while len(drawn) < count:
        battery = {
            "capacity_kwh": round(float(rng.uniform(2.0, 20.0)), 1),
            "charge_kw": round(float(rng.uniform(1.0, 10.0)), 1),
            "reserve_soc": round(float(rng.uniform(0.0, 0.2)), 2),
            "efficiency": round(float(rng.uniform(0.85, 0.95)), 2),
        }
        if rng.random() < 0.5:
            battery["discharge_kw"] = round(float(rng.uniform(1.0, 10.0)), 1)
        drawn.setdefault(tuple(sorted(battery.items())), battery)  # type: ignore[arg-type]
    return list(drawn.values())


def day_ahead_like(rng: np.random.Generator, start_hour: int, hours: int) -> FloatArray:
    """[hours] one home's known import prices from clock hour ``start_hour`` on."""
    clock = (start_hour + np.arange(hours)) % 24
    level = rng.uniform(0.15, 0.40)
    shape = (
        1.0
        + 0.5 * np.exp(-(((clock - 19.0) / 2.5) ** 2))
        - 0.8 * np.exp(-(((clock - 13.0) / 2.5) ** 2))
    )
    prices: FloatArray = level * shape + rng.normal(0.0, 0.04, hours)
    return prices


def _prices(rng: np.random.Generator, observed_hour: int) -> dict[str, object]:
    """One home's (or tariff's) known prices: 12–36 h of import prices, for a third of them an
    export credit."""
    known = int(rng.integers(12, 37))
    prices: dict[str, object] = {
        "import_prices": np.round(day_ahead_like(rng, observed_hour, known), 4).tolist()
    }
    if rng.random() < 1.0 / 3.0:
        prices["export_prices"] = [round(float(rng.uniform(0.05, 0.10)), 3)]
    return prices


def draw_fleet(homes: int, battery_count: int, seed: int = SEED, tariffs: int = 0) -> Fleet:
    """The seeded fleet and its hour of requests (module docstring); with ``tariffs`` > 0 home h
    has tariff h mod ``tariffs`` (drawn like a home's prices), its readings as without."""
    rng = np.random.default_rng(seed)
    batteries = draw_batteries(rng, battery_count)
    battery_of_home = rng.integers(0, len(batteries), homes)
    observed_hour = 14  # acting on 14:00–15:00, after the day-ahead auction of 13:00
    shared = np.random.default_rng(seed + 1)
    tariff = [_prices(shared, observed_hour) for _ in range(tariffs)]
    contexts: list[dict[str, object]] = []
    for home in range(homes):
        own = _prices(rng, observed_hour)  # drawn either way: the readings stay the same
        prices = tariff[home % tariffs] if tariffs else own
        contexts.append({**prices, "battery": batteries[battery_of_home[home]]})
    return Fleet(
        batteries,
        battery_of_home,
        contexts,
        rng.uniform(0.0, 4.0, homes),
        rng.uniform(0.0, 3.0, homes),
        rng.uniform(0.0, 1.0, homes),
        observed_hour,
    )


def observations(fleet: Fleet, names: Sequence[str], homes: slice) -> NDArray[np.float32]:
    """The rows of ``homes`` for a bundle observing ``names`` (the planner's four set)."""
    rows = np.zeros((len(fleet.load_kwh[homes]), len(names)), np.float32)
    rows[:, names.index("hour")] = fleet.observed_hour
    rows[:, names.index("non_shiftable_load")] = fleet.load_kwh[homes]
    rows[:, names.index("solar_generation")] = fleet.pv_kwh[homes]
    rows[:, names.index("electrical_storage_soc")] = fleet.soc[homes]
    return rows


def _requests(fleet: Fleet, batch: int) -> list[slice]:
    homes = len(fleet.load_kwh)
    return [slice(start, min(start + batch, homes)) for start in range(0, homes, batch)]


def _summary(
    walls_ms: list[float], cpus_ms: list[float] | None, sizes: list[int]
) -> dict[str, Any]:
    walls = np.array(walls_ms)
    decisions = float(sum(sizes))
    result: dict[str, Any] = {
        "requests": len(walls),
        "decisions": int(decisions),
        "wall_p50_ms": float(np.percentile(walls, 50)),
        "wall_p99_ms": float(np.percentile(walls, 99)),
        "wall_max_ms": float(walls.max()),
        "wall_per_decision_ms": float(walls.sum() / decisions),
    }
    if cpus_ms is not None:
        cpus = np.array(cpus_ms)
        result.update(
            cpu_p50_ms=float(np.percentile(cpus, 50)),
            cpu_p99_ms=float(np.percentile(cpus, 99)),
            cpu_per_decision_ms=float(cpus.sum() / decisions),
        )
    return result


def measure(
    homes: int, battery_count: int, batch: int, parts: Sequence[str], tariffs: int = 0
) -> dict[str, Any]:
    """This process's tree (whatever ``bundles``/``service`` import): every part's numbers."""
    import shutil
    import tempfile

    import httpx

    from benchmarks.serve import cpu_seconds, rss_fields_mb, uvicorn_process
    from bundles.planning import DeficitChain, PlannerFile
    from clients.sim.sdp import default_policy
    from service.planning_runtime import parse_context
    from service.runtime import EnsembleRuntime
    from trainer.price_planner_export import add_price_planner

    fleet = draw_fleet(homes, battery_count, tariffs=tariffs)
    repo = Path(tempfile.mkdtemp(prefix="chorus-fleet-"))
    results: dict[str, Any] = {}
    try:
        sdp_bundle = REPO_ROOT / "service" / "models" / "sdp"
        chain = DeficitChain.from_policy(default_policy())
        add_price_planner(sdp_bundle, repo / "priced", PlannerFile(chain), 0.9)
        if "in-process" in parts:
            runtime = EnsembleRuntime(repo / "priced")
            runtime.load()
            names = list(runtime.manifest.observation.names)
            for size in (1, batch):
                walls, cpus, sizes = [], [], []
                for homes_slice in _requests(fleet, size):
                    rows = observations(fleet, names, homes_slice)
                    given = fleet.contexts[homes_slice]
                    started, cpu = time.perf_counter(), time.process_time()
                    context = parse_context(
                        given[0] if size == 1 else given,
                        runtime.manifest,
                        len(rows),
                        batch=size > 1,
                    )
                    runtime.predict(rows, "mean", None, context)
                    walls.append(1000.0 * (time.perf_counter() - started))
                    cpus.append(1000.0 * (time.process_time() - cpu))
                    sizes.append(len(rows))
                results[f"in-process, {size} per request"] = _summary(walls, cpus, sizes)
            peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            results["in-process peak RSS MiB"] = peak_kb / 1024
        if "http" in parts:
            env = {"CHORUS_MODEL_DIR": str(repo), "CHORUS_LOG_LEVEL": "warning"}
            names = [
                n for n in json.loads((repo / "priced" / "manifest.json").read_text())[
                    "observation"]["names"]
            ]  # fmt: skip
            with (
                uvicorn_process("service.app:app_from_environment", env) as (url, pid),
                httpx.Client(base_url=url, timeout=60.0) as client,
            ):
                results["http RSS MiB at start"] = rss_fields_mb(pid)[0]
                for size in (1, batch):
                    path = "/v1/models/priced/act" + ("" if size == 1 else "/batch")
                    bodies = []
                    for homes_slice in _requests(fleet, size):
                        rows = observations(fleet, names, homes_slice).tolist()
                        contexts = fleet.contexts[homes_slice]
                        body: dict[str, object] = (
                            {"observation": rows[0], "context": contexts[0]}
                            if size == 1
                            else {"observations": rows, "context": contexts}
                        )
                        bodies.append(json.dumps(body).encode())
                    headers = {"content-type": "application/json"}
                    client.post(path, content=bodies[0], headers=headers).raise_for_status()
                    walls, sizes = [], []
                    cpu_before = cpu_seconds(pid)
                    for body_bytes, homes_slice in zip(bodies, _requests(fleet, size), strict=True):
                        started = time.perf_counter()
                        client.post(path, content=body_bytes, headers=headers).raise_for_status()
                        walls.append(1000.0 * (time.perf_counter() - started))
                        sizes.append(homes_slice.stop - homes_slice.start)
                    server_cpu_ms = 1000.0 * (cpu_seconds(pid) - cpu_before)
                    summary = _summary(walls, None, sizes)
                    summary["server_cpu_per_decision_ms"] = server_cpu_ms / sum(sizes)
                    summary["server_cpu_per_request_ms"] = server_cpu_ms / len(sizes)
                    rss, peak = rss_fields_mb(pid)
                    summary["server_rss_mib"], summary["server_peak_rss_mib"] = rss, peak
                    results[f"http, {size} per request"] = summary
    finally:
        shutil.rmtree(repo, ignore_errors=True)
    return results


def measured_in(tree: Path, script: str, argv: Sequence[str]) -> Any:
    """Run benchmark ``script`` (its own code) with ``argv`` in a child process importing
    ``tree``'s code, on one core; the JSON of the last line it prints."""
    command = [sys.executable, str(Path(script).resolve()), *argv]
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"measuring {tree} failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _child(tree: Path, args: argparse.Namespace) -> dict[str, Any]:
    """`measure` in a child process importing ``tree``'s code (this file's own code runs)."""
    argv = [
        "--child", "--homes", str(args.homes), "--batteries", str(args.batteries),
        "--batch", str(args.batch), "--parts", args.parts, "--tariffs", str(args.tariffs),
    ]  # fmt: skip
    result: dict[str, Any] = measured_in(tree, __file__, argv)
    return result


def _print(trees: dict[str, dict[str, Any]]) -> None:
    labels = list(trees)
    header = " | ".join(labels)
    print(f"\nper request (ms; in-process: wall / process CPU; HTTP: client wall) — {header}")
    print(
        "| tree | part | requests | p50 wall | p99 wall | max wall | p50 CPU | p99 CPU | "
        "wall per decision | CPU per decision | server CPU per decision | server RSS / peak MiB |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for label, results in trees.items():
        for part, row in results.items():
            if not isinstance(row, dict):
                continue
            cpu = row.get("cpu_per_decision_ms")
            server = row.get("server_cpu_per_decision_ms")
            rss = (
                f"{row['server_rss_mib']:.1f} / {row['server_peak_rss_mib']:.1f}"
                if "server_rss_mib" in row
                else "–"
            )
            print(
                f"| {label} | {part} | {row['requests']} | {row['wall_p50_ms']:.3f} | "
                f"{row['wall_p99_ms']:.3f} | {row['wall_max_ms']:.3f} | "
                f"{row.get('cpu_p50_ms', float('nan')):.3f} | "
                f"{row.get('cpu_p99_ms', float('nan')):.3f} | "
                f"{row['wall_per_decision_ms']:.3f} | "
                f"{'–' if cpu is None else f'{cpu:.3f}'} | "
                f"{'–' if server is None else f'{server:.3f}'} | {rss} |"
            )
        extras = {k: v for k, v in results.items() if not isinstance(v, dict)}
        if extras:
            print(f"| {label} | " + ", ".join(f"{k} {v:.1f}" for k, v in extras.items()) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--homes", type=int, default=10_000)
    parser.add_argument("--batteries", type=int, default=200)
    parser.add_argument("--batch", type=int, default=64, help="homes per /act/batch request")
    parser.add_argument("--parts", default=",".join(PARTS), help="in-process, http, or both")
    parser.add_argument(
        "--tariffs", type=int, default=0, help="homes share this many tariffs (0: each its own)"
    )
    parser.add_argument("--baseline-tree", type=Path, help="another checkout measured first")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    parts = [p for p in args.parts.split(",") if p]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown or args.homes < 1 or args.batteries < 1 or args.batch < 1 or args.tariffs < 0:
        parser.error(
            f"--parts takes {PARTS}; --homes, --batteries, --batch at least 1, --tariffs >= 0"
        )
    if args.child:
        print(json.dumps(measure(args.homes, args.batteries, args.batch, parts, args.tariffs)))
        return
    shared = f"{args.tariffs} tariffs" if args.tariffs else "each home its own prices"
    print(
        f"{args.homes} homes, {args.batteries} batteries, {shared}, batches of {args.batch}, "
        f"seed {SEED}, "
        f"OMP_NUM_THREADS=1; load average before {os.getloadavg()[0]:.2f} (a shared machine)",
        flush=True,
    )
    trees: dict[str, dict[str, Any]] = {}
    if args.baseline_tree is not None:
        trees["baseline"] = _child(args.baseline_tree.resolve(), args)
    trees["this tree"] = _child(REPO_ROOT, args)
    _print(trees)
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
