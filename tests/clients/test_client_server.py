"""The client against a real Chorus server (uvicorn on 127.0.0.1): typed round trips, request ids,
the typed errors, environment defaults, and the OIP binary tensor extension (issue #15)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pydantic import SecretStr

from clients import AsyncChorusClient, BatteryController, ChorusClient
from clients.errors import (
    AuthError,
    BadRequestError,
    ChorusError,
    ChorusTimeoutError,
    NotFoundError,
    UnavailableError,
)
from clients.results import ActResult, BatchActResult, InferResult, ModelInfo
from clients.retry import NO_RETRY

pytest.register_assert_rewrite("tests.client_fixtures", "tests.service_fixtures")
from tests.client_fixtures import Reply, ScriptedServer  # noqa: E402
from tests.service_fixtures import running_server  # noqa: E402

API_KEY = "client-test-key"
OBS_DIM = 28


@pytest.fixture(scope="module")
def keyed_url(model_repo: Path) -> Iterator[str]:
    """A real server over the test repository that requires `API_KEY`."""
    from service.settings import Settings

    settings = Settings(model_dir=model_repo, api_keys=(SecretStr(API_KEY),))
    with running_server(settings) as url:
        yield url


def _observations(rows: int) -> np.ndarray:
    return np.random.default_rng(7).uniform(-1.0, 1.0, (rows, OBS_DIM)).astype(np.float32)


def test_the_public_names_come_from_the_package() -> None:
    assert ChorusClient.__module__ == "clients.client"
    assert AsyncChorusClient.__module__ == "clients.client"
    assert BatteryController.__module__ == "clients.controller"


def test_client_from_the_environment_only(keyed_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CHORUS_URL", keyed_url)
    monkeypatch.setenv("CHORUS_API_KEY", API_KEY)
    with ChorusClient() as client:
        assert client.base_url == keyed_url
        (summary, *_) = client.models()
    assert summary.name in {"default", "det", "gated"}


def test_no_url_anywhere_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CHORUS_URL", raising=False)
    with pytest.raises(ValueError, match="CHORUS_URL"):
        ChorusClient()


def test_typed_round_trip_with_request_ids(keyed_url: str) -> None:
    obs = _observations(3)
    with ChorusClient(keyed_url, api_key=API_KEY) as client:
        info = client.model("default")
        single = client.act("default", obs[0], strategy="mean")
        batch = client.act_batch("default", obs, strategy="mean")
    assert isinstance(info, ModelInfo) and info.action_low.tolist() == [-1.0]
    assert isinstance(single, ActResult) and isinstance(batch, BatchActResult)
    assert single.action.shape == (1,) and batch.actions.shape == (3, 1)
    assert single.action_std.shape == (1,) and single.sigma_cv is not None
    np.testing.assert_array_equal(batch.row(0).action, single.action)  # §5.6: same bytes
    ids = [info.request_id, single.request_id, batch.request_id]
    assert all(isinstance(i, str) and len(i) == 32 for i in ids) and len(set(ids)) == 3


def test_binary_infer_equals_json_infer_and_act_batch(keyed_url: str) -> None:
    obs = _observations(5)
    with ChorusClient(keyed_url, api_key=API_KEY) as client:
        binary = client.infer("default", obs, strategy="mean")
        as_json = client.infer("default", obs, strategy="mean", binary=False)
        batch = client.act_batch("default", obs, strategy="mean")
    assert isinstance(binary, InferResult) and binary.action.shape == (5, 1)
    assert binary.request_id is not None and binary.sigma_cv is not None
    # Binary carries the float32 values themselves; JSON carries them rounded to decimals.
    np.testing.assert_allclose(batch.actions, binary.action, rtol=0, atol=1e-6)
    np.testing.assert_allclose(as_json.action, binary.action, rtol=0, atol=1e-6)
    assert binary.action_std is not None and as_json.action_std is not None
    np.testing.assert_allclose(as_json.action_std, binary.action_std, rtol=0, atol=1e-6)


def test_binary_infer_sends_the_extension_layout(scripted_server: ScriptedServer) -> None:
    obs = np.array([[0.5, -2.0], [1.0 / 3.0, 4.0]], dtype=np.float32)
    action = np.array([[0.25], [-0.75]], dtype="<f4")
    header = (
        b'{"model_name":"m","model_version":"1","outputs":[{"name":"action","shape":[2,1],'
        b'"datatype":"FP32","parameters":{"binary_data_size":8}}]}'
    )
    scripted_server.script(
        Reply(
            200,
            raw=header + action.tobytes(),
            headers={"Inference-Header-Content-Length": str(len(header))},
        )
    )
    with ChorusClient(scripted_server.url) as client:
        result = client.infer("m", obs, strategy="mean")
    sent = scripted_server.received[0]
    length = int(sent.headers["Inference-Header-Content-Length"])
    assert sent.headers["Content-Type"] == "application/octet-stream"
    assert np.array_equal(np.frombuffer(sent.raw[length:], dtype="<f4").reshape(2, 2), obs)
    assert b'"binary_data_size":16' in sent.raw[:length]
    assert b'"binary_data_output":true' in sent.raw[:length]
    np.testing.assert_array_equal(result.action, action)


@pytest.mark.parametrize(
    ("key", "model", "obs_dim", "strategy", "error", "status"),
    [
        ("", "default", OBS_DIM, None, AuthError, 401),
        ("wrong-key", "default", OBS_DIM, None, AuthError, 401),
        (API_KEY, "no_such_model", OBS_DIM, None, NotFoundError, 404),
        (API_KEY, "default", 3, None, BadRequestError, 422),
        (API_KEY, "default", OBS_DIM, "nope", BadRequestError, 422),
    ],
    ids=["no_key", "wrong_key", "unknown_model", "short_observation", "unknown_strategy"],
)
def test_server_refusals_are_typed_and_carry_the_request_id(
    keyed_url: str,
    key: str,
    model: str,
    obs_dim: int,
    strategy: str | None,
    error: type[ChorusError],
    status: int,
) -> None:
    client = ChorusClient(keyed_url, api_key=key, retry=NO_RETRY)
    with client, pytest.raises(ChorusError) as info:
        client.act(model, [0.0] * obs_dim, strategy=strategy)
    assert type(info.value) is error and info.value.status == status
    assert info.value.request_id and len(info.value.request_id) == 32
    assert info.value.request_id in str(info.value)


def test_unavailable_and_timeout_are_typed_with_request_ids(
    scripted_server: ScriptedServer, refused_url: str
) -> None:
    client = ChorusClient(refused_url, retry=NO_RETRY)
    with client, pytest.raises(UnavailableError) as refused:
        client.act("default", [0.0])
    assert refused.value.status is None and refused.value.request_id
    scripted_server.script(
        Reply(503, {"error": {"code": "model_not_ready", "message": "loading"}}),
        Reply(200, {}, delay_seconds=1.0),
    )
    with ChorusClient(scripted_server.url, retry=NO_RETRY, read_timeout_seconds=0.2) as client:
        with pytest.raises(UnavailableError) as busy:
            client.act("default", [0.0])
        with pytest.raises(ChorusTimeoutError) as late:
            client.act("default", [0.0])
    assert busy.value.status == 503 and busy.value.code == "model_not_ready"
    sent_ids = [r.headers["x-request-id"] for r in scripted_server.received]
    assert [busy.value.request_id, late.value.request_id] == sent_ids


def test_retry_after_is_a_floor_on_the_backoff(scripted_server: ScriptedServer) -> None:

    busy = Reply(503, {"error": {"code": "busy", "message": ""}}, headers={"Retry-After": "0.4"})
    scripted_server.script(busy, Reply(200, {"models": []}))
    with ChorusClient(scripted_server.url, seed=0) as client:
        started = time.monotonic()
        assert client.models() == ()
        elapsed = time.monotonic() - started
    assert elapsed >= 0.4 and len(scripted_server.received) == 2


def test_a_long_retry_after_ends_the_call_at_once(scripted_server: ScriptedServer) -> None:
    busy = Reply(
        429, {"error": {"code": "slow_down", "message": ""}}, headers={"Retry-After": "60"}
    )
    scripted_server.script(busy, Reply(200, {"models": []}))
    with ChorusClient(scripted_server.url) as client, pytest.raises(UnavailableError) as info:
        client.models()
    assert info.value.retry_after_seconds == 60.0 and len(scripted_server.received) == 1


def test_every_call_takes_a_deadline(scripted_server: ScriptedServer) -> None:

    scripted_server.script(default=Reply(200, {"models": []}, delay_seconds=2.0))
    with ChorusClient(scripted_server.url, read_timeout_seconds=5.0) as client:
        started = time.monotonic()
        with pytest.raises(ChorusTimeoutError):
            client.models(deadline_seconds=0.3)
        with pytest.raises(ChorusTimeoutError):
            client.model("default", deadline_seconds=0.3)
        assert time.monotonic() - started < 1.5


def test_async_client_round_trip(keyed_url: str) -> None:
    async def main() -> tuple[ActResult, InferResult]:
        async with AsyncChorusClient(keyed_url, api_key=API_KEY) as client:
            return (
                await client.act("default", _observations(1)[0], strategy="mean"),
                await client.infer("default", _observations(1), strategy="mean"),
            )

    act, infer = asyncio.run(main())
    np.testing.assert_allclose(act.action, infer.action[0], rtol=0, atol=1e-6)
    assert act.request_id and infer.request_id and act.request_id != infer.request_id
