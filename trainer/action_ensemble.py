"""Seed 001's action ensembles: DDPG members trained together on any Gymnasium continuous env.

The three ways members meet the environment during training (seed 001, §3.1):

* ``independent``: member n acts in its own copy of the env and learns only from its own
  transitions (what ``trainer.deterministic``'s DDPG does on CityLearn).
* ``alternately_persistent``: one env; member k = episode mod N acts for the whole episode (plus
  exploration noise); every member learns from the one shared replay memory. At test time the
  aggregate of all members acts (seed: "in the testing phase, at each step, the action
  aggregation technique is applied"), so one run is tested with every aggregation.
* ``online``: one env; at every step the aggregate (mean, data center or density) of all members'
  actions, plus exploration noise, acts; every member learns from the shared memory.

The members are the deterministic core's (``trainer.deterministic``) with one
``trainer.member_specs.MemberSpec`` each, so differently tuned members (widths, discount, reward
scale, learning rates, batch size, target interval) still train in one stacked update. The first
``observation_steps`` steps act uniformly at random and fit the observation z-score; afterwards
every step is followed by ``updates_per_step`` updates of every member. After every episode the
current policy is tested for one episode without noise: the seed's metric is the mean of a run's
last 10 such returns (``member_specs.last_episodes_mean``).

    trainer = ActionEnsembleTrainer(ActionEnsembleConfig(mode="online"), pendulum_grid()[:3])
    history = trainer.train()
    export_bundle(trainer, Path("models/pendulum"), name="pendulum", version="1")
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from bundles.aggregation import aggregate
from bundles.heterogeneous import write_bundle_v2
from bundles.stacked import numpy_forward
from trainer.deterministic import DeterministicLearner, MemberBatch, OrnsteinUhlenbeck
from trainer.export import PARITY_ATOL, probe_observations
from trainer.member_specs import ActionEnsembleConfig, MemberSpec
from trainer.networks import zscore_statistics

ENV_NAMES: dict[str, dict[str, Any]] = {
    "Pendulum-v1": {
        "observation": {
            "names": ["cos_theta", "sin_theta", "angular_velocity"],
            "units": ["", "", "rad/s"],
        },
        "action": {"names": ["torque"], "units": ["N m"]},
    },
}
"""Observation and action names of envs we know; others get ``obs_i`` / ``action_i``."""


@dataclass(frozen=True)
class CoreSettings:
    """The deterministic core's switches (``deterministic.CoreConfig``) for N DDPG members."""

    members: int
    tau: float
    twin_critics: bool
    policy_delay: int
    target_policy_noise: float
    target_noise_clip: float


def aggregate_actions(
    proposals: np.ndarray,
    strategy: str,
    bounds: tuple[np.ndarray, np.ndarray],
    radius_scaled: float,
) -> np.ndarray:
    """The ensemble's ``[E, D]`` action from every member's ``proposals [E, N, D]``.

    ``bounds`` are the actions' ``(low [D], high [D])``: the service's ``aggregate`` clips to
    them, and density's kernel radius ``radius_scaled`` is on actions scaled to [−1, 1] by them
    (seed 001's r = 0.025).
    """
    params = {"radius_scaled": radius_scaled} if strategy == "density" else None
    return aggregate(strategy, proposals, None, params, action_bounds=bounds).action


def shared_action(
    proposals: np.ndarray,
    mode: str,
    episode: int,
    combine: Callable[[np.ndarray], np.ndarray],
) -> np.ndarray:
    """The noise-free action ``[E, D]`` of seed 001's acting policy in a shared-memory mode.

    Args:
        proposals: every member's action in every env, ``[E, N, D]``.
        mode: ``alternately_persistent`` (member k = ``episode`` mod N acts in every env for the
            whole episode) or ``online`` (the aggregate of all members acts).
        episode: the training episode (pass) being run, from 0.
        combine: the online aggregation, ``proposals → [E, D]`` (e.g. :func:`aggregate_actions`).

    Both the Gymnasium trainer (:class:`ActionEnsembleTrainer`) and the CityLearn one
    (``research.seed001.citylearn_ensemble``) act through this function, so the modes mean one
    thing."""
    if mode == "alternately_persistent":
        return proposals[:, episode % proposals.shape[1]]
    if mode == "online":
        return combine(proposals)
    raise ValueError(f"{mode!r} is not a shared-memory mode (alternately_persistent, online)")


