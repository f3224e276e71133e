"""trainer.selection: choices on the sources only; a test-split table is refused (issue #30.3)."""

from __future__ import annotations

import math

import pytest

from trainer.selection import Score, choose_lowest, mean_of_group_means


def test_the_lowest_mean_of_group_means_wins() -> None:
    rows = [
        # a: fold 1 mean 0.80, fold 2 mean 0.84 → 0.82; b: 0.81 and 0.82 → 0.815.
        Score("a", "train", 0.79, group=1),
        Score("a", "train", 0.81, group=1),
        Score("a", "train", 0.84, group=2),
        Score("b", "train", 0.81, group=1),
        Score("b", "train", 0.82, group=2),
    ]
    assert mean_of_group_means(rows) == pytest.approx({"a": 0.82, "b": 0.815})
    assert choose_lowest(rows) == "b"


def test_only_groups_every_candidate_has_count() -> None:
    # a has fold 1 (where it is poor), b has not: they are compared on fold 2 alone.
    rows = [
        Score("a", "train", 0.99, group=1),
        Score("a", "train", 0.80, group=2),
        Score("b", "train", 0.81, group=2),
    ]
    assert choose_lowest(rows) == "a"


def test_ties_go_to_the_first_listed() -> None:
    assert choose_lowest([Score("x", "train", 0.5), Score("y", "train", 0.5)]) == "x"


def test_a_test_split_table_is_refused_naming_the_row() -> None:
    table = [Score(("randomised", "min_sigma"), "test", 0.8219, group=1)]
    with pytest.raises(ValueError, match=r"'test' split.*randomised.*min_sigma.*group 1"):
        choose_lowest(table)


def test_one_test_row_among_train_rows_is_refused() -> None:
    rows = [Score(a, "train", 0.8) for a in (0.0, 0.5)] + [Score(0.9, "test", 0.79)]
    with pytest.raises(ValueError, match="held-out"):
        choose_lowest(rows)


@pytest.mark.parametrize("cost", [math.nan, math.inf])
def test_non_finite_costs_and_empty_tables_are_refused(cost: float) -> None:
    with pytest.raises(ValueError, match="non-finite"):
        choose_lowest([Score("a", "train", cost)])
    with pytest.raises(ValueError, match="no scores"):
        choose_lowest([])


def test_no_shared_group_is_refused() -> None:
    with pytest.raises(ValueError, match="no group"):
        choose_lowest([Score("a", "train", 0.8, group=1), Score("b", "train", 0.8, group=2)])
