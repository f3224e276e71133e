"""Members trained beside the price planner by imitation of the hindsight oracle (issue #30.1).

The served action of a bundle with a planner is ``clip((1 − β)·a + β·p)`` (design §2), a the
members' combination and p the price planner's plan. These members are fitted, not reinforced:
each is a tanh-Gaussian actor (`trainer.networks.StackedActor`, the layout every exported member
has, so σ-weighting and min-σ read its σ as they read SAC's) fitted by the Gaussian negative
log-likelihood of a target action, in the pre-tanh space the bundle's σ lives in
(``z = atanh(clip(y, ±TARGET_CLIP))``, loss ``½((z − μ)/σ)² + log σ``). So σᵢ(o) is the member's
own estimate of how far the target scatters around its μ at o, learned, not a fixed noise.

Targets (pure numpy, below), from the planner-in-the-loop episodes of research/members/collect.py:

* `tracking_actions`: y_t = (e*_{t+1} − e_t)/C, the action that brings the battery from where it
  is (under the planner) to where the hindsight LP has it an hour later. The LP's own actions
  would be an open-loop schedule for a battery the planner's has already drifted away from.
* `blend_aware_targets`: (y − β₀·p)/(1 − β₀), the member action that makes the *served* action
  at blend β₀ equal y (clipped to the action bounds): members that correct the planner rather
  than replace it.

Members differ by seed and by an episode-level bootstrap (each member sees its own resample of
the episodes), the usual source of an ensemble's disagreement for fitted members. Everything runs
on the CPU in float32; a fit of 5 members on ~1.5 M rows takes about a minute on one core.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from clients.sim.citylearn_data import OBSERVATION_NAMES
from trainer.networks import StackedActor, observation_mask, zscore_statistics

FloatArray = NDArray[np.float64]
TARGET_CLIP = 0.95
"""Targets are clipped to ±0.95 before atanh: a saturated target stays a finite pre-tanh value."""
IGNORED_OBSERVATIONS = ("month", "day_type")
"""What the members do not read: the training months (Aug–Dec) never show the test months' values,
as the pooled members (design §2)."""


def tracking_actions(
    stored_now_kwh: ArrayLike, oracle_stored_next_kwh: ArrayLike, capacity_kwh: float
) -> FloatArray:
    """[T] (e*_{t+1} − e_t)/C clipped to [−1, 1]: the step from the battery's energy now to the
    oracle's one hour later, as a fraction of the capacity (module docstring).

    Raises:
        ValueError: a non-positive capacity or arrays of different shapes.
    """
    if not capacity_kwh > 0.0:
        raise ValueError(f"capacity_kwh must be positive, got {capacity_kwh!r}")
    now = np.asarray(stored_now_kwh, dtype=np.float64)
    ahead = np.asarray(oracle_stored_next_kwh, dtype=np.float64)
    if now.shape != ahead.shape:
        raise ValueError(f"stored energies have shapes {now.shape} and {ahead.shape}")
    result: FloatArray = np.clip((ahead - now) / capacity_kwh, -1.0, 1.0)
    return result


def blend_aware_targets(target: ArrayLike, planner: ArrayLike, blend: float) -> FloatArray:
    """(y − β·p)/(1 − β) clipped to [−1, 1]: the member action whose blend with the planner's p
    at β serves y (module docstring).

    Raises:
        ValueError: β outside [0, 1) or arrays of different shapes.
    """
    if not 0.0 <= blend < 1.0:
        raise ValueError(f"blend must lie in [0, 1), got {blend!r}")
    y = np.asarray(target, dtype=np.float64)
    p = np.asarray(planner, dtype=np.float64)
    if y.shape != p.shape:
        raise ValueError(f"targets {y.shape} and planner actions {p.shape} must match")
    result: FloatArray = np.clip((y - blend * p) / (1.0 - blend), -1.0, 1.0)
    return result


@dataclass(frozen=True)
class FitConfig:
    """How the members are fitted."""

    members: int = 5
    """Ensemble size N."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """ReLU layers of every member."""
    steps: int = 4000
    """Minibatch steps (every member takes each step on its own minibatch)."""
    batch_size: int = 512
    learning_rate: float = 1e-3
    seed: int = 0
    bootstrap: bool = True
    """Each member draws its minibatches from its own resample of the episodes."""


def bootstrap_rows(
    episode_of_row: NDArray[np.integer], members: int, rng: np.random.Generator
) -> list[NDArray[np.int64]]:
    """Per member, the row indices of a resample (with replacement) of the episodes."""
    _, counts = np.unique(episode_of_row, return_counts=True)
    rows_of = np.split(np.argsort(episode_of_row, kind="stable"), np.cumsum(counts)[:-1])
    result = []
    for _ in range(members):
        drawn = rng.integers(0, len(rows_of), size=len(rows_of))
        result.append(np.concatenate([rows_of[i] for i in drawn]).astype(np.int64))
    return result


def gaussian_nll(mean: torch.Tensor, log_std: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean of ½((z − μ)/σ)² + log σ over every element (the constant ½ log 2π left out)."""
    return (0.5 * ((target - mean) / log_std.exp()).pow(2) + log_std).mean()


