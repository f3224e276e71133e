"""A battery controller that always answers: the server's action when it can, a rule when it cannot.

`BatteryController.decide(observation)` is called once an hour per home. It asks the Chorus server
within a deadline and uses the answer when it is usable. Otherwise it falls back to a configured
rule-based policy (default RBC_ToU from `clients.baselines`) and records why:

| reason             | when                                                                 |
|--------------------|----------------------------------------------------------------------|
| `timeout`          | no answer within `deadline_seconds` (attempts and backoffs together) |
| `connection`       | the server could not be reached, or dropped the connection           |
| `server_error`     | the server answered 5xx                                              |
| `client_error`     | the server refused the request (4xx) — a configuration mistake       |
| `invalid_response` | a 2xx answer that is malformed, non-numeric, non-finite, of the      |
|                    | wrong shape, too large, with an action outside the bounds, or for    |
|                    | another model (or version, when `model_version` pins one)           |
| `diversity`        | D^a or D^σ of the served action above the configured threshold       |
| `bad_observation`  | the observation has NaN/inf or a wrong shape; nothing is sent        |
| `circuit_open`     | recent calls failed, so the server is not asked until the next probe |

A circuit breaker keeps a dead server from costing a deadline every hour: after
`failure_threshold` consecutive failures (timeout, connection, server error, invalid response) it
opens, and the controller stops asking. After `reprobe_initial_seconds` one probe goes out; success
closes the breaker, failure re-opens it with the interval doubled, never beyond
`reprobe_max_seconds`. So the controller returns to the server by itself, at most
`reprobe_max_seconds` after the server does.

**Smoothed gating weights** (`smooth_gating_weights`, seed 002 §4.3): a learned gating network's
weights jump from hour to hour, so the controller can keep an exponential moving average of them
over a home's consecutive answered hours, w̄ₜ = α·wₜ + (1 − α)·w̄ₜ₋₁ (w̄ = w at the first hour;
α = `gating_ema_alpha`, 1/8 as in the seed), and combine the members' actions itself,
clip(Σᵢ w̄ᵢ aᵢ, low, high), from `members: true` answers. The state lives here, one row per home of
`decide_batch`, never in the stateless server; `reset_smoothing()` forgets it (a new episode).

**Discharge guard** (`discharge_guard`, issue #14.3): with a share set, every returned action,
the server's and the fallback rule's alike, is bounded by `clients.guard.discharge_guard`, a
discharge never beyond that share of the observed hour's shortfall max(load − PV, 0). It guards the
home, not a source: stored energy pushed into the grid is lost whichever side chose the action
(RBC_ToU, the default fallback, discharges by the clock). The guard reads the CityLearn
observation's fields by name, so with it on, a row that is not the 28-value CityLearn observation
falls back as `bad_observation`, unsent; the guarded action is clipped to the bounds again.

**Which diversity** (issue #30.2): the thresholds are checked against the figures of the action
the home gets, not of the members alone: the server's `diversity`, which on a bundle with a
planner of blend β is (1 − β) times the members' (design §5.3; the members' own figures are its
`member_diversity`, not read here), times 1 − α when this controller blends a rule with weight α
itself (the rule is deterministic, as a planner: the same derivation). Member disagreement that
the planner or the rule outweighs does not make the hour fall back.

**Rule blend** (`rule_blend`, issue #14.3): with a weight α set, every action the server answered
becomes (1 − α)·server + α·rule(observation), then clipped to the bounds. The rule
(`blend_rule`) is `rbc_chorus`, our hand rule (`clients.sim.baselines`), or `sdp`, the
stochastic dynamic program fitted on fold 1's sources (`clients.sim.sdp.default_policy`, planned
for `battery_capacity_kwh` / `battery_power_kw` when the controller is made: seconds, once per
process and battery). The hand rule keeps its kWh on a battery of another capacity
(`clients.sim.baselines.for_capacity`), as a named fallback does. The fallback's actions are
left as their rule made them. The guard, if on, bounds the blended action. Like the guard, the
rule reads the 28-value CityLearn observation by its fields, so with a blend set any other row
falls back as `bad_observation`, unsent.

**Context** (issue #29): `decide(observation, context)` and `decide_batch(observations,
contexts)` send the home's prices and battery (`clients.wire.Context`, design §3) with the
request, for a bundle with a price planner to plan with; the fallback rule never reads them, and a
context the client cannot send (NaN, a list of the wrong length) falls back as `bad_observation`.

Whatever happens, the returned action is finite and inside `[action_low, action_high]`, and
`decide` returns within `deadline_seconds` (+ `DEADLINE_GRACE_SECONDS`): the call runs on a worker
thread that is given up at the deadline, however slowly the server sends its status line, headers
or body. The server's action is used as sent, never clipped into shape: an action outside the
bounds (beyond float rounding) means the server is wrong, and the hour falls back.
"""

