"""Tests for clients.controller: fallbacks by reason, bounds, circuit breaker, recovery, metrics."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from clients import metrics
from clients.client import ChorusClient
from clients.controller import (
    BatteryController,
    CircuitBreaker,
    ControllerConfig,
    FallbackReason,
    Source,
)
from clients.retry import RetryPolicy
from clients.sim.baselines import POLICIES
from clients.sim.vec_env import VecBatteryEnv

pytest.register_assert_rewrite("tests.client_fixtures")
from tests.client_fixtures import Reply, ScriptedServer, act_body  # noqa: E402

NO_RETRY = RetryPolicy(max_attempts=1)


class FakeClock:
    """Monotonic time that moves only when a test says so."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture(scope="module")
def observations() -> np.ndarray:
    """Real observations: the first 30 hours of building 6's test split."""
    env = VecBatteryEnv([6], "test")
    rows = [env.reset()[0]]
    for _ in range(29):
        rows.append(env.step(np.zeros(1)).obs[0])
    return np.stack(rows)


_OPEN_CLIENTS: list[ChorusClient] = []


@pytest.fixture(autouse=True)
def _close_clients() -> Iterator[None]:
    yield
    while _OPEN_CLIENTS:
        _OPEN_CLIENTS.pop().close()


def _controller(url: str, clock: FakeClock | None = None, **config: object) -> BatteryController:
    client = ChorusClient(url, retry=NO_RETRY)
    _OPEN_CLIENTS.append(client)
    return BatteryController(
        client,
        ControllerConfig(**config),
        clock=clock or time.monotonic,  # type: ignore[arg-type]
    )


def _rbc(observation: np.ndarray) -> float:
    return float(np.asarray(POLICIES["rbc_tou"](observation[None, :].astype(np.float32)))[0])


def test_uses_the_server_answer(scripted_server: ScriptedServer, observations: np.ndarray) -> None:
    scripted_server.script(Reply(200, act_body([0.25], action_std=0.05, sigma_cv=0.3)))
    controller = _controller(scripted_server.url, strategy="mean")
    decision = controller.decide(observations[0])
    assert decision.source is Source.SERVER and decision.reason is None
    assert decision.action.tolist() == [0.25]
    assert decision.action_std is not None and decision.action_std.tolist() == [0.05]
    assert scripted_server.received[0].body["strategy"] == "mean"
    assert controller.decision_counts == {Source.SERVER: 1}


def test_out_of_bounds_server_action_is_an_invalid_response(
    scripted_server: ScriptedServer, observations: np.ndarray
) -> None:
    scripted_server.script(Reply(200, act_body([1.7])))
    controller = _controller(scripted_server.url, action_low=(-0.5,), action_high=(0.5,))
    decision = controller.decide(observations[0])
    assert (decision.source, decision.reason) == (Source.FALLBACK, "invalid_response")
    assert -0.5 <= decision.action[0] <= 0.5 and "outside the bounds" in decision.detail


def test_action_a_rounding_error_past_the_bound_is_the_bound(
    scripted_server: ScriptedServer, observations: np.ndarray
) -> None:
    scripted_server.script(Reply(200, act_body([1.0000001])))
    decision = _controller(scripted_server.url).decide(observations[0])
    assert decision.source is Source.SERVER and decision.action.tolist() == [1.0]


@pytest.mark.parametrize(
    ("reply", "reason"),
    [
        (Reply(500, {"error": {"code": "internal", "message": "boom"}}), "server_error"),
        (Reply(422, {"error": {"code": "bad_obs", "message": "too short"}}), "client_error"),
        (Reply(200, act_body([float("nan")])), "invalid_response"),
        (Reply(200, act_body([0.1, 0.2])), "invalid_response"),
        (Reply(200, raw=b"{"), "invalid_response"),
        (Reply(200, act_body([0.1]), delay_seconds=1.0), "timeout"),
    ],
)
def test_failures_fall_back_to_rbc_tou_with_the_reason(
    scripted_server: ScriptedServer, observations: np.ndarray, reply: Reply, reason: str
) -> None:
    scripted_server.script(reply)
    # A short deadline only where the reply is late: an error reply must not turn into a timeout
    # on a busy machine (a 422 once took over 0.2 s to arrive in CI).
    deadline_s = 0.2 if reason == "timeout" else 5.0
    controller = _controller(scripted_server.url, deadline_seconds=deadline_s)
    started = time.monotonic()
    decision = controller.decide(observations[12])
    assert time.monotonic() - started < deadline_s + 0.6  # the deadline holds
    assert decision.source is Source.FALLBACK and decision.reason == reason
    assert decision.action.tolist() == [_rbc(observations[12])]
    assert controller.fallback_counts == {FallbackReason(reason): 1}


