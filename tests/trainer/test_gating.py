"""The learned selection model (trainer.gating, seed 002 §4.3): learning, export, serving.

A two-member bundle is built where member 0 charges when electricity is cheap and discharges when
it is dear (cost < 1) and member 1 does the opposite (cost > 1). Their plain mean leaves the battery
idle (cost 1), so a gating run that lowers its training cost must shift weight away from member 1.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import onnx
import onnxruntime as ort
import pytest

from bundles.manifest import GATING_FILE, read_manifest
from bundles.stacked import StackedActorWeights, write_bundle
from clients.client import ChorusClient
from clients.controller import BatteryController, ControllerConfig, ema
from clients.sim.citylearn_data import OBSERVATION_NAMES, OBSERVATION_UNITS, load_building
from clients.sim.splits import FOLDS, SPLITS
from tests.service_fixtures import running_server
from trainer import gating
from trainer.checkpoint import CHECKPOINT_NAME
from trainer.config import GatingConfig
from trainer.evaluation import bundle_gating, bundle_members_fn
from trainer.export import ACTION_SPEC

PRICE_GAIN = 5.0
"""How sharply the members follow the price (pre-tanh gain on the z-scored price)."""

TINY = GatingConfig(
    episodes=8,
    max_pass_steps=240,
    rollout_hours=120,
    epochs=8,
    minibatch_size=60,
    learning_rate=1e-3,
    hidden_sizes=(16,),
    value_hidden_sizes=(16,),
)
"""A budget of seconds: 1 exploration pass and 7 learning passes of 240 hours."""


def price_following_bundle(out: Path, gain: float = PRICE_GAIN) -> Path:
    """Member 0 charges when power is cheap and discharges when dear; member 1 does the opposite.

    Both read only the z-scored electricity price p: a = 0.5·tanh(∓gain·p) through two ReLU units
    (relu(p) − relu(−p) = p). Fold 1's buildings are the training buildings.
    """
    obs_dim, price = len(OBSERVATION_NAMES), OBSERVATION_NAMES.index("electricity_pricing")
    prices = load_building(1).electricity_pricing[SPLITS["train"]]
    mean, std = np.zeros(obs_dim), np.ones(obs_dim)
    mean[price], std[price] = prices.mean(), prices.std()
    first = np.zeros((2, obs_dim, 2))
    first[:, price] = [1.0, -1.0]
    head = np.array([[[-gain], [gain]], [[gain], [-gain]]])
    return _two_member_bundle(
        out, "price_rule", mean, std, [(first, np.zeros((2, 2)))], (head, np.zeros((2, 1)))
    )


def constant_members_bundle(out: Path, level: float = 0.9) -> Path:
    """Member 0 always charges, member 1 always discharges: a = ±0.5·tanh(atanh(level))."""
    obs_dim = len(OBSERVATION_NAMES)
    pre_tanh = float(np.arctanh(level))
    return _two_member_bundle(
        out,
        "constant",
        np.zeros(obs_dim),
        np.ones(obs_dim),
        [(np.zeros((2, obs_dim, 1)), np.zeros((2, 1)))],
        (np.zeros((2, 1, 1)), np.array([[pre_tanh], [-pre_tanh]])),
    )


def _two_member_bundle(
    out: Path,
    algorithm: str,
    obs_mean: np.ndarray,
    obs_std: np.ndarray,
    hidden: list[tuple[np.ndarray, np.ndarray]],
    mean_head: tuple[np.ndarray, np.ndarray],
) -> Path:
    """A deterministic two-member bundle (actions ±0.5·tanh(·)) of the given hand-set weights."""
    weights = StackedActorWeights(
        obs_mean=obs_mean,
        obs_std=obs_std,
        hidden=hidden,
        mean_head=mean_head,
        log_std_head=None,
        action_scale=np.array([0.5]),
        action_bias=np.array([0.0]),
    )
    return write_bundle(
        out,
        weights,
        name=out.name,
        version="test.1",
        observation={"names": list(OBSERVATION_NAMES), "units": list(OBSERVATION_UNITS)},
        action=ACTION_SPEC,
        members=[{"algorithm": algorithm, "seed": s, "stochastic": False} for s in (0, 1)],
        default_strategy="mean",
        training={"buildings": list(FOLDS[0])},
    )


@pytest.fixture(scope="module")
def two_members(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return price_following_bundle(tmp_path_factory.mktemp("bundles") / "two")


@pytest.fixture(scope="module", params=["softmax", "raw"])
def trained(
    request: pytest.FixtureRequest, two_members: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[gating.TrainResult, Path]:
    run_dir = tmp_path_factory.mktemp(f"run-{request.param}")
    config = dataclasses.replace(TINY, head=request.param)
    return gating.train(config, two_members, run_dir), run_dir


def _obs(rows: int = 64) -> np.ndarray:
    """Observations of fold 1's building 1 (the training data), first ``rows`` hours."""
    from clients.sim.vec_env import VecBatteryEnv

    env = VecBatteryEnv([1], "train")
    obs = [env.reset()[0]]
    for _ in range(rows - 1):
        obs.append(env.step(np.zeros(1)).obs[0])
    return np.stack(obs)


