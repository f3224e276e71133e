"""What every trainer's tests share: a fixed random batch, and the resume check (a killed and
resumed run ends bit for bit as one that was never stopped; a checkpoint refuses another config)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import pytest
import torch
from torch import nn

from trainer.algorithms import train
from trainer.checkpoint import CHECKPOINT_NAME
from trainer.config import PPOConfig, SACConfig, TD3Config
from trainer.replay import Batch


def random_batch(members: int, size: int, obs_dim: int = 28, seed: int = 0) -> Batch:
    """A fixed batch of random transitions, member-major."""
    g = torch.Generator().manual_seed(seed)
    return Batch(
        torch.randn(members, size, obs_dim, generator=g),
        torch.rand(members, size, 1, generator=g) - 0.5,
        torch.randn(members, size, generator=g),
        torch.randn(members, size, obs_dim, generator=g),
    )


def untimed(history: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The records without their wall-clock ``charts/pass_seconds`` (all else is reproducible)."""
    return [{k: v for k, v in r.items() if k != "charts/pass_seconds"} for r in history]


def assert_same_weights(a: nn.Module, b: nn.Module) -> None:
    """Every tensor of ``a``'s state dict equals ``b``'s, bit for bit."""
    for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


class Finished(Protocol):
    """What the trainers' ``train`` returns (``members.TrainResult``)."""

    @property
    def actor(self) -> nn.Module: ...

    @property
    def history(self) -> list[dict[str, Any]]: ...


def assert_resume_is_bit_exact(
    config: Any,
    tmp_path: Path,
    train: Callable[..., Finished],
    kill_after_pass: int = 2,
) -> None:
    """Kill ``train(config, tmp_path)`` after pass ``kill_after_pass``, resume, compare exactly."""
    reference = train(config)

    class Killed(Exception):
        pass

    def kill(record: dict[str, Any]) -> None:
        if record["pass"] == kill_after_pass:
            raise Killed

    with pytest.raises(Killed):
        train(config, tmp_path, on_pass=kill)
    assert (tmp_path / CHECKPOINT_NAME).exists()
    resumed = train(config, tmp_path)
    assert untimed(resumed.history) == untimed(reference.history)
    assert_same_weights(resumed.actor, reference.actor)
    with pytest.raises(ValueError, match="different config"):
        train(dataclasses.replace(config, seed=1), tmp_path)


TINY_SAC = SACConfig(
    members=2,
    episodes=8,
    exploration_episodes=4,
    hidden_sizes=(16, 16),
    critic_hidden_sizes=(16, 16),
    batch_size=16,
    buffer_size=2048,
    max_pass_steps=24,
)
"""A SAC run of four 24-hour passes, two of them learning (seconds on one core)."""

TINY_MEMBER_RUNS: tuple[tuple[Callable[..., Finished], Any], ...] = (
    (train, TINY_SAC),
    (
        train,
        TD3Config(
            members=2,
            episodes=3,
            observation_steps=10,
            hidden_sizes=(16, 16),
            critic_hidden_sizes=(16, 16),
            batch_size=16,
            max_pass_steps=24,
        ),
    ),
    (
        train,
        PPOConfig(
            members=2,
            episodes=6,
            exploration_episodes=2,
            hidden_sizes=(16, 16),
            value_hidden_sizes=(16, 16),
            rollout_hours=12,
            epochs=2,
            minibatch_size=8,
            max_pass_steps=24,
        ),
    ),
)
"""One tiny run of each member trainer family (SAC, DDPG/TD3, PPO) as ``(train, config)``: the
options that change their environments (domain randomisation, the discharge guard) are tested on
all three."""
