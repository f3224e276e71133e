"""bundles.aggregation: every strategy and both diversity metrics against hand-computed values,
plus hypothesis properties (bounds, member-order invariance, equal members, σ-weighted = mean)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bundles.aggregation import (
    MIN_DENSITY_RADIUS,
    STRATEGIES,
    AggregationError,
    aggregate,
    diversity,
    member_uncertainty,
)

# --- 1-D: B=1, N=3 ------------------------------------------------------------------------------
# a = (-0.5, 0.1, 0.4), σ = (0.5, 0.25, 1.0)
A1 = np.array([[[-0.5], [0.1], [0.4]]])
S1 = np.array([[[0.5], [0.25], [1.0]]])
G1 = np.array([[0.5, 0.25, 0.25]])

EXPECTED_1D = {
    # w ∝ 1/σ = (2, 4, 1): (2·-0.5 + 4·0.1 + 1·0.4) / 7 = -0.2 / 7
    "sigma_weighted": ({}, -0.2 / 7, [2 / 7, 4 / 7, 1 / 7]),
    # (-0.5 + 0.1 + 0.4) / 3 = 0
    "mean": ({}, 0.0, [1 / 3] * 3),
    # smallest σ = 0.25 → member 1
    "min_sigma": ({}, 0.1, [0, 1, 0]),
    # centre 0, distances (0.5, 0.1, 0.4) → drop member 0 → (0.1 + 0.4) / 2
    "data_center": ({}, 0.25, [0, 0.5, 0.5]),
    # r = 0.5: d = (1 + e^-1.44 + e^-3.24, 1 + e^-1.44 + e^-0.36, 1 + e^-3.24 + e^-0.36)
    #          = (1.276, 1.935, 1.737) → member 1
    "density": ({"radius": 0.5}, 0.1, [0, 1, 0]),
    # (1·-0.5 + 0·0.1 + 3·0.4) / 4 = 0.7 / 4
    "weighted": ({"weights": [1, 0, 3]}, 0.175, [0.25, 0, 0.75]),
    # signs (-, +, +) → + wins → (0.1 + 0.4) / 2
    "majority_direction": ({}, 0.25, [0, 0.5, 0.5]),
    # 0.5·-0.5 + 0.25·0.1 + 0.25·0.4
    "gating": ({}, -0.125, [0.5, 0.25, 0.25]),
}


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_every_strategy_matches_hand_computed_1d(strategy: str) -> None:
    params, action, weights = EXPECTED_1D[strategy]
    result = aggregate(strategy, A1, S1, params, gating_weights=G1)
    np.testing.assert_allclose(result.action, [[action]], atol=1e-12)
    np.testing.assert_allclose(result.weights, [weights], atol=1e-12)


def test_density_with_every_member_isolated_picks_the_member_nearest_the_mean() -> None:
    # r = 0.025: every pair is ≥ 0.3 apart, exp(-0.09/0.000625) ≈ 0, all densities are 1 (a tie);
    # the mean is 0 and member 1 (0.1) is nearest it: paper 001 answers one member's action,
    # never the plain mean (0.0) that the old tie rule gave.
    result = aggregate("density", A1, S1)
    np.testing.assert_allclose(result.action, [[0.1]], atol=1e-12)
    np.testing.assert_allclose(result.weights, [[0, 1, 0]], atol=0)


def test_density_members_equally_near_the_mean_share_the_weight() -> None:
    # Two isolated members are equally central: no order-free choice exists, so their mean.
    result = aggregate("density", np.array([[[-0.5], [0.5]]]), None)
    np.testing.assert_allclose(result.weights, [[0.5, 0.5]], atol=0)


def test_density_radius_scaled_measures_actions_scaled_to_unit_bounds() -> None:
    # Torque in [-2, 2] (Pendulum): a pair 0.04 apart and a triple 0.05 apart.
    actions = np.array([[[0.0], [0.04], [1.0], [1.05], [1.10]]])
    # raw r = 0.025: pair kernel e^-2.56 = 0.077, triple's e^-4 = 0.018: d = (1.077, 1.077,
    # 1.018, 1.037, 1.018) → the pair ties; the mean is 0.638, member 1 is nearer.
    raw = aggregate("density", actions, None, {"radius": 0.025})
    np.testing.assert_allclose(raw.weights, [[0, 1, 0, 0, 0]], atol=0)
    # scaled (gaps halved) r = 0.025: pair e^-0.64 = 0.527, triple e^-1 = 0.368 and e^-4:
    # d = (1.527, 1.527, 1.386, 1.736, 1.386) → member 3.
    scaled = aggregate(
        "density", actions, None, {"radius_scaled": 0.025}, action_bounds=([-2.0], [2.0])
    )
    np.testing.assert_allclose(scaled.weights, [[0, 0, 0, 1, 0]], atol=0)
    np.testing.assert_allclose(scaled.action, [[1.05]], atol=0)


def test_density_radius_scaled_scales_each_dimension_by_its_own_range() -> None:
    # dim 1 spans [0, 100]: members 0, 1 are 0.5 apart there, 0.01 scaled; members 2, 3 are 0.02
    # apart in dim 0 (span [-1, 1], unchanged by scaling).
    actions = np.array([[[0.0, 50.0], [0.0, 50.5], [0.5, 80.0], [0.52, 80.0]]])
    bounds = ([-1.0, 0.0], [1.0, 100.0])
    scaled = aggregate("density", actions, None, {"radius_scaled": 0.025}, action_bounds=bounds)
    assert scaled.weights[0, 2:].sum() == 0.0  # 0, 1 are the densest pair (e^-0.16 > e^-0.64)
    raw = aggregate("density", actions, None, {"radius": 0.025})
    assert raw.weights[0, :2].sum() == 0.0  # raw, 0.5 / 0.025 = 20 radii isolates 0 and 1


def test_density_radius_scaled_needs_bounds_and_excludes_radius() -> None:
    with pytest.raises(AggregationError, match="gave none") as info:
        aggregate("density", A1, None, {"radius_scaled": 0.025})
    assert info.value.field == "params.radius_scaled"
    with pytest.raises(AggregationError, match="not both"):
        aggregate(
            "density", A1, None, {"radius": 0.1, "radius_scaled": 0.1}, action_bounds=([-1], [1])
        )
    with pytest.raises(AggregationError, match=r"params\.radius_scaled must be a finite"):
        aggregate("density", A1, None, {"radius_scaled": -1}, action_bounds=([-1], [1]))


# --- 2-D: B=1, N=4 ------------------------------------------------------------------------------
A2 = np.array([[[0.2, -0.4], [0.6, 0.8], [-0.2, 0.2], [0.4, 0.0]]])
# σ̃ = geometric mean over dims = (2, 2, 0.5, 2)
S2 = np.array([[[1.0, 4.0], [2.0, 2.0], [0.25, 1.0], [4.0, 1.0]]])
G2 = np.array([[0.1, 0.2, 0.3, 0.4]])

EXPECTED_2D = {
    # w ∝ 1/σ̃ = (0.5, 0.5, 2, 0.5) → (1, 1, 4, 1)/7; Σ wᵢaᵢ = (0.4, 1.2)/7
    "sigma_weighted": ({}, [0.4 / 7, 1.2 / 7], [1 / 7, 1 / 7, 4 / 7, 1 / 7]),
    "mean": ({}, [0.25, 0.15], [0.25] * 4),
    "min_sigma": ({}, [-0.2, 0.2], [0, 0, 1, 0]),
    # centre (0.25, 0.15): |a−c| = (0.552, 0.738, 0.453, 0.212) → drop 1;
    # centre (0.133, -0.067): (0.340, 0.427, 0.275) → drop 2; mean of members 0, 3
    "data_center": ({}, [0.3, -0.2], [0.5, 0, 0, 0.5]),
    # r = 0.5, squared gaps/r²: 01 6.4, 02 2.08, 03 0.8, 12 4, 13 2.72, 23 1.6
    # d = (1.576, 1.086, 1.345, 1.717) → member 3
    "density": ({"radius": 0.5}, [0.4, 0.0], [0, 0, 0, 1]),
    # (a0 + a1 + 2·a3) / 4 = (1.6, 0.4) / 4
    "weighted": ({"weights": [1, 1, 0, 2]}, [0.4, 0.1], [0.25, 0.25, 0, 0.5]),
    # sign of dim 1: (-, +, +, 0) → + wins → mean of members 1, 2
    "majority_direction": ({"dimension": 1}, [0.2, 0.5], [0, 0.5, 0.5, 0]),
    # 0.1·a0 + 0.2·a1 + 0.3·a2 + 0.4·a3
    "gating": ({}, [0.24, 0.18], [0.1, 0.2, 0.3, 0.4]),
}


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_every_strategy_matches_hand_computed_2d(strategy: str) -> None:
    params, action, weights = EXPECTED_2D[strategy]
    result = aggregate(strategy, A2, S2, params, gating_weights=G2)
    np.testing.assert_allclose(result.action, [action], atol=1e-12)
    np.testing.assert_allclose(result.weights, [weights], atol=1e-12)


def test_majority_direction_defaults_to_dimension_zero() -> None:
    # sign of dim 0: (+, +, -, +) → members 0, 1, 3: (1.2, 0.4) / 3
    result = aggregate("majority_direction", A2, S2)
    np.testing.assert_allclose(result.action, [[0.4, 0.4 / 3]], atol=1e-12)


def test_member_uncertainty_is_geometric_mean_over_dims() -> None:
    np.testing.assert_allclose(member_uncertainty(S2), [[2.0, 2.0, 0.5, 2.0]], atol=1e-12)


def test_diversity_1d_hand_computed() -> None:
    result = diversity(A1, S1)
    # D^a: mean 0, Σ(a−ā)² = 0.25 + 0.01 + 0.16 = 0.42 → sqrt(0.42/3)
    np.testing.assert_allclose(result.action_std, [[math.sqrt(0.14)]], atol=1e-12)
    # D^σ: σ̄ = 1.75/3, Σ(σ−σ̄)² = 0.291667 → sqrt(0.291667/3) / σ̄ = 0.534522
    assert result.sigma_cv is not None
    np.testing.assert_allclose(result.sigma_cv, [[0.5345224838]], atol=1e-9)


def test_diversity_2d_hand_computed_per_dimension() -> None:
    result = diversity(A2, S2)
    # dim 0: Σ(a−0.25)² = 0.35 → sqrt(0.0875); dim 1: Σ(a−0.15)² = 0.75 → sqrt(0.1875)
    np.testing.assert_allclose(result.action_std, [[math.sqrt(0.0875), math.sqrt(0.1875)]])
    # dim 0: σ = (1, 2, 0.25, 4), σ̄ = 1.8125, Σ(σ−σ̄)² = 7.921875 → sqrt(1.98046875)/1.8125
    # dim 1: σ = (4, 2, 1, 1), σ̄ = 2, Σ(σ−σ̄)² = 6 → sqrt(1.5)/2
    assert result.sigma_cv is not None
    np.testing.assert_allclose(
        result.sigma_cv, [[math.sqrt(1.98046875) / 1.8125, math.sqrt(1.5) / 2]], atol=1e-12
    )


def test_diversity_without_sigma_has_no_sigma_cv() -> None:
    assert diversity(A2, None).sigma_cv is None


def test_data_center_ties_are_dropped_together_or_kept() -> None:
    # (-1, 0, 1): members 0 and 2 are equally far from the centre; dropping both would leave one,
    # so the loop stops and all three are averaged — the same in any member order.
    a = np.array([[[-1.0], [0.0], [1.0]]])
    np.testing.assert_allclose(aggregate("data_center", a, None).action, [[0.0]], atol=1e-12)
    np.testing.assert_allclose(aggregate("data_center", a[:, ::-1], None).action, [[0.0]])


def test_batch_rows_are_independent() -> None:
    batch = np.concatenate([A1, A1[:, ::-1] * -1.0])
    sigma = np.concatenate([S1, S1[:, ::-1]])
    result = aggregate("data_center", batch, sigma)
    np.testing.assert_allclose(result.action, [[0.25], [-0.25]], atol=1e-12)


# --- errors --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("strategy", "params", "field", "fragment"),
    [
        ("nope", {}, "strategy", "unknown strategy 'nope'"),
        ("weighted", {}, "params.weights", "needs params.weights"),
        ("weighted", {"weights": [1, 1]}, "params.weights", "2 entries; this bundle has 3"),
        ("weighted", {"weights": [1, -1, 1]}, "params.weights", "non-negative"),
        ("weighted", {"weights": [0, 0, 0]}, "params.weights", "not all zero"),
        ("weighted", {"weights": [1, "x", 1]}, "params.weights", "list of 3 numbers"),
        ("weighted", {"weights": [1, True, 1]}, "params.weights", "list of 3 numbers"),
        ("weighted", {"weights": 3}, "params.weights", "list of 3 numbers"),
        ("density", {"radius": 0}, "params.radius", "> 0"),
        ("density", {"radius": "big"}, "params.radius", "> 0"),
        ("density", {"radius": math.inf}, "params.radius", "> 0"),
        ("majority_direction", {"dimension": 1}, "params.dimension", "[0, 0]"),
        ("majority_direction", {"dimension": 0.5}, "params.dimension", "integer"),
        ("majority_direction", {"dimension": True}, "params.dimension", "integer"),
        ("mean", {"radius": 1}, "params.radius", "does not take params ['radius']"),
        # Issue #17: JSON integers are unbounded; float() of these raised OverflowError (a 500).
        ("density", {"radius": 10**400}, "params.radius", "finite number > 0, got 1000"),
        ("weighted", {"weights": [10**400, 1, 1]}, "params.weights", "finite"),
        ("majority_direction", {"dimension": 10**400}, "params.dimension", "[0, 0], got 1000"),
        # r² of 1e-200 underflowed to 0 and 0/0 gave the action NaN (a null in JSON).
        ("density", {"radius": 1e-200}, "params.radius", "at least 5.14e-47"),
    ],
)
def test_bad_requests_raise_aggregation_error_naming_the_field(
    strategy: str, params: dict[str, object], field: str, fragment: str
) -> None:
    with pytest.raises(AggregationError, match=None) as info:
        aggregate(strategy, A1, S1, params, gating_weights=G1)
    assert info.value.field == field
    assert fragment in str(info.value)


def test_error_messages_quote_huge_values_shortened() -> None:
    with pytest.raises(AggregationError) as info:
        aggregate("density", A1, S1, {"radius": 10**400})
    assert str(info.value).endswith("got " + "1" + "0" * 36 + "...")


A4 = np.array([[[-0.5], [0.1], [0.4], [-0.3]]])
"""Four members; their mean is -0.075."""


def test_huge_equal_weights_are_the_mean_not_zero() -> None:
    # Σw of four 1e308 overflowed to inf, and w/inf made every weight 0 and the action 0.0.
    result = aggregate("weighted", A4, None, {"weights": [1e308] * 4})
    np.testing.assert_allclose(result.weights, [[0.25] * 4], rtol=0, atol=0)
    np.testing.assert_allclose(result.action, [[-0.075]], atol=1e-15)


def test_weights_at_both_ends_of_the_float_range() -> None:
    # 1e308 : 5e-324 is beyond float precision, so the tiny member gets 0; a lone tiny weight is 1.
    result = aggregate("weighted", A4, None, {"weights": [1e308, 5e-324, 0, 0]})
    np.testing.assert_allclose(result.weights, [[1.0, 0.0, 0.0, 0.0]], atol=0)
    lone = aggregate("weighted", A4, None, {"weights": [0, 5e-324, 0, 0]})
    np.testing.assert_allclose(lone.action, [[0.1]], atol=0)


@pytest.mark.parametrize("radius", [1e300, 1e200, float(np.finfo(np.float64).max)])
def test_huge_radius_makes_every_member_a_neighbour_so_the_most_central(radius: float) -> None:
    # r**2 of 1e300 raised OverflowError (a 500); every kernel is exactly 1, every density N, and
    # the r → ∞ limit of the ranking is nearness to the mean (-0.075): member 1 (0.1, 0.175 off).
    result = aggregate("density", A4, None, {"radius": radius})
    np.testing.assert_allclose(result.weights, [[0, 1, 0, 0]], atol=0)
    np.testing.assert_allclose(result.action, [[0.1]], atol=1e-15)


def test_smallest_accepted_radius_still_gives_a_finite_answer() -> None:
    # Two members one float32 ulp apart near 0.1 and two far away: no kernel survives at 1e-40,
    # every density is 1 and every member ties; the mean is 0.025 and member 0 (0.1) is nearest
    # it; at 1e-7 the close pair are neighbours.
    close = np.float64(np.nextafter(np.float32(0.1), np.float32(1.0)))
    actions = np.array([[[0.1], [close], [-0.5], [0.4]]])
    tiny = aggregate("density", actions, None, {"radius": MIN_DENSITY_RADIUS})
    assert np.all(np.isfinite(tiny.action))
    np.testing.assert_allclose(tiny.weights, [[1, 0, 0, 0]], atol=0)
    pair = aggregate("density", actions, None, {"radius": 1e-7})  # the pair ties; 0 is central
    np.testing.assert_allclose(pair.weights, [[1, 0, 0, 0]], atol=0)


@pytest.mark.parametrize("dimension", [1e300, -(10**400), 2**64])
def test_out_of_range_dimensions_are_refused(dimension: float) -> None:
    with pytest.raises(AggregationError, match=r"integer in \[0, 0\]"):
        aggregate("majority_direction", A4, None, {"dimension": dimension})


@pytest.mark.parametrize("strategy", ["sigma_weighted", "min_sigma"])
def test_sigma_strategies_refuse_deterministic_members(strategy: str) -> None:
    with pytest.raises(AggregationError, match="deterministic") as info:
        aggregate(strategy, A1, None)
    assert info.value.field == "strategy"


def test_gating_without_gating_weights_is_refused() -> None:
    with pytest.raises(AggregationError, match=r"gating\.onnx"):
        aggregate("gating", A1, S1)


def test_malformed_shapes_are_caller_bugs_not_client_errors() -> None:
    with pytest.raises(ValueError, match="shape") as info:
        aggregate("mean", A1[0], None)
    assert not isinstance(info.value, AggregationError)
    with pytest.raises(ValueError, match="must match"):
        aggregate("sigma_weighted", A1, S2)


# --- properties ----------------------------------------------------------------------------------

_DIMS = st.tuples(st.integers(1, 3), st.integers(1, 6), st.integers(1, 3))
_ACTION = st.floats(-1.0, 1.0, allow_nan=False, width=32)
_SIGMA = st.floats(0.0078125, 7.0, allow_nan=False, width=32)  # ≈ [e^-5, e^2], the graph range


@st.composite
def ensembles(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(actions [B,N,D], sigma [B,N,D], gating [B,N], fixed weights [N])."""
    b, n, d = draw(_DIMS)
    actions = draw(arrays(np.float64, (b, n, d), elements=_ACTION))
    sigma = draw(arrays(np.float64, (b, n, d), elements=_SIGMA))
    raw = draw(arrays(np.float64, (b, n), elements=st.floats(0.01, 1.0)))
    fixed = draw(arrays(np.float64, (n,), elements=st.floats(0.01, 5.0)))
    return actions, sigma, raw / raw.sum(axis=1, keepdims=True), fixed


