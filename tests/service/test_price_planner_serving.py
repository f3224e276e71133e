"""A bundle's price planner served through a real uvicorn server (issue #29.3).

The bundle is the embedded ``sdp`` bundle given a price planner (`trainer.price_planner_export`)
with blend 1, so the served action is the plan: on a deterministic chain and a lossless battery the
answers are the hand-solved ones of tests/clients/sim/test_price_planner.py, now asked over HTTP
with the request's ``context``; and on a seeded day-ahead world with negative hours the server
answers what `trainer.evaluation.served_policy` computes in-process, bit for bit.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from bundles.manifest import BatteryProfile
from bundles.planning import DeficitChain, HomeBattery, HomeContext, PlannerFile
from tests import REPO_ROOT
from tests.service_fixtures import named_observation, running_server
from trainer.evaluation import served_policy
from trainer.price_planner_export import add_price_planner

CAPACITY_KWH = 6.4
LOSSLESS = BatteryProfile(capacity_kwh=CAPACITY_KWH, charge_kw=5.0, efficiency=1.0)
EDGES = np.array([0.0])


def flat_chain(deficit_kwh: np.ndarray, quantiles: int = 3) -> DeficitChain:
    """Every hour's next deficit is ``deficit_kwh[h]`` for sure, whatever was observed."""
    table = np.broadcast_to(deficit_kwh[:, None, None], (24, len(EDGES) + 1, quantiles))
    return DeficitChain(np.array(table, dtype=np.float64), EDGES)


def night_and_evening() -> list[float]:
    """0.10 at 0–5, 0.25 by day, an evening from 0.60 at 17:00 falling to 0.40 at 21:00."""
    price = np.full(24, 0.25)
    price[0:6] = 0.10
    price[17:22] = [0.60, 0.55, 0.50, 0.45, 0.40]
    return price.tolist()


def ahead(prices: list[float], hour: int) -> list[float]:
    return [prices[(hour + k) % 24] for k in range(24)]


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("models")
    sdp = REPO_ROOT / "service" / "models" / "sdp"
    deficit = np.ones(24)
    deficit[12] = -2.0  # a noon surplus, for the export case
    add_price_planner(sdp, root / "hand", PlannerFile(flat_chain(deficit), 24), 1.0, LOSSLESS)
    rng = np.random.default_rng(3)
    table = np.sort(rng.normal(0.4, 1.0, (24, 5, 8)), axis=2)
    chain = DeficitChain(table, np.array([-1.0, 0.0, 0.5, 1.5]))
    add_price_planner(sdp, root / "world", PlannerFile(chain), 0.7)
    return root


@pytest.fixture(scope="module")
def client(repo: Path) -> Iterator[httpx.Client]:
    from service.settings import Settings

    with running_server(Settings(model_dir=repo)) as url, httpx.Client(base_url=url) as c:
        yield c


def observation(hour: float, load: float, solar: float, soc: float, price: float = 0.2) -> list:
    return named_observation(
        hour=hour,
        non_shiftable_load=load,
        solar_generation=solar,
        electrical_storage_soc=soc,
        electricity_pricing=price,
    )


def served_kwh(client: httpx.Client, obs: list, context: dict[str, Any], capacity: float) -> float:
    response = client.post("/v1/models/hand/act", json={"observation": obs, "context": context})
    assert response.status_code == 200, response.text
    return float(response.json()["action"][0]) * capacity


def test_cheap_hours_charge_over_http(client: httpx.Client) -> None:
    """At 5:00, 3 kWh stored, a flat 1 kWh deficit: it fills up in the last cheap hour (3.4 kWh),
    and at 18:00 covers exactly that hour's 1 kWh (the hand case of the planner's tests)."""
    price = night_and_evening()
    context = {"import_prices": ahead(price, 5)}
    assert served_kwh(client, observation(5, 1.0, 0.0, 3.0 / CAPACITY_KWH), context, 6.4) == (
        pytest.approx(3.4, abs=1e-5)
    )
    context = {"import_prices": ahead(price, 18)}
    assert served_kwh(client, observation(18, 1.0, 0.0, 3.0 / CAPACITY_KWH), context, 6.4) == (
        pytest.approx(-1.0, abs=1e-5)
    )


