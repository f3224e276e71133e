"""DDPG and TD3 members: one deterministic actor-critic core, the differences as config.

Reads top to bottom like CleanRL's ``ddpg_continuous_action.py`` / ``td3_continuous_action.py``:
exploration noise, networks, loss terms, the update, and the loop. DDPG (Lillicrap et al. 2016)
and TD3 (Fujimoto et al. 2018) are this module run with ``DDPGConfig`` or ``TD3Config``
(``trainer.config``; ``trainer.algorithms`` registers both); TD3 differs only in
``twin_critics``, ``target_policy_noise`` / ``target_noise_clip`` and ``policy_delay``.

Seed 001's DDPG, on the vectorised CityLearn env of the SAC trainer (``trainer.members``):

* N independent members, stacked: member n has its own actor μ_n, critic(s) Q_n (and targets),
  acts in its own copies of the 5 source buildings and learns only from its own transitions.
* ``observation_steps`` hours of uniform actions in [−c_a, c_a], then the SAC trainer's
  observation and reward z-scores fitted on them; afterwards a = clip(μ_n(s) + c_a·OU, ±c_a),
  the Ornstein–Uhlenbeck state restarting at zero each pass.
* Critic: y = r + γ·min_k Q'_{n,k}(s', ã'), ã' = μ'_n(s') (+ clipped Gaussian noise for TD3);
  actor: maximise Q_{n,1}(s, μ_n(s)); both targets Polyak-averaged with τ after each actor step.

Members may differ in their hyperparameters (``trainer.member_specs.MemberSpec``: discount, reward
scale, target interval, learning rates, batch size, layer widths; seed 001's differently tuned
members): narrower members are padded to the widest one with masked units that stay exactly 0, so
the stacked batched matmuls still run all members at once and a format-1 bundle of the padded
weights computes every member exactly.

Members are deterministic: a = action_bias + action_scale·tanh(mean), and the bundle has no σ
(``log_std_head=None``), so the service offers the aggregations that need no σ (mean, data center,
density, …) and evaluation tests mean and data center.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from bundles.stacked import StackedActorWeights
from trainer.config import DDPGConfig
from trainer.evaluation import MembersFn
from trainer.member_specs import MemberSpec
from trainer.members import OffPolicyTrainer, TrainResult, export_members
from trainer.networks import StackedLinear, ZScore, stacked_layers
from trainer.replay import Batch, ReplayBuffer

LAYER_NORM_EPS = 1e-5
"""ε of the critics' LayerNorm (``F.layer_norm``'s default, also in the masked form)."""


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
def unit_masks(
    members: int, widths: Sequence[tuple[int, ...]] | None, hidden_sizes: tuple[int, ...]
) -> list[torch.Tensor] | None:
    """``[N, width]`` masks of each member's real units per hidden layer (None: all alike)."""
    if widths is None or all(tuple(w) == tuple(hidden_sizes) for w in widths):
        return None
    if len(widths) != members or any(len(w) != len(hidden_sizes) for w in widths):
        raise ValueError(f"need {members} width tuples of depth {len(hidden_sizes)}, got {widths}")
    return [
        torch.tensor([[1.0] * w[layer] + [0.0] * (size - w[layer]) for w in widths])
        for layer, size in enumerate(hidden_sizes)
    ]


def padded_sizes(widths: Sequence[tuple[int, ...]]) -> tuple[int, ...]:
    """The widest member's width per layer (every member must have the same depth)."""
    if len({len(w) for w in widths}) != 1:
        raise ValueError(f"members must have the same number of hidden layers, got {widths}")
    return tuple(max(layer) for layer in zip(*widths, strict=True))


