"""Tests for clients.client: request bodies, typed results, errors, retries, timeouts, deadlines."""

from __future__ import annotations

import asyncio
import random
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from clients.client import AsyncChorusClient, ChorusClient
from clients.errors import ChorusError
from clients.retry import RetryPolicy

pytest.register_assert_rewrite("tests.client_fixtures")
from tests.client_fixtures import Drop, Reply, ScriptedServer, act_body  # noqa: E402

FAST_RETRY = RetryPolicy(max_attempts=3, backoff_initial_seconds=0.01, backoff_max_seconds=0.02)


def _client(url: str, **kwargs: object) -> ChorusClient:
    kwargs.setdefault("retry", FAST_RETRY)
    return ChorusClient(url, seed=0, **kwargs)  # type: ignore[arg-type]


def test_act_sends_the_contract_body_and_key_and_parses_the_answer(
    scripted_server: ScriptedServer,
) -> None:
    body = act_body([0.25])
    body["members"] = [{"action": [0.2], "sigma": [0.1]}, {"action": [0.3], "sigma": None}]
    scripted_server.script(Reply(200, body))
    with _client(scripted_server.url, api_key="k3y") as client:
        result = client.act(
            "default", [1.0, 2.5], strategy="density", params={"radius": 0.05}, members=True
        )
    sent = scripted_server.received[0]
    assert (sent.method, sent.path) == ("POST", "/v1/models/default/act")
    assert sent.headers["Authorization"] == "Bearer k3y"
    assert sent.body == {
        "observation": [1.0, 2.5],
        "strategy": "density",
        "params": {"radius": 0.05},
        "members": True,
    }
    assert result.action.tolist() == [0.25]
    assert result.action_std.tolist() == [0.1] and result.sigma_cv is not None
    assert result.model.name == "default" and result.model.version == "v1"
    assert result.weights is not None and result.weights.tolist() == [0.5, 0.5]
    assert result.members is not None and result.members[1].sigma is None


def test_act_accepts_a_named_observation(scripted_server: ScriptedServer) -> None:
    scripted_server.script(Reply(200, act_body([0.0])))
    with _client(scripted_server.url) as client:
        client.act("default", {"hour": 3.0, "month": 1.0})
    assert scripted_server.received[0].body["observation"] == {"hour": 3.0, "month": 1.0}
    assert "strategy" not in scripted_server.received[0].body  # bundle default


def test_float32_observations_travel_exactly(scripted_server: ScriptedServer) -> None:
    obs = np.array([0.1, 1 / 3, 1e-7], dtype=np.float32)
    scripted_server.script(Reply(200, act_body([0.0])))
    with _client(scripted_server.url) as client:
        client.act("default", obs)
    sent = np.asarray(scripted_server.received[0].body["observation"], dtype=np.float32)
    assert np.array_equal(sent, obs)


def test_non_finite_observation_is_refused_before_sending(scripted_server: ScriptedServer) -> None:
    with _client(scripted_server.url) as client, pytest.raises(ValueError, match="index 1"):
        client.act("default", [0.0, float("nan")])
    assert scripted_server.received == []


def test_act_batch_parses_rows(scripted_server: ScriptedServer) -> None:
    scripted_server.script(
        Reply(
            200,
            {
                "actions": [[0.1], [-0.2]],
                "strategy": "mean",
                "model": {"name": "m", "version": "2"},
                "diversity": {"action_std": [[0.01], [0.02]], "sigma_cv": None},
                "weights": None,
            },
        )
    )
    with _client(scripted_server.url) as client:
        result = client.act_batch("m", np.zeros((2, 3)), strategy="mean")
    assert scripted_server.received[0].body["observations"] == [[0.0] * 3] * 2
    assert len(result) == 2 and result.actions.shape == (2, 1)
    assert result.row(1).action.tolist() == [-0.2] and result.row(1).sigma_cv is None


