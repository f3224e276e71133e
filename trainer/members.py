"""What every ensemble trainer (SAC, DDPG, TD3, PPO) shares: run state, z-scores, pass records.

An N-member ensemble of one algorithm trains like this: every member acts in its own copies of
the fold's 5 source buildings (env ``e`` runs building ``e // N`` for member ``e % N``), the reward
is ½(r̂_price + r̂_emission) z-scored from random exploration and scaled by c_r, one pass of all N
members counts as N episodes, and after every learning pass the ensemble is tested zero-shot on
the fold's 10 target buildings. SAC's members share a critic and a replay buffer
(``trainer.sac``); DDPG's, TD3's and PPO's are independent: nothing (critic, transitions, loss) is
shared.

:class:`MemberTrainer` holds that common state; an algorithm subclasses it with its ``learner`` and
``run_pass`` (and its own checkpointed ``extra_state``); :func:`run_training` drives any of them,
resuming from its checkpoint. :func:`export_members` writes a member ensemble as bundle format 1.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np
import onnx
import torch
from torch import nn

from bundles.stacked import StackedActorWeights, build_ensemble_onnx, write_bundle
from clients.guard import discharge_guard
from clients.sim.costs import RewardNormalizer, ratio_of_sums_score
from clients.sim.splits import sources, targets
from clients.sim.vec_env import VecBatteryEnv, VecStep
from trainer.checkpoint import (
    CHECKPOINT_NAME,
    load_checkpoint,
    numpy_rng_state,
    restore_numpy_rng,
    save_checkpoint,
)
from trainer.config import config_from_dict
from trainer.evaluation import (
    EVALUATION_STRATEGIES,
    SOURCE_COST_PREFIX,
    EnsembleEvaluation,
    MembersFn,
    evaluate_ensemble,
    subset_costs,
)
from trainer.export import (
    ACTION_SPEC,
    PARITY_ATOL,
    data_provenance,
    parity_error,
    probe_observations,
)
from trainer.networks import ZScore, observation_mask, zscore_statistics
from trainer.replay import ReplayBuffer

DETERMINISTIC_STRATEGIES: tuple[str, ...] = ("mean", "data_center")
"""Aggregations evaluated for members without σ (seed 001's mean and data center)."""


_DOMAIN_STREAM = 0xD0  # second seed word of the domain-randomisation RNG


class MemberConfig(Protocol):
    """The fields every member trainer's config has (``trainer.config``), read-only."""

    algorithm: ClassVar[str]

    @property
    def seed(self) -> int: ...
    @property
    def fold(self) -> int: ...
    @property
    def members(self) -> int: ...
    @property
    def reward_scale(self) -> float: ...
    @property
    def ignored_observations(self) -> tuple[str, ...]: ...
    @property
    def max_pass_steps(self) -> int: ...
    @property
    def torch_threads(self) -> int: ...
    @property
    def load_scale_range(self) -> tuple[float, float]: ...
    @property
    def pv_scale_range(self) -> tuple[float, float]: ...
    @property
    def randomizes_domain(self) -> bool: ...
    @property
    def discharge_guard(self) -> float | None: ...
    @property
    def total_passes(self) -> int:
        """Passes until the episode budget is spent."""
        ...


class OffPolicyConfig(MemberConfig, Protocol):
    """A replay-buffer trainer's config (SAC, DDPG, TD3): also its update rate."""

    @property
    def updates_per_step(self) -> float: ...


class Learner(Protocol):
    """An algorithm's networks and optimisers, checkpointed as tensors."""

    @property
    def actor(self) -> nn.Module:
        """The stacked members a finished run returns."""
        ...

    def normalizers(self) -> Sequence[ZScore]:
        """Every network's observation z-score."""
        ...

    def members_fn(self) -> MembersFn:
        """The ensemble as the evaluation's ``obs [B, F] → (actions, sigma | None) [B, N, D]``."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Networks and optimisers."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what ``state_dict`` saved."""
        ...


@dataclass
class TrainResult:
    """What a finished (or resumed and finished) run of any trainer returns."""

    config: MemberConfig
    actor: nn.Module
    """The stacked members (``deterministic.DeterministicActor`` or ``networks.StackedActor``)."""
    history: list[dict[str, Any]]
    """One record per pass, namespaced keys (``charts/test_cost/mean``, ``losses/critic``…)."""
    observation_names: tuple[str, ...]
    observation_units: tuple[str, ...]


def training_buildings(config: MemberConfig) -> tuple[int, ...]:
    """The buildings a run trains on: the config's ``buildings`` subset, else the fold's 5.

    Only DDPG/TD3 configs have ``buildings`` (specialised members) so far; SAC's and PPO's train on
    all 5.
    """
    return tuple(getattr(config, "buildings", ())) or sources(config.fold)


class MemberTrainer:
    """Run state between passes; ``train`` drives a subclass and checkpoints it after every pass.

    Subclasses set ``self.learner`` and implement :meth:`run_pass`, calling
    :meth:`fit_normalization` once exploration data is in and :meth:`finish_pass` at its end.
    """

    learner: Learner
    stochastic: bool

    def __init__(self, config: MemberConfig, copies: int | None = None) -> None:
        torch.set_num_threads(config.torch_threads)
        torch.manual_seed(config.seed)
        self.config = config
        self.rng = np.random.default_rng(config.seed)
        # One copy of the buildings per member; seed 001's shared modes run one acting policy.
        copies = config.members if copies is None else copies
        self.env = VecBatteryEnv(training_buildings(config), "train", copies=copies)
        self.test_strategies = evaluation_strategies(self.stochastic)
        """The aggregations tested after every learning pass (none: no test)."""
        self.steps_per_pass = self.env.episode_length
        if config.max_pass_steps > 0:
            self.steps_per_pass = min(self.steps_per_pass, config.max_pass_steps)
        self.obs_mask = observation_mask(self.env.observation_names, config.ignored_observations)
        self.rewards: RewardNormalizer | None = None  # fitted once exploration data is in
        # Its own stream, so that runs without domain randomisation draw exactly as before.
        self.domain_rng = np.random.default_rng([config.seed, _DOMAIN_STREAM])
        self.passes_done = 0
        self.updates = 0
        self.env_steps = 0
        self.history: list[dict[str, Any]] = []

    def reset_env(self) -> np.ndarray:
        """Start a training pass: the env's reset, with this pass's load and PV factors drawn
        log-uniformly per environment when the config randomises the domain."""
        if not self.config.randomizes_domain:
            return self.env.reset()
        n = self.env.num_envs
        load, pv = (
            np.exp(self.domain_rng.uniform(np.log(low), np.log(high), size=n))
            for low, high in (self.config.load_scale_range, self.config.pv_scale_range)
        )
        return self.env.reset(load_scale=load, pv_scale=pv)

    def step_env(self, obs: np.ndarray, action: np.ndarray) -> VecStep:
        """Send ``action [E, 1]``, the answer to ``obs [E, F]``, to the battery: through the
        discharge guard first when the config trains behind it (the guard is part of the
        environment, so the replay keeps the members' own actions)."""
        share = self.config.discharge_guard
        if share is not None:
            action = discharge_guard(action, obs, share)
        return self.env.step(action)

    def member_major(self, rows: np.ndarray) -> torch.Tensor:
        """Env rows ``[E, F]`` as ``[N, buildings, F]`` (env e: building e // N, member e % N)."""
        n = self.config.members
        return torch.as_tensor(rows).reshape(-1, n, rows.shape[-1]).transpose(0, 1)

    @staticmethod
    def env_major(values: torch.Tensor) -> np.ndarray:
        """Member-major ``[N, buildings, D]`` back to env rows ``[E, D]``."""
        return values.transpose(0, 1).reshape(-1, values.shape[-1]).numpy()

    def fit_normalization(
        self, obs: np.ndarray, reward_price: np.ndarray, reward_emission: np.ndarray
    ) -> None:
        """z-score statistics of the exploration data for every network, and the reward's."""
        mean, std = zscore_statistics(obs)
        for net in self.learner.normalizers():
            net.load_statistics(mean, std, self.obs_mask)
        self.rewards = RewardNormalizer.fit(
            reward_price, reward_emission, scale=self.config.reward_scale
        )

    def run_pass(self) -> dict[str, Any]:
        """Run every member once through the training data; returns the pass's record."""
        raise NotImplementedError

    def finish_pass(self, losses: dict[str, list[float]], start_s: float) -> dict[str, Any]:
        """Count the pass and log it: train costs per member, losses, and (once learning) test."""
        self.passes_done += 1
        costs = self.env.costs()
        copies = self.env.copies  # one per member, or one for a shared acting policy
        member_scores = [
            ratio_of_sums_score(subset_costs(costs, slice(m, None, copies))) for m in range(copies)
        ]
        record: dict[str, Any] = {
            "episodes": self.passes_done * self.config.members,
            "pass": self.passes_done,
            "env_steps": self.env_steps,
            "updates": self.updates,
            "charts/train_cost": float(np.mean(member_scores)),
            "charts/train_cost_members": member_scores,
            "charts/pass_seconds": time.perf_counter() - start_s,
        }
        record |= {key: float(np.mean(values)) for key, values in losses.items()}
        if self.rewards is not None and self.test_strategies:
            record |= self.evaluate().as_record()
            # Paper 000's Figure 4: the same ensemble on the data it trains on, noise-free.
            sources_ = self.evaluate(split="train").scores
            record |= {f"{SOURCE_COST_PREFIX}{s}": v for s, v in sources_.items()}
        self.history.append(record)
        return record

    def evaluation_buildings(self, split: str) -> tuple[int, ...]:
        """Where :meth:`evaluate` runs: the fold's 10 targets for the zero-shot ``"test"``, the
        run's own training buildings for ``"train"``."""
        return targets(self.config.fold) if split == "test" else training_buildings(self.config)

    def evaluate(self, split: str = "test") -> EnsembleEvaluation:
        """The current ensemble, noise-free, on :meth:`evaluation_buildings` over ``split``."""
        return evaluate_ensemble(
            self.learner.members_fn(),
            self.evaluation_buildings(split),
            split=split,
            strategies=self.test_strategies,
            max_steps=self.config.max_pass_steps,
            discharge_guard=self.config.discharge_guard,
        )

    def extra_state(self) -> dict[str, Any]:
        """Algorithm-specific counters to checkpoint (plain data or tensors)."""
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`extra_state` saved."""

    def state_dict(self) -> dict[str, Any]:
        """The whole run: networks, optimisers, RNG states, counters and history."""
        return {
            "algorithm": self.config.algorithm,  # TD3's and DDPG's configs have the same fields
            "config": dataclasses.asdict(self.config),  # type: ignore[call-overload]
            "learner": self.learner.state_dict(),
            "rewards": None if self.rewards is None else dataclasses.asdict(self.rewards),
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": numpy_rng_state(self.rng),
            "domain_rng": numpy_rng_state(self.domain_rng),
            "passes_done": self.passes_done,
            "updates": self.updates,
            "env_steps": self.env_steps,
            "history": self.history,
            "extra": self.extra_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a checkpoint written by a run with the same config."""
        saved = config_from_dict(type(self.config), state["config"])
        if saved != self.config:
            raise ValueError(
                f"checkpoint was written with a different config: {saved} != {self.config}"
            )
        self.learner.load_state_dict(state["learner"])
        self.rewards = None if state["rewards"] is None else RewardNormalizer(**state["rewards"])
        torch.set_rng_state(state["torch_rng"])
        restore_numpy_rng(self.rng, state["numpy_rng"])
        if "domain_rng" in state:  # checkpoints from before domain randomisation have none
            restore_numpy_rng(self.domain_rng, state["domain_rng"])
        self.passes_done, self.updates = int(state["passes_done"]), int(state["updates"])
        self.env_steps = int(state["env_steps"])
        self.history = list(state["history"])
        self.load_extra_state(state["extra"])

    def result(self) -> TrainResult:
        """The run's members and history."""
        return TrainResult(
            self.config,
            self.learner.actor,
            self.history,
            tuple(self.env.observation_names),
            tuple(self.env.observation_units),
        )


class OffPolicyTrainer(MemberTrainer):
    """A member trainer that learns from a replay buffer (SAC, DDPG, TD3): the buffer, the
    fractional update credit and the normalisation fitted on the exploration transitions in it.

    Subclasses create ``self.buffer`` and implement :meth:`gradient_step`; their ``run_pass``
    calls :meth:`learn` after every learning hour.
    """

    buffer: ReplayBuffer
    config: OffPolicyConfig

    def __init__(self, config: OffPolicyConfig, copies: int | None = None) -> None:
        super().__init__(config, copies)
        self.update_credit = 0.0
        """Updates owed but not yet run: ``updates_per_step`` accrues every hour, fractions too."""

    def learn(self, losses: dict[str, list[float]]) -> None:
        """The whole gradient updates this hour's credit buys (``config.updates_per_step``)."""
        self.update_credit += self.config.updates_per_step
        while self.update_credit >= 1.0:
            self.update_credit -= 1.0
            self.gradient_step(losses)

    def gradient_step(self, losses: dict[str, list[float]]) -> None:
        """One update on a fresh batch; appends its losses to ``losses``."""
        raise NotImplementedError

    def fit_normalization_from_buffer(self) -> None:
        """:meth:`fit_normalization` on every transition in the buffer (the exploration data)."""
        size = self.buffer.size
        self.fit_normalization(
            self.buffer.obs[:size],
            self.buffer.reward_price[:size],
            self.buffer.reward_emission[:size],
        )

    def extra_state(self) -> dict[str, Any]:
        """The replay buffer and the fractional update credit."""
        return {"buffer": self.buffer.state_dict(), "update_credit": self.update_credit}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`extra_state` saved."""
        self.buffer.load_state_dict(state["buffer"])
        self.update_credit = float(state["update_credit"])


def evaluation_strategies(stochastic: bool) -> tuple[str, ...]:
    """σ-weighted, mean and min-σ for stochastic members; mean and data center otherwise."""
    return EVALUATION_STRATEGIES if stochastic else DETERMINISTIC_STRATEGIES


def run_training(
    trainer: MemberTrainer,
    checkpoint_dir: Path | None,
    on_pass: Callable[[dict[str, Any]], None] | None,
) -> TrainResult:
    """Resume ``trainer`` from ``checkpoint_dir`` if it holds a checkpoint, run every pass, and
    return its result."""
    path = checkpoint_dir / CHECKPOINT_NAME if checkpoint_dir is not None else None
    if path is not None and path.exists():
        trainer.load_state_dict(load_checkpoint(path, required=("config", "learner")))
    while trainer.passes_done < trainer.config.total_passes:
        record = trainer.run_pass()
        if path is not None:
            save_checkpoint(trainer.state_dict(), path)
        if on_pass is not None:
            on_pass(record)
    return trainer.result()


def export_members(
    result: TrainResult,
    weights: StackedActorWeights,
    members_fn: MembersFn,
    out_dir: Path,
    *,
    name: str,
    version: str,
    training: Mapping[str, Any] | None = None,
    default_strategy: str | None = None,
) -> Path:
    """Check ``weights`` against the torch members and write them as one bundle (format 1).

    Args:
        result: the finished run; its config is recorded in the manifest's ``training``, its
            observation names and units (graph input order) in ``observation``.
        weights: the stacked members (``log_std_head=None`` for deterministic ones).
        members_fn: the torch members the graph must reproduce.
        out_dir: bundle directory (``<model repository>/<name>``).
        name: bundle name written into the manifest.
        version: bundle version string.
        training: extra provenance (test costs reached…) merged into ``training``.
        default_strategy: the manifest's default aggregation (σ-weighted for stochastic
            members, mean otherwise).

    Returns:
        The bundle directory.

    Raises:
        ValueError: onnxruntime and torch differ by more than ``PARITY_ATOL``; nothing written.
    """
    model = build_ensemble_onnx(weights)
    onnx.checker.check_model(model, full_check=True)
    error = parity_error(model, members_fn, probe_observations(weights))
    if not error <= PARITY_ATOL:
        raise ValueError(
            f"onnxruntime differs from torch by {error:.3g} > {PARITY_ATOL}; nothing written"
        )
    config = result.config
    provenance = {
        # The config first: its ``buildings`` (a subset, () = all) must not hide the list used.
        **dataclasses.asdict(config),  # type: ignore[call-overload]
        **data_provenance(training_buildings(config), config.fold),
        "algorithm": config.algorithm,
        "parity_max_abs_error": error,
    }
    provenance |= dict(training or {})
    spec = {"algorithm": config.algorithm, "seed": config.seed, "stochastic": weights.stochastic}
    if default_strategy is None:
        default_strategy = "sigma_weighted" if weights.stochastic else "mean"
    return write_bundle(
        out_dir,
        weights,
        name=name,
        version=version,
        observation={
            "names": list(result.observation_names),
            "units": list(result.observation_units),
        },
        action=ACTION_SPEC,
        members=[dict(spec) for _ in range(weights.members)],
        default_strategy=default_strategy,
        training=provenance,
    )