class DeterministicActor(nn.Module):
    """N deterministic actors with stacked weights: ``a = action_bias + action_scale·tanh(μ)``.

    ``widths`` gives each member its own hidden widths: layers are built at the widest, and a
    member's extra units are multiplied by 0 after their ReLU, so they neither act nor learn.
    """

    normalize: ZScore
    action_scale: torch.Tensor
    action_bias: torch.Tensor

    def __init__(
        self,
        members: int,
        obs_dim: int,
        action_dim: int,
        hidden_sizes: tuple[int, ...],
        action_scale: float | Sequence[float],
        action_bias: float | Sequence[float] = 0.0,
        widths: Sequence[tuple[int, ...]] | None = None,
    ) -> None:
        super().__init__()
        self.members = members
        self.normalize = ZScore(obs_dim)
        sizes = (obs_dim, *hidden_sizes)
        self.hidden = stacked_layers(members, sizes)
        self.fc_mean = StackedLinear(members, sizes[-1], action_dim)
        self.masks = unit_masks(members, widths, hidden_sizes)
        # Stored on the module so that exports carry the scaling.
        shape = (action_dim,)
        self.register_buffer("action_scale", torch.broadcast_to(torch.tensor(action_scale), shape))
        self.register_buffer("action_bias", torch.broadcast_to(torch.tensor(action_bias), shape))

    def hidden_layers(self) -> list[StackedLinear]:
        """The hidden layers, typed."""
        return [cast(StackedLinear, layer) for layer in self.hidden]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Actions ``[N, B, D]`` for raw ``obs [N, B, F]`` or shared ``[B, F]``."""
        x = self.normalize(obs)
        for index, layer in enumerate(self.hidden):
            x = F.relu(layer(x))
            if self.masks is not None:
                x = x * self.masks[index].unsqueeze(1)
        return torch.tanh(self.fc_mean(x)) * self.action_scale + self.action_bias

    def weights(self) -> StackedActorWeights:
        """The members in the bundle builder's numpy layout (ignored observations folded in).

        A padded unit's incoming weights and bias are written as 0: relu(0) = 0 is what the mask
        gives, so the graph needs no mask.
        """

        def numpy(t: torch.Tensor) -> np.ndarray:
            return t.detach().cpu().numpy().astype(np.float32)

        hidden = [(numpy(layer.weight), numpy(layer.bias)) for layer in self.hidden_layers()]
        if self.masks is not None:
            hidden = [
                (w * numpy(mask)[:, None, :], b * numpy(mask))
                for (w, b), mask in zip(hidden, self.masks, strict=True)
            ]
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


def masked_layer_norm(h: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """LayerNorm without affine parameters over each member's real units (``mask [R, W]``)."""
    if mask is None:
        return F.layer_norm(h, h.shape[-1:], eps=LAYER_NORM_EPS)
    mask = mask.unsqueeze(1)
    count = mask.sum(-1, keepdim=True)
    mean = (h * mask).sum(-1, keepdim=True) / count
    centred = (h - mean) * mask
    variance = centred.pow(2).sum(-1, keepdim=True) / count
    return centred / torch.sqrt(variance + LAYER_NORM_EPS)


class MemberCritics(nn.Module):
    """K Q networks for each of N members (K = 1: DDPG, 2: TD3), all N·K stacked.

    Hidden layers are relu then LayerNorm without affine parameters, as the SAC trainer's critic;
    with ``widths`` each member's LayerNorm and output see only its own units.
    """

    normalize: ZScore

    def __init__(
        self,
        members: int,
        copies: int,
        obs_dim: int,
        action_dim: int,
        hidden: tuple[int, ...],
        widths: Sequence[tuple[int, ...]] | None = None,
    ) -> None:
        super().__init__()
        self.members, self.copies = members, copies
        self.normalize = ZScore(obs_dim)
        sizes = (obs_dim + action_dim, *hidden)
        stacked = members * copies
        self.hidden = stacked_layers(stacked, sizes)
        self.fc_q = StackedLinear(stacked, sizes[-1], 1)
        masks = unit_masks(members, widths, hidden)
        # Row k·N + n is copy k of member n (``repeat`` in forward).
        self.masks = None if masks is None else [m.repeat(copies, 1) for m in masks]

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q ``[K, N, B]`` of each member's ``obs [N, B, F]`` and ``action [N, B, D]``."""
        x = torch.cat([self.normalize(obs), action], dim=-1).repeat(self.copies, 1, 1)
        for index, layer in enumerate(self.hidden):
            mask = None if self.masks is None else self.masks[index]
            x = masked_layer_norm(F.relu(layer(x)), mask)
        return self.fc_q(x).reshape(self.copies, self.members, -1)


