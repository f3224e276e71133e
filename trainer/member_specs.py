"""Differently tuned DDPG members (seed 001, §3.2 and Tables 1–2), without torch.

A :class:`MemberSpec` is one member's hyperparameters; the deterministic core
(``trainer.deterministic``) trains members of different specs side by side. :func:`pendulum_grid`
is the small grid searched on Pendulum-v1, :func:`rank_specs` orders its configurations by the
seed's metric (mean of the last 10 episode returns), and :func:`seed_groups` builds the seed's
groups from that ranking: *3 best*, *mostly good* (12 best + 4 worst) and *mostly bad* (4 best +
12 worst).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

LAST_EPISODES = 10
"""Seed 001's metric: the mean of the last 10 accumulated episode rewards of a run."""

GROUPS: dict[str, tuple[int, int]] = {
    "3_best": (3, 0),
    "mostly_good": (12, 4),
    "mostly_bad": (4, 12),
}
"""Seed 001's Table 2: (best, worst) configurations in each group."""


@dataclass(frozen=True)
class MemberSpec:
    """One member's hyperparameters (seed 001's Table 1; its range after each field)."""

    gamma: float = 0.99
    """Discount factor (0.98 or 0.99)."""
    reward_scale: float = 0.1
    """Factor applied to the environment's reward before learning (0.001, 0.1 or 1)."""
    target_interval: int = 1
    """Actor updates between soft target updates with τ (seed: 10 or 100, see the study README)."""
    actor_learning_rate: float = 1e-4
    """Adam learning rate of the actor (0.0001 or 0.001)."""
    critic_learning_rate: float = 1e-3
    """Adam learning rate of the critic (0.0001 or 0.001)."""
    batch_size: int = 64
    """Transitions per minibatch (32 to 512)."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Widths of the actor's and the critic's hidden layers (50 to 400)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if (
            self.reward_scale <= 0.0
            or min(self.actor_learning_rate, self.critic_learning_rate) <= 0
        ):
            raise ValueError("reward_scale and learning rates must be > 0")
        if self.target_interval < 1 or self.batch_size < 1:
            raise ValueError("target_interval and batch_size must be >= 1")
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            raise ValueError(f"hidden_sizes must be positive widths, got {self.hidden_sizes}")

    def label(self) -> str:
        """A short stable name, e.g. ``g0.99_rs0.1_ti1_alr0.0001_clr0.001_b64_h64x64``."""
        hidden = "x".join(str(h) for h in self.hidden_sizes)
        return (
            f"g{self.gamma}_rs{self.reward_scale}_ti{self.target_interval}"
            f"_alr{self.actor_learning_rate}_clr{self.critic_learning_rate}"
            f"_b{self.batch_size}_h{hidden}"
        )

    def as_dict(self) -> dict[str, Any]:
        """Plain data (JSON)."""
        return dataclasses.asdict(self) | {"hidden_sizes": list(self.hidden_sizes)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MemberSpec:
        """Inverse of :meth:`as_dict`."""
        fields: dict[str, Any] = dict(data) | {"hidden_sizes": tuple(data["hidden_sizes"])}
        return cls(**fields)


def pendulum_grid() -> list[MemberSpec]:
    """24 configurations: discount × reward scale × actor learning rate × layer width.

    Seed 001 froze one hyperparameter at a time; a full grid over four of Table 1's rows is as
    cheap here and ranks every combination. Batch size, critic learning rate and the target
    interval stay at one value each (the study README says why).
    """
    grid = itertools.product((0.98, 0.99), (0.001, 0.1, 1.0), (1e-3, 1e-4), ((32, 32), (64, 64)))
    return [
        MemberSpec(gamma=g, reward_scale=rs, actor_learning_rate=lr, hidden_sizes=h)
        for g, rs, lr, h in grid
    ]


def rank_specs(scores: Sequence[float]) -> list[int]:
    """Indices of configurations, best (highest score) first; equal scores keep grid order."""
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    return [int(i) for i in order]


def seed_groups(ranking: Sequence[int]) -> dict[str, list[int]]:
    """Seed 001's groups (Table 2) as configuration indices, best first then worst first.

    Raises:
        ValueError: the ranking is shorter than a group, or best and worst would overlap.
    """
    groups: dict[str, list[int]] = {}
    for name, (best, worst) in GROUPS.items():
        if best + worst > len(ranking):
            raise ValueError(
                f"group {name} needs {best + worst} configurations, got {len(ranking)}"
            )
        worst_part = list(ranking[len(ranking) - worst :]) if worst else []
        groups[name] = [*ranking[:best], *worst_part[::-1]]
    return groups


def last_episodes_mean(returns: Sequence[float]) -> float:
    """Seed 001's score of a run: the mean of its last :data:`LAST_EPISODES` episode returns."""
    if not returns:
        raise ValueError("a run without episodes has no score")
    return float(np.mean(returns[-LAST_EPISODES:]))


