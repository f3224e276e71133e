"""Test cost on fold 1's targets of the default bundle's fixed strategies and its gated versions,
and the gating weights over a week of one target building with and without the client's EMA.

    .venv/bin/python research/gating/evaluate.py --default service/models/default \
        --gated softmax=runs/gating/default-softmax/bundle raw=runs/gating/default-raw/bundle \
        --out research/gating

Writes ``results.json``, ``results.md`` and ``weights_week.png`` under ``--out``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from clients.controller import GATING_EMA_ALPHA, ema
from clients.sim.rollout import run_policy
from clients.sim.splits import targets
from clients.sim.vec_env import VecBatteryEnv
from trainer.evaluation import (
    EVALUATION_STRATEGIES,
    Gating,
    bundle_gating,
    bundle_members_fn,
    evaluate_ensemble,
)

FOLD = 1
WEEK_HOURS = 168
FIGURE_BUILDING = 6


def week_of_weights(bundle: Path, gating: Gating, building: int) -> np.ndarray:
    """The gating weights ``[hours, N]`` the closed-loop gated ensemble used on ``building``."""
    members = bundle_members_fn(bundle)
    seen: list[np.ndarray] = []

    def policy(obs: np.ndarray) -> np.ndarray:
        weights = gating.weights_fn(obs)
        seen.append(weights[0])
        actions, sigma = members(obs)
        return gating.combine(weights, actions, sigma)

    run_policy(VecBatteryEnv([building], "test"), policy, hours=WEEK_HOURS)
    return np.array(seen)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--default", type=Path, required=True)
    parser.add_argument("--gated", nargs="+", required=True, help="HEAD=BUNDLE_DIR")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    buildings = targets(FOLD)
    fixed = evaluate_ensemble(bundle_members_fn(args.default), buildings, "test")
    rows = {s: (fixed.scores[s], fixed.building_scores[s]) for s in EVALUATION_STRATEGIES}
    gated = dict(item.split("=", 1) for item in args.gated)
    weeks = {}
    for head, directory in gated.items():
        bundle = Path(directory)
        model = bundle_gating(bundle)
        result = evaluate_ensemble(
            bundle_members_fn(bundle), buildings, "test", ("gating",), gating=model
        )
        rows[f"gating ({head})"] = (result.scores["gating"], result.building_scores["gating"])
        weeks[head] = week_of_weights(bundle, model, FIGURE_BUILDING)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(
        json.dumps({"fold": FOLD, "buildings": list(buildings), "scores": rows}, indent=2) + "\n"
    )
    lines = [
        f"| method (fold {FOLD}, test split, targets {list(buildings)}) | cost | per building |",
        "|---|---|---|",
    ]
    for name, (score, per_building) in rows.items():
        lines.append(f"| {name} | {score:.4f} | {' '.join(f'{v:.3f}' for v in per_building)} |")
    (args.out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    plot_weeks(weeks, args.out / "weights_week.png")


def plot_weeks(weeks: dict[str, np.ndarray], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(weeks), 2, figsize=(12, 3.2 * len(weeks)), squeeze=False)
    for row, (head, weights) in enumerate(weeks.items()):
        smoothed, state = [], None
        for hour in weights:
            state = ema(state, hour[None, :], GATING_EMA_ALPHA)
            smoothed.append(state[0])
        for col, (series, title) in enumerate(
            ((weights, "as served"), (np.array(smoothed), f"EMA α = {GATING_EMA_ALPHA:g}"))
        ):
            ax = axes[row, col]
            for member in range(series.shape[1]):
                ax.plot(series[:, member], label=f"member {member}", lw=1)
            ax.set_title(f"{head} head, building {FIGURE_BUILDING}, first test week: {title}")
            ax.set_xlabel("hour")
            ax.set_ylabel("weight")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
