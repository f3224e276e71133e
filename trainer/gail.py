"""GAIL members (Ho & Ermon 2016; seed 002's fourth base model): PPO imitating an expert's actions.

Reads top to bottom like CleanRL: the expert's pairs, the discriminator, its loss and the reward it
gives, then the trainer. The policy learner *is* ``trainer.ppo``'s (``PPOTrainer`` /
``PPOLearner``: the same stacked tanh-Gaussian policies, value networks, clipped surrogate, adaptive
KL and GAE); GAIL changes only the reward PPO maximises.

* **The expert** is the stochastic DP of ``clients.sim.sdp`` (``default_policy()``, fitted on fold
  1's sources' train split), run closed loop over the run's source buildings and train split with
  ``clients.sim.rollout.run_policy``: its (observation, action) pairs are fixed for the run. Its
  actions are clipped to the policy's range [−c_a, c_a] before the discriminator sees them (the DP
  may ask up to the battery's 5 kW / 6.4 kWh = 0.78; otherwise D would separate the two by |a|
  alone, a difference the policy cannot close).
* **The discriminator** D_n(s, a) = σ(f_n(z(s), a / c_a)), one per member (stacked, so members stay
  independent as in PPO), a small ReLU MLP over the z-scored observation (the policy's statistics
  and ignored observations) and the scaled action. After every rollout it takes
  ``discriminator_epochs`` passes of minibatch steps of the binary cross-entropy with the expert's
  pairs labelled 1 and the member's own labelled 0.
* **The reward** of a policy pair is r = −log(1 − D(s, a)) = softplus(f(s, a)), computed with the
  just-updated D; PPO then updates on it in place of the bill. Why this form rather than log D or
  log D − log(1 − D): it is positive and grows without bound as a pair looks more expert-like, so
  the policy is never rewarded for ending early — and a CityLearn episode cannot end early (every
  rollout runs to the time limit), so that bias of the positive form costs nothing here, while
  log D's gradient vanishes where the policy is still far from the expert (D → 0).
* The first passes take uniform actions, as every trainer's, to fit the z-scores (the bill's
  z-scores too, which GAIL does not use); the policy is tested on the fold's targets by the bill
  after every learning pass, and exports as PPO's members do (``trainer.ppo.export``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from clients.sim.rollout import run_policy
from clients.sim.sdp import default_policy
from clients.sim.vec_env import VecBatteryEnv
from trainer.config import GAILConfig
from trainer.members import training_buildings
from trainer.networks import StackedLinear, ZScore, stacked_layers
from trainer.ppo import PPOTrainer


# ---------------------------------------------------------------------------------------------
# The expert's pairs
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExpertPairs:
    """The expert's closed-loop (observation, action) pairs: ``obs [M, F]``, ``action [M, 1]``."""

    obs: np.ndarray
    action: np.ndarray


def expert_pairs(
    buildings: tuple[int, ...], split: str, action_scale: float, hours: int | None = None
) -> ExpertPairs:
    """The stochastic DP run over ``buildings``' ``split``, actions clipped to ±``action_scale``.

    Args:
        buildings: the buildings it acts on (all at once, one env each).
        split: the data split (``"train"`` for a training run).
        action_scale: c_a, the policy's action bound the actions are clipped to.
        hours: stop after this many hours (None: the whole split).
    """
    expert = default_policy()
    obs_rows: list[np.ndarray] = []
    action_rows: list[np.ndarray] = []

    def recorded(obs: np.ndarray) -> np.ndarray:
        action = np.asarray(expert(obs), dtype=np.float64)
        obs_rows.append(np.asarray(obs, np.float32))
        action_rows.append(action)
        return action

    run_policy(VecBatteryEnv(list(buildings), split), recorded, hours=hours)
    action = np.clip(np.concatenate(action_rows), -action_scale, action_scale)
    return ExpertPairs(np.concatenate(obs_rows), action.astype(np.float32)[:, None])


