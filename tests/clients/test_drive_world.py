"""`chorus drive --world`: a served bundle with a price planner driven over HTTP in a world other
than 2022's equals the bundle in-process, bit for bit (issue #29, item 4)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import astuple

import numpy as np
import pytest

from clients.controller import ControllerConfig
from clients.drive import DriveConfig, drive
from clients.sim.costs import world_score
from clients.sim.worlds import world
from tests.clients.home.test_home_worlds_mqtt import in_process
from tests.service_fixtures import serving_embedded

pytestmark = pytest.mark.integration

WORLD = "tou_twopeak_fit_6.4kwh"
"""A winter-style two-peak time of use with a feed-in rate: neither 2022's tariff nor one of the
MQTT test's worlds."""
MONTH_H = 744


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with serving_embedded(tmp_path_factory, "home") as base:
        yield base


@pytest.mark.slow  # a month over HTTP and in-process, ~1 min
def test_a_month_in_a_world_over_http_equals_in_process(url: str) -> None:
    the_world = world(WORLD)
    config = DriveConfig(
        url=url,
        buildings=(9,),
        hours=MONTH_H,
        batch=True,
        controller=ControllerConfig(model="home", deadline_seconds=10.0),
        world=the_world,
    )
    result = drive(config)
    actions, env = in_process(the_world, 9, MONTH_H)
    assert result.buildings[0].fallbacks == 0
    np.testing.assert_array_equal(result.trajectory.action[:, 0], actions)
    local, row = env.costs(), result.buildings[0]
    served = (row.price_cost, row.emission_cost, row.noop_price_cost, row.noop_emission_cost)
    assert served == tuple(float(c[0]) for c in astuple(local))
    assert result.score == world_score(local, emissions=False) < 1.0


def test_the_cli_drives_a_world_and_refuses_an_unknown_one(
    url: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from chorus.cli import main

    assert main(["drive", "--url", url, "--model", "home", "--world", WORLD,
                 "--buildings", "9", "--hours", "24", "--json"]) == 0  # fmt: skip
    rows = json.loads(capsys.readouterr().out)
    _, env = in_process(world(WORLD), 9, 24)
    assert rows[0]["fallbacks"] == 0
    assert rows[0]["score"] == float(env.costs().price_cost[0] / env.costs().noop_price_cost[0])
    assert main(["drive", "--url", url, "--world", "atlantis", "--hours", "1"]) == 2
    error = capsys.readouterr().err
    assert "unknown world 'atlantis'" in error and error.count("\n") == 1
