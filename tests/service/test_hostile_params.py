"""Strategy parameters out of range, through a real uvicorn server (issue #17, item 4).

Each of these once answered a 500 (OverflowError), a null action or a wrong one; now a bad range is
a 422 naming the parameter, and a huge but finite one gets the action its limit defines.
"""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import numpy as np
import pytest

OBSERVATION = np.random.default_rng(17).standard_normal(28).round(4).tolist()
ACT = "/v1/models/default/act"


@pytest.fixture(scope="module")
def client(server_url: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server_url, timeout=10.0) as http:
        yield http


def _act(client: httpx.Client, strategy: str, params: dict[str, object]) -> httpx.Response:
    return client.post(
        ACT, json={"observation": OBSERVATION, "strategy": strategy, "params": params}
    )


@pytest.mark.parametrize(
    ("strategy", "params", "fragment"),
    [
        ("density", {"radius": 10**400}, "params.radius must be a finite number > 0"),
        ("weighted", {"weights": [10**400, 1, 1, 1]}, "params.weights must be finite"),
        ("majority_direction", {"dimension": 10**400}, "params.dimension must be an integer"),
        ("density", {"radius": 1e-200}, "params.radius must be at least 5.14e-47"),
    ],
)
def test_out_of_range_params_are_a_422_naming_the_parameter(
    client: httpx.Client, strategy: str, params: dict[str, object], fragment: str
) -> None:
    response = _act(client, strategy, params)
    assert response.status_code == 422, response.text
    assert fragment in response.json()["error"]["message"]


def test_huge_radius_answers_the_member_nearest_the_mean(client: httpx.Client) -> None:
    # Every member is everybody's neighbour, so every density ties; the tie rule (paper 001 picks
    # one member) takes the member nearest the mean, never a null or an overflow.
    detail = client.post(
        ACT, json={"observation": OBSERVATION, "strategy": "mean", "members": True}
    ).json()["members"]
    actions = np.array([member["action"] for member in detail], dtype=np.float64)
    nearest = int(np.argmin(np.square(actions - actions.mean(axis=0)).sum(axis=1)))
    response = _act(client, "density", {"radius": 1e300})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["weights"] == [1.0 if i == nearest else 0.0 for i in range(len(detail))]
    assert body["action"] == detail[nearest]["action"]


def test_huge_equal_weights_answer_the_mean(client: httpx.Client) -> None:
    mean = _act(client, "mean", {}).json()
    response = _act(client, "weighted", {"weights": [1e308] * 4})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["weights"] == [0.25] * 4
    assert body["action"] == mean["action"]
    assert body["action"][0] is not None and body["action"][0] != 0.0