def test_connection_refused_falls_back(refused_url: str, observations: np.ndarray) -> None:
    decision = _controller(refused_url).decide(observations[3])
    assert decision.reason is FallbackReason.CONNECTION
    assert np.isfinite(decision.action).all()


def test_a_broken_sensor_reading_falls_back_without_a_call(
    scripted_server: ScriptedServer, observations: np.ndarray
) -> None:
    broken = observations[5].copy()
    broken[3] = np.nan
    controller = _controller(scripted_server.url)
    decision = controller.decide(broken)
    assert decision.reason is FallbackReason.BAD_OBSERVATION and np.isfinite(decision.action).all()
    assert scripted_server.received == []


@pytest.mark.parametrize("observation", [np.float64(3.0), np.zeros(5), np.zeros((2, 28))])
def test_a_wrongly_shaped_observation_still_gives_an_action(
    refused_url: str, observation: np.ndarray
) -> None:
    decision = _controller(refused_url).decide(observation)
    assert decision.source is Source.FALLBACK
    assert decision.action.shape == (1,) and np.isfinite(decision.action).all()


def test_diversity_thresholds(scripted_server: ScriptedServer, observations: np.ndarray) -> None:
    scripted_server.script(
        Reply(200, act_body([0.3], action_std=0.4, sigma_cv=0.1)),
        Reply(200, act_body([0.3], action_std=0.1, sigma_cv=0.9)),
        Reply(200, act_body([0.3], action_std=0.1, sigma_cv=0.1)),
    )
    controller = _controller(scripted_server.url, max_action_std=0.2, max_sigma_cv=0.5)
    first, second, third = (controller.decide(observations[i]) for i in range(3))
    assert first.reason is second.reason is FallbackReason.DIVERSITY
    assert "D^a" in first.detail and "D^σ" in second.detail
    assert first.action_std is not None  # the answer's diversity is still reported
    assert third.source is Source.SERVER
    assert controller.fallback_counts[FallbackReason.DIVERSITY] == 2


def test_batch_decisions_check_diversity_per_row(
    scripted_server: ScriptedServer, observations: np.ndarray
) -> None:
    scripted_server.script(
        Reply(
            200,
            {
                "actions": [[0.1], [0.2], [0.3]],
                "strategy": "sigma_weighted",
                "model": {"name": "default", "version": "v1"},
                "diversity": {"action_std": [[0.0], [0.9], [0.0]], "sigma_cv": None},
                "weights": None,
            },
        )
    )
    controller = _controller(scripted_server.url, max_action_std=0.5)
    decisions = controller.decide_batch(observations[:3])
    assert [d.reason for d in decisions] == [None, FallbackReason.DIVERSITY, None]
    assert decisions[0].action.tolist() == [0.1] and decisions[2].action.tolist() == [0.3]
    assert len(scripted_server.received) == 1
    assert scripted_server.received[0].path == "/v1/models/default/act/batch"