def test_an_export_credit_changes_the_answer_over_http(client: httpx.Client) -> None:
    """A 2 kWh noon surplus, import at 0.10: stored without a credit, exported with 0.30 at noon."""
    obs = observation(12, 1.0, 0.0, 0.0)
    flat = [0.10] * 24
    assert served_kwh(client, obs, {"import_prices": flat}, 6.4) == pytest.approx(2.0, abs=1e-5)
    credit = [0.30] + [0.0] * 23
    answer = served_kwh(client, obs, {"import_prices": flat, "export_prices": credit}, 6.4)
    assert answer == 0.0


def test_a_bigger_battery_stores_more_over_http(client: httpx.Client) -> None:
    """At 5:00, empty: the 6.4 kWh battery charges what its 5 kW allow; a 13.5 kWh one with
    8 kW charges more (18 kWh are needed after 6:00 at ≥ 0.25, bought at 0.10 now)."""
    obs = observation(5, 1.0, 0.0, 0.0)
    price = ahead(night_and_evening(), 5)
    small = served_kwh(client, obs, {"import_prices": price}, 6.4)
    big_battery = {"capacity_kwh": 13.5, "charge_kw": 8.0, "efficiency": 1.0}
    big = served_kwh(client, obs, {"import_prices": price, "battery": big_battery}, 13.5)
    assert small == pytest.approx(5.0, abs=1e-5)
    assert big == pytest.approx(8.0, abs=1e-5)


def test_a_carbon_price_moves_the_charge_to_the_clean_hour_over_http(client: httpx.Client) -> None:
    """A flat 0.25 import price, empty at 5:00: nothing to gain, so it idles. With the grid at
    0.1 kg/kWh now and 0.5 after, priced at 1 per kg, a kWh costs 0.35 now and 0.75 later: it
    charges all its 5 kW allow. At λ = 0 the intensity changes nothing."""
    obs = observation(5, 1.0, 0.0, 0.0)
    flat = [0.25] * 24
    assert served_kwh(client, obs, {"import_prices": flat}, 6.4) == 0.0
    carbon = [0.1] + [0.5] * 23
    priced = {"import_prices": flat, "carbon_kg_per_kwh": carbon, "carbon_price_per_kg": 1.0}
    assert served_kwh(client, obs, priced, 6.4) == pytest.approx(5.0, abs=1e-5)
    free = {"import_prices": flat, "carbon_kg_per_kwh": carbon, "carbon_price_per_kg": 0}
    assert served_kwh(client, obs, free, 6.4) == 0.0


def test_the_documented_context_names_the_carbon_fields(client: httpx.Client) -> None:
    """A generated client (strict bodies) can send what the server plans with."""
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    fields = set(schemas["Context"]["properties"])
    assert {"carbon_kg_per_kwh", "carbon_price_per_kg"} <= fields


def test_one_price_is_padded_and_no_context_plans_with_the_observed_price(
    client: httpx.Client,
) -> None:
    """One price given is padded by repeating it: the answer of a request without context, which
    plans with the observed ``electricity_pricing`` repeated."""
    obs = observation(7, 0.5, 0.2, 0.5, price=0.31)
    padded = served_kwh(client, obs, {"import_prices": [0.31]}, 6.4)
    plain = client.post("/v1/models/hand/act", json={"observation": obs})
    assert plain.status_code == 200
    assert float(plain.json()["action"][0]) * 6.4 == padded


