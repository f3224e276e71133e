"""The client and the controller send a home's ``context`` (issue #29, item 2).

The wire codec is checked on its own (what goes in the body, what it refuses before sending);
then a real uvicorn server of the embedded ``home`` bundle answers the sync and async clients and
the controller with the plan for the context they sent, the plan `served_policy` makes in-process
with the same context, bit for bit; without a server the controller's fallback ignores the context
and stays finite and in bounds.
"""

from __future__ import annotations

import asyncio
import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bundles.planning import HomeBattery, HomeContext
from clients.client import AsyncChorusClient, ChorusClient
from clients.controller import BatteryController, ControllerConfig, FallbackReason, Source
from clients.retry import NO_RETRY
from clients.wire import act_request, batch_request
from tests import REPO_ROOT
from tests.service_fixtures import free_port, named_observation, running_server
from trainer.evaluation import served_policy

pytestmark = pytest.mark.integration  # a real uvicorn server

HOME = REPO_ROOT / "service" / "models" / "home"
EVENING = [0.10] * 6 + [0.25] * 11 + [0.60, 0.55, 0.50, 0.45, 0.40] + [0.25] * 2
"""24 import prices from midnight: cheap nights, a dear evening."""


def observation(hour: float, load: float, solar: float, soc: float) -> list[float]:
    return named_observation(
        hour=hour, non_shiftable_load=load, solar_generation=solar, electrical_storage_soc=soc
    )


def from_hour(prices: list[float], hour: int) -> list[float]:
    return [prices[(hour + k) % 24] for k in range(48)]


def body(request: Any) -> dict[str, Any]:
    return dict(json.loads(request.content))


def test_the_context_goes_in_the_body_as_json_numbers() -> None:
    context = {
        "import_prices": np.array([0.1, 0.2], dtype=np.float32),
        "export_prices": (0.05,),
        "battery": {"capacity_kwh": np.float64(10.0), "charge_kw": 5, "discharge_kw": None},
    }
    sent = body(act_request("home", [0.0] * 28, None, None, False, context))["context"]
    assert sent == {
        "import_prices": [float(np.float32(0.1)), float(np.float32(0.2))],
        "export_prices": [0.05],
        "battery": {"capacity_kwh": 10.0, "charge_kw": 5, "discharge_kw": None},
    }
    assert "context" not in body(act_request("home", [0.0] * 28, None, None, False))


def test_a_batch_sends_one_context_for_all_or_one_per_row() -> None:
    rows = [[0.0] * 28, [1.0] * 28]
    one = {"import_prices": [0.3]}
    assert body(batch_request("home", rows, None, None, False, one))["context"] == one
    each = [{"import_prices": [0.1]}, {"import_prices": [0.2]}]
    assert body(batch_request("home", rows, None, None, False, each))["context"] == each