from __future__ import annotations

import enum
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from clients import metrics
from clients.client import ChorusClient, positive_seconds
from clients.errors import (
    ChorusError,
    ChorusTimeoutError,
    InvalidResponseError,
    UnavailableError,
)
from clients.guard import discharge_guard
from clients.results import ActResult, BatchActResult
from clients.sim.baselines import CAPACITY_KWH, POLICIES, for_capacity
from clients.sim.blend import BLEND_RULES, blend_rule
from clients.sim.citylearn_data import OBSERVATION_NAMES
from clients.wire import Context, Contexts

logger = logging.getLogger(__name__)

FallbackRule = Callable[[np.ndarray], np.ndarray]
"""A rule: observations `[E, obs_dim]` → actions `[E]` or `[E, D]` (`clients.sim.baselines`)."""

DEFAULT_FALLBACK = "rbc_tou"
GATING_EMA_ALPHA = 1.0 / 8.0
"""α of the gating weights' moving average (seed 002 §4.3 smooths its jittery weights with 1/8)."""
ACTION_BOUND_TOLERANCE = 1e-6
"""How far past a bound (per unit of range) a server action may lie: JSON rounding, not error."""


class Source(enum.StrEnum):
    """Where a decision's action came from."""

    SERVER = "server"
    FALLBACK = "fallback"


DEADLINE_GRACE_SECONDS = 0.05
"""How long past its deadline a decision waits for the client to give up by itself (it usually does:
the client checks the deadline too), before the controller abandons the call."""


class FallbackReason(enum.StrEnum):
    """Why the controller did not use the server's answer (see the module table)."""

    TIMEOUT = "timeout"
    CONNECTION = "connection"
    SERVER_ERROR = "server_error"
    CLIENT_ERROR = "client_error"
    INVALID_RESPONSE = "invalid_response"
    DIVERSITY = "diversity"
    BAD_OBSERVATION = "bad_observation"
    CIRCUIT_OPEN = "circuit_open"


# Reasons that say the server is unwell; only these move the circuit breaker.
_SERVER_FAULTS = frozenset(
    {
        FallbackReason.TIMEOUT,
        FallbackReason.CONNECTION,
        FallbackReason.SERVER_ERROR,
        FallbackReason.INVALID_RESPONSE,
    }
)
metrics.declare_labels([s.value for s in Source], [r.value for r in FallbackReason])


