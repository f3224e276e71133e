"""PPO ensembles (seed 002's main member) on the SAC trainer's task: clip + adaptive KL, GAE.

Reads top to bottom like CleanRL's ``ppo_continuous_action.py``: networks, advantage estimate,
loss terms, the update, and the loop. Settings are RLlib's PPO defaults, which seed 002 used (see
``trainer.config.PPOConfig``, which also says where they depart for CityLearn).

* N independent members, stacked: member n has its own policy π_n and value network V_n, acts in
  its own copies of the 5 source buildings and learns only from its own rollouts.
* The SAC trainer's exploration passes (uniform actions) fit the observation and reward z-scores;
  PPO learns on-policy afterwards. Rollouts of ``rollout_hours`` end with the pass and bootstrap
  from V(s_T): the end of the data is a time limit, not a terminal state.
* Loss per member: −E[min(ρ·Â, clip(ρ, 1 ± ε)·Â)] + β_n·KL(π_old ‖ π) + c_v·E[(V − R)²], with
  ρ = π(x|s)/π_old(x|s), Â and R from GAE(γ, λ), β_n adapted after every rollout.

**What σ means for a PPO member.** The policy is a tanh-squashed Gaussian, exactly the SAC
member's form (``trainer.networks.StackedActor``): x ~ N(μ(s), σ(s)²) and the battery gets
a = action_bias + action_scale·tanh(x). σ(s) is the standard deviation of that pre-tanh Gaussian,
state-dependent, from the policy's own log-σ head bounded to [LOG_STD_MIN, LOG_STD_MAX] as in the
bundle (RLlib's ``free_log_std=False``: the network outputs log σ). The exported ``action`` is the
deterministic image of the Gaussian's mean, bias + scale·tanh(μ) (not E[a]), and the exported
``sigma`` is σ(s) — the spread the member samples with, which σ-weighting reads as its uncertainty.
The tanh's Jacobian does not depend on the policy's parameters, so probability ratios and the KL
are those of the pre-tanh Gaussians, computed on the stored pre-tanh samples x.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from trainer.config import PPOConfig
from trainer.evaluation import MembersFn
from trainer.export import stacked_weights
from trainer.members import MemberTrainer, TrainResult, export_members
from trainer.networks import (
    StackedActor,
    StackedLinear,
    ZScore,
    ensemble_members_fn,
    stacked_layers,
)

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
ADVANTAGE_STD_FLOOR = 1e-8
"""Added to the advantages' std when standardising them, so a constant rollout stays finite."""


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------
class StackedValue(nn.Module):
    """N state-value networks V_n(s) with stacked weights, hidden layers ReLU."""

    normalize: ZScore

    def __init__(self, members: int, obs_dim: int, hidden_sizes: tuple[int, ...]) -> None:
        super().__init__()
        self.normalize = ZScore(obs_dim)
        sizes = (obs_dim, *hidden_sizes)
        self.hidden = stacked_layers(members, sizes)
        self.fc_value = StackedLinear(members, sizes[-1], 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """V ``[N, B]`` for raw ``obs [N, B, F]``."""
        x = self.normalize(obs)
        for layer in self.hidden:
            x = F.relu(layer(x))
        return self.fc_value(x).squeeze(-1)


# ---------------------------------------------------------------------------------------------
# Advantage estimate and loss terms
# ---------------------------------------------------------------------------------------------
def gae(
    reward: np.ndarray, value: np.ndarray, last_value: np.ndarray, gamma: float, lam: float
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimate over time axis 0, every env at once (no terminal states).

    Args:
        reward: ``[T, E]`` training rewards.
        value: ``[T, E]`` V(s_t) at collection.
        last_value: ``[E]`` V(s_T), bootstrapping the rollout's end.
        gamma: discount γ.
        lam: GAE λ.

    Returns:
        Advantages Â ``[T, E]`` and returns R = Â + V, float32.
    """
    next_value = np.concatenate([value[1:], last_value[None]], axis=0)
    delta = reward + gamma * next_value - value
    advantage = np.zeros_like(delta, dtype=np.float64)
    running = np.zeros(delta.shape[1:], np.float64)
    for t in range(len(delta) - 1, -1, -1):  # a recursion in t; vectorised over envs
        running = delta[t] + gamma * lam * running
        advantage[t] = running
    return advantage.astype(np.float32), (advantage + value).astype(np.float32)


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log N(x; μ, σ²) summed over the action dimension: ``[..., D] → [...]``."""
    return (-0.5 * ((x - mean) / log_std.exp()).pow(2) - log_std - LOG_SQRT_2PI).sum(-1)


def gaussian_kl(
    old_mean: torch.Tensor, old_log_std: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
) -> torch.Tensor:
    """KL(N(μ₀, σ₀²) ‖ N(μ, σ²)) summed over the action dimension: ``[..., D] → [...]``."""
    var_ratio = (2.0 * (old_log_std - log_std)).exp()
    gap = ((old_mean - mean) / log_std.exp()).pow(2)
    return (0.5 * (var_ratio + gap - 1.0) - (old_log_std - log_std)).sum(-1)


@dataclass(frozen=True)
class Rollout:
    """One rollout per member, member-major: ``[N, M, ·]`` with M transitions each."""

    obs: torch.Tensor
    x: torch.Tensor
    """Pre-tanh samples ``[N, M, D]``."""
    log_prob: torch.Tensor
    """log π_old(x|s) of the pre-tanh Gaussian, ``[N, M]``."""
    mean: torch.Tensor
    log_std: torch.Tensor
    advantage: torch.Tensor
    returns: torch.Tensor

    def rows(self, idx: torch.Tensor) -> Rollout:
        """Member n's transitions ``idx[n]`` (``idx [N, m]``), for every field."""
        members = torch.arange(idx.shape[0]).unsqueeze(1)
        return Rollout(*(getattr(self, f)[members, idx] for f in self.__dataclass_fields__))


def ppo_losses(
    actor: StackedActor, value: StackedValue, batch: Rollout, clip_ratio: float
) -> dict[str, torch.Tensor]:
    """Per-member terms ``[N]``: clipped surrogate, KL(old ‖ new), value MSE, clip fraction."""
    mean, log_std = actor(batch.obs)
    ratio = (gaussian_log_prob(batch.x, mean, log_std) - batch.log_prob).exp()
    clipped = ratio.clamp(1.0 - clip_ratio, 1.0 + clip_ratio)
    surrogate = torch.minimum(ratio * batch.advantage, clipped * batch.advantage)
    return {
        "policy": -surrogate.mean(-1),
        "kl": gaussian_kl(batch.mean, batch.log_std, mean, log_std).mean(-1),
        "value": (value(batch.obs) - batch.returns).pow(2).mean(-1),
        "clip_fraction": ((ratio - 1.0).abs() > clip_ratio).float().mean(-1).detach(),
    }


def standardized_advantages(rollout: Rollout) -> Rollout:
    """``rollout`` with each member's advantages shifted and scaled to mean 0, std 1 (RLlib's
    ``standardize_fields``): the surrogate's step no longer grows with the reward's scale."""
    advantage = rollout.advantage
    mean = advantage.mean(-1, keepdim=True)
    std = advantage.std(-1, keepdim=True, unbiased=False)
    return dataclasses.replace(rollout, advantage=(advantage - mean) / (std + ADVANTAGE_STD_FLOOR))


# ---------------------------------------------------------------------------------------------
# One update (all epochs over a rollout)
# ---------------------------------------------------------------------------------------------
class PPOLearner:
    """Policies, value networks, one Adam for both, and each member's KL weight β_n."""

    def __init__(self, config: PPOConfig, obs_dim: int, action_dim: int) -> None:
        self.config = config
        self.actor = StackedActor(
            config.members, obs_dim, action_dim, config.hidden_sizes, config.action_scale
        )
        self.value = StackedValue(config.members, obs_dim, config.value_hidden_sizes)
        params = [*self.actor.parameters(), *self.value.parameters()]
        # Adam is elementwise and the members' losses are summed, so members stay independent.
        self.optimizer = torch.optim.Adam(params, lr=config.learning_rate)
        self.kl_coeff = torch.full((config.members,), config.kl_coeff, dtype=torch.float64)

    def normalizers(self) -> list[ZScore]:
        """Both networks' z-scores."""
        return [self.actor.normalize, self.value.normalize]

    def members_fn(self) -> MembersFn:
        """The policies as the evaluation's members function (deterministic action, σ)."""
        return ensemble_members_fn(self.actor)

    def update(self, rollout: Rollout, rng: np.random.Generator) -> list[dict[str, float]]:
        """``epochs`` shuffled passes of minibatch steps, then adapt each β_n; one log per step."""
        cfg = self.config
        n, m = rollout.advantage.shape
        size = min(cfg.minibatch_size, m)
        if cfg.normalize_advantage:
            rollout = standardized_advantages(rollout)
        logs, kls = [], []
        for _ in range(cfg.epochs):
            order = torch.from_numpy(np.argsort(rng.random((n, m)), axis=1))
            for start in range(0, m - size + 1, size):
                terms = ppo_losses(
                    self.actor,
                    self.value,
                    rollout.rows(order[:, start : start + size]),
                    cfg.clip_ratio,
                )
                beta = self.kl_coeff.to(terms["kl"].dtype)
                loss = terms["policy"] + beta * terms["kl"] + cfg.value_loss_coeff * terms["value"]
                self.optimizer.zero_grad(set_to_none=True)
                loss.sum().backward()
                self.optimizer.step()
                kls.append(terms["kl"].detach())
                logs.append({f"losses/{k}": v.mean().item() for k, v in terms.items()})
        self.adapt_kl_coeff(torch.stack(kls).mean(0).to(torch.float64))
        for log in logs:
            log["charts/clip_fraction"] = log.pop("losses/clip_fraction")
            log["charts/kl_coeff"] = self.kl_coeff.mean().item()
        return logs

    def adapt_kl_coeff(self, kl: torch.Tensor) -> None:
        """RLlib's rule per member: β ×1.5 if KL > 2·target, ×0.5 if KL < ½·target."""
        target = self.config.kl_target
        self.kl_coeff = torch.where(kl > 2.0 * target, self.kl_coeff * 1.5, self.kl_coeff)
        self.kl_coeff = torch.where(kl < 0.5 * target, self.kl_coeff * 0.5, self.kl_coeff)

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimiser and KL weights."""
        return {
            "actor": self.actor.state_dict(),
            "value": self.value.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "kl_coeff": self.kl_coeff.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what ``state_dict`` saved."""
        self.actor.load_state_dict(state["actor"])
        self.value.load_state_dict(state["value"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.kl_coeff = state["kl_coeff"].clone()


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
class PPOTrainer(MemberTrainer):
    """A PPO run between passes (``trainer.members.MemberTrainer``)."""

    stochastic = True
    config: PPOConfig

    def __init__(self, config: PPOConfig) -> None:
        super().__init__(config)
        self.learner: PPOLearner = PPOLearner(config, self.env.obs_dim, self.policy_action_dim())
        # Exploration transitions (obs, reward_price, reward_emission) until the z-scores are fit.
        self.exploration: list[list[np.ndarray]] = [[], [], []]

    def policy_action_dim(self) -> int:
        """D of the policy's Gaussian: one battery action (a selection model: one per member)."""
        return 1

    def env_action(self, obs: np.ndarray, x: torch.Tensor) -> np.ndarray:
        """The env rows' actions ``[E, 1]`` for pre-tanh samples ``x [N, buildings, D]``.

        A member acts c_a·tanh(x); ``trainer.gating`` overrides this to weigh frozen members.
        """
        actor = self.learner.actor
        return self.env_major(torch.tanh(x) * actor.action_scale + actor.action_bias)

    def run_pass(self) -> dict[str, Any]:
        """Explore (uniform actions) or collect rollouts and update; returns the pass's record."""
        start = time.perf_counter()
        exploring = self.passes_done < self.config.exploration_passes
        losses = self._explore() if exploring else self._learn()
        if exploring and self.passes_done + 1 == self.config.exploration_passes:
            obs, price, emission = (np.concatenate(part) for part in self.exploration)
            self.fit_normalization(obs, price, emission)
            self.exploration = [[], [], []]
        return self.finish_pass(losses, start)

    def _explore(self) -> dict[str, list[float]]:
        c_a = self.config.action_scale
        obs = self.reset_env()
        for _ in range(self.steps_per_pass):
            step = self.step_env(obs, self.rng.uniform(-c_a, c_a, (len(obs), 1)).astype(np.float32))
            self.exploration[0].append(obs)
            self.exploration[1].append(step.reward_price)
            self.exploration[2].append(step.reward_emission)
            self.env_steps += 1
            obs = step.obs
            if step.done:
                break
        return {}

    def _learn(self) -> dict[str, list[float]]:
        losses: dict[str, list[float]] = {}
        obs = self.reset_env()
        hours = 0
        while hours < self.steps_per_pass:
            obs, steps, last_value, done = self.collect(obs, self.steps_per_pass - hours)
            hours += len(steps)
            for log in self.learner.update(self.rollout(steps, last_value), self.rng):
                for key, value in log.items():
                    losses.setdefault(key, []).append(value)
                self.updates += 1
            if done:
                break
        return losses

    def collect(
        self, obs: np.ndarray, hours_left: int
    ) -> tuple[np.ndarray, list[dict[str, np.ndarray]], np.ndarray, bool]:
        """Act for up to ``rollout_hours``: the last obs, each hour's rows, V(s_T), pass done."""
        actor, value = self.learner.actor, self.learner.value
        steps: list[dict[str, np.ndarray]] = []
        done = False
        for _ in range(min(self.config.rollout_hours, hours_left)):
            with torch.no_grad():
                member_obs = self.member_major(obs)
                mean, log_std = actor(member_obs)
                x = mean + log_std.exp() * torch.randn_like(mean)
                row = {
                    "obs": obs,
                    "x": self.env_major(x),
                    "log_prob": self.env_major(gaussian_log_prob(x, mean, log_std).unsqueeze(-1)),
                    "mean": self.env_major(mean),
                    "log_std": self.env_major(log_std),
                    "value": self.env_major(value(member_obs).unsqueeze(-1)),
                }
            step = self.step_env(obs, self.env_action(obs, x))
            row |= {"reward_price": step.reward_price, "reward_emission": step.reward_emission}
            steps.append(row)
            self.env_steps += 1
            obs = step.obs
            if step.done:
                done = True
                break
        with torch.no_grad():
            last_value = self.env_major(value(self.member_major(obs)).unsqueeze(-1))
        return obs, steps, last_value, done

    def training_reward(self, stacked: dict[str, np.ndarray]) -> np.ndarray:
        """The reward ``[T, E]`` PPO maximises for the collected hours ``stacked`` (``[T, E, ·]``
        each): the z-scored bill. ``trainer.gail`` overrides it with its discriminator's."""
        assert self.rewards is not None, "learning starts only after exploration fitted them"
        reward: np.ndarray = self.rewards(stacked["reward_price"], stacked["reward_emission"])
        return reward

    def rollout(self, steps: list[dict[str, np.ndarray]], last_value: np.ndarray) -> Rollout:
        """The collected hours as member-major tensors, with GAE advantages and returns."""
        cfg = self.config
        stacked = {k: np.stack([row[k] for row in steps]) for k in steps[0]}
        reward = self.training_reward(stacked)
        advantage, returns = gae(
            reward,
            stacked["value"][..., 0],
            last_value[..., 0],
            cfg.gamma,
            cfg.gae_lambda,
        )
        fields = {"advantage": advantage[..., None], "returns": returns[..., None]}
        fields |= {k: stacked[k] for k in ("obs", "x", "log_prob", "mean", "log_std")}

        def member_major(rows: np.ndarray) -> torch.Tensor:
            # [T, E, K] → [N, T·buildings, K]: env e is member e % N.
            t, e, k = rows.shape
            n = cfg.members
            grouped = rows.reshape(t, e // n, n, k).transpose(2, 0, 1, 3)
            return torch.from_numpy(np.ascontiguousarray(grouped.reshape(n, -1, k), np.float32))

        tensors = {k: member_major(v) for k, v in fields.items()}
        for key in ("log_prob", "advantage", "returns"):
            tensors[key] = tensors[key].squeeze(-1)
        return Rollout(**tensors)

    def extra_state(self) -> dict[str, Any]:
        """Exploration data not yet fitted (a run checkpointed between exploration passes)."""
        return {
            "exploration": [[torch.from_numpy(r.copy()) for r in part] for part in self.exploration]
        }

    def load_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`extra_state` saved."""
        self.exploration = [[r.numpy() for r in part] for part in state["exploration"]]


def export(result: TrainResult, out_dir: Path, *, name: str, version: str, **kwargs: Any) -> Path:
    """Write a trained PPO ensemble as a stochastic bundle (``trainer.members.export_members``)."""
    actor = cast(StackedActor, result.actor)
    return export_members(
        result,
        stacked_weights(actor),
        ensemble_members_fn(actor),
        out_dir,
        name=name,
        version=version,
        **kwargs,
    )
