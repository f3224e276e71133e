"""Closed-loop driving: the simulated battery asks a Chorus server over HTTP for every decision.

`drive(config)` runs `clients.vec_env.VecBatteryEnv` for the chosen buildings and split. Each hour
every building's observation goes to the server — one `act` call per building-hour, issued
concurrently across buildings, or with `batch=True` one `act/batch` call per hour for all of them —
through a `BatteryController`, so a failing server costs fallback hours, never a stopped battery.

The result holds, per building, the costs and score of docs/design.md §4 plus the fallback and
request counts and the mean diversity D^a, D^σ of the answers, and an hourly `Trajectory`, which
`write_trajectory_csv` and the plot functions turn into files. matplotlib is imported only inside
the plot functions: it is in the `train` extra, and driving needs only `serve`.

With a `world` (`clients.sim.worlds.World`, `chorus drive --world NAME`) the buildings live under
that world's tariff, export credit and battery and are scored as the world scores them (the bill
ratio unless emissions count); when the served model has a price planner, each request carries the
context a home of that world sends (`clients.home.world_home.world_reading` →
`clients.home.profile.home_context`: the prices a day-ahead home knows, the world's battery), so a
drive is the bridge's path without MQTT.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from clients.client import ChorusClient
from clients.controller import BatteryController, ControllerConfig, Decision, FallbackReason
from clients.errors import ChorusError
from clients.home.profile import home_context
from clients.home.world_home import env_readings, world_profile
from clients.retry import RetryPolicy
from clients.sim.baselines import POLICIES
from clients.sim.costs import Costs, world_score, world_scores
from clients.sim.rollout import run_policy
from clients.sim.vec_env import VecBatteryEnv
from clients.sim.worlds import CITYLEARN_2022, World

FloatArray = NDArray[np.float64]
HOURS_PER_WEEK = 168
SECONDS_PER_HOUR = 3600.0
MAX_THREADS = 16  # more threads than this only queue on the server's cores
_LOAD_INDEX = VecBatteryEnv.observation_names.index("non_shiftable_load")
_SOLAR_INDEX = VecBatteryEnv.observation_names.index("solar_generation")
# Decisions that made no HTTP call (they do not count as requests).
_UNSENT = frozenset({FallbackReason.CIRCUIT_OPEN.value, FallbackReason.BAD_OBSERVATION.value})


@dataclass(frozen=True)
class DriveConfig:
    """What to drive, how to reach the server, and the controllers' settings.

    Attributes:
        url: server base URL.
        buildings: building numbers (1..17).
        split: `train`, `test` or `full`.
        batch: one `act/batch` call per hour for all buildings instead of one `act` per building.
        api_key: bearer key, when the server requires one.
        hours: stop after this many decisions (None: the whole split).
        threads: concurrent requests in per-request mode (None: one per building, at most 16).
        controller: every building's `BatteryController` settings (model, strategy, deadline,
            thresholds, fallback, guard, blend, breaker); the action bounds come from the
            server's manifest when it answers (`controller_config`).
        world: the world the buildings live in (module docstring); None: the 2022 data as
            recorded.
    """

    url: str
    buildings: tuple[int, ...]
    split: str = "test"
    batch: bool = False
    api_key: str | None = None
    hours: int | None = None
    threads: int | None = None
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    world: World | None = None


@dataclass(frozen=True)
class BuildingResult:
    """One building's outcome (a row of `chorus drive --json`)."""

    building: int
    price_cost: float
    emission_cost: float
    noop_price_cost: float
    noop_emission_cost: float
    score: float
    fallbacks: int
    requests: int
    mean_action_std: float | None
    mean_sigma_cv: float | None
    fallback_reasons: dict[str, int] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        """The row as a JSON-ready dict."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}


@dataclass(frozen=True)
class Trajectory:
    """Hourly record of a drive, arrays `[T, E]` (T decisions, E buildings).

    Row t is decision t: the observation of episode row t went to the server, and the action acted
    on episode row t + 1, whose SoC and net consumption are recorded.
    """

    buildings: tuple[int, ...]
    data_row: NDArray[np.int64]
    """[T] data-year row the action acted on."""
    action: FloatArray
    from_server: NDArray[np.bool_]
    reason: NDArray[np.str_]
    """Fallback reason, "" when the server's action was used."""
    action_std: FloatArray
    """D^a of the answer (mean over action dims); NaN when there was no answer."""
    sigma_cv: FloatArray
    """D^σ of the answer; NaN when there was no answer or the members are deterministic."""
    soc: FloatArray
    net_kwh: FloatArray
    noop_net_kwh: FloatArray
    """Net consumption without a battery: load − PV of the same row."""


