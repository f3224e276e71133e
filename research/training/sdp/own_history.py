"""The stochastic DP fitted on each home's own past against fold 1's sources (issue #14).

    PYTHONPATH=. .venv/bin/python research/training/sdp/own_history.py > own_history.md

Not the zero-shot protocol: a deployment in which a home has kept its own hourly record for a
while before the battery is controlled. Each of fold 1's 10 targets is fitted on its *own* train
split (Aug–Dec, what `python -m trainer.sdp_actor --history` would read from its record,
`clients.sim.sdp.history_pairs`) and acts on its own test split (Jan–Jul), which it has never
seen, beside the policy fitted on fold 1's 5 sources as they are, the same with their size
copies (``default_policy``, the embedded `sdp` bundle since session 11), and one fitted on the
home's pairs and the sources' as they are, pooled (what ``--history F --fit-buildings 1-5``
fits). Nothing is chosen here: every fit uses the module's defaults, and nothing of this table
changed a default.
"""

from __future__ import annotations

import numpy as np

from clients.sim.citylearn_data import load_building
from clients.sim.costs import Costs, ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.sdp import default_policy, fit, fit_on, history_pairs, observation_pairs
from clients.sim.splits import sources, targets
from clients.sim.vec_env import VecBatteryEnv


def main() -> None:
    buildings = targets(1)
    plain = run_policy(
        VecBatteryEnv(list(buildings), "test"), fit_on(sources(1), "train", size_scales=(1.0,))
    )
    copies = run_policy(VecBatteryEnv(list(buildings), "test"), default_policy())
    own, both = [], []
    source_now, source_next = observation_pairs(list(sources(1)), "train")
    for building in buildings:
        now, following = observation_pairs([building], "train")
        pairs = history_pairs(np.concatenate([now, following[-1:]]))
        assert pairs[2] == 0  # the vendored record has no gaps
        spec = load_building(building).battery
        own.append(run_policy(VecBatteryEnv([building], "test"), fit(pairs[0], pairs[1], spec)))
        pooled = fit(
            np.concatenate([source_now, pairs[0]]), np.concatenate([source_next, pairs[1]]), spec
        )
        both.append(run_policy(VecBatteryEnv([building], "test"), pooled))
    print("# The stochastic DP fitted on each home's own past (`own_history.py`)\n")
    print("Test cost % over Jan–Jul (1.0 = no battery); fold 1's targets.\n")
    print(
        "| building | fitted on its own Aug–Dec | on fold 1's sources (buildings 1–5) | "
        "… with their size copies (the `sdp` bundle) | on its own and the sources' |"
    )
    print("|---|---|---|---|---|")
    for i, building in enumerate(buildings):
        cells = (own[i].score[0], plain.score[i], copies.score[i], both[i].score[0])
        print(f"| {building} | " + " | ".join(f"{100 * float(c):.2f}" for c in cells) + " |")
    totals = (
        ratio_of_sums_score(Costs.concatenate(own)),
        ratio_of_sums_score(plain),
        ratio_of_sums_score(copies),
        ratio_of_sums_score(Costs.concatenate(both)),
    )
    print("| **all (ratio of sums)** | " + " | ".join(f"**{100 * t:.2f}**" for t in totals) + " |")
    for label, rows in (("own past", own), ("own and the sources'", both)):
        lower = sum(float(rows[i].score[0]) < float(plain.score[i]) for i in range(10))
        print(f"\n{label} below the sources' fit as they are on {lower} of 10 homes.")


if __name__ == "__main__":
    main()