def _params(strategy: str, fixed: np.ndarray) -> dict[str, object]:
    if strategy == "weighted":
        return {"weights": fixed.tolist()}
    if strategy == "density":
        return {"radius": 0.3}
    return {}


@pytest.mark.parametrize("strategy", STRATEGIES)
@settings(max_examples=60, deadline=None)
@given(ensemble=ensembles())
def test_result_stays_inside_member_bounds(strategy: str, ensemble: tuple) -> None:
    actions, sigma, gating, fixed = ensemble
    result = aggregate(strategy, actions, sigma, _params(strategy, fixed), gating)
    assert np.all(result.action >= actions.min(axis=1) - 1e-12)
    assert np.all(result.action <= actions.max(axis=1) + 1e-12)
    assert np.all(result.action >= -1.0 - 1e-12) and np.all(result.action <= 1.0 + 1e-12)
    assert result.weights is not None
    assert np.all(result.weights >= 0)
    np.testing.assert_allclose(result.weights.sum(axis=1), 1.0)


@pytest.mark.parametrize("strategy", STRATEGIES)
@settings(max_examples=60, deadline=None)
@given(ensemble=ensembles(), data=st.data())
def test_result_is_invariant_to_member_order(
    strategy: str, ensemble: tuple, data: st.DataObject
) -> None:
    actions, sigma, gating, fixed = ensemble
    order = np.array(data.draw(st.permutations(range(actions.shape[1]))))
    original = aggregate(strategy, actions, sigma, _params(strategy, fixed), gating)
    permuted = aggregate(
        strategy,
        actions[:, order],
        sigma[:, order],
        _params(strategy, fixed[order]),
        gating[:, order],
    )
    np.testing.assert_allclose(permuted.action, original.action, atol=1e-9)
    assert original.weights is not None and permuted.weights is not None
    np.testing.assert_allclose(permuted.weights, original.weights[:, order], atol=1e-9)