@dataclass(frozen=True)
class ControllerConfig:
    """How a `BatteryController` talks to the server and when it stops trusting it.

    Attributes:
        model: bundle name on the server; an answer naming another model falls back.
        strategy: aggregation strategy; None for the bundle's default.
        params: strategy parameters (e.g. `{"radius": 0.025}` for `density`).
        deadline_seconds: the most one decision may wait for the server, retries included.
        max_action_std: fall back when D^a of the applied action (mean over action dims; module
            doc, "Which diversity") exceeds this; None: never.
        max_sigma_cv: fall back when D^σ of the applied action (mean over action dims) exceeds
            this; None: never.
        failure_threshold: consecutive server faults that open the circuit breaker.
        reprobe_initial_seconds: wait before the first probe of an open breaker.
        reprobe_max_seconds: cap on the doubling wait between probes.
        action_low: lower action bounds `[D]` (CityLearn's electrical_storage: -1).
        action_high: upper action bounds `[D]`.
        fallback: a `clients.baselines.POLICIES` name or a policy callable.
        smooth_gating_weights: combine the members' actions with an EMA of the gating weights
            (needs `strategy="gating"`; see the module docstring).
        gating_ema_alpha: α of that EMA, in (0, 1]; 1 reproduces the server's weights.
        discharge_guard: discharge at most this fraction (≥ 0) of the observed hour's shortfall
            max(load − PV, 0); None: no guard (see the module docstring and `clients.guard`).
        battery_capacity_kwh: the capacity C the guard, a named fallback and the blend's rule
            turn kWh into action fractions with (the simulator's 6.4 kWh by default; a real
            home's own).
        battery_power_kw: the power limit the blend's "sdp" plans with (None: the
            simulator's 5 kW).
        rule_blend: α in [0, 1], the blend rule's weight in each server-answered action
            (1 − α)·server + α·rule; None: the server's action as answered.
        blend_rule: that rule, a `clients.sim.blend.BLEND_RULES` name: "rbc_chorus" (the
            default) or "sdp", for the battery above (`clients.sim.blend.blend_rule`).
        model_version: when set, an answer from another version of the model falls back
            (`invalid_response`); None: any version.

    Every number is checked finite: an infinite deadline would never time out (and overflows
    `Thread.join`), a NaN one makes every comparison false.
    """

    model: str = "default"
    strategy: str | None = None
    params: Mapping[str, Any] | None = None
    deadline_seconds: float = 1.0
    max_action_std: float | None = None
    max_sigma_cv: float | None = None
    failure_threshold: int = 3
    reprobe_initial_seconds: float = 1.0
    reprobe_max_seconds: float = 30.0
    action_low: Sequence[float] = (-1.0,)
    action_high: Sequence[float] = (1.0,)
    fallback: str | FallbackRule = DEFAULT_FALLBACK
    smooth_gating_weights: bool = False
    gating_ema_alpha: float = GATING_EMA_ALPHA
    discharge_guard: float | None = None
    battery_capacity_kwh: float = CAPACITY_KWH
    battery_power_kw: float | None = None
    rule_blend: float | None = None
    blend_rule: str = "rbc_chorus"
    model_version: str | None = None

    def __post_init__(self) -> None:
        positive_seconds(self.deadline_seconds, "deadline_seconds")
        positive_seconds(self.reprobe_initial_seconds, "reprobe_initial_seconds")
        positive_seconds(self.reprobe_max_seconds, "reprobe_max_seconds")
        if self.failure_threshold < 1:
            raise ValueError(f"failure_threshold must be >= 1, got {self.failure_threshold}")
        if not self.reprobe_initial_seconds <= self.reprobe_max_seconds:
            raise ValueError("need 0 < reprobe_initial_seconds <= reprobe_max_seconds")
        for name in ("max_action_std", "max_sigma_cv"):
            threshold = getattr(self, name)
            if threshold is not None and not 0.0 <= threshold < np.inf:
                raise ValueError(
                    f"{name} must be finite and >= 0 (None: no check), got {threshold}"
                )
        low, high = np.asarray(self.action_low), np.asarray(self.action_high)
        if low.shape != high.shape or low.ndim != 1 or not np.all(low <= high):
            raise ValueError(f"bad action bounds: low={self.action_low}, high={self.action_high}")
        if not 0.0 < self.gating_ema_alpha <= 1.0:
            raise ValueError(f"gating_ema_alpha must be in (0, 1], got {self.gating_ema_alpha}")
        if self.smooth_gating_weights and self.strategy != "gating":
            raise ValueError("smooth_gating_weights needs strategy='gating'")
        if self.discharge_guard is not None:
            if not 0.0 <= self.discharge_guard < np.inf:
                raise ValueError(
                    f"discharge_guard must be a finite share >= 0 (None: no guard), got "
                    f"{self.discharge_guard}"
                )
            if low.shape != (1,):
                raise ValueError("discharge_guard bounds a single battery action")
        if self.rule_blend is not None:
            if not 0.0 <= self.rule_blend <= 1.0:
                raise ValueError(
                    f"rule_blend must be a weight in [0, 1] (None: no blend), got {self.rule_blend}"
                )
            if low.shape != (1,):
                raise ValueError("rule_blend blends a single battery action")
        if self.blend_rule not in BLEND_RULES:
            known = ", ".join(sorted(BLEND_RULES))
            raise ValueError(f"unknown blend_rule {self.blend_rule!r}; known: {known}")
        if self.battery_power_kw is not None and not 0.0 < self.battery_power_kw < np.inf:
            raise ValueError(
                f"battery_power_kw must be > 0 and finite, got {self.battery_power_kw}"
            )
        if not 0.0 < self.battery_capacity_kwh < np.inf:
            raise ValueError(
                f"battery_capacity_kwh must be > 0 and finite, got {self.battery_capacity_kwh}"
            )
        if isinstance(self.fallback, str) and self.fallback not in POLICIES:
            known = ", ".join(sorted(POLICIES))
            raise ValueError(f"unknown fallback policy {self.fallback!r}; known: {known}")


