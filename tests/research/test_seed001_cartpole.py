"""research.seed001.cartpole: seed 001's cart-pole swing-up against its equations.

Accelerations and rewards are hand-computed from Barto et al.'s equations (g = 9.8, cart 1 kg,
pole 0.1 kg, half-length 0.5 m) and Eq. 8; a step is checked through the invariants of the
frictionless system (horizontal momentum grows by F·Δt, energy stays without force).
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from research.seed001 import cartpole
from research.seed001.cartpole import (
    ENV_ID,
    CartPoleSwingupEnv,
    derivatives,
    observe,
    reward,
    step_state,
)
from research.seed001.study import ENVS, planned_runs, versus_best_lines

M_TOTAL_KG, M_POLE_KG, L_M, G = 1.1, 0.1, 0.5, 9.8


def momentum(state: np.ndarray) -> float:
    """Horizontal momentum of cart and pole, (M + m)ẋ + m l θ̇ cos θ."""
    _, theta, x_dot, theta_dot = state
    return M_TOTAL_KG * x_dot + M_POLE_KG * L_M * theta_dot * math.cos(theta)


def energy(state: np.ndarray) -> float:
    """Kinetic + potential energy (the pole a rod: moment m l²/3 about its centre)."""
    _, theta, x_dot, theta_dot = state
    kinetic = (
        0.5 * M_TOTAL_KG * x_dot**2
        + M_POLE_KG * L_M * x_dot * theta_dot * math.cos(theta)
        + 0.5 * (4 / 3) * M_POLE_KG * L_M**2 * theta_dot**2
    )
    return kinetic + M_POLE_KG * G * L_M * math.cos(theta)


def test_pole_horizontal_at_rest_falls_at_g_over_two_thirds_l() -> None:
    # θ = π/2, no force: temp = 0, θ̈ = 9.8 / (0.5 · 4/3) = 14.7, ẍ = −ml θ̈ cos θ / M = 0
    np.testing.assert_allclose(
        derivatives(np.array([0.3, math.pi / 2, 0.0, 0.0]), 0.0),
        [0.0, 0.0, 0.0, 14.7],
        atol=1e-12,
    )


def test_spinning_horizontal_pole_pulls_the_cart() -> None:
    # θ = π/2, θ̇ = 2: temp = 0.05 · 4 / 1.1 = 0.1818..., θ̈ = 14.7 still, ẍ = temp
    np.testing.assert_allclose(
        derivatives(np.array([0.0, math.pi / 2, 0.0, 2.0]), 0.0),
        [0.0, 2.0, 0.2 / 1.1, 14.7],
        atol=1e-12,
    )


def test_pushing_an_upright_pole_tilts_it_back() -> None:
    # θ = 0, F = 11 N: temp = 10, θ̈ = −10 / (0.5 (4/3 − 0.1/1.1)) = −660/41,
    # ẍ = 10 + 0.05 · (660/41) / 1.1 = 10 + 30/41
    np.testing.assert_allclose(
        derivatives(np.array([0.0, 0.0, 1.0, 2.0]), 11.0),
        [1.0, 2.0, 10 + 30 / 41, -660 / 41],
        rtol=1e-12,
    )


def test_hanging_pole_swings_forward_when_the_cart_is_pushed() -> None:
    # θ = π (down), F = 11 N: cos θ = −1, so θ̈ = +660/41 and ẍ = 10 + 30/41 as upright
    np.testing.assert_allclose(
        derivatives(np.array([0.0, math.pi, 0.0, 0.0]), 11.0),
        [0.0, 0.0, 10 + 30 / 41, 660 / 41],
        rtol=1e-9,
        atol=1e-12,
    )


def test_a_step_conserves_momentum_under_force_and_energy_without() -> None:
    state = np.array([0.0, 2.0, 0.4, -1.5])
    pushed = step_state(state, 7.5)
    # dP/dt = F; P is not linear in the state, so RK4 keeps it to its accuracy, not exactly
    assert momentum(pushed) - momentum(state) == pytest.approx(7.5 * cartpole.STEP_S, abs=1e-7)
    free = state
    for _ in range(20):
        free = step_state(free, 0.0)
        assert momentum(free) == pytest.approx(momentum(state), abs=1e-7)
    assert energy(free) == pytest.approx(energy(state), rel=1e-5)
    # and it moved: the pole fell on (1 s)
    assert abs(free[1] - state[1]) > 0.5


def test_a_short_push_moves_the_cart_by_half_a_t_squared() -> None:
    # from hanging at rest, 11 N for 0.05 s: x ≈ ½ ẍ t² with ẍ = 10 + 30/41 (the pole's swing
    # changes ẍ by well under a percent in that time)
    after = step_state(np.array([0.0, math.pi, 0.0, 0.0]), 11.0)
    x_acc = 10 + 30 / 41
    assert after[0] == pytest.approx(0.5 * x_acc * cartpole.STEP_S**2, rel=1e-2)
    assert after[2] == pytest.approx(x_acc * cartpole.STEP_S, rel=1e-2)


def test_hanging_at_rest_is_an_equilibrium() -> None:
    after = step_state(np.array([0.0, math.pi, 0.0, 0.0]), 0.0)
    np.testing.assert_allclose(after, [0.0, math.pi, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize(
    ("state", "expected"),
    [
        ((0.0, 0.0, 0.0, 0.0), 0.0),  # upright, centred, still: the best reward
        ((1.0, math.pi, 2.0, 3.0), -2 - 0.4 - math.pi**2 - 0.9),
        ((0.0, -math.pi, 0.0, 0.0), -(math.pi**2)),  # −π and π are the same pose
        ((0.0, 2 * math.pi + 0.5, 0.0, 0.0), -0.25),  # a full turn later: wrapped
        ((-0.5, -0.5, -1.0, -2.0), -0.5 - 0.1 - 0.25 - 0.4),
    ],
)
def test_reward_is_equation_8_with_the_angle_wrapped(
    state: tuple[float, float, float, float], expected: float
) -> None:
    assert reward(np.array(state)) == pytest.approx(expected, abs=1e-12)


def test_observation_is_x_cos_sin_velocities() -> None:
    np.testing.assert_allclose(
        observe(np.array([1.0, math.pi / 2, -2.0, 3.0])), [1.0, 0.0, 1.0, -2.0, 3.0], atol=1e-7
    )


def test_env_passes_gymnasiums_checker() -> None:
    check_env(CartPoleSwingupEnv(), skip_render_check=True)


def test_registered_env_starts_hanging_and_ends_after_200_steps() -> None:
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=3)
    assert obs[0] == 0.0 and obs[3] == 0.0 and obs[4] == 0.0
    assert obs[1] < -math.cos(cartpole.START_SPREAD_RAD) + 1e-6  # θ within π ± 0.05
    steps, truncated, terminated = 0, False, False
    while not (truncated or terminated):
        obs, rew, terminated, truncated, _ = env.step(np.array([15.0], np.float32))
        steps += 1
        assert env.observation_space.contains(obs)
        assert rew == pytest.approx(reward(env.unwrapped.state))  # type: ignore[attr-defined]
    assert (steps, terminated) == (200, False)
    assert obs[0] == pytest.approx(cartpole.TRACK_HALF_M)  # held at the end stop, not beyond


def test_env_rejects_a_non_finite_force() -> None:
    env = CartPoleSwingupEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], np.float32))


def test_the_study_runs_on_the_cart_pole() -> None:
    budget = {"env_id": ENVS["cartpole"], "episodes": 2}
    runs = list(planned_runs(list(range(24)), ["3_best"], 1, budget, online=["data_center"]))
    assert [name for name, _, _ in runs] == [
        "best_seed0",
        "3_best_ap_seed0",
        "3_best_online_data_center_seed0",
    ]
    assert {config.env_id for _, config, _ in runs} == {ENV_ID}
    from trainer.action_ensemble import ActionEnsembleTrainer

    # the Online data-center run itself, cut to a few dozen steps
    _, config, specs = runs[2]
    tiny = dataclasses.replace(config, observation_steps=20, max_episode_steps=30, buffer_size=100)
    history = ActionEnsembleTrainer(tiny, specs).train()
    assert len(history) == 2
    assert all(math.isfinite(r["test_return"]["data_center"]) for r in history)


def test_rows_against_the_best_use_welchs_two_sided_test() -> None:
    # best [1, 3], row [5, 7]: Δ = +4, t = 4 / √(2/2 + 2/2) = 2√2 on df = 2, where the t CDF is
    # ½ + t / (2√(2 + t²)), so p = 2 (½ − 2√2 / (2√10)) = 1 − 2/√5 = 0.1056
    rows = {"best": {"member_0": [1.0, 3.0]}, "3_best_ap": {"mean": [5.0, 7.0], "density": [9.0]}}
    assert versus_best_lines(rows)[2:] == [
        "| 3_best | AP | density | 1 | +7 | — |",
        f"| 3_best | AP | mean | 2 | +4 | {1 - 2 / math.sqrt(5):.3f} |",
    ]