BAD_CONTEXTS: list[tuple[Any, str]] = [
    ({}, "context.import_prices is required"),
    ({"import_prices": []}, "context.import_prices must be a non-empty list"),
    ({"import_prices": [0.1] * 73}, "context.import_prices has 73 values; the most is 72"),
    ({"import_prices": [0.1, "x"]}, r"context.import_prices\[1\] must be a number"),
    ({"import_prices": [0.1], "export_prices": [1e300 * 10]}, "export_prices"),
    ({"import_prices": [0.1], "tariff": "flat"}, "unknown field 'tariff'"),
    (
        {"import_prices": [0.1], "battery": {"capacity_kwh": -1.0, "charge_kw": 5.0}},
        "context.battery.capacity_kwh",
    ),
    (
        {
            "import_prices": [0.1],
            "battery": {"capacity_kwh": 6.4, "charge_kw": 5.0, "reserve_soc": 1.0},
        },
        "context.battery.reserve_soc",
    ),
    (
        {
            "import_prices": [0.1],
            "battery": {"capacity_kwh": 6.4, "charge_kw": 5.0, "efficiency": 1.5},
        },
        "context.battery.efficiency",
    ),
    ({"import_prices": [0.1], "battery": {"capacity_kwh": 6.4}}, "context.battery.charge_kw"),
    (
        {"import_prices": [0.1], "battery": {"capacity_kwh": 6.4e6, "charge_kw": 5.0}},
        "context.battery.capacity_kwh: Input should be less than or equal to 1000",
    ),
    (
        {"import_prices": [0.1], "battery": {"capacity_kwh": 6.4, "charge_kw": True}},
        "context.battery.charge_kw",
    ),
    ({"import_prices": [0.1], "battery": None}, "context.battery is null"),
    ({"import_prices": [10**400]}, r"context.import_prices\[0\] = \d+ is not a finite price"),
    (
        {"import_prices": [0.1], "carbon_kg_per_kwh": [0.2]},
        "context.carbon_price_per_kg is required with the other carbon field",
    ),
    (
        {"import_prices": [0.1], "carbon_price_per_kg": 0.1},
        "context.carbon_kg_per_kwh is required with the other carbon field",
    ),
    (
        {"import_prices": [0.1], "carbon_kg_per_kwh": [0.2, -0.1], "carbon_price_per_kg": 0.1},
        r"context.carbon_kg_per_kwh\[1\] = -0.1 is not an intensity in kg per kWh",
    ),
    (
        {"import_prices": [0.1], "carbon_kg_per_kwh": [450.0], "carbon_price_per_kg": 0.1},
        r"context.carbon_kg_per_kwh\[0\] = 450.0 is not an intensity .*g per kWh / 1000",
    ),
    (
        {"import_prices": [0.1], "carbon_kg_per_kwh": [], "carbon_price_per_kg": 0.1},
        "context.carbon_kg_per_kwh must be a non-empty list of numbers",
    ),
    (
        {"import_prices": [0.1], "carbon_kg_per_kwh": [0.2], "carbon_price_per_kg": "0.1"},
        "context.carbon_price_per_kg must be a number",
    ),
    (
        {"import_prices": [0.1], "carbon_kg_per_kwh": [0.2], "carbon_price_per_kg": -1.0},
        "context.carbon_price_per_kg = -1.0 must be a finite price >= 0",
    ),
    (
        {"import_prices": [0.1], "carbon_kg_per_kwh": [0.2], "carbon_price_per_kg": 10**400},
        "context.carbon_price_per_kg = \\d+ must be a finite price >= 0",
    ),
    (
        {"import_prices": [0.1], "carbon_kg_per_kwh": None, "carbon_price_per_kg": 0.1},
        "context.carbon_kg_per_kwh is null",
    ),
    ([{"import_prices": [0.1]}], "context must be an object"),
]


@pytest.mark.parametrize(("context", "message"), BAD_CONTEXTS)
def test_bad_context_is_a_422_naming_the_field(
    client: httpx.Client, context: Any, message: str
) -> None:
    body = {"observation": observation(5, 1.0, 0.0, 0.5), "context": context}
    response = client.post("/v1/models/hand/act", json=body)
    assert response.status_code == 422, response.text
    assert re.search(message, response.json()["error"]["message"])


def test_a_batch_context_of_the_wrong_length_is_refused(client: httpx.Client) -> None:
    obs = observation(5, 1.0, 0.0, 0.5)
    body = {"observations": [obs, obs], "context": [{"import_prices": [0.1]}]}
    response = client.post("/v1/models/hand/act/batch", json=body)
    assert response.status_code == 422
    assert "one per observation (2)" in response.json()["error"]["message"]