@dataclass(frozen=True)
class DriveResult:
    """Everything a drive measured."""

    config: DriveConfig
    buildings: tuple[BuildingResult, ...]
    score: float
    """Ratio-of-sums score over the driven buildings (design §4; in a world, its score)."""
    requests: int
    """HTTP calls made (circuit-open hours make none)."""
    wall_seconds: float
    trajectory: Trajectory

    @property
    def requests_per_second(self) -> float:
        """HTTP calls per second of wall time."""
        return self.requests / self.wall_seconds if self.wall_seconds > 0 else 0.0

    @property
    def decisions_per_second(self) -> float:
        """Building-hours decided per second of wall time."""
        return self.trajectory.action.size / self.wall_seconds if self.wall_seconds > 0 else 0.0


class _Recorder:
    """Collects decisions and env state hour by hour into `Trajectory` arrays."""

    def __init__(self, hours: int, envs: int) -> None:
        shape = (hours, envs)
        self.action = np.zeros(shape)
        self.from_server = np.zeros(shape, dtype=bool)
        self.reason = np.full(shape, "", dtype=object)
        self.action_std = np.full(shape, np.nan)
        self.sigma_cv = np.full(shape, np.nan)
        self.soc = np.zeros(shape)
        self.net_kwh = np.zeros(shape)
        self.noop_net_kwh = np.zeros(shape)
        self.requests = np.zeros(envs, dtype=np.int64)

    def decisions(self, t: int, decisions: Sequence[Decision]) -> None:
        for e, d in enumerate(decisions):
            self.action[t, e] = d.action[0]
            self.from_server[t, e] = d.reason is None
            self.reason[t, e] = "" if d.reason is None else d.reason.value
            if d.action_std is not None:
                self.action_std[t, e] = float(np.mean(d.action_std))
            if d.sigma_cv is not None:
                self.sigma_cv[t, e] = float(np.mean(d.sigma_cv))
            self.requests[e] += self.reason[t, e] not in _UNSENT

    def state(self, t: int, env: VecBatteryEnv, obs: NDArray[np.float32]) -> None:
        self.soc[t] = env.soc
        self.net_kwh[t] = env.net_kwh
        self.noop_net_kwh[t] = obs[:, _LOAD_INDEX] - obs[:, _SOLAR_INDEX]

    def trajectory(self, env: VecBatteryEnv, hours: int) -> Trajectory:
        return Trajectory(
            buildings=env.buildings,
            data_row=env.data_rows[1 : hours + 1].astype(np.int64),
            action=self.action,
            from_server=self.from_server,
            reason=self.reason.astype(str),
            action_std=self.action_std,
            sigma_cv=self.sigma_cv,
            soc=self.soc,
            net_kwh=self.net_kwh,
            noop_net_kwh=self.noop_net_kwh,
        )


class SimulatedClock:
    """The controllers' clock during a drive: simulated time, one hour per decision.

    A home calls once an hour, so after a failure each hourly call is the breaker's next probe
    (its re-probe interval is far below an hour). Driving on the wall clock instead would let a
    compressed year run past a short real outage without ever asking again.
    """

    def __init__(self) -> None:
        self._seconds = 0.0

    def __call__(self) -> float:
        return self._seconds

    def advance_hour(self) -> None:
        """Move one simulated hour on."""
        self._seconds += SECONDS_PER_HOUR


def controller_config(config: DriveConfig, client: ChorusClient) -> ControllerConfig:
    """Controller settings for a drive; action bounds come from the server's manifest if it answers.

    The server may be down when the drive starts (the controller copes with that), so a failure to
    read the manifest keeps the configured bounds rather than stopping the drive.
    """
    return _served(config, client)[0]


def _served(config: DriveConfig, client: ChorusClient) -> tuple[ControllerConfig, bool]:
    """`controller_config`, and whether the served model plans with a context (a price
    planner; False when the server does not say)."""
    try:
        info = client.model(config.controller.model)
    except ChorusError:
        return config.controller, False
    plans = isinstance(info.manifest.get("price_planner"), Mapping)
    settings = replace(
        config.controller, action_low=tuple(info.action_low), action_high=tuple(info.action_high)
    )
    return settings, plans


