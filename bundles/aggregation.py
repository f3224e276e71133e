"""Combine the actions of ensemble members into one action, and measure how much they disagree.

Pure numpy, vectorised over a batch, no web imports: the service, the trainer's evaluation and the
clients' tests all call exactly this code (docs/design.md §5.3).

Shapes used throughout (B = batch, N = members, D = action dimensions):

* ``actions`` ``[B, N, D]`` — each member's deterministic action, already scaled, c_a·tanh(μ).
* ``sigma`` ``[B, N, D]`` or ``None`` — each member's standard deviation σ(o) (pre-tanh); ``None``
  for a bundle of deterministic members.
* ``gating_weights`` ``[B, N]`` or ``None`` — the output of a bundle's ``gating.onnx``.

Every strategy returns a convex combination of member actions (weights ``[B, N]``, non-negative,
rows summing to 1), so the ensemble action always lies inside the members' action bounds, and the
weights are returned so that a caller can see which members decided. The one exception is a
``raw`` gating head (seed 002 §4.3's main variant): its weights have any sign and sum, so Σᵢ wᵢ aᵢ
is clipped to the bundle's action bounds (see :func:`aggregate`).

**Multi-dimensional σ.** A member's uncertainty is one number per observation, the geometric mean
of its σ over the action dimensions, σ̃ᵢ = (∏_d σᵢ,d)^(1/D) = exp(mean_d log σᵢ,d), which is
(det Σᵢ)^(1/2D) for its diagonal covariance Σᵢ. With D = 1 this is σ itself, so the paper's 1-D
formulas hold exactly; with D > 1 every member's whole action vector gets one weight, which keeps
the combined action a mixture of coherent member actions and keeps the weights
``[B, N]``. The diversity metrics, in contrast, are reported per action dimension.

**Ties.** Strategies that select members (``min_sigma``, ``data_center``, ``density``,
``majority_direction``) treat members whose scores agree to a relative ``TIE_RTOL`` as tied and
share the weight among them, so that the result never depends on the order of the members.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

GATING_HEADS: tuple[str, ...] = ("softmax", "raw")
"""What a ``gating.onnx`` outputs: ``softmax`` weights (≥ 0, rows sum to 1; a convex combination)
or ``raw`` weights (any finite values; the weighted sum is clipped to the action bounds)."""

DEFAULT_DENSITY_RADIUS = 0.025
"""Density-kernel radius r of paper 001, chosen there empirically for actions in [-1, 1]."""

MIN_DENSITY_RADIUS = float(np.finfo(np.float32).smallest_subnormal) / math.sqrt(
    -math.log(float(np.finfo(np.float64).smallest_subnormal))
)
"""Smallest ``density`` radius accepted, ≈ 5.1e-47 (action units).