def day_ahead(hours: int, seed: int) -> np.ndarray:
    """A seeded day-ahead series: a daily shape, noise, and some negative midday hours."""
    rng = np.random.default_rng(seed)
    clock = np.arange(hours) % 24
    price = 0.22 + 0.10 * np.sin(2 * np.pi * (clock - 14) / 24) + rng.normal(0, 0.06, hours)
    price[(clock >= 11) & (clock <= 14) & (rng.random(hours) < 0.4)] -= 0.3
    return price


def test_a_day_ahead_world_over_http_equals_in_process(client: httpx.Client, repo: Path) -> None:
    """Four homes, 36 hours of a day-ahead tariff with negative hours (known 24–35 h ahead), two
    batteries and two export credits: every step's /act/batch row, each /act, and
    `served_policy` in-process give the same actions, bit for bit."""
    prices = day_ahead(80, seed=11)
    assert (prices < 0).any()
    batteries = [None, HomeBattery(10.0, 5.0, 4.0, 0.1, 0.92), None, HomeBattery(3.3, 1.6)]
    credits = [0.0, 0.05, 0.08, 0.0]
    rng = np.random.default_rng(5)
    step = {"t": 0}

    def contexts(t: int) -> list[HomeContext]:
        known = 24 + (t % 12)
        return [
            HomeContext(
                prices[t : t + known],
                np.full(known, credits[e]) if credits[e] else None,
                batteries[e],
            )
            for e in range(4)
        ]

    def as_json(home: HomeContext) -> dict[str, Any]:
        body: dict[str, Any] = {"import_prices": home.import_prices.tolist()}
        if home.export_prices is not None:
            body["export_prices"] = home.export_prices.tolist()
        if home.battery is not None:
            b = home.battery
            body["battery"] = {
                "capacity_kwh": b.capacity_kwh,
                "charge_kw": b.charge_kw,
                "discharge_kw": b.discharge_kw,
                "reserve_soc": b.reserve_soc,
                "efficiency": b.efficiency,
            }
        return body

    def context_fn(obs: np.ndarray) -> Sequence[HomeContext]:
        return contexts(step["t"])

    _, policy = served_policy(repo / "world", context=context_fn)
    for t in range(36):
        step["t"] = t
        obs = np.array(
            [
                observation((t + 1) % 24 or 24, *rng.uniform([0, 0, 0], [4, 3, 1]), prices[t])
                for _ in range(4)
            ],
            dtype=np.float32,
        )
        local = policy(obs)
        homes = [as_json(h) for h in contexts(t)]
        body = {"observations": obs.tolist(), "context": homes}
        batch = client.post("/v1/models/world/act/batch", json=body)
        assert batch.status_code == 200, batch.text
        served = np.array(batch.json()["actions"])[:, 0]
        np.testing.assert_array_equal(served, local)
        for e in range(4):
            one = client.post(
                "/v1/models/world/act", json={"observation": obs[e].tolist(), "context": homes[e]}
            )
            assert one.json()["action"][0] == served[e]


def test_v2_plans_with_the_defaults_and_reports_the_plan(client: httpx.Client) -> None:
    """The OIP route takes no context: its answer is v1's without context, planner included."""
    obs = observation(5, 1.0, 0.0, 0.5, price=0.1)
    v1 = client.post("/v1/models/hand/act", json={"observation": obs, "members": True}).json()
    tensor = {"name": "observation", "shape": [1, 28], "datatype": "FP32", "data": obs}
    v2 = client.post("/v2/models/hand/infer", json={"inputs": [tensor]})
    assert v2.status_code == 200, v2.text
    outputs = {o["name"]: o["data"] for o in v2.json()["outputs"]}
    assert outputs["action"] == v1["action"]
    assert outputs["planner_action"] == v1["planner"]["action"]
    assert v1["planner"]["blend"] == 1.0