def _world_contexts(world: World, env: VecBatteryEnv) -> Callable[[NDArray], list[dict]]:
    """Each hour's request contexts of a world's homes, for `env`'s latest observations: what
    `SimulatedHome(world=...)` would publish, turned into a context as the bridge turns it."""
    profile = world_profile(world)

    def contexts(obs: NDArray[np.float32]) -> list[dict[str, Any]]:
        return [home_context(reading, profile) for reading in env_readings(env, obs)]

    return contexts


def drive(
    config: DriveConfig,
    *,
    on_hour: Callable[[int], None] | None = None,
    progress: Callable[[int], None] | None = None,
) -> DriveResult:
    """Drive the simulated battery of `config.buildings` through `config.split` over HTTP.

    Args:
        config: what to drive and where the server is.
        on_hour: called with the decision index before each hour's requests (tests use it to kill
            and restart the server at chosen hours).

    The controllers' circuit breakers run on `SimulatedClock`: one simulated hour per decision.
        progress: called with the number of hours just completed (a progress bar's `update`).
    """
    world = config.world
    if world is None:
        env = VecBatteryEnv(list(config.buildings), config.split)
    else:
        env = world.env(config.split, list(config.buildings))
    hours = env.episode_length if config.hours is None else min(config.hours, env.episode_length)
    # Retries are short: the controller's deadline, not the retry policy, bounds each decision.
    retry = RetryPolicy(max_attempts=2, backoff_initial_seconds=0.02, backoff_max_seconds=0.1)
    recorder = _Recorder(hours, env.num_envs)
    clock = SimulatedClock()
    threads = config.threads or min(env.num_envs, MAX_THREADS)
    with (
        ChorusClient(
            config.url,
            api_key=config.api_key,
            connect_timeout_seconds=config.controller.deadline_seconds,
            read_timeout_seconds=config.controller.deadline_seconds,
            retry=retry,
        ) as client,
        ThreadPoolExecutor(max_workers=threads) as pool,
    ):
        settings, plans = _served(config, client)
        contexts = _world_contexts(world, env) if world is not None and plans else None
        controllers = [
            BatteryController(client, settings, clock=clock)
            for _ in range(1 if config.batch else env.num_envs)
        ]
        obs = env.reset()
        started = time.perf_counter()
        for t in range(hours):
            if on_hour is not None:
                on_hour(t)
            homes = None if contexts is None else contexts(obs)
            if config.batch:
                decisions = controllers[0].decide_batch(obs, homes)
            else:
                each = [None] * len(obs) if homes is None else homes
                decisions = list(pool.map(lambda c, o, x: c.decide(o, x), controllers, obs, each))
            recorder.decisions(t, decisions)
            obs = env.step(np.array([d.action[0] for d in decisions])).obs
            recorder.state(t, env, obs)
            clock.advance_hour()
            if progress is not None:
                progress(1)
        wall_seconds = time.perf_counter() - started
    trajectory = recorder.trajectory(env, hours)
    if config.batch:  # one call per hour carried every building's row
        requests = sum(trajectory.reason[t, 0] not in _UNSENT for t in range(hours))
    else:
        requests = int(recorder.requests.sum())
    costs = env.costs()
    emissions = (world or CITYLEARN_2022).emissions
    return DriveResult(
        config=config,
        buildings=_building_results(env, costs, trajectory, recorder.requests, emissions),
        score=world_score(costs, emissions),
        requests=requests,
        wall_seconds=wall_seconds,
        trajectory=trajectory,
    )


def _nanmean_or_none(values: FloatArray) -> float | None:
    finite = values[np.isfinite(values)]
    return float(np.mean(finite)) if finite.size else None


def _building_results(
    env: VecBatteryEnv,
    costs: Costs,
    trajectory: Trajectory,
    requests: NDArray[np.int64],
    emissions: bool = True,
) -> tuple[BuildingResult, ...]:
    scores = world_scores(costs, emissions)
    results = []
    for e, building in enumerate(env.buildings):
        reasons, counts = np.unique(trajectory.reason[:, e], return_counts=True)
        by_reason = {str(r): int(c) for r, c in zip(reasons, counts, strict=True) if r}
        results.append(
            BuildingResult(
                building=building,
                price_cost=float(costs.price_cost[e]),
                emission_cost=float(costs.emission_cost[e]),
                noop_price_cost=float(costs.noop_price_cost[e]),
                noop_emission_cost=float(costs.noop_emission_cost[e]),
                score=float(scores[e]),
                fallbacks=int(np.count_nonzero(~trajectory.from_server[:, e])),
                requests=int(requests[e]),
                mean_action_std=_nanmean_or_none(trajectory.action_std[:, e]),
                mean_sigma_cv=_nanmean_or_none(trajectory.sigma_cv[:, e]),
                fallback_reasons=by_reason,
            )
        )
    return tuple(results)


