"""Typed answers of a Chorus server (docs/design.md §3), as the clients return them.

Arrays are float64 numpy arrays in the shapes the API documents; every result carries the
`request_id` the server echoed in `x-request-id`, to find the call in the server's access log.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ModelRef:
    """Which bundle answered: its name and version."""

    name: str
    version: str


@dataclass(frozen=True)
class MemberOutput:
    """One ensemble member's answer: its action `[D]` and, if stochastic, its σ `[D]` (pre-tanh)."""

    action: np.ndarray
    sigma: np.ndarray | None


@dataclass(frozen=True)
class PlannerOutput:
    """A bundle's planner (design §2, `planner`): its action `[D]` and its share `blend` in [0, 1]
    of the answered action."""

    action: np.ndarray
    blend: float


@dataclass(frozen=True)
class ActResult:
    """The answer of `POST /v1/models/{name}/act`.

    Attributes:
        action: aggregated action `[D]`, in action units.
        strategy: the aggregation strategy the server applied.
        model: the bundle that answered.
        action_std: D^a, the members' action standard deviation per action dimension `[D]`.
        sigma_cv: D^σ, the coefficient of variation of the members' σ `[D]`; None for
            deterministic members.
        weights: member weights the strategy used `[N]`, when it has them.
        members: each member's own output, only when requested with `members=True`.
        planner: the bundle's planner's action and blend, only with `members=True` on a bundle
            with a planner.
        request_id: the server's `x-request-id` for the call.
    """

    action: np.ndarray
    strategy: str
    model: ModelRef
    action_std: np.ndarray
    sigma_cv: np.ndarray | None
    weights: np.ndarray | None = None
    members: tuple[MemberOutput, ...] | None = None
    request_id: str | None = None
    planner: PlannerOutput | None = None


@dataclass(frozen=True)
class BatchActResult:
    """The answer of `POST /v1/models/{name}/act/batch`: `ActResult` fields with a batch axis.

    Attributes:
        actions: `[B, D]`.
        action_std: `[B, D]`.
        sigma_cv: `[B, D]`, or None for deterministic members.
        weights: `[B, N]`, when the strategy has them.
        members: per row, each member's output, only when requested.
        planner: per row, the planner's output, only when members were requested and the
            bundle has a planner.
    """

    actions: np.ndarray
    strategy: str
    model: ModelRef
    action_std: np.ndarray
    sigma_cv: np.ndarray | None
    weights: np.ndarray | None = None
    members: tuple[tuple[MemberOutput, ...], ...] | None = None
    request_id: str | None = None
    planner: tuple[PlannerOutput, ...] | None = None

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def row(self, index: int) -> ActResult:
        """Return row `index` as a single-observation `ActResult`."""
        return ActResult(
            action=self.actions[index],
            strategy=self.strategy,
            model=self.model,
            action_std=self.action_std[index],
            sigma_cv=None if self.sigma_cv is None else self.sigma_cv[index],
            weights=None if self.weights is None else self.weights[index],
            members=None if self.members is None else self.members[index],
            request_id=self.request_id,
            planner=None if self.planner is None else self.planner[index],
        )


@dataclass(frozen=True)
class ModelSummary:
    """One entry of `GET /v1/models`."""

    name: str
    version: str


@dataclass(frozen=True)
class ModelInfo:
    """`GET /v1/models/{name}`: the bundle's manifest and the strategies it supports.

    Attributes:
        observation_names: the observation vector's entries, in order (an `act` mapping uses them).
        action_low, action_high: action bounds `[D]`.
        members: number of ensemble members.
        manifest: the full manifest as the server sent it.
        inputs: the observations the bundle reads (``required``, ``unread``, ``neutral``), as
            the server derives them (design §2); None from a server that does not say.
    """

    name: str
    version: str
    observation_names: tuple[str, ...]
    action_names: tuple[str, ...]
    action_low: np.ndarray
    action_high: np.ndarray
    members: int
    default_strategy: str
    strategies: tuple[str, ...]
    manifest: Mapping[str, Any] = field(repr=False)
    request_id: str | None = None
    inputs: Mapping[str, Any] | None = field(default=None, repr=False)


@dataclass(frozen=True)
class InferResult:
    """The answer of OIP v2 `POST /v2/models/{name}/infer`: output tensors in their shapes."""

    model_name: str
    model_version: str | None
    outputs: Mapping[str, np.ndarray]
    request_id: str | None = None

    @property
    def action(self) -> np.ndarray:
        """Aggregated actions `[B, D]`."""
        return self.outputs["action"]

    @property
    def action_std(self) -> np.ndarray | None:
        """D^a per row and action dimension `[B, D]`, when the server sent it."""
        return self.outputs.get("action_std")

    @property
    def sigma_cv(self) -> np.ndarray | None:
        """D^σ per row and action dimension `[B, D]`, when the server sent it."""
        return self.outputs.get("sigma_cv")
