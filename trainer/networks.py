"""The stacked networks every trainer builds on: N members' layers as one batched matmul.

``StackedLinear`` is the layer, ``ZScore`` the observation normaliser every network starts with
(its statistics from ``zscore_statistics``, its mask from ``observation_mask``),
``StackedActor`` the tanh-squashed Gaussian actor (SAC's members, PPO's policies, the gate's body)
whose layout maps one-to-one onto ``bundles.stacked.StackedActorWeights``, and
``ensemble_members_fn`` wraps such an actor as ``trainer.evaluation``'s members function.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from bundles.stacked import LOG_STD_MAX, LOG_STD_MIN

STD_FLOOR = 1e-5
"""Added to every z-score std (as in the paper's code) so that constant features stay finite."""


def zscore_statistics(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and std (+ ``STD_FLOOR``) of ``obs [M, F]``, in float64."""
    obs64 = obs.astype(np.float64)
    return obs64.mean(0), obs64.std(0) + STD_FLOOR


def observation_mask(names: Sequence[str], ignored: Sequence[str]) -> np.ndarray:
    """1 for observations the networks see, 0 for the ``ignored`` ones (names must exist)."""
    unknown = sorted(set(ignored) - set(names))
    if unknown:
        raise ValueError(f"ignored_observations has unknown names {unknown}; known: {list(names)}")
    return np.array([0.0 if n in ignored else 1.0 for n in names], np.float32)


class StackedLinear(nn.Module):
    """``members`` independent linear layers as one batched matmul: ``[N, B, in] → [N, B, out]``.

    Each member is initialised like ``nn.Linear`` (uniform ±1/√in for weight and bias).
    """

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(
            torch.empty(members, in_features, out_features).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(torch.empty(members, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply member n's layer to ``x[n]``; a 2-D ``x [B, in]`` is shared by every member."""
        if x.ndim == 2:
            return torch.matmul(x, self.weight) + self.bias.unsqueeze(1)
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight)


def stacked_layers(members: int, sizes: Sequence[int]) -> nn.ModuleList:
    """``members`` stacked MLP layers ``sizes[0] → sizes[1] → …`` (no activation: the caller's
    forward applies it), initialised in order, so every network built from it seeds alike."""
    return nn.ModuleList(StackedLinear(members, i, o) for i, o in itertools.pairwise(sizes))


class ZScore(nn.Module):
    """z-score of raw observations with the exploration data's statistics; ignored ones read 0."""

    obs_mean: torch.Tensor
    obs_std: torch.Tensor
    obs_mask: torch.Tensor

    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("obs_mask", torch.ones(obs_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Return ``(obs − mean) / std · mask``."""
        return (obs - self.obs_mean) / self.obs_std * self.obs_mask

    def load_statistics(self, mean: np.ndarray, std: np.ndarray, mask: np.ndarray) -> None:
        """Install the statistics (and the mask of observations to ignore)."""
        self.obs_mean.copy_(torch.as_tensor(mean))
        self.obs_std.copy_(torch.as_tensor(std))
        self.obs_mask.copy_(torch.as_tensor(mask))


class StackedActor(nn.Module):
    """N tanh-squashed Gaussian actors with stacked weights (CleanRL's ``Actor``, batched).

    Member n: ``h = relu(... relu(z(o) W₁ + b₁) ...)``, ``μ = h W_μ + b_μ``,
    ``log σ = LOG_STD_MIN + ½(LOG_STD_MAX − LOG_STD_MIN)(tanh(h W_σ + b_σ) + 1)``,
    action ``a = action_bias + action_scale · tanh(x)``, ``x ~ N(μ, σ)`` (training) or ``x = μ``.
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
        action_scale: float,
    ) -> None:
        super().__init__()
        self.members = members
        self.normalize = ZScore(obs_dim)
        sizes = (obs_dim, *hidden_sizes)
        self.hidden = stacked_layers(members, sizes)
        self.fc_mean = StackedLinear(members, sizes[-1], action_dim)
        self.fc_log_std = StackedLinear(members, sizes[-1], action_dim)
        # Stored on the module so that exports carry the scaling (action_bias is 0 for [-1, 1]).
        self.register_buffer("action_scale", torch.full((action_dim,), action_scale))
        self.register_buffer("action_bias", torch.zeros(action_dim))

    def hidden_layers(self) -> list[StackedLinear]:
        """The hidden layers, typed (``nn.ModuleList`` iterates as plain modules)."""
        return [cast(StackedLinear, layer) for layer in self.hidden]

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, log_std)`` ``[N, B, D]`` for raw ``obs [N, B, F]`` or shared ``[B, F]``."""
        x = self.normalize(obs)
        for layer in self.hidden:
            x = F.relu(layer(x))
        log_std = torch.tanh(self.fc_log_std(x))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1.0)
        return self.fc_mean(x), log_std

    def get_action(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reparameterised sample: ``(action, log_prob [N, B, 1], deterministic action)``."""
        mean, log_std = self(obs)
        std = log_std.exp()
        x_t = mean + std * torch.randn_like(mean)
        y_t = torch.tanh(x_t)
        action = y_t * self.action_scale + self.action_bias
        log_prob = -0.5 * ((x_t - mean) / std).pow(2) - log_std - 0.5 * math.log(2.0 * math.pi)
        # Change of variables through a = bias + scale·tanh(x) (CleanRL's "enforcing action bound").
        log_prob = log_prob - torch.log(self.action_scale * (1.0 - y_t.pow(2)) + 1e-6)
        deterministic = torch.tanh(mean) * self.action_scale + self.action_bias
        return action, log_prob.sum(-1, keepdim=True), deterministic

    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Deterministic actions and σ ``[N, B, D]``: what the exported bundle computes."""
        mean, log_std = self(obs)
        return torch.tanh(mean) * self.action_scale + self.action_bias, log_std.exp()


def ensemble_members_fn(
    actor: StackedActor,
) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Wrap ``actor`` as the evaluation's ``obs [B, F] → (actions, sigma) [B, N, D]`` function."""

    def members(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            action, sigma = actor.act(torch.as_tensor(obs, dtype=torch.float32))
        return action.transpose(0, 1).numpy(), sigma.transpose(0, 1).numpy()

    return members