class ColumnReplay:
    """Ring buffers of transitions, one column per environment (shared memory: one column).

    Member n samples from column n mod E, so with E = N each member sees only its own env and
    with E = 1 every member sees every member's transitions.
    """

    def __init__(self, capacity: int, envs: int, obs_dim: int, action_dim: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, envs, obs_dim), np.float32)
        self.action = np.zeros((capacity, envs, action_dim), np.float32)
        self.reward = np.zeros((capacity, envs), np.float32)
        self.continues = np.zeros((capacity, envs), np.float32)
        self.next_obs = np.zeros((capacity, envs, obs_dim), np.float32)
        self.pos = np.zeros(envs, np.int64)
        self.size = np.zeros(envs, np.int64)

    def add(
        self,
        columns: np.ndarray,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        terminated: np.ndarray,
        next_obs: np.ndarray,
    ) -> None:
        """One transition in each of ``columns`` (rows of the other arrays, in that order)."""
        rows = self.pos[columns]
        self.obs[rows, columns], self.action[rows, columns] = obs, action
        self.reward[rows, columns], self.next_obs[rows, columns] = reward, next_obs
        self.continues[rows, columns] = 1.0 - terminated.astype(np.float32)
        self.pos[columns] = (rows + 1) % self.capacity
        self.size[columns] = np.minimum(self.size[columns] + 1, self.capacity)

    def sample(self, rng: np.random.Generator, members: int, batch: int) -> MemberBatch:
        """``batch`` transitions per member, member-major, uniformly from its column."""
        columns = np.arange(members) % self.obs.shape[1]
        rows = (rng.random((members, batch)) * self.size[columns, None]).astype(np.int64)
        cols = np.broadcast_to(columns[:, None], rows.shape)
        return MemberBatch(
            torch.from_numpy(self.obs[rows, cols]),
            torch.from_numpy(self.action[rows, cols]),
            torch.from_numpy(self.reward[rows, cols]),
            torch.from_numpy(self.next_obs[rows, cols]),
            continues=torch.from_numpy(self.continues[rows, cols]),
        )


