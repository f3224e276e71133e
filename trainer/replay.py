"""The off-policy trainers' (SAC, TD3, DDPG) replay memory and the batch they sample from it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


class ReplayBuffer:
    """Fixed-capacity ring buffer of raw transitions, sampled uniformly; rewards kept per component.

    There is no ``done`` flag: an episode ends because the split's data ends, which is a time limit,
    not a terminal state of the battery, so every transition bootstraps from its next observation.
    """

    FIELDS = ("obs", "action", "reward_price", "reward_emission", "next_obs")

    def __init__(self, capacity: int, obs_dim: int, action_dim: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, action_dim), np.float32)
        self.reward_price = np.zeros(capacity, np.float32)
        self.reward_emission = np.zeros(capacity, np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.pos = 0
        self.size = 0

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward_price: np.ndarray,
        reward_emission: np.ndarray,
        next_obs: np.ndarray,
    ) -> None:
        """Append one row per environment (``obs [E, F]``, ``action [E, D]``, rewards ``[E]``)."""
        rows = (self.pos + np.arange(len(obs))) % self.capacity
        self.obs[rows], self.action[rows], self.next_obs[rows] = obs, action, next_obs
        self.reward_price[rows], self.reward_emission[rows] = reward_price, reward_emission
        self.pos = int((self.pos + len(obs)) % self.capacity)
        self.size = min(self.size + len(obs), self.capacity)

    def state_dict(self) -> dict[str, Any]:
        """The filled part of the buffer as tensors, for checkpoints."""
        state: dict[str, Any] = {
            k: torch.from_numpy(getattr(self, k)[: self.size].copy()) for k in self.FIELDS
        }
        return state | {"pos": self.pos, "size": self.size}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what ``state_dict`` saved."""
        self.pos, self.size = int(state["pos"]), int(state["size"])
        for key in self.FIELDS:
            getattr(self, key)[: self.size] = state[key].numpy()


@dataclass(frozen=True)
class Batch:
    """One batch per member, member-major.

    ``obs``/``next_obs`` ``[N, B, F]``, ``action`` ``[N, B, D]``, normalised ``reward [N, B]``.
    """

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
