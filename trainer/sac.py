"""Soft Actor-Critic for an ensemble of N actors with one shared twin-Q critic and DvD diversity.

Reads top to bottom like CleanRL's ``sac_continuous_action.py``: hyperparameters, networks, replay
buffer, loss terms, the update, and the loop. Unlike CleanRL the loop is a function,
``train(config) -> TrainResult``, so tests run it on a budget of a few hundred steps.

The procedure is the σ-weighted ensemble paper's (seeds/000, §3–4.2):

* N actors, each acting in its own copy of the fold's 5 source buildings (train split, Aug–Dec);
  one shared replay buffer; one shared twin-Q critic with LayerNorm; fixed entropy temperature α.
* 8 exploration episodes with uniform actions in [−c_a, c_a] for every N, then observation and
  per-component reward z-scoring from that data; r = ½(r̂_price + r̂_emission), each r̂ scaled by c_r.
* Episode counting: one pass of all N members through the training data counts as N episodes.
* After every pass (from the end of exploration on) the ensemble is evaluated zero-shot on the
  fold's 10 target buildings' test split with σ-weighted, mean and min-σ aggregation.

The N actors are *stacked* (``trainer.networks.StackedActor``): every layer holds a
``[N, in, out]`` weight, so one batched matmul runs all members. The buffer is ``trainer.replay``.
What every ensemble trainer shares (RNGs, env, z-score fit, pass records, the zero-shot test,
checkpoints, ``TrainResult``, the resuming driver) is ``trainer.members``'; :class:`SACTrainer`
adds the shared buffer and the update schedule, checkpointed as its ``extra`` state.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from clients.sim.vec_env import SOC_INDEX, VecBatteryEnv
from trainer import dvd
from trainer.checkpoint import CheckpointError, load_checkpoint
from trainer.config import SACConfig, config_from_dict
from trainer.evaluation import MembersFn
from trainer.export import export_bundle
from trainer.members import OffPolicyTrainer, TrainResult
from trainer.networks import (
    StackedActor,
    StackedLinear,
    ZScore,
    ensemble_members_fn,
    stacked_layers,
)
from trainer.replay import Batch, ReplayBuffer


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------
class TwinQCritic(nn.Module):
    """Twin soft Q networks stacked as two members; each hidden layer relu, then LayerNorm.

    The LayerNorm has no affine parameters: the next linear layer can absorb any per-feature scale
    and shift, so the function class is the same, and on one CPU core the two extra elementwise
    passes over ``[2, N·B, H]`` cost about as much as a matmul.
    """

    normalize: ZScore

    def __init__(self, obs_dim: int, action_dim: int, hidden_sizes: tuple[int, ...]) -> None:
        super().__init__()
        self.normalize = ZScore(obs_dim)
        sizes = (obs_dim + action_dim, *hidden_sizes)
        self.hidden = stacked_layers(2, sizes)
        self.fc_q = StackedLinear(2, sizes[-1], 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Return Q₁, Q₂ as ``[2, M]`` for raw ``obs [M, F]`` and ``action [M, D]``."""
        x = torch.cat([self.normalize(obs), action], dim=-1)
        for layer in self.hidden:
            h = F.relu(layer(x))
            x = F.layer_norm(h, h.shape[-1:])
        return self.fc_q(x).squeeze(-1)


# ---------------------------------------------------------------------------------------------
# Loss terms
# ---------------------------------------------------------------------------------------------
def critic_loss(
    critic: TwinQCritic,
    critic_target: TwinQCritic,
    actor: StackedActor,
    batch: Batch,
    gamma: float,
    alpha: float,
) -> torch.Tensor:
    """Soft Bellman error of both Q networks on all members' batches, MSE(Q₁) + MSE(Q₂).

    Member i's next action comes from actor i on its own batch, so the shared critic learns the
    soft value of every member's policy (the paper's code does the same).
    """
    n, b, f = batch.obs.shape
    with torch.no_grad():
        next_action, next_log_prob, _ = actor.get_action(batch.next_obs)
        target_q = critic_target(batch.next_obs.reshape(n * b, f), next_action.reshape(n * b, -1))
        next_value = target_q.min(0).values - alpha * next_log_prob.reshape(n * b)
        target = batch.reward.reshape(n * b) + gamma * next_value
    q = critic(batch.obs.reshape(n * b, f), batch.action.reshape(n * b, -1))
    return (q - target).pow(2).mean(-1).sum()


def actor_losses(
    actor: StackedActor, critic: TwinQCritic, obs: torch.Tensor, alpha: float
) -> torch.Tensor:
    """Per-member SAC actor loss E[α·log π(a|o) − min Q(o, a)], shape ``[N]``."""
    n, b, f = obs.shape
    action, log_prob, _ = actor.get_action(obs)
    q = critic(obs.reshape(n * b, f), action.reshape(n * b, -1)).min(0).values.reshape(n, b)
    return (alpha * log_prob.squeeze(-1) - q).mean(-1)