Member actions come out of a float32 graph, so two different actions are at least the smallest
float32 step, 2^-149, apart, and exp(−x) is 0 in float64 once x > −ln(2^-1074) ≈ 744.4. Below this
radius every kernel between two different members underflows to 0, whatever the actions: the
strategy would no longer measure density at all, so such a radius is refused rather than answered.
"""

DEFAULT_MAJORITY_DIMENSION = 0
"""Action dimension whose sign is voted on by ``majority_direction`` (paper 002 uses a[0])."""

_SHOWN_CHARS = 40
"""Longest parameter value quoted back in an error message."""

TIE_RTOL = 1e-9
"""Scores within this relative distance of the best are ties (order invariance, see module doc)."""


class AggregationError(ValueError):
    """A client asked for something the aggregation cannot do (the HTTP layer answers 422).

    Attributes:
        field: Dotted name of the offending request field (``"strategy"``, ``"params.weights"``).
    """

    def __init__(self, message: str, *, field: str = "params") -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class Aggregate:
    """The ensemble's decision.

    Attributes:
        action: ``[B, D]`` combined action.
        weights: ``[B, N]`` weight each member got (non-negative, rows sum to 1; a raw gating
            head's weights as the gating network gave them). Every built-in strategy sets it; the
            type allows ``None`` as design §5.3 states it.
    """

    action: FloatArray
    weights: FloatArray | None


@dataclass(frozen=True)
class Diversity:
    """How much the members disagree, per observation and action dimension.

    Attributes:
        action_std: ``[B, D]`` D^a, the population standard deviation of member actions (paper 000,
            eq. 5).
        sigma_cv: ``[B, D]`` D^σ, the coefficient of variation of member σ (paper 000, eq. 7);
            ``None`` for deterministic members.
    """

    action_std: FloatArray
    sigma_cv: FloatArray | None


def aggregate(
    strategy: str,
    actions: ArrayLike,
    sigma: ArrayLike | None,
    params: Mapping[str, Any] | None = None,
    gating_weights: ArrayLike | None = None,
    *,
    action_bounds: tuple[ArrayLike, ArrayLike] | None = None,
    gating_head: str = "softmax",
) -> Aggregate:
    """Combine member actions with a named strategy.

    Args:
        strategy: One of :data:`STRATEGIES`.
        actions: ``[B, N, D]`` member actions.
        sigma: ``[B, N, D]`` member standard deviations (all > 0), or ``None``.
        params: Strategy parameters (see each strategy); keys it does not accept are refused.
        gating_weights: ``[B, N]`` gating-network output, needed by ``gating`` only.
        action_bounds: The bundle's ``(low [D], high [D])`` action bounds; ``density`` needs them
            for ``params.radius_scaled`` (a radius on actions scaled to [-1, 1], as paper 001's),
            ``gating`` with a raw head to clip Σᵢ wᵢ aᵢ to them.
        gating_head: What ``gating_weights`` are (:data:`GATING_HEADS`): ``softmax`` weights are
            renormalised rows; ``raw`` weights are used as given, and the weighted sum is clipped
            to ``action_bounds`` per dimension, so the action stays inside the bounds whatever the
            weights (Σ|wᵢ| may exceed 1, members may be subtracted).

    Returns:
        The combined ``[B, D]`` action and the ``[B, N]`` member weights.

    Raises:
        AggregationError: Unknown strategy, a strategy this input cannot support (no σ, no gating
            weights), or bad ``params``.
        ValueError: Arrays of inconsistent shapes (a caller bug, not a client mistake).
    """
    entry = STRATEGY_TABLE.get(strategy)
    if entry is None:
        raise AggregationError(
            f"unknown strategy {strategy!r}; expected one of {', '.join(STRATEGIES)}",
            field="strategy",
        )
    a = _as_member_array(actions, "actions")
    s = None if sigma is None else _as_member_array(sigma, "sigma")
    if s is not None and s.shape != a.shape:
        raise ValueError(f"sigma has shape {s.shape}, actions {a.shape}; they must match")
    params = {} if params is None else params
    unknown = sorted(set(params) - entry.params)
    if unknown:
        accepted = ", ".join(sorted(entry.params)) or "none"
        raise AggregationError(
            f"strategy {strategy!r} does not take params {unknown}; accepted: {accepted}",
            field=f"params.{unknown[0]}",
        )
    if entry.needs_sigma and s is None:
        raise AggregationError(
            f"strategy {strategy!r} weighs members by their σ, but this bundle's members are "
            "deterministic and report no σ",
            field="strategy",
        )
    if strategy == "gating" and gating_head != "softmax":
        return _raw_gating(a, gating_weights, gating_head, action_bounds)
    weighed = _density_actions(a, params, action_bounds) if strategy == "density" else a
    weights = entry.weigh(weighed, s, params, gating_weights)
    return Aggregate(action=_combine(weights, a), weights=weights)


def blend_planner(
    combined: Aggregate,
    planner_action: ArrayLike,
    blend: float,
    action_bounds: tuple[ArrayLike, ArrayLike],
) -> Aggregate:
    """A bundle's planner mixed into the ensemble's decision (design §2, ``planner``).

    ``action = clip((1 − blend)·a + blend·p, low, high)`` with a the strategy's action and p the
    planner's, as ``clients.controller`` blends a rule into the server's answer; the members'
    weights are scaled by ``1 − blend`` (the planner holds the rest), so they still say how much
    each member moved the action.

    Args:
        combined: The strategy's :class:`Aggregate`, ``[B, D]``.
        planner_action: ``[B, D]`` the planner's actions (finite, inside the bounds).
        blend: The planner's share, in [0, 1].
        action_bounds: The bundle's ``(low [D], high [D])``.
    """
    if not 0.0 <= blend <= 1.0:
        raise ValueError(f"planner blend must be in [0, 1], got {blend!r}")
    p = np.asarray(planner_action, dtype=np.float64)
    if p.shape != combined.action.shape:
        raise ValueError(f"planner actions have shape {p.shape}, expected {combined.action.shape}")
    low, high = (np.asarray(b, dtype=np.float64) for b in action_bounds)
    action = np.clip((1.0 - blend) * combined.action + blend * p, low, high)
    weights = None if combined.weights is None else (1.0 - blend) * combined.weights
    return Aggregate(action=action, weights=weights)


def diversity(actions: ArrayLike, sigma: ArrayLike | None) -> Diversity:
    """Action diversity D^a and uncertainty diversity D^σ, per action dimension.

    D^a(o) = sqrt(Σᵢ (aᵢ(o) − ā(o))² / N), the population standard deviation of the member actions
    (paper 000, eq. 5; ā is the plain mean, eq. 6). D^σ(o) = sqrt(Σᵢ (σᵢ(o) − σ̄(o))² / N) / σ̄(o),
    the coefficient of variation of member σ (paper 000, eq. 7). Both are computed independently for
    every action dimension d.

    Args:
        actions: ``[B, N, D]`` member actions.
        sigma: ``[B, N, D]`` member standard deviations, or ``None``.

    Returns:
        ``action_std`` ``[B, D]`` and ``sigma_cv`` ``[B, D]`` (``None`` without σ).
    """
    a = _as_member_array(actions, "actions")
    if sigma is None:
        return Diversity(action_std=_population_std(a, _member_mean(a)), sigma_cv=None)
    s = _as_member_array(sigma, "sigma")
    if s.shape != a.shape:
        raise ValueError(f"sigma has shape {s.shape}, actions {a.shape}; they must match")
    # Actions and σ side by side on the last axis: one mean and one std pass instead of two each
    # (the passes, not the arithmetic, dominate on the service's small per-request arrays).
    both = np.concatenate((a, s), axis=2)
    mean = _member_mean(both)
    std = _population_std(both, mean)
    width = a.shape[2]
    return Diversity(action_std=std[:, :width], sigma_cv=std[:, width:] / mean[:, width:])


def served_diversity(members: Diversity, planner_blend: float) -> Diversity:
    """D^a and D^σ of the *served* action, the planner's share β = ``planner_blend`` included.

    A bundle with a planner serves ``a = (1 − β)·ā_w + β·p`` (:func:`blend_planner`): the members'
    combination ā_w holds the share 1 − β, the deterministic planner p the rest. Had member i
    alone decided, the served action would be aᵢˢ = (1 − β)·aᵢ + β·p, with σᵢˢ = (1 − β)·σᵢ (p adds
    no uncertainty; the affine map scales a member's spread). Paper 000's eq. 5 over these
    served member actions is

        D^a_served = sqrt(Σᵢ (aᵢˢ − āˢ)² / N) = (1 − β)·D^a_members,

    exactly (β·p is common to every aᵢˢ and cancels in aᵢˢ − āˢ). Eq. 7's coefficient of
    variation of σᵢˢ would cancel (1 − β) too and stay D^σ_members whatever β, blind to the
    members' share; the served figure therefore measures the spread of σᵢˢ in units of the
    members' own mean σ̄ (the uncertainty the action would carry without the planner):

        D^σ_served = sqrt(Σᵢ (σᵢˢ − σ̄ˢ)² / N) / σ̄ = (1 − β)·D^σ_members.

    So β = 0 (no planner) gives the members' figures, β = 1 (the planner alone) gives 0: member
    disagreement moves the served action by exactly that much. The members-only figures stay
    what :func:`diversity` returns (design §5.3).

    Args:
        members: The members' :class:`Diversity` (:func:`diversity`).
        planner_blend: β in [0, 1]; 0 for a bundle without a planner.

    Raises:
        ValueError: β outside [0, 1] (or NaN).
    """
    if not 0.0 <= planner_blend <= 1.0:
        raise ValueError(f"planner blend must be in [0, 1], got {planner_blend!r}")
    if planner_blend == 0.0:
        return members
    share = 1.0 - planner_blend
    cv = members.sigma_cv
    return Diversity(
        action_std=share * members.action_std, sigma_cv=None if cv is None else share * cv
    )


def member_uncertainty(sigma: FloatArray) -> FloatArray:
    """One uncertainty per member: σ̃ = exp(mean_d log σ_d), the geometric mean over action dims.

    Args:
        sigma: ``[B, N, D]`` member standard deviations, all > 0.

    Returns:
        ``[B, N]`` σ̃; equals σ when D = 1.
    """
    dimensions = sigma.shape[-1]
    if dimensions == 1:  # exact, and skips two transcendental passes on the hot 1-D path
        return sigma[..., 0]
    result: FloatArray = np.exp(np.log(sigma).sum(axis=-1) / dimensions)
    return result


# --- strategies: each returns the [B, N] weights it gives the members ---------------------------


def _sigma_weighted(
    a: FloatArray, s: FloatArray | None, params: Mapping[str, Any], g: ArrayLike | None
) -> FloatArray:
    """σ-weighted average: a = Σᵢ wᵢ aᵢ / Σᵢ wᵢ with wᵢ = 1/σ̃ᵢ(o).

    Source: paper 000 (Diverse σ-weighted ensemble), eq. 4, with w_i = 1/σ_i. Multi-dimensional σ
    enters through σ̃ (module doc).
    """
    assert s is not None  # guarded by needs_sigma in aggregate()
    inverse = 1.0 / member_uncertainty(s)
    return _normalise_rows(inverse)


def _mean(
    a: FloatArray, s: FloatArray | None, params: Mapping[str, Any], g: ArrayLike | None
) -> FloatArray:
    """Simple average: a = (1/N) Σᵢ aᵢ.

    Source: paper 000, eq. 6 ("Simple-averaging"); paper 001, "Mean Aggregation".
    """
    batch, members, _ = a.shape
    return np.full((batch, members), 1.0 / members)


def _min_sigma(
    a: FloatArray, s: FloatArray | None, params: Mapping[str, Any], g: ArrayLike | None
) -> FloatArray:
    """Least-uncertain member: a = a_k with k = argminᵢ σ̃ᵢ(o); exact ties share the weight.

    Source: paper 000, section 5 ("Min-σ"). Multi-dimensional σ enters through σ̃ (module doc).
    """
    assert s is not None  # guarded by needs_sigma in aggregate()
    uncertainty = member_uncertainty(s)
    best = uncertainty.min(axis=1, keepdims=True)
    return _normalise_rows(uncertainty <= best * (1.0 + TIE_RTOL))


def _data_center(
    a: FloatArray, s: FloatArray | None, params: Mapping[str, Any], g: ArrayLike | None
) -> FloatArray:
    """Data-center: drop the member farthest (Euclidean, over all D) from the mean of those left,
    until two remain; a = their mean.

    Source: paper 001, Algorithm 1 (after Duell & Udluft 2013). Members tied for farthest are
    dropped together; if that would leave fewer than two, the loop stops and the members left are
    averaged (the paper leaves ties open; this rule keeps the result independent of member order).
    """
    batch, members, _ = a.shape
    active = np.ones((batch, members), dtype=bool)
    for _ in range(members - 2):
        count = active.sum(axis=1)
        centre = _combine(active.astype(np.float64), a) / count[:, None]
        distance = np.linalg.norm(a - centre[:, None, :], axis=-1)
        distance = np.where(active, distance, -np.inf)
        farthest_distance = distance.max(axis=1, keepdims=True)
        farthest = active & (distance >= farthest_distance * (1.0 - TIE_RTOL))
        can_drop = (count > 2) & (count - farthest.sum(axis=1) >= 2)
        active &= ~(farthest & can_drop[:, None])
    return _normalise_rows(active)


def _density(
    a: FloatArray, s: FloatArray | None, params: Mapping[str, Any], g: ArrayLike | None
) -> FloatArray:
    """Density-based: a = a_k with k = argmaxᵢ dᵢ, dᵢ = Σⱼ exp(−Σ_l (aᵢ,l − aⱼ,l)² / r²).

    Source: paper 001, eq. 6 (after Duell & Udluft 2013), a continuous form of majority voting:
    the action chosen is one member's, the one with the highest density. The radius is either
    ``params.radius`` in raw action units (default 0.025) or ``params.radius_scaled``, paper 001's
    r for actions scaled to [-1, 1] by the bundle's bounds (``aggregate`` then passes the scaled
    actions here); either must be finite and at least ``MIN_DENSITY_RADIUS``.

    Ties: members whose densities agree to ``TIE_RTOL`` tie. Among them the one nearest the mean
    of all members wins: for r → ∞, dᵢ = N − Σⱼ |aᵢ − aⱼ|² / r² + O(r⁻⁴), and Σⱼ |aᵢ − aⱼ|² =
    N |aᵢ − ā|² + const, so this is the density ranking's next term. It decides the case the
    density cannot: every member isolated (no other within reach of r, every dᵢ = 1) or every
    member everybody's neighbour (a huge r). Members still tied (equally near the mean, e.g. two
    isolated members) share the weight, so the result never depends on the order of the members.
    """
    radius = _density_radius(params)
    # Gaps are scaled by r before squaring: r² overflows for r ≳ 1.3e154 and underflows to 0 for
    # r ≲ 1.5e-154 (then 0/0 is NaN), while (gap/r)² only goes to 0 or +inf, whose kernels are
    # exactly 1 (every member a neighbour) and 0 (no neighbours); the tie rule decides both.
    scaled_gaps = (a[:, :, None, :] - a[:, None, :, :]) / radius
    with np.errstate(over="ignore"):  # an infinite (gap/r)² is meant: its kernel is exactly 0
        density = np.exp(-np.square(scaled_gaps).sum(axis=-1)).sum(axis=-1)
    best = density.max(axis=1, keepdims=True)
    tied = density >= best * (1.0 - TIE_RTOL)
    centre_gap = np.square(a - _member_mean(a)[:, None, :]).sum(axis=-1)
    centre_gap = np.where(tied, centre_gap, np.inf)
    nearest = centre_gap.min(axis=1, keepdims=True)
    return _normalise_rows(tied & (centre_gap <= nearest * (1.0 + TIE_RTOL)))


def _density_radius(params: Mapping[str, Any]) -> float:
    """The kernel radius r from ``params.radius`` or ``params.radius_scaled`` (not both)."""
    if "radius" in params and "radius_scaled" in params:
        raise AggregationError(
            "give params.radius (action units) or params.radius_scaled (actions scaled to "
            "[-1, 1]), not both",
            field="params.radius_scaled",
        )
    field = "params.radius_scaled" if "radius_scaled" in params else "params.radius"
    value = params.get(field.removeprefix("params."), DEFAULT_DENSITY_RADIUS)
    radius = _positive_number(value, field)
    if radius < MIN_DENSITY_RADIUS:
        raise AggregationError(
            f"{field} must be at least {MIN_DENSITY_RADIUS:.3g}: below it every kernel "
            f"between different member actions underflows to 0, got {radius!r}",
            field=field,
        )
    return radius


def _density_actions(
    a: FloatArray, params: Mapping[str, Any], bounds: tuple[ArrayLike, ArrayLike] | None
) -> FloatArray:
    """The actions ``density`` measures: raw, or scaled to [-1, 1] for ``params.radius_scaled``.

    Scaling is per dimension, (a − (low + high)/2) / ((high − low)/2), so every dimension has the
    same reach, as paper 001 normalises multi-dimensional actions before its r = 0.025.
    """
    if "radius_scaled" not in params:
        return a
    if bounds is None:
        raise AggregationError(
            "params.radius_scaled is a radius on actions scaled to [-1, 1] by the bundle's action "
            "bounds, and this caller gave none; use params.radius (action units)",
            field="params.radius_scaled",
        )
    low, high = (np.asarray(bound, dtype=np.float64) for bound in bounds)
    if low.shape != (a.shape[2],) or high.shape != low.shape or not np.all(high > low):
        raise ValueError(f"action bounds must be [D={a.shape[2]}] arrays with low < high")
    half_range = (high - low) / 2.0
    scaled: FloatArray = (a - (low + high) / 2.0) / half_range
    return scaled


def _weighted(
    a: FloatArray, s: FloatArray | None, params: Mapping[str, Any], g: ArrayLike | None
) -> FloatArray:
    """Fixed weights: a = Σᵢ wᵢ aᵢ / Σᵢ wᵢ with ``params.weights`` = (w₁ … w_N), wᵢ ≥ 0, Σ wᵢ > 0.

    Source: paper 002, section 4.1 ("Naive Average with Weight"); weights are normalised to sum 1,
    so any finite scale works (``[1e308] * 4`` is the mean); ints beyond float range are refused.
    """
    batch, members, _ = a.shape
    if "weights" not in params:
        raise AggregationError(
            f"strategy 'weighted' needs params.weights, a list of {members} non-negative numbers",
            field="params.weights",
        )
    raw = params["weights"]
    if not isinstance(raw, list | tuple) or not all(_is_number(w) for w in raw):
        raise AggregationError(
            f"params.weights must be a list of {members} numbers", field="params.weights"
        )
    weights = np.array([_as_float(w) for w in raw], dtype=np.float64)
    if weights.shape != (members,):
        raise AggregationError(
            f"params.weights has {weights.size} entries; this bundle has {members} members",
            field="params.weights",
        )
    if not np.all(np.isfinite(weights)) or np.any(weights < 0) or not np.any(weights > 0):
        raise AggregationError(
            "params.weights must be finite (within ±1.8e308), non-negative and not all zero",
            field="params.weights",
        )
    # Dividing by the largest weight first keeps the sum finite (four weights of 1e308 would sum
    # to inf and normalise to 0) and is exact for equal weights.
    scaled = weights / weights.max()
    return np.broadcast_to(scaled / scaled.sum(), (batch, members)).copy()


def _majority_direction(
    a: FloatArray, s: FloatArray | None, params: Mapping[str, Any], g: ArrayLike | None
) -> FloatArray:
    """Majority vote on direction: k* = majorityᵢ sign(aᵢ[k]); a = mean of the members voting k*.

    Source: paper 002, section 4.2. ``params.dimension`` is k (default 0). Zero counts as its own
    direction; when two directions tie for most votes, the members of both are averaged.
    """
    dimensions = a.shape[2]
    dimension = params.get("dimension", DEFAULT_MAJORITY_DIMENSION)
    if not _is_integer(dimension) or not 0 <= dimension < dimensions:
        raise AggregationError(
            f"params.dimension must be an integer in [0, {dimensions - 1}], "
            f"got {_shown(dimension)}",
            field="params.dimension",
        )
    direction = np.sign(a[:, :, int(dimension)])
    votes = np.stack([(direction == d).sum(axis=1) for d in (-1.0, 0.0, 1.0)], axis=1)
    winners = votes == votes.max(axis=1, keepdims=True)
    member_votes_winner = np.take_along_axis(winners, (direction + 1).astype(np.intp), axis=1)
    return _normalise_rows(member_votes_winner)


_NO_GATING_MESSAGE = (
    "strategy 'gating' needs a learned gating model (gating.onnx); this bundle has none"
)


def _gating(
    a: FloatArray, s: FloatArray | None, params: Mapping[str, Any], g: ArrayLike | None
) -> FloatArray:
    """Learned gating: a = Σᵢ gᵢ(o) aᵢ with g(o) the output of the bundle's gating network.

    Source: paper 002, section 4.3 (a selection model outputs the member weights). Rows are
    renormalised to sum 1 to absorb float32 rounding.
    """
    if g is None:
        raise AggregationError(_NO_GATING_MESSAGE, field="strategy")
    weights = np.asarray(g, dtype=np.float64)
    if weights.shape != a.shape[:2]:
        raise ValueError(f"gating weights have shape {weights.shape}, expected {a.shape[:2]}")
    if not np.all(np.isfinite(weights)) or np.any(weights < 0) or np.any(weights.sum(1) <= 0):
        raise ValueError("gating weights must be finite, non-negative and not all zero")
    return _normalise_rows(weights)


def _raw_gating(
    a: FloatArray,
    g: ArrayLike | None,
    head: str,
    bounds: tuple[ArrayLike, ArrayLike] | None,
) -> Aggregate:
    """A raw gating head: a = clip(Σᵢ wᵢ aᵢ, low, high) with the weights as the network gave them.

    Source: paper 002, section 4.3 (the selection model's raw weights, its main variant). Clipping
    rather than dividing by Σ|wᵢ| keeps what the model learned: the trainer steps the env with this
    same clipped sum (``trainer.gating``), and the battery clips out-of-range actions likewise.
    """
    if head not in GATING_HEADS:
        raise ValueError(f"gating head must be one of {GATING_HEADS}, got {head!r}")
    if g is None:
        raise AggregationError(_NO_GATING_MESSAGE, field="strategy")
    if bounds is None:
        raise ValueError("a raw gating head needs the bundle's action_bounds to clip to")
    weights = np.asarray(g, dtype=np.float64)
    if weights.shape != a.shape[:2]:
        raise ValueError(f"gating weights have shape {weights.shape}, expected {a.shape[:2]}")
    if not np.all(np.isfinite(weights)):
        raise ValueError("gating weights must be finite")
    low, high = (np.asarray(b, dtype=np.float64) for b in bounds)
    return Aggregate(action=np.clip(_combine(weights, a), low, high), weights=weights)


Weigher = Callable[[FloatArray, FloatArray | None, Mapping[str, Any], ArrayLike | None], FloatArray]
"""``(actions [B, N, D], sigma, params, gating weights) -> weights [B, N]`` of one strategy."""


@dataclass(frozen=True)
class Strategy:
    """One aggregation strategy: its API name, its weigher and what it needs."""

    name: str
    """The HTTP API's ``strategy`` value (design §3)."""
    weigh: Weigher
    params: frozenset[str] = frozenset()
    """The ``params`` keys it accepts; any other key is refused."""
    needs_sigma: bool = False
    """It weighs members by σ, so it needs stochastic members (a ``sigma`` output)."""
    needs_gating: bool = False
    """It needs a bundle's ``gating.onnx``."""


STRATEGY_TABLE: dict[str, Strategy] = {
    s.name: s
    for s in (
        Strategy("sigma_weighted", _sigma_weighted, needs_sigma=True),
        Strategy("mean", _mean),
        Strategy("min_sigma", _min_sigma, needs_sigma=True),
        Strategy("data_center", _data_center),
        Strategy("density", _density, params=frozenset({"radius", "radius_scaled"})),
        Strategy("weighted", _weighted, params=frozenset({"weights"})),
        Strategy("majority_direction", _majority_direction, params=frozenset({"dimension"})),
        Strategy("gating", _gating, needs_gating=True),
    )
}
"""Every strategy, in the order the API lists them: the one table the names below are read from."""

STRATEGIES: tuple[str, ...] = tuple(STRATEGY_TABLE)
"""Strategy names; they are the HTTP API's ``strategy`` values (design §3)."""

NEEDS_SIGMA: frozenset[str] = frozenset(s.name for s in STRATEGY_TABLE.values() if s.needs_sigma)
"""Strategies that need stochastic members (a ``sigma`` output)."""

NEEDS_GATING: frozenset[str] = frozenset(s.name for s in STRATEGY_TABLE.values() if s.needs_gating)
"""Strategies that need a bundle's ``gating.onnx``."""


# --- helpers -----------------------------------------------------------------------------------


def _combine(weights: FloatArray, a: FloatArray) -> FloatArray:
    """Σᵢ wᵢ aᵢ per row: ``[B, N]`` weights × ``[B, N, D]`` actions → ``[B, D]``.

    ``einsum`` rather than a broadcast product and ``sum(axis=1)``: numpy's reduction over the
    middle axis of a ``[B, N, D]`` array with a small D is several times slower on large batches.
    """
    result: FloatArray = np.einsum("bn,bnd->bd", weights, a)
    return result


def _member_mean(x: FloatArray) -> FloatArray:
    """Mean over the member axis, ``[B, N, D]`` → ``[B, D]`` (``einsum``: see :func:`_combine`)."""
    result: FloatArray = np.einsum("bnd->bd", x) / x.shape[1]
    return result


def _population_std(x: FloatArray, mean: FloatArray) -> FloatArray:
    """sqrt(Σᵢ (xᵢ − x̄)² / N) over the member axis (ddof = 0, as eqs. 5 and 7 of paper 000).

    Written out rather than ``np.std``, whose generic implementation costs more than the arithmetic
    on the small per-request arrays of the service.
    """
    deviation = x - mean[:, None, :]
    result: FloatArray = np.sqrt(np.einsum("bnd,bnd->bd", deviation, deviation) / x.shape[1])
    return result


def _as_member_array(values: ArrayLike, name: str) -> FloatArray:
    """``values`` as float64 ``[B, N, D]`` with N ≥ 1 and D ≥ 1, or a ValueError naming it."""
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 3 or array.shape[1] == 0 or array.shape[2] == 0:
        raise ValueError(f"{name} must have shape [batch, members, action_dim], got {array.shape}")
    return array


def _normalise_rows(weights: NDArray[Any]) -> FloatArray:
    """Scale each row of non-negative ``[B, N]`` weights to sum 1."""
    w = np.asarray(weights, dtype=np.float64)  # no copy when already float64
    result: FloatArray = w / np.add.reduce(w, axis=1, keepdims=True)
    return result


def _is_number(value: object) -> bool:
    """True for real numbers, excluding bools (JSON ``true`` is not a weight)."""
    return isinstance(value, Real) and not isinstance(value, bool)


def _is_integer(value: object) -> bool:
    """True for ints and integral floats (``0`` or ``0.0``), excluding bools.

    Integers are taken as they are: ``float(10**400)`` would raise OverflowError.
    """
    if isinstance(value, bool) or not _is_number(value):
        return False
    return isinstance(value, Integral) or _as_float(value).is_integer()


def _as_float(value: object) -> float:
    """A real number as a float; NaN for anything else and ±inf for integers beyond float range.

    JSON integers are unbounded (``10**400``), where ``float()`` raises OverflowError; mapping
    them to ±inf lets the callers' finiteness checks refuse them with a 422 like any infinity.
    """
    if not _is_number(value):
        return math.nan
    try:
        return float(value)  # type: ignore[arg-type]
    except OverflowError:  # only an int this large gets here; copysign would overflow too
        return math.inf if value > 0 else -math.inf  # type: ignore[operator]


def _shown(value: object) -> str:
    """``repr(value)`` cut to a readable length for an error message (JSON ints are unbounded)."""
    text = repr(value)
    return text if len(text) <= _SHOWN_CHARS else f"{text[: _SHOWN_CHARS - 3]}..."


def _positive_number(value: object, field: str) -> float:
    """``value`` as a finite float > 0, or an AggregationError naming ``field``."""
    number = _as_float(value)
    if not math.isfinite(number) or number <= 0:
        raise AggregationError(
            f"{field} must be a finite number > 0, got {_shown(value)}", field=field
        )
    return number
