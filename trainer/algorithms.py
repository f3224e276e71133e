"""Every ensemble trainer behind one table: its config class, training, export, checkpoints.

``chorus train --algorithm NAME`` and ``chorus export --checkpoint`` go through here, so that a
new trainer is one :class:`Algorithm` record of :data:`ALGORITHMS` rather than a branch in the CLI.
Importing this module is torch-free (the CLI's ``--help`` needs only :data:`CONFIGS`); the trainer
modules are imported when a function here runs.

======  ===================================  ======================================
name    config (``trainer.config``)         trainer
======  ===================================  ======================================
sac     ``SACConfig``: SAC + DvD, one critic ``trainer.sac``
td3     ``TD3Config``: independent members   ``trainer.deterministic``
ddpg    ``DDPGConfig``: independent members  ``trainer.deterministic``
ppo     ``PPOConfig``: independent members   ``trainer.ppo``
gail    ``GAILConfig``: PPO imitating the DP ``trainer.gail`` (exported as PPO's)
======  ===================================  ======================================

Every checkpoint names its algorithm (``"algorithm"``; SAC checkpoints written before SAC's trainer
was a ``MemberTrainer`` lack it and are SAC's), so a checkpoint is exported without being told what
trained it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from trainer.config import (
    DDPGConfig,
    GAILConfig,
    PPOConfig,
    SACConfig,
    TD3Config,
    config_from_dict,
)

if TYPE_CHECKING:  # the one result type of every trainer; members imports torch
    from trainer.members import TrainResult


@dataclass(frozen=True)
class Algorithm:
    """One ensemble trainer, registered once: everything the CLI and the protocol need of it."""

    name: str
    """``--algorithm`` and the checkpoint's ``"algorithm"`` entry."""
    config: type
    """Its hyperparameter dataclass (``trainer.config``: the CLI reads its options from it)."""
    trainer: str
    """``module:Class`` of its ``trainer.members.MemberTrainer``: training runs it, and a
    checkpoint is read back by the very ``load_state_dict`` that resumes a run, so export and
    resume cannot disagree. Imported when used (torch)."""
    export: str
    """``module:function`` writing a ``TrainResult`` as a bundle,
    ``(result, out_dir, *, name, version, training=None) -> Path``."""
    read_checkpoint: str | None = None
    """``module:function`` reading a checkpoint's result without the trainer (SAC reads its actors
    without the replay buffer, from checkpoints of either layout); None: through ``trainer``."""


_DETERMINISTIC = "trainer.deterministic:DeterministicTrainer"

ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm(
            "sac",
            SACConfig,
            "trainer.sac:SACTrainer",
            "trainer.sac:export",
            read_checkpoint="trainer.sac:result_from_checkpoint",
        ),
        Algorithm("td3", TD3Config, _DETERMINISTIC, "trainer.deterministic:export"),
        Algorithm("ddpg", DDPGConfig, _DETERMINISTIC, "trainer.deterministic:export"),
        Algorithm("ppo", PPOConfig, "trainer.ppo:PPOTrainer", "trainer.ppo:export"),
        Algorithm("gail", GAILConfig, "trainer.gail:GAILTrainer", "trainer.ppo:export"),
    )
}
"""Every ``--algorithm``, in the order ``--help`` lists them."""

CONFIGS: dict[str, type] = {name: a.config for name, a in ALGORITHMS.items()}
"""Each ``--algorithm``'s hyperparameter dataclass (a view of :data:`ALGORITHMS`)."""

DEFAULT_ALGORITHM = "sac"

ALGORITHM_KEY = "algorithm"
"""The checkpoint entry naming the algorithm (``trainer.members.MemberTrainer.state_dict``)."""


def _load(target: str) -> Any:
    module_name, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module_name), attribute)


def algorithm_of(config: object) -> Algorithm:
    """The algorithm of a config instance (its exact class: TD3Config is not DDPG)."""
    for algorithm in ALGORITHMS.values():
        if type(config) is algorithm.config:
            return algorithm
    raise ValueError(f"no trainer for a {type(config).__name__}; known: {sorted(ALGORITHMS)}")


def train(
    config: object,
    checkpoint_dir: Path | None = None,
    on_pass: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train an ensemble with the algorithm of ``config``, resuming from ``checkpoint_dir``.

    Args:
        config: hyperparameters; their class picks the algorithm.
        checkpoint_dir: where the checkpoint is written after every pass (None: no checkpoints).
        on_pass: called with each pass's record (progress bars, logging).

    Returns:
        The trained members and one record per pass.
    """
    from trainer.members import run_training

    trainer = _load(algorithm_of(config).trainer)(config)
    result: TrainResult = run_training(trainer, checkpoint_dir, on_pass)
    return result


def export(
    result: TrainResult,
    out_dir: Path,
    *,
    name: str,
    version: str,
    training: Mapping[str, Any] | None = None,
) -> Path:
    """Check and write ``result``'s members as a bundle (its algorithm's own export)."""
    path: Path = _load(algorithm_of(result.config).export)(
        result, out_dir, name=name, version=version, training=training
    )
    return path


def checkpoint_algorithm(state: Mapping[str, Any], path: Path) -> str:
    """The algorithm a loaded checkpoint names (``sac`` when it names none).

    Raises:
        CheckpointError: the checkpoint names an algorithm this version has no trainer for.
    """
    from trainer.checkpoint import CheckpointError

    algorithm = state.get(ALGORITHM_KEY, DEFAULT_ALGORITHM)
    if not isinstance(algorithm, str) or algorithm not in ALGORITHMS:
        raise CheckpointError(
            f"checkpoint {path} was written by algorithm {algorithm!r}; known: {sorted(ALGORITHMS)}"
        )
    return str(algorithm)


def result_from_checkpoint(path: Path) -> TrainResult:
    """The members, config and history of any trainer's checkpoint (``chorus export``).

    Raises:
        CheckpointError: not a checkpoint of ours, or its contents do not fit its algorithm.
    """
    from trainer.checkpoint import CheckpointError, load_checkpoint

    state = load_checkpoint(path, required=("config", "learner", "history"))
    algorithm = ALGORITHMS[checkpoint_algorithm(state, path)]
    _check_history(state["history"], path)
    if algorithm.read_checkpoint is not None:
        read: TrainResult = _load(algorithm.read_checkpoint)(path)
        return read
    try:
        trainer = _load(algorithm.trainer)(config_from_dict(algorithm.config, state["config"]))
        trainer.load_state_dict(state)
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
        raise CheckpointError(
            f"checkpoint {path} holds no {algorithm.name} members: {exc}"
        ) from exc
    result: TrainResult = trainer.result()
    return result


def _check_history(history: Any, path: Path) -> None:
    """The pass records ``chorus export`` reads the reached costs from: dicts with an integer
    ``episodes`` (``trainer.members.MemberTrainer.run_pass``).

    Raises:
        CheckpointError: Anything else in the checkpoint's ``history``.
    """
    from trainer.checkpoint import CheckpointError

    if not isinstance(history, list) or not all(
        isinstance(record, dict) and type(record.get("episodes")) is int for record in history
    ):
        raise CheckpointError(
            f"checkpoint {path}: history must be a list of pass records, each with its "
            "integer 'episodes'"
        )
