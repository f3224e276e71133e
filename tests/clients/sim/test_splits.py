"""Splits, folds and building lists of `clients.sim.splits`."""

from __future__ import annotations

import numpy as np
import pytest

from clients.sim.citylearn_data import NUM_ROWS, load_building
from clients.sim.splits import (
    EXCLUDED_BUILDINGS,
    FOLDS,
    SPLITS,
    parse_buildings,
    sources,
    split_rows,
    targets,
)


def test_split_rows_are_the_papers() -> None:
    expected = {"train": slice(0, 3673), "test": slice(3673, 8760), "full": slice(0, NUM_ROWS)}
    assert set(SPLITS) == set(expected)
    for name, rows in expected.items():
        assert split_rows(name) == rows
    assert SPLITS["train"].stop == SPLITS["test"].start


def test_splits_follow_the_calendar() -> None:
    month = load_building(1).series["month"]
    assert month[0] == 7  # the opening July hour
    assert set(month[SPLITS["train"]][1:]) == {8, 9, 10, 11, 12}
    assert set(month[SPLITS["test"]]) == {1, 2, 3, 4, 5, 6, 7}
    assert month[SPLITS["test"].start] == 1 and month[SPLITS["train"].stop - 1] == 12


def test_split_rows_rejects_unknown_names() -> None:
    assert split_rows("test") == slice(3673, 8760)
    with pytest.raises(ValueError, match="unknown split 'validation'"):
        split_rows("validation")


def test_folds_partition_the_kept_buildings() -> None:
    kept = sorted(b for fold in FOLDS for b in fold)
    assert kept == sorted(set(range(1, 18)) - set(EXCLUDED_BUILDINGS))
    assert [len(f) for f in FOLDS] == [5, 5, 5]


@pytest.mark.parametrize(
    ("fold", "expected"),
    [
        (1, (6, 7, 8, 9, 10, 11, 13, 14, 16, 17)),
        (2, (1, 2, 3, 4, 5, 11, 13, 14, 16, 17)),
        (3, (1, 2, 3, 4, 5, 6, 7, 8, 9, 10)),
    ],
)
def test_targets_are_the_other_two_folds(fold: int, expected: tuple[int, ...]) -> None:
    assert targets(fold) == expected
    assert not set(targets(fold)) & set(FOLDS[fold - 1])


@pytest.mark.parametrize(
    ("fold", "expected"), [(1, (1, 2, 3, 4, 5)), (2, (6, 7, 8, 9, 10)), (3, (11, 13, 14, 16, 17))]
)
def test_sources_are_the_folds_own_buildings(fold: int, expected: tuple[int, ...]) -> None:
    assert sources(fold) == expected
    assert sorted(sources(fold) + targets(fold)) == sorted(b for f in FOLDS for b in f)


@pytest.mark.parametrize("bad", [0, -1, 4, True, 1.0, "1", None])
def test_targets_and_sources_reject_bad_fold(bad: object) -> None:
    with pytest.raises(ValueError, match="fold must be"):
        targets(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="fold must be"):
        sources(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("text", "expected"),
    [("6-10,13", [6, 7, 8, 9, 10, 13]), ("17", [17]), (" 3 , 1-2 ", [3, 1, 2]), ("5-5", [5])],
)
def test_parse_buildings(text: str, expected: list[int]) -> None:
    assert parse_buildings(text) == expected


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "is not N or N-M"),
        ("6-", "is not N or N-M"),
        ("a", "'a' is not N or N-M"),
        ("10-6", "runs backwards"),
        ("0", "building 0 is outside 1..17"),
        ("16-18", "building 18 is outside"),
        ("1,1", "appears twice"),
    ],
)
def test_parse_buildings_rejects(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_buildings(text)


def test_each_split_is_its_own_episode() -> None:
    from clients.sim.vec_env import VecBatteryEnv

    env = VecBatteryEnv([1], "test")
    obs = env.reset()
    assert obs[0, 0] == 1 and env.data_rows[0] == 3673
    assert env.episode_length == 8760 - 3673 - 1
    assert np.all(env.soc == 0.0)