def test_circuit_opens_then_recovers_when_the_server_returns(
    scripted_server: ScriptedServer, observations: np.ndarray
) -> None:
    clock = FakeClock()
    down = Reply(503, {"error": {"code": "down", "message": ""}})
    scripted_server.script(down, down, down, down, default=Reply(200, act_body([0.4])))
    controller = _controller(
        scripted_server.url,
        clock,
        failure_threshold=3,
        reprobe_initial_seconds=5.0,
        reprobe_max_seconds=20.0,
    )
    reasons = [controller.decide(observations[i]).reason for i in range(5)]
    assert reasons == [FallbackReason.SERVER_ERROR] * 3 + [FallbackReason.CIRCUIT_OPEN] * 2
    assert len(scripted_server.received) == 3  # no calls while open
    clock.now += 5.0
    assert controller.decide(observations[5]).reason is FallbackReason.SERVER_ERROR  # failed probe
    clock.now += 5.0
    assert controller.decide(observations[6]).reason is FallbackReason.CIRCUIT_OPEN  # now 10 s
    clock.now += 5.0
    recovered = controller.decide(observations[7])
    assert recovered.source is Source.SERVER and recovered.action.tolist() == [0.4]
    assert controller.decide(observations[8]).source is Source.SERVER
    assert len(scripted_server.received) == 6


def test_client_errors_do_not_open_the_circuit(
    scripted_server: ScriptedServer, observations: np.ndarray
) -> None:
    scripted_server.script(default=Reply(404, {"error": {"code": "unknown_model", "message": ""}}))
    controller = _controller(scripted_server.url, failure_threshold=1)
    for i in range(3):
        assert controller.decide(observations[i]).reason is FallbackReason.CLIENT_ERROR
    assert len(scripted_server.received) == 3


def test_breaker_interval_doubles_and_is_capped() -> None:
    clock = FakeClock()
    breaker = CircuitBreaker(1, 1.0, 3.0, clock)
    breaker.record_failure()
    waits = []
    for _ in range(4):
        assert not breaker.allow()
        start = clock.now
        while not breaker.allow():
            clock.now += 0.5
        waits.append(clock.now - start)
        breaker.record_failure()  # the probe fails
    assert waits == [1.0, 2.0, 3.0, 3.0]
    breaker.record_success()
    assert breaker.allow() and not breaker.is_open


def test_fallback_counts_reach_prometheus(refused_url: str, observations: np.ndarray) -> None:
    def value(name: str, labels: dict[str, str]) -> float:
        return metrics.sample_value(name, labels) or 0.0

    before = value("chorus_controller_fallbacks_total", {"reason": "connection"})
    decided = value("chorus_controller_decisions_total", {"source": "fallback"})
    _controller(refused_url).decide(observations[0])
    assert value("chorus_controller_fallbacks_total", {"reason": "connection"}) == before + 1
    assert value("chorus_controller_decisions_total", {"source": "fallback"}) == decided + 1


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    raw=st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=3),
        st.just("not an action"),
    ),
    row=st.integers(min_value=0, max_value=29),
)
def test_action_is_always_finite_and_in_bounds(
    raw: object, row: int, refused_url_module: str, observations: np.ndarray
) -> None:
    """Even a broken fallback rule and an unreachable server give a usable action."""

    def broken_rule(obs: np.ndarray) -> object:
        return raw

    controller = _controller(
        refused_url_module,
        fallback=broken_rule,
        action_low=(-0.8,),
        action_high=(0.6,),
        failure_threshold=1,
        reprobe_initial_seconds=1e6,
        reprobe_max_seconds=1e6,
    )
    action = controller.decide(observations[row]).action
    assert action.shape == (1,) and np.isfinite(action).all()
    assert -0.8 <= action[0] <= 0.6


@pytest.fixture(scope="module")
def refused_url_module() -> str:
    """Module-scoped refused URL (hypothesis examples share it)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    return f"http://127.0.0.1:{port}"


def test_config_refuses_nonsense() -> None:
    with pytest.raises(ValueError, match="deadline"):
        ControllerConfig(deadline_seconds=0)
    with pytest.raises(ValueError, match="bounds"):
        ControllerConfig(action_low=(1.0,), action_high=(0.0,))
    with pytest.raises(ValueError, match="unknown fallback"):
        ControllerConfig(fallback="nope")
    with pytest.raises(ValueError, match="reprobe"):
        ControllerConfig(reprobe_initial_seconds=5.0, reprobe_max_seconds=1.0)
