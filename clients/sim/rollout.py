"""Run the simulator over a split: a policy in closed loop (`run_policy`), actions in open loop.

`run_policy` is the one closed-loop loop of Chorus: `chorus simulate`, the in-process reference of
`chorus drive` (`clients.drive.simulate_policy`), the protocol's rule baselines
(`trainer.evaluation.evaluate_policy`) and the trainers' zero-shot tests of their ensembles
(`trainer.evaluation.evaluate_ensemble`) all call it, so a policy scores the same everywhere.
`rollout` is `run_policy` with the actions given in advance (docs/design.md §4).

This module sits above `clients.sim.vec_env`, which sits above the physics of `clients.sim.battery`,
so neither of those has to import the other back.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from clients.sim.baselines import BatchPolicy
from clients.sim.costs import Costs
from clients.sim.vec_env import VecBatteryEnv

FloatArray = NDArray[np.float64]

RowObserver = Callable[[VecBatteryEnv, NDArray[np.float32], FloatArray], None]
"""``observe(env, obs [E, 28], action [E])`` after each row: `action` is what acted on that row."""


def run_policy(
    env: VecBatteryEnv,
    policy: BatchPolicy,
    *,
    hours: int | None = None,
    observe: RowObserver | None = None,
) -> Costs:
    """Reset `env` and run `policy` closed-loop on all its environments at once.

    Args:
        env: the environments; `run_policy` resets it first.
        policy: ``policy(obs [E, 28]) -> action [E]`` (fractions of capacity), e.g. a
            `clients.sim.baselines` rule.
        hours: stop after this many decisions; None runs the whole split (`env.episode_length`).
        observe: called after `reset` (with zero actions: the first row is uncontrolled) and after
            every step, e.g. to write a trajectory.

    Returns:
        Per-environment costs of the rows simulated, the uncontrolled first one included.
    """
    steps = env.episode_length if hours is None else min(hours, env.episode_length)
    obs = env.reset()
    action = np.zeros(env.num_envs)
    if observe is not None:
        observe(env, obs, action)
    for _ in range(steps):
        action = np.asarray(policy(obs), dtype=np.float64)
        obs = env.step(action).obs
        if observe is not None:
            observe(env, obs, action)
    return env.costs()


@dataclass(frozen=True)
class RolloutResult:
    """An open-loop replay of one building over one split (docs/design.md §4)."""

    soc: FloatArray
    """SoC at the end of each row of the split."""
    net_kwh: FloatArray
    """Net electricity consumption of each row."""
    price_cost: float
    emission_cost: float
    noop_price_cost: float
    noop_emission_cost: float

    @property
    def score(self) -> float:
        """½(C_price / C_price^noop + C_emission / C_emission^noop) — paper eq. 1."""
        return 0.5 * (
            self.price_cost / self.noop_price_cost + self.emission_cost / self.noop_emission_cost
        )


def rollout(building: int, split: str, actions: ArrayLike) -> RolloutResult:
    """Replay `actions` on `building` over `split`, from the initial state.

    Args:
        building: building number 1..17.
        split: "train", "test" or "full".
        actions: one float per data row of the split; ``actions[t]`` acts on row t, and
            ``actions[0]`` is ignored because the first row is uncontrolled.

    Raises:
        ValueError: if `actions` has the wrong length or a non-finite entry.
    """
    env = VecBatteryEnv([building], split)
    sequence = np.asarray(actions, dtype=np.float64)
    if sequence.shape != (env.episode_length + 1,):
        raise ValueError(
            f"actions must have one entry per row of split {split!r} "
            f"({env.episode_length + 1}), got shape {sequence.shape}"
        )
    soc: list[float] = []
    net_kwh: list[float] = []

    def replay(obs: NDArray[np.floating]) -> FloatArray:
        # The observation after reset is row 0 (t = 0); the action chosen on it acts on row 1.
        return sequence[env.t + 1 : env.t + 2]

    def record(current: VecBatteryEnv, obs: NDArray[np.float32], action: FloatArray) -> None:
        soc.append(float(current.soc[0]))
        net_kwh.append(float(current.net_kwh[0]))

    costs = run_policy(env, replay, observe=record)
    return RolloutResult(
        soc=np.array(soc),
        net_kwh=np.array(net_kwh),
        price_cost=float(costs.price_cost[0]),
        emission_cost=float(costs.emission_cost[0]),
        noop_price_cost=float(costs.noop_price_cost[0]),
        noop_emission_cost=float(costs.noop_emission_cost[0]),
    )
