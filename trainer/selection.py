"""Choosing among candidates on the sources only: a chooser that refuses scores of a test split.

Every choice the studies make (method, strategy, blend, λ, N, chain sizes) is a lowest mean cost
over a table of scores. The table's rows carry the split they were measured on, and
:func:`choose_lowest` refuses a row from a test split (:data:`TEST_SPLITS`) with a ValueError
naming it, so a script cannot choose on the data that is then reported as held out (issue #30.3).
Test scores are still computed and printed beside the choice; they just never enter this table.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable
from dataclasses import dataclass

TEST_SPLITS: frozenset[str] = frozenset({"test"})
"""Splits no choice may see: ``clients.sim.splits``'s held-out months (Jan–Jul)."""


@dataclass(frozen=True)
class Score:
    """One measured cost of one candidate.

    Attributes:
        candidate: What is chosen among (a method and strategy, an α, a bundle path).
        split: The split the cost was measured on (``clients.sim.splits.SPLITS``).
        cost: The normalised cost (lower is better), finite.
        group: What the cost is one of (a fold): the choice takes the mean of the group means,
            so that each group weighs once whatever its number of rows.
    """

    candidate: Hashable
    split: str
    cost: float
    group: Hashable = None


def choose_lowest(scores: Iterable[Score]) -> Hashable:
    """The candidate with the lowest mean over its groups of its mean cost in each group.

    Candidates are compared over the groups that every candidate has (a candidate scored on
    more groups is not judged on groups the others lack). Exact ties go to the candidate listed
    first.

    Raises:
        ValueError: A row from a test split (naming its candidate and split), a non-finite cost,
            no rows, or no group that every candidate has.
    """
    rows = list(scores)
    for row in rows:
        if row.split in TEST_SPLITS:
            raise ValueError(
                f"refusing to choose on the {row.split!r} split: the score of candidate "
                f"{row.candidate!r} (group {row.group!r}) is held-out data; choose on the "
                "sources' train split"
            )
        if not math.isfinite(row.cost):
            raise ValueError(f"candidate {row.candidate!r} has a non-finite cost {row.cost!r}")
    if not rows:
        raise ValueError("no scores to choose from")
    return min(mean_of_group_means(rows).items(), key=lambda item: item[1])[0]


def mean_of_group_means(rows: list[Score]) -> dict[Hashable, float]:
    """Each candidate's mean over the shared groups of its mean cost per group (listing order)."""
    by_candidate: dict[Hashable, dict[Hashable, list[float]]] = {}
    for row in rows:
        by_candidate.setdefault(row.candidate, {}).setdefault(row.group, []).append(row.cost)
    shared = set.intersection(*(set(groups) for groups in by_candidate.values()))
    if not shared:
        raise ValueError("no group (fold) has a score of every candidate")
    ordered = [g for g in next(iter(by_candidate.values())) if g in shared]
    return {
        candidate: sum(sum(groups[g]) / len(groups[g]) for g in ordered) / len(ordered)
        for candidate, groups in by_candidate.items()
    }