def test_the_fold_is_read_from_the_manifest(two_members: Path) -> None:
    assert gating.resolve_config(TINY, two_members).fold == 1
    assert gating.resolve_config(dataclasses.replace(TINY, fold=2), two_members).fold == 2


def test_gating_learns_to_down_weight_the_bad_member(
    trained: tuple[gating.TrainResult, Path],
) -> None:
    result, _ = trained
    costs = [r["charts/train_cost"] for r in result.history[1:]]  # learning passes
    config = result.config
    assert isinstance(config, GatingConfig)
    assert costs[-1] < costs[0] - 0.01, costs
    # Both heads start at the mean (equal weights); the good member must now weigh more.
    weights = gating.policy_weights_fn(result.actor, config)(_obs(TINY.max_pass_steps))  # type: ignore[arg-type]
    margin = float(np.mean(weights[:, 0] - weights[:, 1]))
    assert margin > 0.01, margin


def test_a_finished_run_resumes_as_finished(
    trained: tuple[gating.TrainResult, Path], two_members: Path
) -> None:
    result, run_dir = trained
    assert (run_dir / CHECKPOINT_NAME).is_file()
    again = gating.train(result.config, two_members, run_dir)  # type: ignore[arg-type]
    assert again.history == result.history


def test_a_checkpoint_over_other_members_is_refused(
    trained: tuple[gating.TrainResult, Path], tmp_path: Path
) -> None:
    result, run_dir = trained
    other = price_following_bundle(tmp_path / "other", gain=PRICE_GAIN / 2)
    with pytest.raises(ValueError, match="other members"):
        gating.train(result.config, other, run_dir)  # type: ignore[arg-type]


def test_export_parity_and_manifest(
    trained: tuple[gating.TrainResult, Path], two_members: Path, tmp_path: Path
) -> None:
    result, _ = trained
    config = result.config
    assert isinstance(config, GatingConfig)
    out = gating.export(result, two_members, tmp_path / "gated", name="gated", version="v.1")
    onnx.checker.check_model(str(out / GATING_FILE), full_check=True)
    manifest = read_manifest(out)
    assert manifest.gating is not None and manifest.gating.head == config.head
    assert manifest.gating.training["parity_max_abs_error"] <= 1e-5
    assert manifest.files["ensemble.onnx"] == read_manifest(two_members).files["ensemble.onnx"]
    obs = _obs()
    session = ort.InferenceSession(str(out / GATING_FILE), providers=["CPUExecutionProvider"])
    (from_onnx,) = session.run(["weights"], {"observation": obs})
    from_torch = gating.policy_weights_fn(result.actor, config)(obs)  # type: ignore[arg-type]
    np.testing.assert_allclose(from_onnx, from_torch, atol=1e-5, rtol=0)
    if config.head == "softmax":
        np.testing.assert_allclose(from_onnx.sum(1), 1.0, atol=1e-6)
    else:
        assert np.all(np.abs(from_onnx) <= config.raw_weight_bound)
    assert bundle_gating(out).head == config.head


@pytest.fixture(scope="module")
def gated_repo(
    two_members: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[str, Path]]:
    """A real server over a repository with one softmax and one raw gated bundle."""
    from service.settings import Settings

    repo = tmp_path_factory.mktemp("gated-models")
    for head in ("softmax", "raw"):
        config = dataclasses.replace(TINY, head=head, episodes=2)
        result = gating.train(config, two_members)
        gating.export(result, two_members, repo / head, name=head, version="v.1")
    with running_server(Settings(model_dir=repo)) as url:
        yield url, repo