def test_models_and_model(scripted_server: ScriptedServer) -> None:
    manifest = {
        "name": "default",
        "version": "v1",
        "observation": {"names": ["month", "hour"], "units": ["", "h"]},
        "action": {"names": ["electrical_storage"], "low": [-1.0], "high": [1.0]},
        "members": [{"algorithm": "sac", "seed": s, "stochastic": True} for s in range(4)],
        "default_strategy": "sigma_weighted",
    }
    scripted_server.script(
        Reply(200, {"models": [{"name": "default", "version": "v1"}]}),
        Reply(200, {"manifest": manifest, "strategies": ["sigma_weighted", "mean"]}),
    )
    with _client(scripted_server.url) as client:
        (summary,) = client.models()
        info = client.model("default")
    assert (summary.name, summary.version) == ("default", "v1")
    assert info.members == 4 and info.observation_names == ("month", "hour")
    assert info.action_low.tolist() == [-1.0] and info.strategies == ("sigma_weighted", "mean")


def test_infer_speaks_open_inference_protocol_as_json(scripted_server: ScriptedServer) -> None:
    scripted_server.script(
        Reply(
            200,
            {
                "model_name": "default",
                "model_version": "v1",
                "outputs": [
                    {"name": "action", "shape": [2, 1], "datatype": "FP32", "data": [0.5, -0.5]},
                    {"name": "action_std", "shape": [2, 1], "datatype": "FP32", "data": [0, 0]},
                ],
            },
        )
    )
    with _client(scripted_server.url) as client:
        result = client.infer("default", [[1.0, 2.0], [3.0, 4.0]], strategy="mean", binary=False)
    sent = scripted_server.received[0]
    assert sent.path == "/v2/models/default/infer"
    assert sent.body == {
        "inputs": [
            {"name": "observation", "shape": [2, 2], "datatype": "FP32", "data": [1, 2, 3, 4]}
        ],
        "parameters": {"strategy": "mean"},
    }
    assert result.action.tolist() == [[0.5], [-0.5]] and result.sigma_cv is None


def test_client_error_carries_status_code_and_message_and_is_not_retried(
    scripted_server: ScriptedServer,
) -> None:
    scripted_server.script(
        Reply(422, {"error": {"code": "unknown_strategy", "message": "no strategy 'x'"}})
    )
    with _client(scripted_server.url) as client, pytest.raises(ChorusError) as info:
        client.act("default", [0.0], strategy="x")
    assert (info.value.status, info.value.code) == (422, "unknown_strategy")
    assert "no strategy 'x'" in str(info.value)
    assert len(scripted_server.received) == 1


def test_error_body_that_is_not_json_still_gives_a_clear_error(
    scripted_server: ScriptedServer,
) -> None:
    scripted_server.script(Reply(500, raw=b"upstream exploded"))
    with _client(scripted_server.url) as client, pytest.raises(ChorusError) as info:
        client.act("default", [0.0])
    assert (info.value.status, info.value.code) == (500, "http_500")
    assert info.value.message == "upstream exploded" and info.value.is_server_error
    assert len(scripted_server.received) == 1  # 500 is not a "try again later" status


def test_503_is_retried_then_succeeds(scripted_server: ScriptedServer) -> None:
    scripted_server.script(
        Reply(503, {"error": {"code": "not_ready", "message": "loading"}}),
        Reply(200, act_body([0.5])),
    )
    with _client(scripted_server.url) as client:
        assert client.act("default", [0.0]).action.tolist() == [0.5]
    assert len(scripted_server.received) == 2


def test_retries_are_bounded(scripted_server: ScriptedServer) -> None:
    scripted_server.script(default=Reply(503, {"error": {"code": "busy", "message": ""}}))
    with _client(scripted_server.url) as client, pytest.raises(ChorusError) as info:
        client.act("default", [0.0])
    assert info.value.status == 503
    assert len(scripted_server.received) == FAST_RETRY.max_attempts


def test_read_timeout_is_reported_and_retried_for_idempotent_calls(
    scripted_server: ScriptedServer,
) -> None:
    scripted_server.script(
        Reply(200, act_body([0.1]), delay_seconds=1.0), Reply(200, act_body([0.2]))
    )
    with _client(scripted_server.url, read_timeout_seconds=0.2) as client:
        assert client.act("default", [0.0]).action.tolist() == [0.2]
    assert len(scripted_server.received) == 2


