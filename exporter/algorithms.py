"""Every ensemble trainer behind one table: its config class, training, export, checkpoints.

``chorus train --algorithm NAME`` and ``chorus export --checkpoint`` go through here, so that a
new trainer is one row of :data:`CONFIGS` and :data:`TRAINERS` rather than a branch in the CLI.
Importing this module is torch-free (the CLI's ``--help`` needs only :data:`CONFIGS`); the trainer
modules are imported when a function here runs.

======  ===================================  ======================================
name    config (``exporter.config``)         trainer
======  ===================================  ======================================
sac     ``SACConfig``: SAC + DvD, one critic ``exporter.sac``
td3     ``TD3Config``: independent members   ``exporter.td3`` (``deterministic``)
ddpg    ``DDPGConfig``: independent members  ``exporter.ddpg`` (``deterministic``)
ppo     ``PPOConfig``: independent members   ``exporter.ppo``
======  ===================================  ======================================

Every checkpoint names its algorithm (``"algorithm"``; SAC checkpoints written before SAC's trainer
was a ``MemberTrainer`` lack it and are SAC's), so a checkpoint is exported without being told what
trained it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from exporter.config import DDPGConfig, PPOConfig, SACConfig, TD3Config, config_from_dict

if TYPE_CHECKING:  # the one result type of every trainer; members imports torch
    from exporter.members import TrainResult

CONFIGS: dict[str, type] = {
    "sac": SACConfig,
    "td3": TD3Config,
    "ddpg": DDPGConfig,
    "ppo": PPOConfig,
}
"""Each ``--algorithm``'s hyperparameter dataclass (the CLI's options come from its fields)."""

DEFAULT_ALGORITHM = "sac"

TRAINERS: dict[str, str] = {
    "sac": "exporter.sac",
    "td3": "exporter.td3",
    "ddpg": "exporter.ddpg",
    "ppo": "exporter.ppo",
}
"""The module with each algorithm's ``train(config, checkpoint_dir, on_pass)`` and
``export(result, out_dir, name=, version=, training=)``."""

MEMBER_TRAINER_CLASSES: dict[str, str] = {
    "td3": "exporter.deterministic:DeterministicTrainer",
    "ddpg": "exporter.deterministic:DeterministicTrainer",
    "ppo": "exporter.ppo:PPOTrainer",
}
"""The ``exporter.members.MemberTrainer`` of each member algorithm: a checkpoint is read back by
the very ``load_state_dict`` that resumes a run, so export and resume cannot disagree. SAC's
export needs only its actors: ``exporter.sac.actor_from_checkpoint`` reads them without the
replay buffer, from checkpoints of either layout."""

ALGORITHM_KEY = "algorithm"
"""The checkpoint entry naming the algorithm (``exporter.members.MemberTrainer.state_dict``)."""


def algorithm_of(config: object) -> str:
    """The :data:`CONFIGS` name of a config instance (its exact class: TD3Config is not DDPG)."""
    for name, cls in CONFIGS.items():
        if type(config) is cls:
            return name
    raise ValueError(f"no trainer for a {type(config).__name__}; known: {sorted(CONFIGS)}")


def train(
    config: object,
    checkpoint_dir: Path | None,
    on_pass: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train (resuming from ``checkpoint_dir``'s checkpoint) with the algorithm of ``config``."""
    module = importlib.import_module(TRAINERS[algorithm_of(config)])
    result: TrainResult = module.train(config, checkpoint_dir, on_pass=on_pass)
    return result


def export(
    result: TrainResult,
    out_dir: Path,
    *,
    name: str,
    version: str,
    training: Mapping[str, Any] | None = None,
) -> Path:
    """Check and write ``result``'s members as a bundle (its trainer's own export)."""
    module = importlib.import_module(TRAINERS[algorithm_of(result.config)])
    path: Path = module.export(result, out_dir, name=name, version=version, training=training)
    return path


def checkpoint_algorithm(state: Mapping[str, Any], path: Path) -> str:
    """The algorithm a loaded checkpoint names (``sac`` when it names none).

    Raises:
        CheckpointError: the checkpoint names an algorithm this version has no trainer for.
    """
    from exporter.checkpoint import CheckpointError

    algorithm = state.get(ALGORITHM_KEY, DEFAULT_ALGORITHM)
    if not isinstance(algorithm, str) or algorithm not in CONFIGS:
        raise CheckpointError(
            f"checkpoint {path} was written by algorithm {algorithm!r}; known: {sorted(CONFIGS)}"
        )
    return str(algorithm)


def result_from_checkpoint(path: Path) -> TrainResult:
    """The members, config and history of any trainer's checkpoint (``chorus export``).

    Raises:
        CheckpointError: not a checkpoint of ours, or its contents do not fit its algorithm.
    """
    from exporter.checkpoint import CheckpointError, load_checkpoint

    state = load_checkpoint(path, required=("config", "learner", "history"))
    algorithm = checkpoint_algorithm(state, path)
    _check_history(state["history"], path)
    if algorithm == "sac":
        return _sac_result(path)
    module_name, _, class_name = MEMBER_TRAINER_CLASSES[algorithm].partition(":")
    trainer_cls = getattr(importlib.import_module(module_name), class_name)
    try:
        trainer = trainer_cls(config_from_dict(CONFIGS[algorithm], state["config"]))
        trainer.load_state_dict(state)
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
        raise CheckpointError(f"checkpoint {path} holds no {algorithm} members: {exc}") from exc
    result: TrainResult = trainer.result()
    return result


def _check_history(history: Any, path: Path) -> None:
    """The pass records ``chorus export`` reads the reached costs from: dicts with an integer
    ``episodes`` (``exporter.members.MemberTrainer.run_pass``).

    Raises:
        CheckpointError: Anything else in the checkpoint's ``history``.
    """
    from exporter.checkpoint import CheckpointError

    if not isinstance(history, list) or not all(
        isinstance(record, dict) and type(record.get("episodes")) is int for record in history
    ):
        raise CheckpointError(
            f"checkpoint {path}: history must be a list of pass records, each with its "
            "integer 'episodes'"
        )


def _sac_result(path: Path) -> TrainResult:
    from clients.sim.vec_env import VecBatteryEnv
    from exporter import members
    from exporter.sac import actor_from_checkpoint

    config, actor, history = actor_from_checkpoint(path)
    names: Sequence[str] = VecBatteryEnv.observation_names
    units: Sequence[str] = VecBatteryEnv.observation_units
    return members.TrainResult(config, actor, history, tuple(names), tuple(units))
