"""trainer.significance: paper 000's test and marks on inputs whose p-values are counted by hand.

With n = m = 3 and no ties the exact one-sided Mann–Whitney p-value is #(orderings with U ≤ u)
/ C(6, 3) = #/20; with n = m = 5 it is #/C(10, 5) = #/252.
"""

from __future__ import annotations

import numpy as np
import pytest

from trainer.significance import (
    ALPHA,
    mark,
    outperforms_every_column,
    outperforms_same_column,
    p_values,
    same_column_p_values,
    significant,
    table1_marks,
)


def test_exact_p_values_counted_by_hand() -> None:
    # Complete separation: only 1 of the 252 (resp. 20) orderings has U = 0.
    assert p_values([1, 2, 3, 4, 5], [6, 7, 8, 9, 10])[0, 0] == pytest.approx(1 / 252)
    assert p_values([1, 2, 3], [4, 5, 6])[0, 0] == pytest.approx(1 / 20)
    # One swapped pair, U = 1: orderings with U ≤ 1 are 2 of 20.
    assert p_values([1, 2, 4], [3, 5, 6])[0, 0] == pytest.approx(2 / 20)
    # The one-sided test: the other way round nothing is shown (every ordering has U ≤ 9).
    assert p_values([4, 5, 6], [1, 2, 3])[0, 0] == pytest.approx(1.0)


def test_p_value_of_a_pair_does_not_depend_on_the_other_columns() -> None:
    # A tie in the second column must not switch the first pair from exact to asymptotic.
    p = p_values([[1, 2, 3], [1, 2, 4]], [[4, 5, 6], [4, 5, 7]])
    assert p[0, 0] == pytest.approx(1 / 20)


def test_significance_is_p_at_most_alpha_and_nan_is_never_significant() -> None:
    assert ALPHA == 0.05
    np.testing.assert_array_equal(significant([0.05, 0.0500001, 0.01, np.nan]), [1, 0, 1, 0])
    assert np.isnan(p_values([1.0, 2.0, np.nan], [4.0, 5.0, 6.0])[0, 0])
    assert np.isnan(p_values(np.empty((1, 0)), [4.0, 5.0, 6.0])[0, 0])


SINGLE = np.array([[10, 11, 12], [13, 14, 15]], dtype=float)
NON_DIVERSE = np.array([[1, 2, 3], [11.5, 12.5, 20]])
DIVERSE = np.array([[0.1, 0.2, 0.3], [1.5, 2.5, 3.5]])


def test_table1_bold_needs_every_single_policy_column_and_star_every_other_method() -> None:
    marks = table1_marks(SINGLE, {"non_diverse": NON_DIVERSE, "diverse": DIVERSE}, "diverse")
    # Non-diverse column 0 lies below both Single columns (p = 1/20 each); column 1 does not
    # lie below Single's column 0 (10, 11, 12).
    np.testing.assert_array_equal(marks.bold["non_diverse"], [True, False])
    np.testing.assert_array_equal(marks.bold["diverse"], [True, True])
    # Diverse column 1 (1.5, 2.5, 3.5) is not below non-diverse column 0 (1, 2, 3): U = 6.
    np.testing.assert_array_equal(marks.star, [True, False])


def test_every_column_rule_against_several_methods() -> None:
    np.testing.assert_array_equal(outperforms_every_column(DIVERSE, [SINGLE]), [True, True])
    np.testing.assert_array_equal(
        outperforms_every_column(DIVERSE, [SINGLE, NON_DIVERSE]), [True, False]
    )


def test_table2_compares_within_the_same_column_only() -> None:
    # Column 0: (1, 2, 4) vs (3, 5, 6), p = 2/20, not significant; column 1: separated, 1/20.
    better = [[1, 2, 4], [1, 2, 3]]
    worse = [[3, 5, 6], [4, 5, 6]]
    np.testing.assert_allclose(same_column_p_values(better, worse), [0.1, 0.05])
    np.testing.assert_array_equal(outperforms_same_column(better, worse), [False, True])
    with pytest.raises(ValueError, match="column counts differ"):
        same_column_p_values(better, worse[:1])


def test_marks_render_like_the_paper() -> None:
    assert mark("82.53", bold=True, star=True) == "**82.53***"
    assert mark("83.11", bold=True) == "**83.11**"
    assert mark("83.66", bold=False) == "83.66"
