"""Diversity of the served action (design §5.3, issue #30.2): the planner's share included.

The pure figures on hand-computed vectors at planner weight β = 0, 0.5 and 1; then a composed
bundle with a planner (β = 0.75): the runtime's served and members' figures, the v1 answer's
``diversity`` / ``member_diversity``, the v2 ``member_*`` outputs and the Prometheus series.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from bundles.aggregation import Diversity, diversity, served_diversity
from service.runtime import EnsembleRuntime
from service.settings import Settings
from tests.bundles.test_planner import compose_planned
from tests.service_fixtures import build_test_bundle, running_server

# Two members, one action dimension: a = (0.1, 0.5) → ā = 0.3, D^a = 0.2;
# σ = (0.1, 0.3) → σ̄ = 0.2, std 0.1, D^σ = 0.5.
ACTIONS = np.array([[[0.1], [0.5]]])
SIGMA = np.array([[[0.1], [0.3]]])
PLANNER = -0.4


@pytest.mark.parametrize(
    ("blend", "action_std", "sigma_cv"),
    [(0.0, 0.2, 0.5), (0.5, 0.1, 0.25), (1.0, 0.0, 0.0)],
)
def test_served_figures_by_hand(blend: float, action_std: float, sigma_cv: float) -> None:
    members = diversity(ACTIONS, SIGMA)
    np.testing.assert_allclose(members.action_std, [[0.2]], atol=1e-15)
    np.testing.assert_allclose(members.sigma_cv, [[0.5]], atol=1e-15)
    served = served_diversity(members, blend)
    np.testing.assert_allclose(served.action_std, [[action_std]], atol=1e-15)
    np.testing.assert_allclose(served.sigma_cv, [[sigma_cv]], atol=1e-15)


@pytest.mark.parametrize("blend", [0.0, 0.5, 1.0])
def test_served_d_a_is_eq_5_over_the_actions_each_member_would_have_served(blend: float) -> None:
    # β = 0.5: member i would serve 0.5·aᵢ + 0.5·(−0.4) = (−0.15, 0.05): std 0.1.
    served_members = (1 - blend) * ACTIONS + blend * PLANNER
    by_definition = diversity(served_members, None).action_std
    served = served_diversity(diversity(ACTIONS, SIGMA), blend).action_std
    np.testing.assert_allclose(served, by_definition, atol=1e-15)


def test_several_dimensions_and_deterministic_members() -> None:
    # D = 2: dimension 0 as above (D^a 0.2), dimension 1 a = (−1, 1) → D^a 1.
    actions = np.array([[[0.1, -1.0], [0.5, 1.0]]])
    served = served_diversity(diversity(actions, None), 0.5)
    np.testing.assert_allclose(served.action_std, [[0.1, 0.5]], atol=1e-15)
    assert served.sigma_cv is None


@pytest.mark.parametrize("blend", [-0.1, 1.1, float("nan")])
def test_a_blend_outside_zero_one_is_refused(blend: float) -> None:
    with pytest.raises(ValueError, match="planner blend"):
        served_diversity(Diversity(np.zeros((1, 1)), None), blend)


# --- a bundle with a planner -------------------------------------------------------------------

BLEND = 0.75


@pytest.fixture(scope="module")
def planned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return compose_planned(tmp_path_factory.mktemp("served"), blend=BLEND)


def _observations(rows: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((rows, 28)).astype(np.float32)


def test_runtime_reports_served_and_member_figures(planned: Path) -> None:
    runtime = EnsembleRuntime(planned)
    runtime.load()
    obs = _observations(6)
    outputs = runtime.infer(obs)
    assert outputs.sigma is not None
    by_hand = diversity(outputs.actions.astype(np.float64), outputs.sigma.astype(np.float64))
    for params in (None, {"weights": [1, 1, 0, 0]}):  # the grouped and the per-call paths
        got = runtime.predict(obs, "weighted" if params else "mean", params)
        np.testing.assert_array_equal(got.member_diversity.action_std, by_hand.action_std)
        np.testing.assert_array_equal(got.member_diversity.sigma_cv, by_hand.sigma_cv)
        np.testing.assert_allclose(got.diversity.action_std, 0.25 * by_hand.action_std)
        assert by_hand.sigma_cv is not None and got.diversity.sigma_cv is not None
        np.testing.assert_allclose(got.diversity.sigma_cv, 0.25 * by_hand.sigma_cv)


def test_without_a_planner_both_figures_are_the_members(tmp_path: Path) -> None:
    runtime = EnsembleRuntime(build_test_bundle(tmp_path, "plain", members=3))
    runtime.load()
    got = runtime.predict(_observations(4), "mean", None)
    np.testing.assert_array_equal(got.diversity.action_std, got.member_diversity.action_std)


@pytest.fixture(scope="module")
def server(planned: Path) -> Iterator[str]:
    with running_server(Settings(model_dir=planned.parent)) as url:
        yield url


def test_v1_answers_carry_served_and_member_diversity(planned: Path, server: str) -> None:
    runtime = EnsembleRuntime(planned)
    runtime.load()
    obs = _observations(3, seed=7)
    expected = runtime.predict(obs, "sigma_weighted", None)
    one = httpx.post(f"{server}/v1/models/planned/act", json={"observation": obs[0].tolist()})
    assert one.status_code == 200, one.text
    body = one.json()
    np.testing.assert_allclose(
        body["diversity"]["action_std"], expected.diversity.action_std[0], rtol=1e-4
    )
    np.testing.assert_allclose(
        body["member_diversity"]["action_std"], expected.member_diversity.action_std[0], rtol=1e-4
    )
    np.testing.assert_allclose(
        body["member_diversity"]["sigma_cv"], expected.member_diversity.sigma_cv[0], rtol=1e-4
    )
    assert body["diversity"]["action_std"][0] < body["member_diversity"]["action_std"][0]
    batch = httpx.post(
        f"{server}/v1/models/planned/act/batch", json={"observations": obs.tolist()}
    ).json()
    np.testing.assert_allclose(
        batch["diversity"]["sigma_cv"], expected.diversity.sigma_cv, rtol=1e-4
    )
    np.testing.assert_allclose(
        batch["member_diversity"]["action_std"], expected.member_diversity.action_std, rtol=1e-4
    )


def test_v2_has_member_outputs_beside_the_served_ones(planned: Path, server: str) -> None:
    obs = _observations(2, seed=8)
    body = {"inputs": [{"name": "observation", "shape": [2, 28], "datatype": "FP32",
                        "data": obs.ravel().tolist()}]}  # fmt: skip
    answer = httpx.post(f"{server}/v2/models/planned/infer", json=body)
    assert answer.status_code == 200, answer.text
    outputs = {o["name"]: np.array(o["data"]) for o in answer.json()["outputs"]}
    assert {"member_action_std", "member_sigma_cv", "action_std", "sigma_cv"} <= set(outputs)
    np.testing.assert_allclose(
        outputs["action_std"], 0.25 * outputs["member_action_std"], rtol=1e-3
    )
    np.testing.assert_allclose(outputs["sigma_cv"], 0.25 * outputs["member_sigma_cv"], rtol=1e-3)
    metadata = httpx.get(f"{server}/v2/models/planned").json()
    assert "member_action_std" in [o["name"] for o in metadata["outputs"]]


def _metric(text: str, name: str) -> float:
    match = re.search(rf'^{name}\{{model="planned"\}} (\S+)$', text, re.MULTILINE)
    assert match, f"{name} missing"
    return float(match.group(1))


def test_prometheus_has_served_and_member_series(server: str) -> None:
    obs = _observations(1, seed=9)
    answer = httpx.post(f"{server}/v1/models/planned/act", json={"observation": obs[0].tolist()})
    body = answer.json()
    text = httpx.get(f"{server}/metrics").text
    served_sum = _metric(text, "chorus_action_std_sum")
    member_sum = _metric(text, "chorus_member_action_std_sum")
    assert _metric(text, "chorus_member_action_std_count") == _metric(
        text, "chorus_action_std_count"
    )
    assert _metric(text, "chorus_member_sigma_cv_count") >= 1
    # Every response's served figure is a quarter of its members' (β = 0.75).
    np.testing.assert_allclose(served_sum, 0.25 * member_sum, rtol=1e-6)
    assert body["diversity"]["action_std"][0] > 0
