"""Seed 001's shared-memory training modes on the vectorised CityLearn env.

``trainer.action_ensemble`` trains seed 001's modes on any Gymnasium env; this is the same on the
fold's 5 source buildings (train split), stepping in lockstep every hour, with the CityLearn DDPG's
reward (``trainer.deterministic.DeterministicTrainer``: the z-scored price and emission components
times c_r, then each member's ``MemberSpec.reward_scale``), observation z-score, OU noise and
per-pass test on the fold's 10 target buildings (``trainer.evaluation.evaluate_ensemble``).

* ``alternately_persistent``: member k = pass mod N acts in all 5 buildings for the whole pass;
  every member learns from the one shared memory of every building's transitions.
* ``online``: the aggregate of all members (``bundles.aggregation.aggregate``) acts in every
  building at every hour; every member learns from the shared memory.
* ``independent`` is ``DeterministicTrainer`` itself (own building copies and rows per member).

Which policy acts is ``action_ensemble.shared_action``, the Gymnasium trainer's own rule. The
aggregate is taken within the bundle's action bounds (``export.ACTION_SPEC``: [−1, 1] of the
capacity), so density's ``radius_scaled`` = 0.025 is the raw radius 0.025 that the service and
``evaluate_ensemble`` use on a CityLearn bundle: the Online policy trained is the one tested.

    config = DDPGConfig(members=3, episodes=3 * 10)  # 10 passes: a pass counts N episodes
    trainer = SharedMemoryTrainer(config, specs, "online", "data_center")
    result = run_training(trainer, None, None)  # trainer.members
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from clients.sim.splits import sources
from trainer.action_ensemble import aggregate_actions, shared_action
from trainer.config import DDPGConfig
from trainer.deterministic import DeterministicTrainer
from trainer.evaluation import evaluate_ensemble
from trainer.export import ACTION_SPEC
from trainer.member_specs import MemberSpec

SHARED_MODES: tuple[str, ...] = ("alternately_persistent", "online")
"""Seed 001's modes with one shared replay memory and one acting policy."""

ALL_STRATEGIES: tuple[str, ...] = ("mean", "data_center", "density")
"""Seed 001's three aggregations; AP runs are tested with each."""

DENSITY_RADIUS_SCALED = 0.025
"""Seed 001's density radius r on actions scaled to [−1, 1]."""

ACTION_BOUNDS = (np.asarray(ACTION_SPEC["low"]), np.asarray(ACTION_SPEC["high"]))
"""The CityLearn bundle's action bounds, which the service aggregates (and scales density) in."""


class SharedMemoryTrainer(DeterministicTrainer):
    """N differently tuned DDPG members sharing one replay memory and one acting policy.

    Args:
        config: the CityLearn DDPG settings shared by all members (fold, c_a, c_r, τ, OU noise,
            observation steps, updates per hour, buffer); ``members`` must equal ``len(specs)``,
            and a pass counts N episodes as in every member trainer, so ``episodes / members``
            passes are run (one acting policy each).
        specs: one :class:`MemberSpec` per member.
        mode: ``alternately_persistent`` or ``online``.
        strategy: the aggregation that acts in ``online`` training.
        test_strategies: aggregations tested after every learning pass (default: all three for
            AP, ``strategy`` for Online: the policy it trained).
    """

    def __init__(
        self,
        config: DDPGConfig,
        specs: Sequence[MemberSpec],
        mode: str,
        strategy: str = "mean",
        test_strategies: tuple[str, ...] | None = None,
    ) -> None:
        if mode not in SHARED_MODES:
            raise ValueError(f"mode must be one of {SHARED_MODES}, got {mode!r}")
        if strategy not in ALL_STRATEGIES:
            raise ValueError(f"strategy must be one of {ALL_STRATEGIES}, got {strategy!r}")
        super().__init__(config, specs, copies=1)
        self.mode, self.strategy = mode, strategy
        if test_strategies is None:
            test_strategies = ALL_STRATEGIES if mode == "alternately_persistent" else (strategy,)
        self.test_strategies = test_strategies

    def combine(self, proposals: np.ndarray) -> np.ndarray:
        """The Online aggregate ``[E, 1]`` of the members' ``proposals [E, N, 1]``."""
        return aggregate_actions(proposals, self.strategy, ACTION_BOUNDS, DENSITY_RADIUS_SCALED)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Uniform during the observation steps, then the mode's policy + c_a·OU, clipped."""
        if self.rewards is None:
            return super().act(obs)
        proposals, _ = self.learner.members_fn()(obs)
        action = shared_action(proposals, self.mode, self.passes_done, self.combine)
        c_a = self.config.action_scale
        return np.clip(action + self.noise.sample(self.rng), -c_a, c_a).astype(np.float32)

    def sample_rows(self) -> np.ndarray:
        """``[N, batch]`` rows drawn uniformly from the whole shared memory for every member."""
        size = (self.config.members, self.batch_size)
        return np.asarray(self.rng.integers(0, self.buffer.size, size=size))


def member_train_costs(trainer: DeterministicTrainer, max_steps: int = 0) -> list[float]:
    """Each member alone, without noise, on the fold's source buildings' train split.

    The grid's ranking metric: a training metric, it never looks at the target buildings or the
    test months. Each member is one single-member ``evaluate_ensemble`` (mean of one = itself).
    """
    members = trainer.learner.members_fn()
    buildings = sources(trainer.config.fold)

    def only(m: int) -> Callable[[np.ndarray], tuple[np.ndarray, None]]:
        return lambda obs: (members(obs)[0][:, m : m + 1], None)

    return [
        evaluate_ensemble(only(m), buildings, "train", ("mean",), max_steps).scores["mean"]
        for m in range(trainer.config.members)
    ]
