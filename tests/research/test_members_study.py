"""research/members/study.py: the study of members beside the price planner imports and plans."""

from __future__ import annotations

from research.members import study


def test_the_study_chooses_among_the_planner_and_blends_of_each_design() -> None:
    chosen = study.candidates()
    assert chosen[0] == study.PLANNER
    assert {c.design for c in chosen[1:]} == set(study.DESIGNS)
    # Per design: its members alone, and every blend under every σ strategy.
    assert len(chosen) == 1 + len(study.DESIGNS) * (1 + len(study.BETAS) * len(study.STRATEGIES))
    assert len(study.choice_worlds()) == 7 and study.choice_worlds()[0].name == "citylearn2022"