def simulate_policy(buildings: Sequence[int], split: str, policy: str, hours: int | None) -> Costs:
    """Costs of a `clients.sim.baselines` policy in-process (the reference beside a drive)."""
    return run_policy(VecBatteryEnv(list(buildings), split), POLICIES[policy], hours=hours)


def write_trajectory_csv(trajectory: Trajectory, path: Path) -> None:
    """Write the hourly trajectory, one line per (hour, building)."""
    columns = ("action", "action_std", "sigma_cv", "soc", "net_kwh", "noop_net_kwh")
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(("building", "data_row", "source", "reason", *columns))
        for t, row in enumerate(trajectory.data_row):
            for e, building in enumerate(trajectory.buildings):
                source = "server" if trajectory.from_server[t, e] else "fallback"
                values = (getattr(trajectory, c)[t, e] for c in columns)
                writer.writerow(
                    (building, int(row), source, trajectory.reason[t, e], *map(_fmt, values))
                )


def _fmt(value: float) -> str:
    return "" if not np.isfinite(value) else repr(float(value))


class PlotsUnavailableError(RuntimeError):
    """matplotlib is missing; it comes with the `train` extra."""


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only, no display
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise PlotsUnavailableError(
            "plots need matplotlib: pip install 'chorus-ensembles[train]' "
            "(the CSV was still written)"
        ) from exc
    return plt


def plot_week(trajectory: Trajectory, building_index: int, week: int, path: Path) -> None:
    """SoC, net load with and without the battery, and the action ± member spread over one week.

    Args:
        trajectory: a drive's trajectory.
        building_index: which of `trajectory.buildings` to plot.
        week: week number within the drive (0 = its first 168 hours).
        path: PNG file to write.
    """
    plt = _pyplot()
    hours = slice(week * HOURS_PER_WEEK, (week + 1) * HOURS_PER_WEEK)
    e = building_index
    x = np.arange(trajectory.action.shape[0])[hours]
    if x.size == 0:
        raise ValueError(f"week {week} is beyond the {trajectory.action.shape[0]} driven hours")
    fallback = ~trajectory.from_server[hours, e]
    fig, (ax_soc, ax_net, ax_act) = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    ax_soc.plot(x, trajectory.soc[hours, e], color="tab:green")
    ax_soc.set_ylabel("SoC [-]")
    ax_net.plot(x, trajectory.noop_net_kwh[hours, e], label="without battery", color="tab:gray")
    ax_net.plot(x, trajectory.net_kwh[hours, e], label="with battery", color="tab:blue")
    ax_net.set_ylabel("net load [kWh]")
    ax_net.legend(loc="upper right")
    action, spread = trajectory.action[hours, e], np.nan_to_num(trajectory.action_std[hours, e])
    ax_act.plot(x, action, color="tab:purple", label="action")
    ax_act.fill_between(x, action - spread, action + spread, alpha=0.3, label="± D^a (members)")
    if fallback.any():
        ax_act.scatter(x[fallback], action[fallback], color="tab:red", s=10, label="fallback")
    ax_act.set_ylabel("action [fraction of capacity]")
    ax_act.set_xlabel("hour of the drive")
    ax_act.legend(loc="upper right")
    fig.suptitle(f"building {trajectory.buildings[e]}, week {week}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_scores(
    buildings: Sequence[int], scores: Mapping[str, Sequence[float]], path: Path, title: str
) -> None:
    """Grouped bars of the normalised score per building, one bar per label (e.g. vs RBC_ToU)."""
    plt = _pyplot()
    x = np.arange(len(buildings))
    width = 0.8 / max(len(scores), 1)
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(buildings)), 4))
    for i, (label, values) in enumerate(scores.items()):
        ax.bar(x + (i - (len(scores) - 1) / 2) * width, values, width, label=label)
    ax.axhline(1.0, color="black", linewidth=0.8, linestyle="--")  # no battery
    every = [v for values in scores.values() for v in values]
    if every:  # zoom on the range the scores span: the differences are a few percent
        margin = 0.05 * max(max(every) - min(every), 0.1)
        ax.set_ylim(min(min(every), 1.0) - margin, max(max(every), 1.0) + margin)
    ax.set_xticks(x, [str(b) for b in buildings])
    ax.set_xlabel("building")
    ax.set_ylabel("score (1 = no battery)")
    ax.set_title(title)
    ax.legend(fontsize="small", loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