MODES: tuple[str, ...] = ("independent", "alternately_persistent", "online")
"""Seed 001's policy selection in training (§3.1), and independent members (no sharing)."""


@dataclass(frozen=True)
class ActionEnsembleConfig:
    """Hyperparameters of an action-ensemble run (``trainer.action_ensemble``) shared by all
    members; what differs per member is its :class:`MemberSpec`."""

    env_id: str = "Pendulum-v1"
    """Any Gymnasium environment with a continuous (Box) action space."""
    mode: str = "online"
    """``independent`` (own env and transitions per member), ``alternately_persistent`` (member
    k = episode mod N acts for a whole episode) or ``online`` (the aggregate of all members acts at
    every step); in the last two all members learn from one shared replay memory."""
    strategy: str = "data_center"
    """The aggregation that acts in ``online`` training (mean, data_center or density)."""
    test_strategies: tuple[str, ...] = ("mean", "data_center", "density")
    """Aggregations tested after every episode (``online`` tests only ``strategy``, the policy it
    trained; ``independent`` tests every member on its own)."""
    episodes: int = 40
    """Training episodes, the observation steps included."""
    max_episode_steps: int = 0
    """If positive, the env's time limit in steps (``gym.make``'s ``max_episode_steps``; tests)."""
    observation_steps: int = 1000
    """Steps of uniform random actions before learning (seed 001: 1000); the observation z-score
    is fitted on them."""
    updates_per_step: int = 1
    """Minibatch updates of every member per environment step (seed 001's "replay steps")."""
    buffer_size: int = 1_000_000
    """Replay memory per environment, in transitions (seed 001: 10^6)."""
    tau: float = 0.01
    """Soft target update rate (seed 001: 0.01)."""
    ou_theta: float = 0.15
    """θ of the Ornstein–Uhlenbeck exploration noise (seed 001: 0.15)."""
    ou_sigma: float = 0.3
    """σ of the OU noise in units of the action's half range (seed 001: 1.0 V of its 3 V, 1/3)."""
    density_radius_scaled: float = 0.025
    """Density's r on actions scaled to [−1, 1] (seed 001: 0.025)."""
    seed: int = 0
    """Seed of torch, numpy and the environments' resets."""
    torch_threads: int = 1
    """Threads torch may use; 1 because the machines are shared."""
    twin_critics: bool = False
    """DDPG (seed 001): one critic per member."""
    policy_delay: int = 1
    """DDPG: an actor step after every critic step."""
    target_policy_noise: float = 0.0
    """DDPG: no target smoothing."""
    target_noise_clip: float = 0.0
    """DDPG: no target smoothing."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.episodes < 1 or self.observation_steps < 1 or self.updates_per_step < 1:
            raise ValueError("episodes, observation_steps and updates_per_step must be >= 1")
        if self.buffer_size < 1 or not 0.0 < self.tau <= 1.0:
            raise ValueError("buffer_size must be >= 1 and tau in (0, 1]")