# ---------------------------------------------------------------------------------------------
# Per-member Adam
# ---------------------------------------------------------------------------------------------
class StackedAdam:
    """Adam (torch's defaults, bias-corrected) with one learning rate per stacked member row.

    ``torch.optim.Adam`` has one rate per parameter, and a stacked parameter holds every member;
    Adam is elementwise, so per-row rates keep members as independent as separate optimisers.
    """

    BETAS = (0.9, 0.999)
    EPS = 1e-8

    def __init__(self, params: Sequence[nn.Parameter], row_learning_rates: torch.Tensor) -> None:
        self.params = list(params)
        self.rates = row_learning_rates
        self.steps = 0
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Forget the gradients."""
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step of every parameter that has a gradient."""
        beta1, beta2 = self.BETAS
        self.steps += 1
        correction1 = 1.0 - beta1**self.steps
        root_correction2 = math.sqrt(1.0 - beta2**self.steps)
        for p, m, v in zip(self.params, self.exp_avg, self.exp_avg_sq, strict=True):
            if p.grad is None:
                continue
            m.lerp_(p.grad, 1.0 - beta1)
            v.mul_(beta2).addcmul_(p.grad, p.grad, value=1.0 - beta2)
            rate = self.rates.view(-1, *([1] * (p.ndim - 1))) / correction1
            p.sub_(rate * m / (v.sqrt() / root_correction2 + self.EPS))

    def state_dict(self) -> dict[str, Any]:
        """Moments and step count."""
        return {"steps": self.steps, "exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` saved."""
        self.steps = int(state["steps"])
        for mine, saved in zip(
            self.exp_avg + self.exp_avg_sq, state["exp_avg"] + state["exp_avg_sq"], strict=True
        ):
            mine.copy_(saved)


# ---------------------------------------------------------------------------------------------
# Loss terms
# ---------------------------------------------------------------------------------------------
class CoreConfig(Protocol):
    """What the core reads from a trainer's config (``DDPGConfig``, ``ActionEnsembleConfig``)."""

    @property
    def members(self) -> int: ...
    @property
    def tau(self) -> float: ...
    @property
    def twin_critics(self) -> bool: ...
    @property
    def policy_delay(self) -> int: ...
    @property
    def target_policy_noise(self) -> float: ...
    @property
    def target_noise_clip(self) -> float: ...


@dataclass(frozen=True)
class MemberBatch(Batch):
    """A :class:`Batch` that may end episodes: ``continues [N, B]`` is 1 − terminated."""

    continues: torch.Tensor | None = None


@dataclass(frozen=True)
class MemberTerms:
    """Each member's loss hyperparameters as tensors (from its :class:`MemberSpec`)."""

    gamma: torch.Tensor
    """``[N, 1]`` discount."""
    reward_scale: torch.Tensor
    """``[N, 1]`` factor on the batch's reward."""
    row_weights: torch.Tensor | None
    """``[N, B]`` 1/b_n on member n's first b_n rows, 0 after (None: every member uses all B)."""
    target_interval: torch.Tensor
    """``[N]`` actor updates between soft target updates."""

    @classmethod
    def of(cls, specs: Sequence[MemberSpec]) -> MemberTerms:
        """Stack the specs; batches are drawn at the largest batch size."""
        sizes = [s.batch_size for s in specs]
        weights = None
        if len(set(sizes)) > 1:
            rows = torch.arange(max(sizes))
            weights = torch.stack([(rows < b).float() / b for b in sizes])
        return cls(
            gamma=torch.tensor([[s.gamma] for s in specs]),
            reward_scale=torch.tensor([[s.reward_scale] for s in specs]),
            row_weights=weights,
            target_interval=torch.tensor([s.target_interval for s in specs]),
        )

    def batch_mean(self, values: torch.Tensor) -> torch.Tensor:
        """Each member's mean over its own rows: ``[..., N, B] → [..., N]``."""
        if self.row_weights is None:
            return values.mean(-1)
        return (values * self.row_weights).sum(-1)


def target_actions(
    actor_target: DeterministicActor, next_obs: torch.Tensor, cfg: CoreConfig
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
    cfg: CoreConfig,
    terms: MemberTerms,
) -> torch.Tensor:
    """Σ over members and copies of the Bellman MSE against c_n·r + γ_n·min_k Q'_k(s', ã')."""
    with torch.no_grad():
        next_q = critic_target(batch.next_obs, target_actions(actor_target, batch.next_obs, cfg))
        bootstrap = terms.gamma * next_q.min(0).values
        if isinstance(batch, MemberBatch) and batch.continues is not None:
            bootstrap = bootstrap * batch.continues
        target = terms.reward_scale * batch.reward + bootstrap
    q = critic(batch.obs, batch.action)
    return terms.batch_mean((q - target).pow(2)).sum()


def actor_loss(
    actor: DeterministicActor, critic: MemberCritics, obs: torch.Tensor, terms: MemberTerms
) -> torch.Tensor:
    """Σ_n −E[Q_{n,1}(s, μ_n(s))] over each member's own batch."""
    return -terms.batch_mean(critic(obs, actor(obs))[0]).sum()


def soft_update(target: nn.Module, online: nn.Module, row_tau: torch.Tensor) -> None:
    """θ' ← θ' + τ_r·(θ − θ') with one τ per stacked row (0 leaves that member's target)."""
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters(), strict=True):
            t.lerp_(o, row_tau.view(-1, *([1] * (t.ndim - 1))))


