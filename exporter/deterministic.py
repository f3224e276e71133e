"""DDPG and TD3 members: one deterministic actor-critic core, the differences as config.

Reads top to bottom like CleanRL's ``ddpg_continuous_action.py`` / ``td3_continuous_action.py``:
exploration noise, networks, loss terms, the update, and the loop. ``exporter.ddpg`` and
``exporter.td3`` are this module run with ``DDPGConfig`` or ``TD3Config``
(``exporter.config``); TD3 differs only in ``twin_critics``, ``target_policy_noise`` /
``target_noise_clip`` and ``policy_delay``.

Seed 001's DDPG, on the vectorised CityLearn env of the SAC trainer (``exporter.members``):

* N independent members, stacked: member n has its own actor μ_n, critic(s) Q_n (and targets),
  acts in its own copies of the 5 source buildings and learns only from its own transitions.
* ``observation_steps`` hours of uniform actions in [−c_a, c_a], then the SAC trainer's
  observation and reward z-scores fitted on them; afterwards a = clip(μ_n(s) + c_a·OU, ±c_a),
  the Ornstein–Uhlenbeck state restarting at zero each pass.
* Critic: y = r + γ·min_k Q'_{n,k}(s', ã'), ã' = μ'_n(s') (+ clipped Gaussian noise for TD3);
  actor: maximise Q_{n,1}(s, μ_n(s)); both targets Polyak-averaged with τ after each actor step.

Members are deterministic: a = action_bias + action_scale·tanh(mean), and the bundle has no σ
(``log_std_head=None``), so the service offers the aggregations that need no σ (mean, data center,
density, …) and evaluation tests mean and data center.
"""

from __future__ import annotations

import copy
import itertools
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from exporter.bundle import StackedActorWeights
from exporter.config import DDPGConfig
from exporter.evaluation import MembersFn
from exporter.members import MemberTrainer, TrainResult, export_members, run_training
from exporter.sac import Batch, ReplayBuffer, StackedLinear, ZScore


# ---------------------------------------------------------------------------------------------
# Exploration noise
# ---------------------------------------------------------------------------------------------
class OrnsteinUhlenbeck:
    """Discretised OU process per environment, dt = 1 hour: x ← x − θ·x + σ·ε, ε ~ N(0, 1).

    Its stationary standard deviation is σ / √(θ(2 − θ)). Draws come from the trainer's numpy
    generator, so a run's noise is reproducible and checkpointed with it.
    """

    def __init__(self, shape: tuple[int, ...], theta: float, sigma: float) -> None:
        self.theta, self.sigma = theta, sigma
        self.state = np.zeros(shape, np.float64)

    def reset(self) -> None:
        """Start again from x = 0 (every pass)."""
        self.state[...] = 0.0

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """Advance one hour and return the new state."""
        epsilon = rng.standard_normal(self.state.shape)
        self.state = self.state - self.theta * self.state + self.sigma * epsilon
        return self.state.copy()


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------
class DeterministicActor(nn.Module):
    """N deterministic actors with stacked weights: ``a = action_bias + action_scale·tanh(μ)``."""

    normalize: ZScore
    action_scale: torch.Tensor
    action_bias: torch.Tensor

    def __init__(
        self,
        members: int,
        obs_dim: int,
        action_dim: int,
        hidden_sizes: tuple[int, ...],
        action_scale: float,
    ) -> None:
        super().__init__()
        self.members = members
        self.normalize = ZScore(obs_dim)
        sizes = (obs_dim, *hidden_sizes)
        self.hidden = nn.ModuleList(
            StackedLinear(members, i, o) for i, o in itertools.pairwise(sizes)
        )
        self.fc_mean = StackedLinear(members, sizes[-1], action_dim)
        # Stored on the module so that exports carry the scaling.
        self.register_buffer("action_scale", torch.full((action_dim,), action_scale))
        self.register_buffer("action_bias", torch.zeros(action_dim))

    def hidden_layers(self) -> list[StackedLinear]:
        """The hidden layers, typed."""
        return [cast(StackedLinear, layer) for layer in self.hidden]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Actions ``[N, B, D]`` for raw ``obs [N, B, F]`` or shared ``[B, F]``."""
        x = self.normalize(obs)
        for layer in self.hidden:
            x = F.relu(layer(x))
        return torch.tanh(self.fc_mean(x)) * self.action_scale + self.action_bias

    def weights(self) -> StackedActorWeights:
        """The members in the bundle builder's numpy layout (ignored observations folded in)."""

        def numpy(t: torch.Tensor) -> np.ndarray:
            return t.detach().cpu().numpy().astype(np.float32)

        hidden = [(numpy(layer.weight), numpy(layer.bias)) for layer in self.hidden_layers()]
        # Masking after the z-score equals zeroing the ignored rows of the first weights.
        hidden[0] = (hidden[0][0] * numpy(self.normalize.obs_mask)[None, :, None], hidden[0][1])
        return StackedActorWeights(
            obs_mean=numpy(self.normalize.obs_mean),
            obs_std=numpy(self.normalize.obs_std),
            hidden=hidden,
            mean_head=(numpy(self.fc_mean.weight), numpy(self.fc_mean.bias)),
            log_std_head=None,
            action_scale=numpy(self.action_scale),
            action_bias=numpy(self.action_bias),
        )