@dataclass(frozen=True)
class Decision:
    """One hour's decision.

    Attributes:
        action: the action to apply `[D]`, finite and inside the bounds.
        source: `server` or `fallback`.
        reason: why the controller fell back; None when the server's answer was used.
        action_std: D^a of the server's answer `[D]`, when there was one.
        sigma_cv: D^σ of the server's answer `[D]`, when there was one and members are stochastic.
        detail: what went wrong, for logs (empty on success).
        weights: the member weights the action was combined with `[N]` (the smoothed ones when
            smoothing), when the server's answer was used and had weights.
        guarded: the discharge guard made this action a smaller discharge.
    """

    action: np.ndarray
    source: Source
    reason: FallbackReason | None = None
    action_std: np.ndarray | None = None
    sigma_cv: np.ndarray | None = None
    detail: str = ""
    weights: np.ndarray | None = None
    guarded: bool = False


class CircuitBreaker:
    """Closed → open after `failure_threshold` consecutive failures → one probe per interval.

    Args:
        failure_threshold: consecutive failures that open the breaker.
        reprobe_initial_seconds: wait after opening before the first probe is allowed.
        reprobe_max_seconds: the wait doubles after each failed probe, up to this.
        clock: monotonic seconds (injectable for tests).
    """

    def __init__(
        self,
        failure_threshold: int,
        reprobe_initial_seconds: float,
        reprobe_max_seconds: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._threshold = failure_threshold
        self._initial = reprobe_initial_seconds
        self._max = reprobe_max_seconds
        self._clock = clock
        self._failures = 0
        self._interval = reprobe_initial_seconds
        self._next_probe_at: float | None = None  # None: closed

    @property
    def is_open(self) -> bool:
        """True while calls are being held back (between probes)."""
        return self._next_probe_at is not None

    @property
    def reprobe_interval_seconds(self) -> float:
        """The current wait between probes while open (doubles per failed probe, capped)."""
        return self._interval

    def allow(self) -> bool:
        """True if a call may go out now: breaker closed, or an open breaker's probe is due."""
        return self._next_probe_at is None or self._clock() >= self._next_probe_at

    def record_success(self) -> None:
        """A call succeeded: close the breaker and forget past failures."""
        self._failures = 0
        self._interval = self._initial
        self._next_probe_at = None

    def record_failure(self) -> None:
        """A call failed: open (or keep open, with a longer wait) once the threshold is reached."""
        self._failures += 1
        if self._next_probe_at is not None:  # a failed probe: back off further
            self._interval = min(self._interval * 2.0, self._max)
        if self._failures >= self._threshold:
            self._next_probe_at = self._clock() + self._interval


def _reason_for(error: ChorusError) -> FallbackReason:
    if isinstance(error, InvalidResponseError):
        return FallbackReason.INVALID_RESPONSE
    if isinstance(error, ChorusTimeoutError):
        return FallbackReason.TIMEOUT
    if isinstance(error, UnavailableError):  # 429/5xx, or no answer at all
        return FallbackReason.CONNECTION if error.status is None else FallbackReason.SERVER_ERROR
    return FallbackReason.CLIENT_ERROR


class BatteryController:
    """Hourly battery decisions from a Chorus server, with a rule-based fallback that never fails.

    Not thread-safe: give each home (or each driving thread) its own controller; they may share one
    `ChorusClient`.

    Args:
        client: the HTTP client (its retry policy applies, bounded by `config.deadline_seconds`).
        config: model, strategy, deadline, diversity thresholds, breaker and fallback settings.
        clock: monotonic seconds for the circuit breaker (injectable for tests).
    """

    def __init__(
        self,
        client: ChorusClient,
        config: ControllerConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.client = client
        self.config = config or ControllerConfig()
        self._low = np.asarray(self.config.action_low, dtype=np.float64)
        self._high = np.asarray(self.config.action_high, dtype=np.float64)
        fallback = self.config.fallback
        self._fallback: FallbackRule = (
            for_capacity(POLICIES[fallback], self.config.battery_capacity_kwh)
            if isinstance(fallback, str)
            else fallback
        )
        self._blend_rule: FallbackRule | None = (
            None
            if self.config.rule_blend is None
            else blend_rule(
                self.config.blend_rule,
                self.config.battery_capacity_kwh,
                self.config.battery_power_kw,
            )
        )
        self.breaker = CircuitBreaker(
            self.config.failure_threshold,
            self.config.reprobe_initial_seconds,
            self.config.reprobe_max_seconds,
            clock,
        )
        self.fallback_counts: Counter[FallbackReason] = Counter()
        self.decision_counts: Counter[Source] = Counter()
        self._smoothed: np.ndarray | None = None  # [homes, N] EMA of the gating weights

    def reset_smoothing(self) -> None:
        """Forget the gating weights' moving average (the next answer starts it afresh)."""
        self._smoothed = None

    @property
    def action_dim(self) -> int:
        """Number of action dimensions D."""
        return int(self._low.shape[0])

    def decide(
        self, observation: Sequence[float] | np.ndarray, context: Context | None = None
    ) -> Decision:
        """Return this hour's decision for one observation `[obs_dim]`; `context` (the home's
        prices and battery, `clients.wire.Context`) goes with the request when given."""
        observations = np.asarray(observation, dtype=np.float64).reshape(1, -1)
        return self.decide_batch(observations, None if context is None else [context])[0]

    def decide_batch(
        self, observations: np.ndarray, contexts: Contexts | None = None
    ) -> list[Decision]:
        """Decide for several homes at once `[E, obs_dim]` with one batch call (one row each).

        `contexts`: one context for every row or one per row, sent with the request (a bundle
        with a price planner plans with them); the fallback rule never reads them. A failed call
        makes every row fall back; diversity thresholds are checked per row.
        """
        observations = np.atleast_2d(np.asarray(observations, dtype=np.float64))
        unreadable = self._guard_problem(observations)
        answer = (
            (FallbackReason.BAD_OBSERVATION, unreadable)
            if unreadable
            else self._ask(observations, contexts)
        )
        if isinstance(answer, tuple):
            reason, detail = answer
            decisions = self._fall_back(observations, [reason] * len(observations), detail)
        else:
            decisions = self._use(observations, answer)
            if self.config.rule_blend is not None:
                decisions = self._blend(observations, decisions, self.config.rule_blend)
        if self.config.discharge_guard is not None and not unreadable:
            decisions = self._guard(observations, decisions, self.config.discharge_guard)
        for decision in decisions:
            self._count(decision)
        return decisions

    def _guard_problem(self, observations: np.ndarray) -> str:
        """Why the discharge guard or the rule blend cannot read these rows ("" when they can,
        or both are off)."""
        readers = [
            name
            for name, value in (
                ("discharge guard", self.config.discharge_guard),
                ("rule blend", self.config.rule_blend),
            )
            if value is not None
        ]
        if not readers or observations.shape[1] == len(OBSERVATION_NAMES):
            return ""
        return (
            f"the {' and the '.join(readers)} read the {len(OBSERVATION_NAMES)}-value CityLearn "
            f"observation, got {observations.shape[1]} values"
        )

    def _blend(
        self, observations: np.ndarray, decisions: list[Decision], weight: float
    ) -> list[Decision]:
        """Every server decision's action blended with the blend rule's, clipped to the bounds."""
        assert self._blend_rule is not None  # made in __init__ whenever rule_blend is set
        rule = self._rule_actions(self._blend_rule, observations)
        return [
            replace(
                d, action=np.clip((1.0 - weight) * d.action + weight * r, self._low, self._high)
            )
            if d.source is Source.SERVER
            else d
            for d, r in zip(decisions, rule, strict=True)
        ]

    def _guard(
        self, observations: np.ndarray, decisions: list[Decision], share: float
    ) -> list[Decision]:
        """Every decision with its discharge bounded by the guard, clipped to the bounds."""
        actions = np.stack([d.action for d in decisions])
        guarded = discharge_guard(
            actions, observations, share, capacity_kwh=self.config.battery_capacity_kwh
        )
        guarded = np.clip(guarded, self._low, self._high)
        return [
            replace(d, action=a, guarded=bool(np.any(a != d.action)))
            for d, a in zip(decisions, guarded, strict=True)
        ]

    def _ask(
        self, observations: np.ndarray, contexts: Contexts | None
    ) -> BatchActResult | tuple[FallbackReason, str]:
        """Call the server (single or batch endpoint); a failure comes back as (reason, detail)."""
        if not self.breaker.allow():
            return FallbackReason.CIRCUIT_OPEN, "circuit breaker open"
        try:
            answer = self._call_within_deadline(observations, contexts)
        except ChorusError as exc:
            reason, detail = _reason_for(exc), str(exc)
        except ValueError as exc:  # refused by the client before sending: not the server's fault
            return FallbackReason.BAD_OBSERVATION, str(exc)
        except Exception as exc:  # the controller's promise: an answer never stops the battery
            logger.exception("unexpected failure reading the server's answer")
            reason, detail = FallbackReason.INVALID_RESPONSE, f"{type(exc).__name__}: {exc}"
        else:
            problem = self._check_answer(answer, len(observations))
            if problem is None:
                self.breaker.record_success()
                return answer
            reason, detail = FallbackReason.INVALID_RESPONSE, problem
        if reason in _SERVER_FAULTS:
            self.breaker.record_failure()
        else:  # the server answered properly; a 4xx is our mistake, not a sign of a dead server
            self.breaker.record_success()
        return reason, detail

    def _call_within_deadline(
        self, observations: np.ndarray, contexts: Contexts | None
    ) -> BatchActResult:
        """`_call` on a worker thread, given up at the deadline.

        The client checks the deadline between the chunks of a body, but httpx has only per-read
        timeouts, so a server that trickles its status line and headers a byte at a time would hold
        the call past it. Waiting on a thread bounds the whole call; an abandoned call ends by
        itself (its answer is complete, or a per-read timeout fires) and its result is dropped.
        """
        outcome: list[BatchActResult | BaseException] = []

        def work() -> None:
            try:
                outcome.append(self._call(observations, contexts))
            except BaseException as exc:  # handed to the caller's thread, which sorts it out
                outcome.append(exc)

        worker = threading.Thread(target=work, name="chorus-decision", daemon=True)
        worker.start()
        worker.join(self.config.deadline_seconds + DEADLINE_GRACE_SECONDS)
        if not outcome:
            raise ChorusTimeoutError(
                None,
                "deadline",
                f"no complete answer within the {self.config.deadline_seconds:g} s deadline",
            )
        result = outcome[0]
        if isinstance(result, BaseException):
            raise result
        return result

    def _call(self, observations: np.ndarray, contexts: Contexts | None) -> BatchActResult:
        """One HTTP call: `act` for a single home, `act_batch` for several."""
        cfg = self.config
        if len(observations) == 1:
            context = _single_context(contexts)
            single = self.client.act(
                cfg.model,
                observations[0],
                strategy=cfg.strategy,
                params=cfg.params,
                members=cfg.smooth_gating_weights,
                context=context,
                deadline_seconds=cfg.deadline_seconds,
            )
            return _as_batch(single)
        return self.client.act_batch(
            cfg.model,
            observations,
            strategy=cfg.strategy,
            params=cfg.params,
            members=cfg.smooth_gating_weights,
            contexts=contexts,
            deadline_seconds=cfg.deadline_seconds,
        )

    def _check_answer(self, answer: BatchActResult, rows: int) -> str | None:
        """What makes a well-formed answer unusable, or None (the client checked the types)."""
        expected = (rows, self.action_dim)
        pinned = self.config.model_version
        if pinned is not None and answer.model.version != pinned:
            return (
                f"server answered with version {answer.model.version!r} of model "
                f"{answer.model.name!r}, pinned {pinned!r}"
            )
        if answer.actions.shape != expected:
            return f"server sent actions of shape {answer.actions.shape}, expected {expected}"
        if not np.all(np.isfinite(answer.actions)):
            return "server sent a non-finite action"
        slack = ACTION_BOUND_TOLERANCE * (self._high - self._low + 1.0)
        outside = (answer.actions < self._low - slack) | (answer.actions > self._high + slack)
        if np.any(outside):
            bounds = f"[{self._low.tolist()}, {self._high.tolist()}]"
            return f"server sent action {answer.actions[outside][0]!r} outside the bounds {bounds}"
        for name, spread in (("action_std", answer.action_std), ("sigma_cv", answer.sigma_cv)):
            if spread is not None and not np.all(np.isfinite(spread) & (spread >= 0)):
                return f"server sent a {name} that is negative or non-finite"
        if self.config.smooth_gating_weights:
            if answer.weights is None or answer.members is None:
                return "server sent no gating weights or member actions to smooth"
            if not np.all(np.isfinite(answer.weights)) or answer.weights.shape[0] != rows:
                return f"server sent gating weights of shape {answer.weights.shape}"
        return None

    def _smooth(self, answer: BatchActResult) -> np.ndarray:
        """Fold this hour's weights into the EMA (rows: homes) and return the action combined
        with it, clip(Σᵢ w̄ᵢ aᵢ) ``[E, D]``."""
        assert answer.weights is not None and answer.members is not None  # _check_answer
        weights = np.asarray(answer.weights, dtype=np.float64)
        self._smoothed = ema(self._smoothed, weights, self.config.gating_ema_alpha)
        actions = np.array([[m.action for m in row] for row in answer.members], dtype=np.float64)
        combined = np.einsum("en,end->ed", self._smoothed, actions)
        return np.clip(combined, self._low, self._high)

    def _use(self, observations: np.ndarray, answer: BatchActResult) -> list[Decision]:
        """Turn a good answer into decisions, falling back on rows whose diversity is too high."""
        decisions = []
        smoothed = self._smooth(answer) if self.config.smooth_gating_weights else None
        for row in range(len(observations)):
            result = answer.row(row)
            too_diverse = self._diversity_problem(result)
            if too_diverse is not None:
                fallback = self._fall_back(
                    observations[row : row + 1], [FallbackReason.DIVERSITY], too_diverse
                )[0]
                decisions.append(
                    Decision(
                        fallback.action,
                        Source.FALLBACK,
                        FallbackReason.DIVERSITY,
                        result.action_std,
                        result.sigma_cv,
                        too_diverse,
                    )
                )
            else:
                action = np.clip(result.action, self._low, self._high)
                weights = result.weights
                if smoothed is not None and self._smoothed is not None:
                    action, weights = smoothed[row], self._smoothed[row]
                decisions.append(
                    Decision(
                        action,
                        Source.SERVER,
                        None,
                        result.action_std,
                        result.sigma_cv,
                        weights=weights,
                    )
                )
        return decisions

    def _diversity_problem(self, result: ActResult) -> str | None:
        """Why this row's served diversity is too high ("Which diversity" in the module doc)."""
        cfg = self.config
        # The server's figures already hold its planner's share; a rule this controller blends
        # in holds 1 − share of what is applied, deterministically, so it scales them likewise.
        share = 1.0 - (cfg.rule_blend or 0.0)
        action_std = share * float(np.mean(result.action_std))
        if cfg.max_action_std is not None and not action_std <= cfg.max_action_std:
            return f"served D^a {action_std:.4g} above threshold {cfg.max_action_std:.4g}"
        if cfg.max_sigma_cv is not None and result.sigma_cv is not None:
            sigma_cv = share * float(np.mean(result.sigma_cv))
            if not sigma_cv <= cfg.max_sigma_cv:
                return f"served D^σ {sigma_cv:.4g} above threshold {cfg.max_sigma_cv:.4g}"
        return None

    def _fall_back(
        self, observations: np.ndarray, reasons: Sequence[FallbackReason], detail: str
    ) -> list[Decision]:
        actions = self._fallback_actions(observations)
        return [
            Decision(action, Source.FALLBACK, reason, detail=detail)
            for action, reason in zip(actions, reasons, strict=True)
        ]

    def _fallback_actions(self, observations: np.ndarray) -> np.ndarray:
        """The fallback rule's actions `[E, D]`, made finite and clipped."""
        return self._rule_actions(self._fallback, observations)

    def _rule_actions(self, rule: FallbackRule, observations: np.ndarray) -> np.ndarray:
        """A rule's actions `[E, D]`, made finite and clipped: the last line of defence."""
        try:
            raw = np.asarray(rule(observations.astype(np.float32)), dtype=np.float64)
            actions = raw.reshape(len(observations), self.action_dim)
        except Exception:  # a broken rule must not stop the battery controller
            actions = np.zeros((len(observations), self.action_dim))
        # A rule that emits NaN gets "do nothing" (0, clipped into bounds) for that entry.
        actions = np.where(np.isfinite(actions), actions, 0.0)
        return np.clip(actions, self._low, self._high)

    def _count(self, decision: Decision) -> None:
        self.decision_counts[decision.source] += 1
        if decision.reason is not None:
            self.fallback_counts[decision.reason] += 1
        metrics.record_decision(
            decision.source.value, None if decision.reason is None else decision.reason.value
        )


def _as_batch(result: ActResult) -> BatchActResult:
    """A single answer as a one-row batch, so one code path checks and uses both kinds."""
    return BatchActResult(
        actions=result.action[None, :],
        strategy=result.strategy,
        model=result.model,
        action_std=result.action_std[None, :],
        sigma_cv=None if result.sigma_cv is None else result.sigma_cv[None, :],
        weights=None if result.weights is None else result.weights[None, :],
        members=None if result.members is None else (result.members,),
        request_id=result.request_id,
        planner=None if result.planner is None else (result.planner,),
    )


def _single_context(contexts: Contexts | None) -> Context | None:
    """The one row's context of a one-row decision (ValueError: a list of another length)."""
    if contexts is None or isinstance(contexts, Mapping):
        return contexts
    if isinstance(contexts, str | bytes) or not isinstance(contexts, Sequence):
        raise ValueError(f"contexts must be a mapping or a sequence of them, got {type(contexts)}")
    if len(contexts) != 1:
        raise ValueError(f"contexts has {len(contexts)} entries for 1 observation")
    return contexts[0]


def ema(previous: np.ndarray | None, current: np.ndarray, alpha: float) -> np.ndarray:
    """α·current + (1 − α)·previous, rows independent; ``current`` itself when there is no
    ``previous`` of the same shape (a first hour, or another set of homes)."""
    if previous is None or previous.shape != current.shape:
        return np.array(current, dtype=np.float64)
    return alpha * current + (1.0 - alpha) * previous