def diversity_embeddings(
    actor: StackedActor, states: torch.Tensor, feasible_only: bool = False
) -> torch.Tensor:
    """Each member's deterministic actions on the shared raw ``states [M, F]``, as ``[N, M·D]``.

    With ``feasible_only`` every action is clipped to ``[−SoC, 1 − SoC]``, the charge the battery
    can still take or give at that state's SoC (losses ignored, so the interval is slightly wide):
    beyond it two actions have the same effect and the clip's zero gradient leaves them alone.
    """
    action, _ = actor.act(states)
    if feasible_only:
        soc = states[:, SOC_INDEX].reshape(1, -1, 1)
        action = torch.clamp(action, min=-soc, max=1.0 - soc)
    return action.reshape(actor.members, -1)


def cosine_learning_rate(update: int, total_updates: int, initial: float, final: float) -> float:
    """Cosine decay from ``initial`` to ``final`` over ``total_updates``, then held at ``final``."""
    progress = min(update / max(total_updates, 1), 1.0)
    return final + 0.5 * (initial - final) * (1.0 + math.cos(math.pi * progress))


# ---------------------------------------------------------------------------------------------
# One gradient update
# ---------------------------------------------------------------------------------------------
class SACLearner:
    """Actors, shared critic, target critic and their optimisers; ``update`` is one SAC step."""

    def __init__(self, config: SACConfig, obs_dim: int, action_dim: int) -> None:
        self.config = config
        self.actor = StackedActor(
            config.members, obs_dim, action_dim, config.hidden_sizes, config.action_scale
        )
        self.critic = TwinQCritic(obs_dim, action_dim, config.critic_hidden_sizes)
        self.critic_target = TwinQCritic(obs_dim, action_dim, config.critic_hidden_sizes)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        # One optimiser for all members, so Σ_i L_actor,i + λ·L_div is one step (paper's code).
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.learning_rate)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.learning_rate)

    def normalizers(self) -> list[ZScore]:
        """The z-scores of actors, critic and target critic (the exploration data's statistics)."""
        return [net.normalize for net in (self.actor, self.critic, self.critic_target)]

    def members_fn(self) -> MembersFn:
        """The actors as the evaluation's members function (deterministic action, σ)."""
        return ensemble_members_fn(self.actor)

    def update(
        self, batch: Batch, dvd_states: torch.Tensor, learning_rate: float
    ) -> dict[str, float]:
        """One critic step, one actor step on Σ_i L_actor,i + λ·L_div, one Polyak update."""
        cfg = self.config
        for optimizer in (self.actor_optimizer, self.critic_optimizer):
            for group in optimizer.param_groups:
                group["lr"] = learning_rate

        loss_q = critic_loss(
            self.critic, self.critic_target, self.actor, batch, cfg.gamma, cfg.alpha
        )
        self.critic_optimizer.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_optimizer.step()

        # The actor loss differentiates through the critic; freezing it skips its weight gradients.
        self.critic.requires_grad_(False)
        loss_pi = actor_losses(self.actor, self.critic, batch.obs, cfg.alpha).sum()
        loss_div = torch.zeros(())
        if cfg.diversity_lambda > 0.0:
            loss_div = dvd.diversity_loss(
                diversity_embeddings(self.actor, dvd_states, cfg.dvd_feasible_only),
                cfg.dvd_jitter,
            )
        self.actor_optimizer.zero_grad(set_to_none=True)
        (loss_pi + cfg.diversity_lambda * loss_div).backward()
        self.actor_optimizer.step()
        self.critic.requires_grad_(True)

        with torch.no_grad():
            target: list[torch.Tensor] = list(self.critic_target.parameters())
            online: list[torch.Tensor] = list(self.critic.parameters())
            torch._foreach_lerp_(target, online, cfg.tau)
        return {
            "losses/critic": loss_q.item(),
            "losses/actor": loss_pi.item() / cfg.members,
            "losses/diversity": loss_div.item(),
        }

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training identically."""
        return {
            name: getattr(self, name).state_dict()
            for name in ("actor", "critic", "critic_target", "actor_optimizer", "critic_optimizer")
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what ``state_dict`` saved."""
        for name, value in state.items():
            getattr(self, name).load_state_dict(value)


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
class SACTrainer(OffPolicyTrainer):
    """A SAC run between passes (``trainer.members.OffPolicyTrainer``): one shared replay buffer,
    uniform exploration passes, then ``updates_per_step`` gradient updates per hour."""

    stochastic = True
    config: SACConfig

    def __init__(self, config: SACConfig) -> None:
        super().__init__(config)
        self.learner: SACLearner = SACLearner(config, self.env.obs_dim, 1)
        self.buffer = ReplayBuffer(config.buffer_size, self.env.obs_dim, 1)
        learning_passes = config.total_passes - config.exploration_passes
        self.total_updates = int(learning_passes * self.steps_per_pass * config.updates_per_step)

    def sample_batch(self) -> tuple[Batch, torch.Tensor]:
        """Every member's batch from the shared buffer (rewards normalised), and the DvD states."""
        cfg = self.config
        idx = self.rng.integers(0, self.buffer.size, size=(cfg.members, cfg.batch_size))
        buf = self.buffer
        assert self.rewards is not None, (
            "updates start only after exploration fitted the normaliser"
        )
        reward = self.rewards(buf.reward_price[idx], buf.reward_emission[idx]).astype(np.float32)
        batch = Batch(
            torch.from_numpy(buf.obs[idx]),
            torch.from_numpy(buf.action[idx]),
            torch.from_numpy(reward),
            torch.from_numpy(buf.next_obs[idx]),
        )
        dvd_idx = self.rng.integers(0, buf.size, size=cfg.dvd_states)
        return batch, torch.from_numpy(buf.obs[dvd_idx])

    def run_pass(self) -> dict[str, Any]:
        """Run every member once through the training data (learning after exploration).

        Returns:
            The pass's log record.
        """
        cfg = self.config
        start = time.perf_counter()
        exploring = self.passes_done < cfg.exploration_passes
        losses: dict[str, list[float]] = {}
        obs = self.reset_env()
        for _ in range(self.steps_per_pass):
            if exploring:
                action = self.rng.uniform(
                    -cfg.action_scale, cfg.action_scale, (len(obs), 1)
                ).astype(np.float32)
            else:
                with torch.no_grad():
                    sampled, _, _ = self.learner.actor.get_action(self.member_major(obs))
                action = self.env_major(sampled)
            step = self.step_env(obs, action)
            self.buffer.add(obs, action, step.reward_price, step.reward_emission, step.obs)
            self.env_steps += 1
            obs = step.obs
            if not exploring:
                self.learn(losses)
            if step.done:
                break
        if exploring and self.passes_done + 1 == cfg.exploration_passes:
            self.fit_normalization_from_buffer()
        return self.finish_pass(losses, start)

    def gradient_step(self, losses: dict[str, list[float]]) -> None:
        """One update on a fresh batch at the scheduled learning rate; appends to ``losses``."""
        cfg = self.config
        lr = cosine_learning_rate(
            self.updates, self.total_updates, cfg.learning_rate, cfg.final_learning_rate
        )
        batch, dvd_states = self.sample_batch()
        for key, value in self.learner.update(batch, dvd_states, lr).items():
            losses.setdefault(key, []).append(value)
        losses.setdefault("charts/learning_rate", []).append(lr)
        self.updates += 1

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a checkpoint written by a run with the same config, in either layout.

        Migration: checkpoints written before SAC was a ``MemberTrainer`` keep ``buffer`` and
        ``update_credit`` at the top level and have no ``extra`` (nor ``algorithm``); they are
        moved into ``extra`` here, so such a run resumes exactly where it stopped.
        """
        if "extra" not in state:
            extra = {key: state[key] for key in LEGACY_EXTRA_ENTRIES}
            state = {k: v for k, v in state.items() if k not in LEGACY_EXTRA_ENTRIES}
            state["extra"] = extra
        super().load_state_dict(state)


LEGACY_EXTRA_ENTRIES = ("buffer", "update_credit")
"""Top-level entries of the SAC checkpoints written before ``SACTrainer.extra_state`` held them."""


def actor_from_checkpoint(path: Path) -> tuple[SACConfig, StackedActor, list[dict[str, Any]]]:
    """The config, actors and history in a checkpoint of either layout (``chorus export``)."""
    state = load_checkpoint(path, required=("config", "learner", "history"))
    try:
        config = config_from_dict(SACConfig, state["config"])
        weights = state["learner"]["actor"]
        obs_dim = weights["normalize.obs_mean"].shape[0]
        actor = StackedActor(config.members, obs_dim, 1, config.hidden_sizes, config.action_scale)
        actor.load_state_dict(weights)
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
        raise CheckpointError(f"checkpoint {path} holds no SAC actors: {exc}") from exc
    return config, actor, list(state["history"])


def result_from_checkpoint(path: Path) -> TrainResult:
    """A SAC checkpoint's result, read without the replay buffer (``trainer.algorithms``)."""
    config, actor, history = actor_from_checkpoint(path)
    names, units = VecBatteryEnv.observation_names, VecBatteryEnv.observation_units
    return TrainResult(config, actor, history, tuple(names), tuple(units))


def export(result: TrainResult, out_dir: Path, *, name: str, version: str, **kwargs: Any) -> Path:
    """Write a trained SAC ensemble as a stochastic bundle (``trainer.export.export_bundle``)."""
    return export_bundle(
        cast(StackedActor, result.actor),
        out_dir,
        name=name,
        version=version,
        config=cast(SACConfig, result.config),
        observation_names=result.observation_names,
        observation_units=result.observation_units,
        **kwargs,
    )
