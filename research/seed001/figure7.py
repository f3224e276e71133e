"""Seed 001's Figure 7: the best single DDPG against *mostly good* in Alternately Persistent.

    python -m research.seed001.figure7 research/seed001/halfcheetah research/seed001/cartpole \
        --png research/seed001/figure7.png [--group 3_best]

One panel per study directory (``study.py``'s ``runs/``): the mean noise-free test return after
each training episode of the AP run tested with each aggregation, and the best single DDPG dashed,
against environment steps (bands: ± one standard deviation over the runs). The seed draws it for
Half Cheetah only; the cart-pole panel is the same view of our second environment. ``--group``
draws another group where the budget ran no *mostly good* AP run.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from research.seed001.study import STRATEGIES, run_curves


def study_env(out: Path) -> tuple[str, int]:
    """The env id of the study in ``out`` and its steps per episode (the registered limit)."""
    import gymnasium as gym

    import research.seed001.cartpole  # noqa: F401  (registers the cart-pole for gym.spec)

    first = next((out / "runs").glob("best_seed*.json"))
    env_id: str = json.loads(first.read_text())["config"]["env_id"]
    return env_id, int(gym.spec(env_id).max_episode_steps or 0)


def draw(outs: Sequence[Path], png: Path, group: str = "mostly_good") -> None:
    """The figure, one panel per directory of ``outs``, into ``png``: ``group`` in AP."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(outs), figsize=(6 * len(outs), 4), squeeze=False)
    for ax, out in zip(axes[0], outs, strict=True):
        env_id, steps = study_env(out)
        for strategy in STRATEGIES:
            data = run_curves(out, f"{group}_ap_seed*.json", strategy)
            if data is None:
                continue
            x = [(i + 1) * steps for i in range(data.shape[1])]
            mean, std = data.mean(0), data.std(0)
            ax.plot(x, mean, label=f"{group} AP, {strategy} ({len(data)} runs)")
            ax.fill_between(x, mean - std, mean + std, alpha=0.2)
        best = run_curves(out, "best_seed*.json", "member_0")
        if best is not None:
            x = [(i + 1) * steps for i in range(best.shape[1])]
            ax.plot(x, best.mean(0), "k--", label=f"best single DDPG ({len(best)} runs)")
        ax.set(xlabel="environment steps", ylabel="test return (no noise)", title=env_id)
        ax.legend(fontsize=8)
    fig.suptitle(f"Seed 001 Figure 7: best DDPG vs {group}, Alternately Persistent")
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> None:
    """Draw Figure 7 for the study directories given."""
    parser = argparse.ArgumentParser(prog="python -m research.seed001.figure7")
    parser.add_argument("outs", type=Path, nargs="+", help="study directories (with runs/)")
    parser.add_argument("--png", type=Path, default=Path("research/seed001/figure7.png"))
    parser.add_argument("--group", default="mostly_good", help="the AP group drawn")
    args = parser.parse_args(argv)
    draw(args.outs, args.png, args.group)
    print(args.png)


if __name__ == "__main__":
    main()
