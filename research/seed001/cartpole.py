"""Seed 001's continuous cart-pole swing-up (its Table 4 and Eq. 8) as a Gymnasium env.

The seed ran GRL's ``task/cart_pole/swingup``; this is that task in numpy, registered as
``Seed001CartPoleSwingup-v0``. What comes from where:

* Seed 001, Table 4: the cart starts in the middle with the pole in a random position; force
  ``u`` ∈ [−15, 15]; x ∈ [−2.4, 2.4] m; ẋ ∈ [−10, 10] m/s; θ̇ ∈ [−5π, 5π] rad/s; observed are x, the
  angle, ẋ and θ̇, the angle "as derived information" (its text: like the pendulum, sin and cos, so
  there is no wrap at ±π). Eq. 8: ρ = −2x² − 0.1ẋ² − θ − 0.1θ̇²; the printed "−θ" is read as
  −θ², θ wrapped to [−π, π] and 0 upright, as GRL's ``CartPoleSwingupTask::potential`` computes it.
* Where the seed is silent, GRL / Barto et al. (1983) / Florian (2007): the frictionless
  equations of motion with g = 9.8 m/s², cart 1.0 kg, pole 0.1 kg, half-length 0.5 m; 0.05 s control
  steps (integrated here by RK4 in ``SUBSTEPS`` sub-steps); a 10 s episode (GRL's timeout 9.99 s:
  200 steps); the start θ = π + U(−0.05, 0.05) (pole down, GRL's randomisation), x = ẋ = θ̇ = 0.
* Track ends: GRL's dynamics can simulate end stops; its task by default ends the episode with
  −10 000 at |x| > 2.4. We keep the end stops (the cart stops at ±2.4 m, its outward velocity
  dropped) and neither end the episode nor add a penalty: every reward of Eq. 8 is ≤ 0, so an
  early end would pay, and the seed's Table 6 numbers (best −344) carry no −10 000 terms.
  Velocities saturate at Table 4's ranges.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

GRAVITY_M_S2 = 9.8
CART_MASS_KG = 1.0
POLE_MASS_KG = 0.1
POLE_HALF_LENGTH_M = 0.5
FORCE_MAX_N = 15.0
TRACK_HALF_M = 2.4
CART_SPEED_MAX_M_S = 10.0
POLE_SPEED_MAX_RAD_S = 5 * math.pi
STEP_S = 0.05
SUBSTEPS = 5
"""RK4 sub-steps per control step (0.01 s each)."""
EPISODE_STEPS = 200
START_SPREAD_RAD = 0.05
"""The start angle is π ± this (GRL: ``M_PI + (rand*0.1 - 0.05)``)."""

ENV_ID = "Seed001CartPoleSwingup-v0"


def derivatives(state: NDArray[np.float64], force_n: float) -> NDArray[np.float64]:
    """d/dt of ``state`` = (x, θ, ẋ, θ̇) under ``force_n`` (Barto et al. 1983, frictionless;
    θ = 0 is upright, positive θ leans towards +x)."""
    _, theta, x_dot, theta_dot = state
    total_mass = CART_MASS_KG + POLE_MASS_KG
    pole_mass_length = POLE_MASS_KG * POLE_HALF_LENGTH_M
    cos_t, sin_t = math.cos(theta), math.sin(theta)
    temp = (force_n + pole_mass_length * theta_dot**2 * sin_t) / total_mass
    theta_acc = (GRAVITY_M_S2 * sin_t - cos_t * temp) / (
        POLE_HALF_LENGTH_M * (4.0 / 3.0 - POLE_MASS_KG * cos_t**2 / total_mass)
    )
    x_acc = temp - pole_mass_length * theta_acc * cos_t / total_mass
    return np.array([x_dot, theta_dot, x_acc, theta_acc])


def end_stop(state: NDArray[np.float64]) -> NDArray[np.float64]:
    """The cart held at the track's ends and both speeds saturated at Table 4's ranges."""
    x, theta, x_dot, theta_dot = state
    if abs(x) > TRACK_HALF_M:
        x = math.copysign(TRACK_HALF_M, x)
        if x * x_dot > 0:  # only the outward motion stops; it may leave the stop inwards
            x_dot = 0.0
    x_dot = min(max(x_dot, -CART_SPEED_MAX_M_S), CART_SPEED_MAX_M_S)
    theta_dot = min(max(theta_dot, -POLE_SPEED_MAX_RAD_S), POLE_SPEED_MAX_RAD_S)
    return np.array([x, theta, x_dot, theta_dot])


def step_state(state: NDArray[np.float64], force_n: float) -> NDArray[np.float64]:
    """``state`` one control step (``STEP_S``) later: RK4 sub-steps, then the end stops."""
    h = STEP_S / SUBSTEPS
    s = np.asarray(state, dtype=np.float64)
    for _ in range(SUBSTEPS):
        k1 = derivatives(s, force_n)
        k2 = derivatives(s + h / 2 * k1, force_n)
        k3 = derivatives(s + h / 2 * k2, force_n)
        k4 = derivatives(s + h * k3, force_n)
        s = end_stop(s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
    return s


def wrap_angle(theta_rad: float) -> float:
    """``theta_rad`` in [−π, π) (0 upright)."""
    return (theta_rad + math.pi) % (2 * math.pi) - math.pi


def reward(state: NDArray[np.float64]) -> float:
    """Eq. 8 on ``state`` = (x, θ, ẋ, θ̇): −2x² − 0.1ẋ² − θ² − 0.1θ̇², θ wrapped (GRL)."""
    x, theta, x_dot, theta_dot = state
    return -2 * x**2 - 0.1 * x_dot**2 - wrap_angle(theta) ** 2 - 0.1 * theta_dot**2


def observe(state: NDArray[np.float64]) -> NDArray[np.float32]:
    """(x, cos θ, sin θ, ẋ, θ̇): Table 4's variables, the angle as cos and sin."""
    x, theta, x_dot, theta_dot = state
    return np.array([x, math.cos(theta), math.sin(theta), x_dot, theta_dot], np.float32)


class CartPoleSwingupEnv(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """Swing the pole up from hanging down and balance it, pushing the cart with ±15 N.

    The reward of a step is Eq. 8 on the state it ends in (GRL: ``potential(next)``); the
    episode is truncated by the registered time limit (200 steps), never terminated.
    """

    def __init__(self) -> None:
        self.action_space = gym.spaces.Box(-FORCE_MAX_N, FORCE_MAX_N, (1,), np.float32)
        high = np.array(
            [TRACK_HALF_M, 1.0, 1.0, CART_SPEED_MAX_M_S, POLE_SPEED_MAX_RAD_S], np.float32
        )
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.state = np.array([0.0, math.pi, 0.0, 0.0])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        theta = math.pi + self.np_random.uniform(-START_SPREAD_RAD, START_SPREAD_RAD)
        self.state = np.array([0.0, theta, 0.0, 0.0])
        return observe(self.state), {}

    def step(
        self, action: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        force = float(
            np.clip(np.asarray(action, np.float64).reshape(-1)[0], -FORCE_MAX_N, FORCE_MAX_N)
        )
        if not math.isfinite(force):
            raise ValueError(f"the force must be finite, got {action!r}")
        self.state = step_state(self.state, force)
        return observe(self.state), reward(self.state), False, False, {}


if ENV_ID not in gym.registry:
    gym.register(
        ENV_ID, entry_point=f"{__name__}:CartPoleSwingupEnv", max_episode_steps=EPISODE_STEPS
    )