@pytest.mark.parametrize("head", ["softmax", "raw"])
def test_both_heads_over_http(gated_repo: tuple[str, Path], head: str) -> None:
    url, repo = gated_repo
    obs = _obs(8)
    answer = httpx.post(
        f"{url}/v1/models/{head}/act/batch",
        json={"observations": obs.tolist(), "strategy": "gating", "members": True},
        timeout=10.0,
    )
    assert answer.status_code == 200, answer.text
    body = answer.json()
    model = bundle_gating(repo / head)
    expected_weights = model.weights_fn(obs)
    np.testing.assert_allclose(body["weights"], expected_weights, rtol=1e-5, atol=1e-6)
    actions, _ = bundle_members_fn(repo / head)(obs)
    combined = np.einsum("bn,bnd->bd", expected_weights.astype(np.float64), actions)
    np.testing.assert_allclose(body["actions"], np.clip(combined, -1.0, 1.0), atol=1e-5)
    described = httpx.get(f"{url}/v1/models/{head}", timeout=10.0).json()
    assert described["manifest"]["gating"]["head"] == head
    assert "gating" in described["strategies"]


def test_ema_by_hand() -> None:
    first = ema(None, np.array([[1.0, 0.0]]), 0.125)
    np.testing.assert_array_equal(first, [[1.0, 0.0]])
    second = ema(first, np.array([[0.0, 1.0]]), 0.125)
    np.testing.assert_allclose(second, [[0.875, 0.125]])
    np.testing.assert_allclose(ema(second, np.array([[0.0, 1.0]]), 0.125), [[0.765625, 0.234375]])
    # Another set of homes starts afresh.
    np.testing.assert_array_equal(ema(second, np.ones((2, 2)), 0.125), np.ones((2, 2)))


@pytest.mark.parametrize("head", ["softmax", "raw"])
def test_controller_smooths_the_gating_weights(gated_repo: tuple[str, Path], head: str) -> None:
    url, repo = gated_repo
    obs = _obs(6)
    server = bundle_gating(repo / head).weights_fn(obs).astype(np.float64)
    actions, _ = bundle_members_fn(repo / head)(obs)
    config = ControllerConfig(model=head, strategy="gating", smooth_gating_weights=True)
    with ChorusClient(url) as client:
        controller = BatteryController(client, config)
        decisions = [controller.decide(row) for row in obs]
    expected = server[0]
    for hour, decision in enumerate(decisions):
        if hour:
            expected = 0.125 * server[hour] + 0.875 * expected
        assert decision.source.value == "server", decision.detail
        assert decision.weights is not None
        np.testing.assert_allclose(decision.weights, expected, rtol=1e-5, atol=1e-6)
        combined = np.clip(expected @ actions[hour].astype(np.float64), -1.0, 1.0)
        np.testing.assert_allclose(decision.action, combined, atol=1e-5)


def test_smoothing_needs_the_gating_strategy() -> None:
    with pytest.raises(ValueError, match="strategy='gating'"):
        ControllerConfig(smooth_gating_weights=True)
    with pytest.raises(ValueError, match="gating_ema_alpha"):
        ControllerConfig(strategy="gating", smooth_gating_weights=True, gating_ema_alpha=0.0)


OBSERVATION_DEPENDENT = dataclasses.replace(
    TINY, episodes=10, max_pass_steps=480, rollout_hours=240, normalize_advantage=True
)
"""The toy task's budget: 1 exploration and 9 learning passes of 480 hours (20 days), with the
advantages standardised (issue #34's fix of the KL weight's climb)."""


def test_the_gate_learns_which_member_each_observation_needs(tmp_path: Path) -> None:
    """Charge when power is cheap, discharge when it is dear: under a constant charger and a
    constant discharger that is more weight on the charger at cheap hours than at dear ones (their
    mean, w = ½ ½, leaves the battery idle). The weights must leave the mean, differ across
    observations in that direction, and PPO's KL weight must stay near where it started: with raw
    advantages (``normalize_advantage=False``, as before issue #34) this run's β climbs from 0.2
    to 17.3."""
    bundle = constant_members_bundle(tmp_path / "constant")
    result = gating.train(OBSERVATION_DEPENDENT, bundle)
    config = result.config
    assert isinstance(config, GatingConfig)
    kl_coeffs = [r["charts/kl_coeff"] for r in result.history[1:]]
    assert max(kl_coeffs) <= 4 * config.kl_coeff, kl_coeffs
    obs = _obs(OBSERVATION_DEPENDENT.max_pass_steps)
    price = obs[:, OBSERVATION_NAMES.index("electricity_pricing")]
    weights = gating.policy_weights_fn(result.actor, config)(obs)  # type: ignore[arg-type]
    assert weights[:, 0].std() > 0.03, weights[:, 0].std()
    cheap, dear = weights[price < 0.3, 0].mean(), weights[price > 0.3, 0].mean()
    assert cheap - dear > 0.05, (cheap, dear)


