"""Episode splits of the data year and the paper's cross-validation folds (docs/design.md §4).

The data year opens with one July hour (row 0, the last hour of 31 July), then runs from 1 August to
31 July. The paper trains on the first five months and tests on the remaining seven:

========  =============  ========================================
split     rows           period
========  =============  ========================================
`train`   0 – 3672       the opening July hour + August–December
`test`    3673 – 8759    January–July
`full`    0 – 8759       the whole data year
========  =============  ========================================

Each split is its own episode starting from the battery's initial state; its first row is the
uncontrolled hour (CityLearn applies the first action to the second row).

Folds (paper §4.1): buildings 12 and 15 are excluded, the other 15 form three groups of five,
numbered 1–3 everywhere; training on fold k uses its 5 buildings as sources (`sources(k)`) and the
10 buildings of the other two folds as targets (`targets(k)`). Use those two rather than indexing
`FOLDS`, so that the numbering is checked in one place.
"""

from __future__ import annotations

from clients.sim.citylearn_data import NUM_BUILDINGS

SPLITS: dict[str, slice] = {
    "train": slice(0, 3673),
    "test": slice(3673, 8760),
    "full": slice(0, 8760),
}
FOLDS: tuple[tuple[int, ...], ...] = ((1, 2, 3, 4, 5), (6, 7, 8, 9, 10), (11, 13, 14, 16, 17))
EXCLUDED_BUILDINGS: tuple[int, ...] = (12, 15)
"""Buildings the paper omits for their abnormal consumption profiles."""
DEFAULT_BUILDINGS = "6-11,13,14,16,17"
"""`--buildings` of `chorus simulate` and `chorus drive`: the targets of folds 2 and 3, the held-out
buildings on which the README reports the embedded default (trained on fold 1)."""


def split_rows(split: str) -> slice:
    """Return the row slice of `split`.

    Raises:
        ValueError: for an unknown split name, listing the known ones.
    """
    try:
        return SPLITS[split]
    except (KeyError, TypeError):
        raise ValueError(f"unknown split {split!r}; choose one of {sorted(SPLITS)}") from None


def sources(fold: int) -> tuple[int, ...]:
    """The 5 source (training) buildings of `fold`: 1, 2 or 3, as the paper and the CLI number them.

    Raises:
        ValueError: for anything but an integer 1..3.
    """
    if isinstance(fold, bool) or not isinstance(fold, int):
        raise ValueError(f"fold must be an integer 1..{len(FOLDS)}, got {fold!r}")
    if not 1 <= fold <= len(FOLDS):
        raise ValueError(f"fold must be in 1..{len(FOLDS)}, got {fold}")
    return FOLDS[fold - 1]


def targets(fold: int) -> tuple[int, ...]:
    """The 10 target buildings of `fold`: those of the other two folds, in building order.

    Raises:
        ValueError: for anything but an integer 1..3.
    """
    own = sources(fold)
    return tuple(b for group in FOLDS if group != own for b in group)


def parse_buildings(text: str) -> list[int]:
    """Parse a building list such as ``"6-10,13"`` into ``[6, 7, 8, 9, 10, 13]`` (order kept).

    Raises:
        ValueError: naming the offending part for a malformed range, a number outside 1..17, or a
            building listed twice.
    """
    buildings: list[int] = []
    for part in text.split(","):
        token = part.strip()
        low, dash, high = token.partition("-")
        try:
            first = int(low)
            last = int(high) if dash else first
        except ValueError:
            raise ValueError(f"bad building list {text!r}: {token!r} is not N or N-M") from None
        if first > last:
            raise ValueError(f"bad building list {text!r}: range {token!r} runs backwards")
        for building in range(first, last + 1):
            if not 1 <= building <= NUM_BUILDINGS:
                raise ValueError(
                    f"bad building list {text!r}: building {building} is outside 1..{NUM_BUILDINGS}"
                )
            if building in buildings:
                raise ValueError(f"bad building list {text!r}: building {building} appears twice")
            buildings.append(building)
    return buildings
