"""The controller's disagreement fallback reads the served figures (issue #30.2, design §5.3).

A real server serves a bundle whose planner holds β = 0.75 of every action: its members disagree
by D^a_members, the served action by a quarter of that. A threshold between the two must not make
the hour fall back; one below the served figure must. With a rule blended in by the controller
(weight α), the applied action's figures are (1 − α) times the server's.
"""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from clients.client import ChorusClient
from clients.controller import BatteryController, ControllerConfig, FallbackReason, Source
from clients.retry import RetryPolicy
from clients.sim.vec_env import VecBatteryEnv
from service.settings import Settings
from tests.bundles.test_planner import compose_planned
from tests.service_fixtures import running_server

BLEND = 0.75


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    tmp = tmp_path_factory.mktemp("fallback")
    bundle = compose_planned(tmp, blend=BLEND, default_strategy="mean", seed=11)
    with running_server(Settings(model_dir=bundle.parent)) as url:
        yield url


@pytest.fixture(scope="module")
def observation() -> np.ndarray:
    """A real CityLearn observation (the rule blend reads its fields)."""
    return VecBatteryEnv([6], "test").reset()[0]


def _figures(url: str, observation: np.ndarray) -> dict[str, float]:
    body = httpx.post(
        f"{url}/v1/models/planned/act", json={"observation": observation.tolist()}
    ).json()
    return {
        "served_std": body["diversity"]["action_std"][0],
        "member_std": body["member_diversity"]["action_std"][0],
        "served_cv": body["diversity"]["sigma_cv"][0],
        "member_cv": body["member_diversity"]["sigma_cv"][0],
    }


def _decide(url: str, observation: np.ndarray, **config: object) -> tuple[Source, object]:
    with ChorusClient(url, retry=RetryPolicy(max_attempts=1)) as client:
        controller = BatteryController(
            client, ControllerConfig(model="planned", deadline_seconds=5.0, **config)
        )
        decision = controller.decide(observation)
    assert np.all(np.isfinite(decision.action)) and abs(float(decision.action[0])) <= 1.0
    return decision.source, decision.reason


def test_member_spread_the_planner_outweighs_does_not_fall_back(
    server: str, observation: np.ndarray
) -> None:
    f = _figures(server, observation)
    assert f["served_std"] == pytest.approx(0.25 * f["member_std"], rel=1e-3)
    between_std = (f["served_std"] + f["member_std"]) / 2
    between_cv = (f["served_cv"] + f["member_cv"]) / 2
    assert _decide(server, observation, max_action_std=between_std) == (Source.SERVER, None)
    assert _decide(server, observation, max_sigma_cv=between_cv) == (Source.SERVER, None)


def test_served_spread_above_the_threshold_falls_back(server: str, observation: np.ndarray) -> None:
    f = _figures(server, observation)
    assert _decide(server, observation, max_action_std=0.9 * f["served_std"]) == (
        Source.FALLBACK,
        FallbackReason.DIVERSITY,
    )
    assert _decide(server, observation, max_sigma_cv=0.9 * f["served_cv"]) == (
        Source.FALLBACK,
        FallbackReason.DIVERSITY,
    )


def test_a_rule_blended_by_the_controller_scales_the_figures(
    server: str, observation: np.ndarray
) -> None:
    f = _figures(server, observation)
    threshold = 0.6 * f["served_std"]  # above 0.5 × served, below served
    assert _decide(server, observation, max_action_std=threshold) == (
        Source.FALLBACK,
        FallbackReason.DIVERSITY,
    )
    assert _decide(server, observation, max_action_std=threshold, rule_blend=0.5) == (
        Source.SERVER,
        None,
    )


def test_the_detail_names_the_served_figure(server: str, observation: np.ndarray) -> None:
    f = _figures(server, observation)
    with ChorusClient(server, retry=RetryPolicy(max_attempts=1)) as client:
        controller = BatteryController(
            client, ControllerConfig(model="planned", max_action_std=0.5 * f["served_std"])
        )
        decision = controller.decide(observation)
    assert decision.reason is FallbackReason.DIVERSITY and "served D^a" in decision.detail


def test_member_figures_are_not_what_the_answer_serves(server: str) -> None:
    """Sanity of the set-up: the members' spread is four times the served one, not equal."""
    f = _figures(server, VecBatteryEnv([7], "test").reset()[0])
    assert f["member_std"] > 3.9 * f["served_std"] > 0