def fit_members(
    obs: NDArray[np.floating],
    targets: ArrayLike,
    episode_of_row: NDArray[np.integer],
    config: FitConfig = FitConfig(),
    member_rows: Sequence[NDArray[np.integer]] | None = None,
) -> StackedActor:
    """N members fitted to ``targets [M]`` (actions in [−1, 1]) at ``obs [M, 28]``.

    ``member_rows``: the rows each member is fitted on, one index array per member (specialists,
    each made on one kind of world, stacked with a generalist made on all); None: each member's
    bootstrap of the episodes (``config.bootstrap``) or every row. The observation z-scores are
    always those of every row, as one stacked bundle has one normalisation.

    Raises:
        ValueError: shapes that do not match, a non-finite input, or ``member_rows`` that is not
            one non-empty set of valid rows per member.
    """
    x = np.asarray(obs, dtype=np.float32)
    y = np.asarray(targets, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != len(OBSERVATION_NAMES) or y.shape != (len(x),):
        raise ValueError(
            f"need obs [M, {len(OBSERVATION_NAMES)}] and targets [M], got {x.shape} and {y.shape}"
        )
    if episode_of_row.shape != y.shape:
        raise ValueError("episode_of_row must give one episode per row")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("observations and targets must be finite")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    actor = StackedActor(config.members, x.shape[1], 1, config.hidden_sizes, 1.0)
    mean, std = zscore_statistics(x)
    actor.normalize.load_statistics(
        mean.astype(np.float32),
        std.astype(np.float32),
        observation_mask(OBSERVATION_NAMES, IGNORED_OBSERVATIONS),
    )
    z = np.arctanh(np.clip(y, -TARGET_CLIP, TARGET_CLIP)).astype(np.float32)
    if member_rows is not None:
        pools = [np.asarray(rows, dtype=np.int64) for rows in member_rows]
        if len(pools) != config.members or any(
            p.ndim != 1 or len(p) == 0 or p.min() < 0 or p.max() >= len(x) for p in pools
        ):
            raise ValueError(
                f"member_rows must give {config.members} non-empty arrays of rows in [0, {len(x)})"
            )
    elif config.bootstrap:
        pools = bootstrap_rows(episode_of_row, config.members, rng)
    else:
        pools = [np.arange(len(x))] * config.members
    x_t, z_t = torch.from_numpy(x), torch.from_numpy(z)
    optimiser = torch.optim.Adam(actor.parameters(), lr=config.learning_rate)
    for _ in range(config.steps):
        index = torch.from_numpy(
            np.stack([pool[rng.integers(0, len(pool), config.batch_size)] for pool in pools])
        )
        mu, log_std = actor(x_t[index])  # [N, B, 1] each
        loss = gaussian_nll(mu[..., 0], log_std[..., 0], z_t[index])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    actor.eval()
    return actor