def test_advantages_are_standardised_per_member() -> None:
    import torch

    from trainer.ppo import Rollout, standardized_advantages

    advantage = torch.tensor([[1.0, 2.0, 3.0, 6.0], [10.0, 10.0, 30.0, 30.0]])
    zeros = torch.zeros(2, 4, 1)
    rollout = Rollout(zeros, zeros, advantage * 0, zeros, zeros, advantage, advantage)
    got = standardized_advantages(rollout).advantage
    # member 0: mean 3, population std sqrt((4 + 1 + 0 + 9) / 4) = sqrt(3.5)
    expected0 = (torch.tensor([1.0, 2.0, 3.0, 6.0]) - 3.0) / 3.5**0.5
    torch.testing.assert_close(got[0], expected0)
    torch.testing.assert_close(got[1], torch.tensor([-1.0, -1.0, 1.0, 1.0]))
    torch.testing.assert_close(standardized_advantages(rollout).returns, advantage)


WORLDS = ("flat_noexp_6.4kwh", "tou_twopeak_fit_10kwh")
IN_WORLDS = dataclasses.replace(TINY, episodes=2, worlds=WORLDS)
"""One exploration and one learning pass of 240 hours in two bill-scored worlds."""


def test_a_gate_trains_and_is_tested_in_the_worlds_it_is_given(two_members: Path) -> None:
    """Every source once per world, with the world's tariff and battery; rewarded by the bill
    alone; tested as each world's own env (`World.env`) scores the served gated action."""
    from clients.sim.costs import world_score
    from clients.sim.rollout import run_policy
    from clients.sim.worlds import world

    config = gating.resolve_config(IN_WORLDS, two_members)
    trainer = gating.GatingTrainer(config, two_members)
    worlds = [world(name) for name in WORLDS]
    homes = FOLDS[0]
    assert trainer.env.buildings == homes * 2
    for i, the_world in enumerate(worlds):
        columns = slice(i * len(homes), (i + 1) * len(homes))
        rows = SPLITS["train"]
        assert np.all(the_world.import_per_kwh()[rows] == trainer.env.import_per_kwh[:, columns].T)
        assert np.all(the_world.export_per_kwh()[rows] == trainer.env.export_per_kwh[:, columns].T)
    obs = trainer.reset_env()
    step = trainer.step_env(obs, np.full((len(obs), 1), 0.3, np.float32))
    assert np.array_equal(step.reward_emission, step.reward_price)

    result = gating.run_training(trainer, None, None)
    record = result.history[-1]
    assert set(record["charts/train_cost_worlds"]) == set(WORLDS)
    assert record["charts/train_cost"] == pytest.approx(
        np.mean(list(record["charts/train_cost_worlds"].values()))
    )
    members = bundle_members_fn(two_members)

    def served(obs: np.ndarray) -> np.ndarray:
        actions, sigma = members(obs)
        weights = trainer.gating.weights_fn(obs)
        return trainer.gating.combine(weights, actions, sigma)[:, 0]

    for split, key, buildings in (
        ("test", "charts/test_cost_worlds", trainer.evaluation_buildings("test")),
        ("train", "charts/source_cost_worlds", homes),
    ):
        for the_world in worlds:
            costs = run_policy(the_world.env(split, buildings), served, hours=TINY.max_pass_steps)
            expected = world_score(costs, emissions=False)
            assert record[key][the_world.name] == pytest.approx(expected, rel=1e-6), (
                split
            )  # float32 batches
    assert record["charts/test_cost/gating"] == pytest.approx(
        np.mean(list(record["charts/test_cost_worlds"].values()))
    )


@pytest.mark.parametrize(
    ("worlds", "match"),
    [
        (("citylearn2022",), "count emissions"),
        (("flat_noexp_6.4kwh", "flat_noexp_6.4kwh"), "repeat"),
        (("no_such_world",), "unknown world"),
    ],
)
def test_a_gate_refuses_worlds_it_cannot_train_in(
    two_members: Path, worlds: tuple[str, ...], match: str
) -> None:
    config = gating.resolve_config(dataclasses.replace(TINY, worlds=worlds), two_members)
    with pytest.raises(ValueError, match=match):
        gating.GatingTrainer(config, two_members)


def test_train_gating_refuses_a_world_that_counts_emissions_in_one_line(
    two_members: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from chorus.cli import main

    argv = ["train-gating", "--bundle", str(two_members), "--run-dir", str(tmp_path / "run")]
    assert main([*argv, "--worlds", "flat_noexp_6.4kwh", "citylearn2022"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "citylearn2022" in err and "count emissions" in err