class ActionEnsembleTrainer:
    """N differently tuned DDPG members on a Gymnasium env in one of seed 001's modes."""

    def __init__(self, config: ActionEnsembleConfig, specs: list[MemberSpec]) -> None:
        torch.set_num_threads(config.torch_threads)
        torch.manual_seed(config.seed)
        self.config, self.specs = config, list(specs)
        self.rng = np.random.default_rng(config.seed)
        self.members = len(specs)
        env_count = self.members if config.mode == "independent" else 1
        limit = config.max_episode_steps or None  # None: the env's registered time limit
        self.envs = [gym.make(config.env_id, max_episode_steps=limit) for _ in range(env_count)]
        self.test_envs = [
            gym.make(config.env_id, max_episode_steps=limit) for _ in range(env_count)
        ]
        space = self.envs[0].action_space
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(f"{config.env_id} has no continuous (Box) action space")
        self.low = space.low.astype(np.float64)
        self.high = space.high.astype(np.float64)
        self.half_range = (self.high - self.low) / 2.0
        obs_shape = self.envs[0].observation_space.shape
        assert obs_shape is not None and len(obs_shape) == 1, "flat observations only"
        self.obs_dim, self.action_dim = obs_shape[0], self.low.shape[0]
        core = CoreSettings(
            self.members,
            config.tau,
            config.twin_critics,
            config.policy_delay,
            config.target_policy_noise,
            config.target_noise_clip,
        )
        self.learner = DeterministicLearner(
            core, self.obs_dim, self.action_dim, self.specs, (self.low.tolist(), self.high.tolist())
        )
        self.batch_size = max(s.batch_size for s in self.specs)
        self.replay = ColumnReplay(config.buffer_size, env_count, self.obs_dim, self.action_dim)
        self.noise = OrnsteinUhlenbeck(
            (env_count, self.action_dim), config.ou_theta, config.ou_sigma
        )
        self.fitted = False
        self.episodes_done = self.env_steps = self.updates = 0
        self.history: list[dict[str, Any]] = []

    # --- acting ------------------------------------------------------------------------------
    def proposals(self, obs: np.ndarray) -> np.ndarray:
        """Every member's action for every env's observation, ``[E, N, D]``."""
        with torch.no_grad():
            actions = self.learner.actor(torch.as_tensor(obs, dtype=torch.float32))
        return actions.transpose(0, 1).numpy().astype(np.float64)

    def combine(self, proposals: np.ndarray, strategy: str) -> np.ndarray:
        """The ensemble's ``[E, D]`` action; density's radius is on actions scaled to [−1, 1]."""
        bounds = (self.low, self.high)
        return aggregate_actions(proposals, strategy, bounds, self.config.density_radius_scaled)

    def policy_action(self, obs: np.ndarray, episode: int, columns: np.ndarray) -> np.ndarray:
        """The noise-free action of the mode's acting policy in envs ``columns``, ``[E, D]``."""
        proposals = self.proposals(obs)
        if self.config.mode == "independent":  # env c is member c's
            return proposals[np.arange(len(columns)), columns]
        return shared_action(
            proposals,
            self.config.mode,
            episode,
            lambda p: self.combine(p, self.config.strategy),
        )

    def act(self, obs: np.ndarray, columns: np.ndarray) -> np.ndarray:
        """Uniform during the observation steps, then the acting policy plus OU noise, clipped."""
        if not self.fitted:
            return self.rng.uniform(self.low, self.high, (len(obs), self.action_dim))
        action = self.policy_action(obs, self.episodes_done, columns)
        action = action + self.noise.sample(self.rng)[columns] * self.half_range
        return np.clip(action, self.low, self.high)

    # --- one episode -------------------------------------------------------------------------
    def run_episode(self) -> list[float]:
        """Train for one episode in every env; returns each env's undiscounted return."""
        seeds = self.rng.integers(0, 2**31 - 1, len(self.envs))
        obs = np.stack([env.reset(seed=int(s))[0] for env, s in zip(self.envs, seeds, strict=True)])
        self.noise.reset()
        active = np.ones(len(self.envs), bool)
        returns = np.zeros(len(self.envs))
        while active.any():
            columns = np.flatnonzero(active)
            action = self.act(obs[columns], columns)
            steps = [self.envs[c].step(action[i].astype(np.float32)) for i, c in enumerate(columns)]
            next_obs = np.stack([s[0] for s in steps]).astype(np.float32)
            reward = np.array([s[1] for s in steps], np.float64)
            terminated = np.array([s[2] for s in steps])
            ended = terminated | np.array([s[3] for s in steps])
            self.replay.add(columns, obs[columns], action, reward, terminated, next_obs)
            returns[columns] += reward
            obs[columns] = next_obs
            active[columns[ended]] = False
            self.env_steps += 1
            if not self.fitted and self.env_steps >= self.config.observation_steps:
                self.fit_normalization()
            elif self.fitted:
                for _ in range(self.config.updates_per_step):
                    self.learner.update(
                        self.replay.sample(self.rng, self.members, self.batch_size), self.updates
                    )
                    self.updates += 1
        return returns.tolist()

    def fit_normalization(self) -> None:
        """z-score every network's observations with the observation steps' statistics."""
        mean, std = zscore_statistics(
            np.concatenate(
                [self.replay.obs[: self.replay.size[c], c] for c in range(len(self.envs))]
            )
        )
        for net in self.learner.normalizers():
            net.load_statistics(mean, std, np.ones(self.obs_dim, np.float32))
        self.fitted = True

    # --- testing -----------------------------------------------------------------------------
    def test(self) -> dict[str, float]:
        """One noise-free episode per tested policy, all from the same start state.

        ``independent``: ``member_n`` for each member; ``alternately_persistent``: every
        aggregation in ``test_strategies``; ``online``: the aggregation it trains with.
        """
        seed = int(self.rng.integers(0, 2**31 - 1))
        if self.config.mode == "independent":
            returns = self.rollout(lambda o, c: self.policy_action(o, 0, c), seed)
            return {f"member_{n}": r for n, r in enumerate(returns)}
        strategies = (
            (self.config.strategy,) if self.config.mode == "online" else self.config.test_strategies
        )
        return {
            s: self.rollout(lambda o, c, s=s: self.combine(self.proposals(o), s), seed)[0]
            for s in strategies
        }

    def rollout(self, policy: Any, seed: int) -> list[float]:
        """Returns of ``policy`` (``(obs [E, F], env columns [E]) → action [E, D]``) in the
        test envs, in lockstep."""
        obs = np.stack([env.reset(seed=seed)[0] for env in self.test_envs])
        active = np.ones(len(self.test_envs), bool)
        returns = np.zeros(len(self.test_envs))
        while active.any():
            columns = np.flatnonzero(active)
            action = policy(obs[columns], columns)
            for i, c in enumerate(columns):
                next_obs, reward, terminated, truncated, _ = self.test_envs[c].step(
                    action[i].astype(np.float32)
                )
                obs[c], returns[c] = next_obs, returns[c] + float(reward)
                active[c] = not (terminated or truncated)
        return returns.tolist()

    def train(self, on_episode: Any = None) -> list[dict[str, Any]]:
        """Run every remaining episode; one record per episode (train and test returns)."""
        while self.episodes_done < self.config.episodes:
            start = time.perf_counter()
            train_returns = self.run_episode()
            record: dict[str, Any] = {
                "episode": self.episodes_done,
                "env_steps": self.env_steps,
                "updates": self.updates,
                "train_return": train_returns,
                "test_return": self.test(),
            }
            self.episodes_done += 1
            record["seconds"] = time.perf_counter() - start
            self.history.append(record)
            if on_episode is not None:
                on_episode(record)
        return self.history