def members_fn(actor: DeterministicActor) -> MembersFn:
    """``obs [B, F] → (actions [B, N, D], None)``: deterministic members report no σ."""

    def members(obs: np.ndarray) -> tuple[np.ndarray, None]:
        with torch.no_grad():
            action = actor(torch.as_tensor(obs, dtype=torch.float32))
        return action.transpose(0, 1).numpy(), None

    return members


class MemberCritics(nn.Module):
    """K Q networks for each of N members (K = 1: DDPG, 2: TD3), all N·K stacked.

    Hidden layers are relu then LayerNorm without affine parameters, as the SAC trainer's critic.
    """

    normalize: ZScore

    def __init__(
        self, members: int, copies: int, obs_dim: int, action_dim: int, hidden: tuple[int, ...]
    ) -> None:
        super().__init__()
        self.members, self.copies = members, copies
        self.normalize = ZScore(obs_dim)
        sizes = (obs_dim + action_dim, *hidden)
        stacked = members * copies
        self.hidden = nn.ModuleList(
            StackedLinear(stacked, i, o) for i, o in itertools.pairwise(sizes)
        )
        self.fc_q = StackedLinear(stacked, sizes[-1], 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q ``[K, N, B]`` of each member's ``obs [N, B, F]`` and ``action [N, B, D]``."""
        x = torch.cat([self.normalize(obs), action], dim=-1).repeat(self.copies, 1, 1)
        for layer in self.hidden:
            h = F.relu(layer(x))
            x = F.layer_norm(h, h.shape[-1:])
        return self.fc_q(x).reshape(self.copies, self.members, -1)


# ---------------------------------------------------------------------------------------------
# Loss terms
# ---------------------------------------------------------------------------------------------
def target_actions(
    actor_target: DeterministicActor, next_obs: torch.Tensor, cfg: DDPGConfig
) -> torch.Tensor:
    """μ'(s'), with TD3's clipped Gaussian smoothing when ``target_policy_noise`` > 0."""
    action = actor_target(next_obs)
    if cfg.target_policy_noise == 0.0:
        return action
    scale = actor_target.action_scale
    noise = torch.randn_like(action) * cfg.target_policy_noise * scale
    noise = torch.maximum(
        torch.minimum(noise, cfg.target_noise_clip * scale), -cfg.target_noise_clip * scale
    )
    bias = actor_target.action_bias
    return torch.maximum(torch.minimum(action + noise, bias + scale), bias - scale)


def critic_loss(
    critic: MemberCritics,
    critic_target: MemberCritics,
    actor_target: DeterministicActor,
    batch: Batch,
    cfg: DDPGConfig,
) -> torch.Tensor:
    """Σ over members and copies of the Bellman MSE against min_k Q'_k(s', ã')."""
    with torch.no_grad():
        next_q = critic_target(batch.next_obs, target_actions(actor_target, batch.next_obs, cfg))
        target = batch.reward + cfg.gamma * next_q.min(0).values
    q = critic(batch.obs, batch.action)
    return (q - target).pow(2).mean(-1).sum()


def actor_loss(actor: DeterministicActor, critic: MemberCritics, obs: torch.Tensor) -> torch.Tensor:
    """Σ_n −E[Q_{n,1}(s, μ_n(s))] over each member's own batch."""
    return -critic(obs, actor(obs))[0].mean(-1).sum()


# ---------------------------------------------------------------------------------------------
# One gradient update
# ---------------------------------------------------------------------------------------------
class DeterministicLearner:
    """Actors, critics, their targets and optimisers; ``update`` is one DDPG/TD3 step."""

    def __init__(self, config: DDPGConfig, obs_dim: int, action_dim: int) -> None:
        self.config = config
        self.actor = DeterministicActor(
            config.members, obs_dim, action_dim, config.hidden_sizes, config.action_scale
        )
        copies = 2 if config.twin_critics else 1
        self.critic = MemberCritics(
            config.members, copies, obs_dim, action_dim, config.critic_hidden_sizes
        )
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # One optimiser per role for all members: Adam is elementwise, so members stay independent.
        self.actor_optimizer = torch.optim.Adam(
            self.actor.parameters(), lr=config.actor_learning_rate
        )
        self.critic_optimizer = torch.optim.Adam(
            self.critic.parameters(), lr=config.critic_learning_rate
        )

    def normalizers(self) -> list[ZScore]:
        """Every network's z-score (targets included)."""
        nets = (self.actor, self.critic, self.actor_target, self.critic_target)
        return [net.normalize for net in nets]

    def members_fn(self) -> MembersFn:
        """The actors as the evaluation's members function."""
        return members_fn(self.actor)

    def update(self, batch: Batch, update_index: int) -> dict[str, float]:
        """One critic step; every ``policy_delay``-th call also an actor step and Polyak update."""
        cfg = self.config
        loss_q = critic_loss(self.critic, self.critic_target, self.actor_target, batch, cfg)
        self.critic_optimizer.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_optimizer.step()
        info = {"losses/critic": loss_q.item() / cfg.members}
        if update_index % cfg.policy_delay != 0:
            return info

        self.critic.requires_grad_(False)  # the actor's gradient flows through Q, not into it
        loss_pi = actor_loss(self.actor, self.critic, batch.obs)
        self.actor_optimizer.zero_grad(set_to_none=True)
        loss_pi.backward()
        self.actor_optimizer.step()
        self.critic.requires_grad_(True)
        with torch.no_grad():
            for target, online in (
                (self.actor_target, self.actor),
                (self.critic_target, self.critic),
            ):
                torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), cfg.tau)
        return info | {"losses/actor": loss_pi.item() / cfg.members}

    def state_dict(self) -> dict[str, Any]:
        """Networks and optimisers."""
        names = ("actor", "critic", "actor_target", "critic_target")
        return {
            n: getattr(self, n).state_dict()
            for n in (*names, "actor_optimizer", "critic_optimizer")
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what ``state_dict`` saved."""
        for name, value in state.items():
            getattr(self, name).load_state_dict(value)


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
class DeterministicTrainer(MemberTrainer):
    """A DDPG or TD3 run between passes (``exporter.members.MemberTrainer``)."""

    stochastic = False
    config: DDPGConfig

    def __init__(self, config: DDPGConfig) -> None:
        super().__init__(config)
        self.learner: DeterministicLearner = DeterministicLearner(config, self.env.obs_dim, 1)
        # A multiple of the env count keeps member n on rows ≡ n (mod N) through every wrap.
        capacity = config.buffer_size - config.buffer_size % self.env.num_envs
        if capacity == 0:
            raise ValueError(f"buffer_size must be >= {self.env.num_envs} (one hour of envs)")
        self.buffer = ReplayBuffer(capacity, self.env.obs_dim, 1)
        self.noise = OrnsteinUhlenbeck(
            (self.env.num_envs, 1), config.ou_theta, config.ou_sigma * config.action_scale
        )
        self.update_credit = 0.0

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Uniform during the observation steps, then μ(s) + c_a·OU clipped to ±c_a."""
        c_a = self.config.action_scale
        if self.rewards is None:
            return self.rng.uniform(-c_a, c_a, (len(obs), 1)).astype(np.float32)
        with torch.no_grad():
            action = self.env_major(self.learner.actor(self.member_major(obs)))
        return np.clip(action + self.noise.sample(self.rng), -c_a, c_a).astype(np.float32)

    def run_pass(self) -> dict[str, Any]:
        """Run every member once through the training data, learning once observation is done."""
        cfg = self.config
        start = time.perf_counter()
        losses: dict[str, list[float]] = {}
        obs = self.env.reset()
        self.noise.reset()
        for _ in range(self.steps_per_pass):
            action = self.act(obs)
            step = self.env.step(action)
            self.buffer.add(obs, action, step.reward_price, step.reward_emission, step.obs)
            self.env_steps += 1
            obs = step.obs
            if self.rewards is None and self.env_steps >= cfg.observation_steps:
                size = self.buffer.size
                self.fit_normalization(
                    self.buffer.obs[:size],
                    self.buffer.reward_price[:size],
                    self.buffer.reward_emission[:size],
                )
            elif self.rewards is not None:
                self.update_credit += cfg.updates_per_step
                while self.update_credit >= 1.0:
                    self.update_credit -= 1.0
                    self.gradient_step(losses)
            if step.done:
                break
        return self.finish_pass(losses, start)

    def sample_batch(self) -> Batch:
        """``batch_size`` transitions per member, each from that member's own rows."""
        cfg, buf = self.config, self.buffer
        n = cfg.members
        rows = self.rng.integers(0, buf.size // n, size=(n, cfg.batch_size))
        idx = rows * n + np.arange(n)[:, None]
        assert self.rewards is not None, "updates start only after the observation steps"
        reward = self.rewards(buf.reward_price[idx], buf.reward_emission[idx]).astype(np.float32)
        return Batch(
            torch.from_numpy(buf.obs[idx]),
            torch.from_numpy(buf.action[idx]),
            torch.from_numpy(reward),
            torch.from_numpy(buf.next_obs[idx]),
        )

    def gradient_step(self, losses: dict[str, list[float]]) -> None:
        """One update on a fresh batch; appends to ``losses``."""
        for key, value in self.learner.update(self.sample_batch(), self.updates).items():
            losses.setdefault(key, []).append(value)
        self.updates += 1

    def extra_state(self) -> dict[str, Any]:
        """The replay buffer and the fractional update credit."""
        return {"buffer": self.buffer.state_dict(), "update_credit": self.update_credit}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`extra_state` saved."""
        self.buffer.load_state_dict(state["buffer"])
        self.update_credit = float(state["update_credit"])


def train(
    config: DDPGConfig,
    checkpoint_dir: Path | None = None,
    on_pass: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train a DDPG (``DDPGConfig``) or TD3 (``TD3Config``) ensemble, resuming if possible.

    Args:
        config: hyperparameters; its class picks the algorithm.
        checkpoint_dir: where the checkpoint is written after every pass (None: no checkpoints).
        on_pass: called with each pass's record (progress bars, logging).

    Returns:
        The trained actors (``DeterministicActor``) and one record per pass.
    """
    trainer = DeterministicTrainer(config)
    run_training(trainer, checkpoint_dir, on_pass)
    return trainer.result(trainer.learner.actor)


def export(result: TrainResult, out_dir: Path, *, name: str, version: str, **kwargs: Any) -> Path:
    """Write a trained DDPG/TD3 ensemble as a bundle (``exporter.members.export_members``)."""
    actor = cast(DeterministicActor, result.actor)
    return export_members(
        actor.weights(),
        members_fn(actor),
        out_dir,
        name=name,
        version=version,
        config=result.config,
        observation_names=result.observation_names,
        observation_units=result.observation_units,
        **kwargs,
    )