def test_dropped_connection_is_retried_for_act_but_not_for_reload(
    scripted_server: ScriptedServer,
) -> None:
    scripted_server.script(Drop(), Reply(200, act_body([0.3])))
    with _client(scripted_server.url) as client:
        assert client.act("default", [0.0]).action.tolist() == [0.3]
        assert len(scripted_server.received) == 2
        scripted_server.script(Drop(), Reply(200, {"status": "reloaded"}))
        with pytest.raises(ChorusError) as info:
            client.reload("default", admin_key="admin")
    assert info.value.is_transport_error and info.value.code == "connection_error"
    assert len(scripted_server.received) == 1
    assert scripted_server.received[0].headers["Authorization"] == "Bearer admin"


def test_connection_refused_is_a_transport_error(refused_url: str) -> None:
    with _client(refused_url) as client, pytest.raises(ChorusError) as info:
        client.act("default", [0.0])
    assert info.value.status is None and info.value.code == "connection_error"


def test_deadline_bounds_the_whole_call(scripted_server: ScriptedServer) -> None:
    scripted_server.script(default=Reply(200, act_body([0.0]), delay_seconds=2.0))
    with _client(scripted_server.url, read_timeout_seconds=5.0) as client:
        started = time.monotonic()
        with pytest.raises(ChorusError) as info:
            client.act("default", [0.0], deadline_seconds=0.3)
        elapsed = time.monotonic() - started
    assert info.value.code == "timeout"
    assert elapsed < 1.0


def test_malformed_success_is_invalid_response(scripted_server: ScriptedServer) -> None:
    scripted_server.script(Reply(200, {"unexpected": True}), Reply(200, raw=b"not json"))
    with _client(scripted_server.url) as client:
        for _ in range(2):
            with pytest.raises(ChorusError) as info:
                client.act("default", [0.0])
            assert (info.value.status, info.value.code) == (200, "invalid_response")


def test_ready(scripted_server: ScriptedServer, refused_url: str) -> None:
    scripted_server.script(Reply(200, {"status": "ready"}), Reply(503, {"status": "loading"}))
    with _client(scripted_server.url) as client:
        assert client.ready() is True
        assert client.ready() is False
    assert scripted_server.received[0].path == "/readyz"
    with _client(refused_url) as client:
        assert client.ready() is False


def test_async_client_retries_and_parses(scripted_server: ScriptedServer) -> None:
    scripted_server.script(
        Reply(502, {"error": {"code": "bad_gateway", "message": ""}}), Reply(200, act_body([0.7]))
    )

    async def go() -> list[float]:
        async with AsyncChorusClient(scripted_server.url, retry=FAST_RETRY, seed=0) as client:
            return (await client.act("default", [0.0])).action.tolist()

    assert asyncio.run(go()) == [0.7]
    assert len(scripted_server.received) == 2


def test_async_client_error(scripted_server: ScriptedServer) -> None:
    scripted_server.script(Reply(404, {"error": {"code": "unknown_model", "message": "nope"}}))

    async def go() -> None:
        async with AsyncChorusClient(scripted_server.url, retry=FAST_RETRY) as client:
            await client.model("nope")

    with pytest.raises(ChorusError) as info:
        asyncio.run(go())
    assert (info.value.status, info.value.code) == (404, "unknown_model")


@given(
    attempt=st.integers(min_value=0, max_value=40),
    initial=st.floats(min_value=0.0, max_value=1.0),
    extra=st.floats(min_value=0.0, max_value=10.0),
    seed=st.integers(min_value=0, max_value=2**16),
)
def test_backoff_is_jittered_exponential_and_capped(
    attempt: int, initial: float, extra: float, seed: int
) -> None:
    policy = RetryPolicy(backoff_initial_seconds=initial, backoff_max_seconds=initial + extra)
    delay = policy.backoff_seconds(attempt, random.Random(seed))
    assert 0.0 <= delay <= min(initial + extra, initial * 2.0**attempt)


def test_retry_policy_refuses_nonsense() -> None:
    with pytest.raises(ValueError, match="max_attempts"):
        RetryPolicy(max_attempts=0)
    with pytest.raises(ValueError, match="backoff"):
        RetryPolicy(backoff_initial_seconds=2.0, backoff_max_seconds=1.0)