# ---------------------------------------------------------------------------------------------
# The discriminator, its loss and its reward
# ---------------------------------------------------------------------------------------------
class StackedDiscriminator(nn.Module):
    """N discriminators' logits f_n(s, a) (D = σ(f)), hidden layers ReLU, stacked weights."""

    normalize: ZScore

    def __init__(
        self,
        members: int,
        obs_dim: int,
        action_dim: int,
        hidden_sizes: tuple[int, ...],
        action_scale: float,
    ) -> None:
        super().__init__()
        self.normalize = ZScore(obs_dim)
        self.action_scale = action_scale
        sizes = (obs_dim + action_dim, *hidden_sizes)
        self.hidden = stacked_layers(members, sizes)
        self.fc_logit = StackedLinear(members, sizes[-1], 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Logits ``[N, B]`` for raw ``obs [N, B, F]`` and battery actions ``action [N, B, D]``."""
        x = torch.cat([self.normalize(obs), action / self.action_scale], dim=-1)
        for layer in self.hidden:
            x = F.relu(layer(x))
        return self.fc_logit(x).squeeze(-1)


def discriminator_loss(expert_logit: torch.Tensor, policy_logit: torch.Tensor) -> torch.Tensor:
    """Per-member binary cross-entropy ``[N]``: −E log D(expert) − E log(1 − D(policy))."""
    expert = F.binary_cross_entropy_with_logits(
        expert_logit, torch.ones_like(expert_logit), reduction="none"
    )
    policy = F.binary_cross_entropy_with_logits(
        policy_logit, torch.zeros_like(policy_logit), reduction="none"
    )
    return expert.mean(-1) + policy.mean(-1)


def imitation_reward(logit: torch.Tensor) -> torch.Tensor:
    """r = −log(1 − D) = softplus(f) for D = σ(f): positive, increasing in D."""
    return F.softplus(logit)


# ---------------------------------------------------------------------------------------------
# The trainer: PPO's, with the discriminator's reward
# ---------------------------------------------------------------------------------------------
class GAILTrainer(PPOTrainer):
    """A PPO run (``trainer.ppo.PPOTrainer``) on the discriminator's reward."""

    config: GAILConfig

    def __init__(self, config: GAILConfig) -> None:
        super().__init__(config)
        self.discriminator = StackedDiscriminator(
            config.members,
            self.env.obs_dim,
            1,
            config.discriminator_hidden_sizes,
            config.action_scale,
        )
        self.discriminator_optimizer = torch.optim.Adam(
            self.discriminator.parameters(), lr=config.discriminator_learning_rate
        )
        self.discriminator_losses: list[float] = []  # this pass's, for its record
        hours = config.max_pass_steps if config.max_pass_steps > 0 else None
        self.expert = expert_pairs(
            training_buildings(config), "train", config.action_scale, hours=hours
        )

    def fit_normalization(
        self, obs: np.ndarray, reward_price: np.ndarray, reward_emission: np.ndarray
    ) -> None:
        """PPO's z-scores, and the same statistics for the discriminator's observation."""
        super().fit_normalization(obs, reward_price, reward_emission)
        policy = self.learner.actor.normalize
        self.discriminator.normalize.load_statistics(
            policy.obs_mean.numpy(), policy.obs_std.numpy(), policy.obs_mask.numpy()
        )

    def training_reward(self, stacked: dict[str, np.ndarray]) -> np.ndarray:
        """Update D on this rollout against the expert, then its reward per row ``[T, E]``."""
        obs = self._member_rows(stacked["obs"])
        actor = self.learner.actor
        action = self._member_rows(
            np.tanh(stacked["x"]) * actor.action_scale.numpy() + actor.action_bias.numpy()
        )
        self.discriminator_losses.extend(self.update_discriminator(obs, action))
        with torch.no_grad():
            reward = imitation_reward(self.discriminator(obs, action))  # [N, T·buildings]
        t, e = stacked["obs"].shape[:2]
        n = self.config.members
        # Member n's row t·b + j is env j·N + n at hour t (``member_major``'s layout).
        return reward.reshape(n, t, e // n).permute(1, 2, 0).reshape(t, e).numpy()

    def _member_rows(self, rows: np.ndarray) -> torch.Tensor:
        """``[T, E, K]`` env rows as ``[N, T·buildings, K]`` member-major float32."""
        per_hour = [self.member_major(np.ascontiguousarray(r, np.float32)) for r in rows]
        stacked = torch.stack(per_hour, dim=1)  # [N, T, buildings, K]
        return stacked.reshape(stacked.shape[0], -1, stacked.shape[-1])

    def update_discriminator(self, obs: torch.Tensor, action: torch.Tensor) -> list[float]:
        """``discriminator_epochs`` shuffled passes over the member pairs, each minibatch against as
        many expert pairs drawn uniformly; returns each step's mean loss."""
        cfg = self.config
        n, m = obs.shape[:2]
        size = min(cfg.discriminator_batch_size, m)
        expert_obs = torch.from_numpy(self.expert.obs)
        expert_action = torch.from_numpy(self.expert.action)
        losses = []
        for _ in range(cfg.discriminator_epochs):
            order = torch.from_numpy(np.argsort(self.rng.random((n, m)), axis=1))
            for start in range(0, m - size + 1, size):
                idx = order[:, start : start + size]
                members = torch.arange(n).unsqueeze(1)
                drawn = torch.from_numpy(self.rng.integers(0, len(expert_obs), (n, size)))
                loss = discriminator_loss(
                    self.discriminator(expert_obs[drawn], expert_action[drawn]),
                    self.discriminator(obs[members, idx], action[members, idx]),
                )
                self.discriminator_optimizer.zero_grad(set_to_none=True)
                loss.sum().backward()
                self.discriminator_optimizer.step()
                losses.append(loss.mean().item())
        return losses

    def _learn(self) -> dict[str, list[float]]:
        self.discriminator_losses = []
        losses = super()._learn()
        return losses | {"losses/discriminator": self.discriminator_losses or [float("nan")]}

    def extra_state(self) -> dict[str, Any]:
        """PPO's, plus the discriminator and its optimiser."""
        return super().extra_state() | {
            "discriminator": self.discriminator.state_dict(),
            "discriminator_optimizer": self.discriminator_optimizer.state_dict(),
        }

    def load_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`extra_state` saved."""
        super().load_extra_state(state)
        self.discriminator.load_state_dict(state["discriminator"])
        self.discriminator_optimizer.load_state_dict(state["discriminator_optimizer"])
