"""trainer.significance's paired tests: exact Wilcoxon without zero pairs, and Holm (issue #30.4).

Exact signed-rank p-values are counted by hand over the 2ⁿ sign patterns: with n non-zero
differences all of one sign, T+ = 0 is 1 of 2ⁿ, so the one-sided p is 2⁻ⁿ and the two-sided 2¹⁻ⁿ.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import wilcoxon

from trainer.significance import EXACT_MAX_PAIRS, holm, wilcoxon_signed_rank

# research/training/sdp/sdp.md's "sdp alone" row: 14 bundles, the 5 of fold 1 lowered by the
# blend, the 9 of folds 2 and 3 the controller itself (α = 1 chosen): zero differences.
FIVE_LOWERED_NINE_ZERO = np.array([-0.31, -0.12, -0.25, -0.19, -0.40] + [0.0] * 9)


def test_sdp_md_row_is_0031_exact_not_0022() -> None:
    zeros = np.zeros(14)
    one_sided = wilcoxon_signed_rank(FIVE_LOWERED_NINE_ZERO, zeros, alternative="less")
    assert one_sided.p == pytest.approx(1 / 32) and round(one_sided.p, 3) == 0.031
    assert one_sided.pairs == 5 and one_sided.lowered == 5 and one_sided.exact
    # What sdp.md printed: scipy's normal approximation, used as soon as zeros are present.
    scipy_p = wilcoxon(FIVE_LOWERED_NINE_ZERO, zeros, alternative="less").pvalue
    assert round(float(scipy_p), 4) == 0.0216
    # Two-sided, the default: 2/32, not significant at 0.05.
    assert wilcoxon_signed_rank(FIVE_LOWERED_NINE_ZERO, zeros).p == pytest.approx(1 / 16)


def test_exact_p_counted_by_hand() -> None:
    # d = (−1, −2, 3): ranks 1, 2, 3; T+ = 3. Subsets of {1,2,3} with sum ≤ 3: {}, {1}, {2},
    # {3}, {1,2} → 5/8; sum ≥ 3: {3}, {1,2}, {1,3}, {2,3}, {1,2,3} → 5/8.
    x, y = np.array([0.0, 0.0, 3.0]), np.array([1.0, 2.0, 0.0])
    assert wilcoxon_signed_rank(x, y, "less").p == pytest.approx(5 / 8)
    assert wilcoxon_signed_rank(x, y, "greater").p == pytest.approx(5 / 8)
    assert wilcoxon_signed_rank(x, y).p == pytest.approx(1.0)
    # All six lower: 2⁻⁶ one-sided.
    assert wilcoxon_signed_rank(np.arange(6), np.arange(6) + 1.0, "less").p == pytest.approx(1 / 64)


def test_tied_differences_stay_exact() -> None:
    # d = (1, 1, −2): mid-ranks 1.5, 1.5, 3 → T+ = 3 (doubled 6 of 12). Sign patterns with
    # T+ ≤ 3: {}, {1.5}, {1.5'}, {1.5, 1.5'}, {3} → 5/8.
    test = wilcoxon_signed_rank([1.0, 1.0, -2.0], [0.0, 0.0, 0.0], "less")
    assert test.exact and test.p == pytest.approx(5 / 8)


def test_every_zero_is_nothing_to_test() -> None:
    test = wilcoxon_signed_rank([1.0, 2.0], [1.0, 2.0])
    assert test.p == 1.0 and test.pairs == 0


def test_above_25_pairs_the_normal_approximation_is_used() -> None:
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=40), rng.normal(size=40) + 0.3
    test = wilcoxon_signed_rank(x, y)
    assert not test.exact and EXACT_MAX_PAIRS == 25
    assert test.p == pytest.approx(wilcoxon(x, y, method="approx").pvalue, rel=1e-9)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-10, 10, allow_nan=False).filter(lambda v: abs(v) > 1e-3),
                min_size=1, max_size=12, unique=True))  # fmt: skip
def test_agrees_with_scipy_exact_without_zeros_or_ties(d: list[float]) -> None:
    diff = np.array(d)
    if len(np.unique(np.abs(diff))) < len(diff):
        return  # ties: scipy leaves the exact method
    for alternative in ("two-sided", "less", "greater"):
        ours = wilcoxon_signed_rank(diff, np.zeros_like(diff), alternative).p  # type: ignore[arg-type]
        theirs = wilcoxon(diff, alternative=alternative, method="exact").pvalue
        assert ours == pytest.approx(theirs, rel=1e-9, abs=1e-12)


def test_refusals() -> None:
    with pytest.raises(ValueError, match="equal lengths"):
        wilcoxon_signed_rank([1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        wilcoxon_signed_rank([np.nan], [1.0])
    with pytest.raises(ValueError, match="alternative"):
        wilcoxon_signed_rank([1.0], [2.0], "below")  # type: ignore[arg-type]


def test_holm_by_hand() -> None:
    # Sorted 0.005, 0.01, 0.03, 0.04 (m = 4): ×4, ×3, ×2, ×1 = 0.02, 0.03, 0.06, 0.04 → the
    # running maximum makes the last 0.06; original order restored.
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(holm([0.6, 0.9]), [1.0, 1.0])
    adjusted = holm([0.01, np.nan, 0.02])
    assert np.isnan(adjusted[1]) and adjusted[0] == pytest.approx(0.02)
    assert holm([]).size == 0
