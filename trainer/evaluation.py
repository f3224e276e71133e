"""Zero-shot evaluation of an ensemble on a fold's target buildings (paper §4.1, §5).

One vectorised simulator runs every target building once per aggregation strategy, so σ-weighted,
mean and min-σ are evaluated in the same pass: env ``e`` runs building ``buildings[e // S]`` under
strategy ``strategies[e % S]``. Members are queried once per hour for all rows, and the service's
own aggregation code (``bundles.aggregation.aggregate``) combines their actions, so what is scored
here is exactly what the server would answer.

The ensemble is any function ``obs [B, F] → (actions [B, N, D], sigma [B, N, D] | None)``: the
trainer passes its torch actors, :func:`bundle_members_fn` wraps an exported ``ensemble.onnx``.
The ``gating`` strategy also needs a selection model (:class:`Gating`: the gating trainer's torch
policy, or :func:`bundle_gating` for a bundle's ``gating.onnx``). No torch is imported here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from bundles.aggregation import Aggregate, aggregate, blend_planner, diversity
from bundles.manifest import (
    ACTION_OUTPUT,
    ENSEMBLE_FILE,
    GATING_FILE,
    GATING_OUTPUT,
    INPUT_NAME,
    PLANNER_FILE,
    PRICE_PLANNER_FILE,
    open_price_planner,
    read_manifest,
)
from bundles.numbers import to_json_numbers
from bundles.planning import HomeContext
from clients.guard import discharge_guard as guard_actions
from clients.sim.baselines import BatchPolicy
from clients.sim.blend import blend_rule as blend_rule_named
from clients.sim.costs import Costs, ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.vec_env import VecBatteryEnv

EVALUATION_STRATEGIES: tuple[str, ...] = ("sigma_weighted", "mean", "min_sigma")
"""The aggregations the paper compares (Tables 1–2)."""

MembersFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray | None]]
"""``obs [B, F] → (actions [B, N, D], sigma [B, N, D] | None)``."""

GatingFn = Callable[[np.ndarray], np.ndarray]
"""``obs [B, F] → member weights [B, N]`` (a selection model's deterministic output)."""


TEST_COST_PREFIX = "charts/test_cost/"
"""Log key prefix of the zero-shot test cost per strategy (:meth:`EnsembleEvaluation.as_record`)."""
SOURCE_COST_PREFIX = "charts/source_cost/"
"""Log key prefix of the ensemble's noise-free cost per strategy on its own training buildings'
training split (paper 000's Figure 4), logged after every learning pass beside the test."""


@dataclass(frozen=True)
class Gating:
    """A selection model as the ``gating`` strategy reads it (``bundles.aggregation.aggregate``)."""

    weights_fn: GatingFn
    head: str = "softmax"
    """``softmax`` (weights ≥ 0, rows sum to 1) or ``raw`` (any sign)."""
    action_bounds: tuple[Sequence[float], Sequence[float]] = ((-1.0,), (1.0,))
    """``(low [D], high [D])``: a raw head's weighted sum is clipped to them."""

    def combine(
        self, weights: np.ndarray, actions: np.ndarray, sigma: np.ndarray | None
    ) -> np.ndarray:
        """The ``gating`` strategy's ``[B, D]`` action for these weights and member outputs."""
        return aggregate(
            "gating",
            actions,
            sigma,
            gating_weights=weights,
            gating_head=self.head,
            action_bounds=self.action_bounds,
        ).action


@dataclass(frozen=True)
class EnsembleEvaluation:
    """Test costs of one ensemble on a set of buildings."""

    buildings: tuple[int, ...]
    scores: dict[str, float]
    """Ratio-of-sums normalised cost over all buildings, per strategy (1.0 = no battery)."""
    building_scores: dict[str, list[float]]
    """Per-building normalised cost, per strategy, in ``buildings`` order."""
    action_std: float
    """D^a: members' action standard deviation, averaged over hours, buildings and action dims."""
    sigma_cv: float | None
    """D^σ: coefficient of variation of the members' σ, averaged likewise (None: deterministic)."""

    def as_record(self) -> dict[str, Any]:
        """Namespaced log keys (``charts/test_cost/<strategy>``, ``charts/action_std``…)."""
        record: dict[str, Any] = {f"{TEST_COST_PREFIX}{s}": v for s, v in self.scores.items()}
        record |= {f"charts/test_building_cost/{s}": v for s, v in self.building_scores.items()}
        return record | {"charts/action_std": self.action_std, "charts/sigma_cv": self.sigma_cv}


def evaluate_ensemble(
    members_fn: MembersFn,
    buildings: Sequence[int],
    split: str = "test",
    strategies: Sequence[str] = EVALUATION_STRATEGIES,
    max_steps: int = 0,
    gating: Gating | None = None,
    discharge_guard: float | None = None,
) -> EnsembleEvaluation:
    """Run the ensemble closed-loop on every building once per strategy and score it.

    Args:
        members_fn: the ensemble (see :data:`MembersFn`).
        buildings: target buildings.
        split: data split to run (the paper tests on ``"test"``, Jan–Jul).
        strategies: aggregation strategies (``bundles.aggregation`` names).
        max_steps: if positive, stop after this many hours (tests); 0 runs the whole split.
        gating: the selection model, needed when ``strategies`` has ``"gating"``.
        discharge_guard: bound every aggregated action by ``clients.guard.discharge_guard`` with
            this share, as a guarded controller serves it; None: no guard.

    Returns:
        Scores per strategy and the members' average disagreement D^a, D^σ.
    """
    k = len(strategies)
    policy = _EnsemblePolicy(members_fn, tuple(strategies), gating, discharge_guard)
    env = VecBatteryEnv(list(buildings), split, copies=k)
    costs = run_policy(env, policy, hours=max_steps if max_steps > 0 else None)
    scores = {
        s: ratio_of_sums_score(subset_costs(costs, slice(i, None, k)))
        for i, s in enumerate(strategies)
    }
    per_building = {s: [float(v) for v in costs.score[i::k]] for i, s in enumerate(strategies)}
    hours = max(policy.hours, 1)
    return EnsembleEvaluation(
        tuple(buildings),
        scores,
        per_building,
        policy.action_std_sum / hours,
        None if not policy.stochastic else policy.sigma_cv_sum / hours,
    )


@dataclass
class _EnsemblePolicy:
    """The ensemble as a ``clients.sim.rollout.run_policy`` policy, summing D^a and D^σ per hour.

    Env row ``e`` is acted on by strategy ``strategies[e % S]`` (``evaluate_ensemble``'s layout).
    """

    members_fn: MembersFn
    strategies: tuple[str, ...]
    gating: Gating | None
    discharge_guard: float | None = None
    action_std_sum: float = 0.0
    sigma_cv_sum: float = 0.0
    hours: int = 0
    stochastic: bool = False

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        k = len(self.strategies)
        actions, sigma = self.members_fn(obs)
        combined = np.empty((len(obs), actions.shape[2]), np.float64)
        for s, strategy in enumerate(self.strategies):
            rows = slice(s, None, k)
            part = None if sigma is None else sigma[rows]
            if strategy == "gating" and self.gating is not None:
                weights = self.gating.weights_fn(obs[rows])
                combined[rows] = self.gating.combine(weights, actions[rows], part)
            else:  # aggregate refuses "gating" without weights, naming what is missing
                combined[rows] = aggregate(strategy, actions[rows], part).action
        # Members see the same observations under every strategy only at the first hour, so the
        # disagreement is measured on the first strategy's own trajectory (σ-weighted by default).
        spread = diversity(actions[0::k], None if sigma is None else sigma[0::k])
        self.action_std_sum += float(np.mean(spread.action_std))
        if spread.sigma_cv is not None:
            self.sigma_cv_sum += float(np.mean(spread.sigma_cv))
        self.stochastic = sigma is not None
        self.hours += 1
        if self.discharge_guard is not None:
            return guard_actions(combined, obs, self.discharge_guard)
        return combined


def evaluate_policy(
    policy: BatchPolicy, buildings: Sequence[int], split: str = "test"
) -> tuple[float, list[float]]:
    """Score one policy ``obs [E, 28] → action [E]`` (e.g. a ``clients.sim.baselines`` rule).

    Returns:
        The ratio-of-sums cost over ``buildings`` and the per-building costs.
    """
    costs = run_policy(VecBatteryEnv(list(buildings), split), policy)
    return ratio_of_sums_score(costs), [float(v) for v in costs.score]


def _session(path: Path) -> ort.InferenceSession:
    """An onnxruntime session of one graph file, one thread."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def bundle_members_fn(bundle_dir: Path) -> MembersFn:
    """Wrap a bundle's ``ensemble.onnx`` (run by onnxruntime, one thread) as a :data:`MembersFn`."""
    session = _session(bundle_dir / ENSEMBLE_FILE)
    outputs = [o.name for o in session.get_outputs()]

    def members(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        result = session.run(outputs, {"observation": np.asarray(obs, np.float32)})
        return result[0], result[1] if len(result) > 1 else None

    return members


def served_policy(
    bundle_dir: Path,
    discharge_guard: float | None = None,
    rule_blend: float | None = None,
    strategy: str | None = None,
    blend_rule: str = "rbc_chorus",
    context: Callable[[np.ndarray], Sequence[HomeContext | None] | None] | None = None,
) -> tuple[str, BatchPolicy]:
    """A bundle as a client of the server acts with it: the reference for ``chorus drive``.

    Its members (onnxruntime) are combined under the manifest's default strategy by
    ``bundles.aggregation``, blended with the bundle's ``planner.onnx`` if it has one
    (``bundles.aggregation.blend_planner``), each action is rounded as the server writes it into
    JSON (``bundles.numbers.to_json_numbers``); then, as ``clients.controller`` does, blended with a
    rule if ``rule_blend`` is a weight α, ``(1 − α)·action + α·rule`` (``blend_rule``, a
    ``clients.sim.blend.BLEND_RULES`` name: the hand rule or the stochastic DP), and bounded by
    ``clients.guard`` if ``discharge_guard`` is a share, each step clipped to the bounds. Driving
    this policy in-process gives the same scores as ``chorus drive`` over HTTP, bit for bit
    (``tests/clients/test_guard.py``). ``strategy`` overrides the manifest's default, as a request's
    ``strategy`` does (strategies with parameters are served with their defaults). A bundle's
    ``price_planner.npz`` plans with ``context(obs)``'s prices and batteries, one per row (what
    each request's ``context`` carries; None: the defaults), through the server's own
    `bundles.planning.ServedPlanner`, blended as ``planner.onnx`` is.

    Returns:
        The strategy's name and the policy ``obs [E, 28] → action [E]``.
    """
    manifest = read_manifest(bundle_dir)
    strategy = strategy or manifest.default_strategy
    members = bundle_members_fn(bundle_dir)
    gating = bundle_gating(bundle_dir) if strategy == "gating" else None
    low, high = manifest.action.low[0], manifest.action.high[0]
    bounds = (tuple(manifest.action.low), tuple(manifest.action.high))
    mixed_in = None if rule_blend is None else blend_rule_named(blend_rule)
    planner = None if manifest.planner is None else _session(bundle_dir / PLANNER_FILE)
    planner_blend = manifest.planner_blend
    priced = None
    if manifest.price_planner is not None:
        priced = open_price_planner(manifest, (bundle_dir / PRICE_PLANNER_FILE).read_bytes())

    def policy(obs: np.ndarray) -> np.ndarray:
        actions, sigma = members(obs)
        if gating is not None:
            combined = gating.combine(gating.weights_fn(obs), actions, sigma)
        else:
            combined = aggregate(strategy, actions, sigma, action_bounds=bounds).action
        if planner is not None and planner_blend is not None:
            feed = {INPUT_NAME: np.asarray(obs, np.float32)}
            planned = planner.run([ACTION_OUTPUT], feed)[0][:, 0, :]
            mixed = blend_planner(Aggregate(combined, None), planned, planner_blend, bounds)
            combined = mixed.action
        if priced is not None and planner_blend is not None:
            homes = None if context is None else context(obs)
            planned = priced.actions(np.asarray(obs, np.float32), homes)
            mixed = blend_planner(Aggregate(combined, None), planned, planner_blend, bounds)
            combined = mixed.action
        action = np.clip(np.asarray(to_json_numbers(np.asarray(combined)))[:, 0], low, high)
        if rule_blend is not None and mixed_in is not None:
            rule = np.asarray(mixed_in(np.asarray(obs, np.float32)), np.float64)
            rule = np.clip(np.where(np.isfinite(rule), rule, 0.0), low, high)
            action = np.clip((1.0 - rule_blend) * action + rule_blend * rule, low, high)
        if discharge_guard is None:
            return action
        return np.clip(guard_actions(action, obs, discharge_guard), low, high)

    return strategy, policy


def bundle_gating(bundle_dir: Path) -> Gating:
    """A bundle's ``gating.onnx`` with its manifest's head kind and action bounds."""
    manifest = read_manifest(bundle_dir)
    if manifest.gating_head is None:
        raise ValueError(f"bundle {bundle_dir} has no {GATING_FILE}")
    session = _session(bundle_dir / GATING_FILE)

    def weights(obs: np.ndarray) -> np.ndarray:
        return np.asarray(
            session.run([GATING_OUTPUT], {INPUT_NAME: np.asarray(obs, np.float32)})[0]
        )

    bounds = (tuple(manifest.action.low), tuple(manifest.action.high))
    return Gating(weights, manifest.gating_head, bounds)


def subset_costs(costs: Costs, rows: slice) -> Costs:
    """The same cost record restricted to some environments (one strategy's, one member's)."""
    return Costs(*(getattr(costs, f.name)[rows] for f in dataclasses.fields(costs)))