@pytest.mark.parametrize("strategy", STRATEGIES)
@settings(max_examples=40, deadline=None)
@given(ensemble=ensembles())
def test_equal_members_give_that_members_action(strategy: str, ensemble: tuple) -> None:
    actions, sigma, gating, fixed = ensemble
    same_actions = np.repeat(actions[:, :1], actions.shape[1], axis=1)
    same_sigma = np.repeat(sigma[:, :1], sigma.shape[1], axis=1)
    result = aggregate(strategy, same_actions, same_sigma, _params(strategy, fixed), gating)
    np.testing.assert_allclose(result.action, actions[:, 0], atol=1e-12)
    spread = diversity(same_actions, same_sigma)
    np.testing.assert_allclose(spread.action_std, 0.0, atol=1e-12)
    np.testing.assert_allclose(spread.sigma_cv, 0.0, atol=1e-12)


@settings(max_examples=80, deadline=None)
@given(ensemble=ensembles())
def test_sigma_weighted_with_equal_sigma_is_the_mean(ensemble: tuple) -> None:
    actions, sigma, _, _ = ensemble
    equal_sigma = np.repeat(sigma[:, :1], sigma.shape[1], axis=1)
    weighted = aggregate("sigma_weighted", actions, equal_sigma)
    np.testing.assert_allclose(weighted.action, aggregate("mean", actions, None).action, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(ensemble=ensembles(), scale=st.floats(0.01, 100.0))
def test_sigma_cv_ignores_the_scale_of_sigma(ensemble: tuple, scale: float) -> None:
    actions, sigma, _, _ = ensemble
    base, scaled = diversity(actions, sigma).sigma_cv, diversity(actions, sigma * scale).sigma_cv
    assert base is not None and scaled is not None
    np.testing.assert_allclose(scaled, base, rtol=1e-9, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    values=arrays(np.float64, (5, 3), elements=st.floats(-1, 1, allow_nan=False)),
)
def test_action_std_matches_eq5_by_definition(values: np.ndarray) -> None:
    # N=5 members, D=3 dims, batch of one: D^a = sqrt(Σ(aᵢ − ā)² / N) per dimension.
    expected = np.sqrt(((values - values.mean(axis=0)) ** 2).sum(axis=0) / 5)
    np.testing.assert_allclose(diversity(values[None], None).action_std[0], expected, atol=1e-12)