def uniform_specs(config: DDPGConfig) -> list[MemberSpec]:
    """N alike members of a ``DDPGConfig`` (its reward is scaled by the trainer, so c = 1)."""
    spec = MemberSpec(
        gamma=config.gamma,
        reward_scale=1.0,
        target_interval=1,
        actor_learning_rate=config.actor_learning_rate,
        critic_learning_rate=config.critic_learning_rate,
        batch_size=config.batch_size,
        hidden_sizes=config.hidden_sizes,
    )
    return [spec] * config.members


# ---------------------------------------------------------------------------------------------
# One gradient update
# ---------------------------------------------------------------------------------------------
class DeterministicLearner:
    """Actors, critics, their targets and optimisers; ``update`` is one DDPG/TD3 step.

    Without ``specs`` the N members are alike (``uniform_specs``) and the critics have the
    config's ``critic_hidden_sizes``; with specs each member has its own widths (actor and
    critic alike), discount, reward scale, learning rates, batch size and target interval.
    """

    def __init__(
        self,
        config: CoreConfig,
        obs_dim: int,
        action_dim: int,
        specs: Sequence[MemberSpec] | None = None,
        action_bounds: tuple[Sequence[float], Sequence[float]] | None = None,
    ) -> None:
        self.config = config
        if specs is None:
            ddpg = cast(DDPGConfig, config)
            specs = uniform_specs(ddpg)
            actor_sizes, critic_sizes = ddpg.hidden_sizes, ddpg.critic_hidden_sizes
            scale, bias = ddpg.action_scale, 0.0
            widths = None
        else:
            widths = [s.hidden_sizes for s in specs]
            actor_sizes = critic_sizes = padded_sizes(widths)
            if action_bounds is None:
                raise ValueError("members with specs need the env's action bounds")
        if action_bounds is not None:
            low, high = (np.asarray(b, np.float64) for b in action_bounds)
            scale, bias = ((high - low) / 2.0).tolist(), ((high + low) / 2.0).tolist()
        if len(specs) != config.members:
            raise ValueError(f"{len(specs)} member specs for {config.members} members")
        self.specs = list(specs)
        self.terms = MemberTerms.of(self.specs)
        n = config.members
        self.actor = DeterministicActor(n, obs_dim, action_dim, actor_sizes, scale, bias, widths)
        copies = 2 if config.twin_critics else 1
        self.critic = MemberCritics(n, copies, obs_dim, action_dim, critic_sizes, widths)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        actor_rates = torch.tensor([s.actor_learning_rate for s in self.specs])
        critic_rates = torch.tensor([s.critic_learning_rate for s in self.specs]).repeat(copies)
        self.actor_optimizer = StackedAdam(list(self.actor.parameters()), actor_rates)
        self.critic_optimizer = StackedAdam(list(self.critic.parameters()), critic_rates)
        self.actor_updates = 0

    def normalizers(self) -> list[ZScore]:
        """Every network's z-score (targets included)."""
        nets = (self.actor, self.critic, self.actor_target, self.critic_target)
        return [net.normalize for net in nets]

    def members_fn(self) -> MembersFn:
        """The actors as the evaluation's members function."""
        return members_fn(self.actor)

    def update(self, batch: Batch, update_index: int) -> dict[str, float]:
        """One critic step; every ``policy_delay``-th call also an actor step and soft updates
        of the targets of the members whose ``target_interval`` has come round."""
        cfg, terms = self.config, self.terms
        loss_q = critic_loss(self.critic, self.critic_target, self.actor_target, batch, cfg, terms)
        self.critic_optimizer.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_optimizer.step()
        info = {"losses/critic": loss_q.item() / cfg.members}
        if update_index % cfg.policy_delay != 0:
            return info

        self.critic.requires_grad_(False)  # the actor's gradient flows through Q, not into it
        loss_pi = actor_loss(self.actor, self.critic, batch.obs, terms)
        self.actor_optimizer.zero_grad(set_to_none=True)
        loss_pi.backward()
        self.actor_optimizer.step()
        self.critic.requires_grad_(True)
        due = (self.actor_updates % terms.target_interval == 0).float() * cfg.tau
        self.actor_updates += 1
        soft_update(self.actor_target, self.actor, due)
        soft_update(self.critic_target, self.critic, due.repeat(self.critic.copies))
        return info | {"losses/actor": loss_pi.item() / cfg.members}

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers and the actor-update count."""
        names = ("actor", "critic", "actor_target", "critic_target")
        state = {
            n: getattr(self, n).state_dict()
            for n in (*names, "actor_optimizer", "critic_optimizer")
        }
        return state | {"actor_updates": self.actor_updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what ``state_dict`` saved."""
        for name, value in state.items():
            if name == "actor_updates":
                self.actor_updates = int(value)
            else:
                getattr(self, name).load_state_dict(value)


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
class DeterministicTrainer(OffPolicyTrainer):
    """A DDPG or TD3 run between passes (``trainer.members.OffPolicyTrainer``).

    With ``specs`` (seed 001's differently tuned members) each member's discount, learning rates,
    batch size, widths and reward factor (applied on top of the config's c_r) come from its spec,
    not from the config; ``copies`` of the buildings default to one per member.
    """

    stochastic = False
    config: DDPGConfig

    def __init__(
        self,
        config: DDPGConfig,
        specs: Sequence[MemberSpec] | None = None,
        copies: int | None = None,
    ) -> None:
        super().__init__(config, copies)
        c_a = config.action_scale
        bounds = None if specs is None else ([-c_a], [c_a])
        self.learner: DeterministicLearner = DeterministicLearner(
            config, self.env.obs_dim, 1, specs, bounds
        )
        self.batch_size = max(s.batch_size for s in self.learner.specs)
        """Rows drawn per member; a spec with a smaller batch uses its first ``batch_size``."""
        # A multiple of the env count keeps member n on rows ≡ n (mod N) through every wrap.
        capacity = config.buffer_size - config.buffer_size % self.env.num_envs
        if capacity == 0:
            raise ValueError(f"buffer_size must be >= {self.env.num_envs} (one hour of envs)")
        self.buffer = ReplayBuffer(capacity, self.env.obs_dim, 1)
        self.noise = OrnsteinUhlenbeck(
            (self.env.num_envs, 1), config.ou_theta, config.ou_sigma * config.action_scale
        )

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
        obs = self.reset_env()
        self.noise.reset()
        for _ in range(self.steps_per_pass):
            action = self.act(obs)
            step = self.step_env(obs, action)
            self.buffer.add(obs, action, step.reward_price, step.reward_emission, step.obs)
            self.env_steps += 1
            obs = step.obs
            if self.rewards is None and self.env_steps >= cfg.observation_steps:
                self.fit_normalization_from_buffer()
            elif self.rewards is not None:
                self.learn(losses)
            if step.done:
                break
        return self.finish_pass(losses, start)

    def sample_rows(self) -> np.ndarray:
        """``[N, batch]`` buffer rows, each member's from its own rows (≡ n mod N)."""
        n = self.config.members
        rows = self.rng.integers(0, self.buffer.size // n, size=(n, self.batch_size))
        return np.asarray(rows * n + np.arange(n)[:, None])

    def sample_batch(self) -> Batch:
        """One batch per member from the rows :meth:`sample_rows` draws, rewards normalised."""
        buf, idx = self.buffer, self.sample_rows()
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


def export(result: TrainResult, out_dir: Path, *, name: str, version: str, **kwargs: Any) -> Path:
    """Write a trained DDPG/TD3 ensemble as a bundle (``trainer.members.export_members``)."""
    actor = cast(DeterministicActor, result.actor)
    return export_members(
        result,
        actor.weights(),
        members_fn(actor),
        out_dir,
        name=name,
        version=version,
        **kwargs,
    )