@pytest.mark.parametrize(
    ("contexts", "message"),
    [
        ({"import_prices": [0.1, float("nan")]}, r"context\.import_prices has a non-finite"),
        ({"import_prices": [0.1], "battery": {"capacity_kwh": float("inf")}}, "capacity_kwh"),
        ([{"import_prices": [0.1]}], "contexts has 1 entries for 2 observations"),
        ("cheap", "contexts must be a mapping"),
        ([{"import_prices": [0.1]}, 3], r"contexts\[1\] must be a mapping"),
    ],
)
def test_what_json_cannot_carry_is_refused_before_sending(contexts: Any, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        batch_request("home", [[0.0] * 28, [1.0] * 28], None, None, False, contexts)


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    from service.settings import Settings

    root = tmp_path_factory.mktemp("models")
    shutil.copytree(HOME, root / "home")
    with running_server(Settings(model_dir=root)) as base:
        yield base


def in_process(rows: list[list[float]], homes: list[HomeContext]) -> np.ndarray:
    _, policy = served_policy(HOME, context=lambda obs: homes)
    return policy(np.array(rows, dtype=np.float32))


def test_the_served_action_is_the_plan_for_the_context_sent(url: str) -> None:
    """A 6 kWh home at 05:00, the last cheap hour, with an empty battery: on the evening tariff it
    charges, on a flat price it does not; the answer is the in-process plan, bit for bit."""
    obs = observation(5, 0.5, 0.0, 0.0)
    battery = {"capacity_kwh": 6.0, "charge_kw": 3.0}
    dear = {"import_prices": from_hour(EVENING, 5), "battery": battery}
    flat = {"import_prices": [0.3], "battery": battery}
    with ChorusClient(url, retry=NO_RETRY) as client:
        planned = client.act("home", obs, context=dear, members=True)
        unplanned = client.act("home", obs, context=flat)
    home_battery = HomeBattery(6.0, 3.0)
    assert planned.action[0] > 0.1 and unplanned.action[0] == 0.0
    assert planned.planner is not None and planned.planner.blend == 1.0
    assert planned.planner.action[0] == planned.action[0]
    expected = in_process([obs], [HomeContext(np.array(dear["import_prices"]), None, home_battery)])
    assert planned.action[0] == expected[0]


def test_async_batch_rows_are_the_single_answers(url: str) -> None:
    rows = [observation(h, 1.0, 0.2 * h, 0.5) for h in (1, 6, 17)]
    contexts = [
        {"import_prices": from_hour(EVENING, h % 24), "export_prices": [0.08]} for h in (1, 6, 17)
    ]

    async def ask() -> np.ndarray:
        async with AsyncChorusClient(url, retry=NO_RETRY) as client:
            answer = await client.act_batch("home", rows, contexts=contexts, members=True)
            assert answer.planner is not None and len(answer.planner) == 3
            singles = [
                await client.act("home", r, context=c) for r, c in zip(rows, contexts, strict=True)
            ]
        np.testing.assert_array_equal(answer.actions[:, 0], [s.action[0] for s in singles])
        return answer.actions[:, 0]

    served = asyncio.run(ask())
    homes = [
        HomeContext(np.array(c["import_prices"]), np.array(c["export_prices"]), None)
        for c in contexts
    ]
    np.testing.assert_array_equal(served, in_process(rows, homes))


def test_the_controller_sends_the_context(url: str) -> None:
    rows = [observation(5, 0.5, 0.0, 0.0), observation(5, 0.5, 0.0, 0.0)]
    dear = {"import_prices": from_hour(EVENING, 5)}
    flat = {"import_prices": [0.3]}
    config = ControllerConfig(model="home", deadline_seconds=5.0)
    with ChorusClient(url, retry=NO_RETRY) as client:
        controller = BatteryController(client, config)
        one = controller.decide(rows[0], dear)  # the 6.4 kWh default battery
        both = controller.decide_batch(np.array(rows), [dear, flat])
        same = controller.decide_batch(np.array(rows), dear)
        refused = controller.decide(rows[0], {"import_prices": [0.3], "tariff": "flat"})
    assert one.source is Source.SERVER and one.action[0] > 0.1
    assert [d.action[0] for d in both] == [one.action[0], 0.0]
    assert [d.action[0] for d in same] == [one.action[0]] * 2
    assert refused.source is Source.FALLBACK and refused.reason is FallbackReason.CLIENT_ERROR
    assert "tariff" in refused.detail


def test_without_a_server_the_fallback_ignores_the_context() -> None:
    obs = observation(18, 2.0, 0.0, 0.8)
    config = ControllerConfig(model="home", deadline_seconds=0.5)
    with ChorusClient(f"http://127.0.0.1:{free_port()}", retry=NO_RETRY) as client:
        controller = BatteryController(client, config)
        with_context = controller.decide(obs, {"import_prices": from_hour(EVENING, 18)})
        without = controller.decide(obs)
        bad = controller.decide(obs, {"import_prices": [float("nan")]})
    assert with_context.source is Source.FALLBACK
    assert with_context.reason is FallbackReason.CONNECTION
    assert with_context.action[0] == without.action[0]
    assert np.isfinite(with_context.action).all() and -1.0 <= with_context.action[0] <= 1.0
    assert bad.reason is FallbackReason.BAD_OBSERVATION and bad.action[0] == without.action[0]


def test_a_context_list_of_the_wrong_length_falls_back_unsent(tmp_path: Path) -> None:
    config = ControllerConfig(model="home", deadline_seconds=0.5)
    with ChorusClient(f"http://127.0.0.1:{free_port()}", retry=NO_RETRY) as client:
        controller = BatteryController(client, config)
        decision = controller.decide_batch(
            np.array([observation(1, 0.5, 0.0, 0.0)]), [{"import_prices": [0.1]}] * 2
        )[0]
    assert decision.reason is FallbackReason.BAD_OBSERVATION
    assert "2 entries for 1 observation" in decision.detail
