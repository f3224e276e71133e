"""The discharge guard (issue #14.3): hand-computed values, the controller applying it to the
server's and the fallback's actions, and `chorus drive --discharge-guard` over a real
`chorus serve` equal to the same guard run in-process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from clients.client import ChorusClient
from clients.controller import BatteryController, ControllerConfig, FallbackReason, Source
from clients.guard import LOAD_NAME, SOLAR_NAME, discharge_guard, shortfall_kwh
from clients.retry import RetryPolicy
from clients.sim.baselines import CAPACITY_KWH, POLICIES
from clients.sim.citylearn_data import NUM_BUILDINGS, OBSERVATION_NAMES, load_building
from clients.sim.rollout import run_policy
from clients.sim.vec_env import VecBatteryEnv
from tests import REPO_ROOT
from tests.server_process import serve_process

pytest.register_assert_rewrite("tests.service_fixtures")
from tests.service_fixtures import (  # noqa: E402
    build_test_bundle,
    running_server,
)

LOAD, SOLAR = OBSERVATION_NAMES.index(LOAD_NAME), OBSERVATION_NAMES.index(SOLAR_NAME)
HOUR = OBSERVATION_NAMES.index("hour")
SOC = OBSERVATION_NAMES.index("electrical_storage_soc")
NO_RETRY = RetryPolicy(max_attempts=1)
DEFAULT_REPO = REPO_ROOT / "service" / "models"
CHORUS = (sys.executable, "-m", "chorus.cli")
"""The `chorus` command (the console script's entry point), in this interpreter."""
DRIVEN_BUILDINGS = (7, 14)


def _rows(load_kwh: list[float], solar_kwh: list[float]) -> np.ndarray:
    """Observation rows, zero but for load and PV."""
    obs = np.zeros((len(load_kwh), len(OBSERVATION_NAMES)))
    obs[:, LOAD], obs[:, SOLAR] = load_kwh, solar_kwh
    return obs


# --- the function -----------------------------------------------------------------------------


def test_hand_computed_values() -> None:
    # Shortfalls: 2.0 − 0.4 = 1.6 kWh, 0 (PV above load), 3.2 − 0 = 3.2 kWh.
    obs = _rows([2.0, 0.5, 3.2], [0.4, 1.5, 0.0])
    np.testing.assert_allclose(shortfall_kwh(obs), [1.6, 0.0, 3.2])
    # share 1: limits −1.6/6.4 = −0.25, 0, −3.2/6.4 = −0.5.
    np.testing.assert_allclose(discharge_guard([-0.5, -0.5, -0.2], obs, 1.0), [-0.25, 0.0, -0.2])
    # share 0.5 halves the allowance; charging is never touched.
    np.testing.assert_allclose(discharge_guard([-0.5, 0.3, -1.0], obs, 0.5), [-0.125, 0.3, -0.25])
    # Another battery: 1.6 kWh of a 3.2 kWh battery is half its capacity.
    np.testing.assert_allclose(
        discharge_guard([-1.0, -1.0, -1.0], obs, 1.0, capacity_kwh=3.2), [-0.5, 0.0, -1.0]
    )
    # One share per row, inf = no guard; share 0 forbids any discharge.
    np.testing.assert_allclose(
        discharge_guard([-0.5, -0.5, -0.9], obs, [np.inf, np.inf, 1.0]), [-0.5, -0.5, -0.5]
    )
    np.testing.assert_array_equal(discharge_guard([-0.5, -0.1, 0.2], obs, 0.0), [0.0, 0.0, 0.2])


def test_shape_nan_and_bad_input() -> None:
    obs = _rows([2.0, np.nan], [0.4, 0.0])
    guarded = discharge_guard(np.array([[-0.5], [-0.5]]), obs, 1.0)
    assert guarded.shape == (2, 1)
    # An unknown shortfall leaves the action alone rather than making it NaN.
    np.testing.assert_allclose(guarded[:, 0], [-0.25, -0.5])
    with pytest.raises(ValueError, match="28 values"):
        discharge_guard([-0.5], np.zeros((1, 3)), 1.0)
    with pytest.raises(ValueError, match="non_shiftable_load"):
        discharge_guard([-0.5], np.zeros((1, 2)), 1.0, names=("a", SOLAR_NAME))
    with pytest.raises(ValueError, match=">= 0"):
        discharge_guard([-0.5], obs[:1], -0.1)
    with pytest.raises(ValueError, match=">= 0"):
        discharge_guard([-0.5], obs[:1], np.nan)
    with pytest.raises(ValueError, match="one battery action per row"):
        discharge_guard([-0.5, -0.5], obs[:1], 1.0)
    with pytest.raises(ValueError, match="capacity"):
        discharge_guard([-0.5], obs[:1], 1.0, capacity_kwh=0.0)


def test_reads_fields_by_name() -> None:
    """Another observation layout: the guard finds load and PV by their names."""
    names = (SOLAR_NAME, "hour", LOAD_NAME)
    obs = np.array([[0.4, 12.0, 2.0]])
    np.testing.assert_allclose(discharge_guard([-0.5], obs, 1.0, names=names), [-0.25])


def test_default_capacity_is_every_buildings_battery_spec() -> None:
    capacities = {load_building(b).battery.capacity_kwh for b in range(1, NUM_BUILDINGS + 1)}
    assert capacities == {CAPACITY_KWH}


@given(
    action=st.floats(-1.0, 1.0),
    load_kwh=st.floats(0.0, 10.0),
    solar_kwh=st.floats(0.0, 10.0),
    share=st.floats(0.0, 3.0),
)
def test_guard_properties(action: float, load_kwh: float, solar_kwh: float, share: float) -> None:
    """Never more discharge, never a charge made, never more discharge than share × shortfall."""
    guarded = float(discharge_guard([action], _rows([load_kwh], [solar_kwh]), share)[0])
    assert action <= guarded <= max(action, 0.0)
    if guarded != action:
        shortfall = max(load_kwh - solar_kwh, 0.0)
        assert -guarded * CAPACITY_KWH == pytest.approx(share * shortfall, abs=1e-9)


# --- the controller ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def observations() -> np.ndarray:
    """Real rows: 48 hours of buildings 7 and 14's test split (charged by rbc_chorus, so some
    rows have a shortfall and some a surplus), ``[96, 28]``."""
    env = VecBatteryEnv([7, 14], "test")
    rows = [env.reset()]
    for _ in range(47):
        rows.append(env.step(POLICIES["rbc_chorus"](rows[-1])).obs)
    return np.concatenate(rows).astype(np.float64)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real server over a random 28-input bundle (its actions span both signs)."""
    from service.settings import Settings

    repo = tmp_path_factory.mktemp("models")
    build_test_bundle(repo, "default", members=4, seed=5)
    with running_server(Settings(model_dir=repo)) as url:
        yield url


def _controller(url: str, **config: object) -> BatteryController:
    return BatteryController(ChorusClient(url, retry=NO_RETRY), ControllerConfig(**config))  # type: ignore[arg-type]


def test_config_refuses_a_bad_guard() -> None:
    for share in (-0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="discharge_guard"):
            ControllerConfig(discharge_guard=share)
    with pytest.raises(ValueError, match="single battery action"):
        ControllerConfig(discharge_guard=1.0, action_low=(-1, -1), action_high=(1, 1))
    with pytest.raises(ValueError, match="battery_capacity_kwh"):
        ControllerConfig(battery_capacity_kwh=0.0)


@pytest.mark.parametrize("batch", [True, False])
def test_controller_guards_the_servers_actions(
    server: str, observations: np.ndarray, batch: bool
) -> None:
    plain, guarded = _controller(server), _controller(server, discharge_guard=1.0)
    if batch:
        before, after = plain.decide_batch(observations), guarded.decide_batch(observations)
    else:
        before = [plain.decide(o) for o in observations]
        after = [guarded.decide(o) for o in observations]
    assert all(d.source is Source.SERVER for d in before + after)
    raw = np.array([d.action[0] for d in before])
    expected = discharge_guard(raw, observations, 1.0)
    np.testing.assert_array_equal([d.action[0] for d in after], expected)
    changed = expected != raw
    assert [d.guarded for d in after] == changed.tolist()
    assert 0 < changed.sum() < len(raw)  # the guard bit somewhere, and left other hours alone
    assert not any(d.guarded for d in before)


def test_config_refuses_a_bad_blend() -> None:
    for weight in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="rule_blend"):
            ControllerConfig(rule_blend=weight)
    with pytest.raises(ValueError, match="single battery action"):
        ControllerConfig(rule_blend=0.4, action_low=(-1, -1), action_high=(1, 1))
    with pytest.raises(ValueError, match="unknown blend_rule 'mpc'; known: rbc_chorus, sdp"):
        ControllerConfig(rule_blend=0.4, blend_rule="mpc")
    with pytest.raises(ValueError, match="battery_power_kw must be > 0"):
        ControllerConfig(rule_blend=0.4, blend_rule="sdp", battery_power_kw=0.0)


def test_controller_blends_the_servers_actions_with_the_rule(
    server: str, observations: np.ndarray
) -> None:
    plain = _controller(server).decide_batch(observations)
    blended = _controller(server, rule_blend=0.4).decide_batch(observations)
    assert all(d.source is Source.SERVER for d in plain + blended)
    raw = np.array([d.action[0] for d in plain])
    rule = np.clip(POLICIES["rbc_chorus"](observations.astype(np.float32)), -1.0, 1.0)
    np.testing.assert_array_equal([d.action[0] for d in blended], 0.6 * raw + 0.4 * rule)
    assert np.any(raw != 0.6 * raw + 0.4 * rule)
    # Blend, then guard: the guard bounds the blended action.
    both = _controller(server, rule_blend=0.4, discharge_guard=1.0).decide_batch(observations)
    expected = discharge_guard(0.6 * raw + 0.4 * rule, observations, 1.0)
    np.testing.assert_array_equal([d.action[0] for d in both], expected)


def test_controller_blends_the_servers_actions_with_the_sdp(
    server: str, observations: np.ndarray
) -> None:
    from clients.sim.sdp import default_policy

    plain = _controller(server).decide_batch(observations)
    blended = _controller(server, rule_blend=0.9, blend_rule="sdp").decide_batch(observations)
    raw = np.array([d.action[0] for d in plain])
    sdp = np.clip(default_policy()(observations.astype(np.float32)), -1.0, 1.0)
    expected = (1.0 - 0.9) * raw + 0.9 * sdp  # the controller's arithmetic, bit for bit
    np.testing.assert_array_equal([d.action[0] for d in blended], expected)
    rule = np.clip(POLICIES["rbc_chorus"](observations.astype(np.float32)), -1.0, 1.0)
    assert np.any(sdp != rule)


def test_a_bigger_battery_gets_the_rules_kwh_not_their_fractions(
    server: str, refused_url: str, observations: np.ndarray
) -> None:
    # The rules size their actions in kWh (or kW) for the 6.4 kWh battery; a 12.8 kWh home must
    # get the same energy, half the fraction, and the DP is planned for its own battery.
    from clients.sim.sdp import default_policy

    obs = _rows([1.0], [0.2])[0]
    obs[HOUR], obs[SOC] = 20.0, 0.5
    big = _controller(refused_url, battery_capacity_kwh=12.8).decide(obs)
    assert big.action[0] == pytest.approx(-0.3125 / 2)  # rbc_tou's 2 kW of 12.8 kWh
    plain = _controller(server, battery_capacity_kwh=12.8).decide_batch(observations)
    raw = np.array([d.action[0] for d in plain])
    blended = _controller(server, rule_blend=0.4, battery_capacity_kwh=12.8)
    rule = POLICIES["rbc_chorus"](observations.astype(np.float32)) * (6.4 / 12.8)
    expected = np.clip((1.0 - 0.4) * raw + 0.4 * rule, -1.0, 1.0)
    np.testing.assert_allclose(
        [d.action[0] for d in blended.decide_batch(observations)], expected, atol=1e-12
    )
    sdp_home = _controller(
        server, rule_blend=1.0, blend_rule="sdp", battery_capacity_kwh=12.8, battery_power_kw=7.0
    )
    planned = default_policy(12.8, 7.0)(observations.astype(np.float32))
    actions = np.array([d.action[0] for d in sdp_home.decide_batch(observations)])
    np.testing.assert_array_equal(actions, np.clip(planned, -1.0, 1.0))
    assert np.all(np.abs(actions) <= 7.0 / 12.8 + 1e-12)
    assert np.any(actions != np.clip(default_policy()(observations.astype(np.float32)), -1, 1))


def test_controller_leaves_the_fallbacks_action_unblended(refused_url: str) -> None:
    obs = _rows([1.0], [0.2])[0]
    obs[HOUR], obs[SOC] = 20.0, 0.5
    decision = _controller(refused_url, rule_blend=0.4).decide(obs)
    assert (decision.source, decision.reason) == (Source.FALLBACK, FallbackReason.CONNECTION)
    assert decision.action[0] == pytest.approx(-0.3125)  # rbc_tou's, as without a blend
    unreadable = _controller(refused_url, rule_blend=0.4).decide(np.zeros(3))
    assert unreadable.reason is FallbackReason.BAD_OBSERVATION
    assert "rule blend" in unreadable.detail and "28-value" in unreadable.detail


def test_controller_guards_the_fallbacks_action(refused_url: str) -> None:
    # Observed hour 20 with SoC 0.5: rbc_tou discharges 2 kW = 0.3125 of 6.4 kWh; the house is
    # short of 1.0 − 0.2 = 0.8 kWh, so the guard allows 0.8/6.4 = 0.125.
    obs = _rows([1.0], [0.2])[0]
    obs[HOUR], obs[SOC] = 20.0, 0.5
    unguarded = _controller(refused_url).decide(obs)
    decision = _controller(refused_url, discharge_guard=1.0).decide(obs)
    assert unguarded.action[0] == pytest.approx(-0.3125)
    assert (decision.source, decision.reason) == (Source.FALLBACK, FallbackReason.CONNECTION)
    assert decision.action[0] == pytest.approx(-0.125) and decision.guarded


def test_controller_refuses_rows_the_guard_cannot_read(refused_url: str) -> None:
    """A 3-value row with the guard on is a bad observation: nothing is sent (no connection
    attempt to the refusing port), and the fallback's action is finite and in bounds."""
    decision = _controller(refused_url, discharge_guard=1.0).decide(np.zeros(3))
    assert decision.reason is FallbackReason.BAD_OBSERVATION
    assert "28-value" in decision.detail
    assert np.isfinite(decision.action).all() and -1.0 <= decision.action[0] <= 1.0


# --- chorus drive over a real chorus serve ---------------------------------------------------


@pytest.fixture(scope="module")
def chorus_serve(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """`chorus serve` in its own process over the embedded model repository."""
    if not (DEFAULT_REPO / "default" / "manifest.json").exists():
        pytest.skip("the embedded default bundle is not in this checkout")
    log = tmp_path_factory.mktemp("chorus_serve") / "serve.log"
    args = ("--model-dir", str(DEFAULT_REPO), "--log-level", "warning")
    with serve_process(
        log, {}, *args, entry=(*CHORUS[1:], "serve"), ready_path="/readyz"
    ) as server:
        yield server.url


def _chorus_drive(url: str, *options: str) -> list[dict[str, object]]:
    """`chorus drive --json` over the whole test split of `DRIVEN_BUILDINGS`, one batch call an
    hour; its per-building rows."""
    argv = [*CHORUS, "drive", "--url", url, "--split", "test", "--batch", "--json"]
    argv += ["--buildings", ",".join(map(str, DRIVEN_BUILDINGS)), "--fail-on-fallback", *options]
    # The comparison is of answers: a generous deadline keeps a loaded machine from a fallback.
    argv += ["--deadline", "10"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(argv, capture_output=True, text=True, timeout=600, check=False, env=env)
    assert done.returncode == 0, done.stderr
    rows: list[dict[str, object]] = json.loads(done.stdout)
    return rows


def _in_process(
    share: float | None,
    blend: float | None = None,
    model: str = "default",
    blend_rule: str = "rbc_chorus",
) -> np.ndarray:
    """An embedded bundle as the server and the controller serve it, in-process
    (`trainer.evaluation.served_policy`), guarded with `share`, blended with `blend_rule`
    by `blend`: scores ``[B]``."""
    from trainer.evaluation import served_policy

    _, policy = served_policy(DEFAULT_REPO / model, share, blend, blend_rule=blend_rule)
    return run_policy(VecBatteryEnv(list(DRIVEN_BUILDINGS), "test"), policy).score


def test_chorus_drive_discharge_guard_equals_in_process(chorus_serve: str) -> None:
    guarded = _chorus_drive(chorus_serve, "--discharge-guard", "1.0")
    assert [r["building"] for r in guarded] == list(DRIVEN_BUILDINGS)
    assert all(r["discharge_guard"] == 1.0 for r in guarded)
    expected = _in_process(1.0)
    np.testing.assert_array_equal([r["score"] for r in guarded], expected)
    plain = _chorus_drive(chorus_serve)
    assert all(r["discharge_guard"] is None for r in plain)
    np.testing.assert_array_equal([r["score"] for r in plain], _in_process(None))
    assert all(g["score"] != p["score"] for g, p in zip(guarded, plain, strict=True))
    both = _chorus_drive(chorus_serve, "--discharge-guard", "1.0", "--rule-blend", "0.4")
    assert all(r["rule_blend"] == 0.4 for r in both) and all(r["rule_blend"] is None for r in plain)
    np.testing.assert_array_equal([r["score"] for r in both], _in_process(1.0, 0.4))
    assert all(b["score"] != g["score"] for b, g in zip(both, guarded, strict=True))


def test_pooled_bundle_drives_as_in_process(chorus_serve: str) -> None:
    if not (DEFAULT_REPO / "pooled" / "manifest.json").exists():
        pytest.skip("the embedded pooled bundle is not in this checkout")
    rows = _chorus_drive(chorus_serve, "--model", "pooled", "--rule-blend", "0.4")
    assert all(r["rule_blend"] == 0.4 and r["blend_rule"] == "rbc_chorus" for r in rows)
    np.testing.assert_array_equal([r["score"] for r in rows], _in_process(None, 0.4, "pooled"))


def test_the_default_is_pooled_with_the_sdp_as_planner() -> None:
    """The embedded default (2026-12-24.3) is the pooled bundle's 20 members, min-σ, with the
    `sdp` bundle's graph as its planner at blend 0.9 (research/training/sdp/)."""
    import onnx

    from bundles.manifest import PLANNER_FILE, read_manifest
    from research.serving.restack_default import restack_model

    for name in ("default", "pooled", "sdp"):
        if not (DEFAULT_REPO / name / "manifest.json").exists():
            pytest.skip(f"the embedded {name} bundle is not in this checkout")
    default = read_manifest(DEFAULT_REPO / "default")
    assert default.planner is not None and default.planner.blend == 0.9
    assert default.planner.algorithm == "sdp" and default.default_strategy == "min_sigma"
    assert default.n_members == 20 and default.stochastic
    pooled, sdp = DEFAULT_REPO / "pooled", DEFAULT_REPO / "sdp"
    # Pooled's graph re-exported as one batched graph, every output byte the same (issue #33;
    # tests/service/test_restacked_default.py holds the outputs to pooled's).
    restacked = restack_model(onnx.load(str(pooled / "ensemble.onnx"))).SerializeToString()
    assert (DEFAULT_REPO / "default" / "ensemble.onnx").read_bytes() == restacked
    assert (DEFAULT_REPO / "default" / PLANNER_FILE).read_bytes() == (
        sdp / "ensemble.onnx"
    ).read_bytes()


def test_the_sdp_blend_drives_as_in_process(chorus_serve: str) -> None:
    # The lowest-cost way of serving measured (research/training/sdp/): the pooled bundle
    # blended with the stochastic DP fitted on fold 1's sources, α = 0.9.
    if not (DEFAULT_REPO / "pooled" / "manifest.json").exists():
        pytest.skip("the embedded pooled bundle is not in this checkout")
    options = ("--model", "pooled", "--rule-blend", "0.9", "--blend-rule", "sdp")
    rows = _chorus_drive(chorus_serve, *options)
    assert all(r["rule_blend"] == 0.9 and r["blend_rule"] == "sdp" for r in rows)
    expected = _in_process(None, 0.9, "pooled", blend_rule="sdp")
    np.testing.assert_array_equal([r["score"] for r in rows], expected)
    assert not np.array_equal(expected, _in_process(None, 0.9, "pooled"))  # not the hand rule
    # The default serves the same blend itself (its planner); the rounding differs, as the
    # client blends a JSON-rounded answer with the float64 numpy plan.
    np.testing.assert_allclose(_in_process(None), expected, rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--discharge-guard", "-1", "finite fraction >= 0"),
        ("--rule-blend", "1.5", "weight in [0, 1]"),
        ("--blend-rule", "sdp", "needs --rule-blend"),
    ],
)
def test_chorus_drive_refuses_a_bad_share_or_blend(option: str, value: str, message: str) -> None:
    done = subprocess.run(
        [*CHORUS, "drive", option, value],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 2
    assert option in done.stderr and message in done.stderr