def env_names(env_id: str, obs_dim: int, action_dim: int) -> dict[str, dict[str, list[str]]]:
    """The manifest's observation and action names and units for ``env_id``."""
    known = ENV_NAMES.get(env_id)
    if known is not None:
        return {"observation": dict(known["observation"]), "action": dict(known["action"])}
    return {
        "observation": {"names": [f"obs_{i}" for i in range(obs_dim)], "units": [""] * obs_dim},
        "action": {"names": [f"action_{i}" for i in range(action_dim)]},
    }


def export_bundle(
    trainer: ActionEnsembleTrainer,
    out_dir: Path,
    *,
    name: str,
    version: str,
    default_strategy: str = "data_center",
    training: dict[str, Any] | None = None,
) -> Path:
    """Write the members as one format 2 bundle (``bundles.heterogeneous.write_bundle_v2``).

    The members are one stacked part padded to the widest member (a padded unit's incoming
    weights and bias are 0, so it outputs exactly 0); each member's manifest entry carries its
    true ``hidden_sizes``. The numpy reference the graph is checked against must first equal the
    torch members.

    Raises:
        ValueError: numpy and torch differ by more than ``PARITY_ATOL``, or a format 2 check
            failed; nothing written.
    """
    weights = trainer.learner.actor.weights()
    probe = probe_observations(weights)
    reference, _ = numpy_forward(weights, probe)
    torch_actions, _ = trainer.learner.members_fn()(probe)
    error = float(np.abs(reference - torch_actions).max())
    if not error <= PARITY_ATOL:
        raise ValueError(f"the exported weights differ from torch by {error:.3g}; nothing written")
    names = env_names(trainer.config.env_id, trainer.obs_dim, trainer.action_dim)
    action = {
        "names": names["action"]["names"],
        "low": trainer.low.tolist(),
        "high": trainer.high.tolist(),
    }
    provenance = {
        "env_id": trainer.config.env_id,
        "algorithm": "ddpg",
        "mode": trainer.config.mode,
        "strategy": trainer.config.strategy,
        "episodes": trainer.episodes_done,
        "member_specs": [s.as_dict() for s in trainer.specs],
        "parity_max_abs_error": error,
    } | dict(training or {})
    members = [
        {"algorithm": "ddpg", "seed": trainer.config.seed, "hidden_sizes": list(s.hidden_sizes)}
        for s in trainer.specs
    ]
    return write_bundle_v2(
        out_dir,
        [weights],
        name=name,
        version=version,
        observation=names["observation"],
        action=action,
        members=members,
        default_strategy=default_strategy,
        training=provenance,
        probe=probe,
    )
